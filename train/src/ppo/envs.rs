//! The trainer's view of an environment family: N envs stepped together,
//! observations as model tensors, the forward-loss target of every step,
//! finished-episode metrics, and a snapshot that restores the envs exactly
//! (each slot's spec and the actions taken in it, replayed on restore).

use super::config::EnvSection;
use crate::models::ModelConfig;
use crate::obs::{nav_obs_tensors, state_obs_tensors, ObsTensors};
use anyhow::{bail, Context, Result};
use candle_core::Device;
use rand::{Rng, SeedableRng};
use render::envs::nav::{NavObs, VecNavEnv};
use render::envs::particle::{ParticleEnv, ParticleSpec, ParticleTask};
use render::sim::{EpisodeSpec, TaskKind, END};
use render::tasks::oracle::Teacher;
use render::tasks::sampler::{sample_episodes, DriftDist, SamplerConfig};
use render::tasks::{SceneAssets, SceneCache, TaskConfig};
use serde::{Deserialize, Serialize};
use std::ops::Range;
use std::sync::Arc;

/// What a finished episode scored (SPL only where it is defined).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct EpisodeStats {
    pub success: bool,
    pub spl: Option<f32>,
    pub length: u32,
    pub reward: f32,
}

/// One step of all envs.
pub struct EnvStep {
    pub rewards: Vec<f32>,
    /// 1 where the episode ended at this step (the env has already reset).
    pub dones: Vec<f32>,
    /// The true state change of this step, scaled, `[B·k]`.
    pub targets: Vec<f32>,
    /// 0 where the forward loss must not look (`End`), else 1.
    pub target_mask: Vec<f32>,
    pub finished: Vec<EpisodeStats>,
}

/// Where every env stands, for an exact resume.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub enum EnvSnapshot {
    Particle {
        next_seed: u64,
        slots: Vec<(ParticleSpec, Vec<usize>)>,
    },
    Nav {
        next_spec: u64,
        slots: Vec<(EpisodeSpec, Vec<usize>)>,
    },
}

/// Every method that takes `envs` works on that range of the envs alone,
/// so a rollout can step one group of envs while the policy acts for
/// another (`PpoConfig::env_groups`). Stepping `0..k` then `k..n` is one
/// step of all n: ended episodes are replaced in env order either way.
/// `Send`: a group's step runs on a worker thread.
pub trait TrainEnvs: Send {
    fn num_envs(&self) -> usize;
    fn num_actions(&self) -> usize;
    /// Width k of the forward-loss target.
    fn target_dim(&self) -> usize;
    fn observe(&self, envs: Range<usize>, cfg: &ModelConfig, dev: &Device) -> Result<ObsTensors>;
    /// One action per env of `envs`, in order.
    fn step(&mut self, envs: Range<usize>, actions: &[usize]) -> Result<EnvStep>;
    fn snapshot(&self) -> EnvSnapshot;
    /// The drift-aware expert's action in the envs `envs` now (the teacher
    /// of `PpoConfig::imitation_coef`; particle tasks have one expert,
    /// whatever `teacher` says); an error where the task has none.
    fn expert_actions(&self, envs: Range<usize>, teacher: Teacher) -> Result<Vec<u32>>;
}

/// `envs` checked against `n` envs and `actions` (one per env of the range).
fn check_range(envs: &Range<usize>, n: usize, actions: usize) -> Result<()> {
    if envs.start > envs.end || envs.end > n {
        bail!("envs {envs:?} of {n}");
    }
    if actions != envs.len() {
        bail!("{actions} actions for {} envs", envs.len());
    }
    Ok(())
}

/// Builds the run's envs, fresh (`None`) or from a snapshot.
pub fn make_envs(
    env: &EnvSection,
    num_envs: usize,
    seed: u64,
    snapshot: Option<EnvSnapshot>,
) -> Result<Box<dyn TrainEnvs>> {
    Ok(match env {
        EnvSection::Particle {
            task,
            config,
            drift_deg,
        } => Box::new(ParticleEnvs::new(
            *task,
            config.clone(),
            *drift_deg,
            num_envs,
            seed,
            snapshot,
        )?),
        EnvSection::Nav {
            scenes,
            task,
            rules,
            camera,
            drift,
            sampler,
            train_success_distance,
        } => {
            let rules = &TaskConfig {
                pointnav_success_distance: train_success_distance
                    .unwrap_or(rules.pointnav_success_distance),
                ..rules.clone()
            };
            let stream = NavSpecStream::new(scenes, *task, rules, sampler.clone(), *drift, seed)?;
            Box::new(NavEnvs::new(stream, rules, *camera, num_envs, snapshot)?)
        }
    })
}

// ---- particle -------------------------------------------------------------

pub struct ParticleEnvs {
    task: ParticleTask,
    drift_deg: (f32, f32),
    envs: Vec<ParticleEnv>,
    logs: Vec<Vec<usize>>,
    next_seed: u64,
    obs: Vec<f32>,
}

impl ParticleEnvs {
    fn new(
        task: ParticleTask,
        config: render::envs::particle::ParticleConfig,
        drift_deg: (f32, f32),
        n: usize,
        seed: u64,
        snapshot: Option<EnvSnapshot>,
    ) -> Result<Self> {
        let env = ParticleEnv::new(config)?;
        let d = task.obs_dim();
        let mut me = ParticleEnvs {
            task,
            drift_deg,
            envs: vec![env; n],
            logs: vec![Vec::new(); n],
            next_seed: seed.wrapping_mul(1_000_003),
            obs: vec![0.0; n * d],
        };
        match snapshot {
            None => {
                for i in 0..n {
                    let spec = me.next_spec();
                    me.reset(i, &spec)?;
                }
            }
            Some(EnvSnapshot::Particle { next_seed, slots }) => {
                if slots.len() != n {
                    bail!("the snapshot holds {} envs, the config {n}", slots.len());
                }
                me.next_seed = next_seed;
                for (i, (spec, actions)) in slots.into_iter().enumerate() {
                    me.reset(i, &spec)?;
                    for &a in &actions {
                        me.envs[i].step_info(a);
                    }
                    me.envs[i].write_obs(&mut me.obs[i * d..(i + 1) * d]);
                    me.logs[i] = actions;
                }
            }
            Some(_) => bail!("the snapshot is of visual envs, the config of particles"),
        }
        Ok(me)
    }

    /// The training episode for the next seed: drift ~ U(drift_deg) drawn
    /// from the seed itself, so the stream depends only on the run's seed.
    fn next_spec(&mut self) -> ParticleSpec {
        let seed = self.next_seed;
        self.next_seed = self.next_seed.wrapping_add(1);
        let (lo, hi) = self.drift_deg;
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed ^ 0x5EED_D41F);
        let drift = if hi > lo {
            rng.random_range(lo..hi)
        } else {
            lo
        };
        ParticleSpec::sample(self.task, drift, seed)
    }

    fn reset(&mut self, i: usize, spec: &ParticleSpec) -> Result<()> {
        self.envs[i]
            .try_reset(spec)
            .with_context(|| format!("particle episode seed {}", spec.seed))?;
        let d = self.task.obs_dim();
        self.envs[i].write_obs(&mut self.obs[i * d..(i + 1) * d]);
        self.logs[i].clear();
        Ok(())
    }
}

impl TrainEnvs for ParticleEnvs {
    fn num_envs(&self) -> usize {
        self.envs.len()
    }
    fn num_actions(&self) -> usize {
        render::envs::particle::NUM_ACTIONS
    }
    fn target_dim(&self) -> usize {
        render::envs::particle::DELTA_DIM
    }
    fn observe(&self, envs: Range<usize>, cfg: &ModelConfig, dev: &Device) -> Result<ObsTensors> {
        let dim = self.task.obs_dim();
        let obs = &self.obs[envs.start * dim..envs.end * dim];
        let mut o = state_obs_tensors(obs, cfg, dev)?;
        let envs = &self.envs[envs];
        let d: Vec<(f32, f32)> = envs.iter().map(|e| (0.0, e.spec().drift_deg)).collect();
        o.drift = Some(crate::obs::drift_tensor(&d, dev)?);
        let odo: Vec<f32> = envs.iter().flat_map(|e| e.odometry()).collect();
        o.odometry = Some(crate::obs::particle_odometry_tensor(&odo, dev)?);
        Ok(o)
    }
    fn step(&mut self, envs: Range<usize>, actions: &[usize]) -> Result<EnvStep> {
        check_range(&envs, self.envs.len(), actions.len())?;
        let n = envs.len();
        let k = self.target_dim();
        let d = self.task.obs_dim();
        let mut out = EnvStep {
            rewards: vec![0.0; n],
            dones: vec![0.0; n],
            targets: vec![0.0; n * k],
            target_mask: vec![1.0; n],
            finished: Vec::new(),
        };
        for ((j, &a), i) in actions.iter().enumerate().zip(envs) {
            let (r, _term, _trunc, info) = self.envs[i].step_info(a);
            self.logs[i].push(a);
            out.rewards[j] = r;
            for (c, v) in info.delta.iter().enumerate() {
                out.targets[j * k + c] = v * crate::obs::PARTICLE_DELTA_SCALE;
            }
            if let Some(ep) = info.episode {
                out.dones[j] = 1.0;
                out.finished.push(EpisodeStats {
                    success: ep.success,
                    spl: None,
                    length: ep.steps,
                    reward: ep.total_reward,
                });
                let spec = self.next_spec();
                self.reset(i, &spec)?;
            } else {
                self.envs[i].write_obs(&mut self.obs[i * d..(i + 1) * d]);
            }
        }
        Ok(out)
    }
    fn expert_actions(&self, envs: Range<usize>, _: Teacher) -> Result<Vec<u32>> {
        if let Some(why) = super::config::no_particle_expert(self.task) {
            bail!(why);
        }
        let d = self.task.obs_dim();
        Ok(envs
            .map(|i| {
                let (e, obs) = (&self.envs[i], &self.obs[i * d..(i + 1) * d]);
                render::envs::particle::scripted::pointnav_action(
                    obs,
                    e.spec().drift_deg,
                    e.config(),
                ) as u32
            })
            .collect())
    }
    fn snapshot(&self) -> EnvSnapshot {
        EnvSnapshot::Particle {
            next_seed: self.next_seed,
            slots: self
                .envs
                .iter()
                .zip(&self.logs)
                .map(|(e, l)| (*e.spec(), l.clone()))
                .collect(),
        }
    }
}

// ---- visual navigation ----------------------------------------------------

/// Training episodes sampled in chunks on demand (chunk c from the run's
/// seed and c, shuffled across scenes), ids = position in the stream, so
/// the stream can be restarted at any position.
#[derive(Clone)]
pub struct NavSpecStream {
    scenes: Vec<(String, Arc<SceneAssets>)>,
    cache: Arc<SceneCache>,
    task: TaskKind,
    sampler: SamplerConfig,
    drift: DriftDist,
    seed: u64,
    next: u64,
    chunk: Vec<EpisodeSpec>,
    /// Why sampling stopped, for the error the envs then raise (the
    /// iterator itself can only end).
    failure: Arc<std::sync::Mutex<Option<String>>>,
}

const CHUNK: u64 = 64;

impl NavSpecStream {
    pub fn new(
        dir: &std::path::Path,
        task: TaskKind,
        rules: &TaskConfig,
        sampler: SamplerConfig,
        drift: DriftDist,
        seed: u64,
    ) -> Result<Self> {
        let files = render::scene::scene_files(dir)
            .with_context(|| format!("env.scenes = {}", dir.display()))?;
        if files.is_empty() {
            bail!("env.scenes: no .glb scenes in {}", dir.display());
        }
        let cache = Arc::new(SceneCache::default());
        let scenes = files
            .iter()
            .map(|p| {
                let name = p.display().to_string();
                Ok((name.clone(), cache.get(&name, rules)?))
            })
            .collect::<Result<Vec<_>>>()?;
        Ok(NavSpecStream {
            scenes,
            cache,
            task,
            sampler,
            drift,
            seed,
            next: 0,
            chunk: Vec::new(),
            failure: Arc::default(),
        })
    }

    /// The loaded scenes the stream samples from (shareable with the envs
    /// that run its episodes).
    pub fn cache(&self) -> Arc<SceneCache> {
        self.cache.clone()
    }

    /// Why sampling stopped, if the stream ran dry.
    pub fn failure_reason(&self) -> Option<String> {
        self.failure
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .clone()
    }

    /// Where the stream records why it ran dry (shared by its clones).
    fn failure(&self) -> Arc<std::sync::Mutex<Option<String>>> {
        self.failure.clone()
    }

    /// Restarts the stream from another seed (ids from 0 again).
    pub fn reseed(&mut self, seed: u64) {
        self.seed = seed;
        self.seek(0);
    }

    /// Positions the stream so the next spec has id `pos`.
    pub fn seek(&mut self, pos: u64) {
        self.next = pos;
        self.chunk.clear();
    }

    fn fill(&mut self) -> Result<()> {
        let c = self.next / CHUNK;
        let seed = self.seed ^ c.wrapping_mul(0x9E37_79B9_7F4A_7C15);
        let mut specs = sample_episodes(
            &self.scenes,
            self.task,
            CHUNK as usize,
            seed,
            &self.sampler,
            &self.drift,
        )?;
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        rand::seq::SliceRandom::shuffle(specs.as_mut_slice(), &mut rng);
        for (i, s) in specs.iter_mut().enumerate() {
            s.id = c * CHUNK + i as u64;
        }
        let skip = (self.next % CHUNK) as usize;
        specs.drain(..skip);
        specs.reverse();
        self.chunk = specs;
        Ok(())
    }
}

impl Iterator for NavSpecStream {
    type Item = EpisodeSpec;
    fn next(&mut self) -> Option<EpisodeSpec> {
        if self.chunk.is_empty() {
            if let Err(e) = self.fill() {
                let why = format!("sampling training episodes: {e:#}");
                *self.failure.lock().unwrap_or_else(|p| p.into_inner()) = Some(why);
                return None;
            }
        }
        let s = self.chunk.pop()?;
        self.next = s.id + 1;
        Some(s)
    }
}

pub struct NavEnvs {
    env: VecNavEnv,
    obs: Vec<NavObs>,
    logs: Vec<Vec<usize>>,
    failure: Arc<std::sync::Mutex<Option<String>>>,
}

/// The error of a training stream that ended: its sampling failure if any.
fn ran_dry(failure: &std::sync::Mutex<Option<String>>) -> anyhow::Error {
    match failure.lock().unwrap_or_else(|p| p.into_inner()).as_deref() {
        Some(why) => anyhow::anyhow!("the training episode stream ran dry: {why}"),
        None => anyhow::anyhow!("the training episode stream ran dry"),
    }
}

impl NavEnvs {
    fn new(
        mut stream: NavSpecStream,
        rules: &TaskConfig,
        camera: render::camera::Camera,
        n: usize,
        snapshot: Option<EnvSnapshot>,
    ) -> Result<Self> {
        let gpu = Arc::new(render::gpu::Gpu::new()?);
        let cache = stream.cache.clone();
        let failure = stream.failure();
        let (restore, logs) = match snapshot {
            None => (None, vec![Vec::new(); n]),
            Some(EnvSnapshot::Nav { next_spec, slots }) => {
                stream.seek(next_spec);
                let logs = slots.iter().map(|(_, a)| a.clone()).collect();
                (Some(slots), logs)
            }
            Some(_) => bail!("the snapshot is of particle envs, the config of visual ones"),
        };
        let mut env = VecNavEnv::with_scenes(gpu, n, rules.clone(), camera, false, stream, cache)?;
        let obs = match restore {
            None => env.reset()?,
            Some(slots) => env.restore(slots)?,
        };
        let obs = obs
            .into_iter()
            .map(|o| o.ok_or_else(|| ran_dry(&failure)))
            .collect::<Result<_>>()?;
        Ok(NavEnvs {
            env,
            obs,
            logs,
            failure,
        })
    }
}

impl TrainEnvs for NavEnvs {
    fn num_envs(&self) -> usize {
        self.obs.len()
    }
    fn num_actions(&self) -> usize {
        render::sim::NUM_ACTIONS
    }
    fn target_dim(&self) -> usize {
        3
    }
    fn observe(&self, envs: Range<usize>, cfg: &ModelConfig, dev: &Device) -> Result<ObsTensors> {
        let refs: Vec<&NavObs> = self.obs[envs.clone()].iter().collect();
        let mut o = nav_obs_tensors(&refs, cfg, dev)?;
        let d: Vec<(f32, f32)> = (self.env.sims().skip(envs.start).take(envs.len()))
            .map(|s| s.map_or((0.0, 0.0), |s| (s.spec.drift_m, s.spec.drift_r)))
            .collect();
        o.drift = Some(crate::obs::drift_tensor(&d, dev)?);
        Ok(o)
    }
    fn step(&mut self, envs: Range<usize>, actions: &[usize]) -> Result<EnvStep> {
        check_range(&envs, self.obs.len(), actions.len())?;
        let n = envs.len();
        let steps = self.env.step_range(envs.clone(), actions)?;
        let mut out = EnvStep {
            rewards: vec![0.0; n],
            dones: vec![0.0; n],
            targets: vec![0.0; n * 3],
            target_mask: vec![1.0; n],
            finished: Vec::new(),
        };
        for ((j, s), i) in steps.into_iter().enumerate().zip(envs) {
            let s = s.ok_or_else(|| ran_dry(&self.failure))?;
            out.rewards[j] = s.reward;
            let d = crate::obs::scaled_nav_delta(s.info.motion.delta);
            out.targets[j * 3..j * 3 + 3].copy_from_slice(&d);
            if actions[j] == END {
                out.target_mask[j] = 0.0;
            }
            if s.done() {
                out.dones[j] = 1.0;
                self.logs[i].clear();
                if let Some(m) = &s.info.episode {
                    out.finished.push(EpisodeStats {
                        success: m.success,
                        spl: Some(m.spl),
                        length: m.episode_length,
                        reward: m.total_reward,
                    });
                }
            } else {
                self.logs[i].push(actions[j]);
            }
            self.obs[i] = s.obs;
        }
        Ok(out)
    }
    fn expert_actions(&self, envs: Range<usize>, teacher: Teacher) -> Result<Vec<u32>> {
        (self.env.sims().skip(envs.start).take(envs.len()))
            .map(|s| {
                let s = s.ok_or_else(|| ran_dry(&self.failure))?;
                Ok(teacher.action(s) as u32)
            })
            .collect()
    }
    fn snapshot(&self) -> EnvSnapshot {
        let slots: Vec<(EpisodeSpec, Vec<usize>)> = self
            .env
            .sims()
            .zip(&self.logs)
            .map(|(s, l)| {
                (
                    s.expect("training streams never run dry").spec.clone(),
                    l.clone(),
                )
            })
            .collect();
        let next_spec = slots.iter().map(|(s, _)| s.id + 1).max().unwrap_or(0);
        EnvSnapshot::Nav { next_spec, slots }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// `End` at the first step, in houses where every start is ≥ 1 m from
    /// its goal: a success only where the training radius reaches that far.
    fn first_step_end_succeeds(train_success_distance: Option<f32>) -> Vec<bool> {
        let env = EnvSection::Nav {
            scenes: concat!(env!("CARGO_MANIFEST_DIR"), "/../assets/scenes/val").into(),
            task: TaskKind::PointNav,
            rules: TaskConfig::default(),
            camera: render::camera::Camera::with_size(8, 8),
            drift: DriftDist::PAPER_TRAIN,
            sampler: Default::default(),
            train_success_distance,
        };
        let mut envs = make_envs(&env, 3, 0, None).unwrap();
        let step = envs.step(0..3, &[END; 3]).unwrap();
        assert_eq!(step.finished.len(), 3);
        step.finished.iter().map(|s| s.success).collect()
    }

    #[test]
    fn train_success_distance_sets_the_training_radius_only() {
        assert_eq!(first_step_end_succeeds(None), [false; 3]);
        assert_eq!(first_step_end_succeeds(Some(100.0)), [true; 3]);
    }
}
