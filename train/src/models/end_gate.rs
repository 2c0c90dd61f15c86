//! The `End` gate (`ModelConfig::end_gate`, ObjectNav): any model's `End`
//! logit plus log p(a target pixel within `semantic_near` metres), the
//! frozen detector's near cell for the episode's target.
//!
//! Why: an ObjectNav episode lasts hundreds of steps and ends at the first
//! `End`, so a small `End` probability in every state ends most episodes
//! far from any target (docs/RESULTS.md, "where the students stop"). The
//! gate makes `End` as unlikely as the detector finds a near target, and
//! the model's own `End` logit learns the rest. It has no parameters and
//! the detector is frozen, so the gradient is the model's as before.

use super::config::{FrameEncoder, ModelConfig};
use super::encoders::{target_cells, DETECTOR_CATEGORIES};
use crate::policy::{Obs, Policy, PolicyOutput, RecState, Sequence, SequenceOutput};
use candle_core::{Result, Tensor, D};

pub struct EndGate {
    inner: Box<dyn Policy>,
    /// Where the detector's logits start in a frozen input row.
    features: usize,
    /// Detector cells per category; the near cell is the last.
    cells: usize,
    end: usize,
    num_actions: usize,
}

impl EndGate {
    /// `inner` gated as `cfg` says (`cfg.validate()` has checked it can be).
    pub fn new(inner: Box<dyn Policy>, cfg: &ModelConfig) -> Result<Self> {
        cfg.validate().map_err(candle_core::Error::msg)?;
        let (
            FrameEncoder::Pretrained {
                features,
                detector_cells,
                ..
            },
            Some(end),
        ) = (cfg.frame_encoder, cfg.end_action)
        else {
            candle_core::bail!("model.end_gate needs a pretrained encoder and an End action");
        };
        Ok(EndGate {
            inner,
            features,
            cells: detector_cells,
            end,
            num_actions: cfg.num_actions,
        })
    }

    /// `[N, A]`: log σ(near logit of the target) in `End`'s column, 0 elsewhere.
    fn offset(&self, obs: &Obs) -> Result<Tensor> {
        let goal = obs
            .goal
            .ok_or_else(|| candle_core::Error::msg("the End gate needs the ObjectNav target"))?;
        let det = obs
            .input
            .narrow(D::Minus1, self.features, DETECTOR_CATEGORIES * self.cells)?;
        let near = target_cells(&det, goal, self.cells)?.narrow(1, self.cells - 1, 1)?;
        // log σ(x) = min(x, 0) − ln(1 + e^−|x|), finite for any x.
        let log_p = (near.minimum(0f32)? - near.abs()?.neg()?.exp()?.affine(1.0, 1.0)?.log()?)?;
        let mut column = vec![0f32; self.num_actions];
        column[self.end] = 1.0;
        let column = Tensor::from_vec(column, (1, self.num_actions), near.device())?;
        log_p.broadcast_mul(&column)
    }
}

impl Policy for EndGate {
    fn initial_state(&self, batch: usize) -> Result<RecState> {
        self.inner.initial_state(batch)
    }

    fn preprocess(&self, input: &Tensor) -> Result<Tensor> {
        self.inner.preprocess(input)
    }

    fn step(&self, obs: &Obs, state: &RecState) -> Result<(PolicyOutput, RecState)> {
        let (mut out, next) = self.inner.step(obs, state)?;
        out.logits = (out.logits + self.offset(obs)?)?;
        Ok((out, next))
    }

    fn record_actions(&self, state: &mut RecState, actions: &Tensor) -> Result<()> {
        self.inner.record_actions(state, actions)
    }

    fn evaluate_sequence(&self, seq: &Sequence, init: &RecState) -> Result<SequenceOutput> {
        let mut out = self.inner.evaluate_sequence(seq, init)?;
        out.logits = (out.logits + self.offset(&seq.obs)?)?;
        Ok(out)
    }

    fn trains_rl(&self) -> bool {
        self.inner.trains_rl()
    }

    fn trainable(&self, name: &str) -> bool {
        self.inner.trainable(name)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::models::{GoalKind, MODEL_NAMES};
    use crate::nn;
    use crate::policy::{Obs, Sequence};
    use candle_core::{DType, Device, Tensor};

    const FEATURES: usize = 24;
    const CELLS: usize = 5;

    fn config(end_gate: bool) -> ModelConfig {
        ModelConfig {
            goal: GoalKind::ObjectNav { categories: 12 },
            frame_encoder: FrameEncoder::Pretrained {
                features: FEATURES,
                frozen: true,
                detector_cells: CELLS,
                near_cell: true,
            },
            meta_every: 2,
            end_gate,
            ..ModelConfig::tiny(40, 40)
        }
    }

    /// Frozen inputs `[n, features + 12·cells]` whose target's near logit
    /// is `near[i % near.len()]`, and the targets `[n]`.
    fn inputs(n: usize, near: &[f32]) -> (Tensor, Tensor, Vec<f32>) {
        let width = FEATURES + DETECTOR_CATEGORIES * CELLS;
        let targets: Vec<u32> = (0..n).map(|i| (i * 5 % 12) as u32).collect();
        let mut v: Vec<f32> = (0..n * width).map(|i| (i as f32 * 0.37).sin()).collect();
        let mut want = vec![];
        for (i, &c) in targets.iter().enumerate() {
            let x = near[i % near.len()];
            v[i * width + FEATURES + c as usize * CELLS + CELLS - 1] = x;
            want.push(-(1.0 + (-x as f64).exp()).ln() as f32);
        }
        let dev = Device::Cpu;
        (
            Tensor::from_vec(v, (n, width), &dev).unwrap(),
            Tensor::from_vec(targets, n, &dev).unwrap(),
            want,
        )
    }

    /// Gated minus ungated logits, `[n, A]`, of the same weights.
    fn gate_effect(name: &str, n: usize, run: &dyn Fn(&dyn Policy) -> Tensor) -> Vec<Vec<f32>> {
        let logits = |gated: bool| {
            let (_vm, vb) = nn::seeded_var_builder(7, &Device::Cpu);
            let model = crate::models::build(name, vb, &config(gated)).unwrap();
            run(model.as_ref())
        };
        let d = (logits(true) - logits(false)).unwrap();
        assert_eq!(d.dims(), &[n, 16], "{name}");
        d.to_vec2().unwrap()
    }

    fn assert_end_column(name: &str, d: &[Vec<f32>], want: &[f32]) {
        for (row, w) in d.iter().zip(want) {
            for (a, &v) in row.iter().enumerate() {
                let expect = if a == 15 { *w } else { 0.0 };
                assert!(
                    (v - expect).abs() < 1e-4,
                    "{name}: action {a}: {v} vs {expect}"
                );
            }
        }
    }

    /// `End`'s logit moves by log σ(the target's near logit), in a step and
    /// over a sequence, for every model; no other logit moves.
    #[test]
    fn end_moves_by_the_log_probability_of_a_near_target() {
        let near = [-9.0, -1.0, 0.0, 3.0, 40.0, -40.0];
        let dev = Device::Cpu;
        for name in MODEL_NAMES {
            let n = 6;
            let (input, goal, want) = inputs(n, &near);
            let (drift, odo) = (
                Tensor::zeros((n, 2), DType::F32, &dev).unwrap(),
                Tensor::zeros((n, 3), DType::F32, &dev).unwrap(),
            );
            let obs = Obs {
                input: &input,
                goal: Some(&goal),
                drift: Some(&drift),
                odometry: Some(&odo),
            };
            let step = |m: &dyn Policy| {
                let s = m.initial_state(n).unwrap();
                m.step(&obs, &s).unwrap().0.logits
            };
            assert_end_column(name, &gate_effect(name, n, &step), &want);

            let (t, b) = (3, 2);
            let actions = Tensor::from_vec(vec![2u32, 15, 7, 3, 1, 0], (t, b), &dev).unwrap();
            let starts = Tensor::zeros((t, b), DType::F32, &dev).unwrap();
            let seq = Sequence {
                obs,
                actions: &actions,
                starts: &starts,
                t,
                b,
            };
            let sequence = |m: &dyn Policy| {
                let s = m.initial_state(b).unwrap();
                m.evaluate_sequence(&seq, &s).unwrap().logits
            };
            assert_end_column(name, &gate_effect(name, n, &sequence), &want);
        }
    }

    #[test]
    fn the_gate_is_refused_without_a_frozen_near_cell_or_objectnav() {
        let ok = config(true);
        assert!(ok.validate().is_ok());
        let no_near = ModelConfig {
            frame_encoder: FrameEncoder::Pretrained {
                features: FEATURES,
                frozen: true,
                detector_cells: 4,
                near_cell: false,
            },
            ..ok.clone()
        };
        let fine_tuned = ModelConfig {
            frame_encoder: FrameEncoder::Pretrained {
                features: FEATURES,
                frozen: false,
                detector_cells: CELLS,
                near_cell: true,
            },
            ..ok.clone()
        };
        let pointnav = ModelConfig {
            goal: GoalKind::PointNav,
            ..ok.clone()
        };
        for bad in [no_near, fine_tuned, pointnav] {
            let err = bad.validate().unwrap_err();
            assert!(err.contains("model.end_gate"), "{err}");
            let (_vm, vb) = nn::seeded_var_builder(1, &Device::Cpu);
            assert!(crate::models::build("embclip", vb, &bad).is_err());
        }
        assert!(config(false).validate().is_ok());
    }
}
