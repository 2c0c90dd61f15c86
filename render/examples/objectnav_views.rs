//! From how many ObjectNav goal cells (in reach and in line of sight of an
//! instance) is the target really in the rendered frame, one mask pixel,
//! at some heading of a 15° lattice, at 64² and at the paper's 224²? Per
//! category over the shipped houses, on up to `CELLS` goal cells spread
//! over each region. It answered whether oracle failures came from targets
//! that cannot be seen (no: ≥ 90% of cells have a view) or from the
//! oracle's search (yes), and how much the 64² visibility rule loses
//! against 224² (docs/RESULTS.md, issue 34).
//!
//!   cargo run --release -p render --example objectnav_views [CELLS]

use render::camera::{Camera, Pose};
use render::gpu::{Gpu, GpuScene, Outputs, Renderer, View};
use render::sim::TaskKind;
use render::tasks::{SceneAssets, TaskConfig, OBJECTNAV_CATEGORIES};
use std::collections::BTreeMap;
use std::sync::Arc;

const SIZES: [u32; 2] = [64, 224];

/// Per category: views, views with the target at each size, views with it
/// at 224² only, cells with a view at each size, cells, the fewest target
/// pixels of a 64² view that shows it.
#[derive(Default)]
struct Tally {
    views: usize,
    seen: [usize; 2],
    only_224: usize,
    cells_seen: [usize; 2],
    cells: usize,
    min_px_64: Option<usize>,
}

/// Target pixels in each of `poses`' frames at `size`².
fn target_pixels(
    renderer: &mut Renderer,
    scene: &GpuScene,
    poses: &[Pose],
    size: u32,
    ids: &[u32],
) -> anyhow::Result<Vec<usize>> {
    let camera = Camera {
        pitch: Camera::default_pitch(TaskKind::ObjectNav),
        ..Camera::with_size(size, size)
    };
    let views: Vec<View> = poses.iter().map(|&pose| View { scene, pose }).collect();
    let mask = Outputs {
        rgb: false,
        depth: false,
        mask: true,
    };
    Ok(renderer
        .render(&camera, &views, mask)?
        .iter()
        .map(|f| {
            let m = f.mask.as_ref().expect("mask asked for");
            m.iter().filter(|id| ids.contains(id)).count()
        })
        .collect())
}

fn main() -> anyhow::Result<()> {
    let per_region: usize = std::env::args().nth(1).map_or(Ok(40), |a| a.parse())?;
    let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../assets/scenes");
    let cfg = TaskConfig::default();
    let mut renderer = Renderer::new(Arc::new(Gpu::new()?));
    let yaws: Vec<f32> = (0..24).map(|k| k as f32 * 15.0).collect();
    let mut tally: BTreeMap<&str, Tally> = BTreeMap::new();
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
                let ids: Vec<u32> = assets.instances_of(c).map(|i| i.id).collect();
                let t = tally.entry(c).or_default();
                for &cell in cells
                    .iter()
                    .step_by(cells.len().div_ceil(per_region).max(1))
                {
                    let (x, z) = assets.grid.cell_center(cell);
                    let poses: Vec<Pose> = yaws.iter().map(|&y| Pose::new(x, z, y)).collect();
                    let small = target_pixels(&mut renderer, &g, &poses, SIZES[0], &ids)?;
                    let large = target_pixels(&mut renderer, &g, &poses, SIZES[1], &ids)?;
                    t.cells += 1;
                    t.views += poses.len();
                    for (k, px) in [&small, &large].iter().enumerate() {
                        let n = px.iter().filter(|&&p| p > 0).count();
                        t.seen[k] += n;
                        t.cells_seen[k] += usize::from(n > 0);
                    }
                    t.only_224 += small
                        .iter()
                        .zip(&large)
                        .filter(|(s, l)| **s == 0 && **l > 0)
                        .count();
                    if let Some(m) = small.iter().copied().filter(|&p| p > 0).min() {
                        t.min_px_64 = Some(t.min_px_64.map_or(m, |o| o.min(m)));
                    }
                }
            }
        }
    }
    println!("| category | goal cells sampled | cells with a view at 64² / 224² | views showing the target at 64² / 224² | views showing it at 224² only | fewest target pixels of a 64² view |");
    println!("|---|---|---|---|---|---|");
    let pct = |a: usize, b: usize| 100.0 * a as f64 / b.max(1) as f64;
    for (c, t) in &tally {
        println!(
            "| {c} | {} | {:.0}% / {:.0}% | {:.1}% / {:.1}% | {:.1}% | {} |",
            t.cells,
            pct(t.cells_seen[0], t.cells),
            pct(t.cells_seen[1], t.cells),
            pct(t.seen[0], t.views),
            pct(t.seen[1], t.views),
            pct(t.only_224, t.views),
            t.min_px_64.map_or("–".into(), |m| m.to_string()),
        );
    }
    Ok(())
}
