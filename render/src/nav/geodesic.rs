//! Geodesic distance fields: Dijkstra over navigable cells, distance at a
//! continuous point, and shortest paths shortened by line of sight.
//!
//! Why 32 moves: an 8-connected grid overestimates a straight line by up to
//! 8% (at 22.5°). Using every primitive move (dx, dz) with
//! max(|dx|, |dz|) <= 3 (32 directions, ≤ 18.4° apart) bounds that error
//! by 1/cos(9.2°) − 1 ≈ 1.3%. A move is allowed only when every cell its
//! segment touches (corners included, so no corner cutting) is navigable;
//! these are precomputed once per grid as a 32-bit mask per cell.
//!
//! Why a hand-written Dijkstra: a binary heap over a dense `Vec<f32>` with
//! (distance bits, index) packed in a `u64` key needs no hashing and no
//! per-node allocation, and ties break by index, so fields are
//! deterministic. (Non-negative `f32` bit patterns order like the values.)

use super::geom::Geom;
use super::NavError;
use std::cmp::Reverse;
use std::collections::BinaryHeap;
use std::sync::Arc;

/// The primitive moves with Chebyshev length ≤ 3, in a fixed order.
pub(super) fn moves() -> Vec<(i32, i32)> {
    fn gcd(a: i32, b: i32) -> i32 {
        if b == 0 {
            a
        } else {
            gcd(b, a % b)
        }
    }
    let mut m = Vec::new();
    for dz in -3i32..=3 {
        for dx in -3i32..=3 {
            if (dx, dz) != (0, 0) && gcd(dx.abs(), dz.abs()) == 1 {
                m.push((dx, dz));
            }
        }
    }
    debug_assert_eq!(m.len(), 32);
    m
}

/// Visits the cells (i, j) touched by the segment a → b given in cell units
/// (cell (i, j) spans [i, i+1) × [j, j+1)), in order; where the segment
/// passes exactly through a cell corner, both side cells are visited too.
/// Stops early, returning false, as soon as `ok` does.
fn walk_cells(a: (f64, f64), b: (f64, f64), mut ok: impl FnMut(i64, i64) -> bool) -> bool {
    let (mut i, mut j) = (a.0.floor() as i64, a.1.floor() as i64);
    let (ei, ej) = (b.0.floor() as i64, b.1.floor() as i64);
    if !ok(i, j) {
        return false;
    }
    let (dx, dz) = (b.0 - a.0, b.1 - a.1);
    let (si, sj) = (dx.signum() as i64, dz.signum() as i64);
    let next = |p: f64, c: i64, d: f64| {
        if d > 0.0 {
            ((c + 1) as f64 - p) / d
        } else if d < 0.0 {
            (c as f64 - p) / d
        } else {
            f64::INFINITY
        }
    };
    let (mut tx, mut tz) = (next(a.0, i, dx), next(a.1, j, dz));
    let (ddx, ddz) = (
        if dx != 0.0 {
            1.0 / dx.abs()
        } else {
            f64::INFINITY
        },
        if dz != 0.0 {
            1.0 / dz.abs()
        } else {
            f64::INFINITY
        },
    );
    // Each step moves one cell closer in i or j, so this bounds the loop
    // even if rounding misleads the comparisons.
    let mut budget = (ei - i).abs() + (ej - j).abs() + 2;
    while (i, j) != (ei, ej) && budget > 0 {
        budget -= 1;
        if tx.min(tz) > 1.0 {
            break;
        }
        if (tx - tz).abs() < 1e-9 {
            // Through a corner: the two side cells are touched as well.
            if !ok(i + si, j) || !ok(i, j + sj) {
                return false;
            }
            i += si;
            j += sj;
            tx += ddx;
            tz += ddz;
        } else if tx < tz {
            i += si;
            tx += ddx;
        } else {
            j += sj;
            tz += ddz;
        }
        if !ok(i, j) {
            return false;
        }
    }
    true
}

/// Whether the straight segment between two world points stays on
/// navigable cells (touching corners included). No allocation.
pub(super) fn segment_clear(g: &Geom, nav: &[bool], a: (f32, f32), b: (f32, f32)) -> bool {
    let u = |p: (f32, f32)| {
        (
            (p.0 as f64 - g.ox as f64) / g.cell as f64,
            (p.1 as f64 - g.oz as f64) / g.cell as f64,
        )
    };
    let (w, h) = (g.width as i64, g.height as i64);
    walk_cells(u(a), u(b), |i, j| {
        i >= 0 && j >= 0 && i < w && j < h && nav[(j * w + i) as usize]
    })
}

/// Bit k of cell c: move k from c is allowed (every touched cell navigable).
pub(super) fn move_masks(nav: &[bool], g: &Geom) -> Vec<u32> {
    // Cells each move touches, relative to its start (start excluded).
    let footprints: Vec<Vec<(i64, i64)>> = moves()
        .iter()
        .map(|&(dx, dz)| {
            let mut cells = Vec::new();
            walk_cells((0.5, 0.5), (dx as f64 + 0.5, dz as f64 + 0.5), |i, j| {
                if (i, j) != (0, 0) {
                    cells.push((i, j));
                }
                true
            });
            cells
        })
        .collect();
    let (w, h) = (g.width as i64, g.height as i64);
    let mut masks = vec![0u32; nav.len()];
    for (k, mask) in masks.iter_mut().enumerate() {
        if !nav[k] {
            continue;
        }
        let (i, j) = ((k % g.width) as i64, (k / g.width) as i64);
        for (m, cells) in footprints.iter().enumerate() {
            let ok = cells.iter().all(|&(di, dj)| {
                let (a, b) = (i + di, j + dj);
                a >= 0 && b >= 0 && a < w && b < h && nav[(b * w + a) as usize]
            });
            if ok {
                *mask |= 1 << m;
            }
        }
    }
    masks
}

/// Geodesic distances from every navigable cell to the nearest seed
/// `(initial distance, cell)`; `goal` is the continuous goal point, if any.
pub(super) fn field(
    g: &Geom,
    nav: &Arc<Vec<bool>>,
    masks: &[u32],
    seeds: &[(f32, usize)],
    goal: Option<(f32, f32)>,
) -> DistanceField {
    let (dist, parent, _) = dijkstra(g, masks, seeds, f32::INFINITY, |_| false);
    DistanceField {
        geom: *g,
        nav: Arc::clone(nav),
        dist,
        parent,
        goal,
    }
}

/// As `field`, but cells farther than `limit` from the seeds are left
/// unreachable (`f32::INFINITY`): enough for a walker that stays within
/// `limit`, for a fraction of the work on a large grid.
pub(super) fn field_within(
    g: &Geom,
    nav: &Arc<Vec<bool>>,
    masks: &[u32],
    seeds: &[(f32, usize)],
    limit: f32,
) -> DistanceField {
    let (dist, parent, _) = dijkstra(g, masks, seeds, limit, |_| false);
    DistanceField {
        geom: *g,
        nav: Arc::clone(nav),
        dist,
        parent,
        goal: None,
    }
}

/// The first cell, in order of geodesic distance from the seeds (ties: the
/// lower index), for which `wanted` holds, and its distance.
pub(super) fn nearest(
    g: &Geom,
    masks: &[u32],
    seeds: &[(f32, usize)],
    wanted: impl Fn(usize) -> bool,
) -> Option<(usize, f32)> {
    let (dist, _, found) = dijkstra(g, masks, seeds, f32::INFINITY, wanted);
    found.map(|k| (k, dist[k]))
}

/// Dijkstra from the seeds, settling cells up to `limit`; stops early at
/// the first settled cell for which `stop` holds (returned).
fn dijkstra(
    g: &Geom,
    masks: &[u32],
    seeds: &[(f32, usize)],
    limit: f32,
    stop: impl Fn(usize) -> bool,
) -> (Vec<f32>, Vec<u32>, Option<usize>) {
    let mv = moves();
    let step: Vec<isize> = mv
        .iter()
        .map(|&(dx, dz)| dz as isize * g.width as isize + dx as isize)
        .collect();
    let cost: Vec<f32> = mv
        .iter()
        .map(|&(dx, dz)| g.cell * ((dx * dx + dz * dz) as f32).sqrt())
        .collect();
    let n = g.len();
    let mut dist = vec![f32::INFINITY; n];
    let mut parent = vec![NO_PARENT; n];
    let key = |d: f32, k: usize| Reverse(((d.to_bits() as u64) << 32) | k as u64);
    let mut heap = BinaryHeap::with_capacity(1024);
    for &(d, k) in seeds {
        if d < dist[k] {
            dist[k] = d;
            parent[k] = k as u32;
            heap.push(key(d, k));
        }
    }
    while let Some(Reverse(top)) = heap.pop() {
        let k = (top & 0xFFFF_FFFF) as usize;
        let d = f32::from_bits((top >> 32) as u32);
        if d > dist[k] {
            continue; // stale entry
        }
        if stop(k) {
            return (dist, parent, Some(k));
        }
        let mut bits = masks[k];
        while bits != 0 {
            let m = bits.trailing_zeros() as usize;
            bits &= bits - 1;
            // The mask guarantees the target is on the grid and navigable.
            let t = (k as isize + step[m]) as usize;
            let nd = d + cost[m];
            if nd < dist[t] && nd <= limit {
                dist[t] = nd;
                parent[t] = k as u32;
                heap.push(key(nd, t));
            }
        }
    }
    (dist, parent, None)
}

const NO_PARENT: u32 = u32::MAX;

/// Geodesic metres from every cell to a goal (point or region), with
/// next-cell pointers towards it. Cheap to query from many threads.
#[derive(Clone)]
pub struct DistanceField {
    geom: Geom,
    nav: Arc<Vec<bool>>,
    /// Per cell; `f32::INFINITY` where the goal cannot be reached.
    dist: Vec<f32>,
    /// Next cell towards the goal; a source points at itself.
    parent: Vec<u32>,
    /// The goal point of a point field (the region's cells have none).
    goal: Option<(f32, f32)>,
}

impl std::fmt::Debug for DistanceField {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let reached = self.dist.iter().filter(|d| d.is_finite()).count();
        f.debug_struct("DistanceField")
            .field("dims", &(self.geom.width, self.geom.height))
            .field("goal", &self.goal)
            .field("reached_cells", &reached)
            .finish()
    }
}

impl DistanceField {
    /// The best (distance, neighbour cell) for a continuous point: over the
    /// point's cell and its 8 neighbours, dist + straight hop to the centre.
    /// `None` cell with a finite distance means "straight to the goal point".
    #[inline]
    fn best(&self, x: f32, z: f32) -> (f32, Option<usize>) {
        let g = &self.geom;
        let Some((i, j)) = g.ij_of(x, z) else {
            return (f32::INFINITY, None);
        };
        let mut best = (f32::INFINITY, None);
        for dj in -1i64..=1 {
            for di in -1i64..=1 {
                let (a, b) = (i as i64 + di, j as i64 + dj);
                if a < 0 || b < 0 || a >= g.width as i64 || b >= g.height as i64 {
                    continue;
                }
                let k = b as usize * g.width + a as usize;
                let d = self.dist[k];
                if d.is_finite() {
                    let (cx, cz) = g.center_ij(a as usize, b as usize);
                    let c = d + (x - cx).hypot(z - cz);
                    if c < best.0 {
                        best = (c, Some(k));
                    }
                }
            }
        }
        // Next to the goal point, the straight line beats the detour via a
        // cell centre (which would read up to ~1.4 cells at the goal itself).
        if let Some(gp) = self.goal {
            let d = (x - gp.0).hypot(z - gp.1);
            if d < best.0 && d <= 2.0 * g.cell && segment_clear(g, &self.nav, (x, z), gp) {
                best = (d, None);
            }
        }
        best
    }

    /// Geodesic metres from (x, z) to the goal; `f32::INFINITY` if it cannot
    /// be reached (or is off the grid). No allocation.
    #[inline]
    pub fn at(&self, x: f32, z: f32) -> f32 {
        self.best(x, z).0
    }

    pub fn reachable(&self, x: f32, z: f32) -> bool {
        self.at(x, z).is_finite()
    }

    /// Like [`at`](Self::at), but an unreachable point is an error naming it.
    pub fn distance(&self, x: f32, z: f32) -> Result<f32, NavError> {
        let d = self.at(x, z);
        if d.is_finite() {
            Ok(d)
        } else {
            Err(NavError::Unreachable { x, z })
        }
    }

    /// Geodesic metres of cell `idx` (its centre) to the goal.
    pub fn cell_distance(&self, idx: usize) -> f32 {
        self.dist.get(idx).copied().unwrap_or(f32::INFINITY)
    }

    /// Shortest path from (x, z) to the goal: the point itself, then the
    /// corner cell centres left after line-of-sight shortening, then the
    /// goal point (point fields) or the reached goal cell's centre.
    /// `None` if the goal cannot be reached from here.
    pub fn path_from(&self, x: f32, z: f32) -> Option<Vec<(f32, f32)>> {
        let (d, first) = self.best(x, z);
        if !d.is_finite() {
            return None;
        }
        let mut pts = vec![(x, z)];
        if let Some(mut k) = first {
            // Parent pointers strictly decrease the distance, so this ends;
            // the bound is a guard against a corrupted field.
            for _ in 0..self.dist.len() {
                pts.push(self.geom.center(k));
                let p = self.parent[k] as usize;
                if p == k {
                    break;
                }
                k = p;
            }
        }
        if let Some(gp) = self.goal {
            pts.push(gp);
        }
        Some(self.pull_string(&pts))
    }

    /// Greedy string pulling: from each kept point, skip ahead while the
    /// straight segment stays on navigable cells. Consecutive points of a
    /// Dijkstra path are always mutually visible, so progress is certain.
    fn pull_string(&self, pts: &[(f32, f32)]) -> Vec<(f32, f32)> {
        let mut out = vec![pts[0]];
        let mut a = 0;
        while a + 1 < pts.len() {
            let mut j = a + 1;
            while j + 1 < pts.len() && segment_clear(&self.geom, &self.nav, pts[a], pts[j + 1]) {
                j += 1;
            }
            out.push(pts[j]);
            a = j;
        }
        out
    }
}

/// Length of a polyline.
pub fn path_length(path: &[(f32, f32)]) -> f32 {
    path.windows(2)
        .map(|w| (w[1].0 - w[0].0).hypot(w[1].1 - w[0].1))
        .sum()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn thirty_two_primitive_moves() {
        let m = moves();
        assert_eq!(m.len(), 32);
        assert!(m.contains(&(3, 2)) && m.contains(&(-1, 3)));
        assert!(!m.contains(&(2, 2)) && !m.contains(&(0, 2)) && !m.contains(&(3, 3)));
    }

    fn touched(a: (f64, f64), b: (f64, f64)) -> Vec<(i64, i64)> {
        let mut v = Vec::new();
        walk_cells(a, b, |i, j| {
            v.push((i, j));
            true
        });
        v
    }

    #[test]
    fn diagonal_moves_touch_both_corner_cells() {
        let v = touched((0.5, 0.5), (1.5, 1.5));
        assert_eq!(v, vec![(0, 0), (1, 0), (0, 1), (1, 1)]);
        // (3, 1) passes exactly through the corner (2, 1).
        let v = touched((0.5, 0.5), (3.5, 1.5));
        for c in [(1, 0), (2, 0), (1, 1), (2, 1), (3, 1)] {
            assert!(v.contains(&c), "{c:?} missing from {v:?}");
        }
        assert!(!v.contains(&(0, 1)) && !v.contains(&(3, 0)));
        // Negative directions work alike.
        let v = touched((0.5, 0.5), (-1.5, -0.5));
        assert_eq!(*v.last().unwrap(), (-2, -1));
    }

    #[test]
    fn straight_lines_are_within_two_percent() {
        // Open 80×80 grid: field from the centre vs Euclidean distance.
        let g = Geom {
            ox: 0.0,
            oz: 0.0,
            cell: 0.05,
            width: 81,
            height: 81,
        };
        let nav = Arc::new(vec![true; g.len()]);
        let masks = move_masks(&nav, &g);
        let c = 40 * 81 + 40;
        let f = field(&g, &nav, &masks, &[(0.0, c)], None);
        let (cx, cz) = g.center(c);
        let mut worst: f32 = 0.0;
        for k in 0..g.len() {
            let (x, z) = g.center(k);
            let e = (x - cx).hypot(z - cz);
            if e > 0.5 {
                worst = worst.max(f.cell_distance(k) / e - 1.0);
                assert!(
                    f.cell_distance(k) >= e * 0.9999,
                    "shorter than a straight line"
                );
            }
        }
        println!("open grid: worst straight-line error {:.2}%", worst * 100.0);
        assert!(worst < 0.02, "worst relative error {worst}");
        assert!(worst > 0.005, "suspiciously exact: {worst}");
    }
}
