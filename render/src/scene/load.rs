//! glTF 2.0 loading with the validation the `gltf` crate leaves out.
//!
//! The crate checks the JSON's structure but not that accessors fit in
//! their buffers or that indices fit the vertex count; reading such a file
//! panics or draws garbage. Every check here names the file and element.

use super::uri::{self, Resolved};
use super::{Aabb, DrawRange, Instance, Sampler, Scene, SceneError, Texture, Vertex, FLAG_UNLIT};
use glam::{Mat3, Mat4, Vec3};
use gltf::accessor::{DataType, Dimensions};
use gltf::mesh::Mode;
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

/// Loads a `.glb` or `.gltf` file (glTF 2.0) into a world-space [`Scene`].
pub fn load_scene(path: &Path) -> Result<Scene, SceneError> {
    let bytes = std::fs::read(path).map_err(|source| SceneError::Io {
        file: path.to_path_buf(),
        source,
    })?;
    Loader::new(path).load(&bytes)
}

/// Loads glTF bytes as if read from `path` (its external files resolve
/// next to it): what `load_scene` does after reading the file.
pub fn load_scene_bytes(bytes: &[u8], path: &Path) -> Result<Scene, SceneError> {
    Loader::new(path).load(bytes)
}

/// What one scene file may hold (checked while loading, before the
/// memory is spent): far above any house (the shipped ones have ~10k
/// triangles and a few small textures), far below what exhausts a machine.
pub const MAX_VERTICES: usize = 1 << 23;
pub const MAX_TRIANGLES: usize = 1 << 23;
/// Decoded RGBA bytes over all textures.
pub const MAX_TEXTURE_BYTES: u64 = 512 << 20;
/// An image's largest side, checked from its header before it is decoded.
pub const MAX_IMAGE_SIDE: u32 = 8192;

struct Loader {
    file: PathBuf,
    base: PathBuf,
    buffers: Vec<Vec<u8>>,
    /// gltf texture index → index into `textures` (decoded on first use).
    texture_map: BTreeMap<usize, usize>,
    /// gltf image index → its decoded (width, height, RGBA): textures that
    /// share an image (other samplers) decode it once.
    images: BTreeMap<usize, (u32, u32, std::sync::Arc<Vec<u8>>)>,
    texture_bytes: u64,
    triangles: usize,
    textures: Vec<Texture>,
    vertices: Vec<Vertex>,
    /// Triangles bucketed by (double-sided, texture) so a view needs one
    /// draw per texture and at most one pipeline switch.
    buckets: BTreeMap<(bool, Option<usize>), Vec<u32>>,
    instances: Vec<Instance>,
}

impl Loader {
    fn new(path: &Path) -> Self {
        let base = path
            .parent()
            .filter(|p| !p.as_os_str().is_empty())
            .unwrap_or(Path::new("."))
            .to_path_buf();
        Loader {
            file: path.to_path_buf(),
            base,
            buffers: Vec::new(),
            texture_map: BTreeMap::new(),
            images: BTreeMap::new(),
            texture_bytes: 0,
            triangles: 0,
            textures: Vec::new(),
            vertices: Vec::new(),
            buckets: BTreeMap::new(),
            instances: Vec::new(),
        }
    }

    fn err(&self, element: impl Into<String>, message: impl Into<String>) -> SceneError {
        SceneError::Invalid {
            file: self.file.clone(),
            element: element.into(),
            message: message.into(),
        }
    }

    fn load(mut self, bytes: &[u8]) -> Result<Scene, SceneError> {
        self.check_version(bytes)?;
        // What the gltf crate takes for granted and panics on (found by
        // fuzzing): checked on the unvalidated document first.
        let unchecked = gltf::Gltf::from_slice_without_validation(bytes)
            .map_err(|e| self.err("document", e.to_string()))?;
        self.check_what_gltf_assumes(unchecked.document.as_json())?;
        let gltf =
            gltf::Gltf::from_slice(bytes).map_err(|e| self.err("document", e.to_string()))?;
        self.load_buffers(&gltf)?;
        self.check_views(&gltf.document)?;

        let scene = gltf
            .document
            .default_scene()
            .or_else(|| gltf.document.scenes().next())
            .ok_or_else(|| self.err("document", "has no scene"))?;
        let mut visited = vec![false; gltf.document.nodes().len()];
        let mut stack: Vec<(gltf::Node, Mat4)> =
            scene.nodes().map(|n| (n, Mat4::IDENTITY)).collect();
        stack.reverse();
        while let Some((node, parent)) = stack.pop() {
            if std::mem::replace(&mut visited[node.index()], true) {
                return Err(self.err(
                    format!("node {}", node.index()),
                    "appears twice in the node hierarchy (a cycle or a shared child)",
                ));
            }
            let world = parent * Mat4::from_cols_array_2d(&node.transform().matrix());
            if !world.is_finite() {
                return Err(self.err(format!("node {}", node.index()), "transform is not finite"));
            }
            if let Some(mesh) = node.mesh() {
                self.add_instance(&node, &mesh, world)?;
            }
            let mut children: Vec<_> = node.children().map(|c| (c, world)).collect();
            children.reverse();
            stack.extend(children);
        }
        self.finish(scene.extras())
    }

    /// gltf-json's validation indexes the accessor a POSITION attribute
    /// names without a bounds check, and `Image::source` unwraps an
    /// image's `mimeType` (required beside `bufferView`) and its `uri`
    /// (required without one): each is an error here instead.
    fn check_what_gltf_assumes(&self, root: &gltf::json::Root) -> Result<(), SceneError> {
        for (i, image) in root.images.iter().enumerate() {
            match (&image.buffer_view, &image.mime_type, &image.uri) {
                (Some(_), None, _) => {
                    return Err(self.err(
                        format!("images[{i}]"),
                        "has a bufferView but no mimeType (required with one)",
                    ))
                }
                (None, _, None) => {
                    return Err(
                        self.err(format!("images[{i}]"), "has neither a uri nor a bufferView")
                    )
                }
                _ => {}
            }
        }
        let n = root.accessors.len();
        for (i, mesh) in root.meshes.iter().enumerate() {
            for (j, prim) in mesh.primitives.iter().enumerate() {
                for (semantic, index) in &prim.attributes {
                    if index.value() >= n {
                        return Err(self.err(
                            format!("meshes[{i}].primitives[{j}].attributes.{semantic:?}"),
                            format!("names accessor {}, but the file has {n}", index.value()),
                        ));
                    }
                }
            }
        }
        Ok(())
    }

    /// glTF 1.0 files parse half-way and fail with a confusing message;
    /// say what is wrong instead.
    fn check_version(&self, bytes: &[u8]) -> Result<(), SceneError> {
        if bytes.len() >= 12 && &bytes[0..4] == b"glTF" {
            let version = u32::from_le_bytes(bytes[4..8].try_into().unwrap());
            if version != 2 {
                return Err(self.err(
                    "GLB header",
                    format!("binary glTF version {version}; only glTF 2.0 is supported"),
                ));
            }
            return Ok(());
        }
        let json: serde_json::Value = serde_json::from_slice(bytes)
            .map_err(|e| self.err("document", format!("neither GLB nor JSON glTF: {e}")))?;
        let version = json
            .get("asset")
            .and_then(|a| a.get("version"))
            .and_then(|v| {
                v.as_str()
                    .map(str::to_owned)
                    .or_else(|| v.as_f64().map(|f| f.to_string()))
            })
            .ok_or_else(|| self.err("asset.version", "missing"))?;
        if !version.starts_with('2') {
            return Err(self.err(
                "asset.version",
                format!("glTF {version}; only glTF 2.0 is supported"),
            ));
        }
        Ok(())
    }

    fn load_buffers(&mut self, gltf: &gltf::Gltf) -> Result<(), SceneError> {
        for buffer in gltf.document.buffers() {
            let element = format!("buffer {}", buffer.index());
            let data = match buffer.source() {
                gltf::buffer::Source::Bin => gltf.blob.clone().ok_or_else(|| {
                    self.err(&element, "refers to the GLB binary chunk, which is missing")
                })?,
                gltf::buffer::Source::Uri(u) => self.read_uri(&element, u)?,
            };
            if data.len() < buffer.length() {
                return Err(self.err(
                    element,
                    format!(
                        "declares {} bytes but holds {}",
                        buffer.length(),
                        data.len()
                    ),
                ));
            }
            self.buffers.push(data);
        }
        Ok(())
    }

    fn read_uri(&self, element: &str, u: &str) -> Result<Vec<u8>, SceneError> {
        match uri::resolve(&self.base, u).map_err(|m| self.err(element, m))? {
            Resolved::Data => gltf::buffer::Data::from_source(gltf::buffer::Source::Uri(u), None)
                .map(|d| d.0)
                .map_err(|e| self.err(element, format!("bad data URI: {e}"))),
            Resolved::File(p) => {
                std::fs::read(&p).map_err(|e| self.err(element, format!("{}: {e}", p.display())))
            }
        }
    }

    fn check_views(&self, doc: &gltf::Document) -> Result<(), SceneError> {
        for view in doc.views() {
            let len = self.buffers[view.buffer().index()].len();
            let end = view.offset().checked_add(view.length());
            if end.is_none_or(|e| e > len) {
                return Err(self.err(
                    format!("bufferView {}", view.index()),
                    format!(
                        "bytes {}..{} exceed buffer {} ({len} bytes)",
                        view.offset(),
                        view.offset().saturating_add(view.length()),
                        view.buffer().index()
                    ),
                ));
            }
        }
        Ok(())
    }

    /// Checks that `acc` has an allowed type and fits inside its bufferView.
    fn check_accessor(
        &self,
        element: &str,
        acc: &gltf::Accessor,
        allowed: &[(DataType, Dimensions)],
    ) -> Result<(), SceneError> {
        let element = format!("{element} (accessor {})", acc.index());
        if !allowed
            .iter()
            .any(|&(t, d)| t == acc.data_type() && d == acc.dimensions())
        {
            return Err(self.err(
                element,
                format!(
                    "has type {:?} {:?}, expected one of {allowed:?}",
                    acc.data_type(),
                    acc.dimensions()
                ),
            ));
        }
        if acc.sparse().is_some() {
            return Err(self.err(element, "sparse accessors are not supported"));
        }
        let view = acc
            .view()
            .ok_or_else(|| self.err(&element, "has no bufferView"))?;
        let elem = acc.size();
        let stride = view.stride().unwrap_or(elem);
        if stride < elem {
            return Err(self.err(element, format!("stride {stride} < element size {elem}")));
        }
        if acc.count() > 0 {
            let need = (acc.count() - 1)
                .checked_mul(stride)
                .and_then(|n| n.checked_add(acc.offset()))
                .and_then(|n| n.checked_add(elem));
            if need.is_none_or(|n| n > view.length()) {
                return Err(self.err(
                    element,
                    format!(
                        "{} elements at offset {} (stride {stride}) exceed bufferView {} ({} bytes)",
                        acc.count(),
                        acc.offset(),
                        view.index(),
                        view.length()
                    ),
                ));
            }
        }
        Ok(())
    }

    fn texture(&mut self, tex: gltf::Texture) -> Result<usize, SceneError> {
        if let Some(&i) = self.texture_map.get(&tex.index()) {
            return Ok(i);
        }
        let image = tex.source();
        let element = format!("texture {} (image {})", tex.index(), image.index());
        let (width, height, rgba) = match self.images.get(&image.index()) {
            Some(decoded) => decoded.clone(),
            None => {
                let decoded = self.decode_image(&element, &image)?;
                self.images.insert(image.index(), decoded.clone());
                decoded
            }
        };
        let s = tex.sampler();
        let sampler = Sampler {
            wrap_s: s.wrap_s().as_gl_enum(),
            wrap_t: s.wrap_t().as_gl_enum(),
            mag_filter: s.mag_filter().map_or(9729, |f| f.as_gl_enum()),
            min_filter: s.min_filter().map_or(9729, |f| f.as_gl_enum()),
        };
        self.textures.push(Texture {
            width,
            height,
            rgba: rgba.as_ref().clone(),
            sampler,
        });
        let i = self.textures.len() - 1;
        self.texture_map.insert(tex.index(), i);
        Ok(i)
    }

    /// Decodes an image, its size checked from the header first and the
    /// decoded bytes counted against `MAX_TEXTURE_BYTES`.
    fn decode_image(
        &mut self,
        element: &str,
        image: &gltf::Image,
    ) -> Result<(u32, u32, std::sync::Arc<Vec<u8>>), SceneError> {
        let bytes = match image.source() {
            gltf::image::Source::View { view, .. } => {
                // Views were checked against their buffers (`check_views`).
                let start = view.offset();
                self.buffers[view.buffer().index()][start..start + view.length()].to_vec()
            }
            gltf::image::Source::Uri { uri, .. } => self.read_uri(element, uri)?,
        };
        let mut reader = image::ImageReader::new(std::io::Cursor::new(&bytes))
            .with_guessed_format()
            .map_err(|e| self.err(element, format!("cannot read: {e}")))?;
        let mut limits = image::Limits::default();
        limits.max_image_width = Some(MAX_IMAGE_SIDE);
        limits.max_image_height = Some(MAX_IMAGE_SIDE);
        reader.limits(limits);
        let rgba = reader
            .decode()
            .map_err(|e| self.err(element, format!("cannot decode: {e}")))?
            .to_rgba8();
        self.texture_bytes += rgba.len() as u64;
        if self.texture_bytes > MAX_TEXTURE_BYTES {
            return Err(self.err(
                element,
                format!("the textures exceed {MAX_TEXTURE_BYTES} decoded bytes"),
            ));
        }
        Ok((
            rgba.width(),
            rgba.height(),
            std::sync::Arc::new(rgba.into_raw()),
        ))
    }

    fn add_instance(
        &mut self,
        node: &gltf::Node,
        mesh: &gltf::Mesh,
        world: Mat4,
    ) -> Result<(), SceneError> {
        let id = self.instances.len() as u32 + 1;
        let first_vertex = self.vertices.len();
        let mut triangles = 0;
        for prim in mesh.primitives() {
            triangles += self.add_primitive(mesh, &prim, world, id)?;
        }
        let mut aabb = Aabb::EMPTY;
        for v in &self.vertices[first_vertex..] {
            aabb.grow(v.position);
        }
        let category = category_of(node)
            .or_else(|| node.name().map(str::to_owned))
            .or_else(|| mesh.name().map(str::to_owned))
            .unwrap_or_else(|| format!("node_{}", node.index()));
        self.instances.push(Instance {
            id,
            name: node
                .name()
                .map(str::to_owned)
                .unwrap_or_else(|| format!("node_{}", node.index())),
            category,
            node: node.index(),
            triangles,
            aabb,
        });
        Ok(())
    }

    /// Appends one primitive's triangles; returns how many.
    fn add_primitive(
        &mut self,
        mesh: &gltf::Mesh,
        prim: &gltf::Primitive,
        world: Mat4,
        instance: u32,
    ) -> Result<usize, SceneError> {
        let element = format!("mesh {} primitive {}", mesh.index(), prim.index());
        let f32v = |d| (DataType::F32, d);
        let pos_acc = prim
            .get(&gltf::Semantic::Positions)
            .ok_or_else(|| self.err(&element, "has no POSITION attribute"))?;
        self.check_accessor(
            &format!("{element} POSITION"),
            &pos_acc,
            &[f32v(Dimensions::Vec3)],
        )?;
        let normal_acc = prim.get(&gltf::Semantic::Normals);
        if let Some(a) = &normal_acc {
            self.check_accessor(&format!("{element} NORMAL"), a, &[f32v(Dimensions::Vec3)])?;
        }
        let material = prim.material();
        let pbr = material.pbr_metallic_roughness();
        let tex_info = pbr.base_color_texture();
        let uv_set = tex_info.as_ref().map_or(0, |t| t.tex_coord());
        let uv_acc = prim.get(&gltf::Semantic::TexCoords(uv_set));
        if let Some(a) = &uv_acc {
            let allowed = [
                f32v(Dimensions::Vec2),
                (DataType::U8, Dimensions::Vec2),
                (DataType::U16, Dimensions::Vec2),
            ];
            self.check_accessor(&format!("{element} TEXCOORD_{uv_set}"), a, &allowed)?;
        }
        let color_acc = prim.get(&gltf::Semantic::Colors(0));
        if let Some(a) = &color_acc {
            let mut allowed = Vec::new();
            for t in [DataType::F32, DataType::U8, DataType::U16] {
                allowed.push((t, Dimensions::Vec3));
                allowed.push((t, Dimensions::Vec4));
            }
            self.check_accessor(&format!("{element} COLOR_0"), a, &allowed)?;
        }
        let count = pos_acc.count();
        let raw_indices: Vec<u32> = match prim.indices() {
            Some(a) => {
                let allowed = [
                    (DataType::U8, Dimensions::Scalar),
                    (DataType::U16, Dimensions::Scalar),
                    (DataType::U32, Dimensions::Scalar),
                ];
                self.check_accessor(&format!("{element} indices"), &a, &allowed)?;
                let buffers = &self.buffers;
                let reader = prim.reader(|b| buffers.get(b.index()).map(Vec::as_slice));
                let idx: Vec<u32> = reader
                    .read_indices()
                    .ok_or_else(|| self.err(&element, "indices cannot be read"))?
                    .into_u32()
                    .collect();
                if let Some((k, &bad)) = idx.iter().enumerate().find(|(_, &i)| i as usize >= count)
                {
                    return Err(self.err(
                        format!("{element} indices (accessor {})", a.index()),
                        format!("index {k} is {bad}, but POSITION has only {count} vertices"),
                    ));
                }
                idx
            }
            None => (0..count as u32).collect(),
        };
        let tris = triangulate(prim.mode(), &raw_indices).map_err(|m| self.err(&element, m))?;
        // Welded (with normals) a primitive adds at most its vertex count;
        // unwelded, three vertices per triangle.
        self.triangles += tris.len();
        let corners = tris.len().saturating_mul(3);
        let added = if normal_acc.is_some() {
            count.min(corners)
        } else {
            corners
        };
        let vertices = self.vertices.len().saturating_add(added);
        if self.triangles > MAX_TRIANGLES || vertices > MAX_VERTICES {
            return Err(self.err(
                &element,
                format!("the scene exceeds {MAX_TRIANGLES} triangles or {MAX_VERTICES} vertices"),
            ));
        }

        let buffers = &self.buffers;
        let reader = prim.reader(|b| buffers.get(b.index()).map(Vec::as_slice));
        let positions: Vec<[f32; 3]> = reader
            .read_positions()
            .map(|p| p.collect())
            .unwrap_or_default();
        let normals: Option<Vec<[f32; 3]>> =
            normal_acc.and(reader.read_normals()).map(|n| n.collect());
        let uvs: Option<Vec<[f32; 2]>> = uv_acc
            .and(reader.read_tex_coords(uv_set))
            .map(|t| t.into_f32().collect());
        let colors: Option<Vec<[f32; 4]>> = color_acc
            .and(reader.read_colors(0))
            .map(|c| c.into_rgba_f32().collect());
        if positions.iter().flatten().any(|c| !c.is_finite()) {
            return Err(self.err(format!("{element} POSITION"), "contains NaN or infinity"));
        }
        // Every attribute has one element per vertex (found by fuzzing: a
        // shorter NORMAL was read past its end).
        let uv_name = format!("TEXCOORD_{uv_set}");
        for (name, n) in [
            ("POSITION", Some(positions.len())),
            ("NORMAL", normals.as_ref().map(Vec::len)),
            (uv_name.as_str(), uvs.as_ref().map(Vec::len)),
            ("COLOR_0", colors.as_ref().map(Vec::len)),
        ] {
            if let Some(n) = n.filter(|&n| n != count) {
                return Err(self.err(
                    format!("{element} {name}"),
                    format!("has {n} elements, but POSITION's accessor counts {count} vertices"),
                ));
            }
        }

        let texture = match tex_info {
            Some(t) => Some(self.texture(t.texture())?),
            None => None,
        };
        let factor = pbr.base_color_factor();
        let flags = if material.unlit() { FLAG_UNLIT } else { 0 };
        let normal_matrix = Mat3::from_mat4(world).inverse().transpose();
        let flip = world.determinant() < 0.0;
        let make = |i: usize, n: Vec3| {
            let p = world.transform_point3(Vec3::from(positions[i]));
            let c = colors.as_ref().map_or([1.0; 4], |c| c[i]);
            Vertex {
                position: p.into(),
                normal: n.normalize_or_zero().into(),
                uv: uvs.as_ref().map_or([0.0; 2], |u| u[i]),
                color: [
                    c[0] * factor[0],
                    c[1] * factor[1],
                    c[2] * factor[2],
                    c[3] * factor[3],
                ],
                instance,
                flags,
            }
        };
        let bucket = self
            .buckets
            .entry((material.double_sided(), texture))
            .or_default();
        match normals {
            Some(normals) => {
                // Shared vertices: emit each referenced vertex once.
                let mut remap = vec![u32::MAX; count];
                for t in &tris {
                    let order = if flip { [t[0], t[2], t[1]] } else { *t };
                    for i in order {
                        let i = i as usize;
                        if remap[i] == u32::MAX {
                            remap[i] = self.vertices.len() as u32;
                            self.vertices
                                .push(make(i, normal_matrix * Vec3::from(normals[i])));
                        }
                        bucket.push(remap[i]);
                    }
                }
            }
            None => {
                // glTF: without normals, shading is flat, so vertices are unwelded.
                for t in &tris {
                    let p: Vec<Vec3> = t
                        .iter()
                        .map(|&i| world.transform_point3(Vec3::from(positions[i as usize])))
                        .collect();
                    let mut n = (p[1] - p[0]).cross(p[2] - p[0]);
                    let order = if flip {
                        n = -n;
                        [t[0], t[2], t[1]]
                    } else {
                        *t
                    };
                    for i in order {
                        bucket.push(self.vertices.len() as u32);
                        self.vertices.push(make(i as usize, n));
                    }
                }
            }
        }
        Ok(tris.len())
    }

    fn finish(self, extras: &gltf::json::Extras) -> Result<Scene, SceneError> {
        let mut indices = Vec::new();
        let mut draws = Vec::new();
        for ((double_sided, texture), idx) in self.buckets {
            if idx.is_empty() {
                continue;
            }
            draws.push(DrawRange {
                texture,
                double_sided,
                first_index: indices.len() as u32,
                index_count: idx.len() as u32,
            });
            indices.extend(idx);
        }
        if indices.is_empty() {
            return Err(SceneError::Invalid {
                file: self.file,
                element: "scene".into(),
                message: "contains no triangles".into(),
            });
        }
        let mut bounds = Aabb::EMPTY;
        for inst in &self.instances {
            if !inst.aabb.is_empty() {
                bounds.union(&inst.aabb);
            }
        }
        Ok(Scene {
            path: self.file,
            vertices: self.vertices,
            indices,
            draws,
            textures: self.textures,
            instances: self.instances,
            bounds,
            extras: extras
                .as_ref()
                .and_then(|raw| serde_json::from_str(raw.get()).ok()),
        })
    }
}

fn category_of(node: &gltf::Node) -> Option<String> {
    let raw = node.extras().as_ref()?;
    let v: serde_json::Value = serde_json::from_str(raw.get()).ok()?;
    v.get("category")?.as_str().map(str::to_owned)
}

/// Turns an index list of any triangle mode into a triangle list.
fn triangulate(mode: Mode, idx: &[u32]) -> Result<Vec<[u32; 3]>, String> {
    match mode {
        Mode::Triangles => {
            if !idx.len().is_multiple_of(3) {
                return Err(format!("TRIANGLES with {} indices, not a multiple of 3", idx.len()));
            }
            Ok(idx.chunks_exact(3).map(|c| [c[0], c[1], c[2]]).collect())
        }
        // Every other strip triangle is wound the other way; swap to keep it CCW.
        Mode::TriangleStrip => Ok((0..idx.len().saturating_sub(2))
            .map(|i| {
                if i % 2 == 0 {
                    [idx[i], idx[i + 1], idx[i + 2]]
                } else {
                    [idx[i + 1], idx[i], idx[i + 2]]
                }
            })
            .collect()),
        Mode::TriangleFan => Ok((1..idx.len().saturating_sub(1))
            .map(|i| [idx[0], idx[i], idx[i + 1]])
            .collect()),
        other => Err(format!(
            "mode {other:?} is not a triangle mode; only TRIANGLES, TRIANGLE_STRIP and TRIANGLE_FAN are supported"
        )),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn strips_and_fans_become_triangle_lists() {
        assert_eq!(
            triangulate(Mode::TriangleStrip, &[0, 1, 2, 3]).unwrap(),
            vec![[0, 1, 2], [2, 1, 3]]
        );
        assert_eq!(
            triangulate(Mode::TriangleFan, &[0, 1, 2, 3]).unwrap(),
            vec![[0, 1, 2], [0, 2, 3]]
        );
        assert!(triangulate(Mode::Lines, &[0, 1])
            .unwrap_err()
            .contains("Lines"));
        assert!(triangulate(Mode::Triangles, &[0, 1]).is_err());
    }
}
