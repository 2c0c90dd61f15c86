//! `aap quickstart` (also what `aap` with no arguments runs).

use anyhow::Result;
use clap::{Args, ValueEnum};
use pipeline::quickstart::{quickstart, QuickstartConfig, QuickstartOptions};
use std::path::PathBuf;

#[derive(Clone, Copy, Debug, Default, ValueEnum)]
pub enum Budget {
    /// About 10 minutes on 2 CPU cores.
    #[default]
    Default,
    /// Seconds: the end-to-end test's size.
    Tiny,
}

#[derive(Args, Default)]
pub struct QuickstartArgs {
    #[arg(long, default_value = "out/quickstart")]
    pub out: PathBuf,
    /// Redo this stage and the ones after it (dataset, pretrain, train, eval, shipped, report).
    #[arg(long)]
    pub from: Option<String>,
    #[arg(long, value_enum, default_value_t)]
    pub budget: Budget,
}

pub fn run(a: QuickstartArgs) -> Result<()> {
    let out = if a.out.as_os_str().is_empty() {
        PathBuf::from("out/quickstart")
    } else {
        a.out
    };
    let cfg = match a.budget {
        Budget::Default => QuickstartConfig::default(),
        Budget::Tiny => QuickstartConfig::tiny(),
    };
    let s = quickstart(
        &cfg,
        &QuickstartOptions {
            assets: crate::assets_dir(),
            out,
            from: a.from,
            progress: true,
        },
    )?;
    for (stage, secs) in &s.done {
        println!("{stage:<9} {secs:>7.1} s");
    }
    if let Some(r) = &s.report {
        println!("report: {}", r.display());
    }
    Ok(())
}
