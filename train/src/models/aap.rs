//! The Action Adaptive Policy: state encoder → policy GRU (belief b_t);
//! action-impact encoder → per-action embeddings; order-invariant head →
//! logits and value; forward head → predicted state change per action.

use super::config::ModelConfig;
use super::encoders::{GoalEmbedder, VisualEncoder};
use super::heads::{ForwardHead, OrderInvariantHead};
use super::impact::ActionImpactEncoder;
use crate::nn::GruCell;
use crate::policy::{Obs, Policy, PolicyOutput, RecState};
use candle_core::{DType, Device, Result, Tensor, D};
use candle_nn::VarBuilder;

pub struct Aap {
    pub cfg: ModelConfig,
    visual: VisualEncoder,
    goal: GoalEmbedder,
    policy_gru: GruCell,
    pub impact: ActionImpactEncoder,
    pub head: OrderInvariantHead,
    pub forward_head: ForwardHead,
    device: Device,
}

impl Aap {
    pub fn new(vb: VarBuilder, cfg: &ModelConfig) -> Result<Aap> {
        cfg.validate().map_err(candle_core::Error::msg)?;
        let h_dim = cfg.visual_features + GoalEmbedder::dim(cfg);
        Ok(Aap {
            cfg: cfg.clone(),
            visual: VisualEncoder::new(vb.pp("visual"), cfg)?,
            goal: GoalEmbedder::new(vb.pp("goal"), cfg)?,
            policy_gru: GruCell::new(vb.pp("policy_gru"), h_dim, cfg.belief)?,
            impact: ActionImpactEncoder::new(vb.pp("impact"), cfg)?,
            head: OrderInvariantHead::new(vb.pp("head"), cfg)?,
            forward_head: ForwardHead::new(vb.pp("forward_head"), cfg)?,
            device: vb.device().clone(),
        })
    }
}

impl Aap {
    /// r_t and g_t for a batch (run over all T·B steps at once when training:
    /// only the GRUs need to step through time).
    pub fn encode(&self, obs: &Obs) -> Result<(Tensor, Option<Tensor>)> {
        Ok((
            self.visual.forward(obs.input)?,
            self.goal.forward(obs.goal)?,
        ))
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
        let h = match g {
            Some(g) => Tensor::cat(&[r_t, g], D::Minus1)?,
            None => r_t.clone(),
        };
        let belief = self.policy_gru.forward(&h, &s.belief)?;
        let (logits, value) = self.head.forward(&emb, &belief)?;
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

impl Policy for Aap {
    fn initial_state(&self, b: usize) -> Result<RecState> {
        let c = &self.cfg;
        Ok(RecState {
            belief: Tensor::zeros((b, c.belief), DType::F32, &self.device)?,
            memory: Tensor::zeros((b, c.num_actions, c.impact), DType::F32, &self.device)?,
            prev_feature: Tensor::zeros((b, c.visual_features), DType::F32, &self.device)?,
            prev_goal: Tensor::zeros((b, 2), DType::F32, &self.device)?,
            prev_action: Tensor::zeros(b, DType::U32, &self.device)?,
            valid: Tensor::zeros(b, DType::F32, &self.device)?,
        })
    }

    fn step(&self, obs: &Obs, s: &RecState) -> Result<(PolicyOutput, RecState)> {
        let (r_t, g) = self.encode(obs)?;
        self.step_encoded(&r_t, g.as_ref(), obs.goal, s)
    }
}
