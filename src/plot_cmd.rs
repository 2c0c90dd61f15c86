//! `aap plot`.

use anyhow::Result;
use clap::Args;
use std::path::PathBuf;

#[derive(Args)]
pub struct PlotArgs {
    /// Training run folders (from `aap train`); one line per run.
    #[arg(required = true)]
    pub runs: Vec<PathBuf>,
    /// Where the PNG/SVG files go (default: the first run's `plots/`).
    #[arg(long)]
    pub out: Option<PathBuf>,
}

pub fn run(a: PlotArgs) -> Result<()> {
    let out = a.out.unwrap_or_else(|| a.runs[0].join("plots"));
    for p in eval::curves::plot_runs(&a.runs, &out)? {
        println!("{}", p.display());
    }
    Ok(())
}
