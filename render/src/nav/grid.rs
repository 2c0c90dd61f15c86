//! The navigation grid: blocked, free and navigable masks over the scene's
//! x-z footprint, point queries on them, goal regions and a top-down image.
//!
//! Cell (i, j) spans x in [ox + i·cell, ox + (i+1)·cell) and z likewise
//! with j; its flat index is `j * width + i`.

use super::geodesic::{self, DistanceField};
use super::geom::Geom;
use super::raster::{clip_project, mark_clearance, mark_polygon};
use super::{NavConfig, NavError, MAX_CELLS};
use crate::scene::Scene;
use std::collections::VecDeque;
use std::path::PathBuf;
use std::sync::Arc;

/// Occupancy grid of one scene; see the module docs of `nav`.
#[derive(Clone)]
pub struct NavGrid {
    geom: Geom,
    scene: PathBuf,
    blocked: Vec<bool>,
    free: Vec<bool>,
    /// Shared with every `DistanceField` (for line-of-sight checks).
    nav: Arc<Vec<bool>>,
    nav_cells: Vec<u32>,
    /// Per cell, bit k set when primitive move k is allowed from it.
    moves: Vec<u32>,
}

impl std::fmt::Debug for NavGrid {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("NavGrid")
            .field("scene", &self.scene)
            .field("origin", &(self.geom.ox, self.geom.oz))
            .field("cell", &self.geom.cell)
            .field("dims", &(self.geom.width, self.geom.height))
            .field("navigable_cells", &self.nav_cells.len())
            .finish()
    }
}

impl NavGrid {
    /// Rasterises the scene, dilates obstacles by the agent radius and keeps
    /// the largest connected free area as the navigable one.
    pub fn from_scene(scene: &Scene, cfg: &NavConfig) -> Result<NavGrid, NavError> {
        let invalid = |message: String| NavError::InvalidConfig {
            scene: scene.path.clone(),
            message,
        };
        cfg.validate().map_err(invalid)?;
        let no_free = || NavError::NoFreeSpace {
            scene: scene.path.clone(),
        };
        let b = scene.bounds;
        if b.is_empty() || !b.min.iter().chain(&b.max).all(|v| v.is_finite()) {
            return Err(no_free());
        }
        let r = cfg.agent_radius;
        let (ox, oz) = (b.min[0] - r, b.min[2] - r);
        // The 1e-4 keeps rounding (1.4 / 0.05 = 28.000002) from adding a
        // column of cells beyond the margin.
        let n_cells = |extent: f32| (((extent + 2.0 * r) / cfg.cell - 1e-4).ceil() as usize).max(1);
        let (width, height) = (n_cells(b.max[0] - b.min[0]), n_cells(b.max[2] - b.min[2]));
        if width.saturating_mul(height) > MAX_CELLS {
            return Err(invalid(format!(
                "cell {} m gives a {width}×{height} grid, over {MAX_CELLS} cells",
                cfg.cell
            )));
        }
        let geom = Geom {
            ox,
            oz,
            cell: cfg.cell,
            width,
            height,
        };

        let floor = cfg.floor_y.unwrap_or(b.min[1]);
        let (lo, hi) = (floor + cfg.min_height, floor + cfg.max_height);
        // Blocked: cells the geometry touches (conservative, for thin walls).
        // Free: not blocked, and the centre at least r from the geometry
        // itself (exact disk dilation; dilating the blocked cells instead
        // would grow every obstacle by up to one more cell).
        let mut blocked = vec![false; geom.len()];
        let mut free = vec![true; geom.len()];
        let rc = (r / cfg.cell) as f64;
        for t in scene.indices.chunks_exact(3) {
            let p = |k: usize| scene.vertices[t[k] as usize].position;
            if let Some(poly) = clip_project([p(0), p(1), p(2)], lo, hi, &geom) {
                mark_polygon(&poly, width, height, &mut blocked);
                mark_clearance(&poly, rc, width, height, &mut free);
            }
        }
        for (k, (f, &bl)) in free.iter_mut().zip(&blocked).enumerate() {
            // Beyond the scene's footprint there is no floor to stand on;
            // the margin only exists so edge geometry rasterises fully.
            let (x, z) = geom.center(k);
            let inside = x >= b.min[0] && x <= b.max[0] && z >= b.min[2] && z <= b.max[2];
            *f &= !bl && inside;
        }
        let nav = largest_component(&free, &geom);
        let nav_cells: Vec<u32> = (0..geom.len())
            .filter(|&k| nav[k])
            .map(|k| k as u32)
            .collect();
        if nav_cells.is_empty() {
            return Err(no_free());
        }
        let moves = geodesic::move_masks(&nav, &geom);
        Ok(NavGrid {
            geom,
            scene: scene.path.clone(),
            blocked,
            free,
            nav: Arc::new(nav),
            nav_cells,
            moves,
        })
    }

    pub fn cell_size(&self) -> f32 {
        self.geom.cell
    }

    /// (width, height): cells along x and along z.
    pub fn dims(&self) -> (usize, usize) {
        (self.geom.width, self.geom.height)
    }

    /// World (x, z) of cell (0, 0)'s minimum corner.
    pub fn origin(&self) -> (f32, f32) {
        (self.geom.ox, self.geom.oz)
    }

    /// The scene file the grid was built from.
    pub fn scene_path(&self) -> &std::path::Path {
        &self.scene
    }

    /// Flat index `j * width + i` of the cell holding (x, z).
    pub fn cell_of(&self, x: f32, z: f32) -> Option<usize> {
        self.geom.cell_of(x, z)
    }

    pub fn cell_center(&self, idx: usize) -> (f32, f32) {
        self.geom.center(idx)
    }

    /// Whether the agent's centre may stand at (x, z). O(1), no allocation.
    #[inline]
    pub fn is_free(&self, x: f32, z: f32) -> bool {
        self.geom.cell_of(x, z).is_some_and(|k| self.free[k])
    }

    /// Free and in the main connected area.
    #[inline]
    pub fn is_navigable(&self, x: f32, z: f32) -> bool {
        self.geom.cell_of(x, z).is_some_and(|k| self.nav[k])
    }

    /// Whether geometry in the height band overlaps cell `idx`.
    pub fn is_blocked_cell(&self, idx: usize) -> bool {
        self.blocked.get(idx).copied().unwrap_or(true)
    }

    pub fn is_free_cell(&self, idx: usize) -> bool {
        self.free.get(idx).copied().unwrap_or(false)
    }

    pub fn is_navigable_cell(&self, idx: usize) -> bool {
        self.nav.get(idx).copied().unwrap_or(false)
    }

    /// Sorted flat indices of the navigable cells (for sampling start/goal points).
    pub fn navigable_cells(&self) -> &[u32] {
        &self.nav_cells
    }

    /// Geodesic distances to the point (x, z), which must be navigable.
    pub fn geodesic_to_point(&self, x: f32, z: f32) -> Result<DistanceField, NavError> {
        let seeds = self.point_seeds(x, z)?;
        Ok(geodesic::field(
            &self.geom,
            &self.nav,
            &self.moves,
            &seeds,
            Some((x, z)),
        ))
    }

    /// The navigable cell nearest to the point (x, z) by geodesic distance
    /// (ties: the lower index) for which `wanted` holds, and that distance;
    /// None if no reachable cell qualifies. Searches only as far as needed.
    pub fn nearest_cell(
        &self,
        x: f32,
        z: f32,
        wanted: impl Fn(usize) -> bool,
    ) -> Result<Option<(usize, f32)>, NavError> {
        let seeds = self.point_seeds(x, z)?;
        Ok(geodesic::nearest(&self.geom, &self.moves, &seeds, wanted))
    }

    /// Dijkstra's seeds for a point: every cell within move range that sees
    /// it, at its exact distance. Seeding only the point's own cell would
    /// offset the whole field by up to a cell diagonal (the hop to that one centre).
    fn point_seeds(&self, x: f32, z: f32) -> Result<Vec<(f32, usize)>, NavError> {
        let k = match self.geom.cell_of(x, z) {
            Some(k) if self.nav[k] => k,
            _ => return Err(NavError::NotNavigable { x, z }),
        };
        let g = &self.geom;
        let (i, j) = (k % g.width, k / g.width);
        let mut seeds = Vec::with_capacity(49);
        for b in j.saturating_sub(3)..(j + 4).min(g.height) {
            for a in i.saturating_sub(3)..(i + 4).min(g.width) {
                let n = b * g.width + a;
                let c = g.center_ij(a, b);
                if self.nav[n] && geodesic::segment_clear(g, &self.nav, (x, z), c) {
                    seeds.push(((x - c.0).hypot(z - c.1), n));
                }
            }
        }
        Ok(seeds)
    }

    /// Geodesic distances to the nearest of `sources` (flat indices; those
    /// not navigable are skipped). Errs with `NotNavigable` at the first
    /// source's centre (NaN for an empty list) when none is navigable.
    pub fn geodesic_to_cells(&self, sources: &[usize]) -> Result<DistanceField, NavError> {
        self.geodesic_to_cells_within(sources, f32::INFINITY)
    }

    /// As `geodesic_to_cells`, but cells farther than `limit` metres from
    /// the sources are left unreachable (a field for a walker that stays near).
    pub fn geodesic_to_cells_within(
        &self,
        sources: &[usize],
        limit: f32,
    ) -> Result<DistanceField, NavError> {
        let seeds: Vec<(f32, usize)> = sources
            .iter()
            .filter(|&&k| self.is_navigable_cell(k))
            .map(|&k| (0.0, k))
            .collect();
        if seeds.is_empty() {
            let (x, z) = match sources.first() {
                Some(&k) if k < self.geom.len() => self.geom.center(k),
                _ => (f32::NAN, f32::NAN),
            };
            return Err(NavError::NotNavigable { x, z });
        }
        Ok(geodesic::field_within(
            &self.geom,
            &self.nav,
            &self.moves,
            &seeds,
            limit,
        ))
    }

    /// Navigable cells whose centre is within `radius` of the axis-aligned
    /// footprint [min, max] (x, z): an ObjectNav goal region. Sorted.
    pub fn cells_within(
        &self,
        aabb_min_xz: (f32, f32),
        aabb_max_xz: (f32, f32),
        radius: f32,
    ) -> Vec<usize> {
        let g = &self.geom;
        let (x0, z0) = (
            aabb_min_xz.0.min(aabb_max_xz.0),
            aabb_min_xz.1.min(aabb_max_xz.1),
        );
        let (x1, z1) = (
            aabb_min_xz.0.max(aabb_max_xz.0),
            aabb_min_xz.1.max(aabb_max_xz.1),
        );
        let radius = radius.max(0.0);
        let lo = |v: f32, o: f32| ((v - radius - o) / g.cell - 0.5).floor().max(0.0) as usize;
        let hi = |v: f32, o: f32, n: usize| {
            let c = ((v + radius - o) / g.cell - 0.5).ceil();
            if c < 0.0 {
                None
            } else {
                Some((c as usize).min(n - 1))
            }
        };
        let (Some(i1), Some(j1)) = (hi(x1, g.ox, g.width), hi(z1, g.oz, g.height)) else {
            return Vec::new();
        };
        let (i0, j0) = (lo(x0, g.ox), lo(z0, g.oz));
        let mut out = Vec::new();
        for j in j0..=j1 {
            for i in i0..=i1 {
                let k = j * g.width + i;
                if !self.nav[k] {
                    continue;
                }
                let (cx, cz) = g.center_ij(i, j);
                let dx = (x0 - cx).max(cx - x1).max(0.0);
                let dz = (z0 - cz).max(cz - z1).max(0.0);
                if dx * dx + dz * dz <= radius * radius {
                    out.push(k);
                }
            }
        }
        out
    }

    /// Top-down map, `px_per_cell` pixels per cell edge; row 0 is min z,
    /// column 0 min x. Blocked cells are dark, cells too close to an
    /// obstacle darker grey, free-but-cut-off cells grey, navigable light.
    pub fn top_down(&self, px_per_cell: u32) -> image::RgbImage {
        let s = px_per_cell.max(1);
        let g = &self.geom;
        let mut img = image::RgbImage::new(g.width as u32 * s, g.height as u32 * s);
        for j in 0..g.height {
            for i in 0..g.width {
                let k = j * g.width + i;
                let c = if self.blocked[k] {
                    [40, 40, 48]
                } else if self.nav[k] {
                    [235, 235, 225]
                } else if self.free[k] {
                    [150, 150, 150]
                } else {
                    [95, 95, 100]
                };
                for y in 0..s {
                    for x in 0..s {
                        img.put_pixel(i as u32 * s + x, j as u32 * s + y, image::Rgb(c));
                    }
                }
            }
        }
        img
    }

    /// World (x, z) → pixel (column, row) in `top_down(px_per_cell)`.
    pub fn to_pixel(&self, x: f32, z: f32, px_per_cell: u32) -> (f32, f32) {
        let s = px_per_cell.max(1) as f32;
        (
            (x - self.geom.ox) / self.geom.cell * s,
            (z - self.geom.oz) / self.geom.cell * s,
        )
    }
}

/// The largest 4-connected component of `free` (ties: the one met first in
/// index order, so the result is deterministic).
fn largest_component(free: &[bool], g: &Geom) -> Vec<bool> {
    let mut label = vec![u32::MAX; free.len()];
    let (mut best, mut best_size) = (u32::MAX, 0usize);
    let mut queue = VecDeque::new();
    let mut next = 0u32;
    for start in 0..free.len() {
        if !free[start] || label[start] != u32::MAX {
            continue;
        }
        let id = next;
        next += 1;
        label[start] = id;
        queue.push_back(start);
        let mut size = 0;
        while let Some(k) = queue.pop_front() {
            size += 1;
            let (i, j) = (k % g.width, k / g.width);
            let mut visit = |n: usize| {
                if free[n] && label[n] == u32::MAX {
                    label[n] = id;
                    queue.push_back(n);
                }
            };
            if i > 0 {
                visit(k - 1);
            }
            if i + 1 < g.width {
                visit(k + 1);
            }
            if j > 0 {
                visit(k - g.width);
            }
            if j + 1 < g.height {
                visit(k + g.width);
            }
        }
        if size > best_size {
            best = id;
            best_size = size;
        }
    }
    label
        .iter()
        .map(|&l| l == best && best != u32::MAX)
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn g(w: usize, h: usize) -> Geom {
        Geom {
            ox: -1.0,
            oz: 2.0,
            cell: 0.5,
            width: w,
            height: h,
        }
    }

    #[test]
    fn cell_lookup_round_trips() {
        let g = g(4, 3);
        assert_eq!(g.cell_of(-1.0, 2.0), Some(0));
        assert_eq!(g.cell_of(0.9, 3.4), Some(2 * 4 + 3));
        assert_eq!(g.cell_of(1.0, 2.0), None);
        assert_eq!(g.cell_of(-1.01, 2.0), None);
        assert_eq!(g.cell_of(f32::NAN, 2.0), None);
        for k in 0..12 {
            let (x, z) = g.center(k);
            assert_eq!(g.cell_of(x, z), Some(k));
        }
    }

    #[test]
    fn largest_component_wins_and_ties_are_deterministic() {
        let g = Geom {
            cell: 1.0,
            ..g(5, 1)
        };
        let free = [true, false, true, true, false];
        assert_eq!(
            largest_component(&free, &g),
            vec![false, false, true, true, false]
        );
        let tie = [true, false, true, false, false];
        assert_eq!(
            largest_component(&tie, &g),
            vec![true, false, false, false, false]
        );
    }
}
