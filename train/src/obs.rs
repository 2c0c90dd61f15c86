//! Environment observations → model input tensors, in one place so the
//! trainer, the evaluator and pretraining feed models the same way.

use crate::models::{GoalKind, InputKind, ModelConfig};
use anyhow::{bail, Result};
use candle_core::{DType, Device, Tensor};
use render::envs::nav::NavObs;

/// How the navigation Δs (Δx, Δz in metres, Δyaw in degrees) are scaled
/// wherever a model sees them, as forward-loss targets or as odometry: Δx,
/// Δz in decimetres (×10) and Δyaw in units of 30° (÷30), so every
/// component matters at weight 1.
pub const NAV_DELTA_SCALE: [f32; 3] = [10.0, 10.0, 1.0 / 30.0];

/// The particle Δpos/Δvel scale: raw changes of ~0.05 barely register.
pub const PARTICLE_DELTA_SCALE: f32 = 10.0;

/// A navigation Δ as models see it (`NAV_DELTA_SCALE`).
pub fn scaled_nav_delta(d: [f32; 3]) -> [f32; 3] {
    [0, 1, 2].map(|k| d[k] * NAV_DELTA_SCALE[k])
}

/// A batch of observations as tensors (`input` `[B, 3, H, W]` in [0, 1]
/// or `[B, dim]`; `goal` as `Obs::goal` documents).
pub struct ObsTensors {
    pub input: Tensor,
    pub goal: Option<Tensor>,
    /// The true drift (training only; see `Obs::drift`).
    pub drift: Option<Tensor>,
    /// Scaled Δs of the last action (see `Obs::odometry`).
    pub odometry: Option<Tensor>,
}

impl ObsTensors {
    pub fn as_obs(&self) -> crate::policy::Obs<'_> {
        crate::policy::Obs {
            input: &self.input,
            goal: self.goal.as_ref(),
            drift: self.drift.as_ref(),
            odometry: self.odometry.as_ref(),
        }
    }
}

/// RGB8 frames `[B·H·W·3]` (HWC) → `[B, 3, H, W]` f32 in [0, 1].
pub fn frames_to_tensor(rgb: &[u8], b: usize, h: usize, w: usize, dev: &Device) -> Result<Tensor> {
    if rgb.len() != b * h * w * 3 {
        bail!("{} frame bytes for {b} frames of {w}x{h} RGB", rgb.len());
    }
    Ok(Tensor::from_slice(rgb, (b, h, w, 3), dev)?
        .permute((0, 3, 1, 2))?
        .to_dtype(DType::F32)?
        .affine(1.0 / 255.0, 0.0)?
        .contiguous()?)
}

/// Visual observations for a model of config `cfg`. An empty frame (a
/// finished slot) is fed as black so batches keep their shape.
pub fn nav_obs_tensors(obs: &[&NavObs], cfg: &ModelConfig, dev: &Device) -> Result<ObsTensors> {
    let InputKind::Visual { width, height } = cfg.input else {
        bail!("navigation observations need a visual model (model.input is a state vector)");
    };
    let n = width * height * 3;
    let mut rgb = Vec::with_capacity(obs.len() * n);
    for o in obs {
        match o.rgb.len() {
            0 => rgb.resize(rgb.len() + n, 0),
            l if l == n => rgb.extend_from_slice(&o.rgb),
            l => bail!("a frame of {l} bytes but the model expects {width}x{height} RGB ({n})"),
        }
    }
    let input = frames_to_tensor(&rgb, obs.len(), height, width, dev)?;
    let goal = match cfg.goal {
        GoalKind::PointNav => {
            let g: Vec<f32> = obs.iter().flat_map(|o| o.gps_compass).collect();
            Some(Tensor::from_vec(g, (obs.len(), 2), dev)?)
        }
        GoalKind::ObjectNav { categories } => Some(category_tensor(
            obs.iter().map(|o| o.target),
            categories,
            dev,
        )?),
        GoalKind::None => None,
    };
    let odo: Vec<f32> = obs
        .iter()
        .flat_map(|o| scaled_nav_delta(o.odometry))
        .collect();
    Ok(ObsTensors {
        input,
        goal,
        drift: None,
        odometry: Some(Tensor::from_vec(odo, (obs.len(), 3), dev)?),
    })
}

/// ObjectNav targets as the model's goal: `[N]` u32 category indices (a
/// missing target, as in an inactive slot, reads as 0), refusing any
/// index the model does not know.
pub fn category_tensor(
    targets: impl ExactSizeIterator<Item = Option<u8>>,
    categories: usize,
    dev: &Device,
) -> Result<Tensor> {
    let n = targets.len();
    let mut g = Vec::with_capacity(n);
    for t in targets {
        let t = t.map_or(0, u32::from);
        if t as usize >= categories {
            bail!("target category {t} but the model knows {categories}");
        }
        g.push(t);
    }
    Ok(Tensor::from_vec(g, n, dev)?)
}

/// `nav_obs_tensors` over environment slots, an inactive slot (`None`)
/// fed as a black frame with zero readings so the batch keeps its shape.
pub fn nav_slot_tensors(
    obs: &[Option<&NavObs>],
    cfg: &ModelConfig,
    dev: &Device,
) -> Result<ObsTensors> {
    let blank = NavObs {
        rgb: Vec::new(),
        depth: None,
        semantic: None,
        gps_compass: [0.0; 2],
        target: None,
        odometry: [0.0; 3],
    };
    let refs: Vec<&NavObs> = obs.iter().map(|o| o.unwrap_or(&blank)).collect();
    nav_obs_tensors(&refs, cfg, dev)
}

/// State-vector observations `[B·dim]` row-major.
pub fn state_obs_tensors(states: &[f32], cfg: &ModelConfig, dev: &Device) -> Result<ObsTensors> {
    let InputKind::State { dim } = cfg.input else {
        bail!("state observations need a state-vector model (model.input is visual)");
    };
    if states.is_empty() || !states.len().is_multiple_of(dim) {
        bail!(
            "{} state values do not split into rows of {dim}",
            states.len()
        );
    }
    Ok(ObsTensors {
        input: Tensor::from_slice(states, (states.len() / dim, dim), dev)?,
        goal: None,
        drift: None,
        odometry: None,
    })
}

/// `Obs::odometry` for particles from the raw (Δpos, Δvel) rows `[B·4]`.
pub fn particle_odometry_tensor(raw: &[f32], dev: &Device) -> Result<Tensor> {
    use render::envs::particle::DELTA_DIM;
    let v: Vec<f32> = raw.iter().map(|d| d * PARTICLE_DELTA_SCALE).collect();
    Ok(Tensor::from_vec(
        v,
        (raw.len() / DELTA_DIM, DELTA_DIM),
        dev,
    )?)
}

/// `Obs::drift` for a batch: (d_m in decimetres, d_r / 180°) per env.
pub fn drift_tensor(drifts: &[(f32, f32)], dev: &Device) -> Result<Tensor> {
    let v: Vec<f32> = drifts
        .iter()
        .flat_map(|&(m, r)| [m * 10.0, r / 180.0])
        .collect();
    Ok(Tensor::from_vec(v, (drifts.len(), 2), dev)?)
}
