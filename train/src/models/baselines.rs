//! Baselines and ablations that share the AAP's parts (paper §5 and §5.1;
//! docs/PROTOCOL.md §Baselines):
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
    fn preprocess(&self, input: &Tensor) -> Result<Tensor> {
        self.state.visual.preprocess(input)
    }

    fn initial_state(&self, b: usize) -> Result<RecState> {
        zero_state(&self.cfg, b, &self.device)
    }

    fn step(&self, obs: &Obs, s: &RecState) -> Result<(PolicyOutput, RecState)> {
        let (r, belief) = self.state.step(obs, s)?;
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
        let belief = self.state.sequence(seq, init)?;
        let (logits, value) = self.head.forward(&belief)?;
        Ok(SequenceOutput {
            logits,
            value,
            forward: None,
            extra_loss: None,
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
    fn preprocess(&self, input: &Tensor) -> Result<Tensor> {
        self.state.visual.preprocess(input)
    }

    fn initial_state(&self, b: usize) -> Result<RecState> {
        zero_state(&self.cfg, b, &self.device)
    }

    fn step(&self, obs: &Obs, s: &RecState) -> Result<(PolicyOutput, RecState)> {
        let (r, belief) = self.state.step(obs, s)?;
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
        let belief = self.state.sequence(seq, init)?;
        let emb = self.table_for(belief.dim(0)?)?;
        let (logits, value) = self.head.forward(&emb, &belief)?;
        Ok(SequenceOutput {
            logits,
            value,
            forward: None,
            extra_loss: None,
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

/// The Model-Based baseline (paper §5, Appendix C): a forward model on the belief
/// predicts the state change of *every* action, those predictions are
/// embedded as the action embeddings, and a linear actor-critic reads
/// `[b_t, embeddings]`. The forward loss trains the predictions of the
/// actions taken (it is the model's `forward` output).
pub struct ModelBased {
    cfg: ModelConfig,
    state: StateEncoder,
    /// Forward model: `relu(W_b b_t + u_a) → Δs_a`; `u_a` is the one-hot
    /// half of `W [b; onehot(a)]`, one learned row per action.
    from_belief: candle_nn::Linear,
    per_action: Tensor,
    to_delta: candle_nn::Linear,
    embed: candle_nn::Linear,
    head: LinearActorCritic,
    device: Device,
}

impl ModelBased {
    pub fn new(vb: VarBuilder, cfg: &ModelConfig) -> Result<Self> {
        cfg.validate().map_err(candle_core::Error::msg)?;
        let h = cfg.forward_hidden;
        let init = crate::nn::init::pytorch_linear_init(cfg.belief + cfg.num_actions);
        Ok(ModelBased {
            cfg: cfg.clone(),
            state: StateEncoder::new(vb.clone(), cfg)?,
            from_belief: candle_nn::linear(cfg.belief, h, vb.pp("model_based.from_belief"))?,
            per_action: vb.get_with_hints((cfg.num_actions, h), "model_based.per_action", init)?,
            to_delta: candle_nn::linear(h, cfg.forward_out, vb.pp("model_based.to_delta"))?,
            embed: candle_nn::linear(cfg.forward_out, cfg.impact, vb.pp("model_based.embed"))?,
            head: LinearActorCritic::new(
                vb.pp("head"),
                cfg.belief + cfg.num_actions * cfg.impact,
                cfg.num_actions,
            )?,
            device: vb.device().clone(),
        })
    }

    /// Predictions `[N, A, k]`, logits and value from beliefs `[N, belief]`.
    fn heads(&self, belief: &Tensor) -> Result<(Tensor, Tensor, Tensor)> {
        use candle_core::Module;
        let hb = self.from_belief.forward(belief)?.unsqueeze(1)?; // [N, 1, H]
        let h = hb.broadcast_add(&self.per_action.unsqueeze(0)?)?.relu()?; // [N, A, H]
        let delta = self.to_delta.forward(&h)?; // [N, A, k]
        let emb = self.embed.forward(&delta)?.relu()?; // [N, A, d]
        let (logits, value) = self
            .head
            .forward(&Tensor::cat(&[belief, &emb.flatten_from(1)?], 1)?)?;
        Ok((delta, logits, value))
    }
}

impl Policy for ModelBased {
    fn preprocess(&self, input: &Tensor) -> Result<Tensor> {
        self.state.visual.preprocess(input)
    }

    fn initial_state(&self, b: usize) -> Result<RecState> {
        zero_state(&self.cfg, b, &self.device)
    }

    fn step(&self, obs: &Obs, s: &RecState) -> Result<(PolicyOutput, RecState)> {
        let (r, belief) = self.state.step(obs, s)?;
        let (delta, logits, value) = self.heads(&belief)?;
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
                forward: Some(delta),
            },
            state,
        ))
    }

    fn evaluate_sequence(&self, seq: &Sequence, init: &RecState) -> Result<SequenceOutput> {
        let belief = self.state.sequence(seq, init)?;
        let (delta, logits, value) = self.heads(&belief)?;
        Ok(SequenceOutput {
            logits,
            value,
            forward: Some(delta),
            extra_loss: None,
        })
    }
}
