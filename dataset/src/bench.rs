//! `aap bench dataset`: frames/s written by the generator, as a ratio to
//! pure batched rendering at the same resolution measured in the same run,
//! and peak memory as the dataset grows.

use crate::config::DatasetConfig;
use crate::generate::{generate, GenerateOptions};
use anyhow::Result;
use render::gpu::{Gpu, Outputs, Renderer, View};
use render::{load_scene, Camera};
use serde::Serialize;
use std::path::Path;
use std::sync::Arc;
use std::time::Instant;

#[derive(Debug, Serialize)]
pub struct DatasetBenchRow {
    pub resolution: u32,
    pub episodes: usize,
    pub frames: u64,
    pub seconds: f64,
    pub frames_per_second: f64,
    /// Views/s of the renderer alone, batches of `num_envs` views.
    pub render_only_views_per_second: f64,
    pub ratio_to_rendering: f64,
    /// Peak resident memory of the process after this row, MB.
    pub peak_rss_mb: f64,
    pub bytes_per_frame: f64,
}

#[derive(Debug, Serialize)]
pub struct DatasetBenchReport {
    pub adapter: String,
    pub num_envs: usize,
    pub rows: Vec<DatasetBenchRow>,
}

fn peak_rss_mb() -> f64 {
    std::fs::read_to_string("/proc/self/status")
        .ok()
        .and_then(|s| {
            s.lines()
                .find(|l| l.starts_with("VmHWM:"))
                .map(|l| l.to_string())
        })
        .and_then(|l| {
            l.split_whitespace()
                .nth(1)
                .and_then(|kb| kb.parse::<f64>().ok())
        })
        .map_or(0.0, |kb| kb / 1024.0)
}

/// For each resolution: render-only throughput, then a dataset of
/// `episodes` and one of `4 × episodes` (the memory check) into `scratch`.
pub fn bench_dataset(
    base: &DatasetConfig,
    resolutions: &[u32],
    episodes: usize,
    scratch: &Path,
) -> Result<DatasetBenchReport> {
    let gpu = Arc::new(Gpu::new()?);
    let mut rows = Vec::new();
    for &res in resolutions {
        let camera = Camera {
            width: res,
            height: res,
            ..base.camera
        };
        let scene_path = render::scene::scene_files(&base.scenes[0])?.remove(0);
        let scene = load_scene(&scene_path)?;
        let mut renderer = Renderer::new(gpu.clone());
        let up = renderer.upload(&scene)?;
        let poses = render::bench::sample_poses(&scene, base.num_envs * 8, 3);
        let views: Vec<View> = poses
            .iter()
            .map(|&pose| View { scene: &up, pose })
            .collect();
        let start = Instant::now();
        let mut n = 0;
        while start.elapsed().as_secs_f64() < 2.0 {
            for chunk in views.chunks(base.num_envs) {
                n += renderer.render(&camera, chunk, Outputs::RGB)?.len();
            }
        }
        let render_rate = n as f64 / start.elapsed().as_secs_f64();
        for eps in [episodes, 4 * episodes] {
            let cfg = DatasetConfig {
                episodes: eps,
                camera,
                ..base.clone()
            };
            let out = scratch.join(format!("bench_{res}_{eps}"));
            let _ = std::fs::remove_dir_all(&out);
            let start = Instant::now();
            let m = generate(&cfg, &out, &GenerateOptions::default())?;
            let seconds = start.elapsed().as_secs_f64();
            let fps = m.total_rows as f64 / seconds;
            rows.push(DatasetBenchRow {
                resolution: res,
                episodes: eps,
                frames: m.total_rows,
                seconds,
                frames_per_second: fps,
                render_only_views_per_second: render_rate,
                ratio_to_rendering: fps / render_rate,
                peak_rss_mb: peak_rss_mb(),
                bytes_per_frame: m.total_bytes as f64 / m.total_rows.max(1) as f64,
            });
            std::fs::remove_dir_all(&out)?;
        }
    }
    Ok(DatasetBenchReport {
        adapter: gpu.describe(),
        num_envs: base.num_envs,
        rows,
    })
}
