//! The state encoder: `VisualEncoder` (a small CNN on the frame, or an MLP
//! on a state vector) and `GoalEmbedder`, concatenated into h_t.

use super::config::{conv_output, FrameEncoder, GoalKind, InputKind, ModelConfig};
use crate::nn::{linear, Linear};
use candle_core::{DType, Module, Result, Tensor, D};
use candle_nn::{conv2d, embedding, Conv2d, Conv2dConfig, Embedding, VarBuilder};

/// r_t: a CNN for frames (Nature-DQN-like, sized for 64×64 on a CPU; the
/// paper uses frozen CLIP), or a 3-layer MLP for state vectors. With a
/// pretrained CNN (`FrameEncoder::Pretrained`) the CNN ends in its own
/// feature size and a trained layer (`adapter`) maps that to r_t.
pub struct VisualEncoder {
    convs: Vec<Conv2d>,
    strides: Vec<usize>,
    mlp: Vec<Linear>,
    out: Linear,
    adapter: Option<Linear>,
    /// The pretrained encoder's semantic head: features → logits of each
    /// ObjectNav category in each grid cell, `[N, CATEGORIES · cells]`.
    detector: Option<Linear>,
    /// The CNN's output size (where a frozen input's detector logits start).
    features: usize,
    /// The CNN is frozen: `forward` takes its features, not frames.
    frozen: bool,
}

impl VisualEncoder {
    pub fn new(vb: VarBuilder, cfg: &ModelConfig) -> Result<Self> {
        match cfg.input {
            InputKind::Visual { width, height } => {
                let [c0, c1, c2] = cfg.conv_channels;
                let mut convs = Vec::new();
                for (i, (&(cin, cout), &[k, s])) in [(3, c0), (c0, c1), (c1, c2)]
                    .iter()
                    .zip(&cfg.conv_geometry)
                    .enumerate()
                {
                    let c = Conv2dConfig {
                        stride: s,
                        ..Default::default()
                    };
                    convs.push(conv2d(cin, cout, k, c, vb.pp(format!("conv{i}")))?);
                }
                let (w, h) = conv_output(&cfg.conv_geometry, width, height).ok_or_else(|| {
                    candle_core::Error::Msg(format!(
                        "{width}x{height} frames are too small for conv_geometry {:?}",
                        cfg.conv_geometry
                    ))
                })?;
                let (cnn_out, adapter, frozen) = match cfg.frame_encoder {
                    FrameEncoder::Learned => (cfg.visual_features, None, false),
                    FrameEncoder::Pretrained {
                        features, frozen, ..
                    } => (
                        features,
                        Some(linear(features, cfg.visual_features, vb.pp("adapter"))?),
                        frozen,
                    ),
                };
                let detector = match cfg.detector_cells() {
                    0 => None,
                    cells => Some(linear(
                        cnn_out,
                        DETECTOR_CATEGORIES * cells,
                        vb.pp("detector"),
                    )?),
                };
                let out = linear(c2 * w * h, cnn_out, vb.pp("fc"))?;
                Ok(VisualEncoder {
                    convs,
                    strides: cfg.conv_geometry.iter().map(|g| g[1]).collect(),
                    mlp: vec![],
                    out,
                    adapter,
                    detector,
                    features: cnn_out,
                    frozen,
                })
            }
            InputKind::State { dim } => {
                let hdim = cfg.state_hidden;
                let mlp = vec![
                    linear(dim, hdim, vb.pp("mlp0"))?,
                    linear(hdim, hdim, vb.pp("mlp1"))?,
                ];
                let out = linear(hdim, cfg.visual_features, vb.pp("fc"))?;
                Ok(VisualEncoder {
                    convs: vec![],
                    strides: vec![],
                    mlp,
                    out,
                    adapter: None,
                    detector: None,
                    features: cfg.visual_features,
                    frozen: false,
                })
            }
        }
    }

    /// The CNN (or state MLP) alone: `[N, 3, H, W]` frames in [0, 1] (or
    /// `[N, dim]` states) → `[N, features]`.
    pub fn cnn(&self, x: &Tensor) -> Result<Tensor> {
        let mut x = x.clone();
        for (i, (c, &stride)) in self.convs.iter().zip(&self.strides).enumerate() {
            // im2col + matmul with a hand-written backward and no image gradient
            // (nn::fused::conv2d_relu): candle's conv backward was the measured
            // bottleneck of the visual update.
            let bias = c.bias().expect("conv layers have a bias");
            x = crate::nn::ops::conv2d_relu(&x, c.weight(), bias, stride, i > 0)?;
        }
        if !self.convs.is_empty() {
            x = x.flatten_from(1)?;
        }
        for l in &self.mlp {
            x = l.forward_relu(&x)?;
        }
        self.out.forward_relu(&x)
    }

    /// What `forward` takes for these frames: the frames, or the frozen
    /// CNN's features (no gradient), followed by its detector's logits
    /// when it has one.
    pub fn preprocess(&self, x: &Tensor) -> Result<Tensor> {
        if !self.frozen {
            return Ok(x.clone());
        }
        let f = self.cnn(x)?;
        Ok(match &self.detector {
            Some(d) => Tensor::cat(&[&f, &d.forward(&f)?], D::Minus1)?,
            None => f,
        }
        .detach())
    }

    /// `preprocess`'s output → r_t `[N, visual_features]`.
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        Ok(self.forward_parts(x)?.0)
    }

    /// `preprocess`'s output → r_t and, with a detector, its logits
    /// `[N, CATEGORIES · cells]`.
    pub fn forward_parts(&self, x: &Tensor) -> Result<(Tensor, Option<Tensor>)> {
        let (f, det) = if self.frozen {
            let f = x.narrow(D::Minus1, 0, self.features)?;
            let det = match &self.detector {
                Some(_) => {
                    Some(x.narrow(D::Minus1, self.features, x.dim(D::Minus1)? - self.features)?)
                }
                None => None,
            };
            (f, det)
        } else {
            let f = self.cnn(x)?;
            let det = self.detector.as_ref().map(|d| d.forward(&f)).transpose()?;
            (f, det)
        };
        let r = match &self.adapter {
            Some(a) => a.forward_relu(&f)?,
            None => f,
        };
        Ok((r, det))
    }
}

/// The categories a detector scores (the ObjectNav set).
pub(crate) const DETECTOR_CATEGORIES: usize = render::tasks::OBJECTNAV_CATEGORIES.len();

/// The detector's logits `[N, CATEGORIES · cells]` → those of each row's
/// target category `goal` (`[N]` u32), `[N, cells]`.
pub(crate) fn target_cells(det: &Tensor, goal: &Tensor, cells: usize) -> Result<Tensor> {
    let n = goal.dim(0)?;
    let det = det.reshape((n, DETECTOR_CATEGORIES, cells))?;
    let idx = goal
        .reshape((n, 1, 1))?
        .broadcast_as((n, 1, cells))?
        .contiguous()?;
    det.gather(&idx, 1)?.squeeze(1)
}

/// g_t: an MLP on (ρ, cos φ, sin φ) for PointNav, a category embedding for
/// ObjectNav, nothing when the goal is part of the state. With a pretrained
/// detector (`FrameEncoder::Pretrained::detector_cells`), ObjectNav's g_t
/// also carries the detector's probability of the target category in each
/// grid cell of the frame: where a frozen CLIP policy compares the frame
/// with the goal's embedding, this one reads the comparison off a head
/// pretrained on the renderer's instance masks.
pub enum GoalEmbedder {
    Point(Linear),
    /// The embedding, and the detector's cells (0: none).
    Object(Embedding, usize),
    None,
}

impl GoalEmbedder {
    pub fn new(vb: VarBuilder, cfg: &ModelConfig) -> Result<Self> {
        Ok(match cfg.goal {
            GoalKind::PointNav => GoalEmbedder::Point(linear(3, cfg.goal_dim, vb.pp("point"))?),
            GoalKind::ObjectNav { categories } => GoalEmbedder::Object(
                embedding(categories, cfg.goal_dim, vb.pp("object"))?,
                cfg.detector_cells(),
            ),
            GoalKind::None => GoalEmbedder::None,
        })
    }

    pub fn dim(cfg: &ModelConfig) -> usize {
        match cfg.goal {
            GoalKind::None => 0,
            GoalKind::ObjectNav { .. } => cfg.goal_dim + cfg.detector_cells(),
            GoalKind::PointNav => cfg.goal_dim,
        }
    }

    /// PointNav: `[N, 2]` (ρ, φ); ObjectNav: `[N]` u32 category indices.
    /// `detector`: `VisualEncoder::forward_parts`'s logits.
    pub fn forward(
        &self,
        goal: Option<&Tensor>,
        detector: Option<&Tensor>,
    ) -> Result<Option<Tensor>> {
        if let (GoalEmbedder::Object(e, cells), Some(g)) = (self, goal) {
            if *cells > 0 {
                let det = detector.ok_or_else(|| {
                    candle_core::Error::msg("this model's goal needs its encoder's detector")
                })?;
                let seen = candle_nn::ops::sigmoid(&target_cells(det, g, *cells)?)?;
                return Ok(Some(Tensor::cat(&[e.forward(g)?, seen], D::Minus1)?));
            }
        }
        match (self, goal) {
            (GoalEmbedder::None, _) => Ok(None),
            (GoalEmbedder::Point(l), Some(g)) => {
                let rho = g.narrow(D::Minus1, 0, 1)?;
                let phi = g.narrow(D::Minus1, 1, 1)?;
                let feat = Tensor::cat(&[rho, phi.cos()?, phi.sin()?], D::Minus1)?;
                Ok(Some(l.forward_relu(&feat)?))
            }
            (GoalEmbedder::Object(e, _), Some(g)) => Ok(Some(e.forward(g)?)),
            (_, None) => candle_core::bail!("this model needs a goal input"),
        }
    }
}

/// The state encoder and the policy GRU shared by every model:
/// h_t = [r_t, g_t] → GRU → belief b_t.
pub struct StateEncoder {
    pub visual: VisualEncoder,
    pub goal: GoalEmbedder,
    gru: crate::nn::GruCell,
}

impl StateEncoder {
    pub fn new(vb: VarBuilder, cfg: &ModelConfig) -> Result<Self> {
        let h_dim = cfg.visual_features + GoalEmbedder::dim(cfg);
        Ok(StateEncoder {
            visual: VisualEncoder::new(vb.pp("visual"), cfg)?,
            goal: GoalEmbedder::new(vb.pp("goal"), cfg)?,
            gru: crate::nn::GruCell::new(vb.pp("policy_gru"), h_dim, cfg.belief)?,
        })
    }

    /// (r_t, g_t) for a batch of observations.
    pub fn encode(&self, obs: &crate::policy::Obs) -> Result<(Tensor, Option<Tensor>)> {
        let (r, det) = self.visual.forward_parts(obs.input)?;
        Ok((r, self.goal.forward(obs.goal, det.as_ref())?))
    }

    /// One step of the part every model shares: (r_t, b_t).
    pub fn step(
        &self,
        obs: &crate::policy::Obs,
        s: &crate::policy::RecState,
    ) -> Result<(Tensor, Tensor)> {
        let (r, g) = self.encode(obs)?;
        let belief = self.belief(&r, g.as_ref(), &s.belief)?;
        Ok((r, belief))
    }

    /// b_t for every step of a sequence, reset where episodes start.
    pub fn sequence(
        &self,
        seq: &crate::policy::Sequence,
        init: &crate::policy::RecState,
    ) -> Result<Tensor> {
        let (r, g) = self.encode(&seq.obs)?;
        let keep = seq.starts.affine(-1.0, 1.0)?;
        self.belief_sequence(&r, g.as_ref(), &init.belief, &keep)
    }

    /// b_t for every step of a time-major `[T·B, ...]` sequence: the input
    /// projection runs once over all steps, the recurrence as one fused op;
    /// `keep` `[T, B]` is 0 where the belief resets before step t.
    pub fn belief_sequence(
        &self,
        r: &Tensor,
        g: Option<&Tensor>,
        init: &Tensor,
        keep: &Tensor,
    ) -> Result<Tensor> {
        let (t_len, b) = keep.dims2()?;
        let xp = self.gru.project_input(&self.gru_input(r, g)?)?;
        // The impact memory's scan with one row that every step writes
        // (`nn::fused::memory_scan`: one op, not ~15 graph nodes a step).
        let dev = r.device();
        let row = Tensor::zeros((t_len, b), DType::U32, dev)?;
        let every = Tensor::ones((t_len, b), DType::F32, dev)?;
        crate::nn::ops::memory_scan(
            &xp,
            &init.unsqueeze(1)?,
            self.gru.weight_hh(),
            self.gru.bias_hh(),
            None,
            &row,
            &every,
            keep,
        )?
        .reshape((t_len * b, self.gru.hidden_size()))
    }

    /// `belief_sequence` as the step loop (the reference it is tested against).
    #[cfg(test)]
    pub(crate) fn belief_sequence_composed(
        &self,
        r: &Tensor,
        g: Option<&Tensor>,
        init: &Tensor,
        keep: &Tensor,
    ) -> Result<Tensor> {
        let (t_len, b) = keep.dims2()?;
        let xp = self.gru.project_input(&self.gru_input(r, g)?)?;
        let mut belief = init.clone();
        let mut out = Vec::with_capacity(t_len);
        for t in 0..t_len {
            let k = keep.get(t)?.unsqueeze(1)?;
            belief = self
                .gru
                .step(&xp.narrow(0, t * b, b)?, &belief.broadcast_mul(&k)?)?;
            out.push(belief.clone());
        }
        Tensor::cat(&out, 0)
    }

    /// The policy GRU's input: [r_t, g_t].
    fn gru_input(&self, r: &Tensor, g: Option<&Tensor>) -> Result<Tensor> {
        match g {
            Some(g) => Tensor::cat(&[r, g], D::Minus1),
            None => Ok(r.clone()),
        }
    }

    /// b_t from r_t, g_t and b_{t-1}.
    pub fn belief(&self, r_t: &Tensor, g: Option<&Tensor>, prev: &Tensor) -> Result<Tensor> {
        self.gru.forward(&self.gru_input(r_t, g)?, prev)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::nn::init::{seeded_var_builder_with_dtype, sorted_vars};
    use candle_core::{Device, Var};

    /// The fused belief scan against the step loop: values and the
    /// gradients of its input, start and every parameter, with resets.
    #[test]
    fn fused_belief_sequence_equals_the_step_loop() -> Result<()> {
        let dev = Device::Cpu;
        let cfg = ModelConfig {
            belief: 5,
            ..ModelConfig::particle(6)
        };
        let (vm, vb) = seeded_var_builder_with_dtype(8, DType::F64, &dev);
        let enc = StateEncoder::new(vb, &cfg)?;
        let (t, b) = (6, 3);
        let seq = |n: usize, k: f64| -> Result<Tensor> {
            Tensor::from_vec((0..n).map(|i| (i as f64 * k).cos()).collect(), n, &dev)
        };
        let r = Var::from_tensor(
            &seq(t * b * cfg.visual_features, 0.3)?.reshape((t * b, cfg.visual_features))?,
        )?;
        let init = Var::from_tensor(&seq(b * 5, 0.7)?.reshape((b, 5))?)?;
        let keep: Vec<f64> = (0..t * b)
            .map(|i| if i % 7 == 4 { 0.0 } else { 1.0 })
            .collect();
        let keep = Tensor::from_vec(keep, (t, b), &dev)?;
        let c = seq(t * b * 5, 1.3)?.reshape((t * b, 5))?;
        let fused = enc.belief_sequence(r.as_tensor(), None, init.as_tensor(), &keep)?;
        let composed =
            enc.belief_sequence_composed(r.as_tensor(), None, init.as_tensor(), &keep)?;
        let diff = |a: &Tensor, b: &Tensor| -> Result<f64> {
            (a - b)?.abs()?.max_all()?.to_scalar::<f64>()
        };
        assert!(diff(&fused, &composed)? < 1e-12);
        let gf = (&fused * &c)?.sum_all()?.backward()?;
        let gc = (&composed * &c)?.sum_all()?.backward()?;
        let mut vars = vec![
            ("r".to_string(), r.clone()),
            ("init".to_string(), init.clone()),
        ];
        vars.extend(
            sorted_vars(&vm)
                .into_iter()
                .filter(|(n, _)| n.starts_with("policy_gru")),
        );
        assert_eq!(vars.len(), 6);
        for (name, v) in vars {
            let (got, want) = (gf.get(v.as_tensor()), gc.get(v.as_tensor()));
            assert!(
                diff(got.expect(&name), want.expect(&name))? < 1e-12,
                "{name}"
            );
        }
        Ok(())
    }
}
