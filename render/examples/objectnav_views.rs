//! From how many ObjectNav goal cells (in reach and in line of sight of an
//! instance) is the target really in the rendered 64² frame, one mask pixel,
//! at some heading of a 15° lattice? Per shipped house and category, on up
//! to 40 goal cells spread over each region. It answered whether oracle
//! failures came from targets that cannot be seen (no: ≥ 90% of cells have
//! a view) or from the oracle's search (yes; docs/RESULTS.md, issue 34).
//!
//!   cargo run --release -p render --example objectnav_views

use render::camera::{Camera, Pose};
use render::gpu::{Gpu, Outputs, Renderer, View};
use render::tasks::{SceneAssets, TaskConfig, OBJECTNAV_CATEGORIES};
use std::sync::Arc;

fn main() -> anyhow::Result<()> {
    let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../assets/scenes");
    let cfg = TaskConfig::default();
    let camera = Camera {
        width: 64,
        height: 64,
        hfov: 79.0,
        pitch: Camera::default_pitch(render::sim::TaskKind::ObjectNav),
        ..Camera::default()
    };
    let gpu = Arc::new(Gpu::new()?);
    let mut renderer = Renderer::new(gpu);
    let yaws: Vec<f32> = (0..24).map(|k| k as f32 * 15.0).collect();
    for split in ["train", "val", "test"] {
        let mut scenes: Vec<_> = std::fs::read_dir(root.join(split))?
            .map(|e| e.map(|e| e.path()))
            .collect::<Result<_, _>>()?;
        scenes.sort();
        for scene in scenes {
            let assets = SceneAssets::load(&scene, &cfg)?;
            let g = renderer.upload(&assets.scene)?;
            for c in OBJECTNAV_CATEGORIES {
                let cells = assets.goal_cells(c);
                if cells.is_empty() {
                    continue;
                }
                let ids: Vec<u32> = assets.instances_of(c).map(|i| i.id).collect();
                let sizes: Vec<String> = assets
                    .instances_of(c)
                    .map(|i| {
                        format!(
                            "{:.2}x{:.2}x{:.2}@y{:.2}",
                            i.aabb.max[0] - i.aabb.min[0],
                            i.aabb.max[1] - i.aabb.min[1],
                            i.aabb.max[2] - i.aabb.min[2],
                            i.aabb.min[1]
                        )
                    })
                    .collect();
                let mut seen_cells = 0;
                let mut best_px = 0;
                // 40 cells per region keep the run near a minute on a CPU rasteriser.
                let stride = cells.len().div_ceil(40);
                for &cell in cells.iter().step_by(stride) {
                    let (x, z) = assets.grid.cell_center(cell);
                    let views: Vec<View> = yaws
                        .iter()
                        .map(|&yaw| View {
                            scene: &g,
                            pose: Pose::new(x, z, yaw),
                        })
                        .collect();
                    let frames = renderer.render(
                        &camera,
                        &views,
                        Outputs {
                            rgb: false,
                            depth: false,
                            mask: true,
                        },
                    )?;
                    let px = frames
                        .iter()
                        .map(|f| {
                            f.mask
                                .as_ref()
                                .unwrap()
                                .iter()
                                .filter(|m| ids.contains(m))
                                .count()
                        })
                        .max()
                        .unwrap_or(0);
                    best_px = best_px.max(px);
                    if px > 0 {
                        seen_cells += 1;
                    }
                }
                println!(
                    "{split} {} {c}: {} goal cells, {} of the sampled with a view ({:.0}%), best {} px; {:?}",
                    scene.file_name().unwrap().to_string_lossy(),
                    cells.len(),
                    seen_cells,
                    100.0 * seen_cells as f32 / cells.len().div_ceil(stride) as f32,
                    best_px,
                    sizes
                );
            }
        }
    }
    Ok(())
}
