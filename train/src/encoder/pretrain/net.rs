//! The CNN with one head per target, the batches it reads and its losses.

use super::config::{EncoderPretrainConfig, Target};
use crate::encoder::grids::{depth_grid, semantic_grid, CATEGORIES};
use crate::encoder::semantic::{bce_with_logits, large_in_frame};
use crate::encoder::EncoderCard;
use crate::models::encoders::VisualEncoder;
use crate::nn::{linear, Linear};
use crate::obs::scaled_nav_delta;
use anyhow::{bail, Context, Result};
use candle_core::{Device, Module, Tensor, D};
use dataset::reader::{WindowBatch, WindowConfig};
use dataset::schema::{FREE_SPACE_LEN, FREE_SPACE_MAX};
use render::sim::END;

/// The CNN and one head per target.
pub(super) struct PretextNet {
    pub(super) cnn: VisualEncoder,
    /// A probe or a refit: the CNN's features carry no gradient.
    pub(super) frozen: bool,
    pub(super) depth: Option<Linear>,
    pub(super) egomotion: Option<(Linear, Linear)>,
    pub(super) semantic: Option<Linear>,
    pub(super) free_space: Option<Linear>,
}

impl PretextNet {
    pub(super) fn new(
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
pub(super) struct Batch {
    /// `[B·L, 3, H, W]`.
    pub(super) frames: Tensor,
    pub(super) b: usize,
    pub(super) l: usize,
    /// `[B·L, G²]` ln-depth per cell.
    pub(super) depth: Option<Tensor>,
    /// `[B·L, 12·cells]` category presence per grid cell (and near).
    pub(super) semantic: Option<Tensor>,
    /// `[B·L·12]`: the category covers `LARGE_PIXELS` or more (with `semantic`).
    pub(super) large: Vec<bool>,
    /// `[B·L, 5]` free floor per heading ÷ `FREE_SPACE_MAX`.
    pub(super) free_space: Option<Tensor>,
    /// `[B·(L−1), 3]` scaled Δs of each pair, and its mask (0 at `End`).
    pub(super) egomotion: Tensor,
    pub(super) egomotion_mask: Tensor,
}

pub(super) fn to_batch(
    w: &WindowBatch,
    cfg: &EncoderPretrainConfig,
    dev: &Device,
) -> Result<Batch> {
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

pub(super) fn window_config(cfg: &EncoderPretrainConfig, seed: u64, rgb: bool) -> WindowConfig {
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
pub(super) fn losses(net: &PretextNet, batch: &Batch) -> Result<Vec<(Target, Tensor)>> {
    Ok(outputs(net, batch)?.0)
}

/// Per-target errors, the semantic head's logits `[B·L, 12·G²]` and the
/// free-space head's outputs `[B·L, 5]`, where the net has them.
pub(super) type Outputs = (Vec<(Target, Tensor)>, Option<Tensor>, Option<Tensor>);

/// `losses` and the heads' outputs `evaluate` scores beyond the loss.
pub(super) fn outputs(net: &PretextNet, batch: &Batch) -> Result<Outputs> {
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
