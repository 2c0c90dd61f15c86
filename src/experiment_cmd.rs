//! `aap experiment`.

use anyhow::Result;
use clap::{Args, Subcommand};
use eval::experiment::{run, Budget, ExperimentConfig, ExperimentOptions};
use std::path::PathBuf;

#[derive(Subcommand)]
pub enum ExperimentCmd {
    /// The paper's comparison: every model x seed, trained and evaluated on every unseen drift.
    Paper(PaperArgs),
}

#[derive(Args)]
pub struct PaperArgs {
    #[arg(long, value_enum, default_value = "small")]
    pub budget: BudgetArg,
    #[arg(long, default_value = "out/experiment")]
    pub out: PathBuf,
    /// Environment families (particle, objectpush, visual).
    #[arg(long, value_delimiter = ',')]
    pub families: Option<Vec<String>>,
    /// Models (default: all the paper's that this build has); also the
    /// variant `aap-learned` (the AAP with a learned start of its action memory).
    #[arg(long, value_delimiter = ',')]
    pub models: Option<Vec<String>>,
    #[arg(long, value_delimiter = ',')]
    pub seeds: Option<Vec<u64>>,
    /// Environment steps per particle training run (overrides the budget's).
    #[arg(long)]
    pub particle_steps: Option<u64>,
    /// Environment steps per visual training run (overrides the budget's).
    #[arg(long)]
    pub visual_steps: Option<u64>,
    /// Evaluation episodes per split (overrides the budget's).
    #[arg(long)]
    pub episodes: Option<usize>,
    /// The visual family's training config instead of the shipped
    /// train_pointnav.toml (e.g. assets/configs/train_pointnav_imitation_disabled.toml).
    #[arg(long)]
    pub visual_config: Option<PathBuf>,
    /// Visual AAP and LAC start from scratch, not from a pretrained encoder.
    #[arg(long)]
    pub no_visual_pretrain: bool,
    /// Override a field of the visual family's training config, e.g.
    /// `--visual-set ppo.lr=1e-3` (dotted key, TOML value; repeatable;
    /// a folder's visual runs continue only with the same overrides).
    #[arg(long = "visual-set", value_name = "KEY=VALUE")]
    pub visual_set: Vec<String>,
}

#[derive(Clone, Copy, clap::ValueEnum)]
pub enum BudgetArg {
    Small,
    Full,
}

pub fn run_cmd(cmd: ExperimentCmd) -> Result<()> {
    let ExperimentCmd::Paper(a) = cmd;
    let mut cfg = ExperimentConfig::paper(match a.budget {
        BudgetArg::Small => Budget::Small,
        BudgetArg::Full => Budget::Full,
    });
    if let Some(f) = a.families {
        cfg.families = f;
    }
    if let Some(m) = a.models {
        cfg.models = m;
    }
    if let Some(s) = a.seeds {
        cfg.seeds = s;
    }
    if let Some(s) = a.particle_steps {
        cfg.particle_steps = s;
    }
    if let Some(s) = a.visual_steps {
        cfg.visual_steps = s;
    }
    cfg.visual_config = a.visual_config;
    cfg.visual_pretrain = !a.no_visual_pretrain;
    cfg.visual_sets = a.visual_set;
    if let Some(e) = a.episodes {
        cfg.particle_episodes = e;
        cfg.visual_episodes = e;
    }
    let log = run(
        &cfg,
        &ExperimentOptions {
            assets: crate::assets_dir(),
            out: a.out,
            progress: true,
        },
    )?;
    for r in &log.reports {
        println!("report: {}", r.display());
    }
    Ok(())
}
