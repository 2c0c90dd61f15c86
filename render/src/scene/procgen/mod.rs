//! ProcTHOR-like procedural houses written as binary glTF (.glb).
//!
//! A house is 1-4 rectangular rooms (a recursively split rectangle) with
//! textured floors, walls and ceilings, doorways that connect every room,
//! furniture, and at least one instance of each of the 12 target categories.
//! Output is a pure function of the seed: same seed, same bytes.
//!
//! Conventions the loader and navigator rely on:
//! - Y up, metres, right-handed; floor top at y = 0, ceiling at 2.7 m; all
//!   geometry has x, z >= 0 (outer wall faces on x = 0 and z = 0).
//! - Geometry is baked in world space: nodes have no transforms, every node
//!   in `scenes[0].nodes` is a root, one node (with one mesh) per object.
//! - Node `extras.category` names the object class (targets, or Floor, Wall,
//!   Ceiling, Table, Sofa, Bed, Shelf, Chair); node names are `Category_i`.
//! - `scenes[0].extras` = `{"generator", "seed", "rooms": [{"min": [x, z],
//!   "max": [x, z]}], "doors": [...]}`; room rectangles are measured between
//!   wall centrelines.
//! - Triangles are counter-clockwise seen from outside, normals outward.

mod furnish;
mod glb;
mod grid;
mod layout;
mod objects;
mod shapes;
#[cfg(test)]
mod tests;
mod textures;

use anyhow::{bail, Context, Result};
use glam::Vec3;
use rand::seq::SliceRandom;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde_json::json;
use shapes::Mesh;
use std::path::{Path, PathBuf};

pub use objects::TARGETS as TARGET_CATEGORIES;

/// Triangle cap for a whole house (rendering speed is a target).
pub const MAX_TRIANGLES: usize = 5000;

/// How many rooms a house may have (inclusive range, at most 4).
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct HouseConfig {
    /// Fewest rooms a house gets, at least 1 (default 1).
    pub min_rooms: usize,
    /// Most rooms a house gets, at least `min_rooms` and at most 4 (default 4).
    pub max_rooms: usize,
}

impl Default for HouseConfig {
    fn default() -> Self {
        HouseConfig {
            min_rooms: 1,
            max_rooms: 4,
        }
    }
}

/// Generates one house as GLB bytes, deterministically from `seed`.
pub fn generate_house(seed: u64, cfg: &HouseConfig) -> Result<Vec<u8>> {
    if cfg.min_rooms == 0 || cfg.min_rooms > cfg.max_rooms || cfg.max_rooms > 4 {
        bail!(
            "HouseConfig needs 1 <= min_rooms <= max_rooms <= 4, got {}..={}",
            cfg.min_rooms,
            cfg.max_rooms
        );
    }
    // Some random draws do not fit (a required object finds no space); retry
    // with a stream derived from the same seed, so the result stays a function of it.
    let mut last = None;
    for attempt in 0..64u64 {
        let mut rng = ChaCha8Rng::seed_from_u64(seed ^ attempt.wrapping_mul(0x9E37_79B9_7F4A_7C15));
        match build_house(&mut rng, seed, cfg) {
            Ok(scene) => return glb::write_glb(&scene),
            Err(e) => last = Some(e),
        }
    }
    Err(last
        .unwrap()
        .context(format!("house {seed}: no valid layout in 64 attempts")))
}

/// Writes `count` houses `house_{seed}_{i:03}.glb` into `out_dir` (created
/// if missing); house i uses seed `seed * 1_000_003 + i` (wrapping).
/// Each file is written to `*.glb.tmp` first and renamed, so readers never see half a file.
pub fn generate_scenes(
    out_dir: &Path,
    count: usize,
    seed: u64,
    cfg: &HouseConfig,
) -> Result<Vec<PathBuf>> {
    std::fs::create_dir_all(out_dir).with_context(|| format!("creating {}", out_dir.display()))?;
    let mut paths = Vec::with_capacity(count);
    for i in 0..count {
        let house_seed = seed.wrapping_mul(1_000_003).wrapping_add(i as u64);
        let bytes = generate_house(house_seed, cfg)?;
        let path = out_dir.join(format!("house_{seed}_{i:03}.glb"));
        let tmp = out_dir.join(format!("house_{seed}_{i:03}.glb.tmp"));
        std::fs::write(&tmp, &bytes).with_context(|| format!("writing {}", tmp.display()))?;
        std::fs::rename(&tmp, &path).with_context(|| format!("renaming to {}", path.display()))?;
        paths.push(path);
    }
    Ok(paths)
}

fn srgb_to_linear(c: u8) -> f32 {
    let c = c as f32 / 255.0;
    if c <= 0.04045 {
        c / 12.92
    } else {
        ((c + 0.055) / 1.055).powf(2.4)
    }
}

/// Collects materials, images and nodes while a house is assembled.
#[derive(Default)]
struct Builder {
    materials: Vec<glb::Material>,
    images: Vec<Vec<u8>>,
    nodes: Vec<glb::Node>,
    counters: Vec<(String, usize)>,
}

impl Builder {
    fn material(&mut self, name: &str, color: [f32; 3], texture: Option<usize>) -> usize {
        if let Some(i) = self.materials.iter().position(|m| m.name == name) {
            return i;
        }
        self.materials.push(glb::Material {
            name: name.to_string(),
            color,
            texture,
        });
        self.materials.len() - 1
    }

    /// A textured material (white factor) with its own freshly encoded image.
    fn textured(&mut self, name: &str, img: &image::RgbImage) -> usize {
        self.images.push(textures::encode_png(img));
        let t = self.images.len() - 1;
        self.material(name, [1.0; 3], Some(t))
    }

    fn node(&mut self, category: &str, prims: Vec<(usize, Mesh)>) {
        let i = match self.counters.iter_mut().find(|(c, _)| c == category) {
            Some((_, n)) => {
                *n += 1;
                *n - 1
            }
            None => {
                self.counters.push((category.to_string(), 1));
                0
            }
        };
        let prims = prims.into_iter().filter(|(_, m)| !m.is_empty()).collect();
        self.nodes.push(glb::Node {
            name: format!("{category}_{i}"),
            category: category.to_string(),
            prims,
        });
    }

    fn tri_count(&self) -> usize {
        self.nodes
            .iter()
            .flat_map(|n| &n.prims)
            .map(|(_, m)| m.tri_count())
            .sum()
    }
}

/// The room whose rectangle contains (x, z), if any (first on shared edges).
fn room_at(rooms: &[layout::Rect], x: f32, z: f32) -> Option<usize> {
    rooms.iter().position(|r| r.contains_point(x, z))
}

fn build_house(rng: &mut ChaCha8Rng, seed: u64, cfg: &HouseConfig) -> Result<glb::SceneData> {
    let n = rng.random_range(cfg.min_rooms..=cfg.max_rooms);
    let plan = layout::make_layout(rng, n)?;
    let rooms = &plan.rooms;
    let mut b = Builder::default();

    // Up to 3 floor and 3 wall textures, handed out to rooms in turn.
    let kinds_used = n.min(3);
    let mut fk: Vec<usize> = (0..textures::FLOOR_KINDS).collect();
    let mut wk: Vec<usize> = (0..textures::WALL_KINDS).collect();
    fk.shuffle(rng);
    wk.shuffle(rng);
    let floor_mats: Vec<usize> = (0..kinds_used)
        .map(|i| b.textured(&format!("floor_{i}"), &textures::floor(fk[i], rng)))
        .collect();
    let wall_mats: Vec<usize> = (0..kinds_used)
        .map(|i| b.textured(&format!("wall_{i}"), &textures::wall(wk[i], rng)))
        .collect();
    let ceiling_mat = b.textured("ceiling", &textures::ceiling(rng));

    for (r, room) in rooms.iter().enumerate() {
        let mut floor = Mesh::new();
        floor.add_box_face(
            Vec3::new(room.x0, 0.0, room.z0),
            Vec3::new(room.x1, 0.0, room.z1),
            shapes::FACE_POS_Y,
        );
        b.node("Floor", vec![(floor_mats[r % kinds_used], floor)]);
        let mut ceil = Mesh::new();
        let (lo, hi) = (
            Vec3::new(room.x0, layout::WALL_H, room.z0),
            Vec3::new(room.x1, layout::WALL_H, room.z1),
        );
        ceil.add_box_face(lo, hi, shapes::FACE_NEG_Y);
        b.node("Ceiling", vec![(ceiling_mat, ceil)]);
    }

    // Walls: one node per wall line; each face takes the wallpaper of the room it faces.
    let boxes = layout::wall_boxes(&plan);
    let mut grid = grid::NavGrid::new(rooms);
    for wi in 0..plan.walls.len() {
        let mut prims: Vec<(usize, Mesh)> = Vec::new();
        for bx in boxes.iter().filter(|bx| bx.wall == wi) {
            for face in 0..6 {
                // Faces buried in the floor or ceiling are never seen.
                if (face == shapes::FACE_NEG_Y && bx.min.y == 0.0)
                    || (face == shapes::FACE_POS_Y && bx.max.y == layout::WALL_H)
                {
                    continue;
                }
                let mut nrm = Vec3::ZERO;
                nrm[face / 2] = if face % 2 == 1 { 1.0 } else { -1.0 };
                // A long face may border several rooms: cut it where room edges
                // meet the wall line so each piece gets its own room's wallpaper.
                let w = &plan.walls[wi];
                let along = if w.along_x { 0 } else { 2 };
                let mut cuts = vec![bx.min[along], bx.max[along]];
                if face / 2 != along {
                    for r in rooms {
                        let (lo, hi, e0, e1) = if w.along_x {
                            (r.z0, r.z1, r.x0, r.x1)
                        } else {
                            (r.x0, r.x1, r.z0, r.z1)
                        };
                        if (lo - w.line).abs() < 1e-4 || (hi - w.line).abs() < 1e-4 {
                            cuts.extend(
                                [e0, e1].into_iter().filter(|&e| {
                                    e > bx.min[along] + 1e-3 && e < bx.max[along] - 1e-3
                                }),
                            );
                        }
                    }
                }
                cuts.sort_by(f32::total_cmp);
                cuts.dedup_by(|a, b| (*a - *b).abs() < 1e-4);
                for span in cuts.windows(2) {
                    let (mut lo, mut hi) = (bx.min, bx.max);
                    lo[along] = span[0];
                    hi[along] = span[1];
                    let c = (lo + hi) * 0.5;
                    let (p, q) = (c + nrm * 0.1, c - nrm * 0.1);
                    let r = room_at(rooms, p.x, p.z)
                        .or(room_at(rooms, q.x, q.z))
                        .unwrap_or(0);
                    let mat = wall_mats[r % kinds_used];
                    let mut m = Mesh::new();
                    m.add_box_face(lo, hi, face);
                    match prims.iter_mut().find(|(pm, _)| *pm == mat) {
                        Some((_, pm)) => pm.append(&m),
                        None => prims.push((mat, m)),
                    }
                }
            }
        }
        for (_, m) in &prims {
            grid.block_triangles(&m.positions, &m.indices);
        }
        b.node("Wall", prims);
    }

    let structural = b.tri_count();
    let budget = MAX_TRIANGLES.saturating_sub(structural + 100);
    for p in furnish::furnish(&plan, rng, grid, budget)? {
        let prims = p
            .parts
            .into_iter()
            .map(|(mat, mesh)| {
                (
                    b.material(mat.name, mat.srgb.map(srgb_to_linear), None),
                    mesh,
                )
            })
            .collect();
        b.node(p.category, prims);
    }

    // Re-check the finished house exactly as the tests (and an agent) would see it.
    let tris = b.tri_count();
    if tris > MAX_TRIANGLES {
        bail!("{tris} triangles, over {MAX_TRIANGLES}");
    }
    let mut check = grid::NavGrid::new(rooms);
    for (_, m) in b.nodes.iter().flat_map(|n| &n.prims) {
        check.block_triangles(&m.positions, &m.indices);
    }
    if !check.ok(0.1) {
        bail!("free space is not one connected walkable region");
    }

    let rooms_json: Vec<_> = rooms
        .iter()
        .map(|r| json!({"min": [glb::jf(r.x0), glb::jf(r.z0)], "max": [glb::jf(r.x1), glb::jf(r.z1)]}))
        .collect();
    let doors_json: Vec<_> = plan
        .doors
        .iter()
        .map(|d| {
            let centre = if d.along_x {
                [d.c, d.line]
            } else {
                [d.line, d.c]
            };
            json!({"center": [glb::jf(centre[0]), glb::jf(centre[1])], "width": glb::jf(d.width),
                   "along": if d.along_x { "x" } else { "z" }, "rooms": [d.rooms.0, d.rooms.1]})
        })
        .collect();
    let scene_extras = json!({
        "generator": "aap procgen", "seed": seed,
        "wall_height": glb::jf(layout::WALL_H), "door_height": glb::jf(layout::DOOR_H),
        "footprint": {"min": [glb::jf(plan.footprint.x0), glb::jf(plan.footprint.z0)],
                      "max": [glb::jf(plan.footprint.x1), glb::jf(plan.footprint.z1)]},
        "rooms": rooms_json, "doors": doors_json,
    });
    Ok(glb::SceneData {
        nodes: b.nodes,
        materials: b.materials,
        images: b.images,
        scene_extras,
    })
}
