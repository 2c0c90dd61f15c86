//! The Action Adaptive Policy: state encoder → policy GRU (belief b_t);
//! action-impact encoder → per-action embeddings; order-invariant head →
//! logits and value; forward head → predicted state change per action.

use super::config::ModelConfig;
use super::encoders::StateEncoder;
use super::heads::{ForwardHead, LinearActorCritic, OrderInvariantHead};
use super::impact::ActionImpactEncoder;
use crate::policy::{Obs, Policy, PolicyOutput, RecState, Sequence, SequenceOutput};
use candle_core::{DType, Device, Result, Tensor};
use candle_nn::VarBuilder;

/// How the action embeddings and the belief become logits and a value.
pub enum ActorCriticHead {
    /// The AAP's order-invariant transformer head.
    OrderInvariant(OrderInvariantHead),
    /// The LAC ablation: a linear head on [b_t, flattened embeddings].
    Linear(LinearActorCritic),
}

pub struct Aap {
    pub cfg: ModelConfig,
    state: StateEncoder,
    pub impact: ActionImpactEncoder,
    pub head: ActorCriticHead,
    pub forward_head: ForwardHead,
    device: Device,
}

impl Aap {
    pub fn new(vb: VarBuilder, cfg: &ModelConfig) -> Result<Aap> {
        let head = ActorCriticHead::OrderInvariant(OrderInvariantHead::new(vb.pp("head"), cfg)?);
        Self::with_head(vb, cfg, head)
    }

    /// The LAC ablation: the AAP with a linear actor-critic head.
    pub fn lac(vb: VarBuilder, cfg: &ModelConfig) -> Result<Aap> {
        let input = cfg.belief + cfg.num_actions * cfg.impact;
        let head = ActorCriticHead::Linear(LinearActorCritic::new(
            vb.pp("head"),
            input,
            cfg.num_actions,
        )?);
        Self::with_head(vb, cfg, head)
    }

    fn with_head(vb: VarBuilder, cfg: &ModelConfig, head: ActorCriticHead) -> Result<Aap> {
        cfg.validate().map_err(candle_core::Error::msg)?;
        Ok(Aap {
            cfg: cfg.clone(),
            state: StateEncoder::new(vb.clone(), cfg)?,
            impact: ActionImpactEncoder::new(vb.pp("impact"), cfg)?,
            head,
            forward_head: ForwardHead::new(vb.pp("forward_head"), cfg)?,
            device: vb.device().clone(),
        })
    }

    /// r_t and g_t for a batch (run over all T·B steps at once when training:
    /// only the GRUs need to step through time).
    pub fn encode(&self, obs: &Obs) -> Result<(Tensor, Option<Tensor>)> {
        self.state.encode(obs)
    }

    /// One step from already encoded r_t and g_t; `raw_goal` is the
    /// observation's goal input (PointNav's (ρ, φ) feeds the impact encoder).
    pub fn step_encoded(
        &self,
        r_t: &Tensor,
        g: Option<&Tensor>,
        raw_goal: Option<&Tensor>,
        s: &RecState,
    ) -> Result<(PolicyOutput, RecState)> {
        // On an episode's first step there is no t-1: use step t itself.
        let v = s.valid.unsqueeze(1)?;
        let blend = |prev: &Tensor, now: &Tensor| -> Result<Tensor> {
            prev.broadcast_mul(&v)? + now.broadcast_mul(&v.affine(-1.0, 1.0)?)?
        };
        let r_prev = blend(&s.prev_feature, r_t)?;
        let gps = match (self.cfg.goal, raw_goal) {
            (crate::models::GoalKind::PointNav, Some(now)) => {
                Some((now.clone(), blend(&s.prev_goal, now)?))
            }
            _ => None,
        };
        let f =
            self.impact
                .state_change_feature(r_t, &r_prev, g, gps.as_ref().map(|(a, b)| (a, b)))?;
        let memory = self
            .impact
            .update(&s.memory, &f, &s.prev_action, &s.valid)?;
        let emb = self.impact.embeddings(&memory)?;
        let belief = self.state.belief(r_t, g, &s.belief)?;
        let (logits, value) = match &self.head {
            ActorCriticHead::OrderInvariant(h) => h.forward(&emb, &belief)?,
            ActorCriticHead::Linear(h) => {
                h.forward(&Tensor::cat(&[&belief, &emb.flatten_from(1)?], 1)?)?
            }
        };
        let forward = self.forward_head.forward(&emb)?;
        let state = RecState {
            belief,
            memory,
            prev_feature: r_t.clone(),
            prev_goal: gps.map_or_else(|| s.prev_goal.clone(), |(now, _)| now),
            prev_action: s.prev_action.clone(),
            valid: s.valid.clone(),
        };
        Ok((
            PolicyOutput {
                logits,
                value,
                embeddings: Some(emb),
                forward: Some(forward),
            },
            state,
        ))
    }
}

/// Zero recurrent state of the shape every model uses.
pub fn zero_state(cfg: &ModelConfig, b: usize, device: &Device) -> Result<RecState> {
    Ok(RecState {
        belief: Tensor::zeros((b, cfg.belief), DType::F32, device)?,
        memory: Tensor::zeros((b, cfg.num_actions, cfg.impact), DType::F32, device)?,
        prev_feature: Tensor::zeros((b, cfg.visual_features), DType::F32, device)?,
        prev_goal: Tensor::zeros((b, 2), DType::F32, device)?,
        prev_action: Tensor::zeros(b, DType::U32, device)?,
        valid: Tensor::zeros(b, DType::F32, device)?,
    })
}

impl Policy for Aap {
    fn preprocess(&self, input: &Tensor) -> Result<Tensor> {
        self.state.visual.preprocess(input)
    }

    fn initial_state(&self, b: usize) -> Result<RecState> {
        zero_state(&self.cfg, b, &self.device)
    }

    fn step(&self, obs: &Obs, s: &RecState) -> Result<(PolicyOutput, RecState)> {
        let (r_t, g) = self.encode(obs)?;
        self.step_encoded(&r_t, g.as_ref(), obs.goal, s)
    }

    /// The step-by-step definition, with the encoders, f_t, the heads and
    /// the GRUs' input projections run over all T·B steps at once.
    fn evaluate_sequence(&self, seq: &Sequence, init: &RecState) -> Result<SequenceOutput> {
        let (t_len, b) = (seq.t, seq.b);
        let (r, g) = self.encode(&seq.obs)?;
        let keep = seq.starts.affine(-1.0, 1.0)?; // [T, B]
                                                  // valid_t: a previous step exists (recorded, and no reset at t).
        let ones = Tensor::ones((t_len.saturating_sub(1), b), DType::F32, &self.device)?;
        let recorded = Tensor::cat(&[init.valid.unsqueeze(0)?, ones], 0)?;
        let valid = (&keep * recorded)?;
        let v = valid.flatten_all()?.unsqueeze(1)?;
        // x_{t-1} for every step: the state's value at t = 0, else the
        // previous row; where there is no t-1, step t itself.
        let shift = |x: &Tensor, first: &Tensor| -> Result<Tensor> {
            let prev = Tensor::cat(&[first.clone(), x.narrow(0, 0, (t_len - 1) * b)?], 0)?;
            prev.broadcast_mul(&v)? + x.broadcast_mul(&v.affine(-1.0, 1.0)?)?
        };
        let r_prev = shift(&r, &init.prev_feature)?;
        let gps = match (self.cfg.goal, seq.obs.goal) {
            (crate::models::GoalKind::PointNav, Some(now)) => {
                Some((now.clone(), shift(now, &init.prev_goal)?))
            }
            _ => None,
        };
        let f = self.impact.state_change_feature(
            &r,
            &r_prev,
            g.as_ref(),
            gps.as_ref().map(|(a, b)| (a, b)),
        )?;
        let fp = self.impact.project(&f)?;
        let prev_actions = Tensor::cat(
            &[
                init.prev_action.unsqueeze(0)?,
                seq.actions.narrow(0, 0, t_len - 1)?,
            ],
            0,
        )?;
        let memory =
            self.impact
                .memory_sequence(&fp, &init.memory, &prev_actions, &valid, &keep)?;
        // `End`'s row replaced once for all T·B rows, not once per step.
        let emb = self.impact.embeddings(&memory)?;
        let belief = self
            .state
            .belief_sequence(&r, g.as_ref(), &init.belief, &keep)?;
        let (logits, value) = match &self.head {
            ActorCriticHead::OrderInvariant(h) => h.forward(&emb, &belief)?,
            ActorCriticHead::Linear(h) => {
                h.forward(&Tensor::cat(&[&belief, &emb.flatten_from(1)?], 1)?)?
            }
        };
        Ok(SequenceOutput {
            logits,
            value,
            forward: Some(self.forward_head.forward(&emb)?),
            extra_loss: None,
        })
    }
}
