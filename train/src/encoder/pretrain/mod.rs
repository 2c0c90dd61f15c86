//! `aap pretrain-encoder`: the policy's CNN trained offline on dataset
//! shards with pretext targets the renderer gives for free, then saved for
//! PPO and evaluation to load frozen (`super::load_into`).
//!
//! Targets (`Target`), each a head on the CNN's features r:
//! - `depth`: ln of the mean depth (clamped to 0.1–10 m, no hit = 10 m) in
//!   each cell of a G×G grid over the frame, from r_t alone;
//! - `egomotion`: the scaled agent-frame Δs = (Δx ×10, Δz ×10, Δyaw ÷ 30°)
//!   between consecutive frames, from [r_t, r_{t+1}] without the action
//!   (visual odometry: what the action-impact encoder reads off r);
//! - `semantic`: which of the 12 ObjectNav categories show in each cell of
//!   a G×G grid over the frame (`semantic_grid`, default 2: its quarters),
//!   from r_t alone (what the object is and roughly where: the paper's CLIP
//!   features know objects, depth does not), as binary cross-entropy on
//!   logits (`super::semantic`); validation also scores how well the head
//!   tells each category is in the frame at all (ROC AUC). With
//!   `semantic_near`, one more cell per category: a pixel of it within that
//!   depth (for ObjectNav's `End`: visible and within reach);
//! - `free_space`: metres of free floor, up to 3 m, along five headings
//!   across the frame (−30°, −15°, 0°, 15°, 30°; the shards' `free_space`
//!   column, from the navigation grid), ÷ 3 m, from r_t alone: what the
//!   reactive teachers read before they walk or turn. Validation also
//!   scores "blocked ahead" (under 0.75 m free at 0°, where they stop
//!   walking) by ROC AUC on the 0° output.
//!
//! Each target's loss is its error (MSE; BCE for `semantic`) divided by
//! the error of predicting its training mean, so 1 means "learned nothing"
//! whatever the units, and the loss is their sum. Validation reports the
//! same ratio per target.
//!
//! `probe`: the CNN of a finished encoder is loaded and kept frozen, and
//! only the heads train — a linear probe (an MLP for egomotion) of what
//! the features a frozen policy sees already carry.
//!
//! `refit`: the same frozen CNN, the semantic head started from the
//! encoder's detector and trained on new frames (say, the states a
//! student visits), and a whole encoder written: that CNN bit for bit and
//! the new detector. A policy trained on the old encoder's features reads
//! the same features, and only the detector's cells in its goal change.

mod config;
mod net;
mod validation;

pub use config::{EncoderPretrainConfig, Target};
use net::{losses, to_batch, window_config, PretextNet};
use validation::{baseline_of, baselines, evaluate, write_events, Baselines};
pub use validation::{EvalRecord, Score};

pub use super::grids::{depth_grid, semantic_grid, CATEGORIES, SEMANTIC_GRID};
use super::{EncoderCard, FORMAT_VERSION};
use crate::checkpoint;
use crate::nn::{self};
use crate::optim::Adam;
use crate::run_dir::{RunDir, Stage};
use anyhow::{bail, Context, Result};
use candle_core::Tensor;
use dataset::reader::{DatasetReader, WindowBatch};
use serde::{Deserialize, Serialize};
use std::path::Path;

#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct EncoderPretrainSummary {
    pub config: EncoderPretrainConfig,
    pub steps: usize,
    pub wall_seconds: f64,
    pub last: Option<EvalRecord>,
    pub card: EncoderCard,
    /// A refit: the val scores of the detector it started from, on this
    /// run's val frames (what the refit bought is `last` against these).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub start_val: Option<Vec<Score>>,
    /// Revision, host, threads and command line of this process.
    #[serde(default)]
    pub provenance: Option<dataset::provenance::Provenance>,
}

const NET: &str = "net.safetensors";
const OPTIMIZER: &str = "optimizer.safetensors";

#[derive(Serialize, Deserialize)]
struct State {
    step: usize,
    config: EncoderPretrainConfig,
    baselines: Baselines,
    /// Training wall time up to `step`, over every session.
    wall_seconds: f64,
}

impl checkpoint::StageState for State {
    type Config = EncoderPretrainConfig;
    fn step(&self) -> usize {
        self.step
    }
    fn config_with_steps(&self, steps: usize) -> EncoderPretrainConfig {
        EncoderPretrainConfig {
            steps,
            ..self.config.clone()
        }
    }
}

/// Trains (resuming from `out/checkpoint` when it holds a run of the same
/// settings), then writes `out/encoder.safetensors`, `out/encoder.json`,
/// `out/MODEL_CARD.md`, `out/metrics.jsonl` and `out/summary.json`.
/// `command` is recorded in the model card. A probe (`cfg.probe`) writes
/// only `metrics.jsonl`, `summary.json` and its checkpoint.
pub fn pretrain_encoder(
    cfg: &EncoderPretrainConfig,
    command: &str,
    progress: bool,
) -> Result<EncoderPretrainSummary> {
    cfg.validate()?;
    let mut cfg = cfg.clone();
    let probed = match cfg.frozen_from().cloned() {
        Some(dir) => {
            let card = super::read_card(&dir)?;
            cfg.conv_channels = card.conv_channels;
            cfg.conv_geometry = card.conv_geometry;
            cfg.features = card.features;
            if cfg.refit.is_some() {
                check_refit(&dir, &card, &cfg)?;
            }
            Some(card)
        }
        None => None,
    };
    let cfg = &cfg;
    let dev = crate::device::current();
    let train = DatasetReader::open(&cfg.data)?;
    let val = DatasetReader::open(&cfg.val)?;
    let frames = train.frames();
    let vf = val.frames();
    if (vf.width, vf.height) != (frames.width, frames.height) {
        bail!(
            "--val {}: frames are {}x{} but --data's are {}x{}",
            val.dir().display(),
            vf.width,
            vf.height,
            frames.width,
            frames.height
        );
    }
    let mut card = EncoderCard {
        format_version: FORMAT_VERSION,
        width: frames.width as usize,
        height: frames.height as usize,
        conv_channels: cfg.conv_channels,
        conv_geometry: cfg.conv_geometry,
        features: cfg.features,
        targets: cfg.targets.clone(),
        steps: cfg.steps,
        seed: cfg.seed,
        data: cfg.data.clone(),
        val: cfg.val.clone(),
        val_scores: vec![],
        detector_cells: if cfg.has(Target::Semantic) {
            cfg.semantic_cells()
        } else {
            0
        },
        semantic_near: cfg.semantic_near,
        camera: Some(train.manifest().config.camera),
        refit_of: match (&cfg.refit, &probed) {
            (Some(_), Some(p)) => Some(Box::new(p.clone())),
            _ => None,
        },
    };
    card.cnn_config()
        .validate()
        .map_err(|e| anyhow::anyhow!("{}: {e}", cfg.data.display()))?;
    if let (Some(p), Some(dir)) = (&probed, cfg.frozen_from()) {
        if (p.width, p.height) != (card.width, card.height) {
            bail!(
                "--{} {}: the encoder reads {}x{} frames but --data {} holds {}x{}",
                if cfg.refit.is_some() {
                    "refit"
                } else {
                    "probe"
                },
                dir.display(),
                p.width,
                p.height,
                cfg.data.display(),
                card.width,
                card.height
            );
        }
    }
    // A refit's card keeps its CNN, so its frames must be that CNN's view
    // (a probe may read any camera's frames: that is what it measures).
    if let (Some(p), Some(dir)) = (&probed, &cfg.refit) {
        let whose = format!("--data {}'s camera", cfg.data.display());
        p.check_camera(dir, &train.manifest().config.camera, &whose)?;
    }
    std::fs::create_dir_all(&cfg.out).with_context(|| format!("creating {}", cfg.out.display()))?;
    let (mut varmap, vb) = nn::seeded_var_builder(cfg.seed, &dev);
    let net = PretextNet::new(vb, cfg, &card)?;
    let mut opt = match cfg.frozen_from() {
        Some(dir) => {
            super::load_into(dir, &varmap, &dev)?;
            if cfg.refit.is_some() {
                super::load_detector_into(dir, &varmap, &dev, "semantic_head.")?;
            }
            Adam::new_filtered(&varmap, cfg.lr, |name| !name.starts_with("visual."))?
        }
        None => Adam::new(&varmap, cfg.lr)?,
    };
    // The starting detector's scores, before a resume loads trained heads.
    let start_val = match &cfg.refit {
        Some(_) => Some(evaluate(&net, &val, cfg, &baselines(&train, cfg)?, &dev)?),
        None => None,
    };
    let ckpt = RunDir::new(&cfg.out).checkpoint();
    let (start, base, wall0) =
        match checkpoint::resume_stage::<State>(&ckpt, cfg, cfg.steps, "pretraining")? {
            Some((dir, st)) => {
                let w = dir.join(NET);
                varmap
                    .load(&w)
                    .with_context(|| format!("loading {}", w.display()))?;
                opt.load(&dir.join(OPTIMIZER))?;
                log::info!("resuming {} at step {}", cfg.out.display(), st.step);
                (st.step, st.baselines, st.wall_seconds)
            }
            None => (0, baselines(&train, cfg)?, 0.0),
        };
    let vars = opt.vars();
    let mut guard = nn::SkipNonFinite::default();
    // Records past the checkpoint (a kill after logging) are dropped.
    let metrics_path = RunDir::new(&cfg.out).metrics();
    let mut records: Vec<EvalRecord> = crate::jsonl::read_records(&metrics_path)?;
    records.retain(|r| r.step <= start);
    crate::jsonl::write_records(&metrics_path, &records)?;
    write_events(&cfg.out, &records)?;

    let bar = if progress {
        indicatif::ProgressBar::new(cfg.steps as u64)
    } else {
        indicatif::ProgressBar::hidden()
    };
    bar.set_style(
        indicatif::ProgressStyle::with_template(
            "pretrain-encoder {bar:30} {pos}/{len} {msg} {per_sec} eta {eta}",
        )
        .unwrap(),
    );
    bar.set_position(start as u64);
    let started = std::time::Instant::now();
    // The batch stream depends only on the seed and the step, so a resumed
    // run skips exactly the batches it trained on.
    let stream = |pass: u64| train.windows(&window_config(cfg, cfg.seed ^ (pass << 20), true));
    let mut pass = 0u64;
    let mut windows = stream(pass)?;
    let next_batch =
        |windows: &mut dataset::reader::Windows, pass: &mut u64| -> Result<WindowBatch> {
            match windows.next() {
                Some(w) => w,
                None => {
                    *pass += 1;
                    *windows = stream(*pass)?;
                    windows.next().with_context(|| {
                        format!(
                            "{}: no training windows of {} steps",
                            cfg.data.display(),
                            cfg.window
                        )
                    })?
                }
            }
        };
    for _ in 0..start {
        next_batch(&mut windows, &mut pass)?;
    }
    let mut recent = Vec::new();
    for step in start..cfg.steps {
        let batch = to_batch(&next_batch(&mut windows, &mut pass)?, cfg, &dev)?;
        let mut loss = None::<Tensor>;
        for (t, l) in losses(&net, &batch)? {
            let l = (l / baseline_of(&base, t))?;
            loss = Some(match loss {
                Some(acc) => (acc + l)?,
                None => l,
            });
        }
        let loss = loss.context("no target gave a loss")?;
        let value = loss.to_scalar::<f32>()? as f64;
        let grads = loss.backward()?;
        let norm = nn::grad_norm(&grads, &vars)?;
        let take = guard.check(
            &format!("step {}", step + 1),
            &[("loss", value), ("gradient norm", norm)],
            || format!("the last good checkpoint is in {}", ckpt.display()),
        )?;
        if take {
            opt.step_clipped(&grads, norm, cfg.grad_clip)?;
            recent.push(value);
        }
        bar.inc(1);
        bar.set_message(format!("loss {value:.3}"));
        let done = step + 1;
        if done % cfg.eval_every == 0 || done == cfg.steps {
            let rec = EvalRecord {
                step: done,
                train_loss: recent.iter().sum::<f64>() / recent.len().max(1) as f64,
                val: evaluate(&net, &val, cfg, &base, &dev)?,
                wall_seconds: wall0 + started.elapsed().as_secs_f64(),
            };
            recent.clear();
            let st = State {
                step: done,
                config: cfg.clone(),
                baselines: base.clone(),
                wall_seconds: rec.wall_seconds,
            };
            records.push(rec);
            crate::jsonl::write_records(&metrics_path, &records)?;
            write_events(&cfg.out, &records)?;
            checkpoint::save_stage(&ckpt, &st, |tmp| {
                varmap.save(tmp.join(NET))?;
                opt.save(&tmp.join(OPTIMIZER))
            })?;
        }
    }
    bar.finish();
    let last = records.last().cloned();
    card.val_scores = last.as_ref().map(|r| r.val.clone()).unwrap_or_default();
    card.steps = cfg.steps;
    let wall = records.last().map_or(0.0, |r| r.wall_seconds);
    if cfg.probe.is_none() {
        save_encoder(
            &cfg.out,
            &varmap,
            &card,
            &records,
            start_val.as_deref(),
            command,
        )?;
    }
    let summary = EncoderPretrainSummary {
        config: cfg.clone(),
        steps: cfg.steps,
        wall_seconds: wall,
        last,
        card,
        start_val,
        provenance: Some(dataset::provenance::Provenance::here(None)),
    };
    render::atomic::write_json_atomic(&RunDir::new(&cfg.out).summary(Stage::Offline), &summary)?;
    Ok(summary)
}

/// A refit's detector must have the shape of the one it starts from.
fn check_refit(dir: &Path, card: &EncoderCard, cfg: &EncoderPretrainConfig) -> Result<()> {
    if card.detector_cells == 0 {
        bail!(
            "--refit {}: the encoder has no detector (it was not trained with semantic)",
            dir.display()
        );
    }
    if (card.detector_cells, card.semantic_near) != (cfg.semantic_cells(), cfg.semantic_near) {
        let near = card.semantic_near.is_some() as usize;
        let g = ((card.detector_cells - near) as f64).sqrt().round() as usize;
        bail!(
            "--refit {}: its detector has a {g}x{g} grid{}; pass --semantic-grid {g}{}",
            dir.display(),
            card.semantic_near
                .map_or(String::new(), |m| format!(" and a near cell at {m} m")),
            card.semantic_near
                .map_or(String::new(), |m| format!(" --semantic-near {m}"))
        );
    }
    Ok(())
}

/// Writes the CNN (`visual.` stripped) and the semantic head (as
/// `detector.`), its card and the model card.
fn save_encoder(
    out: &Path,
    varmap: &candle_nn::VarMap,
    card: &EncoderCard,
    records: &[EvalRecord],
    start_val: Option<&[Score]>,
    command: &str,
) -> Result<()> {
    let cnn: std::collections::HashMap<String, Tensor> = varmap
        .data()
        .lock()
        .unwrap()
        .iter()
        .filter_map(|(k, v)| {
            let name = match k.strip_prefix("semantic_head.") {
                Some(p) => Some(format!("{}{p}", super::DETECTOR)),
                None => k.strip_prefix("visual.").map(str::to_string),
            };
            name.map(|n| (n, v.as_tensor().clone()))
        })
        .collect();
    let weights = out.join(super::WEIGHTS);
    render::atomic::write_atomic_with(&weights, |tmp| {
        Ok(candle_core::safetensors::save(&cnn, tmp)?)
    })?;
    let md = super::model_card::model_card(
        card,
        records,
        start_val,
        command,
        cnn.values().map(|t| t.elem_count()).sum(),
    );
    render::atomic::write_atomic(&out.join(super::MODEL_CARD), md.as_bytes())?;
    // The card last: its presence says the encoder is whole.
    render::atomic::write_json_atomic(&out.join(super::CARD), card)
}
