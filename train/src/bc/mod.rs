//! `aap bc`: behaviour cloning from the drift-aware oracle, offline, over
//! dataset shards — the first supervised stage of the visual recipe (then
//! `aap train` with `imitation_coef`: the oracle relabels the student's own
//! states online, DAgger-style, while PPO and the forward loss train).
//!
//! Every model trains the same way. Recorded episodes are played back in
//! `batch` slots, whole and back to back, `segment` steps at a time, the
//! recurrent state carried from one segment to the next as PPO carries it
//! across rollouts (`stream`); each segment is replayed through
//! `Policy::evaluate_sequence`, conditioned on the actions the behaviour
//! really took (ε-random at times, so recoveries are in the data), with the
//! loss
//! `CE(π(·|s_t), a*_t) + c_v ½ (V(s_t) − G_t)² + α L_forward(Δs_t)`, a*_t the
//! oracle's action at the recorded state (the shards' `oracle_action`) and
//! G_t the recorded discounted return, so PPO starts with a critic of the
//! policy it fine-tunes instead of a random one. The student never reads
//! the drift (RMA's first stage excepted: the drift is its privileged
//! input, as in PPO). Validation on another dataset (val houses): the
//! cross-entropy and the agreement with the oracle.

use crate::checkpoint::{self, CheckpointMeta};
use crate::envcfg::EnvConfig;
use crate::models::{self, GoalKind, InputKind, ModelConfig};
use crate::optim::Adam;
use crate::policy::{Policy, RecState};
use crate::run_dir::{RunDir, Stage};
use anyhow::{bail, Context, Result};
use batch::{advance, loss, to_batch};
use candle_core::{Device, Tensor};
use dataset::reader::DatasetReader;
use serde::{Deserialize, Serialize};
use std::path::PathBuf;
use stream::{MixedStream, Slots};

mod batch;
mod stream;
pub mod student;

/// Every setting of a run; a resume must match it (but `steps` may grow).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct BcConfig {
    /// Training datasets (training houses and drifts, with
    /// `oracle_action`): the oracle's own episodes and DAgger rounds', mixed
    /// episode by episode in proportion to their sizes.
    pub data: Vec<PathBuf>,
    /// Validation dataset (val houses).
    pub val: PathBuf,
    /// Output folder: `checkpoint/`, `metrics.jsonl` and `summary.json`.
    pub out: PathBuf,
    /// A checkpoint whose weights start the run (an earlier round's clone),
    /// instead of the seed's initialisation; the frame encoder is loaded
    /// after it all the same.
    pub init: Option<PathBuf>,
    /// With `init`: continue its Adam moments too.
    pub init_optimizer: bool,
    /// The model (`models::MODEL_NAMES`) and its sizes.
    pub model: String,
    /// The model's sizes and inputs (visual frames, PointNav goal).
    pub model_config: ModelConfig,
    /// The pretrained frame encoder loaded at the start (`[encoder] path`).
    pub encoder: Option<PathBuf>,
    /// The environment the policy is for, saved as the checkpoint's
    /// `env.json` so `aap eval` runs it as it is.
    pub env: EnvConfig,
    /// Optimiser steps.
    pub steps: usize,
    /// Episodes played back side by side (PPO's envs).
    pub batch: usize,
    /// Steps per segment (the BPTT length, PPO's rollout).
    pub segment: usize,
    /// Adam learning rate, > 0.
    pub lr: f64,
    /// Gradients are scaled to at most this global norm.
    pub grad_clip: f64,
    /// α of the forward loss (models with a forward head).
    pub forward_coef: f64,
    /// Weight of the value head's regression to the recorded discounted
    /// returns, so PPO starts with a critic of the cloned policy.
    pub value_coef: f64,
    /// γ of those returns (PPO's).
    pub gamma: f64,
    /// Seeds the initial weights and the order and mix of the training episodes.
    pub seed: u64,
    /// Validate and checkpoint every this many steps (and at the end).
    pub eval_every: usize,
    /// Batches per validation.
    pub val_batches: usize,
}

impl BcConfig {
    pub fn validate(&self) -> Result<()> {
        if !models::MODEL_NAMES.contains(&self.model.as_str()) {
            bail!(
                "model {:?} is unknown; known: {}",
                self.model,
                models::MODEL_NAMES.join(", ")
            );
        }
        for (name, v) in [
            ("steps", self.steps),
            ("batch", self.batch),
            ("segment", self.segment),
            ("eval_every", self.eval_every),
            ("val_batches", self.val_batches),
        ] {
            if v == 0 {
                bail!("{name} must be at least 1");
            }
        }
        for (name, v) in [("lr", self.lr), ("grad_clip", self.grad_clip)] {
            if !(v.is_finite() && v > 0.0) {
                bail!("{name} must be finite and > 0, got {v}");
            }
        }
        for (name, v) in [
            ("forward_coef", self.forward_coef),
            ("value_coef", self.value_coef),
        ] {
            if !(v.is_finite() && v >= 0.0) {
                bail!("{name} must be finite and ≥ 0, got {v}");
            }
        }
        if !(self.gamma.is_finite() && (0.0..=1.0).contains(&self.gamma)) {
            bail!("gamma must be in [0, 1], got {}", self.gamma);
        }
        if self.data.is_empty() {
            bail!("aap bc needs at least one training dataset (--data)");
        }
        if self.init_optimizer && self.init.is_none() {
            bail!("--init-optimizer needs --init (the run whose optimiser to continue)");
        }
        if !matches!(self.model_config.input, InputKind::Visual { .. }) {
            bail!("aap bc trains visual models (datasets hold frames); this model reads state vectors");
        }
        if matches!(self.model_config.goal, GoalKind::None) {
            bail!("aap bc feeds the goal of the dataset's task (GPS+compass or an ObjectNav target); this model takes none");
        }
        Ok(())
    }
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct BcScore {
    /// Mean −log π(a*|s) over the validation steps (uniform over 16: 2.77).
    pub cross_entropy: f64,
    /// Share of steps where the policy's most likely action is the oracle's.
    pub agreement: f64,
    /// Mean squared error of the value head against the discounted returns.
    pub value_mse: f64,
}

#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct BcRecord {
    pub step: usize,
    /// Mean training loss since the last record.
    pub train_loss: f64,
    pub val: BcScore,
    /// Steps whose gradient was not finite and were skipped, so far.
    pub skipped_steps: usize,
    pub wall_seconds: f64,
}

#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct BcSummary {
    pub config: BcConfig,
    pub steps: usize,
    pub wall_seconds: f64,
    pub last: Option<BcRecord>,
    /// The checkpoint folder (`aap train --init`, `aap eval --checkpoint`).
    pub checkpoint: PathBuf,
    /// Revision, host, threads and command line of this process.
    #[serde(default)]
    pub provenance: Option<dataset::provenance::Provenance>,
}

/// Cross-entropy and agreement over the first `val_batches` segments of
/// the validation episodes, played back from fresh slots as in training.
fn evaluate(
    policy: &dyn Policy,
    val: &DatasetReader,
    cfg: &BcConfig,
    frame: (usize, usize),
    dev: &Device,
) -> Result<BcScore> {
    let mut stream = MixedStream::new(std::slice::from_ref(val), 12345, cfg.gamma as f32)?;
    let mut slots = Slots::new(cfg.batch);
    let mut state = policy.initial_state(cfg.batch)?;
    let (mut ce, mut vmse, mut agree) = (0f64, 0f64, 0usize);
    for _ in 0..cfg.val_batches {
        let batch = to_batch(
            policy,
            &slots.segment(&mut stream, cfg.segment)?,
            frame,
            cfg.model_config.goal,
            dev,
        )?;
        let (_, c, v, a) = loss(policy, &batch, &state, cfg)?;
        ce += c as f64;
        vmse += v as f64;
        agree += a;
        state = advance(policy, &batch, &state)?;
    }
    Ok(BcScore {
        cross_entropy: ce / cfg.val_batches as f64,
        value_mse: vmse / cfg.val_batches as f64,
        agreement: agree as f64 / (cfg.val_batches * cfg.batch * cfg.segment) as f64,
    })
}

const OPTIMIZER: &str = "optimizer.safetensors";
/// The slots' recurrent state after the last segment trained.
const RECURRENT: &str = "recurrent.safetensors";

impl checkpoint::StepBudget for BcConfig {
    fn with_steps(&self, steps: usize) -> BcConfig {
        BcConfig {
            steps,
            ..self.clone()
        }
    }
}

/// `checkpoint/state.json`: where a run is and the settings it runs with.
type State = checkpoint::StageProgress<BcConfig>;

/// Trains (resuming from `out/checkpoint` when it holds a run of the same
/// settings) and writes `out/checkpoint/` (a model checkpoint with
/// `env.json`), `out/metrics.jsonl` and `out/summary.json`.
pub fn behaviour_clone(cfg: &BcConfig, progress: bool) -> Result<BcSummary> {
    cfg.validate()?;
    let dev = crate::device::current();
    let train = cfg
        .data
        .iter()
        .map(|d| DatasetReader::open(d))
        .collect::<Result<Vec<_>>>()?;
    let val = DatasetReader::open(&cfg.val)?;
    let InputKind::Visual { width, height } = cfg.model_config.input else {
        unreachable!("validated");
    };
    let task = match cfg.model_config.goal {
        GoalKind::ObjectNav { .. } => render::sim::TaskKind::ObjectNav,
        _ => render::sim::TaskKind::PointNav,
    };
    for r in train.iter().chain([&val]) {
        let theirs = r.manifest().config.task;
        if theirs != task {
            bail!(
                "{}: manifest.json config.task is {theirs:?} but the training config's model plays {task:?} (its env.task)",
                r.dir().display()
            );
        }
        if let EnvConfig::Nav { camera, .. } = &cfg.env {
            if let Some((field, ours, theirs)) = camera.view_mismatch(&r.manifest().config.camera) {
                bail!(
                    "{}: manifest.json config.camera.{field} is {theirs} but the training \
                     config's env.camera.{field} is {ours}: its frames are another view",
                    r.dir().display()
                );
            }
        }
        let f = r.frames();
        if (f.width as usize, f.height as usize) != (width, height) {
            bail!(
                "{}: frames are {}x{} but the model takes {width}x{height}",
                r.dir().display(),
                f.width,
                f.height
            );
        }
    }
    std::fs::create_dir_all(&cfg.out).with_context(|| format!("creating {}", cfg.out.display()))?;
    let (mut varmap, vb) = crate::nn::seeded_var_builder(cfg.seed, &dev);
    let policy = models::build(&cfg.model, vb, &cfg.model_config)?;
    let mut opt = Adam::new_filtered(&varmap, cfg.lr, |n| {
        models::trains(policy.as_ref(), &cfg.model_config, n)
    })?;
    let ckpt = RunDir::new(&cfg.out).checkpoint();
    let (start, skipped, wall0, saved_state) =
        match checkpoint::resume_stage::<State>(&ckpt, cfg, cfg.steps, "behaviour-cloning")? {
            Some((dir, st)) => {
                checkpoint::load_weights(&dir, &mut varmap)?;
                opt.load(&dir.join(OPTIMIZER))?;
                let p = dir.join(RECURRENT);
                let tensors = candle_core::safetensors::load(&p, &dev)
                    .with_context(|| format!("loading {}", p.display()))?;
                let rec = RecState::from_tensors(&tensors).with_context(|| {
                    format!("{}: a recurrent-state tensor is missing", p.display())
                })?;
                log::info!("resuming {} at step {}", cfg.out.display(), st.step);
                (st.step, st.skipped_steps, st.wall_seconds, Some(rec))
            }
            None => {
                if let Some(init) = &cfg.init {
                    let n = checkpoint::load_matching(init, &varmap, &dev)?;
                    log::info!("initialised {n} parameters from {}", init.display());
                    if cfg.init_optimizer {
                        let p = init.join(OPTIMIZER);
                        opt.load(&p).with_context(|| {
                            format!(
                                "--init-optimizer: loading {} (a run of the same model)",
                                p.display()
                            )
                        })?;
                    }
                }
                if let Some(e) = &cfg.encoder {
                    let n = crate::encoder::load_into(e, &varmap, &dev)?;
                    log::info!("loaded {n} frame-encoder tensors from {}", e.display());
                }
                (0, 0, 0.0, None)
            }
        };
    let vars = opt.vars();
    let metrics_path = RunDir::new(&cfg.out).metrics();
    let mut records: Vec<BcRecord> = crate::jsonl::read_records(&metrics_path)?;
    records.retain(|r| r.step <= start);
    crate::jsonl::write_records(&metrics_path, &records)?;
    crate::tensorboard::rewrite_from_records(&cfg.out, "bc", &records, |r| {
        (r.step as u64, r.wall_seconds)
    })?;

    let bar = if progress {
        indicatif::ProgressBar::new(cfg.steps as u64)
    } else {
        indicatif::ProgressBar::hidden()
    };
    bar.set_style(
        indicatif::ProgressStyle::with_template(
            "bc {bar:30} {pos}/{len} {msg} {per_sec} eta {eta}",
        )
        .unwrap(),
    );
    bar.set_position(start as u64);
    let started = std::time::Instant::now();
    // The episode stream depends only on the seed, so a resumed run replays
    // the data of the segments it trained on (without the model) and goes on
    // from the recurrent state it saved.
    let frame = (width, height);
    let mut stream = MixedStream::new(&train, cfg.seed, cfg.gamma as f32)?;
    let mut slots = Slots::new(cfg.batch);
    for _ in 0..start {
        slots.segment(&mut stream, cfg.segment)?;
    }
    let mut state = match saved_state {
        Some(s) => s,
        None => policy.initial_state(cfg.batch)?,
    };
    let mut recent = Vec::new();
    let mut guard = crate::nn::SkipNonFinite::resumed(skipped);
    for step in start..cfg.steps {
        let batch = to_batch(
            policy.as_ref(),
            &slots.segment(&mut stream, cfg.segment)?,
            frame,
            cfg.model_config.goal,
            &dev,
        )?;
        let (total, ..) = loss(policy.as_ref(), &batch, &state, cfg)?;
        let value = total.to_scalar::<f32>()? as f64;
        let grads = total.backward()?;
        let norm = crate::nn::grad_norm(&grads, &vars)?;
        // The next segment starts where this one ended, under the weights
        // that acted in it (as a rollout's next state).
        let next_state = advance(policy.as_ref(), &batch, &state)?;
        let take = guard.check(
            &format!("step {}", step + 1),
            &[("loss", value), ("gradient norm", norm)],
            || format!("the last good checkpoint is in {}", ckpt.display()),
        )?;
        if take {
            opt.step_clipped(&grads, norm, cfg.grad_clip)?;
            recent.push(value);
        }
        state = next_state;
        bar.inc(1);
        bar.set_message(format!("loss {value:.3}"));
        let done = step + 1;
        if done % cfg.eval_every == 0 || done == cfg.steps {
            let rec = BcRecord {
                step: done,
                train_loss: recent.iter().sum::<f64>() / recent.len().max(1) as f64,
                val: evaluate(policy.as_ref(), &val, cfg, frame, &dev)?,
                skipped_steps: guard.skipped,
                wall_seconds: wall0 + started.elapsed().as_secs_f64(),
            };
            recent.clear();
            bar.println(format!(
                "step {done}: val cross-entropy {:.3}, agreement with the oracle {:.1}%",
                rec.val.cross_entropy,
                100.0 * rec.val.agreement
            ));
            let meta = CheckpointMeta {
                format_version: checkpoint::FORMAT_VERSION,
                model: cfg.model.clone(),
                config: cfg.model_config.clone(),
                step: done as u64,
            };
            let st = State {
                step: done,
                config: cfg.clone(),
                skipped_steps: guard.skipped,
                wall_seconds: rec.wall_seconds,
            };
            records.push(rec);
            crate::jsonl::write_records(&metrics_path, &records)?;
            crate::tensorboard::rewrite_from_records(&cfg.out, "bc", &records, |r| {
                (r.step as u64, r.wall_seconds)
            })?;
            checkpoint::save_stage(&ckpt, &st, |tmp| {
                checkpoint::save(tmp, &varmap, &meta)?;
                cfg.env.save(tmp)?;
                opt.save(&tmp.join(OPTIMIZER))?;
                let recurrent: std::collections::HashMap<String, Tensor> = state
                    .tensors()
                    .into_iter()
                    .map(|(k, v)| (k.to_string(), v))
                    .collect();
                candle_core::safetensors::save(&recurrent, tmp.join(RECURRENT))?;
                Ok(())
            })?;
        }
    }
    bar.finish();
    let last = records.last().cloned();
    let summary = BcSummary {
        config: cfg.clone(),
        steps: cfg.steps,
        wall_seconds: last.as_ref().map_or(0.0, |r| r.wall_seconds),
        last,
        checkpoint: ckpt,
        provenance: Some(dataset::provenance::Provenance::here(None)),
    };
    render::atomic::write_json_atomic(&RunDir::new(&cfg.out).summary(Stage::Offline), &summary)?;
    Ok(summary)
}
