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

pub use super::grids::{depth_grid, semantic_grid, CATEGORIES, SEMANTIC_GRID};
use super::semantic::{
    auc, bce_of_prior, bce_with_logits, large_in_frame, mean_entropy, PresenceScores,
};
use super::{EncoderCard, FORMAT_VERSION};
use crate::checkpoint;
use crate::models::encoders::VisualEncoder;
use crate::models::DEFAULT_CONV_GEOMETRY;
use crate::nn::{self, linear, Linear};
use crate::obs::{scaled_nav_delta, NAV_DELTA_SCALE};
use crate::optim::Adam;
use crate::run_dir::{RunDir, Stage};
use anyhow::{bail, Context, Result};
use candle_core::{Device, Module, Tensor, D};
use dataset::reader::{DatasetReader, WindowBatch, WindowConfig};
use dataset::schema::{FREE_SPACE_AHEAD, FREE_SPACE_LEN, FREE_SPACE_MAX};
use render::sim::END;
use render::tasks::wander::CLEAR_AHEAD;
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};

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
    fn frozen_from(&self) -> Option<&PathBuf> {
        self.probe.as_ref().or(self.refit.as_ref())
    }

    /// Cells per category of the semantic target: the grid's, and the near
    /// cell with `semantic_near`.
    pub fn semantic_cells(&self) -> usize {
        self.semantic_grid * self.semantic_grid + self.semantic_near.is_some() as usize
    }

    /// `semantic_grid`'s `near` argument for a batch's depth frames.
    fn near<'a>(&self, depth: Option<&'a Vec<f32>>) -> Result<Option<(&'a [f32], f32)>> {
        match self.semantic_near {
            None => Ok(None),
            Some(m) => {
                let d = depth.context("semantic_near needs depth frames (`depth = true`)")?;
                Ok(Some((d.as_slice(), m)))
            }
        }
    }

    fn has(&self, t: Target) -> bool {
        self.targets.contains(&t)
    }
}

/// One target's validation error.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Score {
    pub target: Target,
    /// MSE (depth, egomotion) or binary cross-entropy in nats (semantic).
    #[serde(alias = "mse")]
    pub loss: f64,
    /// The same error when predicting the training mean.
    #[serde(alias = "baseline_mse")]
    pub baseline_loss: f64,
    /// 1 − loss / baseline_loss: the share of the target's spread explained.
    pub explained: f64,
    /// Semantic only: the mean over categories of the ROC AUC of "the
    /// category is in the frame", scored by the head's best cell.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub auc: Option<f64>,
    /// Semantic only: the same AUC with only frames that show the category
    /// over `LARGE_PIXELS` as positives (as large as a target one stops at).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub auc_large: Option<f64>,
    /// Semantic with `semantic_near` only: the ROC AUC of the near cell
    /// for "the category lies within the near depth", mean over categories.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub auc_near: Option<f64>,
    /// Free space only: the ROC AUC of "blocked ahead" (under
    /// `CLEAR_AHEAD` free at 0°), scored by the 0° output.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub auc_blocked: Option<f64>,
}

impl Score {
    /// `auc`, `auc_large`, `auc_near` and `auc_blocked` to three decimals,
    /// empty where the target has none: the AUC columns of the tables.
    pub fn auc_cells(&self) -> [String; 4] {
        [self.auc, self.auc_large, self.auc_near, self.auc_blocked]
            .map(|a| a.map_or(String::new(), |a| format!("{a:.3}")))
    }
}

#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct EvalRecord {
    pub step: usize,
    /// Mean training loss since the last record (sum of per-target ratios).
    pub train_loss: f64,
    pub val: Vec<Score>,
    pub wall_seconds: f64,
}

/// TensorBoard's view of `metrics.jsonl`, each target's val scores under
/// its name (`pretrain_encoder/val/depth/explained`).
fn write_events(out: &Path, records: &[EvalRecord]) -> Result<()> {
    let view = records
        .iter()
        .map(|r| {
            let mut val = serde_json::Map::new();
            for sc in &r.val {
                let name = serde_json::to_value(sc.target)?;
                let name = name.as_str().unwrap_or("target").to_string();
                val.insert(name, serde_json::to_value(sc)?);
            }
            Ok(serde_json::json!({
                "step": r.step,
                "train_loss": r.train_loss,
                "wall_seconds": r.wall_seconds,
                "val": val,
            }))
        })
        .collect::<Result<Vec<_>>>()?;
    crate::tensorboard::rewrite_from_records(out, "pretrain_encoder", &view, |v| {
        (
            v["step"].as_u64().unwrap_or(0),
            v["wall_seconds"].as_f64().unwrap_or(0.0),
        )
    })
}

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

/// The CNN and one head per target.
struct PretextNet {
    cnn: VisualEncoder,
    /// A probe or a refit: the CNN's features carry no gradient.
    frozen: bool,
    depth: Option<Linear>,
    egomotion: Option<(Linear, Linear)>,
    semantic: Option<Linear>,
    free_space: Option<Linear>,
}

impl PretextNet {
    fn new(
        vb: candle_nn::VarBuilder,
        cfg: &EncoderPretrainConfig,
        card: &EncoderCard,
    ) -> Result<Self> {
        let f = cfg.features;
        Ok(PretextNet {
            cnn: VisualEncoder::new(vb.pp("visual"), &card.cnn_config())?,
            frozen: cfg.frozen_from().is_some(),
            depth: if cfg.has(Target::Depth) {
                let g = cfg.depth_grid;
                Some(linear(f, g * g, vb.pp("depth_head"))?)
            } else {
                None
            },
            semantic: if cfg.has(Target::Semantic) {
                let cells = cfg.semantic_cells();
                Some(linear(f, CATEGORIES * cells, vb.pp("semantic_head"))?)
            } else {
                None
            },
            free_space: if cfg.has(Target::FreeSpace) {
                Some(linear(f, FREE_SPACE_LEN, vb.pp("free_space_head"))?)
            } else {
                None
            },
            egomotion: if cfg.has(Target::Egomotion) {
                let h = cfg.egomotion_hidden;
                Some((
                    linear(2 * f, h, vb.pp("egomotion_head.0"))?,
                    linear(h, 3, vb.pp("egomotion_head.1"))?,
                ))
            } else {
                None
            },
        })
    }
}

/// A window batch's inputs and targets as tensors.
struct Batch {
    /// `[B·L, 3, H, W]`.
    frames: Tensor,
    b: usize,
    l: usize,
    /// `[B·L, G²]` ln-depth per cell.
    depth: Option<Tensor>,
    /// `[B·L, 12·cells]` category presence per grid cell (and near).
    semantic: Option<Tensor>,
    /// `[B·L·12]`: the category covers `LARGE_PIXELS` or more (with `semantic`).
    large: Vec<bool>,
    /// `[B·L, 5]` free floor per heading ÷ `FREE_SPACE_MAX`.
    free_space: Option<Tensor>,
    /// `[B·(L−1), 3]` scaled Δs of each pair, and its mask (0 at `End`).
    egomotion: Tensor,
    egomotion_mask: Tensor,
}

fn to_batch(w: &WindowBatch, cfg: &EncoderPretrainConfig, dev: &Device) -> Result<Batch> {
    let (b, l, h, wd) = (w.batch, w.len, w.height as usize, w.width as usize);
    let rgb = w.rgb.as_ref().context("windows were read without frames")?;
    let frames = crate::obs::frames_to_tensor(rgb, b * l, h, wd, dev)?;
    let depth = match (&w.depth, cfg.has(Target::Depth)) {
        (Some(d), true) => {
            let g = cfg.depth_grid;
            Some(Tensor::from_vec(
                depth_grid(d, wd, h, g),
                (b * l, g * g),
                dev,
            )?)
        }
        (None, true) => bail!("windows were read without depth"),
        _ => None,
    };
    let semantic = match (&w.semantic, cfg.has(Target::Semantic)) {
        (Some(c), true) => Some(Tensor::from_vec(
            semantic_grid(c, cfg.near(w.depth.as_ref())?, wd, h, cfg.semantic_grid),
            (b * l, CATEGORIES * cfg.semantic_cells()),
            dev,
        )?),
        (None, true) => bail!("windows were read without semantic frames"),
        _ => None,
    };
    let large = match (&w.semantic, cfg.has(Target::Semantic)) {
        (Some(c), true) => large_in_frame(c, wd, h),
        _ => vec![],
    };
    let free_space = match (&w.free_space, cfg.has(Target::FreeSpace)) {
        (Some(f), true) => Some(Tensor::from_vec(
            f.iter().flatten().map(|m| m / FREE_SPACE_MAX).collect(),
            (b * l, FREE_SPACE_LEN),
            dev,
        )?),
        (None, true) => bail!("windows were read without free_space"),
        _ => None,
    };
    let (mut ego, mut mask) = (Vec::new(), Vec::new());
    for win in 0..b {
        for t in 0..l - 1 {
            let i = win * l + t;
            let d = w.delta[i];
            ego.extend(scaled_nav_delta(d));
            mask.push(if w.actions[i] as usize == END {
                0f32
            } else {
                1.0
            });
        }
    }
    let pairs = b * (l - 1);
    Ok(Batch {
        frames,
        b,
        l,
        depth,
        semantic,
        large,
        free_space,
        egomotion: Tensor::from_vec(ego, (pairs, 3), dev)?,
        egomotion_mask: Tensor::from_vec(mask, pairs, dev)?,
    })
}

/// The training means the losses are measured against.
#[derive(Clone, Debug, Serialize, Deserialize)]
struct Baselines {
    /// Per grid cell, `[G²]`.
    depth: Option<Vec<f32>>,
    egomotion: [f32; 3],
    /// Per grid cell and category, `[12·G²]`: the share of frames showing it.
    #[serde(default)]
    semantic: Option<Vec<f32>>,
    /// Error of predicting those means on the training data (for semantic
    /// the BCE of that prior: the mean binary entropy of the cells).
    depth_mse: f64,
    egomotion_mse: f64,
    #[serde(default = "one")]
    semantic_mse: f64,
    /// Per heading, `[5]`, and the MSE of predicting it.
    #[serde(default)]
    free_space: Option<Vec<f32>>,
    #[serde(default = "one")]
    free_space_mse: f64,
}

fn one() -> f64 {
    1.0
}

fn baselines(train: &DatasetReader, cfg: &EncoderPretrainConfig) -> Result<Baselines> {
    let wcfg = window_config(cfg, cfg.seed ^ 0xBA5E, false);
    let g2 = cfg.depth_grid * cfg.depth_grid;
    let (mut dsum, mut dsq, mut dn) = (vec![0f64; g2], vec![0f64; g2], 0f64);
    let (mut esum, mut esq, mut en) = ([0f64; 3], [0f64; 3], 0f64);
    let s2 = CATEGORIES * cfg.semantic_cells();
    let (mut ssum, mut sn) = (vec![0f64; s2], 0f64);
    let (mut fsum, mut fsq, mut fn_) = ([0f64; FREE_SPACE_LEN], [0f64; FREE_SPACE_LEN], 0f64);
    for w in train.windows(&wcfg)?.take(64) {
        let w = w?;
        if let (Some(f), true) = (&w.free_space, cfg.has(Target::FreeSpace)) {
            for row in f {
                for (k, m) in row.iter().enumerate() {
                    let v = (m / FREE_SPACE_MAX) as f64;
                    fsum[k] += v;
                    fsq[k] += v * v;
                }
                fn_ += 1.0;
            }
        }
        if let (Some(d), true) = (&w.depth, cfg.has(Target::Depth)) {
            let grid = depth_grid(d, w.width as usize, w.height as usize, cfg.depth_grid);
            for frame in grid.chunks_exact(g2) {
                for (k, v) in frame.iter().enumerate() {
                    dsum[k] += *v as f64;
                    dsq[k] += (*v as f64).powi(2);
                }
                dn += 1.0;
            }
        }
        if let (Some(c), true) = (&w.semantic, cfg.has(Target::Semantic)) {
            let grid = semantic_grid(
                c,
                cfg.near(w.depth.as_ref())?,
                w.width as usize,
                w.height as usize,
                cfg.semantic_grid,
            );
            for frame in grid.chunks_exact(s2) {
                for (k, v) in frame.iter().enumerate() {
                    ssum[k] += *v as f64;
                }
                sn += 1.0;
            }
        }
        for win in 0..w.batch {
            for t in 0..w.len - 1 {
                let i = win * w.len + t;
                if w.actions[i] as usize == END {
                    continue;
                }
                for k in 0..3 {
                    let v = (w.delta[i][k] * NAV_DELTA_SCALE[k]) as f64;
                    esum[k] += v;
                    esq[k] += v * v;
                }
                en += 1.0;
            }
        }
    }
    if cfg.has(Target::Depth) && dn == 0.0
        || cfg.has(Target::Egomotion) && en == 0.0
        || cfg.has(Target::Semantic) && sn == 0.0
        || cfg.has(Target::FreeSpace) && fn_ == 0.0
    {
        bail!(
            "{}: no training windows of {} steps",
            cfg.data.display(),
            cfg.window
        );
    }
    // Variance around the mean = the MSE of predicting the mean; averaged
    // over cells (components) as the losses are.
    let var = |s: &[f64], q: &[f64], n: f64| -> f64 {
        s.iter()
            .zip(q)
            .map(|(s, q)| (q / n - (s / n).powi(2)).max(1e-9))
            .sum::<f64>()
            / s.len() as f64
    };
    let prior: Vec<f32> = ssum.iter().map(|s| (s / sn.max(1.0)) as f32).collect();
    let entropy = mean_entropy(&prior);
    Ok(Baselines {
        depth: cfg
            .has(Target::Depth)
            .then(|| dsum.iter().map(|s| (s / dn) as f32).collect()),
        egomotion: esum.map(|s| (s / en.max(1.0)) as f32),
        semantic: cfg.has(Target::Semantic).then_some(prior),
        depth_mse: if dn > 0.0 { var(&dsum, &dsq, dn) } else { 1.0 },
        egomotion_mse: if en > 0.0 { var(&esum, &esq, en) } else { 1.0 },
        semantic_mse: if sn > 0.0 { entropy.max(1e-9) } else { 1.0 },
        free_space: cfg
            .has(Target::FreeSpace)
            .then(|| fsum.iter().map(|s| (s / fn_) as f32).collect()),
        free_space_mse: if fn_ > 0.0 {
            var(&fsum, &fsq, fn_)
        } else {
            1.0
        },
    })
}

fn window_config(cfg: &EncoderPretrainConfig, seed: u64, rgb: bool) -> WindowConfig {
    WindowConfig {
        len: cfg.window,
        batch: cfg.batch,
        seed,
        shuffle_buffer: 64,
        decode_rgb: rgb,
        decode_depth: cfg.has(Target::Depth) || cfg.semantic_near.is_some(),
        decode_semantic: cfg.has(Target::Semantic),
        read_free_space: cfg.has(Target::FreeSpace),
    }
}

/// Per-target errors of one batch (each a scalar tensor, with gradient).
fn losses(net: &PretextNet, batch: &Batch) -> Result<Vec<(Target, Tensor)>> {
    Ok(outputs(net, batch)?.0)
}

/// Per-target errors, the semantic head's logits `[B·L, 12·G²]` and the
/// free-space head's outputs `[B·L, 5]`, where the net has them.
type Outputs = (Vec<(Target, Tensor)>, Option<Tensor>, Option<Tensor>);

/// `losses` and the heads' outputs `evaluate` scores beyond the loss.
fn outputs(net: &PretextNet, batch: &Batch) -> Result<Outputs> {
    let r = net.cnn.cnn(&batch.frames)?;
    let r = if net.frozen { r.detach() } else { r };
    let mut out = Vec::new();
    let (mut logits, mut free) = (None, None);
    if let (Some(head), Some(target)) = (&net.free_space, &batch.free_space) {
        let pred = head.forward(&r)?;
        out.push((Target::FreeSpace, (&pred - target)?.sqr()?.mean_all()?));
        free = Some(pred);
    }
    if let (Some(head), Some(target)) = (&net.depth, &batch.depth) {
        let pred = head.forward(&r)?;
        out.push((Target::Depth, (pred - target)?.sqr()?.mean_all()?));
    }
    if let (Some(head), Some(target)) = (&net.semantic, &batch.semantic) {
        let pred = head.forward(&r)?;
        out.push((Target::Semantic, bce_with_logits(&pred, target)?));
        logits = Some(pred);
    }
    if let Some((h0, h1)) = &net.egomotion {
        let (b, l) = (batch.b, batch.l);
        let f = r.dim(1)?;
        let r = r.reshape((b, l, f))?;
        let pairs = Tensor::cat(&[r.narrow(1, 0, l - 1)?, r.narrow(1, 1, l - 1)?], D::Minus1)?
            .reshape((b * (l - 1), 2 * f))?;
        let pred = h1.forward(&h0.forward_relu(&pairs)?)?;
        let se = (pred - &batch.egomotion)?.sqr()?.mean(1)?;
        let m = &batch.egomotion_mask;
        let n = m.sum_all()?.to_scalar::<f32>()?.max(1.0) as f64;
        out.push((Target::Egomotion, ((se * m)?.sum_all()? / n)?));
    }
    Ok((out, logits, free))
}

fn baseline_of(base: &Baselines, t: Target) -> f64 {
    match t {
        Target::Depth => base.depth_mse,
        Target::Egomotion => base.egomotion_mse,
        Target::Semantic => base.semantic_mse,
        Target::FreeSpace => base.free_space_mse,
    }
}

fn evaluate(
    net: &PretextNet,
    val: &DatasetReader,
    cfg: &EncoderPretrainConfig,
    base: &Baselines,
    dev: &Device,
) -> Result<Vec<Score>> {
    let mut acc: std::collections::BTreeMap<Target, (f64, f64, usize)> = Default::default();
    let mut presence = PresenceScores::default();
    // (−predicted free metres ahead, blocked ahead) per frame.
    let mut blocked: Vec<(f32, bool)> = Vec::new();
    for w in val
        .windows(&window_config(cfg, 12345, true))?
        .take(cfg.val_batches)
    {
        let batch = to_batch(&w?, cfg, dev)?;
        let (ls, logits, free) = outputs(net, &batch)?;
        if let (Some(p), Some(y)) = (free, &batch.free_space) {
            let ahead = FREE_SPACE_AHEAD;
            let (p, y) = (p.to_vec2::<f32>()?, y.to_vec2::<f32>()?);
            blocked.extend(
                p.iter()
                    .zip(&y)
                    .map(|(p, y)| (-p[ahead], y[ahead] * FREE_SPACE_MAX < CLEAR_AHEAD)),
            );
        }
        for (t, l) in ls {
            let e = acc.entry(t).or_default();
            e.0 += l.to_scalar::<f32>()? as f64;
            e.1 += baseline_on(&batch, base, t)?;
            e.2 += 1;
        }
        if let (Some(l), Some(y)) = (logits, &batch.semantic) {
            presence.add(
                &l.flatten_all()?.to_vec1::<f32>()?,
                &y.flatten_all()?.to_vec1::<f32>()?,
                &batch.large,
                cfg.semantic_cells(),
                cfg.semantic_near.is_some(),
            );
        }
    }
    if acc.is_empty() {
        bail!(
            "{}: no validation windows of {} steps",
            cfg.val.display(),
            cfg.window
        );
    }
    Ok(acc
        .into_iter()
        .map(|(target, (loss, b, n))| {
            let (loss, b) = (loss / n as f64, b / n as f64);
            Score {
                target,
                loss,
                baseline_loss: b,
                explained: 1.0 - loss / b,
                auc: (target == Target::Semantic)
                    .then(|| presence.mean_auc())
                    .flatten(),
                auc_large: (target == Target::Semantic)
                    .then(|| presence.mean_auc_large())
                    .flatten(),
                auc_near: (target == Target::Semantic)
                    .then(|| presence.mean_auc_near())
                    .flatten(),
                auc_blocked: (target == Target::FreeSpace)
                    .then(|| auc(&blocked))
                    .flatten(),
            }
        })
        .collect())
}

/// The error of predicting the training mean on this (validation) batch.
fn baseline_on(batch: &Batch, base: &Baselines, t: Target) -> Result<f64> {
    let dev = batch.frames.device();
    let per_cell = |target: Option<&Tensor>, mean: Option<&Vec<f32>>| -> Result<f64> {
        let target = target.context("grid target batch")?;
        let mean = mean.context("grid target baseline")?;
        let m = Tensor::from_slice(mean, (1, mean.len()), dev)?;
        Ok(target
            .broadcast_sub(&m)?
            .sqr()?
            .mean_all()?
            .to_scalar::<f32>()? as f64)
    };
    Ok(match t {
        Target::Depth => per_cell(batch.depth.as_ref(), base.depth.as_ref())?,
        Target::FreeSpace => per_cell(batch.free_space.as_ref(), base.free_space.as_ref())?,
        Target::Semantic => {
            let y = batch.semantic.as_ref().context("semantic target batch")?;
            let prior = base.semantic.as_ref().context("semantic baseline")?;
            bce_of_prior(&y.flatten_all()?.to_vec1::<f32>()?, prior)
        }
        Target::Egomotion => {
            let m = Tensor::from_slice(&base.egomotion, (1, 3), dev)?;
            let se = batch.egomotion.broadcast_sub(&m)?.sqr()?.mean(1)?;
            let mask = &batch.egomotion_mask;
            let n = mask.sum_all()?.to_scalar::<f32>()?.max(1.0) as f64;
            (se * mask)?.sum_all()?.to_scalar::<f32>()? as f64 / n
        }
    })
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
