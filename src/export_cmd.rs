//! `aap export`: a trained checkpoint made shippable, with its model card.

use anyhow::{Context, Result};
use clap::Args;
use std::path::PathBuf;

#[derive(Args)]
pub struct ExportArgs {
    /// The checkpoint folder to ship (a run's `checkpoint/`).
    #[arg(long)]
    pub checkpoint: PathBuf,
    /// The shipped folder: model.json, model.safetensors, env.json,
    /// MODEL_CARD.md, card.json (nothing of the optimiser or the rollout).
    #[arg(long)]
    pub out: PathBuf,
    /// `aap eval` folders holding results of this checkpoint; their splits
    /// become the card's table. Repeatable.
    #[arg(long)]
    pub eval: Vec<PathBuf>,
    /// A markdown file saying how the weights were made (commands, data,
    /// wall time), copied into the card.
    #[arg(long)]
    pub recipe: Option<PathBuf>,
}

pub fn run(args: ExportArgs) -> Result<()> {
    let recipe = args
        .recipe
        .as_ref()
        .map(|p| std::fs::read_to_string(p).with_context(|| format!("--recipe {}", p.display())))
        .transpose()?;
    let card =
        eval::model_card::export(&args.checkpoint, &args.out, &args.eval, recipe.as_deref())?;
    println!("{}", serde_json::to_string_pretty(&card)?);
    Ok(())
}
