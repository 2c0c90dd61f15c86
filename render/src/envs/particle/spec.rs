//! Episode specs: what determines a particle episode (task, drift, seed
//! or explicit starts) and the deterministic start sampler.

use super::{bad, ParticleConfig, ParticleConfigError, ParticleTask, TRAIN_DRIFT_DEG};
use rand::{Rng, SeedableRng};
use serde::{Deserialize, Serialize};

/// Explicit initial positions (velocities are zero). `ball` is required
/// for ObjectPush and ignored for PointNav.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct ParticleStart {
    pub agent: [f32; 2],
    /// PointNav's goal or ObjectPush's ball target.
    pub target: [f32; 2],
    #[serde(default)]
    pub ball: Option<[f32; 2]>,
}

/// Everything that determines an episode: task, rotation drift and either
/// a seed for the starts or explicit starts (which then win).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct ParticleSpec {
    pub task: ParticleTask,
    pub drift_deg: f32,
    pub seed: u64,
    #[serde(default)]
    pub start: Option<ParticleStart>,
}

impl ParticleSpec {
    /// Starts drawn from `seed` at reset.
    pub fn sample(task: ParticleTask, drift_deg: f32, seed: u64) -> Self {
        Self {
            task,
            drift_deg,
            seed,
            start: None,
        }
    }

    /// A training episode: drift `U(-90°, 90°)` drawn from `seed` (a stream
    /// separate from the start positions).
    pub fn train(task: ParticleTask, seed: u64) -> Self {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed ^ 0xD81F_7A3C_55E1_09B7);
        let drift = rng.random_range(TRAIN_DRIFT_DEG.0..TRAIN_DRIFT_DEG.1);
        Self::sample(task, drift, seed)
    }

    pub fn with_start(task: ParticleTask, drift_deg: f32, start: ParticleStart) -> Self {
        Self {
            task,
            drift_deg,
            seed: 0,
            start: Some(start),
        }
    }

    /// The starts this spec gives under `cfg` (explicit, else sampled).
    pub fn resolve_start(
        &self,
        cfg: &ParticleConfig,
    ) -> Result<ParticleStart, ParticleConfigError> {
        if !self.drift_deg.is_finite() {
            return Err(bad("drift_deg", "must be finite"));
        }
        match self.start {
            Some(s) => {
                let inside = |p: [f32; 2], size: f32| {
                    p.iter()
                        .all(|c| c.is_finite() && c.abs() <= cfg.arena_half - size)
                };
                if !inside(s.agent, cfg.agent_size) {
                    return Err(bad("start.agent", "must lie inside the arena"));
                }
                if !s
                    .target
                    .iter()
                    .all(|c| c.is_finite() && c.abs() <= cfg.arena_half)
                {
                    return Err(bad("start.target", "must lie inside the arena"));
                }
                if self.task == ParticleTask::ObjectPush {
                    match s.ball {
                        Some(b) if inside(b, cfg.ball_size) => {}
                        Some(_) => return Err(bad("start.ball", "must lie inside the arena")),
                        None => return Err(bad("start.ball", "is required for object_push")),
                    }
                }
                Ok(s)
            }
            None => Ok(sample_start(self.task, self.seed, cfg)),
        }
    }
}

fn dist(a: [f32; 2], b: [f32; 2]) -> f32 {
    ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2)).sqrt()
}

/// Rejection sampling; the validated config keeps acceptance above ~50%,
/// the try cap only guards against a pathological config.
fn sample_start(task: ParticleTask, seed: u64, cfg: &ParticleConfig) -> ParticleStart {
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    let mut point = |e: f32| [rng.random_range(-e..=e), rng.random_range(-e..=e)];
    let e = cfg.start_extent;
    let sep = cfg.min_start_separation;
    match task {
        ParticleTask::PointNav => {
            let agent = point(e);
            let mut target = point(e);
            for _ in 0..1000 {
                if dist(agent, target) >= sep {
                    break;
                }
                target = point(e);
            }
            ParticleStart {
                agent,
                target,
                ball: None,
            }
        }
        ParticleTask::ObjectPush => {
            let ball = point(cfg.ball_extent);
            let mut target = point(e);
            for _ in 0..1000 {
                if dist(ball, target) >= sep {
                    break;
                }
                target = point(e);
            }
            let mut agent = point(e);
            for _ in 0..1000 {
                if dist(agent, ball) >= cfg.agent_size + cfg.ball_size + sep {
                    break;
                }
                agent = point(e);
            }
            ParticleStart {
                agent,
                target,
                ball: Some(ball),
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sampling_is_deterministic_and_seed_dependent() {
        let cfg = ParticleConfig::default();
        for task in [ParticleTask::PointNav, ParticleTask::ObjectPush] {
            let a = ParticleSpec::sample(task, 0.0, 7)
                .resolve_start(&cfg)
                .unwrap();
            let b = ParticleSpec::sample(task, 0.0, 7)
                .resolve_start(&cfg)
                .unwrap();
            let c = ParticleSpec::sample(task, 0.0, 8)
                .resolve_start(&cfg)
                .unwrap();
            assert_eq!(a, b);
            assert_ne!(a.agent, c.agent);
            assert!(
                dist(a.agent, a.target) >= cfg.min_start_separation
                    || task == ParticleTask::ObjectPush
            );
        }
        for seed in 0..200 {
            let s = ParticleSpec::sample(ParticleTask::ObjectPush, 0.0, seed)
                .resolve_start(&cfg)
                .unwrap();
            let ball = s.ball.unwrap();
            assert!(dist(ball, s.target) >= cfg.min_start_separation);
            assert!(
                dist(ball, s.agent) >= cfg.agent_size + cfg.ball_size + cfg.min_start_separation
            );
            assert!(ball.iter().all(|c| c.abs() <= cfg.ball_extent));
        }
        let t = ParticleSpec::train(ParticleTask::PointNav, 3);
        assert!(t.drift_deg >= -90.0 && t.drift_deg < 90.0);
        assert_eq!(t, ParticleSpec::train(ParticleTask::PointNav, 3));
    }

    #[test]
    fn explicit_start_is_checked() {
        let cfg = ParticleConfig::default();
        let s = ParticleStart {
            agent: [0.0, 0.0],
            target: [0.5, 0.5],
            ball: None,
        };
        let err = ParticleSpec::with_start(ParticleTask::ObjectPush, 0.0, s)
            .resolve_start(&cfg)
            .unwrap_err();
        assert_eq!(err.field, "start.ball");
        let far = ParticleStart {
            agent: [2.0, 0.0],
            ..s
        };
        assert_eq!(
            ParticleSpec::with_start(ParticleTask::PointNav, 0.0, far)
                .resolve_start(&cfg)
                .unwrap_err()
                .field,
            "start.agent"
        );
        let json = serde_json::to_string(&ParticleSpec::sample(ParticleTask::ObjectPush, 135.0, 9))
            .unwrap();
        assert!(json.contains("object_push"), "{json}");
        assert_eq!(
            serde_json::from_str::<ParticleSpec>(&json).unwrap(),
            ParticleSpec::sample(ParticleTask::ObjectPush, 135.0, 9)
        );
    }
}
