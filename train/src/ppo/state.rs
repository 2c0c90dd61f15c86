//! A training run's checkpoint: weights and model description, Adam's
//! moments, the RNG position, the envs' snapshot and the recurrent state,
//! written into a fresh folder that replaces the previous one by rename —
//! so a killed run always leaves one whole checkpoint.

use super::envs::EnvSnapshot;
use super::TrainConfig;
use crate::checkpoint::{self, CheckpointMeta};
use crate::optim::Adam;
use crate::policy::RecState;
use crate::run_dir::RunDir;
use anyhow::{bail, Context, Result};
use candle_core::Device;
use candle_nn::VarMap;
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};

const STATE: &str = "train_state.json";
const OPTIMIZER: &str = "optimizer.safetensors";
const RECURRENT: &str = "recurrent.safetensors";

#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct TrainState {
    /// Updates done.
    pub update: u64,
    pub env_steps: u64,
    /// The action-sampling RNG's position (ChaCha word position).
    pub rng_word_pos: u128,
    pub envs: EnvSnapshot,
    /// Where the next step starts episodes (`[N]`).
    pub next_start: Vec<f32>,
    /// The config the run was started with (a resume must match it).
    pub config: TrainConfig,
}

/// Where a checkpoint folder keeps Adam's state.
pub fn optimizer_path(checkpoint: &Path) -> PathBuf {
    checkpoint.join(OPTIMIZER)
}

/// Writes everything into `run/checkpoint.tmp`, then swaps it in.
pub fn save(
    run: &Path,
    varmap: &VarMap,
    meta: &CheckpointMeta,
    env: &crate::envcfg::EnvConfig,
    opt: &Adam,
    rec: &RecState,
    state: &TrainState,
) -> Result<()> {
    render::atomic::write_dir_atomic(&RunDir::new(run).checkpoint(), |tmp| {
        checkpoint::save(tmp, varmap, meta)?;
        env.save(tmp)?;
        opt.save(&tmp.join(OPTIMIZER))?;
        let tensors: std::collections::HashMap<String, candle_core::Tensor> = rec
            .tensors()
            .into_iter()
            .map(|(k, v)| (k.to_string(), v))
            .collect();
        candle_core::safetensors::save(&tensors, tmp.join(RECURRENT))?;
        render::atomic::write_json_atomic(&tmp.join(STATE), state)
    })
}

/// Copies `run`'s checkpoint to `checkpoints/step_<env_steps>/`, through a
/// `.tmp` folder and a rename, so a kill never leaves a partial copy under
/// the final name.
pub fn keep(run: &Path, env_steps: u64) -> Result<PathBuf> {
    let dest = RunDir::new(run).kept(env_steps);
    let src = RunDir::new(run).checkpoint();
    // A run resumed from before an earlier copy passes the same step again:
    // the folder swap replaces that copy.
    render::atomic::write_dir_atomic(&dest, |tmp| {
        for entry in
            std::fs::read_dir(&src).with_context(|| format!("reading {}", src.display()))?
        {
            let entry = entry?;
            std::fs::copy(entry.path(), tmp.join(entry.file_name()))
                .with_context(|| format!("copying {}", entry.path().display()))?;
        }
        Ok(())
    })?;
    Ok(dest)
}

/// The whole checkpoint of `run`, if it has one (a swap cut short by a
/// kill leaves `checkpoint.old`, which is then used).
pub fn find(run: &Path) -> Option<PathBuf> {
    checkpoint::find_whole(&RunDir::new(run).checkpoint(), STATE)
}

/// Where a run of `cfg` in `out` starts: its checkpoint when resuming
/// (loaded into `varmap` and `opt`; only the length may differ from the
/// config it was started with), else fresh weights, initialised from
/// `init` and the frozen frame encoder, with `init`'s Adam moments when
/// `init_optimizer`.
#[allow(clippy::too_many_arguments)] // the start's inputs, each used once
pub fn start(
    cfg: &TrainConfig,
    out: &Path,
    resume: bool,
    init: Option<&Path>,
    init_optimizer: bool,
    num_updates: u64,
    varmap: &mut VarMap,
    opt: &mut Adam,
    dev: &Device,
) -> Result<Option<Restored>> {
    match (find(out), resume) {
        (Some(dir), true) => {
            let r = load(&dir, &cfg.model, varmap, opt, dev)?;
            let started = &r.state.config;
            // Only the length may differ (a larger `total_steps` extends the
            // run), and which checkpoints are kept, which changes no update.
            let length_only = TrainConfig {
                total_steps: cfg.total_steps,
                keep_checkpoint_every_steps: cfg.keep_checkpoint_every_steps,
                ..started.clone()
            } == *cfg;
            if !length_only {
                bail!(
                    "{}: the run was started with another config; resume with the same one or use a new --out",
                    dir.display()
                );
            }
            if cfg.total_steps < started.total_steps {
                bail!(
                    "{}: the run was started for total_steps = {}; resume it with at least that many, or use a new --out",
                    dir.display(),
                    started.total_steps
                );
            }
            let u = r.state.update;
            if cfg.total_steps > started.total_steps {
                log::info!(
                    "extending {} from {} to {} steps: the linear learning-rate decay restarts from update {u} of {num_updates}",
                    out.display(),
                    started.total_steps,
                    cfg.total_steps
                );
            }
            Ok(Some(r))
        }
        (Some(dir), false) => bail!(
            "{} already holds a run; pass --resume to continue it or choose a new --out",
            dir.display()
        ),
        (None, _) => {
            if let Some(init) = init {
                let n = crate::checkpoint::load_matching(init, varmap, dev)?;
                log::info!("initialised {n} parameters from {}", init.display());
            }
            // The pretrained CNN last, so it is the card's whatever --init held.
            if let Some(e) = &cfg.encoder {
                let n = crate::encoder::load_into(&e.path, varmap, dev)?;
                log::info!(
                    "loaded the {n} tensors of the frame encoder {}",
                    e.path.display()
                );
            }
            if init_optimizer {
                let Some(init) = init else {
                    bail!("--init-optimizer needs --init (the run whose optimiser to continue)");
                };
                opt.load(&optimizer_path(init)).context(
                    "--init-optimizer: the init's Adam state must cover every trained parameter (a run of the same model); without the flag Adam starts fresh",
                )?;
                log::info!(
                    "continuing Adam's moments of {} at its step {}",
                    init.display(),
                    opt.step
                );
            }
            Ok(None)
        }
    }
}

pub struct Restored {
    pub state: TrainState,
    pub rec: RecState,
}

/// Loads weights into `varmap`, Adam's state into `opt`, and returns the rest.
pub fn load(
    dir: &Path,
    model: &str,
    varmap: &mut VarMap,
    opt: &mut Adam,
    dev: &Device,
) -> Result<Restored> {
    checkpoint::read_meta(dir, model)?;
    checkpoint::load_weights(dir, varmap)?;
    opt.load(&optimizer_path(dir))?;
    let p = dir.join(STATE);
    let bytes = std::fs::read(&p).with_context(|| format!("reading {}", p.display()))?;
    let state: TrainState =
        serde_json::from_slice(&bytes).with_context(|| format!("{}", p.display()))?;
    let rp = dir.join(RECURRENT);
    let map = candle_core::safetensors::load(&rp, dev)
        .with_context(|| format!("loading {}", rp.display()))?;
    let Some(rec) = RecState::from_tensors(&map) else {
        bail!("{}: a recurrent-state tensor is missing", rp.display());
    };
    Ok(Restored { state, rec })
}
