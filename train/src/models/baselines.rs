//! Baselines and ablations that share the AAP's parts (SPEC.md):
//! `EmbClip` (state encoder → GRU → linear actor-critic) and
//! `ActionSemantics` (the order-invariant head over learned per-action
//! embeddings: actions as identities, with no action-impact encoder).
//! LAC is `Aap::lac`.

use super::aap::zero_state;
use super::config::ModelConfig;
use super::encoders::StateEncoder;
use super::heads::{LinearActorCritic, OrderInvariantHead};
use crate::policy::{Obs, Policy, PolicyOutput, RecState, Sequence, SequenceOutput};
use candle_core::{Device, Result, Tensor};
use candle_nn::VarBuilder;

pub struct EmbClip {
    cfg: ModelConfig,
    state: StateEncoder,
    head: LinearActorCritic,
    device: Device,
}

impl EmbClip {
    pub fn new(vb: VarBuilder, cfg: &ModelConfig) -> Result<Self> {
        cfg.validate().map_err(candle_core::Error::msg)?;
        Ok(EmbClip {
            cfg: cfg.clone(),
            state: StateEncoder::new(vb.clone(), cfg)?,
            head: LinearActorCritic::new(vb.pp("head"), cfg.belief, cfg.num_actions)?,
            device: vb.device().clone(),
        })
    }
}

impl Policy for EmbClip {
    fn initial_state(&self, b: usize) -> Result<RecState> {
        zero_state(&self.cfg, b, &self.device)
    }

    fn step(&self, obs: &Obs, s: &RecState) -> Result<(PolicyOutput, RecState)> {
        let (r, g) = self.state.encode(obs)?;
        let belief = self.state.belief(&r, g.as_ref(), &s.belief)?;
        let (logits, value) = self.head.forward(&belief)?;
        let state = RecState {
            belief,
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
        let (r, g) = self.state.encode(&seq.obs)?;
        let keep = seq.starts.affine(-1.0, 1.0)?;
        let belief = self
            .state
            .belief_sequence(&r, g.as_ref(), &init.belief, &keep)?;
        let (logits, value) = self.head.forward(&belief)?;
        Ok(SequenceOutput {
            logits,
            value,
            forward: None,
        })
    }
}

pub struct ActionSemantics {
    cfg: ModelConfig,
    state: StateEncoder,
    /// One learned embedding per action, `[A, d]`.
    table: Tensor,
    head: OrderInvariantHead,
    device: Device,
}

impl ActionSemantics {
    pub fn new(vb: VarBuilder, cfg: &ModelConfig) -> Result<Self> {
        cfg.validate().map_err(candle_core::Error::msg)?;
        let init = candle_nn::Init::Randn {
            mean: 0.0,
            stdev: 0.1,
        };
        Ok(ActionSemantics {
            cfg: cfg.clone(),
            state: StateEncoder::new(vb.clone(), cfg)?,
            table: vb.get_with_hints((cfg.num_actions, cfg.impact), "action_embeddings", init)?,
            head: OrderInvariantHead::new(vb.pp("head"), cfg)?,
            device: vb.device().clone(),
        })
    }
}

impl Policy for ActionSemantics {
    fn initial_state(&self, b: usize) -> Result<RecState> {
        zero_state(&self.cfg, b, &self.device)
    }

    fn step(&self, obs: &Obs, s: &RecState) -> Result<(PolicyOutput, RecState)> {
        let (r, g) = self.state.encode(obs)?;
        let belief = self.state.belief(&r, g.as_ref(), &s.belief)?;
        let emb = self.table_for(belief.dim(0)?)?;
        let (logits, value) = self.head.forward(&emb, &belief)?;
        let state = RecState {
            belief,
            prev_feature: r,
            ..s.clone()
        };
        Ok((
            PolicyOutput {
                logits,
                value,
                embeddings: Some(emb),
                forward: None,
            },
            state,
        ))
    }

    fn evaluate_sequence(&self, seq: &Sequence, init: &RecState) -> Result<SequenceOutput> {
        let (r, g) = self.state.encode(&seq.obs)?;
        let keep = seq.starts.affine(-1.0, 1.0)?;
        let belief = self
            .state
            .belief_sequence(&r, g.as_ref(), &init.belief, &keep)?;
        let emb = self.table_for(belief.dim(0)?)?;
        let (logits, value) = self.head.forward(&emb, &belief)?;
        Ok(SequenceOutput {
            logits,
            value,
            forward: None,
        })
    }
}

impl ActionSemantics {
    fn table_for(&self, n: usize) -> Result<Tensor> {
        self.table
            .unsqueeze(0)?
            .broadcast_as((n, self.cfg.num_actions, self.cfg.impact))?
            .contiguous()
    }
}
