//! N particle envs stepped in a plain loop (the physics is tens of ns a step,
//! so threads would cost more than they save at this size), auto-reset
//! from a spec source, with flat output buffers reused across steps.

use super::{
    EpisodeSummary, ParticleConfig, ParticleEnv, ParticleSpec, ParticleTask, DELTA_DIM, NUM_ACTIONS,
};
use anyhow::{ensure, Context, Result};

/// Gives the next episode's spec for env `i` (called at every reset).
pub type SpecSource = Box<dyn FnMut(usize) -> ParticleSpec + Send>;

pub struct ParticleVecEnv {
    envs: Vec<ParticleEnv>,
    source: SpecSource,
    task: ParticleTask,
    obs_dim: usize,
    obs: Vec<f32>,
    final_obs: Vec<f32>,
    rewards: Vec<f32>,
    dones: Vec<f32>,
    terminated: Vec<bool>,
    truncated: Vec<bool>,
    deltas: Vec<f32>,
    finished: Vec<(usize, EpisodeSummary)>,
}

impl ParticleVecEnv {
    /// `n` envs of one `task`; every spec from `source` must be of that task
    /// (the observation width is fixed per batch).
    pub fn new(
        cfg: ParticleConfig,
        task: ParticleTask,
        n: usize,
        source: SpecSource,
    ) -> Result<Self> {
        ensure!(n > 0, "a particle vec env needs at least one env");
        let env = ParticleEnv::new(cfg)?;
        let d = task.obs_dim();
        let mut v = Self {
            envs: vec![env; n],
            source,
            task,
            obs_dim: d,
            obs: vec![0.0; n * d],
            final_obs: vec![0.0; n * d],
            rewards: vec![0.0; n],
            dones: vec![0.0; n],
            terminated: vec![false; n],
            truncated: vec![false; n],
            deltas: vec![0.0; n * DELTA_DIM],
            finished: Vec::with_capacity(n),
        };
        v.reset_all()?;
        Ok(v)
    }

    /// The common case: specs `make(task, seed)` with seeds `base_seed, base_seed + 1, ...`
    /// handed out in reset order (e.g. `ParticleSpec::train`).
    pub fn with_seeds(
        cfg: ParticleConfig,
        task: ParticleTask,
        n: usize,
        base_seed: u64,
        make: fn(ParticleTask, u64) -> ParticleSpec,
    ) -> Result<Self> {
        let mut next = base_seed;
        let source: SpecSource = Box::new(move |_| {
            let s = make(task, next);
            next = next.wrapping_add(1);
            s
        });
        Self::new(cfg, task, n, source)
    }

    fn reset_env(&mut self, i: usize) -> Result<()> {
        let spec = (self.source)(i);
        ensure!(
            spec.task == self.task,
            "spec source gave a {:?} spec to a {:?} vec env",
            spec.task,
            self.task
        );
        let env = &mut self.envs[i];
        env.try_reset(&spec).with_context(|| {
            format!(
                "spec source gave a bad spec for env {i} (seed {})",
                spec.seed
            )
        })?;
        let d = self.obs_dim;
        env.write_obs(&mut self.obs[i * d..(i + 1) * d]);
        Ok(())
    }

    /// Resets every env from the source; returns the observations.
    pub fn reset_all(&mut self) -> Result<&[f32]> {
        for i in 0..self.envs.len() {
            self.reset_env(i)?;
        }
        self.rewards.fill(0.0);
        self.dones.fill(0.0);
        self.terminated.fill(false);
        self.truncated.fill(false);
        self.deltas.fill(0.0);
        self.finished.clear();
        Ok(&self.obs)
    }

    /// Steps env `i` with `actions[i]`. A finished env is reset at once:
    /// `obs()` then holds the new episode's first observation and
    /// `final_obs()` the last one of the finished episode.
    pub fn step(&mut self, actions: &[usize]) -> Result<()> {
        ensure!(
            actions.len() == self.envs.len(),
            "{} actions for {} envs",
            actions.len(),
            self.envs.len()
        );
        if let Some(bad) = actions.iter().find(|&&a| a >= NUM_ACTIONS) {
            anyhow::bail!("particle action {bad} out of range 0..{NUM_ACTIONS}");
        }
        self.finished.clear();
        let d = self.obs_dim;
        for (i, &a) in actions.iter().enumerate() {
            let env = &mut self.envs[i];
            let (r, term, trunc, info) = env.step_info(a);
            self.rewards[i] = r;
            self.terminated[i] = term;
            self.truncated[i] = trunc;
            self.dones[i] = if term || trunc { 1.0 } else { 0.0 };
            self.deltas[i * DELTA_DIM..(i + 1) * DELTA_DIM].copy_from_slice(&info.delta);
            if let Some(ep) = info.episode {
                env.write_obs(&mut self.final_obs[i * d..(i + 1) * d]);
                self.finished.push((i, ep));
                self.reset_env(i)?;
            } else {
                env.write_obs(&mut self.obs[i * d..(i + 1) * d]);
            }
        }
        Ok(())
    }

    pub fn len(&self) -> usize {
        self.envs.len()
    }
    pub fn is_empty(&self) -> bool {
        self.envs.is_empty()
    }
    pub fn task(&self) -> ParticleTask {
        self.task
    }
    pub fn obs_dim(&self) -> usize {
        self.obs_dim
    }
    /// `len × obs_dim`, row-major.
    pub fn obs(&self) -> &[f32] {
        &self.obs
    }
    /// Last observation of episodes that ended this step (rows of other envs are stale).
    pub fn final_obs(&self) -> &[f32] {
        &self.final_obs
    }
    pub fn rewards(&self) -> &[f32] {
        &self.rewards
    }
    /// 1.0 where the episode ended this step (terminated or truncated).
    pub fn dones(&self) -> &[f32] {
        &self.dones
    }
    pub fn terminated(&self) -> &[bool] {
        &self.terminated
    }
    pub fn truncated(&self) -> &[bool] {
        &self.truncated
    }
    /// `len × 4` agent state changes `[Δpos, Δvel]` of this step (raw).
    pub fn deltas(&self) -> &[f32] {
        &self.deltas
    }
    /// `(env index, summary)` of the episodes that ended this step.
    pub fn finished(&self) -> &[(usize, EpisodeSummary)] {
        &self.finished
    }
    pub fn env(&self, i: usize) -> &ParticleEnv {
        &self.envs[i]
    }
    pub fn num_actions(&self) -> usize {
        NUM_ACTIONS
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::envs::Env;

    #[test]
    fn matches_single_envs_and_auto_resets() {
        let cfg = ParticleConfig::default();
        let n = 4;
        let mut v = ParticleVecEnv::with_seeds(
            cfg.clone(),
            ParticleTask::ObjectPush,
            n,
            100,
            ParticleSpec::train,
        )
        .unwrap();
        // Reference: the same spec sequence replayed through single envs.
        let mut singles: Vec<ParticleEnv> = (0..n)
            .map(|_| ParticleEnv::new(cfg.clone()).unwrap())
            .collect();
        let mut next_seed = 100u64;
        for e in singles.iter_mut() {
            e.reset(&ParticleSpec::train(ParticleTask::ObjectPush, next_seed))
                .unwrap();
            next_seed += 1;
        }
        let mut episodes = 0;
        for t in 0..250usize {
            let actions: Vec<usize> = (0..n).map(|i| (t * 5 + i * 3) % 12).collect();
            v.step(&actions).unwrap();
            for i in 0..n {
                let s = singles[i].step(actions[i]).unwrap();
                assert_eq!(v.rewards()[i], s.reward);
                assert_eq!(v.dones()[i] == 1.0, s.done());
                assert_eq!(&v.deltas()[i * 4..i * 4 + 4], &s.info.delta);
                if s.done() {
                    episodes += 1;
                    assert_eq!(&v.final_obs()[i * 10..i * 10 + 10], s.obs.as_slice());
                    assert!(v
                        .finished()
                        .iter()
                        .any(|(j, ep)| *j == i && *ep == s.info.episode.unwrap()));
                    singles[i]
                        .reset(&ParticleSpec::train(ParticleTask::ObjectPush, next_seed))
                        .unwrap();
                    next_seed += 1;
                }
                assert_eq!(
                    &v.obs()[i * 10..i * 10 + 10],
                    singles[i].observe().as_slice()
                );
            }
        }
        assert!(episodes >= n * 2, "auto-reset never exercised ({episodes})");
    }

    #[test]
    fn rejects_bad_specs_and_actions() {
        let src: SpecSource = Box::new(|_| ParticleSpec::sample(ParticleTask::ObjectPush, 0.0, 1));
        let err = ParticleVecEnv::new(ParticleConfig::default(), ParticleTask::PointNav, 2, src)
            .err()
            .unwrap();
        assert!(err.to_string().contains("spec source gave a"), "{err}");
        let mut v = ParticleVecEnv::with_seeds(
            ParticleConfig::default(),
            ParticleTask::PointNav,
            2,
            0,
            ParticleSpec::train,
        )
        .unwrap();
        assert!(v.step(&[0]).is_err());
        assert!(v.step(&[0, 12]).is_err());
        v.step(&[0, 11]).unwrap();
    }
}
