//! A look around a scene: the agent turns on the spot in every room and
//! the RGB, depth and mask views are written as PNGs plus one contact sheet
//! (`aap tour`): a quick look at a scene and at what the renderer gives.

use crate::camera::{Camera, Pose};
use crate::gpu::{Frame, Gpu, Outputs, Renderer, View};
use crate::scene::Scene;
use anyhow::{Context, Result};
use serde::Serialize;
use std::path::{Path, PathBuf};
use std::sync::Arc;

#[derive(Debug, Serialize)]
pub struct TourSummary {
    pub scene: PathBuf,
    pub adapter: String,
    pub camera: Camera,
    pub poses: Vec<Pose>,
    pub frames_dir: PathBuf,
    pub contact_sheet: PathBuf,
    pub seconds: f64,
}

/// Stand-points: room centres from a procedural house's extras, else the
/// centre of the scene's bounds.
pub fn standpoints(scene: &Scene) -> Vec<(f32, f32)> {
    let rooms = scene
        .extras
        .as_ref()
        .and_then(|e| e.get("rooms"))
        .and_then(|r| r.as_array())
        .map(|rooms| {
            rooms
                .iter()
                .filter_map(|r| {
                    let min = r.get("min")?.as_array()?;
                    let max = r.get("max")?.as_array()?;
                    let c = |k: usize| {
                        Some((min.get(k)?.as_f64()? + max.get(k)?.as_f64()?) as f32 * 0.5)
                    };
                    Some((c(0)?, c(1)?))
                })
                .collect::<Vec<_>>()
        })
        .unwrap_or_default();
    if rooms.is_empty() {
        let b = scene.bounds;
        vec![((b.min[0] + b.max[0]) * 0.5, (b.min[2] + b.max[2]) * 0.5)]
    } else {
        rooms
    }
}

/// Renders `turns` evenly spaced headings at every stand-point into `out`.
pub fn render_tour(
    scene: &Scene,
    camera: &Camera,
    turns: usize,
    out: &Path,
) -> Result<TourSummary> {
    let start = std::time::Instant::now();
    let frames_dir = out.join("frames");
    std::fs::create_dir_all(&frames_dir)
        .with_context(|| format!("creating {}", frames_dir.display()))?;
    let gpu = Arc::new(Gpu::new()?);
    let mut renderer = Renderer::new(gpu.clone());
    let uploaded = renderer.upload(scene)?;
    let poses: Vec<Pose> = standpoints(scene)
        .into_iter()
        .flat_map(|(x, z)| {
            (0..turns).map(move |k| Pose::new(x, z, k as f32 * 360.0 / turns as f32))
        })
        .collect();
    let bar = indicatif::ProgressBar::new(poses.len() as u64).with_style(
        indicatif::ProgressStyle::with_template("tour {bar:30} {pos}/{len} views {elapsed}")
            .unwrap(),
    );
    let mut frames: Vec<Frame> = Vec::new();
    for chunk in poses.chunks(16) {
        let views: Vec<View> = chunk
            .iter()
            .map(|&pose| View {
                scene: &uploaded,
                pose,
            })
            .collect();
        for f in renderer.render(camera, &views, Outputs::ALL)? {
            let i = frames.len();
            f.save_rgb(&frames_dir.join(format!("{i:03}_rgb.png")))?;
            f.save_depth(&frames_dir.join(format!("{i:03}_depth.png")))?;
            f.save_mask(&frames_dir.join(format!("{i:03}_mask.png")))?;
            frames.push(f);
            bar.inc(1);
        }
    }
    bar.finish_and_clear();
    let contact_sheet = out.join("tour.png");
    contact_sheet_png(&frames, turns, &contact_sheet)?;
    let summary = TourSummary {
        scene: scene.path.clone(),
        adapter: gpu.describe(),
        camera: *camera,
        poses,
        frames_dir,
        contact_sheet,
        seconds: start.elapsed().as_secs_f64(),
    };
    std::fs::write(out.join("tour.json"), serde_json::to_vec_pretty(&summary)?)?;
    Ok(summary)
}

/// RGB views in rows of `per_row`, with depth (near = bright) under each row.
fn contact_sheet_png(frames: &[Frame], per_row: usize, path: &Path) -> Result<()> {
    let (w, h) = (frames[0].width, frames[0].height);
    let rows = frames.len().div_ceil(per_row) as u32;
    let mut img = image::RgbImage::new(w * per_row as u32, h * 2 * rows);
    for (i, f) in frames.iter().enumerate() {
        let (cx, cy) = ((i % per_row) as u32 * w, (i / per_row) as u32 * h * 2);
        let rgb = f.rgb.as_ref().unwrap();
        let depth = f.depth.as_ref().unwrap();
        for y in 0..h {
            for x in 0..w {
                let p = ((y * w + x) * 3) as usize;
                img.put_pixel(cx + x, cy + y, image::Rgb([rgb[p], rgb[p + 1], rgb[p + 2]]));
                let d = depth[(y * w + x) as usize];
                let v = if d > 0.0 {
                    (255.0 * (1.0 - d / 8.0).clamp(0.0, 1.0)) as u8
                } else {
                    0
                };
                img.put_pixel(cx + x, cy + h + y, image::Rgb([v, v, v]));
            }
        }
    }
    img.save(path)
        .with_context(|| format!("writing {}", path.display()))
}
