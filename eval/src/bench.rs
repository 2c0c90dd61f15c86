//! `aap bench eval`: evaluation speed in environment steps per second with
//! an untrained model (weights do not change the cost) against the same
//! replay driven by the oracle (environment and rendering only).

use crate::agents::{Agent, OracleAgent, PolicyAgent};
use crate::replay::{replay_nav, NavContext, ReplayOptions};
use anyhow::Result;
use indicatif::ProgressBar;
use render::camera::Camera;
use render::tasks::sampler::{sample_pointnav, DriftDist, SamplerConfig};
use render::tasks::{SceneAssets, TaskConfig};
use serde::Serialize;
use std::path::Path;
use std::time::Instant;
use train::checkpoint::{save, CheckpointMeta, FORMAT_VERSION};
use train::models::{InputKind, ModelConfig};

/// Writes a checkpoint of an untrained `model` (seeded weights) into `dir`.
pub fn write_untrained(dir: &Path, model: &str, cfg: &ModelConfig, seed: u64) -> Result<()> {
    let (varmap, vb) = train::nn::seeded_var_builder(seed, &candle_core::Device::Cpu);
    train::models::build(model, vb, cfg)?;
    save(
        dir,
        &varmap,
        &CheckpointMeta {
            format_version: FORMAT_VERSION,
            model: model.to_string(),
            config: cfg.clone(),
            step: 0,
        },
    )
}

#[derive(Debug, Serialize)]
pub struct EvalBenchRow {
    pub agent: String,
    pub episodes: usize,
    pub steps: u64,
    pub seconds: f64,
    pub steps_per_second: f64,
}

#[derive(Debug, Serialize)]
pub struct EvalBenchReport {
    pub adapter: String,
    pub scene: String,
    pub model: String,
    pub resolution: String,
    pub envs: usize,
    pub threads: usize,
    pub rows: Vec<EvalBenchRow>,
}

/// Replays `episodes` PointNav episodes (d_m = 0.1, d_r = 15°) on `scene`
/// with `envs` environments, for the oracle and an untrained `model` of the
/// default `ModelConfig` at `width × height`.
pub fn bench_eval(
    scene: &Path,
    model: &str,
    envs: usize,
    episodes: usize,
    width: u32,
    height: u32,
) -> Result<EvalBenchReport> {
    let task = TaskConfig::default();
    let name = scene.display().to_string();
    let assets = SceneAssets::load(scene, &task)?;
    let specs = sample_pointnav(
        &assets,
        &name,
        episodes,
        1,
        &SamplerConfig::default(),
        &DriftDist::fixed(0.1, 15.0),
        0,
    )?;
    let ctx = NavContext::new(task, Camera::with_size(width, height))?;
    let cfg = ModelConfig {
        input: InputKind::Visual {
            width: width as usize,
            height: height as usize,
        },
        ..ModelConfig::default()
    };
    let (varmap, vb) = train::nn::seeded_var_builder(0, &candle_core::Device::Cpu);
    let policy = train::models::build(model, vb, &cfg)?;
    drop(varmap);
    let opts = ReplayOptions {
        envs,
        trajectories: 0,
        probe_episodes: 0,
        ..ReplayOptions::default()
    };
    let mut agents: Vec<Box<dyn Agent>> = vec![
        Box::new(OracleAgent::default()),
        Box::new(PolicyAgent::new(model, policy, cfg, envs)?),
    ];
    // Warm-up: scene upload and geodesic fields.
    replay_nav(
        &ctx,
        agents[0].as_mut(),
        "warmup",
        &specs[..1],
        &opts,
        &ProgressBar::hidden(),
    )?;
    let mut rows = Vec::new();
    for agent in &mut agents {
        let t = Instant::now();
        let run = replay_nav(
            &ctx,
            agent.as_mut(),
            "bench",
            &specs,
            &opts,
            &ProgressBar::hidden(),
        )?;
        let seconds = t.elapsed().as_secs_f64();
        rows.push(EvalBenchRow {
            agent: agent.name().to_string(),
            episodes: run.records.len(),
            steps: run.steps,
            seconds,
            steps_per_second: run.steps as f64 / seconds,
        });
    }
    Ok(EvalBenchReport {
        adapter: ctx.gpu.describe(),
        scene: name,
        model: model.to_string(),
        resolution: format!("{width}x{height}"),
        envs,
        threads: std::thread::available_parallelism().map_or(1, |n| n.get()),
        rows,
    })
}
