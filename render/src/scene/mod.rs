//! Scenes: what the renderer draws and the navigator walks through.
//!
//! A [`Scene`] is a glTF file flattened into world space: one vertex/index
//! buffer, triangles grouped by material so a view is a handful of draw
//! calls, and one [`Instance`] per glTF node that carries a mesh (its
//! category label and instance id are what the mask and ObjectNav see).
//! Coordinates: Y up, metres, right-handed (glTF's own convention).

mod load;
pub mod procgen;
mod uri;

pub use load::{
    load_scene, load_scene_bytes, MAX_IMAGE_SIDE, MAX_TEXTURE_BYTES, MAX_TRIANGLES, MAX_VERTICES,
};

use serde::Serialize;
use std::path::PathBuf;

/// Why a scene could not be loaded. Every variant names the file, and
/// `Invalid` names the glTF element (mesh/primitive/accessor/... index).
#[derive(Debug, thiserror::Error)]
pub enum SceneError {
    #[error("{file}: {source}")]
    Io {
        file: PathBuf,
        source: std::io::Error,
    },
    #[error("{file}: {element}: {message}")]
    Invalid {
        file: PathBuf,
        element: String,
        message: String,
    },
}

/// One vertex in world space. `color` is linear RGBA with the material's
/// base-colour factor already multiplied in; `instance` is the 1-based id
/// written to the mask; `flags` bit 0 marks unlit materials.
#[repr(C)]
#[derive(Clone, Copy, Debug, PartialEq, bytemuck::Pod, bytemuck::Zeroable)]
pub struct Vertex {
    pub position: [f32; 3],
    pub normal: [f32; 3],
    pub uv: [f32; 2],
    pub color: [f32; 4],
    pub instance: u32,
    pub flags: u32,
}

/// `Vertex::flags` bit: shade without lighting (KHR_materials_unlit).
pub const FLAG_UNLIT: u32 = 1;

/// glTF sampler state, kept as the numbers glTF uses so nothing is lost.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize)]
pub struct Sampler {
    /// 33071 clamp, 33648 mirrored repeat, 10497 repeat.
    pub wrap_s: u32,
    pub wrap_t: u32,
    /// 9728 nearest, 9729 linear.
    pub mag_filter: u32,
    /// 9728/9729 or the 9984..9987 mipmap variants.
    pub min_filter: u32,
}

impl Default for Sampler {
    fn default() -> Self {
        Sampler {
            wrap_s: 10497,
            wrap_t: 10497,
            mag_filter: 9729,
            min_filter: 9729,
        }
    }
}

/// A decoded base-colour texture (sRGB-encoded RGBA8, as glTF stores it).
#[derive(Clone, Debug)]
pub struct Texture {
    pub width: u32,
    pub height: u32,
    pub rgba: Vec<u8>,
    pub sampler: Sampler,
}

/// A contiguous run of `indices` drawn with one texture (`None`: untextured).
/// Single-sided runs (glTF's default) are drawn with back faces culled.
#[derive(Clone, Debug, PartialEq)]
pub struct DrawRange {
    pub texture: Option<usize>,
    pub double_sided: bool,
    pub first_index: u32,
    pub index_count: u32,
}

/// Axis-aligned box in world space.
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub struct Aabb {
    pub min: [f32; 3],
    pub max: [f32; 3],
}

impl Aabb {
    pub const EMPTY: Aabb = Aabb {
        min: [f32::INFINITY; 3],
        max: [f32::NEG_INFINITY; 3],
    };

    pub fn grow(&mut self, p: [f32; 3]) {
        for (k, c) in p.into_iter().enumerate() {
            self.min[k] = self.min[k].min(c);
            self.max[k] = self.max[k].max(c);
        }
    }

    pub fn union(&mut self, other: &Aabb) {
        self.grow(other.min);
        self.grow(other.max);
    }

    pub fn is_empty(&self) -> bool {
        self.min[0] > self.max[0]
    }
}

/// One object in the scene: a glTF node with a mesh.
#[derive(Clone, Debug, Serialize)]
pub struct Instance {
    /// 1-based; 0 in a mask means "no object".
    pub id: u32,
    /// From the node's `extras.category`, else the node name, else the mesh name.
    pub category: String,
    pub name: String,
    pub node: usize,
    pub triangles: usize,
    pub aabb: Aabb,
}

/// A loaded scene, flattened to world space and ready for upload.
#[derive(Clone, Debug)]
pub struct Scene {
    pub path: PathBuf,
    pub vertices: Vec<Vertex>,
    pub indices: Vec<u32>,
    pub draws: Vec<DrawRange>,
    pub textures: Vec<Texture>,
    pub instances: Vec<Instance>,
    pub bounds: Aabb,
    /// The glTF scene's `extras` (procedural houses keep their room list here).
    pub extras: Option<serde_json::Value>,
}

/// What `aap scenes info` prints.
#[derive(Clone, Debug, Serialize)]
pub struct SceneInfo {
    pub path: PathBuf,
    pub triangles: usize,
    pub vertices: usize,
    pub textures: usize,
    pub draw_calls: usize,
    pub bounds: Aabb,
    /// Category name → number of instances, sorted by name.
    pub categories: std::collections::BTreeMap<String, usize>,
    pub instances: Vec<Instance>,
}

/// Scene files (.glb, .gltf) in a folder, sorted; or the path itself if it is a file.
pub fn scene_files(path: &std::path::Path) -> anyhow::Result<Vec<PathBuf>> {
    use anyhow::Context;
    if path.is_file() {
        return Ok(vec![path.to_path_buf()]);
    }
    let mut v: Vec<PathBuf> = std::fs::read_dir(path)
        .with_context(|| format!("reading {}", path.display()))?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.extension().is_some_and(|x| x == "glb" || x == "gltf"))
        .collect();
    v.sort();
    if v.is_empty() {
        anyhow::bail!("{}: no .glb or .gltf scenes", path.display());
    }
    Ok(v)
}

impl Scene {
    pub fn triangle_count(&self) -> usize {
        self.indices.len() / 3
    }

    /// The instance with mask id `id`, if any.
    pub fn instance(&self, id: u32) -> Option<&Instance> {
        id.checked_sub(1)
            .and_then(|i| self.instances.get(i as usize))
    }

    pub fn info(&self) -> SceneInfo {
        let mut categories = std::collections::BTreeMap::new();
        for inst in &self.instances {
            *categories.entry(inst.category.clone()).or_insert(0) += 1;
        }
        SceneInfo {
            path: self.path.clone(),
            triangles: self.triangle_count(),
            vertices: self.vertices.len(),
            textures: self.textures.len(),
            draw_calls: self.draws.len(),
            bounds: self.bounds,
            categories,
            instances: self.instances.clone(),
        }
    }
}
