//! The one interface every model implements, so the trainer and the
//! evaluator never special-case a model: act on a batch, carry recurrent
//! state, reset one environment's slot.

use candle_core::{Result, Tensor};

/// What the model observes this step, batched over environments.
pub struct Obs<'a> {
    /// `[B, 3, H, W]` frames in [0, 1], or `[B, dim]` state vectors.
    pub input: &'a Tensor,
    /// PointNav `[B, 2]` (ρ, φ) f32; ObjectNav `[B]` u32; None if the goal is in `input`.
    pub goal: Option<&'a Tensor>,
}

/// Recurrent state shared in shape by all models (unused parts are empty).
#[derive(Clone, Debug)]
pub struct RecState {
    /// Policy GRU hidden state b_{t-1}, `[B, belief]`.
    pub belief: Tensor,
    /// Per-action memory of the action-impact encoder, `[B, A, H]`.
    pub memory: Tensor,
    /// The previous visual feature r_{t-1}, `[B, F]`.
    pub prev_feature: Tensor,
    /// The previous raw PointNav goal reading (ρ, φ), `[B, 2]` (zeros otherwise).
    pub prev_goal: Tensor,
    /// a_{t-1}, `[B]` u32.
    pub prev_action: Tensor,
    /// 1 where a previous step exists in this episode, `[B]` f32.
    pub valid: Tensor,
}

impl RecState {
    /// Zeroes environment `env`'s slot (a new episode starts there).
    pub fn reset_env(&mut self, env: usize) -> Result<()> {
        let b = self.valid.dim(0)?;
        let mut keep = vec![1f32; b];
        keep[env] = 0.0;
        let keep = Tensor::from_vec(keep, b, self.valid.device())?;
        let k2 = keep.unsqueeze(1)?;
        self.belief = self.belief.broadcast_mul(&k2)?;
        self.prev_feature = self.prev_feature.broadcast_mul(&k2)?;
        self.prev_goal = self.prev_goal.broadcast_mul(&k2)?;
        self.memory = self.memory.broadcast_mul(&k2.unsqueeze(2)?)?;
        self.valid = (&self.valid * &keep)?;
        Ok(())
    }
}

pub struct PolicyOutput {
    /// `[B, A]`.
    pub logits: Tensor,
    /// `[B]`.
    pub value: Tensor,
    /// Action embeddings `[B, A, d]` (models that have them).
    pub embeddings: Option<Tensor>,
    /// Forward-model prediction per action `[B, A, k]` (models that have one).
    pub forward: Option<Tensor>,
}

pub trait Policy {
    fn initial_state(&self, batch: usize) -> Result<RecState>;
    /// One step: the output for this observation and the state after it
    /// (before the action is chosen; see `record_actions`).
    fn step(&self, obs: &Obs, state: &RecState) -> Result<(PolicyOutput, RecState)>;
    /// Stores the actions just taken as a_{t-1} for the next step.
    fn record_actions(&self, state: &mut RecState, actions: &Tensor) -> Result<()> {
        state.prev_action = actions.clone();
        state.valid = state.valid.ones_like()?;
        Ok(())
    }
}
