//! `aap experiment`.

use anyhow::Result;
use clap::{Args, Subcommand};
use pipeline::experiment::{
    collect, list, run, run_selected, Budget, ExperimentConfig, ExperimentOptions, Phase, Selection,
};
use std::path::PathBuf;

#[derive(Subcommand)]
pub enum ExperimentCmd {
    /// The paper's comparison: every model x seed, trained and evaluated on every unseen drift.
    Paper(Box<PaperArgs>),
    /// Build experiment.json and the reports from whatever jobs have
    /// finished (after a job array, or any time to see progress).
    Collect {
        #[arg(long, default_value = "out/experiment")]
        out: PathBuf,
    },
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
    /// Print the jobs (index, phase, status, name, dependencies) and exit.
    #[arg(long)]
    pub list_jobs: bool,
    /// Only the jobs of this phase: pretrain, train or eval (a job array
    /// per phase, each waiting for the one before).
    #[arg(long)]
    pub phase: Option<Phase>,
    /// Run only the I-th of every N jobs (of `--phase`): a job array's task
    /// index, e.g. $SLURM_ARRAY_TASK_ID. No report: run `collect` after.
    #[arg(long, requires = "num_jobs")]
    pub job_index: Option<usize>,
    /// The job array's size (e.g. $SLURM_ARRAY_TASK_COUNT).
    #[arg(long, requires = "job_index")]
    pub num_jobs: Option<usize>,
}

#[derive(Clone, Copy, clap::ValueEnum)]
pub enum BudgetArg {
    Small,
    Full,
}

pub fn run_cmd(cmd: ExperimentCmd) -> Result<()> {
    let a = match cmd {
        ExperimentCmd::Paper(a) => *a,
        ExperimentCmd::Collect { out } => {
            let log = collect(&out)?;
            println!("{} jobs finished", log.jobs.len());
            for r in &log.reports {
                println!("report: {}", r.display());
            }
            return Ok(());
        }
    };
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
    let o = ExperimentOptions {
        assets: crate::assets_dir(),
        out: a.out,
        progress: true,
    };
    let sel = Selection {
        phase: a.phase,
        shard: a.job_index.zip(a.num_jobs),
    };
    if a.list_jobs {
        println!("index\tphase\tstatus\tjob\tneeds");
        for (i, (job, status)) in list(&cfg, &o, &sel)?.iter().enumerate() {
            println!(
                "{i}\t{}\t{}\t{}\t{}",
                job.phase.name(),
                status.name(),
                job.name,
                job.deps.join(",")
            );
        }
        return Ok(());
    }
    if sel.phase.is_some() || sel.shard.is_some() {
        let ran = run_selected(&cfg, &o, &sel)?;
        if ran.is_empty() {
            eprintln!("experiment: nothing to do here (every selected job has finished)");
        }
        eprintln!(
            "experiment: tables and reports: aap experiment collect --out {}",
            o.out.display()
        );
        return Ok(());
    }
    let log = run(&cfg, &o)?;
    for r in &log.reports {
        println!("report: {}", r.display());
    }
    Ok(())
}
