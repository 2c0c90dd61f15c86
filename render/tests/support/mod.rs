//! A tiny glTF writer for tests: scenes whose every pixel can be predicted,
//! and broken files made on purpose. Writes `.gltf` + external `.bin`.
#![allow(dead_code)]

use serde_json::{json, Value};
use std::path::{Path, PathBuf};

#[derive(Default)]
pub struct GltfBuilder {
    pub bin: Vec<u8>,
    pub views: Vec<Value>,
    pub accessors: Vec<Value>,
    pub meshes: Vec<Value>,
    pub nodes: Vec<Value>,
    pub materials: Vec<Value>,
    pub textures: Vec<Value>,
    pub images: Vec<Value>,
    pub samplers: Vec<Value>,
}

/// sRGB byte → linear value (what a glTF base-colour factor holds).
pub fn srgb_to_linear(c: u8) -> f32 {
    let c = c as f32 / 255.0;
    if c <= 0.04045 {
        c / 12.92
    } else {
        ((c + 0.055) / 1.055).powf(2.4)
    }
}

impl GltfBuilder {
    fn view(&mut self, bytes: &[u8]) -> usize {
        while !self.bin.len().is_multiple_of(4) {
            self.bin.push(0);
        }
        self.views
            .push(json!({"buffer": 0, "byteOffset": self.bin.len(), "byteLength": bytes.len()}));
        self.bin.extend_from_slice(bytes);
        self.views.len() - 1
    }

    pub fn floats(&mut self, data: &[f32], kind: &str) -> usize {
        let bytes: Vec<u8> = data.iter().flat_map(|f| f.to_le_bytes()).collect();
        let view = self.view(&bytes);
        let dims = match kind {
            "VEC2" => 2,
            "VEC3" => 3,
            "VEC4" => 4,
            _ => 1,
        };
        let mut acc = json!({"bufferView": view, "componentType": 5126, "count": data.len() / dims, "type": kind});
        if kind == "VEC3" {
            let mut min = [f32::INFINITY; 3];
            let mut max = [f32::NEG_INFINITY; 3];
            for p in data.chunks(3) {
                for k in 0..3 {
                    min[k] = min[k].min(p[k]);
                    max[k] = max[k].max(p[k]);
                }
            }
            acc["min"] = json!(min);
            acc["max"] = json!(max);
        }
        self.accessors.push(acc);
        self.accessors.len() - 1
    }

    /// Indices stored as u8 (5121), u16 (5123) or u32 (5125).
    pub fn indices(&mut self, idx: &[u32], component: u32) -> usize {
        let bytes: Vec<u8> = match component {
            5121 => idx.iter().map(|&i| i as u8).collect(),
            5123 => idx.iter().flat_map(|&i| (i as u16).to_le_bytes()).collect(),
            _ => idx.iter().flat_map(|&i| i.to_le_bytes()).collect(),
        };
        let view = self.view(&bytes);
        self.accessors.push(json!({"bufferView": view, "componentType": component, "count": idx.len(), "type": "SCALAR"}));
        self.accessors.len() - 1
    }

    /// An unlit material of an exact sRGB colour.
    pub fn unlit(&mut self, rgb: [u8; 3]) -> usize {
        let f = rgb.map(srgb_to_linear);
        self.materials.push(json!({
            "pbrMetallicRoughness": {"baseColorFactor": [f[0], f[1], f[2], 1.0]},
            "extensions": {"KHR_materials_unlit": {}}
        }));
        self.materials.len() - 1
    }

    /// An unlit material showing a PNG texture with nearest filtering.
    pub fn unlit_textured(&mut self, png: &[u8]) -> usize {
        let view = self.view(png);
        self.images
            .push(json!({"bufferView": view, "mimeType": "image/png"}));
        self.samplers
            .push(json!({"magFilter": 9728, "minFilter": 9728, "wrapS": 33071, "wrapT": 33071}));
        self.textures
            .push(json!({"source": self.images.len() - 1, "sampler": self.samplers.len() - 1}));
        self.materials.push(json!({
            "pbrMetallicRoughness": {"baseColorTexture": {"index": self.textures.len() - 1}},
            "extensions": {"KHR_materials_unlit": {}}
        }));
        self.materials.len() - 1
    }

    /// A quad from 4 corners (counter-clockwise seen from the front),
    /// UVs (0,0) (1,0) (1,1) (0,1) from the first corner.
    pub fn quad(&mut self, corners: [[f32; 3]; 4], material: usize) -> Value {
        let pos: Vec<f32> = corners.iter().flatten().copied().collect();
        let position = self.floats(&pos, "VEC3");
        let uv = self.floats(&[0.0, 1.0, 1.0, 1.0, 1.0, 0.0, 0.0, 0.0], "VEC2");
        let indices = self.indices(&[0, 1, 2, 0, 2, 3], 5123);
        json!({"attributes": {"POSITION": position, "TEXCOORD_0": uv}, "indices": indices, "material": material})
    }

    /// A node with one mesh made of `prims`, labelled with `category`.
    pub fn node(&mut self, name: &str, category: &str, prims: Vec<Value>) -> usize {
        self.meshes.push(json!({"primitives": prims}));
        self.nodes.push(
            json!({"name": name, "mesh": self.meshes.len() - 1, "extras": {"category": category}}),
        );
        self.nodes.len() - 1
    }

    pub fn json(&self) -> Value {
        let mut j = json!({
            "asset": {"version": "2.0", "generator": "aap tests"},
            "extensionsUsed": ["KHR_materials_unlit"],
            "scene": 0,
            "scenes": [{"nodes": (0..self.nodes.len()).collect::<Vec<_>>()}],
            "nodes": self.nodes,
            "meshes": self.meshes,
            "accessors": self.accessors,
            "bufferViews": self.views,
            "buffers": [{"uri": "scene.bin", "byteLength": self.bin.len()}],
            "materials": self.materials,
        });
        if !self.textures.is_empty() {
            j["textures"] = json!(self.textures);
            j["images"] = json!(self.images);
            j["samplers"] = json!(self.samplers);
        }
        j
    }

    /// Writes `dir/name.gltf` (and `dir/scene.bin`) from `json` as given.
    pub fn write_json(&self, dir: &Path, name: &str, json: &Value) -> PathBuf {
        std::fs::write(dir.join("scene.bin"), &self.bin).unwrap();
        let path = dir.join(format!("{name}.gltf"));
        std::fs::write(&path, serde_json::to_vec_pretty(json).unwrap()).unwrap();
        path
    }

    pub fn write(&self, dir: &Path, name: &str) -> PathBuf {
        self.write_json(dir, name, &self.json())
    }
}

/// A vertical wall facing +Z (towards a camera at the origin looking -Z),
/// spanning x in [x0, x1], y in [y0, y1], at depth z.
pub fn wall_facing_camera(x0: f32, x1: f32, y0: f32, y1: f32, z: f32) -> [[f32; 3]; 4] {
    [[x0, y0, z], [x1, y0, z], [x1, y1, z], [x0, y1, z]]
}

/// A horizontal square at height y, facing up.
pub fn floor(half: f32, y: f32) -> [[f32; 3]; 4] {
    [
        [-half, y, half],
        [half, y, half],
        [half, y, -half],
        [-half, y, -half],
    ]
}

/// Renders with a fresh GPU context (CI has Mesa llvmpipe; no GPU is skipped silently).
pub fn gpu() -> std::sync::Arc<render::gpu::Gpu> {
    std::sync::Arc::new(
        render::gpu::Gpu::new()
            .expect("a wgpu adapter (install Mesa: libegl-mesa0 libgl1-mesa-dri)"),
    )
}
