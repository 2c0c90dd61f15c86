//! Replaying a split: every spec exactly as written (drift, disabled
//! actions, noise seed, start, goal) in a vectorised environment, with the
//! agent's randomness drawn from a generator seeded per episode from
//! (seed, split name, episode id), so results depend neither on the number
//! of environments nor on which slot an episode lands in.

use crate::agents::{Agent, View};
use crate::metrics::EpisodeRecord;
use crate::probe::ProbeSample;
use crate::results::Trajectory;
use anyhow::{bail, Context, Result};
use indicatif::ProgressBar;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use render::camera::{Camera, Pose};
use render::envs::nav::{NavObs, VecNavEnv};
use render::envs::particle::{ParticleConfig, ParticleEnv, ParticleSpec, ParticleTask};
use render::gpu::Gpu;
use render::sim::{angle_diff, delta_in_frame, Action, EpisodeSpec};
use render::tasks::{NavSim, SceneCache, TaskConfig};
use std::sync::Arc;

/// How a split is replayed.
#[derive(Clone, Debug)]
pub struct ReplayOptions {
    /// Environments stepped together (results do not depend on it).
    pub envs: usize,
    /// Seeds the agents' per-episode generators.
    pub seed: u64,
    /// Keep the paths of the first this-many episodes (navigation).
    pub trajectories: usize,
    /// Collect action embeddings at this step of an episode ...
    pub probe_step: u32,
    /// ... for the first this-many episodes of the split (0: none).
    pub probe_episodes: usize,
}

impl Default for ReplayOptions {
    fn default() -> Self {
        ReplayOptions {
            envs: 8,
            seed: 0,
            trajectories: 4,
            probe_step: 10,
            probe_episodes: 16,
        }
    }
}

/// One split replayed by one agent.
#[derive(Clone, Debug, Default, serde::Serialize, serde::Deserialize)]
pub struct SplitRun {
    /// In spec order.
    pub records: Vec<EpisodeRecord>,
    pub trajectories: Vec<Trajectory>,
    pub probe: Vec<ProbeSample>,
    pub steps: u64,
}

fn splitmix(mut z: u64) -> u64 {
    z = z.wrapping_add(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// A stable 64-bit key of (seed, split name, episode id).
pub fn episode_key(seed: u64, split: &str, id: u64) -> u64 {
    // FNV-1a over the name: stable across platforms and Rust versions.
    let mut h = 0xCBF2_9CE4_8422_2325u64;
    for b in split.bytes() {
        h = (h ^ b as u64).wrapping_mul(0x0100_0000_01B3);
    }
    splitmix(splitmix(seed ^ h) ^ id)
}

/// The agent's generator for one episode.
pub fn episode_rng(seed: u64, split: &str, id: u64) -> ChaCha8Rng {
    ChaCha8Rng::seed_from_u64(episode_key(seed, split, id))
}

/// What an episode in progress keeps.
struct Running {
    index: usize,
    steps: u32,
    poses: Vec<Pose>,
    actions: Vec<u8>,
}

/// What action `a` did the last time the episode used it: metres forward
/// for a move, degrees clockwise for a rotation (None: unused, or `End`).
fn realized(r: &Running, a: usize) -> Option<f32> {
    let j = r.actions.iter().rposition(|&x| x as usize == a)?;
    let (before, after) = (r.poses.get(j)?, r.poses.get(j + 1)?);
    match Action::from_index(a)? {
        Action::Move(_) => Some(delta_in_frame(before, after)[1]),
        Action::Rotate(_) => Some(angle_diff(before.yaw, after.yaw)),
        Action::End => None,
    }
}

/// The navigation environment shared by the splits of a run.
pub struct NavContext {
    pub gpu: Arc<Gpu>,
    pub scenes: Arc<SceneCache>,
    pub task: TaskConfig,
    pub camera: Camera,
}

impl NavContext {
    pub fn new(task: TaskConfig, camera: Camera) -> Result<NavContext> {
        Ok(NavContext {
            gpu: Arc::new(Gpu::new()?),
            scenes: Arc::default(),
            task,
            camera,
        })
    }
}

/// Replays navigation `specs` as split `split`.
pub fn replay_nav(
    ctx: &NavContext,
    agent: &mut dyn Agent,
    split: &str,
    specs: &[EpisodeSpec],
    opts: &ReplayOptions,
    bar: &ProgressBar,
) -> Result<SplitRun> {
    let n = opts.envs.clamp(1, specs.len().max(1));
    let ground_truth = agent.needs_ground_truth();
    let mut env = VecNavEnv::with_scenes(
        ctx.gpu.clone(),
        n,
        ctx.task.clone(),
        ctx.camera,
        ground_truth,
        specs.to_vec(),
        ctx.scenes.clone(),
    )
    .with_context(|| format!("split {split}"))?
    .with_semantic(ground_truth);
    agent.begin_split(n)?;
    let mut obs: Vec<Option<NavObs>> = env.reset().with_context(|| format!("split {split}"))?;
    let mut running: Vec<Option<Running>> = (0..n).map(|_| None).collect();
    let mut rngs: Vec<Option<ChaCha8Rng>> = vec![None; n];
    let mut records: Vec<Option<EpisodeRecord>> = vec![None; specs.len()];
    let mut run = SplitRun::default();
    let mut started = 0usize;
    // Episodes are pulled from the spec stream in slot order, so the k-th
    // one to start is specs[k].
    let mut begin = |i: usize,
                     sim: &NavSim,
                     running: &mut [Option<Running>],
                     rngs: &mut [Option<ChaCha8Rng>],
                     agent: &mut dyn Agent|
     -> Result<()> {
        let spec = &specs[started];
        if sim.spec.id != spec.id {
            bail!(
                "split {split}: slot {i} runs episode {} where {} was expected",
                sim.spec.id,
                spec.id
            );
        }
        running[i] = Some(Running {
            index: started,
            steps: 0,
            poses: vec![spec.start],
            actions: Vec::new(),
        });
        rngs[i] = Some(episode_rng(opts.seed, split, spec.id));
        agent.begin_episode(i)?;
        started += 1;
        Ok(())
    };
    {
        let sims: Vec<Option<&NavSim>> = env.sims().collect();
        for (i, sim) in sims.iter().enumerate() {
            if let Some(sim) = sim {
                begin(i, sim, &mut running, &mut rngs, agent)?;
            }
        }
    }
    while running.iter().any(Option::is_some) {
        let decision = {
            let sims: Vec<Option<&NavSim>> = env.sims().collect();
            agent.act(
                &View::Nav {
                    obs: &obs,
                    sims: &sims,
                },
                &mut rngs,
            )?
        };
        if let Some(e) = &decision.embeddings {
            for (i, r) in running.iter().enumerate() {
                let Some(r) = r else { continue };
                if r.steps == opts.probe_step && r.index < opts.probe_episodes {
                    let spec = &specs[r.index];
                    let (drift_m, drift_r) = spec.drift_at(r.steps);
                    run.probe.push(ProbeSample {
                        split: split.to_string(),
                        episode: spec.id,
                        drift_m,
                        drift_r,
                        embeddings: e.slot(i).to_vec(),
                        actions: e.actions,
                        dim: e.dim,
                        taken: (0..e.actions)
                            .map(|a| r.actions.contains(&(a as u8)))
                            .collect(),
                        realized: (0..e.actions).map(|a| realized(r, a)).collect(),
                    });
                }
            }
        }
        let steps = env
            .step(&decision.actions)
            .with_context(|| format!("split {split}"))?;
        let alive: Vec<bool> = env.sims().map(|s| s.is_some()).collect();
        for (i, step) in steps.into_iter().enumerate() {
            let Some(step) = step else {
                obs[i] = None;
                continue;
            };
            let r = running[i].as_mut().expect("a stepped slot runs an episode");
            r.steps += 1;
            r.poses.push(step.info.pose);
            r.actions.push(decision.actions[i] as u8);
            run.steps += 1;
            if let Some(m) = &step.info.episode {
                let r = running[i].take().expect("running");
                rngs[i] = None;
                let spec = &specs[r.index];
                records[r.index] =
                    Some(EpisodeRecord::from_nav(m, spec.disabled != 0, &spec.scene));
                if r.index < opts.trajectories {
                    run.trajectories.push(Trajectory {
                        spec: spec.clone(),
                        poses: r.poses,
                        actions: r.actions,
                        success: m.success,
                    });
                }
                bar.inc(1);
            }
            obs[i] = alive[i].then_some(step.obs);
        }
        let sims: Vec<Option<&NavSim>> = env.sims().collect();
        for i in 0..n {
            if running[i].is_none() {
                if let Some(sim) = sims[i] {
                    begin(i, sim, &mut running, &mut rngs, agent)?;
                }
            }
        }
    }
    run.trajectories.sort_by_key(|t| t.spec.id);
    run.records = records
        .into_iter()
        .enumerate()
        .map(|(k, r)| r.with_context(|| format!("split {split}: episode {k} never finished")))
        .collect::<Result<_>>()?;
    Ok(run)
}

/// A particle split: `episodes` fixed specs at one drift, start seeds
/// derived from (seed, split name, index) so every model meets the same ones.
pub fn particle_specs(
    task: ParticleTask,
    drift_deg: f32,
    episodes: usize,
    seed: u64,
    split: &str,
) -> Vec<ParticleSpec> {
    (0..episodes as u64)
        .map(|i| ParticleSpec::sample(task, drift_deg, episode_key(seed, split, i) ^ 0x5EED))
        .collect()
}

/// The name of the particle split at `drift_deg`: `particle_dr_+120`.
pub fn particle_split_name(drift_deg: f32) -> String {
    if drift_deg > 0.0 {
        format!("particle_dr_+{drift_deg}")
    } else {
        format!("particle_dr_{drift_deg}")
    }
}

/// Replays particle `specs` (episode ids are their indices).
pub fn replay_particle(
    cfg: &ParticleConfig,
    agent: &mut dyn Agent,
    split: &str,
    specs: &[ParticleSpec],
    opts: &ReplayOptions,
    bar: &ProgressBar,
) -> Result<SplitRun> {
    let Some(first) = specs.first() else {
        return Ok(SplitRun::default());
    };
    let task = first.task;
    let dim = task.obs_dim();
    let n = opts.envs.clamp(1, specs.len());
    let mut envs: Vec<ParticleEnv> = (0..n)
        .map(|_| ParticleEnv::new(cfg.clone()))
        .collect::<std::result::Result<_, _>>()
        .with_context(|| format!("split {split}"))?;
    agent.begin_split(n)?;
    let mut states = vec![0f32; n * dim];
    let mut drifts = vec![0f32; n];
    let mut running: Vec<Option<usize>> = vec![None; n];
    let mut steps_in: Vec<u32> = vec![0; n];
    // Actions used so far in each slot's episode, for the probe.
    let mut taken: Vec<Vec<usize>> = vec![Vec::new(); n];
    let mut rngs: Vec<Option<ChaCha8Rng>> = vec![None; n];
    let mut records: Vec<Option<EpisodeRecord>> = vec![None; specs.len()];
    let mut run = SplitRun::default();
    let mut next = 0usize;
    let mut start = |i: usize,
                     envs: &mut [ParticleEnv],
                     states: &mut [f32],
                     drifts: &mut [f32],
                     running: &mut [Option<usize>],
                     rngs: &mut [Option<ChaCha8Rng>],
                     agent: &mut dyn Agent|
     -> Result<()> {
        if next >= specs.len() {
            running[i] = None;
            rngs[i] = None;
            return Ok(());
        }
        let spec = &specs[next];
        if spec.task != task {
            bail!(
                "split {split}: episode {next} is {:?}, not {task:?}",
                spec.task
            );
        }
        envs[i]
            .try_reset(spec)
            .with_context(|| format!("split {split}: episode {next}"))?;
        envs[i].write_obs(&mut states[i * dim..(i + 1) * dim]);
        drifts[i] = spec.drift_deg;
        running[i] = Some(next);
        rngs[i] = Some(episode_rng(opts.seed, split, next as u64));
        agent.begin_episode(i)?;
        next += 1;
        Ok(())
    };
    for i in 0..n {
        start(
            i,
            &mut envs,
            &mut states,
            &mut drifts,
            &mut running,
            &mut rngs,
            agent,
        )?;
    }
    while running.iter().any(Option::is_some) {
        let odometry: Vec<f32> = envs.iter().flat_map(|e| e.odometry()).collect();
        let decision = agent.act(
            &View::Particle {
                states: &states,
                dim,
                drifts: &drifts,
                odometry: &odometry,
                config: cfg,
                task,
            },
            &mut rngs,
        )?;
        if let Some(e) = &decision.embeddings {
            for i in 0..n {
                if let Some(k) = running[i] {
                    if steps_in[i] == opts.probe_step && k < opts.probe_episodes {
                        run.probe.push(ProbeSample {
                            split: split.to_string(),
                            episode: k as u64,
                            drift_m: 0.0,
                            drift_r: drifts[i],
                            embeddings: e.slot(i).to_vec(),
                            actions: e.actions,
                            dim: e.dim,
                            taken: (0..e.actions).map(|a| taken[i].contains(&a)).collect(),
                            realized: Vec::new(),
                        });
                    }
                }
            }
        }
        for i in 0..n {
            let Some(k) = running[i] else { continue };
            let (_, _, _, info) = envs[i].step_info(decision.actions[i]);
            run.steps += 1;
            steps_in[i] += 1;
            taken[i].push(decision.actions[i]);
            if let Some(summary) = info.episode {
                records[k] = Some(EpisodeRecord::from_particle(k as u64, &summary));
                bar.inc(1);
                steps_in[i] = 0;
                taken[i].clear();
                start(
                    i,
                    &mut envs,
                    &mut states,
                    &mut drifts,
                    &mut running,
                    &mut rngs,
                    agent,
                )?;
            } else {
                envs[i].write_obs(&mut states[i * dim..(i + 1) * dim]);
            }
        }
    }
    run.records = records
        .into_iter()
        .enumerate()
        .map(|(k, r)| r.with_context(|| format!("split {split}: episode {k} never finished")))
        .collect::<Result<_>>()?;
    Ok(run)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn realized_is_what_the_last_use_did() {
        // Move(0.15) forward, Rotate(30) by 35° (drift), Move(0.15) into a wall.
        let r = Running {
            index: 0,
            steps: 3,
            poses: vec![
                Pose::new(0.0, 0.0, 0.0),
                Pose::new(0.0, -0.15, 0.0),
                Pose::new(0.0, -0.15, 35.0),
                Pose::new(0.0, -0.15, 35.0),
            ],
            actions: vec![1, 4, 1],
        };
        assert_eq!(realized(&r, 1), Some(0.0));
        assert!((realized(&r, 4).unwrap() - 35.0).abs() < 1e-4);
        assert_eq!(realized(&r, 0), None);
        let first = Running {
            steps: 1,
            poses: r.poses[..2].to_vec(),
            actions: vec![1],
            ..r
        };
        assert!((realized(&first, 1).unwrap() - 0.15).abs() < 1e-6);
    }
}
