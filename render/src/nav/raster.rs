//! Triangles → blocked cells.
//!
//! Each triangle is clipped to the height band the agent occupies, and the
//! clipped polygon's x-z projection marks every cell it touches. The test
//! is conservative (touching a cell's edge counts) because a missed cell in
//! a thin wall would let paths leak through it; a wall face that projects
//! to a segment (a vertical triangle) still marks the cells the segment
//! crosses, since the overlap test handles degenerate polygons.

use super::geom::Geom;

/// A clipped triangle has at most 3 + 2 vertices (one extra per plane).
const MAX_POLY: usize = 8;

/// Tolerance (in cell units) for "touches": near-misses count as overlap.
const TOUCH_EPS: f64 = 1e-6;

/// The part of triangle `tri` with `lo <= y <= hi`, projected to the x-z
/// plane in cell units (x → i, z → j): a convex polygon, possibly a segment
/// or a point. `None` when no part is in the band.
pub(super) fn clip_project(tri: [[f32; 3]; 3], lo: f32, hi: f32, geom: &Geom) -> Option<Polygon> {
    let (ymin, ymax) = tri
        .iter()
        .fold((f32::INFINITY, f32::NEG_INFINITY), |(a, b), p| {
            (a.min(p[1]), b.max(p[1]))
        });
    if !(ymax >= lo && ymin <= hi) {
        return None; // wholly outside the band (or NaN)
    }
    let mut poly = [[0.0f64; 3]; MAX_POLY];
    let mut n = 3;
    for (k, p) in tri.iter().enumerate() {
        poly[k] = [p[0] as f64, p[1] as f64, p[2] as f64];
    }
    if ymin < lo {
        n = clip(&mut poly, n, lo as f64, true);
    }
    if n > 0 && ymax > hi {
        n = clip(&mut poly, n, hi as f64, false);
    }
    if n == 0 {
        return None;
    }
    let mut out = Polygon {
        pts: [(0.0, 0.0); MAX_POLY],
        n,
    };
    for (q, p) in out.pts.iter_mut().zip(&poly[..n]) {
        *q = (
            (p[0] - geom.ox as f64) / geom.cell as f64,
            (p[2] - geom.oz as f64) / geom.cell as f64,
        );
    }
    Some(out)
}

/// A convex polygon in cell units (fixed capacity: no allocation per triangle).
#[derive(Clone, Copy, Debug)]
pub(super) struct Polygon {
    pts: [(f64, f64); MAX_POLY],
    n: usize,
}

impl Polygon {
    fn pts(&self) -> &[(f64, f64)] {
        &self.pts[..self.n]
    }

    fn bbox(&self) -> (f64, f64, f64, f64) {
        self.pts().iter().fold(
            (
                f64::INFINITY,
                f64::NEG_INFINITY,
                f64::INFINITY,
                f64::NEG_INFINITY,
            ),
            |(x0, x1, z0, z1), &(x, z)| (x0.min(x), x1.max(x), z0.min(z), z1.max(z)),
        )
    }

    /// Squared distance from (x, z) to the polygon (0 inside).
    fn dist2(&self, x: f64, z: f64) -> f64 {
        let p = self.pts();
        let mut best = f64::INFINITY;
        let (mut pos, mut neg) = (false, false);
        for k in 0..p.len() {
            let (a, b) = (p[k], p[(k + 1) % p.len()]);
            let (ex, ez) = (b.0 - a.0, b.1 - a.1);
            let (wx, wz) = (x - a.0, z - a.1);
            let l2 = ex * ex + ez * ez;
            let t = if l2 > 0.0 {
                ((wx * ex + wz * ez) / l2).clamp(0.0, 1.0)
            } else {
                0.0
            };
            let (dx, dz) = (wx - t * ex, wz - t * ez);
            best = best.min(dx * dx + dz * dz);
            let cross = ex * wz - ez * wx;
            pos |= cross > 0.0;
            neg |= cross < 0.0;
        }
        // Inside a proper polygon: every edge sees the point on one side. A
        // degenerate polygon (segment, point) gives zero or mixed signs, and
        // its edge distance is already exact.
        if pos != neg {
            0.0
        } else {
            best
        }
    }
}

/// Marks in `blocked` every cell the polygon touches.
pub(super) fn mark_polygon(poly: &Polygon, width: usize, height: usize, blocked: &mut [bool]) {
    mark_touched(poly.pts(), width, height, blocked);
}

/// Clears `free` for every cell whose centre lies closer than `rc` (cell
/// units) to the polygon: the exact disk dilation of the geometry itself,
/// which keeps obstacles from growing by the extra cell that dilating the
/// conservative rasterisation would add.
pub(super) fn mark_clearance(
    poly: &Polygon,
    rc: f64,
    width: usize,
    height: usize,
    free: &mut [bool],
) {
    let (x0, x1, z0, z1) = poly.bbox();
    // Centres (i + 0.5) within rc of the bbox.
    let lo = |v: f64| (v - rc - 0.5).ceil().max(0.0);
    let hi = |v: f64, n: usize| (v + rc - 0.5).floor().min(n as f64 - 1.0);
    let (i0, i1, j0, j1) = (lo(x0), hi(x1, width), lo(z0), hi(z1, height));
    if i0 > i1 || j0 > j1 {
        return;
    }
    let rc2 = rc * rc;
    for j in j0 as usize..=j1 as usize {
        for i in i0 as usize..=i1 as usize {
            let k = j * width + i;
            if free[k] && poly.dist2(i as f64 + 0.5, j as f64 + 0.5) < rc2 {
                free[k] = false;
            }
        }
    }
}

/// Sutherland–Hodgman against one horizontal plane: keeps `y >= h` when
/// `keep_above`, else `y <= h`. Returns the new vertex count.
fn clip(poly: &mut [[f64; 3]; MAX_POLY], n: usize, h: f64, keep_above: bool) -> usize {
    let inside = |p: &[f64; 3]| if keep_above { p[1] >= h } else { p[1] <= h };
    let mut out = [[0.0f64; 3]; MAX_POLY];
    let mut m = 0;
    for k in 0..n {
        let a = poly[k];
        let b = poly[(k + 1) % n];
        let (ia, ib) = (inside(&a), inside(&b));
        if ia {
            out[m] = a;
            m += 1;
        }
        if ia != ib {
            let t = (h - a[1]) / (b[1] - a[1]);
            out[m] = [a[0] + t * (b[0] - a[0]), h, a[2] + t * (b[2] - a[2])];
            m += 1;
        }
    }
    *poly = out;
    m
}

/// Marks every cell whose closed square overlaps the convex polygon `pts`
/// (cell units; possibly degenerate: a segment or a point).
fn mark_touched(pts: &[(f64, f64)], width: usize, height: usize, blocked: &mut [bool]) {
    let (mut x0, mut x1, mut z0, mut z1) = (
        f64::INFINITY,
        f64::NEG_INFINITY,
        f64::INFINITY,
        f64::NEG_INFINITY,
    );
    for &(x, z) in pts {
        x0 = x0.min(x);
        x1 = x1.max(x);
        z0 = z0.min(z);
        z1 = z1.max(z);
    }
    let clamp = |v: f64, n: usize| v.floor().clamp(0.0, n as f64 - 1.0) as usize;
    if x1 < -TOUCH_EPS
        || z1 < -TOUCH_EPS
        || x0 > width as f64 + TOUCH_EPS
        || z0 > height as f64 + TOUCH_EPS
    {
        return;
    }
    let (i0, i1) = (clamp(x0 - TOUCH_EPS, width), clamp(x1 + TOUCH_EPS, width));
    let (j0, j1) = (clamp(z0 - TOUCH_EPS, height), clamp(z1 + TOUCH_EPS, height));
    // Edge normals for the separating-axis test; the bounding box already
    // covers the two axis directions.
    let mut axes = [(0.0f64, 0.0f64, 0.0f64, 0.0f64); MAX_POLY];
    let mut na = 0;
    for k in 0..pts.len() {
        let (ax, az) = pts[k];
        let (bx, bz) = pts[(k + 1) % pts.len()];
        let (nx, nz) = (-(bz - az), bx - ax);
        let len = (nx * nx + nz * nz).sqrt();
        if len < 1e-12 {
            continue;
        }
        let (nx, nz) = (nx / len, nz / len);
        let (mut lo, mut hi) = (f64::INFINITY, f64::NEG_INFINITY);
        for &(x, z) in pts {
            let d = x * nx + z * nz;
            lo = lo.min(d);
            hi = hi.max(d);
        }
        axes[na] = (nx, nz, lo, hi);
        na += 1;
    }
    for j in j0..=j1 {
        for i in i0..=i1 {
            let (cx, cz) = (i as f64 + 0.5, j as f64 + 0.5);
            let overlaps = axes[..na].iter().all(|&(nx, nz, lo, hi)| {
                let c = cx * nx + cz * nz;
                let r = 0.5 * (nx.abs() + nz.abs());
                c + r >= lo - TOUCH_EPS && c - r <= hi + TOUCH_EPS
            });
            if overlaps {
                blocked[j * width + i] = true;
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn geom(w: usize, h: usize) -> Geom {
        Geom {
            ox: 0.0,
            oz: 0.0,
            cell: 0.1,
            width: w,
            height: h,
        }
    }

    fn rasterise_triangle(tri: [[f32; 3]; 3], lo: f32, hi: f32, g: &Geom, b: &mut [bool]) {
        if let Some(p) = clip_project(tri, lo, hi, g) {
            mark_polygon(&p, g.width, g.height, b);
        }
    }

    #[test]
    fn clearance_is_a_disk_around_the_geometry() {
        // A vertical triangle whose projection is the single point (5.5, 5.5)
        // (cell units): clearance of 2 cells.
        let g = Geom {
            cell: 0.25,
            ..geom(11, 11)
        }; // exact in binary
        let tri = [
            [1.375, 0.0, 1.375],
            [1.375, 2.0, 1.375],
            [1.375, 1.0, 1.375],
        ];
        let p = clip_project(tri, 0.1, 1.5, &g).unwrap();
        let mut free = vec![true; 121];
        mark_clearance(&p, 2.0, 11, 11, &mut free);
        let f = |i: usize, j: usize| free[j * 11 + i];
        for (i, j) in [(5, 5), (6, 6), (4, 5), (5, 6), (6, 4)] {
            assert!(!f(i, j), "({i}, {j}) is within 2 cells");
        }
        assert!(f(7, 5) && f(5, 3), "exactly 2 cells away is allowed");
        assert!(f(6, 7), "offset (1, 2) is 2.24 cells away");
        assert!(
            f(7, 7),
            "diagonal 2.83 cells away: free for a disk (a square stamp would block it)"
        );
    }

    #[test]
    fn clearance_of_a_wall_segment_is_exact() {
        // Vertical wall face along x = 0.52 (cell units 5.2), z in [0, 1].
        let g = geom(12, 12);
        let tri = [[0.52, 0.0, 0.0], [0.52, 2.0, 1.0], [0.52, 2.0, 0.0]];
        let p = clip_project(tri, 0.1, 1.5, &g).unwrap();
        let mut free = vec![true; 144];
        mark_clearance(&p, 2.0, 12, 12, &mut free);
        // Row j = 0 (z centre 0.05) lies where the clipped face is present.
        for (i, &f) in free.iter().take(12).enumerate() {
            let d = ((i as f64 + 0.5) - 5.2).abs();
            assert_eq!(f, d >= 2.0, "cell {i} at {d} cells");
        }
    }

    fn count(b: &[bool]) -> usize {
        b.iter().filter(|&&x| x).count()
    }

    #[test]
    fn tall_vertical_triangle_blocks_its_segment() {
        // No vertex inside the band [0.1, 1.5]; the triangle spans it.
        let g = geom(20, 20);
        let mut b = vec![false; 400];
        let tri = [[0.05, 0.0, 0.05], [1.95, 0.0, 1.95], [1.0, 3.0, 1.0]];
        rasterise_triangle(tri, 0.1, 1.5, &g, &mut b);
        // Every diagonal cell is crossed by the segment.
        for k in 1..19 {
            assert!(b[k * 20 + k], "diagonal cell {k} not blocked");
        }
        // Nothing far from the diagonal.
        for j in 0..20 {
            for i in 0..20 {
                if (i as i32 - j as i32).abs() > 1 {
                    assert!(!b[j * 20 + i], "cell ({i},{j}) off the segment blocked");
                }
            }
        }
    }

    #[test]
    fn triangles_outside_the_band_do_not_block() {
        let g = geom(10, 10);
        let mut b = vec![false; 100];
        // Floor at y = 0 and a ceiling at 2.7.
        rasterise_triangle(
            [[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]],
            0.1,
            1.5,
            &g,
            &mut b,
        );
        rasterise_triangle(
            [[0.0, 2.7, 0.0], [1.0, 2.7, 0.0], [0.0, 2.7, 1.0]],
            0.1,
            1.5,
            &g,
            &mut b,
        );
        assert_eq!(count(&b), 0);
        // A table top at 0.75 blocks its footprint (half the 10×10 block, plus the diagonal).
        rasterise_triangle(
            [[0.0, 0.75, 0.0], [1.0, 0.75, 0.0], [0.0, 0.75, 1.0]],
            0.1,
            1.5,
            &g,
            &mut b,
        );
        let n = count(&b);
        assert!((55..=65).contains(&n), "{n}");
    }

    #[test]
    fn clipping_keeps_only_the_band_footprint() {
        // A sloped triangle: its x-z footprint is x in [0, 2]; only x in
        // [0.5, 1.0] (y in [0.5, 1.0]) is in the band.
        let g = geom(20, 10);
        let mut b = vec![false; 200];
        let tri = [[0.0, 0.0, 0.0], [2.0, 2.0, 0.0], [0.0, 0.0, 0.95]];
        rasterise_triangle(tri, 0.5, 1.0, &g, &mut b);
        for j in 0..10 {
            for i in 0..20 {
                if b[j * 20 + i] {
                    assert!(
                        (4..=10).contains(&i),
                        "cell ({i},{j}) outside the band footprint"
                    );
                }
            }
        }
        assert!(b[7], "the footprint's cells are marked");
    }
}
