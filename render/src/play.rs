//! `aap play`: run a fixed action sequence in a scene and write what the
//! agent saw plus a top-down map of where it went, so a person can check
//! what the simulator did; `episode.gif` shows both step by step.

use crate::camera::{Camera, Pose};
use crate::envs::nav::NavEnv;
use crate::envs::Env;
use crate::gpu::Gpu;
use crate::nav::NavGrid;
use crate::sim::{Action, EpisodeSpec, Motion};
use crate::tasks::{EpisodeMetrics, TaskConfig};
use anyhow::{bail, Context, Result};
use image::{Rgb, RgbImage};
use serde::Serialize;
use std::path::{Path, PathBuf};
use std::sync::Arc;

#[derive(Debug, Serialize)]
pub struct PlayStep {
    pub step: usize,
    pub action: usize,
    pub action_name: String,
    pub pose: Pose,
    pub motion: Motion,
    pub reward: f32,
    pub distance: f32,
}

#[derive(Debug, Serialize)]
pub struct PlaySummary {
    pub spec: EpisodeSpec,
    pub steps: Vec<PlayStep>,
    pub episode: Option<EpisodeMetrics>,
    pub map: PathBuf,
    pub frames: PathBuf,
    /// Each frame beside the map of the path so far, 10 frames a second.
    pub gif: PathBuf,
}

/// Plays `actions` from the spec's start (stopping early if the episode
/// ends) and writes `frames/NNN.png`, `map.png`, `episode.gif` and
/// `play.json` into `out`.
pub fn play(
    spec: &EpisodeSpec,
    actions: &[usize],
    camera: &Camera,
    cfg: TaskConfig,
    out: &Path,
) -> Result<PlaySummary> {
    let frames = out.join("frames");
    std::fs::create_dir_all(&frames).with_context(|| format!("creating {}", frames.display()))?;
    let mut env = NavEnv::new(Arc::new(Gpu::new()?), cfg, *camera, false)?;
    let mut seen = Vec::new();
    let mut save = |i: usize, rgb: &[u8]| -> Result<()> {
        let p = frames.join(format!("{i:03}.png"));
        let img =
            RgbImage::from_raw(camera.width, camera.height, rgb.to_vec()).context("frame size")?;
        img.save(&p)
            .with_context(|| format!("writing {}", p.display()))?;
        seen.push(img);
        Ok(())
    };
    let obs = env.reset(spec)?;
    save(0, &obs.rgb)?;
    let mut poses = vec![spec.start];
    let mut steps = Vec::new();
    let mut episode = None;
    for (i, &a) in actions.iter().enumerate() {
        if a >= crate::sim::NUM_ACTIONS {
            anyhow::bail!("action {a} at position {i} is out of range 0..16");
        }
        let s = env.step(a)?;
        save(i + 1, &s.obs.rgb)?;
        poses.push(s.info.pose);
        steps.push(PlayStep {
            step: i + 1,
            action: a,
            action_name: Action::name(a),
            pose: s.info.pose,
            motion: s.info.motion,
            reward: s.reward,
            distance: s.info.distance,
        });
        if s.done() {
            episode = s.info.episode;
            break;
        }
    }
    let grid = &env.sim().expect("reset").assets.grid;
    let map = out.join("map.png");
    draw_map(grid, &poses, spec, &map)?;
    let gif = out.join("episode.gif");
    write_gif(grid, spec, &poses, &seen, &gif)?;
    let summary = PlaySummary {
        spec: spec.clone(),
        steps,
        episode,
        map,
        frames,
        gif,
    };
    std::fs::write(out.join("play.json"), serde_json::to_vec_pretty(&summary)?)?;
    Ok(summary)
}

/// The grid from above with the path (blue), headings, start (green) and goal (red).
pub fn draw_map(grid: &NavGrid, poses: &[Pose], spec: &EpisodeSpec, path: &Path) -> Result<()> {
    map_image(grid, poses, spec)
        .save(path)
        .with_context(|| format!("writing {}", path.display()))
}

/// An animated GIF: frame t (scaled to the map's height) beside the map of
/// the path up to pose t, 10 frames a second, looping.
pub fn write_gif(
    grid: &NavGrid,
    spec: &EpisodeSpec,
    poses: &[Pose],
    frames: &[RgbImage],
    path: &Path,
) -> Result<()> {
    let at: Vec<usize> = (0..frames.len()).collect();
    let bytes = gif_bytes(grid, spec, poses, frames, &at, 1, 10)?;
    std::fs::write(path, bytes).with_context(|| format!("writing {}", path.display()))
}

/// The GIF of `write_gif` for frames seen at poses `at` (frame k at pose
/// `at[k]`), the map drawn `shrink` times smaller, colours quantised at
/// `speed` (1 best … 30 fastest; `image`'s NeuQuant); as bytes.
pub fn gif_bytes(
    grid: &NavGrid,
    spec: &EpisodeSpec,
    poses: &[Pose],
    frames: &[RgbImage],
    at: &[usize],
    shrink: u32,
    speed: i32,
) -> Result<Vec<u8>> {
    use image::codecs::gif::{GifEncoder, Repeat};
    use image::{Delay, Frame};
    if frames.len() != at.len() {
        bail!(
            "{} frames but {} poses to show them at",
            frames.len(),
            at.len()
        );
    }
    let mut bytes = Vec::new();
    {
        let mut enc = GifEncoder::new_with_speed(&mut bytes, speed.clamp(1, 30));
        enc.set_repeat(Repeat::Infinite)?;
        for (f, &t) in frames.iter().zip(at) {
            let mut map = map_image(grid, &poses[..(t + 1).min(poses.len())], spec);
            if shrink > 1 {
                let (w, h) = (map.width() / shrink, map.height() / shrink);
                map = image::imageops::resize(
                    &map,
                    w.max(1),
                    h.max(1),
                    image::imageops::FilterType::Triangle,
                );
            }
            // Whole-pixel scaling keeps the agent's low-resolution view crisp.
            let k = (map.height() / f.height().max(1)).max(1);
            let (fw, fh) = (f.width() * k, f.height() * k);
            let big = image::imageops::resize(f, fw, fh, image::imageops::FilterType::Nearest);
            let mut canvas = image::RgbaImage::from_pixel(
                fw + 8 + map.width(),
                fh.max(map.height()),
                image::Rgba([255, 255, 255, 255]),
            );
            image::imageops::overlay(
                &mut canvas,
                &image::DynamicImage::ImageRgb8(big).to_rgba8(),
                0,
                0,
            );
            let m = image::DynamicImage::ImageRgb8(map).to_rgba8();
            image::imageops::overlay(&mut canvas, &m, (fw + 8) as i64, 0);
            enc.encode_frame(Frame::from_parts(
                canvas,
                0,
                0,
                Delay::from_numer_denom_ms(100, 1),
            ))
            .context("encoding a GIF frame")?;
        }
    }
    Ok(bytes)
}

fn map_image(grid: &NavGrid, poses: &[Pose], spec: &EpisodeSpec) -> RgbImage {
    let ppc = 4;
    let mut img = grid.top_down(ppc);
    let px = |x: f32, z: f32| grid.to_pixel(x, z, ppc);
    for w in poses.windows(2) {
        let (a, b) = (px(w[0].x, w[0].z), px(w[1].x, w[1].z));
        line(&mut img, a, b, Rgb([40, 90, 230]));
    }
    for p in poses {
        let (x, y) = px(p.x, p.z);
        let f = p.forward();
        let tip = px(p.x + f.x * 0.15, p.z + f.z * 0.15);
        line(&mut img, (x, y), tip, Rgb([20, 20, 120]));
    }
    dot(&mut img, px(spec.start.x, spec.start.z), Rgb([30, 170, 60]));
    if let crate::sim::Goal::Point { x, z } = spec.goal {
        dot(&mut img, px(x, z), Rgb([220, 40, 40]));
    }
    img
}

fn put(img: &mut RgbImage, x: i64, y: i64, c: Rgb<u8>) {
    if x >= 0 && y >= 0 && (x as u32) < img.width() && (y as u32) < img.height() {
        img.put_pixel(x as u32, y as u32, c);
    }
}

/// The part of segment a→b inside `[0, w] × [0, h]` (Liang–Barsky), if
/// any: a pose read from a file may lie anywhere, even at 1e30, and a
/// segment is drawn one pixel per step (found by fuzzing the report).
fn clip(a: (f32, f32), b: (f32, f32), w: f32, h: f32) -> Option<((f32, f32), (f32, f32))> {
    if ![a.0, a.1, b.0, b.1].iter().all(|v| v.is_finite()) {
        return None;
    }
    let (dx, dy) = (b.0 - a.0, b.1 - a.1);
    let (mut t0, mut t1) = (0.0f32, 1.0f32);
    for (p, q) in [(-dx, a.0), (dx, w - a.0), (-dy, a.1), (dy, h - a.1)] {
        if p == 0.0 {
            if q < 0.0 {
                return None;
            }
        } else {
            let r = q / p;
            if p < 0.0 {
                t0 = t0.max(r);
            } else {
                t1 = t1.min(r);
            }
        }
    }
    (t0 <= t1).then_some((
        (a.0 + t0 * dx, a.1 + t0 * dy),
        (a.0 + t1 * dx, a.1 + t1 * dy),
    ))
}

fn line(img: &mut RgbImage, a: (f32, f32), b: (f32, f32), c: Rgb<u8>) {
    let Some((a, b)) = clip(a, b, img.width() as f32, img.height() as f32) else {
        return;
    };
    let n = ((b.0 - a.0).abs().max((b.1 - a.1).abs()).ceil() as usize).max(1);
    for k in 0..=n {
        let t = k as f32 / n as f32;
        put(
            img,
            (a.0 + (b.0 - a.0) * t) as i64,
            (a.1 + (b.1 - a.1) * t) as i64,
            c,
        );
    }
}

fn dot(img: &mut RgbImage, (x, y): (f32, f32), c: Rgb<u8>) {
    for dy in -3..=3i64 {
        for dx in -3..=3i64 {
            if dx * dx + dy * dy <= 9 {
                put(img, x as i64 + dx, y as i64 + dy, c);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn lines_are_clipped_to_the_image_so_far_poses_draw_in_bounded_time() {
        let mut img = RgbImage::new(10, 10);
        let t0 = std::time::Instant::now();
        // At ±1e30 the crossing is lost to f32 precision; only its time matters.
        line(&mut img, (-1e30, 2.0), (1e30, 2.0), Rgb([0, 255, 255]));
        line(&mut img, (-1000.0, 5.0), (1000.0, 5.0), Rgb([255, 0, 0]));
        line(&mut img, (f32::NAN, 0.0), (3.0, 3.0), Rgb([0, 255, 0]));
        line(&mut img, (20.0, 20.0), (30.0, 30.0), Rgb([0, 0, 255]));
        assert!(t0.elapsed().as_millis() < 100);
        // The visible part of the long line is drawn; nothing of the others.
        assert!((0..10).all(|x| img.get_pixel(x, 5).0 == [255, 0, 0]));
        let red = img.pixels().filter(|p| p.0 == [255, 0, 0]).count();
        let other = img
            .pixels()
            .filter(|p| p.0 != [0, 0, 0] && p.0 != [0, 255, 255])
            .count();
        assert_eq!((red, other), (10, 10));
        assert_eq!(
            clip((2.0, 2.0), (4.0, 6.0), 10.0, 10.0),
            Some(((2.0, 2.0), (4.0, 6.0)))
        );
    }
}
