//! A scene prepared for navigation: geometry, the navigation grid, which
//! instances are ObjectNav targets, and a cache of geodesic fields.

use super::{category_index, TaskConfig};
use crate::nav::{DistanceField, NavGrid};
use crate::scene::{load_scene, Scene};
use crate::sim::Goal;
use anyhow::{anyhow, Context, Result};
use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex};

/// Fields kept per scene; a field over a house is ~0.5 MB.
const FIELD_CACHE: usize = 64;

/// How many points of an instance's box the sight test looks at (bit k of
/// a sight mask: point k of `sample_points`).
pub const SAMPLE_POINTS: usize = 10;

#[derive(Clone, PartialEq, Eq, Hash)]
enum FieldKey {
    Point(u32, u32),
    Category(String),
}

pub struct SceneAssets {
    pub path: PathBuf,
    pub scene: Scene,
    pub grid: NavGrid,
    /// Mask id → ObjectNav category index (None: not a target).
    pub instance_target: Vec<Option<u8>>,
    /// ObjectNav success radius the goal regions were built with.
    objectnav_radius: f32,
    /// Floor height and eye height above it, for line-of-sight checks.
    floor_y: f32,
    eye_height: f32,
    fields: Mutex<HashMap<FieldKey, Arc<DistanceField>>>,
    /// (cell, instance id) → (sample points tested, those the eye above
    /// the cell sees), bit k for `sample_points(..)[k]`.
    sight: Mutex<HashMap<(usize, u32), (u16, u16)>>,
}

impl SceneAssets {
    pub fn load(path: &Path, cfg: &TaskConfig) -> Result<SceneAssets> {
        let scene = load_scene(path)?;
        let grid = NavGrid::from_scene(&scene, &cfg.nav)
            .with_context(|| format!("building the navigation grid of {}", path.display()))?;
        let floor_y = cfg.nav.floor_y.unwrap_or(scene.bounds.min[1]);
        let mut instance_target = vec![None; scene.instances.len() + 1];
        for inst in &scene.instances {
            instance_target[inst.id as usize] = category_index(&inst.category);
        }
        Ok(SceneAssets {
            path: path.to_path_buf(),
            scene,
            grid,
            instance_target,
            objectnav_radius: cfg.objectnav_success_distance,
            floor_y,
            eye_height: cfg.nav.max_height,
            fields: Mutex::new(HashMap::new()),
            sight: Mutex::new(HashMap::new()),
        })
    }

    /// Instances of a category (by name).
    pub fn instances_of<'a>(
        &'a self,
        category: &'a str,
    ) -> impl Iterator<Item = &'a crate::scene::Instance> + 'a {
        self.scene
            .instances
            .iter()
            .filter(move |i| i.category == category)
    }

    /// Horizontal distance from (x, z) to the nearest instance of `category`.
    pub fn distance_to_category(&self, category: &str, x: f32, z: f32) -> f32 {
        self.instances_of(category)
            .map(|i| instance_distance(i, x, z))
            .fold(f32::INFINITY, f32::min)
    }

    /// Navigable cells from which an instance of `category` is within reach
    /// and in sight (no other geometry on the line from the eye to the
    /// object's centre or top): a cell behind a wall is not a goal.
    pub fn goal_cells(&self, category: &str) -> Vec<usize> {
        self.goal_cells_among(self.instances_of(category))
    }

    /// The goal cells of the instances with these mask ids (as `goal_cells`).
    pub fn goal_cells_of(&self, ids: &[u32]) -> Vec<usize> {
        self.goal_cells_among(self.scene.instances.iter().filter(|i| ids.contains(&i.id)))
    }

    fn goal_cells_among<'a>(
        &'a self,
        instances: impl Iterator<Item = &'a crate::scene::Instance>,
    ) -> Vec<usize> {
        let mut cells: Vec<usize> = instances
            .flat_map(|i| {
                self.grid
                    .cells_within(
                        (i.aabb.min[0], i.aabb.min[2]),
                        (i.aabb.max[0], i.aabb.max[2]),
                        self.objectnav_radius,
                    )
                    .into_iter()
                    .filter(move |&c| self.in_sight(c, i))
            })
            .collect();
        cells.sort_unstable();
        cells.dedup();
        cells
    }

    /// Whether the eye above `cell` sees the centre or the top of `inst`.
    fn in_sight(&self, cell: usize, inst: &crate::scene::Instance) -> bool {
        self.sight(cell, inst, 0b11) != 0
    }

    /// Which of the points `wanted` (bit k: `sample_points(inst)[k]`) the eye
    /// above `cell` sees past the rest of the scene, whatever way it faces.
    /// Line-of-sight tests are brute force, so each is done once and kept.
    pub fn sight(&self, cell: usize, inst: &crate::scene::Instance, wanted: u16) -> u16 {
        let (known, seen) = self
            .sight
            .lock()
            .unwrap()
            .get(&(cell, inst.id))
            .copied()
            .unwrap_or((0, 0));
        let missing = wanted & !known;
        if missing == 0 {
            return seen & wanted;
        }
        let (x, z) = self.grid.cell_center(cell);
        let eye = glam::Vec3::new(x, self.floor_y + self.eye_height, z);
        let points = sample_points(inst);
        let seen = (0..SAMPLE_POINTS)
            .filter(|&k| missing & 1 << k != 0 && !self.occluded(eye, points[k], inst.id))
            .fold(seen, |m, k| m | 1 << k);
        self.sight
            .lock()
            .unwrap()
            .insert((cell, inst.id), (known | missing, seen));
        seen & wanted
    }

    /// Whether a triangle of another instance crosses the segment a→b
    /// (Möller–Trumbore; a few thousand triangles, so brute force is fine).
    fn occluded(&self, a: glam::Vec3, b: glam::Vec3, skip: u32) -> bool {
        let d = b - a;
        let v = &self.scene.vertices;
        self.scene.indices.chunks_exact(3).any(|t| {
            let (p0, p1, p2) = (&v[t[0] as usize], &v[t[1] as usize], &v[t[2] as usize]);
            if p0.instance == skip {
                return false;
            }
            let (v0, v1, v2) = (
                glam::Vec3::from(p0.position),
                glam::Vec3::from(p1.position),
                glam::Vec3::from(p2.position),
            );
            let (e1, e2) = (v1 - v0, v2 - v0);
            let h = d.cross(e2);
            let det = e1.dot(h);
            if det.abs() < 1e-9 {
                return false;
            }
            let f = 1.0 / det;
            let s = a - v0;
            let u = f * s.dot(h);
            if !(0.0..=1.0).contains(&u) {
                return false;
            }
            let q = s.cross(e1);
            let w = f * d.dot(q);
            if w < 0.0 || u + w > 1.0 {
                return false;
            }
            let t = f * e2.dot(q);
            t > 1e-4 && t < 1.0 - 1e-4
        })
    }

    /// The geodesic field towards a goal, computed once per goal and cached.
    pub fn field(&self, goal: &Goal) -> Result<Arc<DistanceField>> {
        let key = match goal {
            Goal::Point { x, z } => FieldKey::Point(x.to_bits(), z.to_bits()),
            Goal::Object { category } => FieldKey::Category(category.clone()),
        };
        if let Some(f) = self.fields.lock().unwrap().get(&key) {
            return Ok(f.clone());
        }
        let field = match goal {
            Goal::Point { x, z } => self
                .grid
                .geodesic_to_point(*x, *z)
                .with_context(|| format!("{}: PointNav goal ({x}, {z})", self.path.display()))?,
            Goal::Object { category } => {
                let cells = self.goal_cells(category);
                if cells.is_empty() {
                    return Err(anyhow!(
                        "{}: no navigable point within {} m of any {category:?}",
                        self.path.display(),
                        self.objectnav_radius
                    ));
                }
                self.grid.geodesic_to_cells(&cells).with_context(|| {
                    format!("{}: ObjectNav goal {category:?}", self.path.display())
                })?
            }
        };
        let field = Arc::new(field);
        let mut cache = self.fields.lock().unwrap();
        if cache.len() >= FIELD_CACHE {
            cache.clear();
        }
        cache.insert(key, field.clone());
        Ok(field)
    }
}

/// Horizontal distance from (x, z) to an instance's box.
pub fn instance_distance(inst: &crate::scene::Instance, x: f32, z: f32) -> f32 {
    let dx = (inst.aabb.min[0] - x).max(x - inst.aabb.max[0]).max(0.0);
    let dz = (inst.aabb.min[2] - z).max(z - inst.aabb.max[2]).max(0.0);
    (dx * dx + dz * dz).sqrt()
}

/// Points of an instance's box a camera may see it by: the centre, the
/// centre of the top, and the eight corners pulled halfway to the centre.
pub fn sample_points(inst: &crate::scene::Instance) -> [glam::Vec3; SAMPLE_POINTS] {
    let (lo, hi) = (
        glam::Vec3::from(inst.aabb.min),
        glam::Vec3::from(inst.aabb.max),
    );
    let c = (lo + hi) * 0.5;
    let mut points = [c; SAMPLE_POINTS];
    points[1] = glam::Vec3::new(c.x, hi.y, c.z);
    for k in 0..8 {
        let corner = glam::Vec3::new(
            if k & 1 == 0 { lo.x } else { hi.x },
            if k & 2 == 0 { lo.y } else { hi.y },
            if k & 4 == 0 { lo.z } else { hi.z },
        );
        points[2 + k] = (c + corner) * 0.5;
    }
    points
}

/// Scenes loaded once and shared by every environment of a run.
#[derive(Default)]
pub struct SceneCache {
    scenes: Mutex<HashMap<String, Arc<SceneAssets>>>,
}

impl SceneCache {
    pub fn get(&self, path: &str, cfg: &TaskConfig) -> Result<Arc<SceneAssets>> {
        if let Some(a) = self.scenes.lock().unwrap().get(path) {
            return Ok(a.clone());
        }
        let assets = Arc::new(SceneAssets::load(Path::new(path), cfg)?);
        self.scenes
            .lock()
            .unwrap()
            .insert(path.to_string(), assets.clone());
        Ok(assets)
    }
}
