//! Who acts in a generated episode: the drift-aware teacher
//! (`behaviour.teacher`: the oracle or, for ObjectNav, the explorer or the
//! wanderer), ε-random
//! actions, probing bursts, and — for DAgger rounds — a student policy whose
//! own states are then recorded. Whoever acts, every row's label
//! (`oracle_action`) is the teacher's action at the recorded state.

use crate::config::{BehaviourConfig, DatasetConfig};
use anyhow::{bail, Result};
use rand::distr::Distribution;
use rand::{Rng, SeedableRng};
use render::envs::nav::NavObs;
use render::sim::END;
use render::tasks::NavSim;
use std::collections::VecDeque;

/// A learner acting in the generated episodes (DAgger): the recorded
/// actions are its own (mixed with the oracle's by `behaviour.beta`), the
/// labels the oracle's. The dataset crate only calls it; `train` builds one
/// from a checkpoint. It must be deterministic: a shard's bytes depend only
/// on the config and the student's weights.
pub trait Student {
    /// A shard starts on `slots` environments: every recurrent state fresh.
    fn begin(&mut self, slots: usize) -> Result<()>;
    /// Slot `slot` starts a new episode.
    fn begin_episode(&mut self, slot: usize) -> Result<()>;
    /// Logits over the actions for each slot's observation (`None`: an
    /// inactive slot, whose row is ignored).
    fn logits(&mut self, obs: &[Option<&NavObs>]) -> Result<Vec<Vec<f32>>>;
    /// The actions taken this step, whoever chose them (the student's
    /// a_{t−1} at the next step).
    fn record(&mut self, actions: &[usize]) -> Result<()>;
}

/// Per-episode behaviour: the expert (or the student), ε-random actions and
/// probing bursts, drawn from the episode's own random stream.
pub(crate) struct Behaviour {
    rng: rand_chacha::ChaCha8Rng,
    probe: VecDeque<usize>,
}

impl Behaviour {
    pub fn new(cfg: &DatasetConfig, episode: u64) -> Behaviour {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(
            cfg.seed ^ episode.wrapping_mul(0x9E37_79B9_7F4A_7C15),
        );
        let mut probe = VecDeque::new();
        if cfg.behaviour.probe_all_at_start {
            let mut all: Vec<usize> = (0..END).collect();
            for i in (1..all.len()).rev() {
                all.swap(i, rng.random_range(0..=i));
            }
            probe.extend(all);
        }
        Behaviour { rng, probe }
    }

    /// The action to take and the oracle's action (the label), in that
    /// order; `student` holds the student's logits when one acts.
    pub fn act(
        &mut self,
        b: &BehaviourConfig,
        sim: &NavSim,
        student: Option<&[f32]>,
    ) -> Result<(usize, usize)> {
        // The teacher is a pure function of the episode so far: asking it every
        // step leaves the behaviour's random stream (and old datasets' actions) as they were.
        let oracle = b.teacher.action(sim);
        Ok((self.choose(b, oracle, student)?, oracle))
    }

    fn choose(
        &mut self,
        b: &BehaviourConfig,
        oracle: usize,
        student: Option<&[f32]>,
    ) -> Result<usize> {
        if self.probe.is_empty() && self.rng.random::<f32>() < b.probe_prob {
            for _ in 0..b.probe_len {
                self.probe.push_back(self.rng.random_range(0..END));
            }
        }
        if let Some(a) = self.probe.pop_front() {
            return Ok(a);
        }
        if self.rng.random::<f32>() < b.epsilon {
            return Ok(self.rng.random_range(0..END));
        }
        match student {
            // Only a student draws here, so datasets without one keep their bytes.
            Some(logits) if self.rng.random::<f32>() >= b.beta => {
                sample_logits(logits, &mut self.rng)
            }
            _ => Ok(oracle),
        }
    }
}

/// An index drawn from `softmax(logits)`.
fn sample_logits(logits: &[f32], rng: &mut rand_chacha::ChaCha8Rng) -> Result<usize> {
    let max = logits.iter().copied().fold(f32::NEG_INFINITY, f32::max);
    if !max.is_finite() || logits.iter().any(|l| l.is_nan()) {
        bail!("the student's logits are not finite: {logits:?}");
    }
    let w: Vec<f64> = logits.iter().map(|&l| ((l - max) as f64).exp()).collect();
    Ok(rand::distr::weighted::WeightedIndex::new(&w)?.sample(rng))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sampling_follows_the_softmax_and_refuses_nan_or_infinite_maxima() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
        let logits = [0.0f32, (3f32).ln(), f32::NEG_INFINITY];
        let mut counts = [0usize; 3];
        for _ in 0..8000 {
            counts[sample_logits(&logits, &mut rng).unwrap()] += 1;
        }
        // p = (1/4, 3/4, 0).
        assert!(
            (counts[1] as f64 / 8000.0 - 0.75).abs() < 0.03,
            "{counts:?}"
        );
        assert_eq!(counts[2], 0);
        assert!(sample_logits(&[0.0, f32::NAN], &mut rng).is_err());
        assert!(sample_logits(&[f32::INFINITY, 0.0], &mut rng).is_err());
    }

    #[test]
    fn beta_one_is_the_oracle_and_beta_zero_the_student() {
        let cfg = DatasetConfig {
            behaviour: BehaviourConfig {
                epsilon: 0.0,
                probe_prob: 0.0,
                probe_all_at_start: false,
                ..BehaviourConfig::default()
            },
            ..DatasetConfig::default()
        };
        // A student certain of action 2; the oracle says 0.
        let mut logits = vec![-50f32; END + 1];
        logits[2] = 50.0;
        for (beta, want) in [(1.0, 0), (0.0, 2)] {
            let b = BehaviourConfig {
                beta,
                ..cfg.behaviour.clone()
            };
            let mut behaviour = Behaviour::new(&cfg, 7);
            for _ in 0..50 {
                assert_eq!(behaviour.choose(&b, 0, Some(&logits)).unwrap(), want);
            }
        }
    }
}
