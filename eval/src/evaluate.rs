//! `aap eval`: which agents, which splits, replay them all, aggregate and
//! write the result files.

use crate::agents::{Agent, OracleAgent, PolicyAgent, RandomAgent};
use crate::probe::{self, ProbeSample};
use crate::replay::{self, NavContext, ReplayOptions, SplitRun};
use crate::results::{EnvKind, EvalResults, SplitResult, FORMAT_VERSION, SOFT_SPL_NOTE};
use anyhow::{bail, Result};
use indicatif::{ProgressBar, ProgressStyle};
use render::camera::Camera;
use render::envs::particle::{ParticleConfig, ParticleSpec, ParticleTask};
use render::sim::{angle_diff, read_specs, EpisodeSpec, TaskKind};
use render::tasks::oracle::Teacher;
use render::tasks::TaskConfig;
use std::path::{Path, PathBuf};
use std::time::Instant;
use train::envcfg::EnvConfig;
use train::models::ModelConfig;

/// Who is evaluated.
#[derive(Clone, Debug)]
pub enum AgentSpec {
    /// One or more checkpoint folders of the same model (e.g. 3 seeds).
    Checkpoints(Vec<PathBuf>),
    /// A scripted teacher (`render::tasks::oracle::Teacher`): the
    /// drift-aware oracle, or one of ObjectNav's searching teachers
    /// (PointNav: the oracle; particle envs: their scripted controllers).
    Teacher(Teacher),
    /// Uniformly random actions.
    Random,
}

/// Which episodes.
#[derive(Clone, Debug)]
pub enum SplitSource {
    /// Spec files `DIR/NAME.jsonl`; no names: every `test_*` split in DIR.
    Nav { dir: PathBuf, names: Vec<String> },
    /// Particle splits at these rotation drifts (degrees).
    Particle { drifts: Vec<f32> },
    /// Particle checkpoints: the paper's unseen drifts; otherwise an error
    /// asking for a splits folder.
    Default,
}

#[derive(Clone, Debug)]
pub struct EvalConfig {
    /// Who is evaluated (default: the oracle).
    pub agent: AgentSpec,
    /// Which splits are replayed (the default names no drift, so it must be set).
    pub splits: SplitSource,
    /// First N episodes of each split (navigation default: all; particle: 100).
    pub episodes: Option<usize>,
    /// How each split is replayed: envs, seed, trajectories and probes kept.
    pub replay: ReplayOptions,
    /// Scripted agents in navigation: the camera (they do not look, but
    /// ObjectNav success needs the target in its frame).
    pub scripted_camera: Camera,
    /// Scripted agents: how far that camera looks down; None takes the
    /// splits' task default (`Camera::default_pitch`: ObjectNav 30°).
    pub scripted_pitch: Option<f32>,
    /// Scripted agents in the particle env: the task.
    pub scripted_particle_task: ParticleTask,
    /// Checkpoints act by the argmax of their logits, not by sampling.
    pub greedy: bool,
    /// Checkpoints sample from `softmax(logits / temperature)` (default 1,
    /// the policy's own distribution; ignored when `greedy`).
    pub temperature: f32,
    /// ObjectNav checkpoints read the ground truth of each frame instead
    /// of their frozen detector's logits, its near cell at this depth in
    /// metres (`agents::PolicyAgent::oracle_detector`): a diagnostic of
    /// what a perfect detector gives the same policy, never a result.
    pub oracle_detector: Option<f32>,
    /// Checkpoints stop by the oracle (`End` exactly when it would succeed,
    /// never otherwise: `agents::PolicyAgent::oracle_stop`), so SR scores
    /// the search alone: a diagnostic, never a result.
    pub oracle_stop: bool,
    /// Show a progress bar on the terminal (default off).
    pub progress: bool,
}

impl Default for EvalConfig {
    fn default() -> Self {
        EvalConfig {
            agent: AgentSpec::Teacher(Teacher::Oracle),
            splits: SplitSource::Particle { drifts: Vec::new() },
            episodes: None,
            replay: ReplayOptions::default(),
            scripted_camera: Camera::with_size(64, 64),
            scripted_pitch: None,
            scripted_particle_task: ParticleTask::PointNav,
            greedy: false,
            temperature: 1.0,
            oracle_detector: None,
            oracle_stop: false,
            progress: false,
        }
    }
}

/// A loaded checkpoint with the environment it asks for.
struct Loaded {
    dir: PathBuf,
    model: String,
    config: ModelConfig,
    policy: Box<dyn train::policy::Policy>,
    env: EnvConfig,
}

fn load(dir: &Path) -> Result<Loaded> {
    let l = train::checkpoint::load_policy(dir, &train::device::current())?;
    let env = EnvConfig::of_checkpoint(dir, &l.meta.config)?;
    Ok(Loaded {
        dir: dir.to_path_buf(),
        model: l.meta.model,
        config: l.meta.config,
        policy: l.policy,
        env,
    })
}

/// The spec files of the requested splits, each capped at `episodes`.
pub fn nav_splits(
    dir: &Path,
    names: &[String],
    episodes: Option<usize>,
) -> Result<Vec<(String, PathBuf, Vec<EpisodeSpec>)>> {
    let available = || -> Vec<String> {
        let mut v: Vec<String> = std::fs::read_dir(dir)
            .into_iter()
            .flatten()
            .filter_map(|e| e.ok().map(|e| e.path()))
            .filter(|p| p.extension().is_some_and(|x| x == "jsonl"))
            .filter_map(|p| p.file_stem().map(|s| s.to_string_lossy().into_owned()))
            .collect();
        v.sort();
        v
    };
    if !dir.is_dir() {
        bail!("splits folder {} does not exist", dir.display());
    }
    let names: Vec<String> = if names.is_empty() {
        let v: Vec<String> = available()
            .into_iter()
            .filter(|n| n.starts_with("test_"))
            .collect();
        if v.is_empty() {
            bail!(
                "{}: no test_*.jsonl split files (write them with `aap dataset splits`)",
                dir.display()
            );
        }
        v
    } else {
        names.to_vec()
    };
    names
        .into_iter()
        .map(|name| {
            let file = dir.join(format!("{name}.jsonl"));
            if !file.is_file() {
                bail!(
                    "split {name:?}: {} does not exist (available: {})",
                    file.display(),
                    available().join(", ")
                );
            }
            let mut specs = read_specs(&file)?;
            if let Some(n) = episodes {
                specs.truncate(n);
            }
            if specs.is_empty() {
                bail!("split {name:?}: {} holds no episodes", file.display());
            }
            Ok((name, file, specs))
        })
        .collect()
}

/// What `results.json` says of a split's drifts (`SplitResult`'s fields).
struct SplitMeta {
    name: String,
    source: String,
    drift_m: Option<f32>,
    drift_r: Option<f32>,
    disabled: u16,
    drift_extent: Option<[f32; 2]>,
    drift_changes: bool,
}

/// The largest |d_m| and |d_r| of specs that do not share one drift.
fn drift_extent(specs: &[EpisodeSpec]) -> Option<[f32; 2]> {
    let shared = common(specs.iter().map(|s| s.drift_m)).is_some()
        && common(specs.iter().map(|s| s.drift_r)).is_some();
    (!shared).then(|| {
        specs.iter().fold([0.0f32; 2], |[m, r], s| {
            [
                m.max(s.drift_m.abs()),
                r.max(angle_diff(0.0, s.drift_r).abs()),
            ]
        })
    })
}

/// One shared value, if all agree.
fn common(v: impl Iterator<Item = f32>) -> Option<f32> {
    let mut it = v.peekable();
    let first = *it.peek()?;
    it.all(|x| x == first).then_some(first)
}

enum Splits {
    Nav {
        ctx: NavContext,
        splits: Vec<(String, PathBuf, Vec<EpisodeSpec>)>,
    },
    Particle {
        config: ParticleConfig,
        splits: Vec<(String, Vec<ParticleSpec>)>,
    },
}

/// An evaluation resolved: its agents (one per checkpoint, or the
/// scripted one) and its splits, ready to replay.
pub(crate) struct Prepared {
    model: String,
    agents: Vec<Box<dyn Agent>>,
    splits: Splits,
    /// The checkpoint folders, in order (empty for scripted agents).
    pub(crate) checkpoints: Vec<PathBuf>,
}

/// Runs the evaluation; `out` receives the result files.
pub fn evaluate(cfg: &EvalConfig, out: &Path) -> Result<EvalResults> {
    let t0 = Instant::now();
    let mut p = prepare(cfg)?;
    let bar = progress_bar(cfg, p.episodes(None));
    let mut parts = Vec::new();
    for j in 0..p.split_names().len() {
        parts.push(p.replay_split(j, cfg, &bar)?);
    }
    bar.finish_and_clear();
    assemble(cfg, &p, parts, t0, out)
}

pub(crate) fn progress_bar(cfg: &EvalConfig, episodes: usize) -> ProgressBar {
    if cfg.progress {
        ProgressBar::new(episodes as u64).with_style(
            ProgressStyle::with_template(
                "{msg:24} [{bar:32}] {pos}/{len} episodes {per_sec} eta {eta}",
            )
            .expect("template")
            .progress_chars("=> "),
        )
    } else {
        ProgressBar::hidden()
    }
}

/// Loads the checkpoints and resolves the splits of `cfg`.
pub(crate) fn prepare(cfg: &EvalConfig) -> Result<Prepared> {
    let loaded: Vec<Loaded> = match &cfg.agent {
        AgentSpec::Checkpoints(dirs) => {
            if dirs.is_empty() {
                bail!("no checkpoint given");
            }
            dirs.iter().map(|d| load(d)).collect::<Result<_>>()?
        }
        _ => Vec::new(),
    };
    if let Some(first) = loaded.first() {
        for l in &loaded[1..] {
            if l.model != first.model || l.env != first.env || l.config.input != first.config.input
            {
                bail!(
                    "{}: model {:?} with env {:?} differs from {} ({:?}, {:?}); \
                     checkpoints evaluated together must share model and environment",
                    l.dir.display(),
                    l.model,
                    l.env,
                    first.dir.display(),
                    first.model,
                    first.env
                );
            }
        }
    }
    let model = match (&cfg.agent, loaded.first()) {
        (AgentSpec::Teacher(t), _) => t.name().to_string(),
        (AgentSpec::Random, _) => "random".to_string(),
        (_, Some(l)) => l.model.clone(),
        (_, None) => unreachable!("checked above"),
    };
    let env = loaded.first().map(|l| l.env.clone());
    let source = match (&cfg.splits, &env) {
        (SplitSource::Default, Some(EnvConfig::Particle { .. })) => SplitSource::Particle {
            drifts: render::envs::particle::EVAL_DRIFTS_DEG.to_vec(),
        },
        (SplitSource::Default, _) => {
            bail!("which episodes? give --splits DIR (navigation) or --particle-drifts")
        }
        (s, _) => s.clone(),
    };
    let splits = match (&source, &env) {
        (SplitSource::Default, _) => unreachable!("resolved above"),
        (SplitSource::Nav { .. }, Some(EnvConfig::Particle { .. })) => bail!(
            "{}: a particle checkpoint; evaluate it with --particle-drifts",
            loaded[0].dir.display()
        ),
        (SplitSource::Particle { .. }, Some(EnvConfig::Nav { .. })) => bail!(
            "{}: a navigation checkpoint; evaluate it with --splits",
            loaded[0].dir.display()
        ),
        (SplitSource::Nav { dir, names }, env) => {
            let splits = nav_splits(dir, names, cfg.episodes)?;
            let (task, camera) = match env {
                Some(EnvConfig::Nav { task, camera }) => (task.clone(), *camera),
                _ => {
                    let kind = splits
                        .iter()
                        .find_map(|(_, _, specs)| specs.first().map(|s| s.task))
                        .unwrap_or(TaskKind::PointNav);
                    let pitch = cfg
                        .scripted_pitch
                        .unwrap_or_else(|| Camera::default_pitch(kind));
                    (
                        TaskConfig::default(),
                        Camera {
                            pitch,
                            ..cfg.scripted_camera
                        },
                    )
                }
            };
            Splits::Nav {
                splits,
                ctx: NavContext::new(task, camera)?,
            }
        }
        (SplitSource::Particle { drifts }, env) => {
            if drifts.is_empty() {
                bail!("no particle drifts given");
            }
            let (task, config) = match env {
                Some(EnvConfig::Particle { task, config }) => (*task, config.clone()),
                _ => (cfg.scripted_particle_task, ParticleConfig::default()),
            };
            let n = cfg.episodes.unwrap_or(100);
            let splits = drifts
                .iter()
                .map(|&d| {
                    let name = replay::particle_split_name(d);
                    let specs = replay::particle_specs(task, d, n, cfg.replay.seed, &name);
                    (name, specs)
                })
                .collect();
            Splits::Particle { config, splits }
        }
    };
    let checkpoints = loaded.iter().map(|l| l.dir.clone()).collect();
    let mut agents: Vec<Box<dyn Agent>> = Vec::new();
    for l in loaded {
        agents.push(Box::new(
            PolicyAgent::new(&l.model, l.policy, l.config, cfg.replay.envs.max(1))?
                .greedy(cfg.greedy)
                .temperature(cfg.temperature)?
                .oracle_detector(cfg.oracle_detector)?
                .oracle_stop(cfg.oracle_stop)?,
        ));
    }
    match &cfg.agent {
        AgentSpec::Teacher(t) => agents.push(Box::new(OracleAgent::new(*t))),
        AgentSpec::Random => agents.push(Box::new(RandomAgent {
            num_actions: match &splits {
                Splits::Nav { .. } => render::sim::NUM_ACTIONS,
                Splits::Particle { .. } => render::envs::particle::NUM_ACTIONS,
            },
        })),
        AgentSpec::Checkpoints(_) => {}
    }
    Ok(Prepared {
        model,
        agents,
        splits,
        checkpoints,
    })
}

impl Prepared {
    pub(crate) fn model(&self) -> &str {
        &self.model
    }

    pub(crate) fn agents_len(&self) -> usize {
        self.agents.len()
    }

    pub(crate) fn split_names(&self) -> Vec<&str> {
        match &self.splits {
            Splits::Nav { splits, .. } => splits.iter().map(|s| s.0.as_str()).collect(),
            Splits::Particle { splits, .. } => splits.iter().map(|s| s.0.as_str()).collect(),
        }
    }

    /// Episodes to replay, over all agents: of split `only`, or of all.
    pub(crate) fn episodes(&self, only: Option<usize>) -> usize {
        let per_split: Vec<usize> = match &self.splits {
            Splits::Nav { splits, .. } => splits.iter().map(|s| s.2.len()).collect(),
            Splits::Particle { splits, .. } => splits.iter().map(|s| s.1.len()).collect(),
        };
        let n = only.map_or_else(|| per_split.iter().sum(), |j| per_split[j]);
        n * self.agents.len()
    }

    /// A fingerprint of split `j`'s episodes (for job parts).
    pub(crate) fn specs_sha256(&self, j: usize) -> String {
        let bytes = match &self.splits {
            Splits::Nav { splits, .. } => serde_json::to_vec(&splits[j].2),
            Splits::Particle { splits, .. } => serde_json::to_vec(&splits[j].1),
        }
        .expect("specs serialise");
        dataset::manifest::sha256_hex(&bytes)
    }

    /// Split `j` replayed by every agent (one run per agent, in order).
    /// Episodes are seeded per (seed, split, episode), so the runs do not
    /// depend on which other splits this process replays.
    pub(crate) fn replay_split(
        &mut self,
        j: usize,
        cfg: &EvalConfig,
        bar: &ProgressBar,
    ) -> Result<Vec<SplitRun>> {
        let mut runs = Vec::new();
        for (k, agent) in self.agents.iter_mut().enumerate() {
            // Probe only the first checkpoint: one embedding space per report panel.
            let mut opts = cfg.replay.clone();
            if k > 0 {
                opts.probe_episodes = 0;
            }
            runs.push(match &self.splits {
                Splits::Nav { ctx, splits } => {
                    let (name, _, specs) = &splits[j];
                    bar.set_message(name.clone());
                    replay::replay_nav(ctx, agent.as_mut(), name, specs, &opts, bar)?
                }
                Splits::Particle { config, splits } => {
                    let (name, specs) = &splits[j];
                    bar.set_message(name.clone());
                    replay::replay_particle(config, agent.as_mut(), name, specs, &opts, bar)?
                }
            });
        }
        Ok(runs)
    }
}

/// The result files from every split's runs (`parts[split][agent]`).
pub(crate) fn assemble(
    cfg: &EvalConfig,
    p: &Prepared,
    parts: Vec<Vec<SplitRun>>,
    t0: Instant,
    out: &Path,
) -> Result<EvalResults> {
    let runs_per_agent = p.agents.len();
    let splits = &p.splits;
    let model = p.model.clone();
    // runs[agent][split]
    let runs: Vec<Vec<SplitRun>> = (0..runs_per_agent)
        .map(|k| parts.iter().map(|per_agent| per_agent[k].clone()).collect())
        .collect();
    let checkpoints: Vec<String> = match &cfg.agent {
        AgentSpec::Checkpoints(d) => d.iter().map(|p| p.display().to_string()).collect(),
        _ => Vec::new(),
    };
    let steps = runs.iter().flatten().map(|r| r.steps).sum();
    let samples: Vec<ProbeSample> = runs[0].iter().flat_map(|r| r.probe.clone()).collect();
    let particle = matches!(splits, Splits::Particle { .. });
    let probe = (!samples.is_empty()).then(|| {
        probe::build(
            &samples,
            cfg.replay.probe_step,
            checkpoints.first().map_or("", String::as_str),
            particle,
        )
    });
    let meta: Vec<SplitMeta> = match &splits {
        Splits::Nav { splits, .. } => splits
            .iter()
            .map(|(name, file, specs)| SplitMeta {
                name: name.clone(),
                source: file.display().to_string(),
                drift_m: common(specs.iter().map(|s| s.drift_m)),
                drift_r: common(specs.iter().map(|s| s.drift_r)),
                disabled: specs.iter().fold(0u16, |a, s| a | s.disabled),
                drift_extent: drift_extent(specs),
                drift_changes: specs.iter().any(|s| s.drift_change.is_some()),
            })
            .collect(),
        Splits::Particle { splits, .. } => splits
            .iter()
            .map(|(name, specs)| SplitMeta {
                name: name.clone(),
                source: format!(
                    "{:?} at fixed drift, seed {}",
                    specs[0].task, cfg.replay.seed
                ),
                drift_m: None,
                drift_r: common(specs.iter().map(|s| s.drift_deg)),
                disabled: 0,
                drift_extent: None,
                drift_changes: false,
            })
            .collect(),
    };
    let split_results = meta
        .into_iter()
        .enumerate()
        .map(|(j, m)| {
            let episodes = runs.iter().map(|r| r[j].records.clone()).collect();
            SplitResult {
                drift_m: m.drift_m,
                drift_r: m.drift_r,
                disabled: m.disabled,
                drift_extent: m.drift_extent,
                drift_changes: m.drift_changes,
                trajectories: runs[0][j].trajectories.clone(),
                ..SplitResult::from_episodes(m.name, m.source, episodes)
            }
        })
        .collect();
    let (camera, task) = match splits {
        Splits::Nav { ctx, .. } => (Some(ctx.camera), Some(ctx.task.clone())),
        Splits::Particle { .. } => (None, None),
    };
    let results = EvalResults {
        format_version: FORMAT_VERSION,
        model,
        env: if particle {
            EnvKind::Particle
        } else {
            EnvKind::Nav
        },
        checkpoints,
        seed: cfg.replay.seed,
        camera,
        task,
        soft_spl_note: SOFT_SPL_NOTE.into(),
        oracle_detector: cfg.oracle_detector,
        oracle_stop: cfg.oracle_stop,
        temperature: (!cfg.greedy && cfg.temperature != 1.0).then_some(cfg.temperature),
        std_note: match &cfg.agent {
            AgentSpec::Checkpoints(_) if cfg.greedy => format!(
                "Mean ± sample std (n - 1) over {runs_per_agent} checkpoint(s); greedy: each \
                 action the argmax of the logits"
            ),
            AgentSpec::Checkpoints(_) if cfg.temperature != 1.0 => format!(
                "Mean ± sample std (n - 1) over {runs_per_agent} checkpoint(s); actions sampled \
                 from softmax(logits / {}) with a generator per (seed, split, episode)",
                cfg.temperature
            ),
            AgentSpec::Checkpoints(_) => format!(
                "Mean ± sample std (n - 1) over {runs_per_agent} checkpoint(s); actions sampled \
                 from softmax(logits) with a generator per (seed, split, episode)"
            ),
            _ => "A scripted agent (one run; random draws seeded per (seed, split, episode))"
                .to_string(),
        } + &match cfg.oracle_detector {
            Some(m) => format!(
                "; ORACLE DETECTOR (a diagnostic): the detector's logits replaced by each frame's ground truth, near cell at {m} m"
            ),
            None => String::new(),
        } + if cfg.oracle_stop {
            "; ORACLE STOP (a diagnostic): End taken exactly when it would succeed, the policy's End masked"
        } else {
            ""
        },
        splits: split_results,
        probe,
        steps,
        seconds: t0.elapsed().as_secs_f64(),
    };
    results.write(out)?;
    // Beside, not inside, results.json: that file is identical across
    // reruns, this one names the host and the command.
    let provenance = match results.env {
        crate::results::EnvKind::Nav => dataset::provenance::Provenance::with_gpu(),
        crate::results::EnvKind::Particle => dataset::provenance::Provenance::here(None),
    };
    render::atomic::write_json_atomic(&out.join(crate::results::PROVENANCE_JSON), &provenance)?;
    Ok(results)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn spec(drift_m: f32, drift_r: f32) -> EpisodeSpec {
        serde_json::from_value(serde_json::json!({
            "id": 0, "scene": "a.glb", "task": "pointnav",
            "start": {"x": 0.0, "z": 0.0, "yaw": 0.0}, "goal": {"point": {"x": 1.0, "z": 0.0}},
            "drift_m": drift_m, "drift_r": drift_r, "noise_seed": 1, "geodesic": 1.0
        }))
        .unwrap()
    }

    #[test]
    fn drawn_drifts_have_an_extent_the_short_way_round() {
        // 317.5° clockwise is 42.5° the other way; 200° is 160°.
        let drawn = [spec(0.18, 317.5), spec(-0.12, 200.0), spec(0.1, 30.0)];
        assert_eq!(drift_extent(&drawn), Some([0.18, 160.0]));
        // A split that shares one drift keeps it (`drift_m`, `drift_r`) instead.
        assert_eq!(drift_extent(&[spec(0.2, 0.0), spec(0.2, 0.0)]), None);
    }
}
