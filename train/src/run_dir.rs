//! A run folder's layout, in one place: every training stage (PPO, behaviour
//! cloning, forward-loss and frame-encoder pretraining) writes one, and the
//! evaluator, the plots and the pipeline read them through this type.
//!
//! ```text
//! <run>/checkpoint/            the latest whole checkpoint (swapped in by renames)
//! <run>/checkpoints/step_N/    kept copies (PPO's keep_checkpoint_every_steps)
//! <run>/metrics.jsonl          one record per update or evaluation
//! <run>/metrics.csv            the same, for spreadsheets (PPO)
//! <run>/events.out.tfevents.*  the same, for TensorBoard
//! <run>/<stage>.json           the stage's summary, written last
//! ```

use std::path::{Path, PathBuf};

/// Which stage wrote a run folder (names its summary file).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Stage {
    /// `aap train`: `train.json`.
    Ppo,
    /// `aap pretrain`: `pretrain.json`.
    Pretrain,
    /// `aap bc` and `aap pretrain-encoder`: `summary.json`.
    Offline,
}

/// The folder of one run.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct RunDir {
    root: PathBuf,
}

impl RunDir {
    pub fn new(root: impl Into<PathBuf>) -> RunDir {
        RunDir { root: root.into() }
    }

    pub fn root(&self) -> &Path {
        &self.root
    }

    /// The latest whole checkpoint.
    pub fn checkpoint(&self) -> PathBuf {
        self.root.join("checkpoint")
    }

    /// The copy of the checkpoint kept at `env_steps`.
    pub fn kept(&self, env_steps: u64) -> PathBuf {
        self.root
            .join("checkpoints")
            .join(format!("step_{env_steps:010}"))
    }

    /// One JSON record per line: updates, evaluations.
    pub fn metrics(&self) -> PathBuf {
        self.root.join("metrics.jsonl")
    }

    /// `metrics` as CSV (PPO runs).
    pub fn metrics_csv(&self) -> PathBuf {
        self.root.join("metrics.csv")
    }

    /// The summary `stage` writes when it finishes.
    pub fn summary(&self, stage: Stage) -> PathBuf {
        self.root.join(match stage {
            Stage::Ppo => "train.json",
            Stage::Pretrain => "pretrain.json",
            Stage::Offline => "summary.json",
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_layout_is_the_documented_one() {
        let r = RunDir::new("/runs/a");
        assert_eq!(r.checkpoint(), Path::new("/runs/a/checkpoint"));
        assert_eq!(
            r.kept(320),
            Path::new("/runs/a/checkpoints/step_0000000320")
        );
        assert_eq!(r.metrics(), Path::new("/runs/a/metrics.jsonl"));
        assert_eq!(r.summary(Stage::Ppo), Path::new("/runs/a/train.json"));
        assert_eq!(r.summary(Stage::Offline), Path::new("/runs/a/summary.json"));
    }
}
