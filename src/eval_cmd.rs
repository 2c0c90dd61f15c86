//! `aap eval`: replay held-out splits with checkpoints (or a scripted agent).

use anyhow::Result;
use clap::{Args, ValueEnum};
use eval::{AgentSpec, EvalConfig, SplitSource};
use render::envs::particle::ParticleTask;
use std::path::PathBuf;

#[derive(Clone, Copy, ValueEnum)]
pub enum ScriptedAgent {
    /// The drift-aware scripted oracle.
    Oracle,
    /// Uniformly random actions.
    Random,
}

#[derive(Args)]
pub struct EvalArgs {
    /// A checkpoint folder (model.json + model.safetensors); repeat for
    /// several seeds of one model (mean ± std across them).
    #[arg(long, required_unless_present = "agent")]
    pub checkpoint: Vec<PathBuf>,
    /// Evaluate a scripted agent instead of checkpoints (reference rows).
    #[arg(long, conflicts_with = "checkpoint")]
    pub agent: Option<ScriptedAgent>,
    /// Folder of split files from `aap dataset splits`.
    #[arg(long, conflicts_with = "particle_drifts")]
    pub splits: Option<PathBuf>,
    /// Split names (file stems); default: every test_* split.
    #[arg(long, requires = "splits")]
    pub split: Vec<String>,
    /// Particle env: comma-separated rotation drifts in degrees (default for
    /// particle checkpoints: the paper's ±120, ±135, ±150, 180).
    #[arg(value_parser = crate::finite_f32, long, value_delimiter = ',', allow_hyphen_values = true)]
    pub particle_drifts: Vec<f32>,
    /// First N episodes of each split (default: all; particle: 100).
    #[arg(long)]
    pub episodes: Option<usize>,
    #[arg(long, default_value_t = 8)]
    pub envs: usize,
    /// Seeds the per-episode action sampling (and particle starts).
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Checkpoints act by the argmax of their logits instead of sampling
    /// (the paper samples; this shows what the policy ranks first).
    #[arg(long, conflicts_with = "agent")]
    pub greedy: bool,
    /// Paths kept per split for the report's maps.
    #[arg(long, default_value_t = 4)]
    pub trajectories: usize,
    /// Step at which action embeddings are probed.
    #[arg(long, default_value_t = 10)]
    pub probe_step: u32,
    /// Episodes per split whose embeddings are probed.
    #[arg(long, default_value_t = 16)]
    pub probe_episodes: usize,
    /// Scripted agents: camera size in navigation.
    #[arg(long, default_value_t = 64)]
    pub width: u32,
    #[arg(long, default_value_t = 64)]
    pub height: u32,
    /// Scripted agents: particle task.
    #[arg(long, default_value = "point-nav")]
    pub particle_task: ParticleTaskArg,
    #[arg(long)]
    pub out: PathBuf,
}

/// Spelled as in the configs (`point_nav`), or kebab-case.
#[derive(Clone, Copy, ValueEnum)]
pub enum ParticleTaskArg {
    #[value(alias = "point_nav")]
    PointNav,
    #[value(alias = "object_push")]
    ObjectPush,
}

pub fn run(args: EvalArgs) -> Result<()> {
    let agent = match args.agent {
        Some(ScriptedAgent::Oracle) => AgentSpec::Oracle,
        Some(ScriptedAgent::Random) => AgentSpec::Random,
        None => AgentSpec::Checkpoints(args.checkpoint),
    };
    let splits = match (args.splits, args.particle_drifts.is_empty()) {
        (Some(dir), _) => SplitSource::Nav {
            dir,
            names: args.split,
        },
        (None, false) => SplitSource::Particle {
            drifts: args.particle_drifts,
        },
        (None, true) => SplitSource::Default,
    };
    let cfg = EvalConfig {
        agent,
        splits,
        episodes: args.episodes,
        replay: eval::replay::ReplayOptions {
            envs: args.envs,
            seed: args.seed,
            trajectories: args.trajectories,
            probe_step: args.probe_step,
            probe_episodes: args.probe_episodes,
        },
        scripted_camera: render::Camera::with_size(args.width, args.height),
        scripted_particle_task: match args.particle_task {
            ParticleTaskArg::PointNav => ParticleTask::PointNav,
            ParticleTaskArg::ObjectPush => ParticleTask::ObjectPush,
        },
        greedy: args.greedy,
        progress: true,
    };
    let results = eval::evaluate(&cfg, &args.out)?;
    println!(
        "{}",
        serde_json::to_string_pretty(&results.summary(&args.out))?
    );
    Ok(())
}
