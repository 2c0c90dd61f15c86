//! The settings of `aap pretrain-encoder` and its targets.

use crate::encoder::grids::SEMANTIC_GRID;
use crate::models::DEFAULT_CONV_GEOMETRY;
use anyhow::{bail, Context, Result};
use serde::{Deserialize, Serialize};
use std::path::PathBuf;

/// A pretext target (see the module doc).
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Target {
    Depth,
    Egomotion,
    Semantic,
    #[serde(rename = "free_space")]
    FreeSpace,
}

impl Target {
    /// The name `--targets` and the JSON use.
    pub fn name(self) -> &'static str {
        match self {
            Target::Depth => "depth",
            Target::Egomotion => "egomotion",
            Target::Semantic => "semantic",
            Target::FreeSpace => "free_space",
        }
    }
}

impl std::str::FromStr for Target {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "depth" => Ok(Target::Depth),
            "egomotion" => Ok(Target::Egomotion),
            "semantic" => Ok(Target::Semantic),
            "free_space" => Ok(Target::FreeSpace),
            o => Err(format!(
                "unknown target {o:?}; known: depth, egomotion, semantic, free_space"
            )),
        }
    }
}

/// Every setting of a run; a resume must match it (but `steps` may grow).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct EncoderPretrainConfig {
    /// Training dataset (stored with depth when `depth` is a target, with
    /// semantic frames when `semantic` is).
    pub data: PathBuf,
    /// Validation dataset (other houses).
    pub val: PathBuf,
    /// Output folder: the encoder, its cards, `metrics.jsonl`, `summary.json` and `checkpoint/`.
    pub out: PathBuf,
    /// Pretext targets trained, at least one (default: depth and egomotion).
    pub targets: Vec<Target>,
    /// Optimizer steps to train for (default 2000).
    pub steps: usize,
    /// Windows per batch.
    pub batch: usize,
    /// Consecutive steps per window (≥ 2: egomotion needs pairs).
    pub window: usize,
    /// Adam learning rate, > 0 (default 1e-3).
    pub lr: f64,
    /// Gradients are scaled down to this global L2 norm before each step, > 0 (default 1).
    pub grad_clip: f64,
    /// Seeds the initial weights and the order of the windows (default 0).
    pub seed: u64,
    /// Steps between validations and checkpoints; the last step always gets one (default 250).
    pub eval_every: usize,
    /// Batches per validation.
    pub val_batches: usize,
    /// Output channels of the CNN's three conv layers (default 32, 64, 64).
    pub conv_channels: [usize; 3],
    /// Kernel and stride of the three conv layers (default
    /// `DEFAULT_CONV_GEOMETRY`: 8/4, 4/2, 3/1).
    #[serde(default = "default_conv_geometry")]
    pub conv_geometry: [[usize; 2]; 3],
    /// Output size of the CNN.
    pub features: usize,
    /// G of the G×G depth grid.
    pub depth_grid: usize,
    /// Hidden width of the egomotion head.
    pub egomotion_hidden: usize,
    /// G of the semantic target's G×G grid (default `SEMANTIC_GRID`).
    #[serde(default = "default_semantic_grid")]
    pub semantic_grid: usize,
    /// With `semantic`: one more cell per category, "a pixel of it lies at
    /// a depth of at most this many metres" (needs depth frames). The
    /// policy's detector then also says whether an `End` here would win.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub semantic_near: Option<f32>,
    /// A finished encoder folder to probe: its CNN is loaded and frozen,
    /// only the heads train, and no encoder is written (`conv_channels`
    /// and `features` come from its card).
    #[serde(default)]
    pub probe: Option<PathBuf>,
    /// A finished encoder folder whose detector to refit: its CNN loaded
    /// and frozen, the semantic head started from its `detector.*`, only
    /// the heads train, and a whole encoder is written (see the module
    /// doc). Its grid and near depth must be `semantic_grid` and
    /// `semantic_near`; `conv_channels` and `features` come from its card.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub refit: Option<PathBuf>,
}

fn default_conv_geometry() -> [[usize; 2]; 3] {
    DEFAULT_CONV_GEOMETRY
}

fn default_semantic_grid() -> usize {
    SEMANTIC_GRID
}

impl Default for EncoderPretrainConfig {
    fn default() -> Self {
        EncoderPretrainConfig {
            data: PathBuf::new(),
            val: PathBuf::new(),
            out: PathBuf::new(),
            targets: vec![Target::Depth, Target::Egomotion],
            steps: 2000,
            batch: 16,
            window: 4,
            lr: 1e-3,
            grad_clip: 1.0,
            seed: 0,
            eval_every: 250,
            val_batches: 16,
            conv_channels: [32, 64, 64],
            conv_geometry: DEFAULT_CONV_GEOMETRY,
            features: 256,
            depth_grid: 8,
            egomotion_hidden: 128,
            semantic_grid: SEMANTIC_GRID,
            semantic_near: None,
            probe: None,
            refit: None,
        }
    }
}

impl EncoderPretrainConfig {
    pub fn validate(&self) -> Result<()> {
        if self.targets.is_empty() {
            bail!("--targets must name at least one of depth, egomotion, semantic");
        }
        for (name, v) in [
            ("steps", self.steps),
            ("batch", self.batch),
            ("eval_every", self.eval_every),
            ("val_batches", self.val_batches),
            ("features", self.features),
            ("depth_grid", self.depth_grid),
            ("egomotion_hidden", self.egomotion_hidden),
            ("semantic_grid", self.semantic_grid),
        ] {
            if v == 0 {
                bail!("{name} must be at least 1");
            }
        }
        if self.window < 2 {
            bail!("window must be at least 2 (egomotion pairs consecutive frames)");
        }
        if !(self.lr.is_finite() && self.lr > 0.0) {
            bail!("lr must be finite and > 0, got {}", self.lr);
        }
        if !(self.grad_clip.is_finite() && self.grad_clip > 0.0) {
            bail!("grad_clip must be finite and > 0, got {}", self.grad_clip);
        }
        if self.conv_channels.contains(&0) {
            bail!("conv_channels must all be at least 1");
        }
        if self.conv_geometry.iter().flatten().any(|&v| v == 0) {
            bail!("conv_geometry: kernels and strides must be at least 1");
        }
        if let Some(m) = self.semantic_near {
            if !(m.is_finite() && m > 0.0) {
                bail!("semantic_near must be finite and > 0 metres, got {m}");
            }
            if !self.has(Target::Semantic) {
                bail!("semantic_near needs the semantic target");
            }
        }
        if let Some(dir) = &self.refit {
            if self.probe.is_some() {
                bail!("--refit and --probe are exclusive (a probe writes no encoder)");
            }
            if !self.has(Target::Semantic) {
                bail!(
                    "--refit {}: refits the detector, so --targets must hold semantic",
                    dir.display()
                );
            }
        }
        Ok(())
    }

    /// The finished encoder whose CNN this run loads frozen (`probe` or `refit`).
    pub(super) fn frozen_from(&self) -> Option<&PathBuf> {
        self.probe.as_ref().or(self.refit.as_ref())
    }

    /// Cells per category of the semantic target: the grid's, and the near
    /// cell with `semantic_near`.
    pub fn semantic_cells(&self) -> usize {
        self.semantic_grid * self.semantic_grid + self.semantic_near.is_some() as usize
    }

    /// `semantic_grid`'s `near` argument for a batch's depth frames.
    pub(super) fn near<'a>(&self, depth: Option<&'a Vec<f32>>) -> Result<Option<(&'a [f32], f32)>> {
        match self.semantic_near {
            None => Ok(None),
            Some(m) => {
                let d = depth.context("semantic_near needs depth frames (`depth = true`)")?;
                Ok(Some((d.as_slice(), m)))
            }
        }
    }

    pub(super) fn has(&self, t: Target) -> bool {
        self.targets.contains(&t)
    }
}
