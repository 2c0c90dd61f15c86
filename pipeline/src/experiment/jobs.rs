//! Job records and locks: one record file per finished job
//! (`jobs/<job>.json`, written atomically), one lock file per job (an OS
//! file lock, so a killed process never leaves a job claimed), and
//! `collect`, which builds `experiment.json` and the reports from the
//! records alone. Any number of processes may share one folder.

use super::plan::{Job, JobKind};
use super::{resolve, ExperimentConfig, ExperimentLog, ExperimentOptions, VARIANTS};
use anyhow::{bail, Context, Result};
use eval::evaluate::{evaluate, AgentSpec, EvalConfig, SplitSource};
use render::tasks::oracle::Teacher;
use serde::{Deserialize, Serialize};
use std::fs::File;
use std::path::{Path, PathBuf};
use std::time::Instant;
use train::run_dir::RunDir;

/// One finished job.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct JobRecord {
    pub job: String,
    /// The equivalent command line.
    pub command: String,
    pub env_steps: Option<u64>,
    pub wall_seconds: f64,
    pub finished_at_unix: u64,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum JobStatus {
    Done,
    /// Another process holds the job's lock.
    Running,
    Pending,
}

impl JobStatus {
    pub fn name(self) -> &'static str {
        match self {
            JobStatus::Done => "done",
            JobStatus::Running => "running",
            JobStatus::Pending => "pending",
        }
    }
}

const JOBS_DIR: &str = "jobs";
const LOG_JSON: &str = "experiment.json";

/// Job names are built from checked family and model names and seeds
/// (`visual/train/aap/s0`), so they are safe relative paths.
fn record_path(out: &Path, job: &str) -> PathBuf {
    out.join(JOBS_DIR).join(format!("{job}.json"))
}

fn read_record(out: &Path, job: &str) -> Result<Option<JobRecord>> {
    let path = record_path(out, job);
    match std::fs::read(&path) {
        Ok(b) => serde_json::from_slice(&b)
            .map(Some)
            .with_context(|| format!("{}: not a job record", path.display())),
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(None),
        Err(e) => Err(e).with_context(|| format!("reading {}", path.display())),
    }
}

fn lock_path(out: &Path, name: &str) -> PathBuf {
    out.join(JOBS_DIR).join(format!("{name}.lock"))
}

/// The lock file of `name` (a job, or `collect`); locked by the caller.
fn lock_file(out: &Path, name: &str) -> Result<File> {
    let path = lock_path(out, name);
    if let Some(dir) = path.parent() {
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    }
    std::fs::OpenOptions::new()
        .create(true)
        .truncate(false)
        .write(true)
        .open(&path)
        .with_context(|| format!("opening {}", path.display()))
}

/// Blocks until no other process holds `file`'s lock, then holds it.
fn lock(file: &File, what: &str) -> Result<()> {
    file.lock()
        .with_context(|| format!("locking {what} (file locks unsupported here?)"))
}

/// Reads only: a job no process has started has no lock file yet.
pub fn status(out: &Path, job: &str) -> JobStatus {
    if record_path(out, job).exists() {
        return JobStatus::Done;
    }
    match std::fs::File::open(lock_path(out, job)).map(|f| f.try_lock()) {
        Ok(Err(std::fs::TryLockError::WouldBlock)) => JobStatus::Running,
        _ => JobStatus::Pending,
    }
}

/// Runs `job` unless it has a record, holding its lock meanwhile (another
/// process running it is waited for). Each dependency must have finished;
/// one that another process is running is waited for. Returns the record
/// if this call ran the job.
pub(super) fn run_once(
    cfg: &ExperimentConfig,
    o: &ExperimentOptions,
    job: &Job,
) -> Result<Option<JobRecord>> {
    let guard = lock_file(&o.out, &job.name)?;
    lock(&guard, &job.name)?;
    if read_record(&o.out, &job.name)?.is_some() {
        return Ok(None);
    }
    for dep in &job.deps {
        if read_record(&o.out, dep)?.is_none() {
            let l = lock_file(&o.out, dep)?;
            lock(&l, dep)?;
            drop(l);
            if read_record(&o.out, dep)?.is_none() {
                bail!(
                    "job {} needs {dep}, which has not finished ({} is missing): run the jobs \
                     of its phase first",
                    job.name,
                    record_path(&o.out, dep).display()
                );
            }
        }
    }
    let t0 = Instant::now();
    let (command, env_steps) = execute(cfg, o, job)?;
    let r = JobRecord {
        job: job.name.clone(),
        command,
        env_steps,
        wall_seconds: t0.elapsed().as_secs_f64(),
        finished_at_unix: std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map_or(0, |d| d.as_secs()),
    };
    render::atomic::write_json_atomic(&record_path(&o.out, &job.name), &r)?;
    eprintln!("experiment: {} done in {:.0} s", r.job, r.wall_seconds);
    Ok(Some(r))
}

/// Does the work of one job; returns its command equivalent and env steps.
fn execute(
    cfg: &ExperimentConfig,
    o: &ExperimentOptions,
    job: &Job,
) -> Result<(String, Option<u64>)> {
    match &job.kind {
        JobKind::Pretrain { family } => {
            let fam = o.out.join(family);
            let qs = crate::quickstart::QuickstartConfig {
                train_episodes: 128,
                val_episodes: 32,
                pretrain_steps: 300,
                ..Default::default()
            };
            crate::quickstart::pretrain_for_experiment(&qs, &o.assets, &fam, o.progress)?;
            Ok((
                format!(
                    "aap dataset generate --out {0}/data/train --episodes 128 && aap dataset generate --config assets/configs/dataset_val.toml --out {0}/data/val --episodes 32 && aap pretrain --data {0}/data/train --val {0}/data/val --out {0}/pretrain --steps 300",
                    fam.display()
                ),
                None,
            ))
        }
        JobKind::Train {
            family,
            model,
            seed,
            run,
            steps,
            init,
            stage,
        } => {
            let cfgs = o.assets.join("configs");
            let config_file = match family.as_str() {
                "particle" => cfgs.join("train_particle_pointnav.toml"),
                "objectpush" => cfgs.join("train_particle_objectpush.toml"),
                _ => cfg
                    .visual_config
                    .clone()
                    .unwrap_or_else(|| cfgs.join("train_pointnav.toml")),
            };
            let run_dir = o.out.join(family).join("runs").join(run);
            let sets: &[String] = if family == "visual" {
                &cfg.visual_sets
            } else {
                &[]
            };
            let mut t = train::ppo::TrainConfig::load_with(&config_file, sets)?;
            let (base, variant) = resolve(model).expect("plan checked the model");
            t.model = base.to_string();
            if let Some((k, v)) = variant {
                t.model_config
                    .get_or_insert_with(Default::default)
                    .insert(k.into(), toml::Value::String(v.into()));
            }
            t.seed = *seed;
            t.total_steps = *steps;
            if *stage == 2 {
                t.model_config
                    .get_or_insert_with(Default::default)
                    .insert("rma_stage".into(), toml::Value::Integer(2));
            }
            // A shipped config's relative scene folder, found from anywhere;
            // a user's config trains where it says.
            if let (train::ppo::EnvSection::Nav { scenes, .. }, None) =
                (&mut t.env, &cfg.visual_config)
            {
                *scenes = o.assets.join("scenes/train");
            }
            let resume = train::ppo::state::find(&run_dir).is_some();
            let s = train::ppo::train(
                &t,
                &train::ppo::TrainOptions {
                    out: run_dir.clone(),
                    init: init.clone().filter(|_| !resume),
                    init_optimizer: false,
                    resume,
                    progress: o.progress,
                },
            )?;
            Ok((
                format!(
                    "aap train --config {} --model {base} --seed {seed} --steps {steps} --out {}{}{}{}",
                    config_file.display(),
                    run_dir.display(),
                    init.as_ref().map_or(String::new(), |i| format!(" --init {}", i.display())),
                    if *stage == 2 { " (with [model_config] rma_stage = 2)" } else { "" },
                    variant.map_or(String::new(), |(k, v)| format!(" (with [model_config] {k} = \"{v}\")"))
                ),
                Some(s.env_steps),
            ))
        }
        JobKind::Eval { family, agent } => {
            let fam = o.out.join(family);
            let splits_dir = fam.join("splits");
            if family == "visual" {
                // Several eval jobs may start at once; one writes the splits.
                let l = lock_file(&o.out, &format!("{family}/splits"))?;
                lock(&l, "the visual splits")?;
                if !splits_dir.join("splits.json").exists() {
                    dataset::splits::write_splits(
                        &dataset::splits::SceneFolders::under(&o.assets.join("scenes")),
                        &splits_dir,
                        &dataset::splits::SplitsConfig {
                            test_episodes: cfg.visual_episodes,
                            ..Default::default()
                        },
                    )?;
                }
            }
            let spec = if agent == "oracle" {
                AgentSpec::Teacher(Teacher::Oracle)
            } else {
                AgentSpec::Checkpoints(
                    cfg.seeds
                        .iter()
                        .map(|s| {
                            RunDir::new(fam.join("runs").join(format!("{agent}_s{s}"))).checkpoint()
                        })
                        .collect(),
                )
            };
            let (splits, episodes) = match family.as_str() {
                "particle" | "objectpush" => (
                    SplitSource::Particle {
                        drifts: super::PARTICLE_DRIFTS.to_vec(),
                    },
                    cfg.particle_episodes,
                ),
                _ => (
                    SplitSource::Nav {
                        dir: splits_dir.clone(),
                        names: Vec::new(),
                    },
                    cfg.visual_episodes,
                ),
            };
            let dir = fam.join("eval").join(agent);
            evaluate(
                &EvalConfig {
                    agent: spec,
                    splits,
                    episodes: Some(episodes),
                    progress: o.progress,
                    // What the scripted oracle plays; checkpoints name their own task.
                    scripted_particle_task: if family == "objectpush" {
                        render::envs::particle::ParticleTask::ObjectPush
                    } else {
                        render::envs::particle::ParticleTask::PointNav
                    },
                    ..EvalConfig::default()
                },
                &dir,
            )?;
            Ok((
                format!("aap eval ... --episodes {episodes} --out {}", dir.display()),
                None,
            ))
        }
    }
}

/// A folder written before records had one file per job kept them all in
/// `experiment.json`: give each its file, so nothing finished is redone.
pub(super) fn adopt_old_log(out: &Path) -> Result<()> {
    let path = out.join(LOG_JSON);
    let Ok(bytes) = std::fs::read(&path) else {
        return Ok(());
    };
    let log: ExperimentLog =
        serde_json::from_slice(&bytes).with_context(|| format!("{}", path.display()))?;
    for r in &log.jobs {
        // A record's name becomes a path: only names this build plans.
        if r.job
            .split('/')
            .any(|p| p.is_empty() || p == ".." || p == ".")
            || r.job.contains('\\')
        {
            bail!(
                "{}: job name {:?} is not a job of this build",
                path.display(),
                r.job
            );
        }
        let file = record_path(out, &r.job);
        if !file.exists() {
            if let Some(dir) = file.parent() {
                std::fs::create_dir_all(dir)
                    .with_context(|| format!("creating {}", dir.display()))?;
            }
            render::atomic::write_json_atomic(&file, r)?;
        }
    }
    Ok(())
}

/// Every record under `jobs/`.
fn all_records(out: &Path) -> Result<Vec<JobRecord>> {
    let mut records = Vec::new();
    let mut stack = vec![out.join(JOBS_DIR)];
    while let Some(dir) = stack.pop() {
        let Ok(entries) = std::fs::read_dir(&dir) else {
            continue;
        };
        for e in entries {
            let path = e
                .with_context(|| format!("listing {}", dir.display()))?
                .path();
            if path.is_dir() {
                stack.push(path);
            } else if path.extension().is_some_and(|x| x == "json") {
                let b =
                    std::fs::read(&path).with_context(|| format!("reading {}", path.display()))?;
                let r: JobRecord = serde_json::from_slice(&b)
                    .with_context(|| format!("{}: not a job record", path.display()))?;
                if record_path(out, &r.job) != path {
                    bail!(
                        "{}: names job {:?}, not the job of its path",
                        path.display(),
                        r.job
                    );
                }
                records.push(r);
            }
        }
    }
    Ok(records)
}

/// Builds `experiment.json` and each family's report from the jobs that
/// have finished, whichever processes ran them. Records are listed in the
/// order they finished (ties in plan order); a family's report covers
/// every model with a finished evaluation in the folder.
pub fn collect(out: &Path) -> Result<ExperimentLog> {
    let cfg_path = out.join("config.json");
    let bytes = std::fs::read(&cfg_path).with_context(|| {
        format!(
            "reading {}: not an experiment folder (run `aap experiment paper --out {}` first)",
            cfg_path.display(),
            out.display()
        )
    })?;
    let cfg: ExperimentConfig =
        serde_json::from_slice(&bytes).with_context(|| format!("{}", cfg_path.display()))?;
    let guard = lock_file(out, "collect")?;
    lock(&guard, "collect")?;
    adopt_old_log(out)?;
    let order = super::plan(&cfg, out)?;
    let position = |job: &str| {
        order
            .iter()
            .position(|j| j.name == job)
            .unwrap_or(usize::MAX)
    };
    let mut jobs = all_records(out)?;
    jobs.sort_by(|a, b| {
        (a.finished_at_unix, position(&a.job), &a.job).cmp(&(
            b.finished_at_unix,
            position(&b.job),
            &b.job,
        ))
    });
    let mut reports = Vec::new();
    for family in super::FAMILIES {
        let fam = out.join(family);
        let evaluated: Vec<PathBuf> = train::models::MODEL_NAMES
            .iter()
            .chain(VARIANTS.iter().map(|v| &v.0))
            .chain(&["oracle"])
            .filter(|m| jobs.iter().any(|r| r.job == format!("{family}/eval/{m}")))
            .map(|m| fam.join("eval").join(m))
            .filter(|d| d.join(eval::results::RESULTS_JSON).exists())
            .collect();
        if !evaluated.is_empty() {
            reports.push(eval::report::report(&evaluated, &fam.join("report"))?.html);
        }
    }
    let log = ExperimentLog { jobs, reports };
    render::atomic::write_json_atomic(&out.join(LOG_JSON), &log)?;
    Ok(log)
}
