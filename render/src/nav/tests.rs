//! Scene-level navigation tests: hand-built box layouts with hand-computed
//! shortest paths, failure cases, and procedural houses (with timings).

use super::*;
use crate::scene::{Aabb, Instance, Scene, Vertex};
use std::time::Instant;

const R: f32 = 0.2;

/// A scene made of axis-aligned boxes (12 triangles each), one instance per box.
fn boxes(name: &str, bxs: &[([f32; 3], [f32; 3])]) -> Scene {
    let mut vertices = Vec::new();
    let mut indices = Vec::new();
    let mut instances = Vec::new();
    let mut bounds = Aabb::EMPTY;
    for (n, &(lo, hi)) in bxs.iter().enumerate() {
        let base = vertices.len() as u32;
        for c in 0..8 {
            let p = [
                if c & 1 == 0 { lo[0] } else { hi[0] },
                if c & 2 == 0 { lo[1] } else { hi[1] },
                if c & 4 == 0 { lo[2] } else { hi[2] },
            ];
            bounds.grow(p);
            vertices.push(vertex(p, n as u32 + 1));
        }
        // Two triangles per face, corners indexed by the bit pattern above.
        const FACES: [[u32; 4]; 6] = [
            [0, 2, 6, 4],
            [1, 5, 7, 3],
            [0, 4, 5, 1],
            [2, 3, 7, 6],
            [0, 1, 3, 2],
            [4, 6, 7, 5],
        ];
        for f in FACES {
            indices.extend([f[0], f[1], f[2], f[0], f[2], f[3]].map(|i| base + i));
        }
        let mut aabb = Aabb::EMPTY;
        aabb.grow(lo);
        aabb.grow(hi);
        instances.push(Instance {
            id: n as u32 + 1,
            category: "Wall".into(),
            name: format!("Wall_{n}"),
            node: n,
            triangles: 12,
            aabb,
        });
    }
    Scene {
        path: format!("{name}.glb").into(),
        vertices,
        indices,
        draws: Vec::new(),
        textures: Vec::new(),
        instances,
        bounds,
        extras: None,
    }
}

fn vertex(position: [f32; 3], instance: u32) -> Vertex {
    Vertex {
        position,
        normal: [0.0, 1.0, 0.0],
        uv: [0.0; 2],
        color: [1.0; 4],
        instance,
        flags: 0,
    }
}

/// A wall box from (x0, z0) to (x1, z1), 2.5 m tall.
fn wall(x0: f32, z0: f32, x1: f32, z1: f32) -> ([f32; 3], [f32; 3]) {
    ([x0, 0.0, z0], [x1, 2.5, z1])
}

/// Walls 0.1 thick around the rectangle [x0, x1] × [z0, z1] (inner faces on it).
fn enclosure(x0: f32, z0: f32, x1: f32, z1: f32) -> Vec<([f32; 3], [f32; 3])> {
    vec![
        wall(x0 - 0.1, z0 - 0.1, x1 + 0.1, z0),
        wall(x0 - 0.1, z1, x1 + 0.1, z1 + 0.1),
        wall(x0 - 0.1, z0, x0, z1),
        wall(x1, z0, x1 + 0.1, z1),
    ]
}

fn grid(scene: &Scene) -> NavGrid {
    NavGrid::from_scene(scene, &NavConfig::default()).unwrap()
}

fn dist(a: (f32, f32), b: (f32, f32)) -> f32 {
    (a.0 - b.0).hypot(a.1 - b.1)
}

/// Shortest length from a to b around a disk (radius r, centre c) that the
/// straight segment would cut, wrapping on the side through unit direction `side`.
fn around_disk(a: (f32, f32), b: (f32, f32), c: (f32, f32), r: f32, side: (f32, f32)) -> f32 {
    let ang = |p: (f32, f32)| (p.1 - c.1).atan2(p.0 - c.0);
    let (da, db) = (dist(a, c), dist(b, c));
    // Angle from ca to cb measured through `side`.
    let norm = |t: f32| t.rem_euclid(std::f32::consts::TAU);
    let (ta, tb, ts) = (ang(a), ang(b), side.1.atan2(side.0));
    let ccw = norm(tb - ta);
    let theta = if norm(ts - ta) < ccw {
        ccw
    } else {
        std::f32::consts::TAU - ccw
    };
    let arc = theta - (r / da).acos() - (r / db).acos();
    assert!(arc > 0.0, "segment does not touch the disk");
    (da * da - r * r).sqrt() + (db * db - r * r).sqrt() + r * arc
}

fn rel_err(got: f32, want: f32) -> f32 {
    (got / want - 1.0).abs()
}

/// L-shaped corridor, arms 2 m wide: x in [0, 6] × z in [0, 2], and
/// x in [4, 6] × z in [0, 6]; the inner corner is at (4, 2).
fn l_corridor() -> Scene {
    boxes(
        "l_corridor",
        &[
            wall(-0.1, -0.1, 6.1, 0.0),
            wall(6.0, -0.1, 6.1, 6.1),
            wall(3.9, 6.0, 6.1, 6.1),
            wall(-0.1, -0.1, 0.0, 2.1),
            // The inside of the L is solid, so the corridor is the one free area.
            wall(-0.1, 2.0, 4.0, 6.1),
        ],
    )
}

#[test]
fn l_corridor_geodesic_matches_the_hand_computed_rope() {
    let g = grid(&l_corridor());
    // Both legs run at ~28° to the grid axes, where an 8-connected grid is
    // ~7.7% long.
    let (a, b) = ((1.0, 0.4), (5.6, 5.0));
    let want = around_disk(a, b, (4.0, 2.0), R, (1.0, -1.0));
    let f = g.geodesic_to_point(b.0, b.1).unwrap();
    let got = f.at(a.0, a.1);
    let e = rel_err(got, want);
    println!(
        "L corridor: geodesic {got:.4} m, hand-computed {want:.4} m, error {:.2}%",
        e * 100.0
    );
    assert!(e < 0.02, "geodesic {got} vs {want}");
    assert!(got > dist(a, b) * 1.05, "the corner must be walked around");
    // Symmetric from the other end.
    let back = g.geodesic_to_point(a.0, a.1).unwrap().at(b.0, b.1);
    assert!(rel_err(back, want) < 0.02, "{back} vs {want}");

    // at() at the goal is ~0; near it, about the straight distance.
    assert!(f.at(b.0, b.1) < 1e-4, "{}", f.at(b.0, b.1));
    assert!((f.at(b.0 - 0.03, b.1) - 0.03).abs() < 0.01);

    // The path is a few corner points, as long as at() says.
    let path = f.path_from(a.0, a.1).unwrap();
    let len = path_length(&path);
    println!("L corridor path: {} points, {len:.4} m", path.len());
    assert!(path.len() <= 8, "{path:?}");
    assert_eq!(path[0], a);
    assert_eq!(*path.last().unwrap(), b);
    assert!(rel_err(len, got) < 0.02, "path {len} vs at {got}");
    for w in path.windows(2) {
        assert!(g.is_navigable(w[0].0, w[0].1));
    }
}

#[test]
fn room_with_one_door_goes_through_the_door() {
    // Room [0, 4]² (walls 0.1 thick inside it) with a 1 m door in the top
    // wall at x in [2, 3], inside an enclosure [-3, 7] × [-3, 8].
    let mut bx = enclosure(-3.0, -3.0, 7.0, 8.0);
    bx.extend([
        wall(0.0, 0.0, 0.1, 4.0),
        wall(3.9, 0.0, 4.0, 4.0),
        wall(0.0, 0.0, 4.0, 0.1),
        wall(0.0, 3.9, 2.0, 4.0),
        wall(3.0, 3.9, 4.0, 4.0),
    ]);
    let g = grid(&boxes("room_door", &bx));
    let (a, b) = ((0.8, 1.0), (0.5, 6.5));
    // Two segments via the dilated jamb end (2 + r, wall centreline).
    let j = (2.0 + R, 3.95);
    let want = dist(a, j) + dist(j, b);
    let f = g.geodesic_to_point(b.0, b.1).unwrap();
    let got = f.at(a.0, a.1);
    let e = rel_err(got, want);
    println!(
        "door: geodesic {got:.4} m, hand-computed {want:.4} m, error {:.2}%",
        e * 100.0
    );
    assert!(e < 0.02, "geodesic {got} vs {want}");
    let path = f.path_from(a.0, a.1).unwrap();
    assert!(rel_err(path_length(&path), got) < 0.02);
    // The path crosses the wall line inside the doorway.
    let crossing = path
        .windows(2)
        .find(|w| (w[0].1 - 3.95) * (w[1].1 - 3.95) <= 0.0)
        .unwrap();
    let t = (3.95 - crossing[0].1) / (crossing[1].1 - crossing[0].1);
    let x = crossing[0].0 + t * (crossing[1].0 - crossing[0].0);
    assert!(
        (2.0 + R - 0.06..=3.0 - R).contains(&x),
        "crosses the wall at x = {x}"
    );
}

#[test]
fn sealed_room_is_reported_unreachable() {
    let mut bx = enclosure(0.0, 0.0, 8.0, 8.0);
    bx.extend(enclosure(3.0, 3.0, 5.0, 5.0));
    let g = grid(&boxes("sealed", &bx));
    let inside = (4.0, 4.0);
    assert!(
        g.is_free(inside.0, inside.1),
        "the room's inside is free space"
    );
    assert!(
        !g.is_navigable(inside.0, inside.1),
        "but cut off from the main area"
    );
    assert!(matches!(
        g.geodesic_to_point(inside.0, inside.1),
        Err(NavError::NotNavigable { .. })
    ));
    let f = g.geodesic_to_point(1.0, 1.0).unwrap();
    assert_eq!(f.at(inside.0, inside.1), f32::INFINITY);
    assert!(!f.reachable(inside.0, inside.1));
    assert!(f.path_from(inside.0, inside.1).is_none());
    let e = f.distance(inside.0, inside.1).unwrap_err();
    assert!(matches!(e, NavError::Unreachable { .. }));
    assert!(e.to_string().contains("(4, 4)"), "{e}");
    assert!(f.reachable(7.0, 7.0));
    // A region goal only inside the sealed room is no goal at all.
    let k = g.cell_of(inside.0, inside.1).unwrap();
    assert!(g.geodesic_to_cells(&[k]).is_err());
    assert!(g.geodesic_to_cells(&[]).is_err());
    // Off the grid is unreachable too, not a panic.
    assert_eq!(f.at(-50.0, 3.0), f32::INFINITY);
}

#[test]
fn no_free_space_names_the_scene() {
    // Triangles have no inside: a box is its faces, so a column too thin
    // to stand in (0.35 m) leaves no free cell, inside or around it.
    let scene = boxes("solid_block", &[([0.0, 0.0, 0.0], [0.35, 2.0, 0.35])]);
    let e = NavGrid::from_scene(&scene, &NavConfig::default()).unwrap_err();
    assert!(matches!(e, NavError::NoFreeSpace { .. }), "{e:?}");
    assert!(e.to_string().contains("solid_block.glb"), "{e}");
    let empty = boxes("empty", &[]);
    assert!(matches!(
        NavGrid::from_scene(&empty, &NavConfig::default()),
        Err(NavError::NoFreeSpace { .. })
    ));
    let bad = NavConfig {
        cell: -1.0,
        ..NavConfig::default()
    };
    let e = NavGrid::from_scene(&l_corridor(), &bad).unwrap_err();
    assert!(e.to_string().contains("cell"), "{e}");
}

#[test]
fn thin_wall_blocks_and_dilation_keeps_the_radius() {
    let mut bx = enclosure(0.0, 0.0, 6.0, 4.0);
    bx.push(wall(2.95, 0.0, 3.05, 4.0));
    let g = grid(&boxes("thin_wall", &bx));
    assert!(
        g.is_free(1.5, 2.0) && g.is_free(4.5, 2.0),
        "both sides are free"
    );
    let nav = g.navigable_cells();
    let left = nav
        .iter()
        .filter(|&&k| g.cell_center(k as usize).0 < 3.0)
        .count();
    assert!(
        left == 0 || left == nav.len(),
        "navigable area spans the wall"
    );
    // Distances from the wall face at x = 3.05.
    assert!(
        !g.is_free(3.05 + 0.15, 2.0),
        "0.15 m from the wall is too close"
    );
    assert!(!g.is_free(2.95 - 0.15, 2.0));
    assert!(g.is_free(3.05 + 0.3, 2.0), "0.3 m from the wall is free");
    assert!(g.is_free(2.95 - 0.3, 2.0));
    // Every free cell centre keeps the radius from the wall box.
    let (w, h) = g.dims();
    for k in 0..w * h {
        if g.is_free_cell(k) {
            let (x, z) = g.cell_center(k);
            let dx = (2.95 - x).max(x - 3.05).max(0.0);
            assert!(
                dx >= R - 1e-4,
                "free cell at ({x}, {z}) is {dx} m from the wall"
            );
        }
    }
    // The side that is not navigable cannot be reached.
    let (src, other) = if left > 0 {
        ((1.5, 2.0), (4.5, 2.0))
    } else {
        ((4.5, 2.0), (1.5, 2.0))
    };
    assert!(!g
        .geodesic_to_point(src.0, src.1)
        .unwrap()
        .reachable(other.0, other.1));
}

#[test]
fn zero_thickness_diagonal_wall_blocks() {
    // One vertical quad (2 triangles) corner to corner: its x-z projection
    // is a segment.
    let mut s = boxes("diagonal", &enclosure(0.0, 0.0, 6.0, 4.0));
    let base = s.vertices.len() as u32;
    for p in [
        [-0.1, 0.0, -0.1],
        [6.1, 0.0, 4.1],
        [6.1, 2.5, 4.1],
        [-0.1, 2.5, -0.1],
    ] {
        s.vertices.push(vertex(p, 9));
    }
    s.indices.extend([0, 1, 2, 0, 2, 3].map(|i| base + i));
    let g = grid(&s);
    let side = |(x, z): (f32, f32)| (6.2 * (z + 0.1) - 4.2 * (x + 0.1)).signum();
    let nav = g.navigable_cells();
    let first = side(g.cell_center(nav[0] as usize));
    assert!(nav
        .iter()
        .all(|&k| side(g.cell_center(k as usize)) == first));
    assert!(
        g.is_free(1.0, 3.0) && g.is_free(5.0, 1.0),
        "both halves are free"
    );
}

#[test]
fn goal_regions_and_the_top_down_map() {
    let g = grid(&l_corridor());
    // A 0.2 m box in the corridor: cells within 0.5 m of it.
    let cells = g.cells_within((2.0, 0.9), (2.2, 1.1), 0.5);
    assert!(!cells.is_empty());
    assert!(cells.windows(2).all(|w| w[0] < w[1]), "sorted");
    for &k in &cells {
        let (x, z) = g.cell_center(k);
        let dx = (2.0 - x).max(x - 2.2).max(0.0);
        let dz = (0.9 - z).max(z - 1.1).max(0.0);
        assert!(dx.hypot(dz) <= 0.5 + 1e-5 && g.is_navigable_cell(k));
    }
    // About the area of a rounded rectangle: 0.2² + 4·0.2·0.5 + π·0.5².
    let area = cells.len() as f32 * 0.05 * 0.05;
    assert!(
        (area / (0.04 + 0.4 + std::f32::consts::PI * 0.25) - 1.0).abs() < 0.1,
        "{area}"
    );
    let f = g.geodesic_to_cells(&cells).unwrap();
    assert!(f.at(2.1, 1.0) < 0.05);
    assert!(
        rel_err(f.at(0.5, 1.0), 2.0 - 0.5 - 0.5) < 0.05,
        "{}",
        f.at(0.5, 1.0)
    );

    let img = g.top_down(2);
    let (w, h) = g.dims();
    assert_eq!((img.width(), img.height()), (2 * w as u32, 2 * h as u32));
    let (px, py) = g.to_pixel(1.0, 1.0, 2);
    let light = img.get_pixel(px as u32, py as u32).0;
    let (qx, qy) = g.to_pixel(2.0, 2.05, 2);
    let dark = img.get_pixel(qx as u32, qy as u32).0;
    assert!(light[0] > 200 && dark[0] < 60, "{light:?} {dark:?}");
    // Row 0 is min z: the corridor's (x = 5, z = 5) arm is near the bottom.
    let (_, py) = g.to_pixel(5.0, 5.0, 2);
    assert!(py > img.height() as f32 * 0.7);
}

#[test]
fn fields_are_deterministic() {
    let g = grid(&l_corridor());
    let a = g.geodesic_to_point(5.0, 5.0).unwrap();
    let b = g.geodesic_to_point(5.0, 5.0).unwrap();
    for k in 0..g.dims().0 * g.dims().1 {
        assert_eq!(a.cell_distance(k).to_bits(), b.cell_distance(k).to_bits());
    }
    assert_eq!(a.path_from(1.0, 1.0), b.path_from(1.0, 1.0));
}

/// The exploring teacher's shortcuts agree with full fields: the nearest
/// cell found by the early-stopping search is the full field's argmin, and
/// a bounded field equals the full one out to its limit and is unreachable
/// beyond.
#[test]
fn nearest_cells_and_bounded_fields_agree_with_full_fields() {
    let g = grid(&l_corridor());
    let (x, z) = (1.0, 1.0);
    let full = g.geodesic_to_point(x, z).unwrap();
    // "Wanted": cells far along the corridor, beyond 3 m.
    let far = |k: usize| full.cell_distance(k) > 3.0 && g.is_navigable_cell(k);
    let (cell, d) = g.nearest_cell(x, z, far).unwrap().unwrap();
    let best = (0..g.dims().0 * g.dims().1)
        .filter(|&k| far(k))
        .map(|k| (full.cell_distance(k), k))
        .min_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)))
        .unwrap();
    assert_eq!((d.to_bits(), cell), (best.0.to_bits(), best.1));
    assert!(g.nearest_cell(x, z, |_| false).unwrap().is_none());

    let whole = g.geodesic_to_cells(&[cell]).unwrap();
    let near = g.geodesic_to_cells_within(&[cell], 2.0).unwrap();
    let (mut inside, mut outside) = (0, 0);
    for k in 0..g.dims().0 * g.dims().1 {
        let w = whole.cell_distance(k);
        if w <= 2.0 {
            assert_eq!(near.cell_distance(k).to_bits(), w.to_bits(), "cell {k}");
            inside += 1;
        } else {
            assert_eq!(near.cell_distance(k), f32::INFINITY, "cell {k}");
            outside += w.is_finite() as usize;
        }
    }
    assert!(
        inside > 100 && outside > 100,
        "{inside} cells inside, {outside} outside"
    );
}

/// Rooms of a procedural house as (min, max) x-z rectangles.
fn rooms_of(scene: &Scene) -> Vec<((f32, f32), (f32, f32))> {
    let rooms = scene.extras.as_ref().unwrap()["rooms"].as_array().unwrap();
    let p = |v: &serde_json::Value| (v[0].as_f64().unwrap() as f32, v[1].as_f64().unwrap() as f32);
    rooms.iter().map(|r| (p(&r["min"]), p(&r["max"]))).collect()
}

#[test]
fn procedural_houses_connect_all_rooms() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = NavConfig::default();
    for seed in 0..6u64 {
        let bytes = crate::scene::procgen::generate_house(seed, &Default::default()).unwrap();
        let path = dir.path().join(format!("house_{seed}.glb"));
        std::fs::write(&path, bytes).unwrap();
        let scene = crate::scene::load_scene(&path).unwrap();

        let t0 = Instant::now();
        let g = NavGrid::from_scene(&scene, &cfg).unwrap();
        let t_grid = t0.elapsed();

        // One navigable point per room: its centre, else the navigable
        // cell nearest it inside the room (furniture may stand there).
        let mut points = Vec::new();
        for ((x0, z0), (x1, z1)) in rooms_of(&scene) {
            let c = ((x0 + x1) / 2.0, (z0 + z1) / 2.0);
            let p = if g.is_navigable(c.0, c.1) {
                c
            } else {
                g.navigable_cells()
                    .iter()
                    .map(|&k| g.cell_center(k as usize))
                    .filter(|&(x, z)| x > x0 && x < x1 && z > z0 && z < z1)
                    .min_by(|a, b| dist(*a, c).total_cmp(&dist(*b, c)))
                    .unwrap_or_else(|| panic!("seed {seed}: room at {c:?} has no navigable cell"))
            };
            points.push(p);
        }
        let t1 = Instant::now();
        let f = g.geodesic_to_point(points[0].0, points[0].1).unwrap();
        let t_field = t1.elapsed();
        for (r, p) in points.iter().enumerate() {
            let d = f.at(p.0, p.1);
            assert!(
                d.is_finite(),
                "seed {seed}: room {r} at {p:?} unreachable from room 0"
            );
            assert!(d >= dist(points[0], *p) * 0.999);
            let path = f.path_from(p.0, p.1).unwrap();
            assert!(rel_err(path_length(&path).max(1e-3), d.max(1e-3)) < 0.02);
        }

        // at() throughput over navigable points.
        let nav = g.navigable_cells();
        let pts: Vec<(f32, f32)> = (0..4096)
            .map(|i| {
                let (x, z) = g.cell_center(nav[(i * 7919) % nav.len()] as usize);
                (x + 0.013, z - 0.007)
            })
            .collect();
        let t2 = Instant::now();
        let mut sum = 0.0f64;
        let calls = if cfg!(debug_assertions) {
            100_000
        } else {
            1_000_000
        };
        for i in 0..calls {
            let p = pts[i % pts.len()];
            sum += f.at(p.0, p.1) as f64;
        }
        let per_s = calls as f64 / t2.elapsed().as_secs_f64();
        let (w, h) = g.dims();
        println!(
            "house {seed}: {} rooms, {w}×{h} cells ({} navigable), {} triangles: grid {:.1} ms, field {:.1} ms, at() {:.1} M calls/s (checksum {sum:.0})",
            points.len(),
            nav.len(),
            scene.triangle_count(),
            t_grid.as_secs_f64() * 1e3,
            t_field.as_secs_f64() * 1e3,
            per_s / 1e6
        );
    }
}

#[test]
fn twelve_metre_house_field_is_fast() {
    // 12 m × 12 m, four 6 m rooms joined by 1 m doors: ~58k cells at 0.05 m.
    let mut bx = enclosure(0.0, 0.0, 12.0, 12.0);
    bx.extend([
        wall(5.95, 0.0, 6.05, 2.5),
        wall(5.95, 3.5, 6.05, 8.5),
        wall(5.95, 9.5, 6.05, 12.0),
        wall(0.0, 5.95, 2.5, 6.05),
        wall(3.5, 5.95, 8.5, 6.05),
        wall(9.5, 5.95, 12.0, 6.05),
    ]);
    let scene = boxes("big_house", &bx);
    let t0 = Instant::now();
    let g = grid(&scene);
    let t_grid = t0.elapsed();
    let t1 = Instant::now();
    let reps = 10;
    let mut f = None;
    for _ in 0..reps {
        f = Some(g.geodesic_to_point(1.0, 1.0).unwrap());
    }
    let t_field = t1.elapsed() / reps;
    let f = f.unwrap();
    let (w, h) = g.dims();
    println!(
        "12 m house: {w}×{h} cells ({} navigable): grid {:.1} ms, field {:.1} ms",
        g.navigable_cells().len(),
        t_grid.as_secs_f64() * 1e3,
        t_field.as_secs_f64() * 1e3
    );
    // The far room is reachable through two doors.
    let d = f.at(11.0, 11.0);
    assert!(d.is_finite() && d > dist((1.0, 1.0), (11.0, 11.0)));
    if !cfg!(debug_assertions) {
        assert!(t_field.as_secs_f64() < 0.1, "field took {t_field:?}");
    }
}
