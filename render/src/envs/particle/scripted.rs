//! Scripted oracle controllers that know the drift: a sanity check that
//! the tasks are solvable within `max_steps`, and upper-bound baselines.
//!
//! Both choose a desired velocity, then the action whose *drifted*
//! acceleration best produces it in one MPE step (so they point the true
//! acceleration at the goal, slowing down near it).

use super::{drift_accel, drift_cos_sin, ParticleConfig, ACTIONS, NUM_ACTIONS};

/// The action whose drifted acceleration brings the next velocity closest
/// to `v_des` (one-step deadbeat on the MPE update).
pub fn velocity_action(
    v_des: [f32; 2],
    vel: [f32; 2],
    cos_d: f32,
    sin_d: f32,
    mass: f32,
    cfg: &ParticleConfig,
) -> usize {
    let k = mass / (cfg.accel_sensitivity * cfg.dt);
    let keep = 1.0 - cfg.damping;
    let need = [
        (v_des[0] - keep * vel[0]) * k,
        (v_des[1] - keep * vel[1]) * k,
    ];
    let mut best = (0, f32::INFINITY);
    for (i, a) in ACTIONS.iter().enumerate() {
        let e = drift_accel(*a, cos_d, sin_d);
        let err = (e[0] - need[0]).powi(2) + (e[1] - need[1]).powi(2);
        if err < best.1 {
            best = (i, err);
        }
    }
    debug_assert!(best.0 < NUM_ACTIONS);
    best.0
}

fn norm(v: [f32; 2]) -> f32 {
    (v[0] * v[0] + v[1] * v[1]).sqrt()
}

/// `v` scaled so its length is at most `max`.
fn cap(v: [f32; 2], max: f32) -> [f32; 2] {
    let n = norm(v);
    if n > max {
        [v[0] / n * max, v[1] / n * max]
    } else {
        v
    }
}

/// Heads for `goal` from `pos`: speed proportional to the remaining
/// distance (reach it in ~3 steps), capped at `vmax`.
fn seek(pos: [f32; 2], goal: [f32; 2], vmax: f32, cfg: &ParticleConfig) -> [f32; 2] {
    let g = 1.0 / (3.0 * cfg.dt);
    cap([(goal[0] - pos[0]) * g, (goal[1] - pos[1]) * g], vmax)
}

/// PointNav oracle from the 6-d observation.
pub fn pointnav_action(obs: &[f32], drift_deg: f32, cfg: &ParticleConfig) -> usize {
    let (c, s) = drift_cos_sin(drift_deg);
    let pos = [obs[0], obs[1]];
    let goal = [obs[0] + obs[4], obs[1] + obs[5]];
    velocity_action(
        seek(pos, goal, 0.8, cfg),
        [obs[2], obs[3]],
        c,
        s,
        cfg.agent_mass,
        cfg,
    )
}

/// ObjectPush oracle: get behind the ball (going round it when on the
/// wrong side), then push through its centre towards the target, slowing
/// as the ball nears it. It keeps one bit of state, whether it is pushing,
/// for hysteresis: axis-aligned actions zig-zag, and a memoryless switch
/// between "push" and "realign" chatters forever at the boundary.
#[derive(Clone, Copy, Debug, Default)]
pub struct ScriptedPusher {
    pushing: bool,
}

impl ScriptedPusher {
    /// Call at every episode start.
    pub fn reset(&mut self) {
        self.pushing = false;
    }

    /// The action for the 10-d ObjectPush observation.
    pub fn act(&mut self, obs: &[f32], drift_deg: f32, cfg: &ParticleConfig) -> usize {
        let (c, s) = drift_cos_sin(drift_deg);
        let agent = [obs[0], obs[1]];
        let vel = [obs[2], obs[3]];
        let ball = [obs[4], obs[5]];
        let to_target = [obs[8], obs[9]];
        let dist = norm(to_target).max(1e-6);
        let u = [to_target[0] / dist, to_target[1] / dist];
        let rs = cfg.agent_size + cfg.ball_size;
        let rel = [agent[0] - ball[0], agent[1] - ball[1]];
        let along = rel[0] * u[0] + rel[1] * u[1];
        let perp = [rel[0] - along * u[0], rel[1] - along * u[1]];
        let perp_len = norm(perp);

        self.pushing = if self.pushing {
            along < -0.3 * rs && perp_len < 0.8 * rs
        } else {
            along < -0.5 * rs && perp_len < 0.25 * rs
        };
        let v_des = if self.pushing {
            // Push along u, steering back onto the line through the ball.
            let align = (1.0 - perp_len / (0.4 * rs)).clamp(0.0, 1.0);
            let speed = (dist * 1.5).clamp(0.15, 0.6) * align;
            let g = 1.0 / (2.0 * cfg.dt);
            [u[0] * speed - perp[0] * g, u[1] * speed - perp[1] * g]
        } else if along < 0.0 {
            // Behind but off the line: the staging point just behind the ball.
            let stage = [ball[0] - u[0] * (rs + 0.03), ball[1] - u[1] * (rs + 0.03)];
            seek(agent, stage, 0.6, cfg)
        } else {
            // In front of the ball: go round it on the side we are already on.
            let n = if perp_len > 1e-4 {
                [perp[0] / perp_len, perp[1] / perp_len]
            } else {
                [-u[1], u[0]]
            };
            let side = [
                ball[0] + n[0] * (rs + 0.08) - u[0] * rs,
                ball[1] + n[1] * (rs + 0.08) - u[1] * rs,
            ];
            seek(agent, side, 0.6, cfg)
        };
        velocity_action(v_des, vel, c, s, cfg.agent_mass, cfg)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::envs::particle::{ParticleEnv, ParticleSpec, ParticleTask};
    use crate::envs::Env;

    /// Success rate over `n` episodes (seeds 0..n) of `policy(obs, drift, step)`.
    fn success_rate(
        task: ParticleTask,
        drift: f32,
        n: u64,
        mut policy: impl FnMut(&[f32], f32, u32) -> usize,
    ) -> f64 {
        let cfg = ParticleConfig::default();
        let mut env = ParticleEnv::new(cfg).unwrap();
        let mut wins = 0;
        for seed in 0..n {
            let mut obs = env.reset(&ParticleSpec::sample(task, drift, seed)).unwrap();
            let mut t = 0;
            loop {
                let s = env.step(policy(obs.as_slice(), drift, t)).unwrap();
                t += 1;
                obs = s.obs;
                if let Some(ep) = s.info.episode {
                    wins += ep.success as u32;
                    break;
                }
            }
        }
        wins as f64 / n as f64
    }

    /// xorshift64*: a cheap deterministic random policy.
    fn random_policy(seed: u64) -> impl FnMut(&[f32], f32, u32) -> usize {
        let mut x = seed | 1;
        move |_, _, _| {
            x ^= x >> 12;
            x ^= x << 25;
            x ^= x >> 27;
            ((x.wrapping_mul(0x2545_F491_4F6C_DD1D) >> 33) % NUM_ACTIONS as u64) as usize
        }
    }

    #[test]
    fn greedy_pointnav_succeeds_under_drift_and_random_does_not() {
        let cfg = ParticleConfig::default();
        for drift in [0.0, 90.0, 180.0, -135.0] {
            let sr = success_rate(ParticleTask::PointNav, drift, 200, |o, d, _| {
                pointnav_action(o, d, &cfg)
            });
            eprintln!("pointnav oracle drift {drift}: SR {sr:.3}");
            assert!(sr > 0.95, "drift {drift}: SR {sr}");
            let rnd = success_rate(
                ParticleTask::PointNav,
                drift,
                200,
                random_policy(drift as u64 + 11),
            );
            eprintln!("pointnav random drift {drift}: SR {rnd:.3}");
            assert!(rnd < 0.35, "random policy too good: {rnd}");
        }
        // Knowing the wrong drift (ignoring a 180° drift) must fail: the test can fail.
        let blind = success_rate(ParticleTask::PointNav, 180.0, 200, |o, _, _| {
            pointnav_action(o, 0.0, &cfg)
        });
        eprintln!("pointnav oracle blind to 180: SR {blind:.3}");
        assert!(blind < 0.2, "{blind}");
    }

    #[test]
    fn scripted_pusher_succeeds_in_a_clear_majority() {
        let cfg = ParticleConfig::default();
        for drift in [0.0, 90.0, 180.0, 45.0] {
            let mut pusher = ScriptedPusher::default();
            let sr = success_rate(ParticleTask::ObjectPush, drift, 200, |o, d, t| {
                if t == 0 {
                    pusher.reset();
                }
                pusher.act(o, d, &cfg)
            });
            eprintln!("objectpush scripted drift {drift}: SR {sr:.3}");
            assert!(sr > 0.85, "drift {drift}: SR {sr}");
            let rnd = success_rate(
                ParticleTask::ObjectPush,
                drift,
                200,
                random_policy(drift as u64 + 5),
            );
            eprintln!("objectpush random drift {drift}: SR {rnd:.3}");
            assert!(rnd < 0.2, "random pusher too good: {rnd}");
        }
    }
}
