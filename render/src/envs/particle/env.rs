//! One particle episode behind the shared [`Env`] API: drift the chosen
//! acceleration, step the MPE world, score the distance decrease, end on
//! success or at `max_steps`.

use super::physics::{step_world, Body};
use super::{
    drift_accel, drift_cos_sin, EpisodeSummary, ParticleConfig, ParticleConfigError, ParticleInfo,
    ParticleObs, ParticleSpec, ParticleTask, ACTIONS, DELTA_DIM, NUM_ACTIONS, OBS_MAX,
};
use crate::envs::{Env, Step};

#[derive(Clone, Debug)]
pub struct ParticleEnv {
    cfg: ParticleConfig,
    spec: ParticleSpec,
    agent: Body,
    ball: Body,
    target: [f32; 2],
    cos_d: f32,
    sin_d: f32,
    steps: u32,
    total_reward: f32,
    distance: f32,
    /// Δs of the last action (zeros before the first).
    odometry: [f32; DELTA_DIM],
    done: bool,
}

impl ParticleEnv {
    /// A validated env; call [`Env::reset`] before stepping (until then it
    /// holds a PointNav episode from seed 0).
    pub fn new(cfg: ParticleConfig) -> Result<Self, ParticleConfigError> {
        cfg.validate()?;
        let mut env = Self {
            cfg,
            spec: ParticleSpec::sample(ParticleTask::PointNav, 0.0, 0),
            agent: Body::default(),
            ball: Body::default(),
            target: [0.0; 2],
            cos_d: 1.0,
            sin_d: 0.0,
            steps: 0,
            total_reward: 0.0,
            distance: 0.0,
            odometry: [0.0; DELTA_DIM],
            done: false,
        };
        let spec = env.spec;
        env.try_reset(&spec)?;
        Ok(env)
    }

    /// `reset` that reports a bad spec (non-finite drift, explicit start
    /// outside the arena, ObjectPush without a ball) instead of panicking.
    pub fn try_reset(&mut self, spec: &ParticleSpec) -> Result<ParticleObs, ParticleConfigError> {
        let start = spec.resolve_start(&self.cfg)?;
        self.spec = *spec;
        self.agent = Body {
            pos: start.agent,
            vel: [0.0; 2],
        };
        self.ball = Body {
            pos: start.ball.unwrap_or([0.0; 2]),
            vel: [0.0; 2],
        };
        self.target = start.target;
        (self.cos_d, self.sin_d) = drift_cos_sin(spec.drift_deg);
        self.steps = 0;
        self.total_reward = 0.0;
        self.distance = self.task_distance();
        self.odometry = [0.0; DELTA_DIM];
        self.done = false;
        Ok(self.observe())
    }

    pub fn config(&self) -> &ParticleConfig {
        &self.cfg
    }
    pub fn spec(&self) -> &ParticleSpec {
        &self.spec
    }
    /// The agent's (Δpos, Δvel) from the last action, as an odometry sensor
    /// reads it (zeros at the episode's start).
    pub fn odometry(&self) -> [f32; DELTA_DIM] {
        self.odometry
    }
    pub fn task(&self) -> ParticleTask {
        self.spec.task
    }
    pub fn agent(&self) -> Body {
        self.agent
    }
    /// Meaningful for ObjectPush only.
    pub fn ball(&self) -> Body {
        self.ball
    }
    pub fn target(&self) -> [f32; 2] {
        self.target
    }
    pub fn steps(&self) -> u32 {
        self.steps
    }
    /// Whether the current episode has ended (stepping further is allowed
    /// and keeps simulating, but it is the caller's bug).
    pub fn is_done(&self) -> bool {
        self.done
    }
    /// Agent→goal (PointNav) or ball→target (ObjectPush).
    pub fn distance(&self) -> f32 {
        self.distance
    }

    /// The acceleration that action `action` really applies in this episode.
    pub fn drifted_accel(&self, action: usize) -> [f32; 2] {
        drift_accel(ACTIONS[action], self.cos_d, self.sin_d)
    }

    fn agent_to_ball(&self) -> f32 {
        let (a, b) = (self.agent.pos, self.ball.pos);
        ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2)).sqrt()
    }

    fn task_distance(&self) -> f32 {
        let p = match self.spec.task {
            ParticleTask::PointNav => self.agent.pos,
            ParticleTask::ObjectPush => self.ball.pos,
        };
        ((self.target[0] - p[0]).powi(2) + (self.target[1] - p[1]).powi(2)).sqrt()
    }

    /// Writes the observation into a caller buffer of the task's length.
    #[inline]
    pub fn write_obs(&self, out: &mut [f32]) {
        let a = &self.agent;
        match self.spec.task {
            ParticleTask::PointNav => {
                out[..6].copy_from_slice(&[
                    a.pos[0],
                    a.pos[1],
                    a.vel[0],
                    a.vel[1],
                    self.target[0] - a.pos[0],
                    self.target[1] - a.pos[1],
                ]);
            }
            ParticleTask::ObjectPush => {
                let b = &self.ball;
                out[..10].copy_from_slice(&[
                    a.pos[0],
                    a.pos[1],
                    a.vel[0],
                    a.vel[1],
                    b.pos[0],
                    b.pos[1],
                    b.vel[0],
                    b.vel[1],
                    self.target[0] - b.pos[0],
                    self.target[1] - b.pos[1],
                ]);
            }
        }
    }

    pub fn observe(&self) -> ParticleObs {
        let mut data = [0.0; OBS_MAX];
        self.write_obs(&mut data);
        ParticleObs {
            data,
            dim: self.spec.task.obs_dim(),
        }
    }

    /// The physics and scoring of one step, without building an observation
    /// (the vec env writes observations straight into its buffer). Panics
    /// on an action out of range (callers check it).
    #[inline]
    pub fn step_info(&mut self, action: usize) -> (f32, bool, bool, ParticleInfo) {
        assert!(
            action < NUM_ACTIONS,
            "particle action {action} out of range 0..{NUM_ACTIONS}"
        );
        debug_assert!(
            !self.done,
            "stepping a finished particle episode; reset it first"
        );
        let before = self.agent;
        let reach_before = self.agent_to_ball();
        let accel = self.drifted_accel(action);
        let ball = match self.spec.task {
            ParticleTask::PointNav => None,
            ParticleTask::ObjectPush => Some(&mut self.ball),
        };
        step_world(&mut self.agent, ball, accel, &self.cfg);
        self.steps += 1;

        let d = self.task_distance();
        let success = d <= self.cfg.success_radius;
        let mut reward = self.distance - d;
        if self.spec.task == ParticleTask::ObjectPush {
            reward += self.cfg.approach_reward * (reach_before - self.agent_to_ball());
        }
        if success {
            reward += self.cfg.success_bonus;
        }
        self.distance = d;
        self.total_reward += reward;
        let terminated = success;
        let truncated = !success && self.steps >= self.cfg.max_steps;
        self.done = terminated || truncated;
        let delta = [
            self.agent.pos[0] - before.pos[0],
            self.agent.pos[1] - before.pos[1],
            self.agent.vel[0] - before.vel[0],
            self.agent.vel[1] - before.vel[1],
        ];
        self.odometry = delta;
        let episode = self.done.then_some(EpisodeSummary {
            success,
            steps: self.steps,
            total_reward: self.total_reward,
            final_distance: d,
        });
        (
            reward,
            terminated,
            truncated,
            ParticleInfo {
                delta,
                success,
                steps: self.steps,
                distance: d,
                episode,
            },
        )
    }
}

impl Env for ParticleEnv {
    type Spec = ParticleSpec;
    type Obs = ParticleObs;
    type Info = ParticleInfo;

    fn num_actions(&self) -> usize {
        NUM_ACTIONS
    }

    /// Fails on a bad spec, naming the field and the episode.
    fn reset(&mut self, spec: &ParticleSpec) -> anyhow::Result<ParticleObs> {
        self.try_reset(spec).map_err(|e| {
            anyhow::anyhow!(
                "particle episode {} seed {} drift {}°: {e}",
                spec.task.name(),
                spec.seed,
                spec.drift_deg
            )
        })
    }

    fn step(&mut self, action: usize) -> anyhow::Result<Step<ParticleObs, ParticleInfo>> {
        anyhow::ensure!(
            action < NUM_ACTIONS,
            "particle action {action} out of range 0..{NUM_ACTIONS}"
        );
        let (reward, terminated, truncated, info) = self.step_info(action);
        Ok(Step {
            obs: self.observe(),
            reward,
            terminated,
            truncated,
            info,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::envs::particle::ParticleStart;

    fn env() -> ParticleEnv {
        ParticleEnv::new(ParticleConfig::default()).unwrap()
    }

    fn from_rest(drift: f32, action: usize) -> [f32; 2] {
        let mut e = env();
        let start = ParticleStart {
            agent: [0.0, 0.0],
            target: [0.7, 0.7],
            ball: None,
        };
        e.reset(&ParticleSpec::with_start(
            ParticleTask::PointNav,
            drift,
            start,
        ))
        .unwrap();
        let s = e.step(action).unwrap();
        [s.obs.data[2], s.obs.data[3]]
    }

    #[test]
    fn drift_180_reverses_and_90_rotates() {
        for action in 0..NUM_ACTIONS {
            let v0 = from_rest(0.0, action);
            let v180 = from_rest(180.0, action);
            assert_eq!(v180, [-v0[0], -v0[1]], "action {action}");
            assert!(v0[0].abs() + v0[1].abs() > 0.0);
        }
        // Action 2 = (+0.5, 0); at 90° the matrix gives (0, -0.5): v = 0.5·2.5·0.1 = 0.125 along -y.
        let v = from_rest(90.0, 2);
        assert!(v[0].abs() < 1e-7 && (v[1] + 0.125).abs() < 1e-7, "{v:?}");
        // Action 8 = (0, +0.5) → (0.5, 0) at 90°.
        let v = from_rest(90.0, 8);
        assert!((v[0] - 0.125).abs() < 1e-7 && v[1].abs() < 1e-7, "{v:?}");
        // A drift that did nothing would fail these.
        assert_ne!(from_rest(90.0, 2), from_rest(0.0, 2));
    }

    #[test]
    fn observation_reward_and_delta() {
        let mut e = env();
        let start = ParticleStart {
            agent: [0.0, 0.0],
            target: [0.5, 0.0],
            ball: None,
        };
        let obs = e
            .reset(&ParticleSpec::with_start(
                ParticleTask::PointNav,
                0.0,
                start,
            ))
            .unwrap();
        assert_eq!(obs.as_slice(), &[0.0, 0.0, 0.0, 0.0, 0.5, 0.0]);
        let s = e.step(4).unwrap(); // (+0.8, 0): v 0.2, p 0.02
        assert!((s.reward - 0.02).abs() < 1e-6, "{}", s.reward);
        assert!((s.info.delta[0] - 0.02).abs() < 1e-7 && (s.info.delta[2] - 0.2).abs() < 1e-7);
        assert_eq!(s.info.delta[1], 0.0);
        assert!((s.obs.data[4] - 0.48).abs() < 1e-6);
        assert!(!s.done() && s.info.episode.is_none() && s.info.steps == 1);
    }

    #[test]
    fn odometry_reads_the_last_delta_and_approach_shaping_pays_for_closing_in() {
        let start = ParticleStart {
            agent: [-0.5, 0.0],
            target: [0.5, 0.5],
            ball: Some([0.0, 0.0]),
        };
        let spec = ParticleSpec::with_start(ParticleTask::ObjectPush, 0.0, start);
        let mut rewards = Vec::new();
        for shaping in [0.0, 2.0] {
            let mut e = ParticleEnv::new(ParticleConfig {
                approach_reward: shaping,
                ..ParticleConfig::default()
            })
            .unwrap();
            e.reset(&spec).unwrap();
            assert_eq!(e.odometry(), [0.0; DELTA_DIM]);
            let s = e.step(4).unwrap(); // (+0.8, 0): 0.02 towards the ball
            assert_eq!(e.odometry(), s.info.delta);
            rewards.push(s.reward);
            e.reset(&spec).unwrap();
            assert_eq!(e.odometry(), [0.0; DELTA_DIM]);
        }
        // No contact yet: the plain reward is 0, the shaped one 2 × 0.02.
        assert!(rewards[0].abs() < 1e-6, "{rewards:?}");
        assert!((rewards[1] - 0.04).abs() < 1e-5, "{rewards:?}");
    }

    #[test]
    fn success_terminates_with_bonus_and_truncation_at_max_steps() {
        let mut e = env();
        let start = ParticleStart {
            agent: [0.0, 0.0],
            target: [0.15, 0.0],
            ball: None,
        };
        e.reset(&ParticleSpec::with_start(
            ParticleTask::PointNav,
            0.0,
            start,
        ))
        .unwrap();
        let mut last = e.step(4).unwrap();
        while !last.done() {
            last = e.step(4).unwrap();
        }
        assert!(last.terminated && !last.truncated && last.info.success);
        assert!(last.reward > 10.0);
        let ep = last.info.episode.unwrap();
        assert!(ep.success && ep.final_distance <= 0.1 && ep.steps == last.info.steps);
        // Success is declared on the first step inside the radius: 0.115 - 0.02 = 0.095.
        let near = ParticleStart {
            agent: [0.0, 0.0],
            target: [0.115, 0.0],
            ball: None,
        };
        e.reset(&ParticleSpec::with_start(ParticleTask::PointNav, 0.0, near))
            .unwrap();
        let s = e.step(4).unwrap();
        assert!(s.terminated && s.info.steps == 1, "{s:?}");
        assert!((s.reward - (0.02 + 10.0)).abs() < 1e-5);

        let far = ParticleStart {
            agent: [-0.9, 0.0],
            target: [0.9, 0.0],
            ball: None,
        };
        e.reset(&ParticleSpec::with_start(ParticleTask::PointNav, 0.0, far))
            .unwrap();
        let mut total = 0.0;
        for k in 1..=100 {
            let s = e.step(if k % 2 == 0 { 6 } else { 7 }).unwrap(); // jitter in y, never arrives
            total += s.reward;
            assert_eq!(s.truncated, k == 100);
            if k == 100 {
                let ep = s.info.episode.unwrap();
                assert!(!ep.success && ep.steps == 100 && (ep.total_reward - total).abs() < 1e-5);
            }
        }
    }

    #[test]
    fn ball_moves_only_on_contact() {
        let mut e = env();
        let start = ParticleStart {
            agent: [-0.8, -0.8],
            target: [0.8, 0.8],
            ball: Some([0.5, 0.5]),
        };
        let obs = e
            .reset(&ParticleSpec::with_start(
                ParticleTask::ObjectPush,
                0.0,
                start,
            ))
            .unwrap();
        assert_eq!(obs.dim, 10);
        for k in 0..300 {
            let s = e.step([0, 1, 6, 7][k % 4]).unwrap(); // jiggle around the corner
            assert_eq!(e.ball().pos, [0.5, 0.5]);
            assert_eq!(e.ball().vel, [0.0, 0.0]);
            assert_eq!(s.reward, 0.0);
            if s.done() {
                break;
            }
        }

        // Agent left of the ball, driven +x into it: the ball moves along +x.
        // (Target far off the push line, so the episode cannot end early.)
        let start = ParticleStart {
            agent: [-0.3, 0.0],
            target: [-0.8, 0.8],
            ball: Some([0.0, 0.0]),
        };
        e.reset(&ParticleSpec::with_start(
            ParticleTask::ObjectPush,
            0.0,
            start,
        ))
        .unwrap();
        let mut touched = None;
        for k in 0..30 {
            assert!(!e.step(4).unwrap().done());
            if touched.is_none() && e.ball().pos[0] != 0.0 {
                touched = Some(k);
            }
        }
        let b = e.ball();
        assert!(touched.unwrap() >= 1, "ball moved before contact");
        assert!(b.pos[0] > 0.2, "ball at {:?}", b.pos);
        assert!(
            b.pos[1].abs() < 1e-6,
            "push along x drifted in y: {:?}",
            b.pos
        );
        assert!(e.agent().pos[0] < b.pos[0]);
    }

    #[test]
    fn same_spec_same_trajectory() {
        let run = |seed: u64| {
            let mut e = env();
            let mut obs = vec![e
                .reset(&ParticleSpec::sample(ParticleTask::ObjectPush, 135.0, seed))
                .unwrap()];
            for k in 0..100 {
                let s = e.step((k * 7 + 3) % NUM_ACTIONS).unwrap();
                obs.push(s.obs);
                if s.done() {
                    break;
                }
            }
            obs
        };
        assert_eq!(run(5), run(5));
        assert_ne!(run(5)[0], run(6)[0]);
    }

    #[test]
    fn bad_spec_is_reported() {
        let mut e = env();
        let spec = ParticleSpec {
            drift_deg: f32::NAN,
            ..ParticleSpec::sample(ParticleTask::PointNav, 0.0, 1)
        };
        assert_eq!(e.try_reset(&spec).unwrap_err().field, "drift_deg");
        let msg = e.reset(&spec).unwrap_err().to_string();
        assert!(msg.contains("drift_deg") && msg.contains("seed 1"), "{msg}");
        e.reset(&ParticleSpec::sample(ParticleTask::PointNav, 0.0, 1))
            .unwrap();
        assert!(e.step(NUM_ACTIONS).is_err());
    }
}
