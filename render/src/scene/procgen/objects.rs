//! Furniture and the 12 target object categories as low-poly prototypes.
//!
//! A prototype is built in its own frame: footprint centred on the origin,
//! bottom at y = 0, front facing +z (backs go against walls). Each part
//! names its material; colours are sRGB and distinct per target category so
//! the categories can be told apart by colour as well as by shape.

use super::shapes::Mesh;
use glam::Vec3;
use rand::Rng;
use rand_chacha::ChaCha8Rng;

/// A named flat colour (sRGB 8-bit).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Mat {
    pub name: &'static str,
    pub srgb: [u8; 3],
}

const fn m(name: &'static str, srgb: [u8; 3]) -> Mat {
    Mat { name, srgb }
}

/// A flat area other objects may stand on (local frame until placed).
#[derive(Clone, Copy, Debug)]
pub struct Surface {
    pub x0: f32,
    pub z0: f32,
    pub x1: f32,
    pub z1: f32,
    pub y: f32,
    /// Free height above the surface.
    pub clearance: f32,
}

#[derive(Clone, Debug)]
pub struct Proto {
    pub category: &'static str,
    pub parts: Vec<(Mat, Mesh)>,
    /// Bounding-box size (x width, y height, z depth).
    pub size: Vec3,
    pub surfaces: Vec<Surface>,
}

impl Proto {
    /// Merges parts of the same material and recentres the bounding box
    /// footprint on the origin with its bottom at y = 0.
    fn new(category: &'static str, raw: Vec<(Mat, Mesh)>, surfaces: Vec<Surface>) -> Proto {
        let mut parts: Vec<(Mat, Mesh)> = Vec::new();
        for (mat, mesh) in raw {
            match parts.iter_mut().find(|(pm, _)| pm.name == mat.name) {
                Some((_, pm)) => pm.append(&mesh),
                None => parts.push((mat, mesh)),
            }
        }
        let (mut lo, mut hi) = (Vec3::splat(f32::INFINITY), Vec3::splat(f32::NEG_INFINITY));
        for (_, mesh) in &parts {
            let (a, b) = mesh.bounds();
            lo = lo.min(a);
            hi = hi.max(b);
        }
        let shift = Vec3::new(-(lo.x + hi.x) / 2.0, -lo.y, -(lo.z + hi.z) / 2.0);
        for (_, mesh) in &mut parts {
            *mesh = mesh.translated(shift);
        }
        let surfaces = surfaces
            .into_iter()
            .map(|s| Surface {
                x0: s.x0 + shift.x,
                x1: s.x1 + shift.x,
                z0: s.z0 + shift.z,
                z1: s.z1 + shift.z,
                y: s.y + shift.y,
                ..s
            })
            .collect();
        Proto {
            category,
            parts,
            size: hi - lo,
            surfaces,
        }
    }

    pub fn tri_count(&self) -> usize {
        self.parts.iter().map(|(_, m)| m.tri_count()).sum()
    }
}

fn block(c: Vec3, s: Vec3) -> Mesh {
    let mut mesh = Mesh::new();
    mesh.add_block(c, s);
    mesh
}

fn v(x: f32, y: f32, z: f32) -> Vec3 {
    Vec3::new(x, y, z)
}

// Furniture colours.
const WOOD: Mat = m("wood", [125, 85, 55]);
const WOOD_LIGHT: Mat = m("wood_light", [190, 150, 100]);
const WOOD_DARK: Mat = m("wood_dark", [80, 55, 40]);
const FABRIC: Mat = m("sofa_fabric", [80, 95, 140]);
const LINEN: Mat = m("bed_linen", [232, 230, 220]);

/// Four legs under a top of size (w, d) at height `h`.
fn legs(w: f32, d: f32, h: f32, t: f32) -> Mesh {
    let mut mesh = Mesh::new();
    for (sx, sz) in [(-1.0, -1.0), (1.0, -1.0), (1.0, 1.0), (-1.0, 1.0)] {
        mesh.add_block(
            v(sx * (w / 2.0 - t / 2.0), 0.0, sz * (d / 2.0 - t / 2.0)),
            v(t, h, t),
        );
    }
    mesh
}

pub fn table(rng: &mut ChaCha8Rng) -> Proto {
    let (w, d, h) = (rng.random_range(1.0..1.4), rng.random_range(0.6..0.8), 0.75);
    let top = block(v(0.0, h - 0.04, 0.0), v(w, 0.04, d));
    let surf = Surface {
        x0: -w / 2.0 + 0.03,
        z0: -d / 2.0 + 0.03,
        x1: w / 2.0 - 0.03,
        z1: d / 2.0 - 0.03,
        y: h,
        clearance: 1.0,
    };
    Proto::new(
        "Table",
        vec![(WOOD, top), (WOOD, legs(w, d, h - 0.04, 0.05))],
        vec![surf],
    )
}

pub fn chair(_rng: &mut ChaCha8Rng) -> Proto {
    let (s, h) = (0.45, 0.45);
    let mut mesh = legs(s, s, h - 0.04, 0.04);
    mesh.append(&block(v(0.0, h - 0.04, 0.0), v(s, 0.04, s)));
    mesh.append(&block(v(0.0, h, -s / 2.0 + 0.02), v(s, 0.45, 0.04)));
    Proto::new("Chair", vec![(WOOD_DARK, mesh)], vec![])
}

pub fn sofa(rng: &mut ChaCha8Rng) -> Proto {
    let (w, d) = (rng.random_range(1.6..2.1), 0.85);
    let mut mesh = block(v(0.0, 0.0, 0.1), v(w - 0.3, 0.42, d - 0.2));
    mesh.append(&block(v(0.0, 0.0, -d / 2.0 + 0.1), v(w, 0.85, 0.2)));
    for sx in [-1.0, 1.0] {
        mesh.append(&block(
            v(sx * (w / 2.0 - 0.075), 0.0, 0.1),
            v(0.15, 0.6, d - 0.2),
        ));
    }
    Proto::new("Sofa", vec![(FABRIC, mesh)], vec![])
}

pub fn bed(rng: &mut ChaCha8Rng) -> Proto {
    let w = if rng.random_bool(0.5) {
        0.95
    } else {
        rng.random_range(1.2..1.5)
    };
    let l = 2.0;
    let frame = block(v(0.0, 0.0, 0.03), v(w, 0.3, l - 0.06));
    let mattress = block(v(0.0, 0.3, 0.04), v(w - 0.06, 0.2, l - 0.14));
    let head = block(v(0.0, 0.0, -l / 2.0 + 0.03), v(w + 0.04, 1.0, 0.06));
    Proto::new(
        "Bed",
        vec![(WOOD_DARK, frame), (LINEN, mattress), (WOOD_DARK, head)],
        vec![],
    )
}

/// Open bookcase: two sides, top, back panel and three boards to stand things on.
pub fn shelf(rng: &mut ChaCha8Rng) -> Proto {
    let (w, d, h, t) = (rng.random_range(0.8..1.0), 0.38, 1.5, 0.02);
    let mut mesh = Mesh::new();
    for sx in [-1.0, 1.0] {
        mesh.append(&block(v(sx * (w / 2.0 - t / 2.0), 0.0, 0.0), v(t, h, d)));
    }
    mesh.append(&block(v(0.0, h - t, 0.0), v(w - 2.0 * t, t, d)));
    mesh.append(&block(
        v(0.0, 0.0, -d / 2.0 + 0.005),
        v(w - 2.0 * t, h - t, 0.01),
    ));
    let tops = [0.1, 0.55, 1.0];
    let mut surfaces = Vec::new();
    for (k, &y) in tops.iter().enumerate() {
        mesh.append(&block(v(0.0, y - t, 0.005), v(w - 2.0 * t, t, d - 0.01)));
        let ceiling = if k + 1 < tops.len() {
            tops[k + 1] - t
        } else {
            h - t
        };
        surfaces.push(Surface {
            x0: -w / 2.0 + t + 0.01,
            z0: -d / 2.0 + 0.02,
            x1: w / 2.0 - t - 0.01,
            z1: d / 2.0 - 0.01,
            y,
            clearance: ceiling - y - 0.02,
        });
    }
    Proto::new("Shelf", vec![(WOOD_LIGHT, mesh)], surfaces)
}

/// The 12 target categories.
pub const TARGETS: [&str; 12] = [
    "AlarmClock",
    "Apple",
    "BaseballBat",
    "BasketBall",
    "Bowl",
    "GarbageCan",
    "HousePlant",
    "Laptop",
    "Mug",
    "SprayBottle",
    "Television",
    "Vase",
];

/// Targets that stand on tables or shelves (the rest go on the floor).
pub fn is_small(category: &str) -> bool {
    matches!(
        category,
        "AlarmClock" | "Apple" | "Bowl" | "Laptop" | "Mug" | "SprayBottle" | "Vase"
    )
}

const SEG: usize = 10;

/// Builds one instance of target `category` (one of `TARGETS`).
pub fn target(category: &'static str, rng: &mut ChaCha8Rng) -> Proto {
    let mut parts: Vec<(Mat, Mesh)> = Vec::new();
    let mut add = |mat: Mat, f: &dyn Fn(&mut Mesh)| {
        let mut mesh = Mesh::new();
        f(&mut mesh);
        parts.push((mat, mesh));
    };
    match category {
        "AlarmClock" => {
            add(m("alarmclock_body", [0, 150, 160]), &|x| {
                x.add_block(v(0.0, 0.0, 0.0), v(0.14, 0.11, 0.06))
            });
            add(m("alarmclock_face", [250, 250, 240]), &|x| {
                x.add_frustum(
                    v(0.0, 0.055, 0.03),
                    v(0.0, 0.055, 0.036),
                    0.042,
                    0.042,
                    SEG,
                    false,
                    true,
                )
            });
        }
        "Apple" => {
            let r = rng.random_range(0.038..0.045);
            add(m("apple", [200, 20, 30]), &|x| {
                x.add_sphere(v(0.0, r, 0.0), r, 8, 6)
            });
            add(m("apple_stem", [90, 60, 20]), &|x| {
                x.add_block(v(0.0, 2.0 * r - 0.005, 0.0), v(0.006, 0.02, 0.006))
            });
        }
        "BaseballBat" => {
            // Lying along x; centres at their own radius so the bat rests on the floor.
            let (r0, r1, l) = (0.034, 0.014, 0.84);
            add(m("baseballbat", [225, 195, 130]), &|x| {
                x.add_frustum(v(0.0, r0, 0.0), v(l, r1, 0.0), r0, r1, SEG, true, true);
                // Knob at the handle (thin) end.
                x.add_frustum(
                    v(l - 0.002, 0.02, 0.0),
                    v(l + 0.015, 0.02, 0.0),
                    0.02,
                    0.02,
                    SEG,
                    true,
                    true,
                );
            });
        }
        "BasketBall" => {
            add(m("basketball", [230, 110, 20]), &|x| {
                x.add_sphere(v(0.0, 0.12, 0.0), 0.12, 12, 8)
            });
        }
        "Bowl" => {
            // Open shell: outer wall + outer bottom, and inner wall + inner bottom facing in.
            let (rb, rt, h) = (0.055, 0.095, 0.06);
            add(m("bowl", [150, 90, 200]), &|x| {
                x.add_frustum(v(0.0, 0.0, 0.0), v(0.0, h, 0.0), rb, rt, SEG, true, false);
                let mut inner = Mesh::new();
                inner.add_frustum(
                    v(0.0, 0.008, 0.0),
                    v(0.0, h, 0.0),
                    rb - 0.006,
                    rt - 0.006,
                    SEG,
                    true,
                    false,
                );
                x.append(&inner.flipped());
            });
        }
        "GarbageCan" => {
            add(m("garbagecan", [120, 120, 125]), &|x| {
                x.add_frustum(
                    v(0.0, 0.0, 0.0),
                    v(0.0, 0.57, 0.0),
                    0.14,
                    0.155,
                    SEG,
                    true,
                    true,
                )
            });
            add(m("garbagecan_lid", [70, 70, 75]), &|x| {
                x.add_cylinder(v(0.0, 0.57, 0.0), 0.165, 0.03, SEG)
            });
        }
        "HousePlant" => {
            let h = rng.random_range(0.25..0.32);
            add(m("houseplant_pot", [180, 80, 50]), &|x| {
                x.add_frustum(
                    v(0.0, 0.0, 0.0),
                    v(0.0, h, 0.0),
                    0.11,
                    0.15,
                    SEG,
                    true,
                    true,
                )
            });
            add(m("houseplant_leaves", [40, 150, 50]), &|x| {
                x.add_sphere(v(0.0, h + 0.2, 0.0), 0.2, 10, 6);
                x.add_frustum(
                    v(0.0, h + 0.3, 0.0),
                    v(0.0, h + 0.65, 0.0),
                    0.12,
                    0.0,
                    8,
                    true,
                    false,
                );
            });
        }
        "Laptop" => {
            let (w, d) = (0.34, 0.24);
            add(m("laptop", [170, 175, 185]), &|x| {
                x.add_block(v(0.0, 0.0, 0.0), v(w, 0.02, d));
                // Lid hinged at the back edge, opened 105 degrees (tilted 15 back).
                let mut lid = Mesh::new();
                lid.add_block(v(0.0, 0.0, -0.006), v(w, 0.22, 0.012));
                let rot = glam::Mat3::from_rotation_x(-15f32.to_radians());
                let hinge = v(0.0, 0.02, -d / 2.0 + 0.006);
                x.append(&lid.mapped(|p| rot * p + hinge, |n| rot * n));
            });
            add(m("laptop_screen", [30, 50, 90]), &|x| {
                let mut scr = Mesh::new();
                scr.add_block(v(0.0, 0.015, 0.006), v(w - 0.03, 0.19, 0.002));
                let rot = glam::Mat3::from_rotation_x(-15f32.to_radians());
                let hinge = v(0.0, 0.02, -d / 2.0 + 0.006);
                x.append(&scr.mapped(|p| rot * p + hinge, |n| rot * n));
            });
        }
        "Mug" => {
            add(m("mug", [240, 210, 40]), &|x| {
                x.add_cylinder(v(0.0, 0.0, 0.0), 0.042, 0.1, SEG);
                x.add_block(v(0.05, 0.025, 0.0), v(0.018, 0.055, 0.014));
            });
        }
        "SprayBottle" => {
            add(m("spraybottle", [60, 170, 230]), &|x| {
                x.add_cylinder(v(0.0, 0.0, 0.0), 0.04, 0.17, SEG)
            });
            add(m("spraybottle_head", [245, 245, 245]), &|x| {
                x.add_cylinder(v(0.0, 0.17, 0.0), 0.016, 0.035, 8);
                x.add_block(v(0.0, 0.205, 0.012), v(0.028, 0.035, 0.06));
            });
        }
        "Television" => {
            let w = rng.random_range(0.9..1.2);
            add(m("television", [20, 20, 24]), &|x| {
                x.add_block(v(0.0, 0.45, 0.0), v(w, w * 0.58, 0.05))
            });
            add(m("television_stand", [75, 75, 80]), &|x| {
                x.add_block(v(0.0, 0.0, 0.0), v(0.4, 0.03, 0.25));
                x.add_block(v(0.0, 0.03, -0.01), v(0.06, 0.43, 0.03));
            });
        }
        "Vase" => {
            add(m("vase", [220, 60, 140]), &|x| {
                x.add_frustum(
                    v(0.0, 0.0, 0.0),
                    v(0.0, 0.15, 0.0),
                    0.055,
                    0.08,
                    SEG,
                    true,
                    false,
                );
                x.add_frustum(
                    v(0.0, 0.15, 0.0),
                    v(0.0, 0.25, 0.0),
                    0.08,
                    0.04,
                    SEG,
                    false,
                    false,
                );
                x.add_frustum(
                    v(0.0, 0.25, 0.0),
                    v(0.0, 0.33, 0.0),
                    0.04,
                    0.05,
                    SEG,
                    false,
                    true,
                );
            });
        }
        other => panic!("unknown target category {other}"),
    }
    Proto::new(category, parts, vec![])
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    #[test]
    fn prototypes_are_grounded_centred_and_sized_sensibly() {
        let mut rng = ChaCha8Rng::seed_from_u64(5);
        let mut all: Vec<Proto> = TARGETS.iter().map(|c| target(c, &mut rng)).collect();
        all.extend([
            table(&mut rng),
            chair(&mut rng),
            sofa(&mut rng),
            bed(&mut rng),
            shelf(&mut rng),
        ]);
        for p in &all {
            let (mut lo, mut hi) = (Vec3::splat(f32::INFINITY), Vec3::splat(f32::NEG_INFINITY));
            for (_, mesh) in &p.parts {
                let (a, b) = mesh.bounds();
                lo = lo.min(a);
                hi = hi.max(b);
            }
            assert!(lo.y.abs() < 1e-5, "{} not on the ground", p.category);
            assert!((lo.x + hi.x).abs() < 1e-5 && (lo.z + hi.z).abs() < 1e-5);
            assert!(
                p.size.max_element() < 2.2 && p.tri_count() <= 200,
                "{}: {:?} {}",
                p.category,
                p.size,
                p.tri_count()
            );
            if is_small(p.category) {
                assert!(
                    p.size.y <= 0.4 && p.size.x.max(p.size.z) <= 0.36,
                    "{} too big",
                    p.category
                );
            }
        }
        let ball = target("BasketBall", &mut rng);
        assert!((ball.size.x - 0.24).abs() < 0.01);
    }
}
