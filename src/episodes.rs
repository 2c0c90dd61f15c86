//! `aap episodes sample` and `aap play`.

use anyhow::Result;
use clap::{Args, Subcommand};
use render::sim::{write_specs, EpisodeSpec, Goal, TaskKind};
use render::tasks::sampler::{sample_episodes, sample_pointnav, DriftDist, SamplerConfig};
use render::tasks::{SceneAssets, TaskConfig};
use render::{Camera, Pose};
use std::path::PathBuf;
use std::sync::Arc;

#[derive(Subcommand)]
pub enum EpisodesCmd {
    /// Sample episode specs (JSON Lines) following Habitat's PointNav rules.
    Sample {
        /// A folder of .glb scenes, or one scene file.
        #[arg(long)]
        scenes: PathBuf,
        #[arg(long, default_value = "pointnav")]
        task: TaskKind,
        #[arg(long, default_value_t = 100)]
        count: usize,
        #[arg(long, default_value_t = 0)]
        seed: u64,
        #[arg(long)]
        out: PathBuf,
        /// Movement drift d_m in metres (fixed for every episode).
        #[arg(value_parser = crate::finite_f32, long, default_value_t = 0.0, allow_hyphen_values = true)]
        drift_m: f32,
        /// Rotation drift d_r in degrees (fixed for every episode).
        #[arg(value_parser = crate::finite_f32, long, default_value_t = 0.0, allow_hyphen_values = true)]
        drift_r: f32,
    },
}

pub fn run(cmd: EpisodesCmd) -> Result<()> {
    match cmd {
        EpisodesCmd::Sample {
            scenes,
            task,
            count,
            seed,
            out,
            drift_m,
            drift_r,
        } => {
            let cfg = TaskConfig::default();
            let assets = render::scene::scene_files(&scenes)?
                .into_iter()
                .map(|p| {
                    Ok((
                        p.display().to_string(),
                        Arc::new(SceneAssets::load(&p, &cfg)?),
                    ))
                })
                .collect::<Result<Vec<_>>>()?;
            let specs = sample_episodes(
                &assets,
                task,
                count,
                seed,
                &SamplerConfig::default(),
                &DriftDist::fixed(drift_m, drift_r),
            )?;
            write_specs(&out, &specs)?;
            println!("{} episodes -> {}", specs.len(), out.display());
            Ok(())
        }
    }
}

#[derive(Args)]
pub struct PlayArgs {
    pub scene: PathBuf,
    /// Comma-separated action indices (0-2 Move, 3-14 Rotate 0..330, 15 End).
    #[arg(long, value_delimiter = ',')]
    pub actions: Vec<usize>,
    #[arg(value_parser = crate::finite_f32, long, default_value_t = 0.0, allow_hyphen_values = true)]
    pub drift_m: f32,
    #[arg(value_parser = crate::finite_f32, long, default_value_t = 0.0, allow_hyphen_values = true)]
    pub drift_r: f32,
    /// Start pose; default: a sampled PointNav episode's start and goal.
    #[arg(value_parser = crate::finite_f32, long, allow_hyphen_values = true, requires = "z")]
    pub x: Option<f32>,
    #[arg(value_parser = crate::finite_f32, long, allow_hyphen_values = true, requires = "x")]
    pub z: Option<f32>,
    #[arg(value_parser = crate::finite_f32, long, allow_hyphen_values = true, default_value_t = 0.0)]
    pub yaw: f32,
    /// Seed of the sampled episode and of the actuator noise.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    #[arg(long, default_value_t = 128)]
    pub width: u32,
    #[arg(long, default_value_t = 128)]
    pub height: u32,
    #[arg(long)]
    pub out: PathBuf,
}

pub fn play(args: PlayArgs) -> Result<()> {
    let cfg = TaskConfig::default();
    let name = args.scene.display().to_string();
    let assets = SceneAssets::load(&args.scene, &cfg)?;
    let mut spec: EpisodeSpec = sample_pointnav(
        &assets,
        &name,
        1,
        args.seed,
        &SamplerConfig::default(),
        &DriftDist::NONE,
        0,
    )?
    .remove(0);
    if let (Some(x), Some(z)) = (args.x, args.z) {
        spec.start = Pose::new(x, z, args.yaw);
        spec.goal = Goal::Point { x, z };
        spec.geodesic = 0.0;
    }
    spec.drift_m = args.drift_m;
    spec.drift_r = args.drift_r;
    spec.noise_seed = args.seed;
    let camera = Camera::with_size(args.width, args.height);
    let summary = render::play::play(&spec, &args.actions, &camera, cfg, &args.out)?;
    for s in &summary.steps {
        println!(
            "{:>3} {:<12} x {:>6.3} z {:>6.3} yaw {:>6.1}  Δs [{:>6.3} {:>6.3} {:>6.1}]{}",
            s.step,
            s.action_name,
            s.pose.x,
            s.pose.z,
            s.pose.yaw,
            s.motion.delta[0],
            s.motion.delta[1],
            s.motion.delta[2],
            if s.motion.collided { "  collided" } else { "" }
        );
    }
    println!("{}", summary.map.display());
    Ok(())
}
