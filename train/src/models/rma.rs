//! RMA (Kumar et al. 2021) as the paper's baseline (§5, Appendix C): the EmbCLIP
//! policy with an extra latent c of the environment's dynamics in its head.
//! Stage 1: c = MLP(2→256→128→8) of the *true* drift (privileged; training
//! only). Stage 2 (`rma_stage = 2`, initialised from stage 1): a 1-D conv
//! adapter over the last 16 agent states and actions learns to predict the
//! stage-1 latent, everything else frozen; it is what runs at evaluation.
//!
//! The window of recent states lives in `RecState::memory` (`[B, 16, h]`).

use super::aap::zero_state;
use super::config::{GoalKind, InputKind, ModelConfig};
use super::encoders::StateEncoder;
use super::heads::LinearActorCritic;
use super::impact::one_hot;
use crate::nn::init::{linear, Linear};
use crate::policy::{Obs, Policy, PolicyOutput, RecState, Sequence, SequenceOutput};
use candle_core::{Device, Module, Result, Tensor, D};
use candle_nn::VarBuilder;

/// Agent states the adapter sees.
pub const HISTORY: usize = 16;
/// Size of the dynamics latent c.
pub const LATENT: usize = 8;
const CONV: usize = 32;
/// conv1: kernel 4, stride 2 (16 → 7); conv2: kernel 3, stride 1 (7 → 5).
const K1: (usize, usize) = (4, 2);
const K2: usize = 3;

pub struct Rma {
    cfg: ModelConfig,
    state: StateEncoder,
    encoder: [Linear; 3],
    conv1: Linear,
    conv2: Linear,
    adapter_out: Linear,
    head: LinearActorCritic,
    /// Width of one history entry: agent-state features + one-hot a_{t-1}.
    entry: usize,
    device: Device,
}

/// The agent's own readings in a history entry: the particle state vector,
/// PointNav's (ρ, cos φ, sin φ), nothing for ObjectNav.
fn state_features(cfg: &ModelConfig) -> usize {
    match (cfg.input, cfg.goal) {
        (InputKind::State { dim }, _) => dim,
        (_, GoalKind::PointNav) => 3,
        _ => 0,
    }
}

impl Rma {
    pub fn new(vb: VarBuilder, cfg: &ModelConfig) -> Result<Self> {
        cfg.validate().map_err(candle_core::Error::msg)?;
        let entry = state_features(cfg) + cfg.num_actions;
        let e = vb.pp("rma.encoder");
        let a = vb.pp("rma.adapter");
        let l1 = (HISTORY - K1.0) / K1.1 + 1;
        let l2 = l1 - K2 + 1;
        Ok(Rma {
            cfg: cfg.clone(),
            state: StateEncoder::new(vb.clone(), cfg)?,
            encoder: [
                linear(2, 256, e.pp("0"))?,
                linear(256, 128, e.pp("1"))?,
                linear(128, LATENT, e.pp("2"))?,
            ],
            conv1: linear(K1.0 * entry, CONV, a.pp("conv1"))?,
            conv2: linear(K2 * CONV, CONV, a.pp("conv2"))?,
            adapter_out: linear(l2 * CONV, LATENT, a.pp("out"))?,
            head: LinearActorCritic::new(vb.pp("head"), cfg.belief + LATENT, cfg.num_actions)?,
            entry,
            device: vb.device().clone(),
        })
    }

    /// Stage 1's latent of the true drift `[N, 2]`.
    fn encode_drift(&self, drift: Option<&Tensor>) -> Result<Tensor> {
        let Some(d) = drift else {
            candle_core::bail!(
                "RMA stage 1 needs the true drift, which only training provides; evaluate a stage-2 checkpoint"
            );
        };
        let h = self.encoder[0].forward_relu(d)?;
        let h = self.encoder[1].forward_relu(&h)?;
        self.encoder[2].forward(&h)
    }

    /// A 1-D convolution as one matmul over the unfolded windows of `x`
    /// (`[N, L, C]` → `[N, L', out]`).
    fn conv(x: &Tensor, layer: &Linear, k: usize, stride: usize) -> Result<Tensor> {
        let l = x.dim(1)?;
        let windows: Vec<Tensor> = (0..=(l - k) / stride)
            .map(|i| x.narrow(1, i * stride, k)?.flatten_from(1)?.unsqueeze(1))
            .collect::<Result<_>>()?;
        layer.forward_relu(&Tensor::cat(&windows, 1)?)
    }

    /// Stage 2's prediction of c from histories `[N, 16, h]`.
    fn adapt(&self, history: &Tensor) -> Result<Tensor> {
        let h = Self::conv(history, &self.conv1, K1.0, K1.1)?;
        let h = Self::conv(&h, &self.conv2, K2, 1)?;
        self.adapter_out.forward(&h.flatten_from(1)?)
    }

    /// This step's history entry `[B, h]`: the readings and a_{t-1} (zero
    /// at an episode's first step).
    fn entry(&self, obs: &Obs, s: &RecState) -> Result<Tensor> {
        let act = one_hot(
            &s.prev_action,
            self.cfg.num_actions,
            candle_core::DType::F32,
        )?
        .broadcast_mul(&s.valid.unsqueeze(1)?)?;
        let feat = match (self.cfg.input, self.cfg.goal, obs.goal) {
            (InputKind::State { .. }, _, _) => Some(obs.input.clone()),
            (_, GoalKind::PointNav, Some(g)) => {
                let rho = g.narrow(D::Minus1, 0, 1)?;
                let phi = g.narrow(D::Minus1, 1, 1)?;
                Some(Tensor::cat(&[rho, phi.cos()?, phi.sin()?], D::Minus1)?)
            }
            _ => None,
        };
        match feat {
            Some(f) => Tensor::cat(&[f, act], D::Minus1),
            None => Ok(act),
        }
    }

    fn push(history: &Tensor, entry: &Tensor) -> Result<Tensor> {
        Tensor::cat(
            &[history.narrow(1, 1, HISTORY - 1)?, entry.unsqueeze(1)?],
            1,
        )
    }

    fn latent(&self, drift: Option<&Tensor>, history: &Tensor) -> Result<Tensor> {
        match self.cfg.rma_stage {
            1 => self.encode_drift(drift),
            _ => self.adapt(history),
        }
    }
}

impl Policy for Rma {
    fn preprocess(&self, input: &Tensor) -> Result<Tensor> {
        self.state.visual.preprocess(input)
    }

    fn initial_state(&self, b: usize) -> Result<RecState> {
        let mut s = zero_state(&self.cfg, b, &self.device)?;
        s.memory = Tensor::zeros(
            (b, HISTORY, self.entry),
            candle_core::DType::F32,
            &self.device,
        )?;
        Ok(s)
    }

    fn step(&self, obs: &Obs, s: &RecState) -> Result<(PolicyOutput, RecState)> {
        let (r, belief) = self.state.step(obs, s)?;
        let history = Self::push(&s.memory, &self.entry(obs, s)?)?;
        let c = self.latent(obs.drift, &history)?;
        let (logits, value) = self.head.forward(&Tensor::cat(&[&belief, &c], 1)?)?;
        let state = RecState {
            belief,
            memory: history,
            prev_feature: r,
            ..s.clone()
        };
        Ok((
            PolicyOutput {
                logits,
                value,
                embeddings: None,
                forward: None,
            },
            state,
        ))
    }

    fn evaluate_sequence(&self, seq: &Sequence, init: &RecState) -> Result<SequenceOutput> {
        let (t_len, b) = (seq.t, seq.b);
        let belief = self.state.sequence(seq, init)?;
        let keep = seq.starts.affine(-1.0, 1.0)?;
        // The history window steps through time; the adapter then runs once.
        let mut s = init.clone();
        let mut windows = Vec::with_capacity(t_len);
        for t in 0..t_len {
            s.mask(&keep.get(t)?)?;
            let input = seq.obs.input.narrow(0, t * b, b)?;
            let goal = seq.obs.goal.map(|x| x.narrow(0, t * b, b)).transpose()?;
            let obs = Obs {
                input: &input,
                goal: goal.as_ref(),
                drift: None,
                odometry: None,
            };
            s.memory = Self::push(&s.memory, &self.entry(&obs, &s)?)?;
            windows.push(s.memory.clone());
            self.record_actions(&mut s, &seq.actions.get(t)?)?;
        }
        let history = Tensor::cat(&windows, 0)?;
        let (c, extra_loss) = match self.cfg.rma_stage {
            1 => (self.encode_drift(seq.obs.drift)?, None),
            _ => {
                let c = self.adapt(&history)?;
                // Regress onto the frozen stage-1 latent of the true drift.
                let target = self.encode_drift(seq.obs.drift)?.detach();
                let loss = (&c - target)?.sqr()?.mean_all()?;
                (c, Some(loss))
            }
        };
        let (logits, value) = self.head.forward(&Tensor::cat(&[&belief, &c], 1)?)?;
        Ok(SequenceOutput {
            logits,
            value,
            forward: None,
            extra_loss,
        })
    }

    fn trains_rl(&self) -> bool {
        self.cfg.rma_stage == 1
    }

    /// Stage 1 trains everything but the adapter; stage 2 only the adapter.
    fn trainable(&self, name: &str) -> bool {
        (self.cfg.rma_stage == 2) == name.starts_with("rma.adapter")
    }
}
