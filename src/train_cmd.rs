//! `aap train`.

use anyhow::Result;
use clap::Args;
use std::path::PathBuf;
use train::ppo::{train, TrainConfig, TrainOptions};

#[derive(Args)]
pub struct TrainArgs {
    #[command(flatten)]
    pub compute: crate::compute::ComputeArgs,
    /// A training config (see assets/configs/train_*.toml).
    #[arg(long)]
    pub config: PathBuf,
    #[arg(long)]
    pub out: PathBuf,
    /// Initial weights, e.g. a pretraining run's `checkpoint` folder.
    #[arg(long)]
    pub init: Option<PathBuf>,
    /// Also continue the Adam moments saved with `--init` (a checkpoint of the
    /// same model): the fine-tune then starts without the optimiser's restart,
    /// whose first steps move every parameter by about the learning rate.
    #[arg(long, requires = "init")]
    pub init_optimizer: bool,
    /// Environment steps (overrides the config's `total_steps`).
    #[arg(long)]
    pub steps: Option<u64>,
    /// Overrides the config's `seed`.
    #[arg(long)]
    pub seed: Option<u64>,
    /// Overrides the config's `model`.
    #[arg(long)]
    pub model: Option<String>,
    /// Overrides one config field, KEY=VALUE with a dotted key and a TOML
    /// value (`--set ppo.lr=3e-5 --set env.drift.drift_m=[-0.05,0.2]`).
    #[arg(long = "set", value_name = "KEY=VALUE")]
    pub sets: Vec<String>,
    /// Continue the run in `--out` from its last checkpoint.
    #[arg(long)]
    pub resume: bool,
}

pub fn run(a: TrainArgs) -> Result<()> {
    a.compute.apply()?;
    let mut cfg = TrainConfig::load_with(&a.config, &a.sets)?;
    if let Some(s) = a.steps {
        cfg.total_steps = s;
    }
    if let Some(s) = a.seed {
        cfg.seed = s;
    }
    if let Some(m) = a.model {
        cfg.model = m;
    }
    let summary = train(
        &cfg,
        &TrainOptions {
            out: a.out.clone(),
            init: a.init,
            init_optimizer: a.init_optimizer,
            resume: a.resume,
            progress: true,
        },
    )?;
    println!("{}", serde_json::to_string_pretty(&summary)?);
    println!("checkpoint: {}", summary.checkpoint.display());
    Ok(())
}
