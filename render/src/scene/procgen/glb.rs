//! Minimal binary glTF 2.0 (GLB) writer for the procedural houses.
//!
//! Layout of the BIN chunk: one bufferView for all VEC3 data (positions and
//! normals), one for all VEC2 texture coordinates, one for all indices, then
//! one per PNG image. Sharing three views keeps the JSON small; untextured
//! primitives all point their TEXCOORD_0 at one shared run of zeros, which
//! saves 8 bytes per vertex. Every accessor starts on a 4-byte boundary.

use super::shapes::Mesh;
use anyhow::{ensure, Result};
use serde_json::{json, Value};

/// A material: linear RGB base colour, optionally multiplied by `texture`.
#[derive(Clone, Debug, PartialEq)]
pub struct Material {
    pub name: String,
    pub color: [f32; 3],
    pub texture: Option<usize>,
}

/// One glTF node: a named, categorised object whose mesh has one primitive per material.
#[derive(Clone, Debug)]
pub struct Node {
    pub name: String,
    pub category: String,
    pub prims: Vec<(usize, Mesh)>,
}

/// Everything that goes into one GLB file. Geometry is in world space
/// (nodes carry no transforms).
#[derive(Clone, Debug)]
pub struct SceneData {
    pub nodes: Vec<Node>,
    pub materials: Vec<Material>,
    /// PNG-encoded images; texture i uses image i.
    pub images: Vec<Vec<u8>>,
    pub scene_extras: Value,
}

/// JSON number for an f32 with its shortest round-trip decimal form (not
/// the long f64 expansion), so min/max read back as exactly the same f32.
pub fn jf(x: f32) -> Value {
    let x = if x == 0.0 { 0.0 } else { x };
    let v: f64 = format!("{x}").parse().expect("f32 Display parses as f64");
    json!(v)
}

fn pad4(buf: &mut Vec<u8>, byte: u8) {
    while buf.len() & 3 != 0 {
        buf.push(byte);
    }
}

fn push_f32s(buf: &mut Vec<u8>, vals: impl IntoIterator<Item = f32>) {
    for v in vals {
        buf.extend_from_slice(&v.to_le_bytes());
    }
}

/// Serialises `scene` as GLB bytes.
pub fn write_glb(scene: &SceneData) -> Result<Vec<u8>> {
    let (mut vec3, mut vec2, mut idx) = (Vec::new(), Vec::new(), Vec::new());
    // Accessors are built with a placeholder view id: 0 vec3, 1 vec2, 2 idx.
    let mut accessors: Vec<Value> = Vec::new();
    let mut meshes = Vec::new();
    let mut nodes = Vec::new();
    let mut zero_uv_users: Vec<usize> = Vec::new(); // accessor ids to point at the zeros
    let mut zero_uv_len = 0usize;

    for node in &scene.nodes {
        let mut prims = Vec::new();
        for (mat, mesh) in &node.prims {
            ensure!(*mat < scene.materials.len(), "material {mat} out of range");
            ensure!(
                !mesh.is_empty(),
                "node {} has an empty primitive",
                node.name
            );
            let n = mesh.vertex_count();
            let (lo, hi) = mesh.bounds();
            let pos = accessors.len();
            accessors.push(json!({
                "bufferView": 0, "byteOffset": vec3.len(), "componentType": 5126,
                "count": n, "type": "VEC3",
                "min": [jf(lo.x), jf(lo.y), jf(lo.z)], "max": [jf(hi.x), jf(hi.y), jf(hi.z)],
            }));
            push_f32s(&mut vec3, mesh.positions.iter().flatten().copied());
            accessors.push(json!({
                "bufferView": 0, "byteOffset": vec3.len(), "componentType": 5126,
                "count": n, "type": "VEC3",
            }));
            push_f32s(&mut vec3, mesh.normals.iter().flatten().copied());
            let textured = scene.materials[*mat].texture.is_some();
            if textured {
                accessors.push(json!({
                    "bufferView": 1, "byteOffset": vec2.len(), "componentType": 5126,
                    "count": n, "type": "VEC2",
                }));
                push_f32s(&mut vec2, mesh.uvs.iter().flatten().copied());
            } else {
                zero_uv_users.push(accessors.len());
                zero_uv_len = zero_uv_len.max(n);
                accessors.push(json!({
                    "bufferView": 1, "componentType": 5126, "count": n, "type": "VEC2",
                }));
            }
            let wide = n > u16::MAX as usize;
            accessors.push(json!({
                "bufferView": 2, "byteOffset": idx.len(),
                "componentType": if wide { 5125 } else { 5123 },
                "count": mesh.indices.len(), "type": "SCALAR",
            }));
            for &i in &mesh.indices {
                if wide {
                    idx.extend_from_slice(&i.to_le_bytes());
                } else {
                    idx.extend_from_slice(&(i as u16).to_le_bytes());
                }
            }
            pad4(&mut idx, 0);
            prims.push(json!({
                "attributes": {"POSITION": pos, "NORMAL": pos + 1, "TEXCOORD_0": pos + 2},
                "indices": pos + 3, "material": mat, "mode": 4,
            }));
        }
        let mesh_id = meshes.len();
        meshes.push(json!({"name": node.name, "primitives": prims}));
        nodes.push(
            json!({"name": node.name, "mesh": mesh_id, "extras": {"category": node.category}}),
        );
    }
    // The shared zeros go after the real UVs.
    let zero_off = vec2.len();
    vec2.resize(vec2.len() + zero_uv_len * 8, 0);
    for &a in &zero_uv_users {
        accessors[a]["byteOffset"] = json!(zero_off);
    }

    // Lay the views out in the BIN chunk; every view starts 4-aligned.
    let mut bin = Vec::new();
    let mut views = Vec::new();
    let mut view_of = [usize::MAX; 3];
    for (k, (data, stride, target)) in [(&vec3, 12, 34962), (&vec2, 8, 34962), (&idx, 0, 34963)]
        .into_iter()
        .enumerate()
    {
        if data.is_empty() {
            continue;
        }
        view_of[k] = views.len();
        let mut v = json!({"buffer": 0, "byteOffset": bin.len(), "byteLength": data.len(), "target": target});
        if stride > 0 {
            v["byteStride"] = json!(stride);
        }
        views.push(v);
        bin.extend_from_slice(data);
        pad4(&mut bin, 0);
    }
    for a in &mut accessors {
        let k = a["bufferView"].as_u64().unwrap() as usize;
        a["bufferView"] = json!(view_of[k]);
    }
    let mut images = Vec::new();
    for png in &scene.images {
        images.push(json!({"bufferView": views.len(), "mimeType": "image/png"}));
        views.push(json!({"buffer": 0, "byteOffset": bin.len(), "byteLength": png.len()}));
        bin.extend_from_slice(png);
        pad4(&mut bin, 0);
    }
    let textures: Vec<Value> = (0..scene.images.len())
        .map(|i| json!({"sampler": 0, "source": i}))
        .collect();
    let materials: Vec<Value> = scene
        .materials
        .iter()
        .map(|m| {
            let mut pbr = json!({
                "baseColorFactor": [jf(m.color[0]), jf(m.color[1]), jf(m.color[2]), 1.0],
                "metallicFactor": 0.0, "roughnessFactor": 1.0,
            });
            if let Some(t) = m.texture {
                pbr["baseColorTexture"] = json!({"index": t});
            }
            json!({"name": m.name, "pbrMetallicRoughness": pbr})
        })
        .collect();

    let mut root = json!({
        "asset": {"version": "2.0", "generator": "aap procgen"},
        "scene": 0,
        "scenes": [{"nodes": (0..nodes.len()).collect::<Vec<_>>(), "extras": scene.scene_extras}],
        "nodes": nodes, "meshes": meshes, "materials": materials,
        "accessors": accessors, "bufferViews": views,
        "buffers": [{"byteLength": bin.len()}],
    });
    if !images.is_empty() {
        root["images"] = json!(images);
        root["textures"] = json!(textures);
        // REPEAT wrap, LINEAR mag, trilinear min (mipmapped if the renderer builds mips).
        root["samplers"] =
            json!([{"magFilter": 9729, "minFilter": 9987, "wrapS": 10497, "wrapT": 10497}]);
    }

    let mut js = serde_json::to_vec(&root)?;
    pad4(&mut js, b' ');
    let total = 12 + 8 + js.len() + 8 + bin.len();
    ensure!(total <= u32::MAX as usize, "GLB over 4 GiB");
    let mut out = Vec::with_capacity(total);
    out.extend_from_slice(b"glTF");
    out.extend_from_slice(&2u32.to_le_bytes());
    out.extend_from_slice(&(total as u32).to_le_bytes());
    out.extend_from_slice(&(js.len() as u32).to_le_bytes());
    out.extend_from_slice(&0x4E4F_534Au32.to_le_bytes()); // "JSON"
    out.extend_from_slice(&js);
    out.extend_from_slice(&(bin.len() as u32).to_le_bytes());
    out.extend_from_slice(&0x004E_4942u32.to_le_bytes()); // "BIN\0"
    out.extend_from_slice(&bin);
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;
    use glam::Vec3;

    fn tiny_scene() -> SceneData {
        let mut a = Mesh::new();
        a.add_box(Vec3::ZERO, Vec3::ONE);
        let mut b = Mesh::new();
        b.add_cylinder(Vec3::new(2.0, 0.0, 0.0), 0.2, 0.5, 10);
        let png = super::super::textures::encode_png(&image::RgbImage::new(4, 4));
        SceneData {
            nodes: vec![
                Node {
                    name: "Floor_0".into(),
                    category: "Floor".into(),
                    prims: vec![(0, a)],
                },
                Node {
                    name: "Mug_0".into(),
                    category: "Mug".into(),
                    prims: vec![(1, b.clone()), (1, b)],
                },
            ],
            materials: vec![
                Material {
                    name: "floor".into(),
                    color: [1.0; 3],
                    texture: Some(0),
                },
                Material {
                    name: "mug".into(),
                    color: [0.5, 0.2, 0.1],
                    texture: None,
                },
            ],
            images: vec![png],
            scene_extras: json!({"seed": 1}),
        }
    }

    #[test]
    fn writes_valid_glb_that_round_trips() {
        let bytes = write_glb(&tiny_scene()).unwrap();
        assert_eq!(bytes.len() % 4, 0);
        let g = gltf::Gltf::from_slice(&bytes).unwrap();
        let blob = g.blob.as_deref().unwrap();
        assert_eq!(g.meshes().count(), 2);
        for mesh in g.meshes() {
            for p in mesh.primitives() {
                let r = p.reader(|_| Some(blob));
                let n = r.read_positions().unwrap().count();
                assert_eq!(r.read_normals().unwrap().count(), n);
                let uvs: Vec<[f32; 2]> = r.read_tex_coords(0).unwrap().into_f32().collect();
                assert_eq!(uvs.len(), n);
                let idx: Vec<u32> = r.read_indices().unwrap().into_u32().collect();
                assert!(idx.iter().all(|&i| (i as usize) < n));
                if p.material().index() == Some(1) {
                    assert!(uvs.iter().all(|uv| *uv == [0.0, 0.0]));
                }
            }
        }
        for a in g.accessors() {
            assert_eq!(a.offset() % 4, 0);
        }
        for v in g.views() {
            assert_eq!(v.offset() % 4, 0);
        }
    }

    #[test]
    fn min_max_numbers_are_short() {
        assert_eq!(jf(1.2).to_string(), "1.2");
        assert_eq!(jf(-0.0).to_string(), "0.0");
    }
}
