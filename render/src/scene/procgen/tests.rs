//! House-level tests: generate houses, read the GLB back with the `gltf`
//! crate (as the loader does) and check validity, content, walkability,
//! support and non-intersection from the written bytes alone.

use super::grid::NavGrid;
use super::layout::Rect;
use super::*;
use std::sync::OnceLock;

const SEEDS: u64 = 20;
const FURNITURE: [&str; 5] = ["Table", "Sofa", "Bed", "Shelf", "Chair"];

/// One node as read back from the GLB (all primitives merged).
struct Obj {
    name: String,
    category: String,
    positions: Vec<[f32; 3]>,
    indices: Vec<u32>,
    lo: Vec3,
    hi: Vec3,
}

struct House {
    seed: u64,
    size: usize,
    objs: Vec<Obj>,
    rooms: Vec<Rect>,
    extras: serde_json::Value,
}

fn parse(seed: u64, bytes: &[u8]) -> House {
    let g = gltf::Gltf::from_slice(bytes).expect("GLB must parse and validate");
    let blob = g.blob.as_deref().expect("BIN chunk");
    let mut objs = Vec::new();
    for node in g.nodes() {
        let Some(mesh) = node.mesh() else { continue };
        assert_eq!(
            node.transform().matrix(),
            glam::Mat4::IDENTITY.to_cols_array_2d(),
            "nodes carry no transform"
        );
        let extras: serde_json::Value =
            serde_json::from_str(node.extras().as_ref().expect("node extras").get()).unwrap();
        let category = extras["category"]
            .as_str()
            .expect("category extra")
            .to_string();
        let (mut positions, mut indices) = (Vec::new(), Vec::new());
        for prim in mesh.primitives() {
            assert_eq!(prim.mode(), gltf::mesh::Mode::Triangles);
            let r = prim.reader(|_| Some(blob));
            let base = positions.len() as u32;
            let pos: Vec<[f32; 3]> = r.read_positions().unwrap().collect();
            assert_eq!(r.read_normals().unwrap().count(), pos.len());
            assert_eq!(r.read_tex_coords(0).unwrap().into_f32().count(), pos.len());
            indices.extend(r.read_indices().unwrap().into_u32().map(|i| i + base));
            positions.extend(pos);
        }
        let lo = positions
            .iter()
            .fold(Vec3::splat(f32::INFINITY), |a, p| a.min(Vec3::from(*p)));
        let hi = positions
            .iter()
            .fold(Vec3::splat(f32::NEG_INFINITY), |a, p| a.max(Vec3::from(*p)));
        objs.push(Obj {
            name: node.name().unwrap().to_string(),
            category,
            positions,
            indices,
            lo,
            hi,
        });
    }
    let scene = g.scenes().next().unwrap();
    let extras: serde_json::Value =
        serde_json::from_str(scene.extras().as_ref().unwrap().get()).unwrap();
    let f = |v: &serde_json::Value| v.as_f64().unwrap() as f32;
    let rooms = extras["rooms"]
        .as_array()
        .unwrap()
        .iter()
        .map(|r| {
            Rect::new(
                f(&r["min"][0]),
                f(&r["min"][1]),
                f(&r["max"][0]),
                f(&r["max"][1]),
            )
        })
        .collect();
    House {
        seed,
        size: bytes.len(),
        objs,
        rooms,
        extras,
    }
}

/// The 20 test houses, generated once and shared by all tests.
fn houses() -> &'static [(Vec<u8>, House)] {
    static H: OnceLock<Vec<(Vec<u8>, House)>> = OnceLock::new();
    H.get_or_init(|| {
        (0..SEEDS)
            .map(|s| {
                let seed = s * 7919 + 3;
                let bytes = generate_house(seed, &HouseConfig::default()).unwrap();
                let h = parse(seed, &bytes);
                (bytes, h)
            })
            .collect()
    })
}

#[test]
fn same_seed_same_bytes_different_seed_different_house() {
    let cfg = HouseConfig::default();
    let a = generate_house(42, &cfg).unwrap();
    assert_eq!(a, generate_house(42, &cfg).unwrap());
    assert_ne!(a, generate_house(43, &cfg).unwrap());
    let rooms: std::collections::BTreeSet<usize> =
        houses().iter().map(|(_, h)| h.rooms.len()).collect();
    assert!(rooms.len() >= 3, "room counts should vary: {rooms:?}");
}

#[test]
fn houses_are_valid_complete_and_small() {
    let (mut tris, mut sizes) = (Vec::new(), Vec::new());
    for (bytes, h) in houses() {
        let g = gltf::Gltf::from_slice(bytes).unwrap();
        assert_eq!(g.as_json().asset.generator.as_deref(), Some("aap procgen"));
        assert_eq!(h.extras["generator"], "aap procgen");
        assert_eq!(h.extras["seed"].as_u64(), Some(h.seed));
        for cat in TARGET_CATEGORIES {
            assert!(
                h.objs.iter().any(|o| o.category == cat),
                "seed {}: no {cat}",
                h.seed
            );
        }
        for o in &h.objs {
            assert!(
                o.name.starts_with(&o.category),
                "{} / {}",
                o.name,
                o.category
            );
            assert!(
                o.lo.x >= -1e-4 && o.lo.z >= -1e-4,
                "{} has negative x/z",
                o.name
            );
        }
        let n_floor = h.objs.iter().filter(|o| o.category == "Floor").count();
        assert_eq!(n_floor, h.rooms.len());
        let t: usize = h.objs.iter().map(|o| o.indices.len() / 3).sum();
        assert!(t <= MAX_TRIANGLES, "seed {}: {t} triangles", h.seed);
        assert!(h.size <= 400_000, "seed {}: {} bytes", h.seed, h.size);
        let blob = g.blob.as_deref().unwrap();
        assert!(g.images().count() >= 3 && g.images().count() <= 7);
        for img in g.images() {
            let gltf::image::Source::View { view, mime_type } = img.source() else {
                panic!("image not in BIN")
            };
            assert_eq!(mime_type, "image/png");
            let png = &blob[view.offset()..view.offset() + view.length()];
            let im = image::load_from_memory(png).expect("texture decodes");
            assert!(im.width() >= 128 && im.height() >= 128);
        }
        for s in g.samplers() {
            assert_eq!(s.wrap_s(), gltf::texture::WrappingMode::Repeat);
            assert_eq!(s.mag_filter(), Some(gltf::texture::MagFilter::Linear));
        }
        for m in g.materials() {
            let pbr = m.pbr_metallic_roughness();
            assert_eq!((pbr.metallic_factor(), pbr.roughness_factor()), (0.0, 1.0));
        }
        for cat in ["Floor", "Wall", "Ceiling"] {
            let textured = g
                .nodes()
                .filter(|n| n.name().unwrap().starts_with(cat))
                .all(|n| {
                    n.mesh().unwrap().primitives().all(|p| {
                        p.material()
                            .pbr_metallic_roughness()
                            .base_color_texture()
                            .is_some()
                    })
                });
            assert!(textured, "{cat} must be textured");
        }
        tris.push(t);
        sizes.push(h.size);
    }
    eprintln!(
        "over {SEEDS} houses: triangles {}..{}, bytes {}..{}",
        tris.iter().min().unwrap(),
        tris.iter().max().unwrap(),
        sizes.iter().min().unwrap(),
        sizes.iter().max().unwrap()
    );
}

#[test]
fn every_room_is_reachable_by_a_02m_agent() {
    for (_, h) in houses() {
        let mut g = NavGrid::new(&h.rooms);
        for o in &h.objs {
            g.block_triangles(&o.positions, &o.indices);
        }
        let (per_room, connected) = g.analyse();
        assert!(connected, "seed {}: free space is split", h.seed);
        for (r, &n) in per_room.iter().enumerate() {
            // At least ~0.5 m^2 of standing room everywhere.
            assert!(n >= 50, "seed {}: room {r} has only {n} free cells", h.seed);
        }
    }
}

#[test]
fn objects_rest_on_the_floor_or_a_furniture_top() {
    for (_, h) in houses() {
        // Upward-facing furniture triangles: (height, xz box).
        let mut tops: Vec<(f32, Rect)> = Vec::new();
        for o in h
            .objs
            .iter()
            .filter(|o| FURNITURE.contains(&o.category.as_str()))
        {
            for t in o.indices.chunks(3) {
                let p = [0, 1, 2].map(|k| Vec3::from(o.positions[t[k] as usize]));
                let n = (p[1] - p[0]).cross(p[2] - p[0]).normalize();
                if n.y > 0.99 {
                    let r = Rect::new(
                        p[0].x.min(p[1].x).min(p[2].x),
                        p[0].z.min(p[1].z).min(p[2].z),
                        p[0].x.max(p[1].x).max(p[2].x),
                        p[0].z.max(p[1].z).max(p[2].z),
                    );
                    tops.push((p[0].y, r));
                }
            }
        }
        for o in h
            .objs
            .iter()
            .filter(|o| TARGET_CATEGORIES.contains(&o.category.as_str()))
        {
            let (cx, cz) = ((o.lo.x + o.hi.x) / 2.0, (o.lo.z + o.hi.z) / 2.0);
            let on_floor = o.lo.y.abs() < 0.01;
            let on_top = tops
                .iter()
                .any(|(y, r)| (o.lo.y - y).abs() < 0.01 && r.expand(1e-3).contains_point(cx, cz));
            assert!(
                on_floor || on_top,
                "seed {}: {} floats at y = {}",
                h.seed,
                o.name,
                o.lo.y
            );
            if objects::is_small(&o.category) {
                assert!(
                    on_top && !on_floor,
                    "seed {}: small {} not on furniture",
                    h.seed,
                    o.name
                );
            } else {
                assert!(
                    on_floor,
                    "seed {}: {} should stand on the floor",
                    h.seed, o.name
                );
            }
        }
    }
}

#[test]
fn objects_do_not_intersect_and_stay_in_rooms_clear_of_doors() {
    let boxes_overlap = |a: &Obj, b: &Obj| {
        let e = 1e-3;
        (0..3).all(|k| a.lo[k] + e < b.hi[k] && b.lo[k] + e < a.hi[k])
    };
    for (_, h) in houses() {
        let things: Vec<&Obj> = h
            .objs
            .iter()
            .filter(|o| !["Floor", "Wall", "Ceiling"].contains(&o.category.as_str()))
            .collect();
        for (i, a) in things.iter().enumerate() {
            for b in &things[i + 1..] {
                if !boxes_overlap(a, b) {
                    continue;
                }
                // Only a small object inside the box of the furniture it stands on may overlap.
                let (f, s) = if FURNITURE.contains(&a.category.as_str()) {
                    (a, b)
                } else {
                    (b, a)
                };
                let ok = FURNITURE.contains(&f.category.as_str())
                    && objects::is_small(&s.category)
                    && s.lo.y > f.lo.y + 0.05
                    && s.lo.x >= f.lo.x - 1e-3
                    && s.hi.x <= f.hi.x + 1e-3
                    && s.lo.z >= f.lo.z - 1e-3
                    && s.hi.z <= f.hi.z + 1e-3;
                assert!(ok, "seed {}: {} intersects {}", h.seed, a.name, b.name);
            }
            if !objects::is_small(&a.category) {
                let fp = Rect::new(a.lo.x, a.lo.z, a.hi.x, a.hi.z);
                assert!(
                    h.rooms.iter().any(|r| r.expand(-0.05).contains(&fp)),
                    "seed {}: {} pokes into a wall",
                    h.seed,
                    a.name
                );
            }
        }
        for d in h.extras["doors"].as_array().unwrap() {
            let (cx, cz) = (
                d["center"][0].as_f64().unwrap() as f32,
                d["center"][1].as_f64().unwrap() as f32,
            );
            let w = d["width"].as_f64().unwrap() as f32;
            assert!(w >= 1.0);
            let zone = if d["along"] == "x" {
                Rect::new(cx - w / 2.0, cz - 0.8, cx + w / 2.0, cz + 0.8)
            } else {
                Rect::new(cx - 0.8, cz - w / 2.0, cx + 0.8, cz + w / 2.0)
            };
            for o in &things {
                let fp = Rect::new(o.lo.x, o.lo.z, o.hi.x, o.hi.z);
                assert!(
                    !fp.overlaps(&zone),
                    "seed {}: {} blocks a doorway",
                    h.seed,
                    o.name
                );
            }
        }
    }
}

#[test]
fn generate_scenes_writes_named_files_atomically() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = HouseConfig {
        min_rooms: 2,
        max_rooms: 3,
    };
    let paths = generate_scenes(dir.path(), 2, 9, &cfg).unwrap();
    assert_eq!(
        paths,
        vec![
            dir.path().join("house_9_000.glb"),
            dir.path().join("house_9_001.glb")
        ]
    );
    assert_eq!(
        std::fs::read(&paths[1]).unwrap(),
        generate_house(9 * 1_000_003 + 1, &cfg).unwrap()
    );
    let names: Vec<_> = std::fs::read_dir(dir.path())
        .unwrap()
        .map(|e| e.unwrap().file_name())
        .collect();
    assert_eq!(names.len(), 2, "no .tmp files left behind: {names:?}");
    let h = parse(0, &std::fs::read(&paths[0]).unwrap());
    assert!((2..=3).contains(&h.rooms.len()));
}

#[test]
fn bad_configs_are_rejected() {
    for (a, b) in [(0, 2), (3, 2), (1, 5)] {
        assert!(generate_house(
            1,
            &HouseConfig {
                min_rooms: a,
                max_rooms: b
            }
        )
        .is_err());
    }
    for n in 1..=4 {
        let h = parse(
            5,
            &generate_house(
                5,
                &HouseConfig {
                    min_rooms: n,
                    max_rooms: n,
                },
            )
            .unwrap(),
        );
        assert_eq!(h.rooms.len(), n);
    }
}
