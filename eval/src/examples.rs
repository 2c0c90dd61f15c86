//! Qualitative examples for the report: each model's path on the same
//! episode drawn on the scene's top-down navigation grid (the map `aap
//! play` draws), a strip of frames rendered along the path, and the
//! episode as an animated GIF.

use crate::results::Trajectory;
use anyhow::{Context, Result};
use render::camera::Camera;
use render::gpu::{Gpu, Outputs, Renderer, View};
use render::tasks::{SceneCache, TaskConfig};
use std::path::Path;
use std::sync::Arc;

/// Draws the trajectory's map into `path` (PNG) and returns its bytes.
pub fn map_png(
    scenes: &SceneCache,
    task: &TaskConfig,
    t: &Trajectory,
    path: &Path,
) -> Result<Vec<u8>> {
    let assets = scenes
        .get(&t.spec.scene, task)
        .with_context(|| format!("episode {}: loading its scene", t.spec.id))?;
    render::play::draw_map(&assets.grid, &t.poses, &t.spec, path)?;
    std::fs::read(path).with_context(|| format!("reading {}", path.display()))
}

/// One kept episode as the report shows it: its path, the scene cache and
/// task rules to load its scene with, and the camera it was seen through.
pub struct Episode<'a> {
    pub scenes: &'a SceneCache,
    pub task: &'a TaskConfig,
    pub camera: &'a Camera,
    pub t: &'a Trajectory,
}

/// Renders frames along an episode's path: a strip side by side, or the
/// episode as a GIF.
pub struct FrameStrips {
    renderer: Renderer,
    uploads: std::collections::HashMap<String, render::gpu::GpuScene>,
}

impl FrameStrips {
    pub fn new() -> Result<FrameStrips> {
        Ok(FrameStrips {
            renderer: Renderer::new(Arc::new(Gpu::new()?)),
            uploads: Default::default(),
        })
    }

    /// `count` frames rendered at poses evenly spaced along the path (first
    /// and last included), with the pose index of each.
    pub fn frames(
        &mut self,
        e: &Episode,
        count: usize,
    ) -> Result<(Vec<usize>, Vec<image::RgbImage>)> {
        let (t, camera) = (e.t, e.camera);
        let assets = e.scenes.get(&t.spec.scene, e.task)?;
        if !self.uploads.contains_key(&t.spec.scene) {
            let g = self.renderer.upload(&assets.scene)?;
            self.uploads.insert(t.spec.scene.clone(), g);
        }
        let scene = &self.uploads[&t.spec.scene];
        let n = t.poses.len();
        let count = count.clamp(1, n.max(1));
        let picks: Vec<usize> = (0..count)
            .map(|k| {
                if count == 1 {
                    0
                } else {
                    k * (n - 1) / (count - 1)
                }
            })
            .collect();
        let (w, h) = (camera.width, camera.height);
        let mut images = Vec::with_capacity(count);
        // A few views per call bounds the renderer's batch memory.
        for chunk in picks.chunks(16) {
            let views: Vec<View> = chunk
                .iter()
                .map(|&i| View {
                    scene,
                    pose: t.poses[i],
                })
                .collect();
            for f in self.renderer.render(camera, &views, Outputs::RGB)? {
                let rgb = f.rgb.context("the renderer returned no RGB")?;
                images.push(image::RgbImage::from_raw(w, h, rgb).context("frame size")?);
            }
        }
        Ok((picks, images))
    }

    /// `count` frames along the path side by side.
    pub fn strip(&mut self, e: &Episode, count: usize) -> Result<image::RgbImage> {
        let (_, frames) = self.frames(e, count)?;
        let (w, h) = (e.camera.width, e.camera.height);
        let gap = 2;
        let n = frames.len() as u32;
        let mut strip =
            image::RgbImage::from_pixel(n * (w + gap) - gap, h, image::Rgb([255, 255, 255]));
        for (k, img) in frames.iter().enumerate() {
            image::imageops::replace(&mut strip, img, (k as u32 * (w + gap)) as i64, 0);
        }
        Ok(strip)
    }

    /// The episode as an animated GIF, as `aap play` writes one: the view
    /// at `count` poses along the path beside the map of the path so far.
    pub fn gif(&mut self, e: &Episode, count: usize) -> Result<Vec<u8>> {
        let (at, frames) = self.frames(e, count)?;
        let (t, assets) = (e.t, e.scenes.get(&e.t.spec.scene, e.task)?);
        // Maps at a third of `aap play`'s size keep a report's GIFs small,
        // and the fastest quantiser their encoding time.
        render::play::gif_bytes(&assets.grid, &t.spec, &t.poses, &frames, &at, 3, 30)
    }
}

/// Standard base64 (RFC 4648, with padding) for `data:` URIs.
pub fn base64(bytes: &[u8]) -> String {
    const A: &[u8; 64] = b"ABCDEFGHIJKLMNOPQRSTUVWXYZabcdefghijklmnopqrstuvwxyz0123456789+/";
    let mut s = String::with_capacity(bytes.len().div_ceil(3) * 4);
    for c in bytes.chunks(3) {
        let n = (c[0] as u32) << 16
            | (*c.get(1).unwrap_or(&0) as u32) << 8
            | *c.get(2).unwrap_or(&0) as u32;
        for k in 0..4 {
            if k <= c.len() {
                s.push(A[(n >> (18 - 6 * k) & 63) as usize] as char);
            } else {
                s.push('=');
            }
        }
    }
    s
}

#[cfg(test)]
mod tests {
    use super::*;
    use render::tasks::sampler::{sample_pointnav, DriftDist};

    #[test]
    fn maps_and_frame_strips_show_the_scene() {
        let scene = concat!(
            env!("CARGO_MANIFEST_DIR"),
            "/../assets/scenes/test/house_3_000.glb"
        );
        let task = TaskConfig::default();
        let scenes = SceneCache::default();
        let assets = scenes.get(scene, &task).unwrap();
        let spec = sample_pointnav(
            &assets,
            scene,
            1,
            0,
            &Default::default(),
            &DriftDist::NONE,
            0,
        )
        .unwrap()
        .remove(0);
        let mut p = spec.start;
        let mut poses = vec![p];
        // Six frames: square batches of 6 once rendered black on GL.
        for _ in 0..5 {
            p.yaw += 60.0;
            poses.push(p);
        }
        let t = Trajectory {
            spec,
            poses,
            actions: vec![5; 5],
            success: false,
        };
        let dir = tempfile::tempdir().unwrap();
        let png = map_png(&scenes, &task, &t, &dir.path().join("m.png")).unwrap();
        assert_eq!(&png[1..4], b"PNG");
        let camera = Camera::with_size(64, 64);
        let strip = FrameStrips::new()
            .unwrap()
            .strip(
                &Episode {
                    scenes: &scenes,
                    task: &task,
                    camera: &camera,
                    t: &t,
                },
                6,
            )
            .unwrap();
        assert_eq!(strip.dimensions(), (6 * 64 + 5 * 2, 64));
        let lit = strip
            .pixels()
            .filter(|px| px.0.iter().any(|&c| c > 40))
            .count();
        assert!(
            lit > strip.len() / 3 / 4,
            "frames look black: {lit} lit pixels"
        );
    }
    #[test]
    fn base64_matches_rfc_4648_vectors() {
        for (i, o) in [
            ("", ""),
            ("f", "Zg=="),
            ("fo", "Zm8="),
            ("foo", "Zm9v"),
            ("foob", "Zm9vYg=="),
            ("fooba", "Zm9vYmE="),
            ("foobar", "Zm9vYmFy"),
        ] {
            assert_eq!(super::base64(i.as_bytes()), o);
        }
    }
}
