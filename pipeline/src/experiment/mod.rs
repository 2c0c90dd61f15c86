//! `aap experiment paper`: the reproduction. Trains every model with
//! several seeds, evaluates each model on every unseen drift (all seeds
//! together: mean ± std), and writes one report per environment family.
//!
//! The experiment is a list of jobs ([`plan`]) in three phases (pretrain,
//! train, eval). Each finished job writes its own record (command
//! equivalent, steps, wall time) under `jobs/`, atomically, while holding
//! that job's file lock; a rerun skips finished jobs and resumes an
//! interrupted training run from its checkpoint, so the experiment spans as
//! many sessions as its budget needs. Jobs can also be dealt out to the
//! tasks of a cluster's job array (`--job-index I --num-jobs N`), any number
//! of processes on one folder; [`collect`] then builds `experiment.json`
//! and the reports from whatever has finished.

mod jobs;
mod plan;

pub use jobs::{collect, JobRecord, JobStatus};
pub use plan::{plan, Job, JobKind, Phase};

use anyhow::{bail, Context, Result};
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};

/// The models of the paper's comparison that this build has.
pub const PAPER_MODELS: [&str; 7] = [
    "aap",
    "embclip",
    "rma",
    "model-based",
    "lac",
    "action-semantics",
    "meta-rl",
];

/// Variants an experiment can add beside the paper's models: (name, the
/// model it trains, a `[model_config]` key and value). `aap-learned` is the
/// AAP whose action memory starts from a learned vector per action, which
/// leaves visual PointNav's early `End` collapse (docs/RESULTS.md).
pub const VARIANTS: [(&str, &str, &str, &str); 1] =
    [("aap-learned", "aap", "initial_embeddings", "learned")];

/// The model an experiment model name trains, and its `[model_config]`
/// override if it is a variant.
fn resolve(name: &str) -> Option<(&str, Option<(&'static str, &'static str)>)> {
    if let Some((_, base, k, v)) = VARIANTS.iter().find(|v| v.0 == name) {
        return Some((base, Some((k, v))));
    }
    train::models::MODEL_NAMES
        .contains(&name)
        .then_some((name, None))
}

/// The environment families: particle PointNav, particle ObjectPush, and
/// visual PointNav on the shipped houses.
pub const FAMILIES: [&str; 3] = ["particle", "objectpush", "visual"];

/// The particle evaluation drifts: two seen (0, ±45, ±90 lie in training's
/// U(-90, 90)) and the paper's unseen ones.
pub const PARTICLE_DRIFTS: [f32; 11] = [
    0.0, 45.0, -45.0, 90.0, -90.0, 120.0, -120.0, 135.0, -135.0, 150.0, 180.0,
];

#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Budget {
    /// Hours on a 2-core CPU.
    Small,
    /// The prototype's budget (2M particle steps): a day or more on 2 cores.
    Full,
}

#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct ExperimentConfig {
    /// The budget `paper` sized the steps and episodes for (recorded in `config.json`).
    pub budget: Budget,
    /// Environment families to run, each one of `FAMILIES`.
    pub families: Vec<String>,
    /// Models to train and evaluate: `train::models::MODEL_NAMES` or `VARIANTS`.
    pub models: Vec<String>,
    /// Training seeds; each model is trained once per seed and evaluated over all of them.
    pub seeds: Vec<u64>,
    /// Environment steps per training run in the particle families (`paper`: 600k small, 2M full).
    pub particle_steps: u64,
    /// Environment steps per training run in the visual family (`paper`: 50k small, 1M full).
    pub visual_steps: u64,
    /// Evaluation episodes per particle drift (`paper`: 100 small, 200 full).
    pub particle_episodes: usize,
    /// Evaluation episodes per visual test split (`paper`: 20 small, 100 full).
    pub visual_episodes: usize,
    /// The visual family's training config; `None`: the shipped
    /// `train_pointnav.toml` (the paper's protocol), on the shipped houses.
    #[serde(default)]
    pub visual_config: Option<PathBuf>,
    /// Whether the visual AAP and LAC start from a pretrained action-impact
    /// encoder (as the paper's do); off, they start from scratch like `aap train`.
    #[serde(default = "yes")]
    pub visual_pretrain: bool,
    /// `KEY=VALUE` overrides of the visual family's training config
    /// (dotted keys, TOML values; checked like the file).
    #[serde(default)]
    pub visual_sets: Vec<String>,
}

fn yes() -> bool {
    true
}

impl ExperimentConfig {
    pub fn paper(budget: Budget) -> Self {
        let (particle_steps, visual_steps, pe, ve) = match budget {
            // 600k: where every AAP seed reaches 100% on the particle drifts
            // (docs/RESULTS.md; at 300k one seed was still learning).
            Budget::Small => (600_000, 50_000, 100, 20),
            Budget::Full => (2_000_000, 1_000_000, 200, 100),
        };
        ExperimentConfig {
            budget,
            families: FAMILIES.map(String::from).to_vec(),
            models: PAPER_MODELS.map(String::from).to_vec(),
            seeds: vec![0, 1, 2],
            particle_steps,
            visual_steps,
            particle_episodes: pe,
            visual_episodes: ve,
            visual_config: None,
            visual_pretrain: true,
            visual_sets: Vec::new(),
        }
    }
}

/// The visual training recipe an experiment folder was started with.
#[derive(Debug, PartialEq, Serialize, Deserialize)]
struct VisualRecipe {
    visual_config: Option<PathBuf>,
    visual_pretrain: bool,
    #[serde(default)]
    visual_sets: Vec<String>,
}

/// A `--visual-config` must train the visual (nav) family, and a folder's
/// visual runs are only continued with the recipe they started with
/// (`visual/recipe.json`): another one is refused rather than mixed into
/// one table.
fn check_visual_recipe(cfg: &ExperimentConfig, out: &Path) -> Result<()> {
    if let Some(path) = &cfg.visual_config {
        let t = train::ppo::TrainConfig::load_with(path, &cfg.visual_sets)?;
        if !matches!(t.env, train::ppo::EnvSection::Nav { .. }) {
            bail!(
                "{}: env.family must be \"nav\" for the visual family (--visual-config)",
                path.display()
            );
        }
    }
    let now = VisualRecipe {
        visual_config: cfg.visual_config.clone(),
        visual_pretrain: cfg.visual_pretrain,
        visual_sets: cfg.visual_sets.clone(),
    };
    let file = out.join("visual").join("recipe.json");
    if let Ok(bytes) = std::fs::read(&file) {
        let was: VisualRecipe =
            serde_json::from_slice(&bytes).with_context(|| format!("{}", file.display()))?;
        if was != now {
            bail!(
                "{}: this folder's visual runs use {was:?}, not {now:?}; use another --out for another recipe",
                file.display()
            );
        }
        return Ok(());
    }
    let dir = out.join("visual");
    std::fs::create_dir_all(&dir).with_context(|| format!("creating {}", dir.display()))?;
    render::atomic::write_json_atomic(&file, &now)
}

/// What `experiment.json` holds: every finished job's record, and the
/// reports built from them.
#[derive(Clone, Debug, Default, Serialize, Deserialize)]
pub struct ExperimentLog {
    pub jobs: Vec<JobRecord>,
    pub reports: Vec<PathBuf>,
}

pub struct ExperimentOptions {
    /// The shipped `assets/` folder (scenes and configs).
    pub assets: PathBuf,
    /// Experiment folder: one subfolder per family, `jobs/`, `config.json` and `experiment.json`.
    pub out: PathBuf,
    /// Show progress bars on the terminal.
    pub progress: bool,
}

/// Which jobs of the plan one process runs: those of `phase` (all phases
/// if `None`), and of those the `index`-th of every `num` (a job array's
/// task `index` of `num`).
#[derive(Clone, Copy, Debug, Default)]
pub struct Selection {
    pub phase: Option<Phase>,
    pub shard: Option<(usize, usize)>,
}

impl Selection {
    /// The jobs of `all` this selection runs, in plan order.
    pub fn pick<'a>(&self, all: &'a [Job]) -> Result<Vec<&'a Job>> {
        let in_phase: Vec<&Job> = all
            .iter()
            .filter(|j| self.phase.is_none_or(|p| j.phase == p))
            .collect();
        Ok(match self.shard {
            None => in_phase,
            Some((_, 0)) => bail!("--num-jobs must be at least 1"),
            Some((i, n)) if i >= n => {
                bail!("--job-index {i} is not below --num-jobs {n} (indices start at 0)")
            }
            Some((i, n)) => in_phase.into_iter().skip(i).step_by(n).collect(),
        })
    }
}

/// Checks the configuration and claims the folder: the visual recipe,
/// `config.json`, and the records of a folder written before records had
/// one file per job.
fn prepare(cfg: &ExperimentConfig, o: &ExperimentOptions) -> Result<Vec<Job>> {
    let jobs = plan(cfg, &o.out)?;
    if cfg.families.iter().any(|f| f == "visual") {
        check_visual_recipe(cfg, &o.out)?;
    }
    std::fs::create_dir_all(&o.out).with_context(|| format!("creating {}", o.out.display()))?;
    render::atomic::write_json_atomic(&o.out.join("config.json"), cfg)?;
    jobs::adopt_old_log(&o.out)?;
    Ok(jobs)
}

/// Every job in order (skipping finished ones), then [`collect`]: the
/// whole experiment in one process. Another process on the same folder
/// is safe: a job it is running is waited for, then skipped.
pub fn run(cfg: &ExperimentConfig, o: &ExperimentOptions) -> Result<ExperimentLog> {
    let all = prepare(cfg, o)?;
    for job in &all {
        jobs::run_once(cfg, o, job)?;
    }
    collect(&o.out)
}

/// The selected jobs only (a job array's task): no report; a job whose
/// dependency has not finished is an error naming it, after waiting for a
/// dependency another process is running. Returns the records of the
/// jobs this call ran.
pub fn run_selected(
    cfg: &ExperimentConfig,
    o: &ExperimentOptions,
    sel: &Selection,
) -> Result<Vec<JobRecord>> {
    let all = prepare(cfg, o)?;
    let mut ran = Vec::new();
    for job in sel.pick(&all)? {
        ran.extend(jobs::run_once(cfg, o, job)?);
    }
    Ok(ran)
}

/// The plan with each job's status, for `--list-jobs` (indices as
/// `--job-index` counts them within the selection's phase).
pub fn list(
    cfg: &ExperimentConfig,
    o: &ExperimentOptions,
    sel: &Selection,
) -> Result<Vec<(Job, JobStatus)>> {
    let all = plan(cfg, &o.out)?;
    let picked = Selection {
        phase: sel.phase,
        shard: None,
    }
    .pick(&all)?;
    Ok(picked
        .into_iter()
        .map(|j| (j.clone(), jobs::status(&o.out, &j.name)))
        .collect())
}
