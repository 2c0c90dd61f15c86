//! Low-poly mesh builders (boxes, frusta, spheres) for the procedural houses.
//!
//! Every shape is emitted with counter-clockwise front faces and outward
//! normals. Boxes get 4 vertices per face so their normals stay flat; curved
//! surfaces share vertices along a ring so they shade smoothly. UVs are
//! planar world-space metres on box faces (what textured walls and floors
//! need) and zero on curved shapes (never textured).

use glam::{Vec2, Vec3};
use std::f32::consts::TAU;

/// An indexed triangle list with per-vertex normal and UV.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Mesh {
    pub positions: Vec<[f32; 3]>,
    pub normals: Vec<[f32; 3]>,
    pub uvs: Vec<[f32; 2]>,
    pub indices: Vec<u32>,
}

/// Box faces in `add_box_face` order: -x, +x, -y, +y, -z, +z.
pub const FACE_NEG_Y: usize = 2;
pub const FACE_POS_Y: usize = 3;

/// Rotates `v` about +Y by `k` quarter turns (right-handed: k = 1 maps +z to +x).
/// Exact (coordinate swaps), so rotated footprints stay on the same numbers.
pub fn rot_quarter(v: Vec3, k: u8) -> Vec3 {
    match k % 4 {
        0 => v,
        1 => Vec3::new(v.z, v.y, -v.x),
        2 => Vec3::new(-v.x, v.y, -v.z),
        _ => Vec3::new(-v.z, v.y, v.x),
    }
}

/// World-metre UVs by projecting onto the plane the face mostly lies in:
/// floors use (x, z), walls use (along-wall, -height) so images stand upright.
fn planar_uv(p: Vec3, n: Vec3) -> Vec2 {
    if n.y.abs() > 0.5 {
        Vec2::new(p.x, p.z)
    } else if n.x.abs() > 0.5 {
        Vec2::new(p.z, -p.y)
    } else {
        Vec2::new(p.x, -p.y)
    }
}

impl Mesh {
    pub fn new() -> Self {
        Self::default()
    }

    pub fn is_empty(&self) -> bool {
        self.indices.is_empty()
    }

    pub fn tri_count(&self) -> usize {
        self.indices.len() / 3
    }

    pub fn vertex_count(&self) -> usize {
        self.positions.len()
    }

    fn vertex(&mut self, p: Vec3, n: Vec3, uv: Vec2) -> u32 {
        let i = self.positions.len() as u32;
        self.positions.push(p.to_array());
        self.normals.push(n.to_array());
        self.uvs.push(uv.to_array());
        i
    }

    pub fn append(&mut self, other: &Mesh) {
        let base = self.positions.len() as u32;
        self.positions.extend_from_slice(&other.positions);
        self.normals.extend_from_slice(&other.normals);
        self.uvs.extend_from_slice(&other.uvs);
        self.indices.extend(other.indices.iter().map(|i| i + base));
    }

    /// (min, max) corners; zeros for an empty mesh.
    pub fn bounds(&self) -> (Vec3, Vec3) {
        if self.positions.is_empty() {
            return (Vec3::ZERO, Vec3::ZERO);
        }
        let mut lo = Vec3::splat(f32::INFINITY);
        let mut hi = Vec3::splat(f32::NEG_INFINITY);
        for p in &self.positions {
            lo = lo.min(Vec3::from(*p));
            hi = hi.max(Vec3::from(*p));
        }
        (lo, hi)
    }

    /// Applies a rigid map: `fp` to positions, `fnrm` to normals (UVs kept).
    pub fn mapped(&self, fp: impl Fn(Vec3) -> Vec3, fnrm: impl Fn(Vec3) -> Vec3) -> Mesh {
        Mesh {
            positions: self
                .positions
                .iter()
                .map(|p| fp(Vec3::from(*p)).to_array())
                .collect(),
            normals: self
                .normals
                .iter()
                .map(|n| fnrm(Vec3::from(*n)).to_array())
                .collect(),
            uvs: self.uvs.clone(),
            indices: self.indices.clone(),
        }
    }

    pub fn translated(&self, t: Vec3) -> Mesh {
        self.mapped(|p| p + t, |n| n)
    }

    /// Quarter-turn rotation about the local origin, then translation.
    pub fn placed(&self, k: u8, t: Vec3) -> Mesh {
        self.mapped(|p| rot_quarter(p, k) + t, |n| rot_quarter(n, k))
    }

    /// Reverses winding and normals (for the inside of open shells).
    pub fn flipped(&self) -> Mesh {
        let mut m = self.mapped(|p| p, |n| -n);
        for t in m.indices.chunks_mut(3) {
            t.swap(1, 2);
        }
        m
    }

    /// One face of the box [min, max]: `face` = 2 * axis + (0 for -, 1 for +).
    /// A face may be degenerate in its own axis (min == max): a quad.
    pub fn add_box_face(&mut self, min: Vec3, max: Vec3, face: usize) {
        let a = face / 2;
        let pos = face % 2 == 1;
        // (a, u, v) is a cyclic permutation of (x, y, z), so u x v = +a.
        let (u, v) = ((a + 1) % 3, (a + 2) % 3);
        let mut n = Vec3::ZERO;
        n[a] = if pos { 1.0 } else { -1.0 };
        let corner = |fu: bool, fv: bool| {
            let mut p = Vec3::ZERO;
            p[a] = if pos { max[a] } else { min[a] };
            p[u] = if fu { max[u] } else { min[u] };
            p[v] = if fv { max[v] } else { min[v] };
            p
        };
        let c = [
            corner(false, false),
            corner(true, false),
            corner(true, true),
            corner(false, true),
        ];
        let b = self.positions.len() as u32;
        for p in c {
            self.vertex(p, n, planar_uv(p, n));
        }
        if pos {
            self.indices
                .extend_from_slice(&[b, b + 1, b + 2, b, b + 2, b + 3]);
        } else {
            self.indices
                .extend_from_slice(&[b, b + 2, b + 1, b, b + 3, b + 2]);
        }
    }

    /// Axis-aligned box, 6 faces (12 triangles, 24 vertices).
    pub fn add_box(&mut self, min: Vec3, max: Vec3) {
        for f in 0..6 {
            self.add_box_face(min, max, f);
        }
    }

    /// Box given by its bottom centre and full size (furniture parts read better so).
    pub fn add_block(&mut self, bottom_centre: Vec3, size: Vec3) {
        let h = Vec3::new(size.x * 0.5, 0.0, size.z * 0.5);
        self.add_box(bottom_centre - h, bottom_centre + h + Vec3::Y * size.y);
    }

    /// Truncated cone from `p0` (radius `r0`) to `p1` (radius `r1`), `seg`
    /// sides, optional flat caps. Cap fans reuse the ring (seg - 2 triangles).
    #[allow(clippy::too_many_arguments)]
    pub fn add_frustum(
        &mut self,
        p0: Vec3,
        p1: Vec3,
        r0: f32,
        r1: f32,
        seg: usize,
        cap0: bool,
        cap1: bool,
    ) {
        let axis = p1 - p0;
        let len = axis.length();
        let d = axis / len;
        let helper = if d.y.abs() < 0.9 { Vec3::Y } else { Vec3::X };
        let e1 = helper.cross(d).normalize();
        let e2 = d.cross(e1); // e1 x e2 = d, so increasing angle turns CCW about d
        let slope = (r0 - r1) / len;
        let ring = |i: usize| {
            let t = TAU * (i % seg) as f32 / seg as f32;
            e1 * t.cos() + e2 * t.sin()
        };
        let b = self.positions.len() as u32;
        for i in 0..=seg {
            let dir = ring(i);
            let n = (dir + d * slope).normalize();
            self.vertex(p0 + dir * r0, n, Vec2::ZERO);
            self.vertex(p1 + dir * r1, n, Vec2::ZERO);
        }
        for i in 0..seg as u32 {
            let (b0, t0, b1, t1) = (b + 2 * i, b + 2 * i + 1, b + 2 * i + 2, b + 2 * i + 3);
            self.indices.extend_from_slice(&[b0, b1, t1, b0, t1, t0]);
        }
        for (cap, centre, r, n) in [(cap0, p0, r0, -d), (cap1, p1, r1, d)] {
            if !cap || r <= 0.0 {
                continue;
            }
            let c = self.positions.len() as u32;
            for i in 0..seg {
                self.vertex(centre + ring(i) * r, n, Vec2::ZERO);
            }
            for i in 1..seg as u32 - 1 {
                if n.dot(d) > 0.0 {
                    self.indices.extend_from_slice(&[c, c + i, c + i + 1]);
                } else {
                    self.indices.extend_from_slice(&[c, c + i + 1, c + i]);
                }
            }
        }
    }

    /// Vertical closed cylinder standing on `base`.
    pub fn add_cylinder(&mut self, base: Vec3, r: f32, h: f32, seg: usize) {
        self.add_frustum(base, base + Vec3::Y * h, r, r, seg, true, true);
    }

    /// UV sphere with `seg` longitudes and `rings` latitude bands.
    pub fn add_sphere(&mut self, c: Vec3, r: f32, seg: usize, rings: usize) {
        let b = self.positions.len() as u32;
        for i in 0..=rings {
            let phi = std::f32::consts::PI * i as f32 / rings as f32;
            for j in 0..=seg {
                let th = TAU * (j % seg) as f32 / seg as f32;
                let dir = Vec3::new(phi.sin() * th.cos(), phi.cos(), phi.sin() * th.sin());
                self.vertex(c + dir * r, dir, Vec2::ZERO);
            }
        }
        let w = seg as u32 + 1;
        for i in 0..rings as u32 {
            for j in 0..seg as u32 {
                let a = b + i * w + j;
                let (bb, cc, dd) = (a + w, a + w + 1, a + 1);
                // The pole rows would give zero-area triangles: skip them.
                if i != 0 {
                    self.indices.extend_from_slice(&[a, dd, cc]);
                }
                if i != rings as u32 - 1 {
                    self.indices.extend_from_slice(&[a, cc, bb]);
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Every triangle's geometric normal must agree with its vertex normals.
    fn assert_outward(m: &Mesh) {
        for t in m.indices.chunks(3) {
            let p: Vec<Vec3> = t
                .iter()
                .map(|&i| Vec3::from(m.positions[i as usize]))
                .collect();
            let gn = (p[1] - p[0]).cross(p[2] - p[0]);
            assert!(gn.length() > 1e-9, "degenerate triangle");
            let vn: Vec3 = t.iter().map(|&i| Vec3::from(m.normals[i as usize])).sum();
            assert!(gn.dot(vn) > 0.0, "triangle wound against its normals");
        }
    }

    #[test]
    fn box_is_12_flat_triangles_wound_outward() {
        let mut m = Mesh::new();
        m.add_box(Vec3::ZERO, Vec3::new(1.0, 2.0, 3.0));
        assert_eq!((m.tri_count(), m.vertex_count()), (12, 24));
        assert_outward(&m);
        assert_eq!(m.bounds(), (Vec3::ZERO, Vec3::new(1.0, 2.0, 3.0)));
    }

    #[test]
    fn frusta_spheres_and_flips_are_wound_consistently() {
        let mut m = Mesh::new();
        m.add_cylinder(Vec3::ZERO, 0.5, 1.0, 10);
        m.add_frustum(
            Vec3::ZERO,
            Vec3::new(1.0, 0.1, 0.2),
            0.2,
            0.05,
            10,
            true,
            true,
        );
        m.add_frustum(
            Vec3::ZERO,
            Vec3::new(0.0, -1.0, 0.0),
            0.3,
            0.1,
            8,
            true,
            true,
        );
        m.add_sphere(Vec3::ONE, 0.3, 10, 6);
        assert_outward(&m);
        assert_outward(&m.flipped());
        assert_outward(&m.placed(1, Vec3::X));
        let mut s = Mesh::new();
        s.add_sphere(Vec3::ZERO, 1.0, 10, 6);
        assert_eq!(s.tri_count(), 10 * 6 * 2 - 20);
    }

    #[test]
    fn quarter_turns_are_exact_and_right_handed() {
        assert_eq!(rot_quarter(Vec3::Z, 1), Vec3::X);
        assert_eq!(rot_quarter(Vec3::Z, 3), -Vec3::X);
        let v = Vec3::new(0.3, 1.0, -2.5);
        assert_eq!(rot_quarter(rot_quarter(v, 1), 3), v);
    }
}
