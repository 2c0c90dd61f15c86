//! What an evaluation writes: `results.json` (everything: per split, per
//! checkpoint, aggregate, per-episode records, example trajectories, the
//! embedding probe), `results.csv` and `results.md` (those two are
//! rendered by `result_files`).

use crate::metrics::{AggregateMetrics, EpisodeRecord, SplitMetrics, METRICS};
use crate::probe::Probe;
use anyhow::{bail, Context, Result};
use render::camera::{Camera, Pose};
use render::sim::EpisodeSpec;
use serde::{Deserialize, Serialize};
use std::path::Path;

pub const FORMAT_VERSION: u32 = 1;
pub const RESULTS_JSON: &str = "results.json";
pub const RESULTS_CSV: &str = "results.csv";
pub const RESULTS_MD: &str = "results.md";
/// Revision, host, adapter, threads and command line of the evaluation.
pub const PROVENANCE_JSON: &str = "provenance.json";

/// How soft-SPL is computed, stated in every result file.
pub const SOFT_SPL_NOTE: &str =
    "soft-SPL clamps its progress term at 0 (Habitat's definition; the reference code does not)";

/// One navigation episode's path, kept for the report's maps and frames.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Trajectory {
    pub spec: EpisodeSpec,
    /// The start pose, then the pose after every step.
    pub poses: Vec<Pose>,
    pub actions: Vec<u8>,
    pub success: bool,
}

/// Which environment a result comes from.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum EnvKind {
    Nav,
    Particle,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct SplitResult {
    /// The split's name (its spec file's stem, or `particle_dr_+120`).
    pub name: String,
    /// Where its specs came from (navigation: the spec file).
    pub source: String,
    /// The movement drift shared by all its episodes, if they share one.
    pub drift_m: Option<f32>,
    /// The rotation drift shared by all its episodes, if they share one.
    pub drift_r: Option<f32>,
    /// Union of the disabled-action bitmasks of its episodes.
    pub disabled: u16,
    /// When its episodes draw their own drifts: the largest |d_m| (m) and
    /// |d_r| (degrees, the short way round) among them, so the split can
    /// still be pooled by drift size. Absent in older results.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub drift_extent: Option<[f32; 2]>,
    /// Some episode's drift changes partway (`test_drift_change`).
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub drift_changes: bool,
    pub per_checkpoint: Vec<SplitMetrics>,
    pub aggregate: AggregateMetrics,
    /// `[checkpoint][episode]`, in spec order.
    pub episodes: Vec<Vec<EpisodeRecord>>,
    /// The first checkpoint's first few episodes.
    pub trajectories: Vec<Trajectory>,
}

impl SplitResult {
    /// A split's result from each checkpoint's episode records, its metrics
    /// computed from them; the drift fields say nothing until set.
    pub fn from_episodes(name: String, source: String, episodes: Vec<Vec<EpisodeRecord>>) -> Self {
        let per_checkpoint: Vec<SplitMetrics> = episodes
            .iter()
            .map(|e| SplitMetrics::from_records(e))
            .collect();
        SplitResult {
            name,
            source,
            drift_m: None,
            drift_r: None,
            disabled: 0,
            drift_extent: None,
            drift_changes: false,
            aggregate: AggregateMetrics::across(&per_checkpoint),
            per_checkpoint,
            episodes,
            trajectories: vec![],
        }
    }
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct EvalResults {
    pub format_version: u32,
    /// The model name from the checkpoints ("aap", ...) or "oracle"/"random".
    pub model: String,
    pub env: EnvKind,
    /// Checkpoint folders (empty for scripted agents).
    pub checkpoints: Vec<String>,
    pub seed: u64,
    /// Navigation only: the camera the agent saw through.
    pub camera: Option<Camera>,
    /// Navigation only: the task rules.
    pub task: Option<render::tasks::TaskConfig>,
    pub soft_spl_note: String,
    pub std_note: String,
    /// `--oracle-detector`: the policies read the frames' ground truth
    /// instead of their detector, its near cell at this depth (metres); a
    /// diagnostic, not the model's result.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub oracle_detector: Option<f32>,
    /// `--oracle-stop`: `End` was the oracle's (exactly when it would
    /// succeed), so SR scores the search alone; a diagnostic.
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub oracle_stop: bool,
    /// `--temperature`: actions were sampled from `softmax(logits / t)`
    /// (absent: t = 1, the policy's own distribution).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub temperature: Option<f32>,
    pub splits: Vec<SplitResult>,
    pub probe: Option<Probe>,
    /// Environment steps taken (all checkpoints).
    pub steps: u64,
    /// Wall-clock seconds of the run; not written (results files are
    /// identical across reruns).
    #[serde(skip)]
    pub seconds: f64,
}

impl EvalResults {
    pub fn split(&self, name: &str) -> Option<&SplitResult> {
        self.splits.iter().find(|s| s.name == name)
    }

    /// Reads `dir/results.json` (or the file itself), refusing other versions.
    pub fn load(path: &Path) -> Result<EvalResults> {
        let file = if path.extension().is_some_and(|e| e == "json") {
            path.to_path_buf()
        } else {
            path.join(RESULTS_JSON)
        };
        let bytes = std::fs::read(&file).with_context(|| format!("reading {}", file.display()))?;
        Self::from_slice(&bytes, &file)
    }

    /// Parses and checks the bytes of a results file read from `file`.
    pub fn from_slice(bytes: &[u8], file: &Path) -> Result<EvalResults> {
        let v: serde_json::Value = serde_json::from_slice(bytes)
            .with_context(|| format!("{}: not JSON", file.display()))?;
        match v.get("format_version").and_then(|v| v.as_u64()) {
            Some(v) if v == FORMAT_VERSION as u64 => {}
            Some(v) => bail!(
                "{}: format_version {v} but this build reads {FORMAT_VERSION}",
                file.display()
            ),
            None => bail!("{}: field `format_version` is missing", file.display()),
        }
        let r: EvalResults = serde_json::from_value(v)
            .with_context(|| format!("{}: not an evaluation result", file.display()))?;
        // Split names become file names in reports.
        for (i, s) in r.splits.iter().enumerate() {
            dataset::manifest::plain_file_name(&s.name)
                .with_context(|| format!("{}: splits[{i}].name", file.display()))?;
        }
        Ok(r)
    }

    /// Appends SR, SPL and soft-SPL of every split (mean over checkpoints)
    /// to the TensorBoard events of the training run `run`, at `step` (its
    /// env steps), under `eval/<split>/`.
    pub fn append_tensorboard(&self, run: &Path, step: u64) -> Result<()> {
        let mut scalars = Vec::new();
        for s in &self.splits {
            let a = &s.aggregate;
            for (m, v) in [
                ("sr", Some(&a.sr)),
                ("spl", a.spl.as_ref()),
                ("soft_spl", a.soft_spl.as_ref()),
            ] {
                if let Some(v) = v {
                    scalars.push((format!("eval/{}/{m}", s.name), v.mean as f32));
                }
            }
        }
        let seconds = std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map_or(0.0, |d| d.as_secs_f64());
        let mut w = train::tensorboard::EventWriter::open_append(
            run,
            train::tensorboard::EVAL_EVENTS_FILE,
        )?;
        w.append(&train::tensorboard::Point {
            step,
            seconds,
            scalars,
        })
    }

    /// A short machine-readable summary (what `aap eval` prints).
    pub fn summary(&self, out: &Path) -> serde_json::Value {
        let splits: serde_json::Map<String, serde_json::Value> = self
            .splits
            .iter()
            .map(|s| {
                let mut m = serde_json::Map::new();
                m.insert("episodes".into(), s.per_checkpoint[0].episodes.into());
                for (name, _) in METRICS {
                    if let Some(a) = s.aggregate.get(name) {
                        m.insert(
                            name.into(),
                            serde_json::json!({"mean": a.mean, "std": a.std}),
                        );
                    }
                }
                (s.name.clone(), serde_json::Value::Object(m))
            })
            .collect();
        let files: Vec<String> = [RESULTS_JSON, RESULTS_CSV, RESULTS_MD]
            .iter()
            .map(|f| out.join(f).display().to_string())
            .collect();
        serde_json::json!({
            "model": self.model,
            "checkpoints": self.checkpoints,
            "steps": self.steps,
            "seconds": self.seconds,
            "steps_per_second": self.steps as f64 / self.seconds.max(1e-9),
            "files": files,
            "splits": splits,
        })
    }
}
