//! `aap bench render`: views per second of the batched renderer.
//!
//! Numbers are measured in the run that prints them, never stored: the
//! single-view rate is the baseline each batch size is compared against.

use crate::camera::{Camera, Pose};
use crate::gpu::{Gpu, Outputs, Renderer, View};
use crate::scene::Scene;
use anyhow::Result;
use rand::{Rng, SeedableRng};
use serde::Serialize;
use std::sync::Arc;
use std::time::{Duration, Instant};

#[derive(Debug, Serialize)]
pub struct RenderBenchRow {
    pub resolution: u32,
    pub views_per_submit: usize,
    pub views: usize,
    pub seconds: f64,
    pub views_per_second: f64,
    /// This row's rate over the single-view rate at the same resolution.
    pub speedup_vs_single: f64,
}

#[derive(Debug, Serialize)]
pub struct RenderBenchReport {
    pub adapter: String,
    pub scene: String,
    pub triangles: usize,
    pub outputs: &'static str,
    pub rows: Vec<RenderBenchRow>,
}

/// Poses spread over the scene's floor, deterministic for a seed.
pub fn sample_poses(scene: &Scene, n: usize, seed: u64) -> Vec<Pose> {
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    let b = scene.bounds;
    let margin = |lo: f32, hi: f32| {
        let m = ((hi - lo) * 0.15).min(0.5);
        (lo + m, (hi - m).max(lo + m + 1e-3))
    };
    let (x0, x1) = margin(b.min[0], b.max[0]);
    let (z0, z1) = margin(b.min[2], b.max[2]);
    (0..n)
        .map(|_| {
            Pose::new(
                rng.random_range(x0..x1),
                rng.random_range(z0..z1),
                rng.random_range(0.0..360.0),
            )
        })
        .collect()
}

/// Renders RGB+depth at 64², 128², 224² with 1 and 16 views per submit,
/// each for about `seconds_per_row`.
pub fn bench_render(
    scene: &Scene,
    seconds_per_row: f64,
    batches: &[usize],
) -> Result<RenderBenchReport> {
    let gpu = Arc::new(Gpu::new()?);
    let mut renderer = Renderer::new(gpu.clone());
    let uploaded = renderer.upload(scene)?;
    let poses = sample_poses(scene, 256, 7);
    let mut rows = Vec::new();
    for res in [64u32, 128, 224] {
        let camera = Camera::with_size(res, res);
        let mut single = None;
        for &batch in batches {
            let views: Vec<Vec<View>> = poses
                .chunks(batch)
                .filter(|c| c.len() == batch)
                .map(|c| {
                    c.iter()
                        .map(|&pose| View {
                            scene: &uploaded,
                            pose,
                        })
                        .collect()
                })
                .collect();
            // Warm-up: the first batch of a size allocates its atlas.
            renderer.render(&camera, &views[0], Outputs::RGB_DEPTH)?;
            let start = Instant::now();
            let mut n = 0;
            let budget = Duration::from_secs_f64(seconds_per_row);
            while start.elapsed() < budget {
                let frames = renderer.render(
                    &camera,
                    &views[n / batch % views.len()],
                    Outputs::RGB_DEPTH,
                )?;
                n += frames.len();
            }
            let seconds = start.elapsed().as_secs_f64();
            let rate = n as f64 / seconds;
            let base = *single.get_or_insert(rate);
            rows.push(RenderBenchRow {
                resolution: res,
                views_per_submit: batch,
                views: n,
                seconds,
                views_per_second: rate,
                speedup_vs_single: rate / base,
            });
        }
    }
    Ok(RenderBenchReport {
        adapter: gpu.describe(),
        scene: scene.path.display().to_string(),
        triangles: scene.triangle_count(),
        outputs: "rgb+depth",
        rows,
    })
}

#[derive(Debug, Serialize)]
pub struct SimBenchRow {
    /// "no rendering", or the rendered resolution.
    pub mode: String,
    pub envs: usize,
    pub steps: u64,
    pub seconds: f64,
    pub steps_per_second: f64,
}

#[derive(Debug, Serialize)]
pub struct SimBenchReport {
    pub adapter: String,
    pub scene: String,
    pub navigation: Vec<SimBenchRow>,
    pub particle: crate::envs::particle::ParticleBench,
}

/// `aap bench sim`: navigation steps/s without rendering, with RGB
/// rendering at 64² and 128² for 1 and 16 environments, and the particle
/// environment. Random actions (never `End`), episodes of up to 500 steps
/// reset from a cycle of sampled specs (their geodesic fields are cached
/// after the first pass, as in training).
pub fn bench_sim(scene_path: &std::path::Path, seconds: f64) -> Result<SimBenchReport> {
    use crate::envs::nav::VecNavEnv;
    use crate::tasks::{sampler, NavSim, SceneAssets, TaskConfig};
    let cfg = TaskConfig::default();
    let name = scene_path.display().to_string();
    let assets = Arc::new(SceneAssets::load(scene_path, &cfg)?);
    let specs = sampler::sample_pointnav(
        &assets,
        &name,
        32,
        1,
        &Default::default(),
        &sampler::DriftDist::fixed(0.1, 15.0),
        0,
    )?;
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(5);
    let mut rows = Vec::new();

    let cfg_arc = Arc::new(cfg.clone());
    let mut k = 0;
    let mut sim = NavSim::new(assets.clone(), specs[0].clone(), cfg_arc.clone())?;
    let budget = Duration::from_secs_f64(seconds);
    let start = Instant::now();
    let mut steps = 0u64;
    while start.elapsed() < budget {
        for _ in 0..1000 {
            let (_, t, u, _) = sim.step(rng.random_range(0..crate::sim::END));
            steps += 1;
            if t || u {
                k = (k + 1) % specs.len();
                sim = NavSim::new(assets.clone(), specs[k].clone(), cfg_arc.clone())?;
            }
        }
    }
    let secs = start.elapsed().as_secs_f64();
    rows.push(SimBenchRow {
        mode: "no rendering".into(),
        envs: 1,
        steps,
        seconds: secs,
        steps_per_second: steps as f64 / secs,
    });

    let gpu = Arc::new(Gpu::new()?);
    for res in [64u32, 128] {
        for envs in [1usize, 16] {
            let stream = specs.clone().into_iter().cycle();
            let mut env = VecNavEnv::new(
                gpu.clone(),
                envs,
                cfg.clone(),
                Camera::with_size(res, res),
                false,
                stream,
            )?;
            env.reset()?;
            let start = Instant::now();
            let mut steps = 0u64;
            while start.elapsed() < budget {
                let actions: Vec<usize> = (0..envs)
                    .map(|_| rng.random_range(0..crate::sim::END))
                    .collect();
                env.step(&actions)?;
                steps += envs as u64;
            }
            let secs = start.elapsed().as_secs_f64();
            rows.push(SimBenchRow {
                mode: format!("RGB {res}x{res}"),
                envs,
                steps,
                seconds: secs,
                steps_per_second: steps as f64 / secs,
            });
        }
    }
    Ok(SimBenchReport {
        adapter: gpu.describe(),
        scene: name,
        navigation: rows,
        particle: crate::envs::particle::bench_particle(seconds)?,
    })
}
