//! The glTF loader on files no one here wrote (Debian's assimp-testmodels)
//! and on files broken on purpose: every one loads or is refused with an
//! error naming the file and the element, and none panics.

mod support;

use render::{load_scene, SceneError};
use serde_json::json;
use std::path::{Path, PathBuf};
use support::*;

const ASSIMP: &str = "/usr/share/assimp/models";

fn assimp(rel: &str) -> PathBuf {
    let p = Path::new(ASSIMP).join(rel);
    assert!(
        p.exists(),
        "{} missing: install Debian's assimp-testmodels (.ci/run does)",
        p.display()
    );
    p
}

fn refused(path: &Path) -> String {
    match load_scene(path) {
        Ok(s) => panic!(
            "{} loaded ({} triangles) but should be refused",
            path.display(),
            s.triangle_count()
        ),
        Err(e) => {
            let msg = e.to_string();
            let name = path.file_name().unwrap().to_string_lossy();
            assert!(msg.contains(&*name), "error does not name the file: {msg}");
            msg
        }
    }
}

#[test]
fn third_party_models_load() {
    for rel in [
        "glTF2/BoxTextured-glTF-Binary/BoxTextured.glb",
        "glTF2/BoxTextured-glTF/BoxTextured.gltf",
        "glTF2/BoxTextured-glTF-Embedded/BoxTextured.gltf",
    ] {
        let s = load_scene(&assimp(rel)).unwrap_or_else(|e| panic!("{rel}: {e}"));
        assert_eq!(s.triangle_count(), 12, "{rel}");
        assert_eq!(s.textures.len(), 1, "{rel}");
        let t = &s.textures[0];
        assert_eq!(t.rgba.len() as u32, t.width * t.height * 4);
        assert!(s.vertices.iter().all(|v| v.normal != [0.0; 3]));
    }
    // A real hierarchy: many nodes with nested transforms.
    let engine = load_scene(&assimp(
        "glTF2/2CylinderEngine-glTF-Binary/2CylinderEngine.glb",
    ))
    .unwrap();
    assert!(
        engine.instances.len() > 20,
        "{} instances",
        engine.instances.len()
    );
    assert!(
        engine.triangle_count() > 50_000,
        "{} triangles",
        engine.triangle_count()
    );
    assert!(engine
        .bounds
        .min
        .iter()
        .chain(&engine.bounds.max)
        .all(|c| c.is_finite()));
    let info = engine.info();
    assert_eq!(
        info.categories.values().sum::<usize>(),
        engine.instances.len()
    );
}

#[test]
fn primitive_modes_convert_strips_and_fans_and_refuse_lines_and_points() {
    let dir = assimp("glTF2/glTF-Asset-Generator/Mesh_PrimitiveMode");
    let mut seen = std::collections::BTreeMap::new();
    for entry in std::fs::read_dir(&dir).unwrap() {
        let path = entry.unwrap().path();
        if path.extension().is_none_or(|e| e != "gltf") {
            continue;
        }
        let json: serde_json::Value =
            serde_json::from_slice(&std::fs::read(&path).unwrap()).unwrap();
        let mode = json["meshes"][0]["primitives"][0]["mode"]
            .as_u64()
            .unwrap_or(4);
        match mode {
            4..=6 => {
                let s = load_scene(&path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
                assert!(s.triangle_count() >= 2, "{}", path.display());
            }
            _ => {
                let msg = refused(&path);
                assert!(
                    msg.contains("not a triangle mode") && msg.contains("mesh 0 primitive 0"),
                    "{msg}"
                );
            }
        }
        *seen.entry(mode).or_insert(0) += 1;
    }
    assert_eq!(
        seen.keys().copied().collect::<Vec<_>>(),
        vec![0, 1, 2, 3, 4, 5, 6],
        "{seen:?}"
    );
}

#[test]
fn third_party_broken_files_are_refused_clearly() {
    let msg = refused(&assimp("glTF2/IndexOutOfRange/IndexOutOfRange.gltf"));
    assert!(msg.contains("indices") && msg.contains("accessor"), "{msg}");
    let msg = refused(&assimp("glTF2/IndexOutOfRange/AllIndicesOutOfRange.gltf"));
    assert!(msg.contains("indices"), "{msg}");
    let msg = refused(&assimp("glTF2/MissingBin/BoxTextured.gltf"));
    assert!(msg.contains("buffer 0"), "{msg}");
    let msg = refused(&assimp("glTF/BoxTextured-glTF/BoxTextured.gltf"));
    assert!(msg.contains("only glTF 2.0"), "{msg}");
    let msg = refused(&assimp(
        "glTF2/BoxWithInfinites-glTF-Binary/BoxWithInfinites.glb",
    ));
    assert!(msg.contains("POSITION"), "{msg}");
    refused(&assimp("glTF2/RecursiveNodes/RecursiveNodes.gltf"));
}

/// Every glTF file in the package either loads or is refused; none panics.
#[test]
fn no_third_party_file_panics() {
    let mut stack = vec![
        PathBuf::from(ASSIMP).join("glTF2"),
        PathBuf::from(ASSIMP).join("glTF"),
    ];
    let (mut ok, mut err) = (0, 0);
    while let Some(dir) = stack.pop() {
        for entry in std::fs::read_dir(&dir).unwrap() {
            let p = entry.unwrap().path();
            if p.is_dir() {
                stack.push(p);
            } else if p.extension().is_some_and(|e| e == "gltf" || e == "glb") {
                match std::panic::catch_unwind(|| load_scene(&p)) {
                    Ok(Ok(_)) => ok += 1,
                    Ok(Err(e)) => {
                        assert!(matches!(
                            e,
                            SceneError::Io { .. } | SceneError::Invalid { .. }
                        ));
                        err += 1
                    }
                    Err(_) => panic!("loading {} panicked", p.display()),
                }
            }
        }
    }
    assert!(ok > 20 && err > 5, "{ok} loaded, {err} refused");
}

/// A valid one-quad scene, then a broken variant of its JSON.
fn quad_scene() -> GltfBuilder {
    let mut b = GltfBuilder::default();
    let m = b.unlit([10, 20, 30]);
    let q = b.quad(wall_facing_camera(-1.0, 1.0, 0.0, 2.0, -2.0), m);
    b.node("wall", "Wall", vec![q]);
    b
}

fn broken(edit: impl Fn(&mut serde_json::Value)) -> (tempfile::TempDir, PathBuf) {
    let dir = tempfile::tempdir().unwrap();
    let sub = dir.path().join("scene");
    std::fs::create_dir(&sub).unwrap();
    let b = quad_scene();
    let mut j = b.json();
    edit(&mut j);
    let path = b.write_json(&sub, "broken", &j);
    (dir, path)
}

#[test]
fn hand_broken_files_name_the_element() {
    let (_d, ok) = broken(|_| {});
    let s = load_scene(&ok).unwrap();
    assert_eq!(s.instances[0].category, "Wall");
    assert_eq!(s.instances[0].id, 1);

    type Edit = Box<dyn Fn(&mut serde_json::Value)>;
    let cases: Vec<(&str, Edit, &str)> = vec![
        (
            "uri escaping the folder",
            Box::new(|j| j["buffers"][0]["uri"] = json!("../scene/scene.bin")),
            "buffer 0",
        ),
        (
            "absolute uri",
            Box::new(|j| j["buffers"][0]["uri"] = json!("/etc/passwd")),
            "absolute path",
        ),
        (
            "http uri",
            Box::new(|j| j["buffers"][0]["uri"] = json!("http://example.com/a.bin")),
            "scheme",
        ),
        (
            "missing buffer file",
            Box::new(|j| j["buffers"][0]["uri"] = json!("nothere.bin")),
            "buffer 0",
        ),
        (
            "buffer too short",
            Box::new(|j| j["buffers"][0]["byteLength"] = json!(100_000)),
            "buffer 0",
        ),
        (
            "view past the buffer",
            Box::new(|j| j["bufferViews"][0]["byteLength"] = json!(10_000)),
            "bufferView 0",
        ),
        (
            "accessor past its view",
            Box::new(|j| j["accessors"][0]["count"] = json!(40)),
            "accessor 0",
        ),
        (
            "wrong position type",
            Box::new(|j| j["accessors"][0]["type"] = json!("VEC2")),
            "POSITION",
        ),
        (
            "lines mode",
            Box::new(|j| j["meshes"][0]["primitives"][0]["mode"] = json!(1)),
            "mesh 0 primitive 0",
        ),
        (
            "glTF 1.0",
            Box::new(|j| j["asset"]["version"] = json!("1.0")),
            "asset.version",
        ),
        (
            "no scene",
            Box::new(|j| {
                j.as_object_mut().unwrap().remove("scene");
                j["scenes"] = json!([]);
            }),
            "no scene",
        ),
    ];
    for (what, edit, element) in cases {
        let (_d, path) = broken(edit);
        let msg = refused(&path);
        assert!(msg.contains(element), "{what}: {msg}");
    }
}

#[test]
fn out_of_range_index_in_u8_u16_u32_is_refused() {
    for component in [5121u32, 5123, 5125] {
        let dir = tempfile::tempdir().unwrap();
        let mut b = GltfBuilder::default();
        let m = b.unlit([1, 1, 1]);
        let pos = b.floats(&[0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0, 0.0], "VEC3");
        let ok = b.indices(&[0, 1, 2], component);
        let bad = b.indices(&[0, 1, 3], component);
        let prim = |i| json!({"attributes": {"POSITION": pos}, "indices": i, "material": m});
        b.node("good", "A", vec![prim(ok)]);
        let path = b.write(dir.path(), "good");
        assert_eq!(load_scene(&path).unwrap().triangle_count(), 1);
        b.node("bad", "B", vec![prim(bad)]);
        let msg = refused(&b.write(dir.path(), "bad"));
        assert!(
            msg.contains("mesh 1 primitive 0 indices") && msg.contains("index 2 is 3"),
            "{msg}"
        );
    }
}

#[test]
fn truncated_and_garbage_files_are_refused() {
    let dir = tempfile::tempdir().unwrap();
    let glb = std::fs::read(assimp("glTF2/BoxTextured-glTF-Binary/BoxTextured.glb")).unwrap();
    for cut in [4, 20, glb.len() / 2, glb.len() - 1] {
        let p = dir.path().join(format!("cut{cut}.glb"));
        std::fs::write(&p, &glb[..cut]).unwrap();
        refused(&p);
    }
    let p = dir.path().join("garbage.gltf");
    std::fs::write(&p, b"\x00\x01 not json").unwrap();
    refused(&p);
    let missing = dir.path().join("nothing.glb");
    assert!(matches!(load_scene(&missing), Err(SceneError::Io { .. })));
}

#[test]
fn node_transforms_and_categories() {
    let dir = tempfile::tempdir().unwrap();
    let mut b = GltfBuilder::default();
    let m = b.unlit([1, 1, 1]);
    let q = b.quad(
        [
            [0.0, 0.0, 0.0],
            [1.0, 0.0, 0.0],
            [1.0, 1.0, 0.0],
            [0.0, 1.0, 0.0],
        ],
        m,
    );
    b.meshes.push(json!({"primitives": [q]}));
    // parent translated by (10, 0, 0), child by (0, 0, 5) and scaled by 2; a node
    // without extras falls back to its name.
    b.nodes
        .push(json!({"name": "Parent", "translation": [10.0, 0.0, 0.0], "children": [1]}));
    b.nodes.push(json!({"name": "Apple_1", "mesh": 0, "translation": [0.0, 0.0, 5.0], "scale": [2.0, 2.0, 2.0]}));
    let mut j = b.json();
    j["scenes"][0]["nodes"] = json!([0]);
    let s = load_scene(&b.write_json(dir.path(), "tree", &j)).unwrap();
    assert_eq!(s.instances.len(), 1);
    assert_eq!(s.instances[0].category, "Apple_1");
    assert_eq!(s.instances[0].aabb.min, [10.0, 0.0, 5.0]);
    assert_eq!(s.instances[0].aabb.max, [12.0, 2.0, 5.0]);
}

fn png(w: u32, h: u32) -> Vec<u8> {
    let img = image::RgbaImage::from_pixel(w, h, image::Rgba([9, 8, 7, 255]));
    let mut out = Vec::new();
    img.write_to(&mut std::io::Cursor::new(&mut out), image::ImageFormat::Png)
        .unwrap();
    out
}

/// One image shared by two textures (other samplers) decodes once and
/// both keep its pixels; an image wider than `MAX_IMAGE_SIDE` is refused
/// from its header, naming the texture, before it is decoded.
#[test]
fn images_are_capped_before_decoding_and_shared_images_reused() {
    use render::scene::MAX_IMAGE_SIDE;
    let dir = tempfile::tempdir().unwrap();
    let mut b = GltfBuilder::default();
    let m = b.unlit_textured(&png(2, 2));
    let q = b.quad(wall_facing_camera(-1.0, 1.0, 0.0, 2.0, -2.0), m);
    b.node("wall", "Wall", vec![q]);
    let mut j = b.json();
    // A second texture on the same image, and a second material using it.
    j["samplers"]
        .as_array_mut()
        .unwrap()
        .push(json!({"magFilter": 9729}));
    j["textures"]
        .as_array_mut()
        .unwrap()
        .push(json!({"source": 0, "sampler": 1}));
    let mut second = j["materials"][0].clone();
    second["pbrMetallicRoughness"]["baseColorTexture"]["index"] = json!(1);
    j["materials"].as_array_mut().unwrap().push(second);
    let mut prim = j["meshes"][0]["primitives"][0].clone();
    prim["material"] = json!(1);
    j["meshes"][0]["primitives"]
        .as_array_mut()
        .unwrap()
        .push(prim);
    let s = load_scene(&b.write_json(dir.path(), "shared", &j)).unwrap();
    assert_eq!(s.textures.len(), 2);
    assert_eq!(s.textures[0].rgba, s.textures[1].rgba);
    assert_ne!(s.textures[0].sampler, s.textures[1].sampler);

    let mut b = GltfBuilder::default();
    let m = b.unlit_textured(&png(MAX_IMAGE_SIDE + 1, 1));
    let q = b.quad(wall_facing_camera(-1.0, 1.0, 0.0, 2.0, -2.0), m);
    b.node("wall", "Wall", vec![q]);
    let e = refused(&b.write(dir.path(), "wide"));
    assert!(
        e.contains("wide") && e.contains("texture 0") && e.contains("cannot decode"),
        "{e}"
    );
}
