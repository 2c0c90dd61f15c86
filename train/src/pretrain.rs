//! `aap pretrain`: the action-impact encoder, forward head and visual
//! encoder trained on the forward loss alone, over episode windows read
//! from dataset shards. Validation on a held-out-drift dataset, broken down
//! by drift bucket, against two baselines that ignore the drift: the
//! overall mean state change and the mean per action ("action semantics").
//!
//! Targets are scaled as everywhere models see Δs (`obs::NAV_DELTA_SCALE`).

use crate::checkpoint::{self, CheckpointMeta};
use crate::models::{Aap, ModelConfig};
use crate::nn;
use crate::obs::{scaled_nav_delta, NAV_DELTA_SCALE};
use crate::policy::{Obs, Policy};
use crate::run_dir::{RunDir, Stage};
use anyhow::{bail, Context, Result};
use candle_core::{DType, Device, Tensor};
use dataset::reader::{DatasetReader, WindowBatch, WindowConfig};
use render::sim::END;
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};

/// Adam's state, next to the model in the checkpoint folder.
const OPTIMIZER: &str = "optimizer.safetensors";

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct PretrainConfig {
    /// Training dataset folder, read as shuffled episode windows.
    pub data: PathBuf,
    /// Held-out-drift dataset for validation.
    pub val: PathBuf,
    /// Output folder: `metrics.jsonl`, `pretrain.json` and the resumable `checkpoint/`.
    pub out: PathBuf,
    /// Optimizer steps to train for (at least 1).
    pub steps: usize,
    /// Windows per batch (at least 1).
    pub batch: usize,
    /// Steps per window (at least 2).
    pub window: usize,
    /// Adam learning rate.
    pub lr: f64,
    /// Gradients are scaled down to this global L2 norm before each step.
    pub grad_clip: f64,
    /// Seeds the initial weights and the order of the training windows.
    pub seed: u64,
    /// Steps between validations and checkpoints (at least 1); the last step always gets one.
    pub eval_every: usize,
    /// Windows batches used per validation.
    pub val_batches: usize,
    /// The model; with a pretrained CNN (`FrameEncoder::Pretrained`),
    /// `encoder` names the folder it is loaded from at the start.
    pub model: ModelConfig,
    /// Pretrained frame encoder folder (`aap pretrain-encoder --out`); `None` (default): none.
    #[serde(default)]
    pub encoder: Option<PathBuf>,
}

/// Validation error in one drift bucket.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct BucketMse {
    pub bucket: String,
    pub steps: usize,
    pub mse: f64,
    /// Predicting the overall training mean.
    pub mean_baseline: f64,
    /// Predicting the training mean of the action taken.
    pub per_action_baseline: f64,
}

#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct EvalRecord {
    pub step: usize,
    pub train_mse: f64,
    pub val_mse: f64,
    pub buckets: Vec<BucketMse>,
    pub wall_seconds: f64,
}

#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct PretrainSummary {
    pub config: PretrainConfig,
    pub steps: usize,
    pub wall_seconds: f64,
    pub last: Option<EvalRecord>,
    /// Revision, host, threads and command line of this process.
    #[serde(default)]
    pub provenance: Option<dataset::provenance::Provenance>,
}

/// One batch of windows as tensors.
struct Batch {
    /// `[T·B, 3, H, W]`, window-major then time: row `w * T + t`.
    frames: Tensor,
    gps: Tensor,
    actions: Vec<u8>,
    target: Vec<[f32; 3]>,
    drift: Vec<(f32, f32)>,
    b: usize,
    t: usize,
}

fn to_batch(w: &WindowBatch, dev: &Device) -> Result<Batch> {
    let (b, t, h, wd) = (w.batch, w.len, w.height as usize, w.width as usize);
    let rgb = w.rgb.as_ref().context("windows were read without frames")?;
    let frames = crate::obs::frames_to_tensor(rgb, b * t, h, wd, dev)?;
    let gps: Vec<f32> = w.gps.iter().flatten().copied().collect();
    let target = w.delta.iter().map(|&d| scaled_nav_delta(d)).collect();
    Ok(Batch {
        frames,
        gps: Tensor::from_vec(gps, (b * t, 2), dev)?,
        actions: w.actions.clone(),
        target,
        drift: w
            .drift_m
            .iter()
            .zip(&w.drift_r)
            .map(|(&m, &r)| (m, r))
            .collect(),
        b,
        t,
    })
}

/// Runs the model over a batch of windows; returns the mean forward loss
/// and the per-step squared errors (for bucketing).
fn forward_pass(model: &Aap, batch: &Batch, dev: &Device) -> Result<(Tensor, Vec<f32>)> {
    let (b, t) = (batch.b, batch.t);
    let input = model.preprocess(&batch.frames)?;
    let obs = Obs {
        input: &input,
        goal: Some(&batch.gps),
        drift: None,
        odometry: None,
    };
    let (r_all, g_all) = model.encode(&obs)?;
    let k = r_all.dim(1)?;
    let r_all = r_all.reshape((b, t, k))?;
    let g_all = match g_all {
        Some(g) => {
            let d = g.dim(1)?;
            Some(g.reshape((b, t, d))?)
        }
        None => None,
    };
    let gps_all = batch.gps.reshape((b, t, 2))?;
    let mut state = model.initial_state(b)?;
    let mut losses = Vec::with_capacity(t);
    let mut errors = vec![0f32; b * t];
    for step in 0..t {
        let r = r_all.narrow(1, step, 1)?.squeeze(1)?;
        let g = match &g_all {
            Some(g) => Some(g.narrow(1, step, 1)?.squeeze(1)?),
            None => None,
        };
        let gps = gps_all.narrow(1, step, 1)?.squeeze(1)?;
        let (out, next) = model.step_encoded(&r, g.as_ref(), Some(&gps), &state)?;
        let idx: Vec<u32> = (0..b).map(|w| batch.actions[w * t + step] as u32).collect();
        let mask: Vec<f32> = idx
            .iter()
            .map(|&a| if a as usize == END { 0.0 } else { 1.0 })
            .collect();
        let target: Vec<f32> = (0..b).flat_map(|w| batch.target[w * t + step]).collect();
        let actions = Tensor::from_vec(idx, b, dev)?;
        let target = Tensor::from_vec(target, (b, 3), dev)?;
        let mask_t = Tensor::from_vec(mask.clone(), b, dev)?;
        let pred = out.forward.as_ref().context("AAP has a forward head")?;
        losses.push(model.forward_head.loss(pred, &actions, &target, &mask_t)?);
        // Per-step errors for the drift breakdown (no gradient needed).
        let pick =
            crate::models::impact::one_hot(&actions, pred.dim(1)?, DType::F32)?.unsqueeze(2)?;
        let taken = pred.broadcast_mul(&pick)?.sum(1)?;
        let e: Vec<f32> = (taken - &target)?.sqr()?.mean(1)?.to_vec1()?;
        for w in 0..b {
            errors[w * t + step] = if mask[w] > 0.0 { e[w] } else { f32::NAN };
        }
        state = next;
        model.record_actions(&mut state, &actions)?;
    }
    Ok((Tensor::stack(&losses, 0)?.mean_all()?, errors))
}

/// "|d_r| 15–45°" style labels: rotation buckets, then movement buckets.
fn buckets(drift_m: f32, drift_r: f32) -> [String; 2] {
    let r = render::sim::angle_diff(0.0, drift_r).abs();
    let m = drift_m.abs();
    let rb = match r {
        r if r <= 15.0 => "|d_r| 0-15°",
        r if r <= 45.0 => "|d_r| 15-45°",
        r if r <= 90.0 => "|d_r| 45-90°",
        _ => "|d_r| 90-180°",
    };
    let mb = match m {
        m if m <= 0.05 => "|d_m| 0-0.05",
        m if m <= 0.1 => "|d_m| 0.05-0.1",
        m if m <= 0.2 => "|d_m| 0.1-0.2",
        _ => "|d_m| >0.2",
    };
    [rb.to_string(), mb.to_string()]
}

/// Training-set means of the scaled target, overall and per action.
struct Baselines {
    mean: [f64; 3],
    per_action: Vec<[f64; 3]>,
}

fn baselines(reader: &DatasetReader, cfg: &PretrainConfig, a: usize) -> Result<Baselines> {
    let wcfg = WindowConfig {
        len: cfg.window,
        batch: cfg.batch,
        seed: cfg.seed,
        shuffle_buffer: 64,
        decode_rgb: false,
        decode_depth: false,
        decode_semantic: false,
        read_free_space: false,
    };
    let (mut sum, mut n) = ([0f64; 3], 0usize);
    let (mut asum, mut an) = (vec![[0f64; 3]; a], vec![0usize; a]);
    for w in reader.windows(&wcfg)?.take(200) {
        let w = w?;
        for (i, d) in w.delta.iter().enumerate() {
            let act = w.actions[i] as usize;
            if act == END {
                continue;
            }
            for k in 0..3 {
                let v = (d[k] * NAV_DELTA_SCALE[k]) as f64;
                sum[k] += v;
                asum[act][k] += v;
            }
            n += 1;
            an[act] += 1;
        }
    }
    let mean = sum.map(|s| s / n.max(1) as f64);
    let per_action = asum
        .iter()
        .zip(&an)
        .map(|(s, &c)| {
            if c == 0 {
                mean
            } else {
                s.map(|v| v / c as f64)
            }
        })
        .collect();
    Ok(Baselines { mean, per_action })
}

fn evaluate(
    model: &Aap,
    val: &DatasetReader,
    cfg: &PretrainConfig,
    base: &Baselines,
    dev: &Device,
) -> Result<(f64, Vec<BucketMse>)> {
    let wcfg = WindowConfig {
        len: cfg.window,
        batch: cfg.batch,
        seed: 12345,
        shuffle_buffer: 64,
        decode_rgb: true,
        decode_depth: false,
        decode_semantic: false,
        read_free_space: false,
    };
    let mut acc: std::collections::BTreeMap<String, (usize, f64, f64, f64)> = Default::default();
    let (mut total, mut count) = (0f64, 0usize);
    for w in val.windows(&wcfg)?.take(cfg.val_batches) {
        let w = w?;
        let batch = to_batch(&w, dev)?;
        let (_, errors) = forward_pass(model, &batch, dev)?;
        for (i, e) in errors.iter().enumerate() {
            if e.is_nan() {
                continue;
            }
            let win = i / batch.t;
            let (dm, dr) = batch.drift[win];
            let tgt = batch.target[i];
            let act = batch.actions[i] as usize;
            let se =
                |m: &[f64; 3]| (0..3).map(|k| (tgt[k] as f64 - m[k]).powi(2)).sum::<f64>() / 3.0;
            let (bm, ba) = (se(&base.mean), se(&base.per_action[act]));
            // The embedding of an action holds information only once that
            // action has been taken earlier in the window.
            let s0 = win * batch.t;
            let seen = batch.actions[s0..i].contains(&batch.actions[i]);
            let use_key = if seen {
                "action seen before in window"
            } else {
                "first use in window"
            };
            for key in buckets(dm, dr)
                .into_iter()
                .chain(["all".to_string(), use_key.to_string()])
            {
                let entry = acc.entry(key).or_default();
                entry.0 += 1;
                entry.1 += *e as f64;
                entry.2 += bm;
                entry.3 += ba;
            }
            total += *e as f64;
            count += 1;
        }
    }
    let rows = acc
        .into_iter()
        .map(|(bucket, (n, e, bm, ba))| BucketMse {
            bucket,
            steps: n,
            mse: e / n as f64,
            mean_baseline: bm / n as f64,
            per_action_baseline: ba / n as f64,
        })
        .collect();
    Ok((total / count.max(1) as f64, rows))
}

/// TensorBoard's view of `metrics.jsonl`: every number of each
/// evaluation under `pretrain/`, at its step.
fn write_events(out: &Path, records: &[EvalRecord]) -> Result<()> {
    crate::tensorboard::rewrite_from_records(out, "pretrain", records, |r| {
        (r.step as u64, r.wall_seconds)
    })
}

/// `out/metrics.jsonl` (one line per evaluation) and `out/pretrain.json`.
pub fn pretrain(cfg: &PretrainConfig, progress: bool) -> Result<PretrainSummary> {
    if cfg.steps == 0 || cfg.batch == 0 || cfg.window < 2 || cfg.eval_every == 0 {
        bail!("pretrain needs steps >= 1, batch >= 1, window >= 2 and eval_every >= 1");
    }
    let dev = crate::device::current();
    let train = DatasetReader::open(&cfg.data)?;
    let val = DatasetReader::open(&cfg.val)?;
    for (name, r) in [("--data", &train), ("--val", &val)] {
        let f = r.frames();
        if let crate::models::InputKind::Visual { width, height } = cfg.model.input {
            if (f.width as usize, f.height as usize) != (width, height) {
                bail!(
                    "{name}: frames are {}x{} but the model expects {width}x{height}",
                    f.width,
                    f.height
                );
            }
        }
    }
    std::fs::create_dir_all(&cfg.out).with_context(|| format!("creating {}", cfg.out.display()))?;
    let ckpt = RunDir::new(&cfg.out).checkpoint();
    let (mut varmap, vb) = nn::seeded_var_builder(cfg.seed, &dev);
    let model = Aap::new(vb, &cfg.model)?;
    let mut opt =
        crate::optim::Adam::new_filtered(&varmap, cfg.lr, |n| !cfg.model.is_frozen_parameter(n))?;
    let (start, skipped, wall0) =
        match checkpoint::resume_stage::<State>(&ckpt, cfg, cfg.steps, "forward-loss pretraining")?
        {
            Some((dir, st)) => {
                checkpoint::load_weights(&dir, &mut varmap)?;
                opt.load(&dir.join(OPTIMIZER))?;
                log::info!("resuming from {} at step {}", dir.display(), st.step);
                (st.step, st.skipped_steps, st.wall_seconds)
            }
            None => {
                if checkpoint::paths(&ckpt).1.exists() {
                    bail!(
                        "{}: a checkpoint without {} (an older build's); use a new --out",
                        ckpt.display(),
                        checkpoint::STAGE_STATE
                    );
                }
                if let Some(e) = &cfg.encoder {
                    crate::encoder::load_into(e, &varmap, &dev)?;
                }
                (0, 0, 0.0)
            }
        };
    let vars = opt.vars();
    let mut guard = nn::SkipNonFinite::resumed(skipped);
    let base = baselines(&train, cfg, cfg.model.num_actions)?;
    let bar = if progress {
        indicatif::ProgressBar::new(cfg.steps as u64)
    } else {
        indicatif::ProgressBar::hidden()
    };
    bar.set_style(
        indicatif::ProgressStyle::with_template(
            "pretrain {bar:30} {pos}/{len} {msg} {per_sec} eta {eta}",
        )
        .unwrap(),
    );
    bar.set_position(start as u64);
    let started = std::time::Instant::now();
    // The batch stream depends only on the seed and the step: a resumed run
    // replays (and skips) the batches it already trained on.
    let stream = |pass: u64| {
        let seed = cfg.seed ^ (pass << 20);
        train.windows(&WindowConfig {
            len: cfg.window,
            batch: cfg.batch,
            seed,
            shuffle_buffer: 64,
            decode_rgb: true,
            decode_depth: false,
            decode_semantic: false,
            read_free_space: false,
        })
    };
    let mut pass = 0u64;
    let mut windows = stream(pass)?;
    for _ in 0..start {
        // Skipping decodes the frames too: simple, and resumes are rare.
        if windows.next().is_none() {
            pass += 1;
            windows = stream(pass)?;
            windows
                .next()
                .context("the training dataset yields no windows")??;
        }
    }
    let mut recent = Vec::new();
    let metrics_path = RunDir::new(&cfg.out).metrics();
    let mut records: Vec<EvalRecord> = crate::jsonl::read_records(&metrics_path)?;
    records.retain(|r| r.step <= start);
    crate::jsonl::write_records(&metrics_path, &records)?;
    write_events(&cfg.out, &records)?;
    let mut last = records.last().cloned();
    for step in start..cfg.steps {
        let w = match windows.next() {
            Some(w) => w?,
            None => {
                pass += 1;
                windows = stream(pass)?;
                windows.next().context(
                    "the training dataset yields no windows (episodes shorter than --window?)",
                )??
            }
        };
        let batch = to_batch(&w, &dev)?;
        let (loss, _) = forward_pass(&model, &batch, &dev)?;
        let value = loss.to_scalar::<f32>()? as f64;
        let grads = loss.backward()?;
        let norm = nn::grad_norm(&grads, &vars)?;
        let take = guard.check(
            &format!("step {}", step + 1),
            &[("forward loss", value), ("gradient norm", norm)],
            || format!("the last good checkpoint is {}", ckpt.display()),
        )?;
        if take {
            opt.step_clipped(&grads, norm, cfg.grad_clip)?;
            recent.push(value);
        }
        bar.inc(1);
        bar.set_message(format!("loss {value:.4}"));
        let done = step + 1;
        if done % cfg.eval_every == 0 || done == cfg.steps {
            let (val_mse, buckets) = evaluate(&model, &val, cfg, &base, &dev)?;
            let rec = EvalRecord {
                step: done,
                train_mse: recent.iter().sum::<f64>() / recent.len().max(1) as f64,
                val_mse,
                buckets,
                wall_seconds: wall0 + started.elapsed().as_secs_f64(),
            };
            recent.clear();
            records.push(rec.clone());
            crate::jsonl::write_records(&metrics_path, &records)?;
            write_events(&cfg.out, &records)?;
            let meta = CheckpointMeta {
                format_version: checkpoint::FORMAT_VERSION,
                model: "aap".into(),
                config: cfg.model.clone(),
                step: done as u64,
            };
            let st = State {
                step: done,
                config: cfg.clone(),
                skipped_steps: guard.skipped,
                wall_seconds: rec.wall_seconds,
            };
            checkpoint::save_stage(&ckpt, &st, |tmp| {
                checkpoint::save(tmp, &varmap, &meta)?;
                opt.save(&tmp.join(OPTIMIZER))
            })?;
            last = Some(rec);
        }
    }
    bar.finish();
    let summary = PretrainSummary {
        config: cfg.clone(),
        steps: cfg.steps,
        wall_seconds: last.as_ref().map_or(wall0, |r: &EvalRecord| r.wall_seconds),
        last,
        provenance: Some(dataset::provenance::Provenance::here(None)),
    };
    render::atomic::write_json_atomic(&RunDir::new(&cfg.out).summary(Stage::Pretrain), &summary)?;
    Ok(summary)
}

impl checkpoint::StepBudget for PretrainConfig {
    fn with_steps(&self, steps: usize) -> PretrainConfig {
        PretrainConfig {
            steps,
            ..self.clone()
        }
    }
}

/// `checkpoint/state.json`: where a run is and the settings it runs with.
type State = checkpoint::StageProgress<PretrainConfig>;
