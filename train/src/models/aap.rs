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

impl Policy for Aap {
    fn initial_state(&self, b: usize) -> Result<RecState> {
        let c = &self.cfg;
        Ok(RecState {
            belief: Tensor::zeros((b, c.belief), DType::F32, &self.device)?,
            memory: Tensor::zeros((b, c.num_actions, c.impact), DType::F32, &self.device)?,
            prev_feature: Tensor::zeros((b, c.visual_features), DType::F32, &self.device)?,
            prev_action: Tensor::zeros(b, DType::U32, &self.device)?,
            valid: Tensor::zeros(b, DType::F32, &self.device)?,
        })
    }

    fn step(&self, obs: &Obs, s: &RecState) -> Result<(PolicyOutput, RecState)> {
        let r_t = self.visual.forward(obs.input)?;
        let g = self.goal.forward(obs.goal)?;
        // On an episode's first step there is no r_{t-1}: use r_t itself.
        let v = s.valid.unsqueeze(1)?;
        let r_prev =
            (s.prev_feature.broadcast_mul(&v)? + r_t.broadcast_mul(&v.affine(-1.0, 1.0)?)?)?;
        let f = self
            .impact
            .state_change_feature(&r_t, &r_prev, g.as_ref())?;
        let memory = self
            .impact
            .update(&s.memory, &f, &s.prev_action, &s.valid)?;
        let emb = self.impact.embeddings(&memory)?;
        let h = match &g {
            Some(g) => Tensor::cat(&[&r_t, g], D::Minus1)?,
            None => r_t.clone(),
        };
        let belief = self.policy_gru.forward(&h, &s.belief)?;
        let (logits, value) = self.head.forward(&emb, &belief)?;
        let forward = self.forward_head.forward(&emb)?;
        let state = RecState {
            belief,
            memory,
            prev_feature: r_t,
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
