//! Environments with one Gymnasium-shaped API: `reset(spec) -> obs`,
//! `step(action) -> (obs, reward, terminated, truncated, info)`.
//!
//! An episode is fully determined by its spec (scene, start, goal, drift,
//! disabled actions, noise seed), so replaying a spec file replays the
//! episode exactly.

pub mod nav;
pub mod particle;

/// What one step returns (Gymnasium's 5-tuple).
#[derive(Clone, Debug, PartialEq)]
pub struct Step<O, I> {
    pub obs: O,
    pub reward: f32,
    /// The episode ended by the task's rules (success, `End`).
    pub terminated: bool,
    /// The episode was cut off (step limit).
    pub truncated: bool,
    pub info: I,
}

impl<O, I> Step<O, I> {
    pub fn done(&self) -> bool {
        self.terminated || self.truncated
    }
}

/// The interface every environment implements.
pub trait Env {
    /// Everything that determines an episode.
    type Spec;
    type Obs;
    type Info;

    fn num_actions(&self) -> usize;
    /// Fails on a spec that cannot be run (e.g. a start inside a wall),
    /// naming the episode.
    fn reset(&mut self, spec: &Self::Spec) -> anyhow::Result<Self::Obs>;
    fn step(&mut self, action: usize) -> anyhow::Result<Step<Self::Obs, Self::Info>>;
}
