//! `aap experiment paper`: the reproduction. Trains every model with
//! several seeds, evaluates each model on every unseen drift (all seeds
//! together: mean ± std), and writes one report per environment family.
//! Every job records its command-equivalent, steps and wall time in
//! `experiment.json` as it finishes; a rerun skips finished jobs and
//! resumes an interrupted training run from its checkpoint, so the
//! experiment spans as many sessions as its budget needs.

use crate::evaluate::{evaluate, AgentSpec, EvalConfig, SplitSource};
use anyhow::{bail, Context, Result};
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};
use std::time::Instant;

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
    pub budget: Budget,
    pub families: Vec<String>,
    pub models: Vec<String>,
    pub seeds: Vec<u64>,
    pub particle_steps: u64,
    pub visual_steps: u64,
    pub particle_episodes: usize,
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
    dataset::manifest::write_json_atomic(&file, &now)
}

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

#[derive(Clone, Debug, Default, Serialize, Deserialize)]
pub struct ExperimentLog {
    pub jobs: Vec<JobRecord>,
    pub reports: Vec<PathBuf>,
}

pub struct ExperimentOptions {
    pub assets: PathBuf,
    pub out: PathBuf,
    pub progress: bool,
}

fn log_path(out: &Path) -> PathBuf {
    out.join("experiment.json")
}

fn now() -> u64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.as_secs())
}

pub fn run(cfg: &ExperimentConfig, o: &ExperimentOptions) -> Result<ExperimentLog> {
    for m in &cfg.models {
        if resolve(m).is_none() {
            let all: Vec<&str> = train::models::MODEL_NAMES
                .iter()
                .copied()
                .chain(VARIANTS.iter().map(|v| v.0))
                .collect();
            bail!("--models: {m:?} is not one of {}", all.join(", "));
        }
    }
    for f in &cfg.families {
        if !FAMILIES.contains(&f.as_str()) {
            bail!("--families: {f:?} is not one of {}", FAMILIES.join(", "));
        }
    }
    if cfg.families.iter().any(|f| f == "visual") {
        check_visual_recipe(cfg, &o.out)?;
    }
    std::fs::create_dir_all(&o.out).with_context(|| format!("creating {}", o.out.display()))?;
    dataset::manifest::write_json_atomic(&o.out.join("config.json"), cfg)?;
    let mut log: ExperimentLog = match std::fs::read(log_path(&o.out)) {
        Ok(b) => {
            serde_json::from_slice(&b).with_context(|| format!("{}", log_path(&o.out).display()))?
        }
        Err(_) => ExperimentLog::default(),
    };
    let record = |log: &mut ExperimentLog, r: JobRecord| -> Result<()> {
        eprintln!("experiment: {} done in {:.0} s", r.job, r.wall_seconds);
        log.jobs.push(r);
        dataset::manifest::write_json_atomic(&log_path(&o.out), log)
    };
    let done = |log: &ExperimentLog, job: &str| log.jobs.iter().any(|j| j.job == job);
    let cfgs = o.assets.join("configs");

    for family in &cfg.families {
        let fam = o.out.join(family);
        let (config_file, steps) = match family.as_str() {
            "particle" => (
                cfgs.join("train_particle_pointnav.toml"),
                cfg.particle_steps,
            ),
            "objectpush" => (
                cfgs.join("train_particle_objectpush.toml"),
                cfg.particle_steps,
            ),
            _ => (
                cfg.visual_config
                    .clone()
                    .unwrap_or_else(|| cfgs.join("train_pointnav.toml")),
                cfg.visual_steps,
            ),
        };
        // Visual AAP-family models start from the pretrained action-impact encoder.
        let pretrained = if family == "visual" && cfg.visual_pretrain {
            let job = "visual/pretrain".to_string();
            let dir = fam.join("pretrain");
            if !done(&log, &job) {
                let t0 = Instant::now();
                let qs = crate::quickstart::QuickstartConfig {
                    train_episodes: 128,
                    val_episodes: 32,
                    pretrain_steps: 300,
                    ..Default::default()
                };
                crate::quickstart::pretrain_for_experiment(&qs, &o.assets, &fam, o.progress)?;
                record(&mut log, JobRecord {
                    job,
                    command: format!(
                        "aap dataset generate --out {0}/data/train --episodes 128 && aap dataset generate --config assets/configs/dataset_val.toml --out {0}/data/val --episodes 32 && aap pretrain --data {0}/data/train --val {0}/data/val --out {0}/pretrain --steps 300",
                        fam.display()
                    ),
                    env_steps: None,
                    wall_seconds: t0.elapsed().as_secs_f64(),
                    finished_at_unix: now(),
                })?;
            }
            Some(dir.join("checkpoint"))
        } else {
            None
        };
        for model in &cfg.models {
            for &seed in &cfg.seeds {
                // RMA trains in two stages: the policy on the latent of the true
                // drift, then (from those weights) only the adapter, for half the steps.
                let stages: Vec<(String, String, u64, Option<PathBuf>, u8)> = if model == "rma" {
                    let s1 = fam.join("runs").join(format!("rma_stage1_s{seed}"));
                    vec![
                        (
                            format!("{family}/train/rma/s{seed}"),
                            format!("rma_stage1_s{seed}"),
                            steps,
                            None,
                            1,
                        ),
                        (
                            format!("{family}/train/rma-stage2/s{seed}"),
                            format!("rma_s{seed}"),
                            steps.div_ceil(2),
                            Some(s1.join("checkpoint")),
                            2,
                        ),
                    ]
                } else {
                    let base = resolve(model).map_or(model.as_str(), |r| r.0);
                    let init = pretrained
                        .as_ref()
                        .filter(|_| base == "aap" || base == "lac")
                        .cloned();
                    vec![(
                        format!("{family}/train/{model}/s{seed}"),
                        format!("{model}_s{seed}"),
                        steps,
                        init,
                        1,
                    )]
                };
                for (job, dir_name, steps, init, stage) in stages {
                    if done(&log, &job) {
                        continue;
                    }
                    let run_dir = fam.join("runs").join(&dir_name);
                    let sets: &[String] = if family == "visual" {
                        &cfg.visual_sets
                    } else {
                        &[]
                    };
                    let mut t = train::ppo::TrainConfig::load_with(&config_file, sets)?;
                    let (base, variant) = resolve(model).expect("checked above");
                    t.model = base.to_string();
                    if let Some((k, v)) = variant {
                        t.model_config
                            .get_or_insert_with(Default::default)
                            .insert(k.into(), toml::Value::String(v.into()));
                    }
                    t.seed = seed;
                    t.total_steps = steps;
                    if stage == 2 {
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
                    let t0 = Instant::now();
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
                    record(&mut log, JobRecord {
                        job,
                        command: format!(
                            "aap train --config {} --model {base} --seed {seed} --steps {steps} --out {}{}{}{}",
                            config_file.display(),
                            run_dir.display(),
                            init.map_or(String::new(), |i| format!(" --init {}", i.display())),
                            if stage == 2 { " (with [model_config] rma_stage = 2)" } else { "" },
                            variant.map_or(String::new(), |(k, v)| format!(" (with [model_config] {k} = \"{v}\")"))
                        ),
                        env_steps: Some(s.env_steps),
                        wall_seconds: t0.elapsed().as_secs_f64(),
                        finished_at_unix: now(),
                    })?;
                }
            }
        }
        // Evaluation: all seeds of a model together.
        let splits_dir = fam.join("splits");
        if family == "visual" && !splits_dir.join("splits.json").exists() {
            dataset::splits::write_splits(
                &o.assets.join("scenes"),
                &splits_dir,
                &dataset::splits::SplitsConfig {
                    test_episodes: cfg.visual_episodes,
                    ..Default::default()
                },
            )?;
        }
        let mut eval_dirs = Vec::new();
        let agents: Vec<(String, AgentSpec)> = cfg
            .models
            .iter()
            .map(|m| {
                let ckpts = cfg
                    .seeds
                    .iter()
                    .map(|s| {
                        fam.join("runs")
                            .join(format!("{m}_s{s}"))
                            .join("checkpoint")
                    })
                    .collect();
                (m.clone(), AgentSpec::Checkpoints(ckpts))
            })
            .chain([("oracle".to_string(), AgentSpec::Oracle)])
            .collect();
        for (name, agent) in agents {
            let job = format!("{family}/eval/{name}");
            let dir = fam.join("eval").join(&name);
            eval_dirs.push(dir.clone());
            if done(&log, &job) {
                continue;
            }
            let (splits, episodes) = match family.as_str() {
                "particle" | "objectpush" => (
                    SplitSource::Particle {
                        drifts: PARTICLE_DRIFTS.to_vec(),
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
            let t0 = Instant::now();
            evaluate(
                &EvalConfig {
                    agent,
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
            record(
                &mut log,
                JobRecord {
                    job,
                    command: format!("aap eval ... --episodes {episodes} --out {}", dir.display()),
                    env_steps: None,
                    wall_seconds: t0.elapsed().as_secs_f64(),
                    finished_at_unix: now(),
                },
            )?;
        }
        // The report covers every model evaluated in this folder, also by
        // earlier invocations: experiments are often run a few models at a time.
        let report_dirs: Vec<PathBuf> = train::models::MODEL_NAMES
            .iter()
            .chain(VARIANTS.iter().map(|v| &v.0))
            .chain(&["oracle"])
            .map(|m| fam.join("eval").join(m))
            .filter(|d| eval_dirs.contains(d) || d.join("results.json").exists())
            .collect();
        let report = crate::report::report(&report_dirs, &fam.join("report"))?;
        if !log.reports.contains(&report.html) {
            log.reports.push(report.html);
        }
        dataset::manifest::write_json_atomic(&log_path(&o.out), &log)?;
    }
    Ok(log)
}
