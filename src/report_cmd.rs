//! `aap report`: one HTML page comparing evaluation folders (one per model).

use anyhow::Result;
use clap::Args;
use std::path::PathBuf;

#[derive(Args)]
pub struct ReportArgs {
    /// Folders written by `aap eval` (one per model).
    #[arg(required = true)]
    pub eval_dirs: Vec<PathBuf>,
    #[arg(long)]
    pub out: PathBuf,
}

pub fn run(args: ReportArgs) -> Result<()> {
    let summary = eval::report::report(&args.eval_dirs, &args.out)?;
    println!("{}", serde_json::to_string_pretty(&summary)?);
    Ok(())
}
