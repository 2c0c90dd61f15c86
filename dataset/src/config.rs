//! `dataset.toml`: everything that determines a dataset. The shipped
//! default (`assets/configs/dataset.toml`) works with no edits.

use crate::schema::{FrameEncoding, FrameSpec};
use anyhow::{bail, Context, Result};
use render::sim::TaskKind;
use render::tasks::oracle::Teacher;
use render::tasks::sampler::DriftDist;
use render::Camera;
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};

/// The behaviour policy: the drift-aware shortest-path expert, mixed with
/// random actions and "probing" bursts that try every action, so Δs is
/// observed for all actions under many drifts.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct BehaviourConfig {
    /// Who acts and labels every row's `oracle_action`: `"oracle"` (the
    /// privileged shortest-path oracle, the default), `"explorer"`
    /// (ObjectNav: the exploring teacher, which acts only on what has been
    /// in view; PointNav: the oracle), `"wanderer"` (ObjectNav: the
    /// reactive search, which needs no map until the target shows) or
    /// `"scout"` (ObjectNav: the reactive search whose every turn the frame
    /// explains, with no coin).
    #[serde(skip_serializing_if = "is_oracle")]
    pub teacher: Teacher,
    /// Probability of a random (non-End) action instead of the expert's.
    pub epsilon: f32,
    /// Probability, per step, of starting a burst of `probe_len` random actions.
    pub probe_prob: f32,
    /// Random actions in each probing burst (default 3).
    pub probe_len: usize,
    /// Try every non-End action once (in random order) at the start of each episode.
    pub probe_all_at_start: bool,
    /// DAgger: a policy checkpoint whose own actions the episodes follow
    /// (where no probe or ε-random action is taken); the oracle still labels
    /// every step. Set by `aap dataset generate --student`.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub student: Option<PathBuf>,
    /// SHA-256 of the student's weights (`model.safetensors`), so the
    /// manifest says exactly which policy acted.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub student_sha256: Option<String>,
    /// With a student: the probability, per step, of the oracle's action
    /// instead of the student's (DAgger's β; 0 = the student alone).
    pub beta: f32,
}

/// Manifests of oracle-labelled datasets keep the bytes they had before
/// teachers could be chosen.
fn is_oracle(t: &Teacher) -> bool {
    *t == Teacher::Oracle
}

impl Default for BehaviourConfig {
    fn default() -> Self {
        BehaviourConfig {
            teacher: Teacher::Oracle,
            epsilon: 0.15,
            probe_prob: 0.03,
            probe_len: 3,
            probe_all_at_start: true,
            student: None,
            student_sha256: None,
            beta: 0.0,
        }
    }
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct DatasetConfig {
    /// Seeds episode sampling and each episode's behaviour (default 0).
    pub seed: u64,
    /// Episodes in the dataset (default 64).
    pub episodes: usize,
    /// Episodes per shard (a shard is the unit of resume and scale-out).
    pub episodes_per_shard: usize,
    /// Rows per parquet row group: bounds the writer's memory.
    pub row_group_rows: usize,
    /// Scene files or folders of them.
    pub scenes: Vec<PathBuf>,
    /// Split name written in every row.
    pub split: String,
    /// PointNav or ObjectNav (default PointNav).
    pub task: TaskKind,
    /// Movement drift range in metres, rotation drift range in degrees.
    pub drift_m: (f32, f32),
    /// Rotation drift range `(lo, hi)` in degrees (default -15 to 15).
    pub drift_r: (f32, f32),
    /// Bitmask of disabled actions.
    pub disabled: u16,
    /// Episode length cap for the dataset (the task's own cap is 500).
    pub max_steps: u32,
    /// Environments rendered per batch.
    pub num_envs: usize,
    /// Camera the frames are rendered with (default 64×64).
    pub camera: Camera,
    /// How RGB frames are stored: PNG or raw RGB8 (default PNG).
    pub encoding: FrameEncoding,
    /// Also store depth frames, as 16-bit PNG in millimetres (default false).
    pub depth: bool,
    /// Also store semantic frames (`semantic`, 8-bit PNG: per pixel 1 + the
    /// ObjectNav category index of the object there, 0 for anything else;
    /// default false), the encoder's `semantic` pretraining target.
    pub semantic: bool,
    /// Also store `free_space` (metres of free floor along five headings
    /// across the frame, up to 3 m, from the navigation grid; default
    /// false), the encoder's `free_space` pretraining target.
    pub free_space: bool,
    /// The behaviour policy that acts in the episodes.
    pub behaviour: BehaviourConfig,
}

impl Default for DatasetConfig {
    fn default() -> Self {
        DatasetConfig {
            seed: 0,
            episodes: 64,
            episodes_per_shard: 16,
            row_group_rows: 1024,
            scenes: vec![PathBuf::from("assets/scenes/train")],
            split: "train".into(),
            task: TaskKind::PointNav,
            drift_m: DriftDist::PAPER_TRAIN.drift_m,
            drift_r: DriftDist::PAPER_TRAIN.drift_r,
            disabled: 0,
            max_steps: 150,
            num_envs: 8,
            camera: Camera::with_size(64, 64),
            encoding: FrameEncoding::Png,
            depth: false,
            semantic: false,
            free_space: false,
            behaviour: BehaviourConfig::default(),
        }
    }
}

/// One `--set KEY=VALUE` into the config's table.
pub fn apply_set(table: &mut toml::Table, set: &str) -> Result<()> {
    let Some((key, value)) = set.split_once('=') else {
        bail!("--set {set:?}: expected KEY=VALUE, e.g. ppo.lr=3e-5");
    };
    let value = value.trim();
    let value = toml::from_str::<toml::Table>(&format!("v = {value}"))
        .ok()
        .and_then(|mut t| t.remove("v"))
        .unwrap_or_else(|| toml::Value::String(value.to_string()));
    let parts: Vec<&str> = key.trim().split('.').collect();
    if parts.iter().any(|p| p.is_empty()) {
        bail!("--set {set:?}: {key:?} is not a dotted field path");
    }
    let (last, parents) = parts.split_last().unwrap();
    let mut at = table;
    for (i, p) in parents.iter().enumerate() {
        let entry = at
            .entry(p.to_string())
            .or_insert_with(|| toml::Value::Table(toml::Table::new()));
        let Some(t) = entry.as_table_mut() else {
            bail!("--set {set:?}: {} is not a table", parts[..=i].join("."));
        };
        at = t;
    }
    at.insert(last.to_string(), value);
    Ok(())
}

/// A config file's TOML with command-line overrides `KEY=VALUE` applied
/// (the key a dotted path, `ppo.lr=3e-5`, `behaviour.beta=0.5`; the value
/// TOML, a bare word taken as a string), and how to name it in errors. The
/// one home of `--set` for every config: the caller parses the text with
/// its own strict struct, so an override is checked like the file.
pub fn read_toml_with_sets(path: &Path, sets: &[String]) -> Result<(String, String)> {
    let text =
        std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
    if sets.is_empty() {
        return Ok((text, path.display().to_string()));
    }
    let mut table: toml::Table =
        toml::from_str(&text).with_context(|| format!("{}: not TOML", path.display()))?;
    for set in sets {
        apply_set(&mut table, set)?;
    }
    Ok((
        toml::to_string(&table)?,
        format!("{} with --set {}", path.display(), sets.join(" --set ")),
    ))
}

impl DatasetConfig {
    /// Reads a TOML config; unknown or invalid fields are errors naming the file and field.
    pub fn load(path: &Path) -> Result<DatasetConfig> {
        Self::load_with(path, &[])
    }

    /// `load` with `--set KEY=VALUE` overrides (`read_toml_with_sets`).
    pub fn load_with(path: &Path, sets: &[String]) -> Result<DatasetConfig> {
        let (text, what) = read_toml_with_sets(path, sets)?;
        Self::from_toml(&text, &what)
    }

    /// Parses and checks TOML text; `what` names its source in errors.
    pub fn from_toml(text: &str, what: &str) -> Result<DatasetConfig> {
        let cfg: DatasetConfig =
            toml::from_str(text).with_context(|| format!("{what}: invalid dataset config"))?;
        cfg.validate()
            .with_context(|| format!("{what}: invalid dataset config"))?;
        Ok(cfg)
    }

    pub fn validate(&self) -> Result<()> {
        if self.episodes == 0 {
            bail!("episodes must be at least 1");
        }
        if self.episodes_per_shard == 0 {
            bail!("episodes_per_shard must be at least 1");
        }
        if self.row_group_rows == 0 {
            bail!("row_group_rows must be at least 1");
        }
        if self.num_envs == 0 {
            bail!("num_envs must be at least 1");
        }
        if self.max_steps == 0 {
            bail!("max_steps must be at least 1");
        }
        if self.scenes.is_empty() {
            bail!("scenes must name at least one scene file or folder");
        }
        self.drift_dist().validate().map_err(anyhow::Error::msg)?;
        let b = &self.behaviour;
        for (name, p) in [
            ("behaviour.epsilon", b.epsilon),
            ("behaviour.probe_prob", b.probe_prob),
            ("behaviour.beta", b.beta),
        ] {
            if !(0.0..=1.0).contains(&p) {
                bail!("{name} must be in [0, 1], got {p}");
            }
        }
        if b.student.is_none() && b.student_sha256.is_some() {
            bail!("behaviour.student_sha256 is set but behaviour.student names no checkpoint");
        }
        self.camera
            .validate()
            .map_err(|e| anyhow::anyhow!("camera: {e}"))?;
        Ok(())
    }

    pub fn frame_spec(&self) -> FrameSpec {
        FrameSpec {
            width: self.camera.width,
            height: self.camera.height,
            encoding: self.encoding,
            depth: self.depth,
            semantic: self.semantic,
            free_space: self.free_space,
        }
    }

    pub fn drift_dist(&self) -> DriftDist {
        DriftDist {
            disabled: self.disabled,
            ..DriftDist::uniform(self.drift_m, self.drift_r)
        }
    }

    pub fn num_shards(&self) -> usize {
        self.episodes.div_ceil(self.episodes_per_shard)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_shipped_dataset_config_is_valid() {
        let dir = Path::new(concat!(env!("CARGO_MANIFEST_DIR"), "/../assets/configs"));
        let mut n = 0;
        for e in std::fs::read_dir(dir).unwrap() {
            let p = e.unwrap().path();
            let name = p.file_name().unwrap().to_string_lossy().into_owned();
            if name.starts_with("dataset") && name.ends_with(".toml") {
                let cfg = DatasetConfig::load(&p).unwrap_or_else(|e| panic!("{name}: {e:#}"));
                // A shipped config names no student: `--student` gives one per round.
                assert!(cfg.behaviour.student.is_none(), "{name}");
                n += 1;
            }
        }
        assert!(n >= 6, "only {n} dataset configs found");
    }

    #[test]
    fn a_checksum_without_a_student_and_beta_outside_0_1_are_refused() {
        let mut c = DatasetConfig::default();
        c.behaviour.student_sha256 = Some("ab".into());
        assert!(format!("{:#}", c.validate().unwrap_err()).contains("student_sha256"));
        let mut c = DatasetConfig::default();
        c.behaviour.beta = f32::NAN;
        assert!(format!("{:#}", c.validate().unwrap_err()).contains("behaviour.beta"));
    }
}
