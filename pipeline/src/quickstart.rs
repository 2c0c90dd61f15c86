//! The whole loop in one command (`cargo run --release`): generate drifted
//! trajectories, pretrain the action-impact encoder on them, fine-tune with
//! PPO + the forward loss, evaluate on unseen-drift splits next to the
//! scripted oracle; evaluate the shipped checkpoints (`assets/checkpoints`,
//! trained for hours by the recipe in docs/RESULTS.md) and the oracle on a
//! few more splits, so the report shows what a trained policy does; and
//! write the HTML report. Each stage records that it
//! finished in `quickstart.json`; a rerun skips finished stages and resumes
//! an interrupted one, and `--from STAGE` redoes a stage and those after it.

use anyhow::{bail, Context, Result};
use render::tasks::oracle::Teacher;
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};
use std::time::Instant;
use train::envcfg::EnvConfig;
use train::run_dir::RunDir;

pub const STAGES: [&str; 6] = ["dataset", "pretrain", "train", "eval", "shipped", "report"];

/// Where the shipped checkpoints live inside `assets/`: one folder each,
/// made by `aap export` (its `card.json` marks it whole).
pub const SHIPPED: &str = "checkpoints";

/// Sizes of each stage. `default()` fits ~10 minutes on 2 CPU cores; `tiny()` is the
/// end-to-end test's.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct QuickstartConfig {
    /// Episodes in the generated training dataset (default 64).
    pub train_episodes: usize,
    /// Episodes in the generated validation dataset (default 32).
    pub val_episodes: usize,
    /// Forward-loss pretraining steps (default 60).
    pub pretrain_steps: usize,
    /// Steps per pretraining window (default 16).
    pub pretrain_window: usize,
    /// PPO's total environment steps (default 8192).
    pub ppo_steps: u64,
    /// Environments PPO steps side by side (default 16).
    pub ppo_envs: usize,
    /// Steps per environment in each PPO rollout (default 128).
    pub ppo_rollout: usize,
    /// Splits on which the freshly trained agent and the oracle are evaluated.
    pub eval_splits: Vec<String>,
    /// Episodes per split in that evaluation (default 8).
    pub eval_episodes: usize,
    /// Episode step limit in training and evaluation (the paper's 500 is
    /// far beyond what an agent trained for minutes needs to show).
    pub max_steps: u32,
    /// Splits on which the shipped checkpoints and the oracle are evaluated.
    pub shipped_splits: Vec<String>,
    /// Episodes per split in that evaluation (default 20).
    pub shipped_episodes: usize,
    /// Seeds every stage: datasets (XORed into their configs' seeds), splits, pretraining
    /// and PPO (default 0).
    pub seed: u64,
}

impl Default for QuickstartConfig {
    fn default() -> Self {
        QuickstartConfig {
            train_episodes: 64,
            val_episodes: 32,
            pretrain_steps: 60,
            pretrain_window: 16,
            ppo_steps: 8192,
            ppo_envs: 16,
            ppo_rollout: 128,
            eval_splits: ["test_dm_+0.2", "test_dr_+90", "test_disabled_right"]
                .map(String::from)
                .to_vec(),
            eval_episodes: 8,
            max_steps: 200,
            // d_m inside and outside the training range, d_r likewise, and
            // the right turns disabled.
            shipped_splits: [
                "test_dm_+0.05",
                "test_dm_+0.2",
                "test_dr_+15",
                "test_dr_+90",
                "test_dr_+180",
                "test_disabled_right",
            ]
            .map(String::from)
            .to_vec(),
            shipped_episodes: 20,
            seed: 0,
        }
    }
}

impl QuickstartConfig {
    pub fn tiny() -> Self {
        QuickstartConfig {
            train_episodes: 8,
            val_episodes: 4,
            pretrain_steps: 2,
            pretrain_window: 4,
            ppo_steps: 64,
            ppo_envs: 2,
            ppo_rollout: 16,
            eval_splits: vec!["test_dr_+90".into(), "test_disabled_right".into()],
            eval_episodes: 2,
            max_steps: 24,
            shipped_splits: vec!["test_dr_+90".into()],
            shipped_episodes: 1,
            seed: 0,
        }
    }
}

pub struct QuickstartOptions {
    /// The shipped `assets/` folder (scenes and configs).
    pub assets: PathBuf,
    /// Output folder: one subfolder per stage, and `quickstart.json`.
    pub out: PathBuf,
    /// Redo this stage and the ones after it.
    pub from: Option<String>,
    /// Show progress bars on the terminal.
    pub progress: bool,
}

#[derive(Clone, Debug, Default, Serialize, Deserialize)]
pub struct QuickstartSummary {
    pub config: Option<QuickstartConfig>,
    /// (stage, wall seconds) of the finished stages, in order.
    pub done: Vec<(String, f64)>,
    pub report: Option<PathBuf>,
}

fn summary_path(out: &Path) -> PathBuf {
    out.join("quickstart.json")
}

/// Folders each stage writes (removed when the stage is redone).
fn outputs(stage: &str, out: &Path) -> Vec<PathBuf> {
    match stage {
        "dataset" => vec![out.join("data")],
        "pretrain" => vec![out.join("pretrain")],
        "train" => vec![out.join("train")],
        "eval" => vec![out.join("splits"), out.join("eval")],
        "shipped" => vec![out.join("shipped")],
        _ => vec![out.join("report")],
    }
}

pub fn quickstart(cfg: &QuickstartConfig, opts: &QuickstartOptions) -> Result<QuickstartSummary> {
    let out = &opts.out;
    std::fs::create_dir_all(out).with_context(|| format!("creating {}", out.display()))?;
    let mut summary: QuickstartSummary = match std::fs::read(summary_path(out)) {
        Ok(b) => serde_json::from_slice(&b)
            .with_context(|| format!("{}", summary_path(out).display()))?,
        Err(_) => QuickstartSummary::default(),
    };
    if let Some(from) = &opts.from {
        let Some(k) = STAGES.iter().position(|s| s == from) else {
            bail!("--from {from:?}: the stages are {}", STAGES.join(", "));
        };
        for stage in &STAGES[k..] {
            for p in outputs(stage, out) {
                if p.exists() {
                    std::fs::remove_dir_all(&p)
                        .with_context(|| format!("removing {}", p.display()))?;
                }
            }
        }
        summary
            .done
            .retain(|(s, _)| !STAGES[k..].contains(&s.as_str()));
    }
    summary.config = Some(cfg.clone());
    for stage in STAGES {
        if summary.done.iter().any(|(s, _)| s == stage) {
            eprintln!("quickstart: {stage} already done (redo with --from {stage})");
            continue;
        }
        eprintln!("quickstart: {stage}");
        let t0 = Instant::now();
        match stage {
            "dataset" => dataset_stage(cfg, opts)?,
            "pretrain" => pretrain_stage(cfg, opts)?,
            "train" => train_stage(cfg, opts)?,
            "eval" => eval_stage(cfg, opts)?,
            "shipped" => shipped_stage(cfg, opts)?,
            _ => summary.report = Some(report_stage(opts)?),
        }
        summary
            .done
            .push((stage.to_string(), t0.elapsed().as_secs_f64()));
        render::atomic::write_json_atomic(&summary_path(out), &summary)?;
    }
    if summary.report.is_none() {
        summary.report = Some(out.join("report/report.html"));
    }
    Ok(summary)
}

fn dataset_stage(cfg: &QuickstartConfig, o: &QuickstartOptions) -> Result<()> {
    for (file, sub, episodes) in [
        ("dataset.toml", "train", cfg.train_episodes),
        ("dataset_val.toml", "val", cfg.val_episodes),
    ] {
        let mut d = dataset::config::DatasetConfig::load(&o.assets.join("configs").join(file))?;
        d.scenes = vec![o.assets.join("scenes").join(sub)];
        d.episodes = episodes;
        d.episodes_per_shard = d.episodes_per_shard.min(episodes);
        d.seed ^= cfg.seed;
        dataset::generate::generate(
            &d,
            &o.out.join("data").join(sub),
            &dataset::generate::GenerateOptions {
                progress: o.progress,
                ..Default::default()
            },
        )?;
    }
    Ok(())
}

/// The dataset and pretraining stages into `out` (the experiment's
/// visual AAP starts from them).
pub fn pretrain_for_experiment(
    cfg: &QuickstartConfig,
    assets: &Path,
    out: &Path,
    progress: bool,
) -> Result<()> {
    let o = QuickstartOptions {
        assets: assets.to_path_buf(),
        out: out.to_path_buf(),
        from: None,
        progress,
    };
    dataset_stage(cfg, &o)?;
    pretrain_stage(cfg, &o)
}

fn pretrain_stage(cfg: &QuickstartConfig, o: &QuickstartOptions) -> Result<()> {
    let data = o.out.join("data/train");
    let frames = dataset::reader::DatasetReader::open(&data)?.frames();
    let model = train::models::ModelConfig {
        input: train::models::InputKind::Visual {
            width: frames.width as usize,
            height: frames.height as usize,
        },
        ..train::models::ModelConfig::default()
    };
    train::pretrain::pretrain(
        &train::pretrain::PretrainConfig {
            data,
            val: o.out.join("data/val"),
            out: o.out.join("pretrain"),
            steps: cfg.pretrain_steps,
            batch: 8,
            window: cfg.pretrain_window,
            lr: 3e-4,
            grad_clip: 1.0,
            seed: cfg.seed,
            eval_every: cfg.pretrain_steps.max(1),
            val_batches: 2,
            model,
            encoder: None,
        },
        o.progress,
    )?;
    Ok(())
}

fn train_stage(cfg: &QuickstartConfig, o: &QuickstartOptions) -> Result<()> {
    let path = o.assets.join("configs/train_pointnav.toml");
    let mut t = train::ppo::TrainConfig::load(&path)?;
    if let train::ppo::EnvSection::Nav { scenes, rules, .. } = &mut t.env {
        *scenes = o.assets.join("scenes/train");
        rules.max_steps = cfg.max_steps;
    }
    t.total_steps = cfg.ppo_steps;
    t.seed = cfg.seed;
    t.ppo.num_envs = cfg.ppo_envs;
    t.ppo.rollout = cfg.ppo_rollout;
    t.checkpoint_every = 1;
    let run = o.out.join("train");
    let resume = train::ppo::state::find(&run).is_some();
    train::ppo::train(
        &t,
        &train::ppo::TrainOptions {
            out: run,
            init: (!resume).then(|| RunDir::new(o.out.join("pretrain")).checkpoint()),
            init_optimizer: false,
            resume,
            progress: o.progress,
        },
    )?;
    Ok(())
}

fn eval_stage(cfg: &QuickstartConfig, o: &QuickstartOptions) -> Result<()> {
    use eval::evaluate::{evaluate, AgentSpec, EvalConfig, SplitSource};
    let splits = o.out.join("splits");
    write_splits(cfg, o, &splits, cfg.eval_episodes)?;
    let source = SplitSource::Nav {
        dir: splits,
        names: cfg.eval_splits.clone(),
    };
    // `_demo`: in the report they stand beside the shipped checkpoints'.
    for (name, agent) in [
        (
            "aap_demo",
            AgentSpec::Checkpoints(vec![RunDir::new(o.out.join("train")).checkpoint()]),
        ),
        ("oracle_demo", AgentSpec::Teacher(Teacher::Oracle)),
    ] {
        evaluate(
            &EvalConfig {
                agent,
                splits: source.clone(),
                episodes: Some(cfg.eval_episodes),
                progress: o.progress,
                ..EvalConfig::default()
            },
            &o.out.join("eval").join(name),
        )?;
    }
    Ok(())
}

fn write_splits(cfg: &QuickstartConfig, o: &QuickstartOptions, dir: &Path, n: usize) -> Result<()> {
    dataset::splits::write_splits(
        &dataset::splits::SceneFolders::under(&o.assets.join("scenes")),
        dir,
        &dataset::splits::SplitsConfig {
            seed: cfg.seed,
            train_episodes: 1,
            val_episodes: 1,
            test_episodes: n,
            ..Default::default()
        },
    )?;
    Ok(())
}

/// The shipped checkpoints (`assets/checkpoints/<name>/`, each with its
/// `card.json`), by name.
pub fn shipped_checkpoints(assets: &Path) -> Result<Vec<(String, PathBuf)>> {
    let dir = assets.join(SHIPPED);
    let mut v = Vec::new();
    let Ok(entries) = std::fs::read_dir(&dir) else {
        return Ok(v);
    };
    for e in entries {
        let p = e
            .with_context(|| format!("listing {}", dir.display()))?
            .path();
        if p.join(eval::model_card::CARD_JSON).is_file() {
            let name = p
                .file_name()
                .unwrap_or_default()
                .to_string_lossy()
                .into_owned();
            v.push((name, p));
        }
    }
    v.sort();
    Ok(v)
}

/// Whether the checkpoint folder `dir` holds a PointNav policy.
fn is_pointnav(dir: &Path) -> Result<bool> {
    let (_, json) = train::checkpoint::paths(dir);
    let bytes = std::fs::read(&json).with_context(|| format!("reading {}", json.display()))?;
    let meta: train::checkpoint::CheckpointMeta = serde_json::from_slice(&bytes)
        .with_context(|| format!("{}: not a checkpoint's model.json", json.display()))?;
    Ok(matches!(
        meta.config.goal,
        train::models::GoalKind::PointNav
    ))
}

/// The shipped checkpoints and the oracle on `shipped_splits`; each agent's
/// folder is written whole, so a rerun redoes only the missing ones.
fn shipped_stage(cfg: &QuickstartConfig, o: &QuickstartOptions) -> Result<()> {
    use eval::evaluate::{evaluate, AgentSpec, EvalConfig, SplitSource};
    let root = o.out.join("shipped");
    let splits = root.join("splits");
    write_splits(cfg, o, &splits, cfg.shipped_episodes)?;
    let source = SplitSource::Nav {
        dir: splits,
        names: cfg.shipped_splits.clone(),
    };
    // The visual PointNav ones: the particle checkpoints have no houses to
    // walk in, the ObjectNav ones another task (their cards name their own
    // evaluation).
    let mut agents = Vec::new();
    for (n, p) in shipped_checkpoints(&o.assets)? {
        if matches!(EnvConfig::load(&p)?, Some(EnvConfig::Nav { .. })) && is_pointnav(&p)? {
            agents.push((n, AgentSpec::Checkpoints(vec![p])));
        }
    }
    agents.push(("oracle".into(), AgentSpec::Teacher(Teacher::Oracle)));
    for (name, agent) in agents {
        let dir = root.join("eval").join(&name);
        if dir.join(eval::results::RESULTS_JSON).is_file() {
            continue;
        }
        evaluate(
            &EvalConfig {
                agent,
                splits: source.clone(),
                episodes: Some(cfg.shipped_episodes),
                progress: o.progress,
                ..EvalConfig::default()
            },
            &dir,
        )?;
    }
    Ok(())
}

/// The shipped evaluations first (what trained policies do), then the
/// demo's own short run.
fn report_stage(o: &QuickstartOptions) -> Result<PathBuf> {
    let mut dirs = Vec::new();
    let shipped = o.out.join("shipped/eval");
    if let Ok(entries) = std::fs::read_dir(&shipped) {
        let mut v: Vec<PathBuf> = entries.filter_map(|e| Some(e.ok()?.path())).collect();
        v.sort();
        dirs.extend(v);
    }
    let e = o.out.join("eval");
    dirs.extend([e.join("aap_demo"), e.join("oracle_demo")]);
    let s = eval::report::report(&dirs, &o.out.join("report"))?;
    Ok(s.html)
}
