//! Checkpoints: weights as safetensors plus a JSON file that fully
//! rebuilds the model (its name and `ModelConfig`), both written atomically.

use crate::models::ModelConfig;
use anyhow::{bail, Context, Result};
use candle_nn::VarMap;
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};

pub const FORMAT_VERSION: u32 = 1;

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct CheckpointMeta {
    pub format_version: u32,
    /// "aap", "embclip", ... — the model the weights belong to.
    pub model: String,
    pub config: ModelConfig,
    /// Optimiser steps taken when it was written.
    pub step: u64,
}

/// `dir/model.safetensors` and `dir/model.json`.
pub fn paths(dir: &Path) -> (PathBuf, PathBuf) {
    (dir.join("model.safetensors"), dir.join("model.json"))
}

pub fn save(dir: &Path, varmap: &VarMap, meta: &CheckpointMeta) -> Result<()> {
    std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    let (weights, json) = paths(dir);
    render::atomic::write_atomic_with(&weights, |tmp| {
        varmap
            .save(tmp)
            .with_context(|| format!("writing {}", tmp.display()))
    })?;
    render::atomic::write_atomic(&json, &serde_json::to_vec_pretty(meta)?)
}

/// `dir`, or the `dir.old` a cut-short folder swap left, whichever holds the
/// file `marker` (written last into a folder before it is swapped in).
pub fn find_whole(dir: &Path, marker: &str) -> Option<PathBuf> {
    [dir.to_path_buf(), dir.with_extension("old")]
        .into_iter()
        .find(|d| d.join(marker).exists())
}

/// Written last into an offline stage's checkpoint folder (`aap bc`, `aap
/// pretrain`, `aap pretrain-encoder`): its presence marks the folder whole.
pub const STAGE_STATE: &str = "state.json";

/// An offline stage's `state.json`: the step it reached and the settings it ran with.
pub trait StageState: serde::de::DeserializeOwned {
    type Config: PartialEq;
    fn step(&self) -> usize;
    /// The saved settings with the step budget set to `steps` (the one
    /// setting a resume may change).
    fn config_with_steps(&self, steps: usize) -> Self::Config;
}

/// A stage config whose step budget is the one setting a resume may change.
pub trait StepBudget: Clone {
    fn with_steps(&self, steps: usize) -> Self;
}

/// The `state.json` of a stage that keeps nothing but its progress (`aap
/// bc`, `aap pretrain`).
#[derive(Serialize, serde::Deserialize)]
pub struct StageProgress<C> {
    pub step: usize,
    pub config: C,
    /// Steps skipped for a non-finite loss or gradient, so far.
    pub skipped_steps: usize,
    /// Training wall time up to `step`, over every session.
    pub wall_seconds: f64,
}

impl<C: StepBudget + PartialEq + serde::de::DeserializeOwned> StageState for StageProgress<C> {
    type Config = C;
    fn step(&self) -> usize {
        self.step
    }
    fn config_with_steps(&self, steps: usize) -> C {
        self.config.with_steps(steps)
    }
}

/// The whole checkpoint folder of an offline stage under `ckpt` and its
/// state, or None for a fresh start. A run with settings other than `cfg`
/// (whose step budget is `steps`), or asked for fewer steps than it has
/// done, is refused naming the file.
pub fn resume_stage<S: StageState>(
    ckpt: &Path,
    cfg: &S::Config,
    steps: usize,
    what: &str,
) -> Result<Option<(PathBuf, S)>> {
    let Some(dir) = find_whole(ckpt, STAGE_STATE) else {
        return Ok(None);
    };
    let p = dir.join(STAGE_STATE);
    let bytes = std::fs::read(&p).with_context(|| format!("reading {}", p.display()))?;
    let st: S = serde_json::from_slice(&bytes)
        .with_context(|| format!("{}: not a {what} state", p.display()))?;
    if st.config_with_steps(steps) != *cfg {
        bail!(
            "{}: the run was started with other settings; rerun with the same ones (only --steps may grow) or use a new --out",
            p.display()
        );
    }
    if steps < st.step() {
        bail!(
            "{}: the run is at step {} already; --steps must be at least that",
            p.display(),
            st.step()
        );
    }
    Ok(Some((dir, st)))
}

/// Writes an offline stage's checkpoint: `fill` writes the files into a
/// fresh temp folder, `state` goes in last, and the folder replaces `ckpt`
/// by renames (`render::atomic::write_dir_atomic`).
pub fn save_stage<S: Serialize>(
    ckpt: &Path,
    state: &S,
    fill: impl FnOnce(&Path) -> Result<()>,
) -> Result<()> {
    render::atomic::write_dir_atomic(ckpt, |tmp| {
        fill(tmp)?;
        render::atomic::write_json_atomic(&tmp.join(STAGE_STATE), state)
    })
}

/// Reads the metadata and refuses a checkpoint of another model or format.
pub fn read_meta(dir: &Path, expected_model: &str) -> Result<CheckpointMeta> {
    let (_, json) = paths(dir);
    let bytes = std::fs::read(&json).with_context(|| format!("reading {}", json.display()))?;
    let meta: CheckpointMeta = serde_json::from_slice(&bytes)
        .with_context(|| format!("{}: not a checkpoint description", json.display()))?;
    if meta.format_version != FORMAT_VERSION {
        bail!(
            "{}: format_version {} but this build reads {FORMAT_VERSION}",
            json.display(),
            meta.format_version
        );
    }
    if meta.model != expected_model {
        bail!(
            "{}: a checkpoint of model {:?}, not {expected_model:?}",
            json.display(),
            meta.model
        );
    }
    meta.config
        .validate()
        .map_err(|e| anyhow::anyhow!("{}: {e}", json.display()))?;
    Ok(meta)
}

/// Loads weights into a `VarMap` whose variables the model already created.
pub fn load_weights(dir: &Path, varmap: &mut VarMap) -> Result<()> {
    let (weights, _) = paths(dir);
    varmap
        .load(&weights)
        .with_context(|| format!("loading {}", weights.display()))
}

/// A model rebuilt from a checkpoint folder: its description and weights.
pub struct LoadedPolicy {
    pub meta: CheckpointMeta,
    pub policy: Box<dyn crate::policy::Policy>,
    pub varmap: VarMap,
}

/// Rebuilds whichever model `dir` holds (its `model.json` names it) and
/// loads its weights.
pub fn load_policy(dir: &Path, dev: &candle_core::Device) -> Result<LoadedPolicy> {
    let (_, json) = paths(dir);
    let bytes = std::fs::read(&json).with_context(|| format!("reading {}", json.display()))?;
    let name: serde_json::Value = serde_json::from_slice(&bytes)
        .with_context(|| format!("{}: not a checkpoint description", json.display()))?;
    let model = name
        .get("model")
        .and_then(|m| m.as_str())
        .with_context(|| format!("{}: field `model` is missing", json.display()))?
        .to_string();
    let meta = read_meta(dir, &model)?;
    let mut varmap = VarMap::new();
    let vb = candle_nn::VarBuilder::from_varmap(&varmap, candle_core::DType::F32, dev);
    let policy = crate::models::build(&meta.model, vb, &meta.config)
        .map_err(|e| anyhow::anyhow!("{}: {e}", json.display()))?;
    load_weights(dir, &mut varmap)?;
    Ok(LoadedPolicy {
        meta,
        policy,
        varmap,
    })
}

/// Loads every parameter of `dir`'s weights whose name and shape match a
/// variable of `varmap`; fails if none does.
pub fn load_matching(
    dir: &Path,
    varmap: &candle_nn::VarMap,
    dev: &candle_core::Device,
) -> Result<usize> {
    let (weights, _) = crate::checkpoint::paths(dir);
    let saved = candle_core::safetensors::load(&weights, dev)
        .with_context(|| format!("--init: loading {}", weights.display()))?;
    let data = varmap.data().lock().unwrap();
    let mut n = 0;
    for (name, var) in data.iter() {
        if let Some(t) = saved.get(name) {
            if t.dims() == var.dims() {
                var.set(t)?;
                n += 1;
            }
        }
    }
    if n == 0 {
        bail!(
            "--init {}: no parameter matches this model by name and shape",
            weights.display()
        );
    }
    Ok(n)
}
