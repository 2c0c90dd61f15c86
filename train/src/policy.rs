//! The one interface every model implements, so the trainer and the
//! evaluator never special-case a model: act on a batch, carry recurrent
//! state, reset one environment's slot.

use candle_core::{Result, Tensor};

/// What the model observes this step, batched over environments.
pub struct Obs<'a> {
    /// `[B, 3, H, W]` frames in [0, 1], or `[B, dim]` state vectors, as
    /// `Policy::preprocess` gives them.
    pub input: &'a Tensor,
    /// PointNav `[B, 2]` (ρ, φ) f32; ObjectNav `[B]` u32; None if the goal is in `input`.
    pub goal: Option<&'a Tensor>,
    /// Privileged information, training only: the episode's true drift
    /// `[B, 2]` (d_m in decimetres, d_r in units of 180°). Only RMA's first
    /// stage reads it; evaluation never provides it.
    pub drift: Option<&'a Tensor>,
    /// The agent-state change Δs that a_{t-1} caused, scaled as the forward
    /// loss scales it, `[B, k]` (zeros at an episode's start): an odometry
    /// reading. Only Meta-RL reads it (its test-time forward loss).
    pub odometry: Option<&'a Tensor>,
}

/// Recurrent state shared in shape by all models (unused parts are empty).
#[derive(Clone, Debug)]
pub struct RecState {
    /// Policy GRU hidden state b_{t-1}, `[B, belief]`.
    pub belief: Tensor,
    /// Model-specific memory per env: the action-impact encoder's row per
    /// action `[B, A, H]`; RMA's window of recent agent states `[B, 16, h]`.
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
        self.mask(&Tensor::from_vec(keep, b, self.valid.device())?)
    }

    /// Keeps slot `b` where `keep[b]` is 1 and zeroes it where 0 (`[B]` f32):
    /// `reset_env` for every env at once, and differentiable.
    pub fn mask(&mut self, keep: &Tensor) -> Result<()> {
        let k2 = keep.unsqueeze(1)?;
        self.belief = self.belief.broadcast_mul(&k2)?;
        self.prev_feature = self.prev_feature.broadcast_mul(&k2)?;
        self.prev_goal = self.prev_goal.broadcast_mul(&k2)?;
        self.memory = self.memory.broadcast_mul(&k2.unsqueeze(2)?)?;
        self.valid = (&self.valid * keep)?;
        Ok(())
    }

    /// The state of the envs `envs` (`[k]` u32 indices), in that order.
    pub fn index_select(&self, envs: &Tensor) -> Result<RecState> {
        Ok(RecState {
            belief: self.belief.index_select(envs, 0)?,
            memory: self.memory.index_select(envs, 0)?,
            prev_feature: self.prev_feature.index_select(envs, 0)?,
            prev_goal: self.prev_goal.index_select(envs, 0)?,
            prev_action: self.prev_action.index_select(envs, 0)?,
            valid: self.valid.index_select(envs, 0)?,
        })
    }

    /// The state of the `len` envs from `start` on.
    pub fn narrow(&self, start: usize, len: usize) -> Result<RecState> {
        let cut = |t: &Tensor| t.narrow(0, start, len);
        Ok(RecState {
            belief: cut(&self.belief)?,
            memory: cut(&self.memory)?,
            prev_feature: cut(&self.prev_feature)?,
            prev_goal: cut(&self.prev_goal)?,
            prev_action: cut(&self.prev_action)?,
            valid: cut(&self.valid)?,
        })
    }

    /// The states of consecutive groups of envs as one, in order (the
    /// inverse of cutting a state with `narrow`).
    pub fn cat(parts: &[RecState]) -> Result<RecState> {
        let join =
            |f: fn(&RecState) -> &Tensor| Tensor::cat(&parts.iter().map(f).collect::<Vec<_>>(), 0);
        Ok(RecState {
            belief: join(|s| &s.belief)?,
            memory: join(|s| &s.memory)?,
            prev_feature: join(|s| &s.prev_feature)?,
            prev_goal: join(|s| &s.prev_goal)?,
            prev_action: join(|s| &s.prev_action)?,
            valid: join(|s| &s.valid)?,
        })
    }

    /// The same state with every tensor cut from the autograd graph (the
    /// start of a rollout is a constant for the update).
    pub fn detach(&self) -> RecState {
        RecState {
            belief: self.belief.detach(),
            memory: self.memory.detach(),
            prev_feature: self.prev_feature.detach(),
            prev_goal: self.prev_goal.detach(),
            prev_action: self.prev_action.detach(),
            valid: self.valid.detach(),
        }
    }

    /// The tensors by name, for saving with a checkpoint.
    pub fn tensors(&self) -> Vec<(&'static str, Tensor)> {
        vec![
            ("belief", self.belief.clone()),
            ("memory", self.memory.clone()),
            ("prev_feature", self.prev_feature.clone()),
            ("prev_goal", self.prev_goal.clone()),
            ("prev_action", self.prev_action.clone()),
            ("valid", self.valid.clone()),
        ]
    }

    /// Rebuilds a state from `tensors()` output; `None` if a name is missing.
    pub fn from_tensors(map: &std::collections::HashMap<String, Tensor>) -> Option<RecState> {
        let get = |k: &str| map.get(k).cloned();
        Some(RecState {
            belief: get("belief")?,
            memory: get("memory")?,
            prev_feature: get("prev_feature")?,
            prev_goal: get("prev_goal")?,
            prev_action: get("prev_action")?,
            valid: get("valid")?,
        })
    }
}

/// A rollout seen whole for the update: T steps of B environments,
/// time-major (row `t·B + b`).
pub struct Sequence<'a> {
    /// `input` `[T·B, ...]`, `goal` `[T·B, ...]`.
    pub obs: Obs<'a>,
    /// a_t taken at step t, `[T, B]` u32.
    pub actions: &'a Tensor,
    /// 1 where an episode starts at step t (the state is reset before it), `[T, B]` f32.
    pub starts: &'a Tensor,
    pub t: usize,
    pub b: usize,
}

/// Outputs over a `Sequence`, row `t·B + b`.
pub struct SequenceOutput {
    /// `[T·B, A]`.
    pub logits: Tensor,
    /// `[T·B]`.
    pub value: Tensor,
    /// `[T·B, A, k]` for models with a forward head.
    pub forward: Option<Tensor>,
    /// A model-specific loss the trainer adds (RMA stage 2's latent
    /// regression): a mean over the sequence's rows, so that the trainer's
    /// shards (`ppo::shards`) weigh it by their rows.
    pub extra_loss: Option<Tensor>,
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

/// `Send + Sync`: the update replays shards of a minibatch on several
/// threads at once (`ppo::shards`).
pub trait Policy: Send + Sync {
    fn initial_state(&self, batch: usize) -> Result<RecState>;
    /// The env's inputs (`[B, 3, H, W]` frames or state vectors) → what
    /// `step` and `evaluate_sequence` take as `Obs::input`: the same, or,
    /// with a frozen pretrained CNN, its features, computed once per frame
    /// without gradient (rollouts keep them; the update never runs the CNN).
    fn preprocess(&self, input: &Tensor) -> Result<Tensor>;
    /// One step: the output for this observation and the state after it
    /// (before the action is chosen; see `record_actions`).
    fn step(&self, obs: &Obs, state: &RecState) -> Result<(PolicyOutput, RecState)>;
    /// Stores the actions just taken as a_{t-1} for the next step.
    fn record_actions(&self, state: &mut RecState, actions: &Tensor) -> Result<()> {
        state.prev_action = actions.clone();
        state.valid = state.valid.ones_like()?;
        Ok(())
    }

    /// Replays a whole rollout from `init` with gradients: what `step`
    /// gives step by step (resetting at `starts`, recording `actions`).
    /// Models override it to run everything but their recurrences over all
    /// T·B steps at once; this default is the step-by-step definition.
    fn evaluate_sequence(&self, seq: &Sequence, init: &RecState) -> Result<SequenceOutput> {
        step_by_step(self, seq, init)
    }

    /// Whether the trainer optimises the PPO objective (false: only the
    /// model's `extra_loss`, e.g. RMA's second stage).
    fn trains_rl(&self) -> bool {
        true
    }

    /// Whether the parameter `name` is trained (RMA's second stage freezes
    /// everything but its adapter).
    fn trainable(&self, _name: &str) -> bool {
        true
    }
}

/// `Policy::evaluate_sequence`'s definition: `step` T times (overrides are
/// tested against it).
pub fn step_by_step<P: Policy + ?Sized>(
    p: &P,
    seq: &Sequence,
    init: &RecState,
) -> Result<SequenceOutput> {
    let (t_len, b) = (seq.t, seq.b);
    let mut state = init.clone();
    let (mut logits, mut values, mut forward) = (vec![], vec![], vec![]);
    for t in 0..t_len {
        let keep = seq.starts.get(t)?.affine(-1.0, 1.0)?;
        state.mask(&keep)?;
        let input = seq.obs.input.narrow(0, t * b, b)?;
        let goal = seq.obs.goal.map(|g| g.narrow(0, t * b, b)).transpose()?;
        let drift = seq.obs.drift.map(|g| g.narrow(0, t * b, b)).transpose()?;
        let odometry = seq
            .obs
            .odometry
            .map(|g| g.narrow(0, t * b, b))
            .transpose()?;
        let obs = Obs {
            input: &input,
            goal: goal.as_ref(),
            drift: drift.as_ref(),
            odometry: odometry.as_ref(),
        };
        let (out, next) = p.step(&obs, &state)?;
        state = next;
        p.record_actions(&mut state, &seq.actions.get(t)?)?;
        logits.push(out.logits);
        values.push(out.value);
        if let Some(f) = out.forward {
            forward.push(f);
        }
    }
    Ok(SequenceOutput {
        logits: Tensor::cat(&logits, 0)?,
        value: Tensor::cat(&values, 0)?,
        forward: if forward.is_empty() {
            None
        } else {
            Some(Tensor::cat(&forward, 0)?)
        },
        extra_loss: None,
    })
}
