//! What the losses are measured against (the training means) and the
//! validation scores: explained share and ROC AUCs per target.

use super::config::{EncoderPretrainConfig, Target};
use super::net::{outputs, to_batch, window_config, Batch, PretextNet};
use crate::encoder::grids::{depth_grid, semantic_grid, CATEGORIES};
use crate::encoder::semantic::{auc, bce_of_prior, mean_entropy, PresenceScores};
use crate::obs::NAV_DELTA_SCALE;
use anyhow::{bail, Context, Result};
use candle_core::{Device, Tensor};
use dataset::reader::DatasetReader;
use dataset::schema::{FREE_SPACE_AHEAD, FREE_SPACE_LEN, FREE_SPACE_MAX};
use render::sim::END;
use render::tasks::wander::CLEAR_AHEAD;
use serde::{Deserialize, Serialize};
use std::path::Path;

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
pub(super) fn write_events(out: &Path, records: &[EvalRecord]) -> Result<()> {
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

/// The training means the losses are measured against.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub(super) struct Baselines {
    /// Per grid cell, `[G²]`.
    pub(super) depth: Option<Vec<f32>>,
    pub(super) egomotion: [f32; 3],
    /// Per grid cell and category, `[12·G²]`: the share of frames showing it.
    #[serde(default)]
    pub(super) semantic: Option<Vec<f32>>,
    /// Error of predicting those means on the training data (for semantic
    /// the BCE of that prior: the mean binary entropy of the cells).
    pub(super) depth_mse: f64,
    pub(super) egomotion_mse: f64,
    #[serde(default = "one")]
    pub(super) semantic_mse: f64,
    /// Per heading, `[5]`, and the MSE of predicting it.
    #[serde(default)]
    pub(super) free_space: Option<Vec<f32>>,
    #[serde(default = "one")]
    pub(super) free_space_mse: f64,
}

pub(super) fn one() -> f64 {
    1.0
}

pub(super) fn baselines(train: &DatasetReader, cfg: &EncoderPretrainConfig) -> Result<Baselines> {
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

pub(super) fn baseline_of(base: &Baselines, t: Target) -> f64 {
    match t {
        Target::Depth => base.depth_mse,
        Target::Egomotion => base.egomotion_mse,
        Target::Semantic => base.semantic_mse,
        Target::FreeSpace => base.free_space_mse,
    }
}

pub(super) fn evaluate(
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
pub(super) fn baseline_on(batch: &Batch, base: &Baselines, t: Target) -> Result<f64> {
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
