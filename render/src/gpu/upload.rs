//! Scene upload: vertex/index buffers and one bind group per texture,
//! created once and shared by every view of the scene.

use super::Gpu;
use crate::scene::{Sampler, Scene, Texture, Vertex};
use wgpu::util::DeviceExt;

/// A scene resident on the GPU.
pub struct GpuScene {
    pub(crate) vertices: wgpu::Buffer,
    pub(crate) indices: wgpu::Buffer,
    /// (double-sided, bind group index, first index, index count).
    pub(crate) draws: Vec<(bool, usize, u32, u32)>,
    pub(crate) bind_groups: Vec<wgpu::BindGroup>,
    pub triangles: usize,
}

/// Whether `scene` fits this adapter: every buffer and texture within its
/// limits, so creation cannot fail validation (which wgpu reports by
/// panicking). The error names the scene file and the element.
pub fn check_limits(limits: &wgpu::Limits, scene: &Scene) -> anyhow::Result<()> {
    let name = scene.path.display();
    for (what, bytes) in [
        (
            "vertex buffer",
            std::mem::size_of_val(scene.vertices.as_slice()) as u64,
        ),
        (
            "index buffer",
            std::mem::size_of_val(scene.indices.as_slice()) as u64,
        ),
    ] {
        if bytes > limits.max_buffer_size {
            anyhow::bail!(
                "{name}: its {what} is {bytes} bytes, above this adapter's largest buffer ({} bytes)",
                limits.max_buffer_size
            );
        }
    }
    let max = limits.max_texture_dimension_2d;
    for (i, t) in scene.textures.iter().enumerate() {
        if t.width == 0 || t.height == 0 || t.width > max || t.height > max {
            anyhow::bail!(
                "{name}: texture {i} is {}x{}, outside this adapter's 2-D textures (1 to {max} texels a side)",
                t.width,
                t.height
            );
        }
        if t.rgba.len() as u64 != t.width as u64 * t.height as u64 * 4 {
            anyhow::bail!(
                "{name}: texture {i} holds {} bytes for {}x{} RGBA",
                t.rgba.len(),
                t.width,
                t.height
            );
        }
    }
    Ok(())
}

impl GpuScene {
    /// Uploads `scene`; a scene beyond the adapter's limits, or one whose
    /// creation the device still refuses (out of memory), is an error
    /// naming the file.
    pub(crate) fn new(
        gpu: &Gpu,
        layout: &wgpu::BindGroupLayout,
        scene: &Scene,
    ) -> anyhow::Result<GpuScene> {
        check_limits(&gpu.limits, scene)?;
        let device = &gpu.device;
        // What the checks cannot foresee (memory) is caught here instead of
        // by wgpu's panicking default handler.
        let memory = device.push_error_scope(wgpu::ErrorFilter::OutOfMemory);
        let validation = device.push_error_scope(wgpu::ErrorFilter::Validation);
        let uploaded = Self::create(gpu, layout, scene);
        // Scopes pop innermost first.
        let validation = pollster::block_on(validation.pop());
        let memory = pollster::block_on(memory.pop());
        if let Some(e) = validation.or(memory) {
            anyhow::bail!("{}: the GPU refused the scene: {e}", scene.path.display());
        }
        Ok(uploaded)
    }

    fn create(gpu: &Gpu, layout: &wgpu::BindGroupLayout, scene: &Scene) -> GpuScene {
        let device = &gpu.device;
        let vertices = device.create_buffer_init(&wgpu::util::BufferInitDescriptor {
            label: Some("scene vertices"),
            contents: bytemuck::cast_slice(&scene.vertices),
            usage: wgpu::BufferUsages::VERTEX,
        });
        let indices = device.create_buffer_init(&wgpu::util::BufferInitDescriptor {
            label: Some("scene indices"),
            contents: bytemuck::cast_slice(&scene.indices),
            usage: wgpu::BufferUsages::INDEX,
        });
        // Bind group 0 is the untextured one (a white texel); texture i is i + 1.
        let white = Texture {
            width: 1,
            height: 1,
            rgba: vec![255; 4],
            sampler: Sampler::default(),
        };
        let bind_groups = std::iter::once(&white)
            .chain(&scene.textures)
            .map(|t| texture_bind_group(gpu, layout, t))
            .collect();
        let draws = scene
            .draws
            .iter()
            .map(|d| {
                (
                    d.double_sided,
                    d.texture.map_or(0, |t| t + 1),
                    d.first_index,
                    d.index_count,
                )
            })
            .collect();
        GpuScene {
            vertices,
            indices,
            draws,
            bind_groups,
            triangles: scene.triangle_count(),
        }
    }
}

pub(crate) const VERTEX_ATTRIBUTES: [wgpu::VertexAttribute; 6] = wgpu::vertex_attr_array![
    0 => Float32x3, 1 => Float32x3, 2 => Float32x2, 3 => Float32x4, 4 => Uint32, 5 => Uint32
];

pub(crate) fn vertex_layout() -> wgpu::VertexBufferLayout<'static> {
    wgpu::VertexBufferLayout {
        array_stride: std::mem::size_of::<Vertex>() as u64,
        step_mode: wgpu::VertexStepMode::Vertex,
        attributes: &VERTEX_ATTRIBUTES,
    }
}

fn address(gl: u32) -> wgpu::AddressMode {
    match gl {
        33071 => wgpu::AddressMode::ClampToEdge,
        33648 => wgpu::AddressMode::MirrorRepeat,
        _ => wgpu::AddressMode::Repeat,
    }
}

/// glTF min filter → (min filter, mipmap filter if the filter uses mips).
fn min_filter(gl: u32) -> (wgpu::FilterMode, Option<wgpu::MipmapFilterMode>) {
    use wgpu::{FilterMode as F, MipmapFilterMode as M};
    match gl {
        9728 => (F::Nearest, None),
        9984 => (F::Nearest, Some(M::Nearest)),
        9985 => (F::Linear, Some(M::Nearest)),
        9986 => (F::Nearest, Some(M::Linear)),
        9987 => (F::Linear, Some(M::Linear)),
        _ => (F::Linear, None),
    }
}

/// Mip chain by repeated 2×2 box filtering (levels are small; CPU is fine).
fn mip_chain(t: &Texture) -> Vec<(u32, u32, Vec<u8>)> {
    let mut levels = vec![(t.width, t.height, t.rgba.clone())];
    while let Some((w, h, px)) = levels.last() {
        if *w == 1 && *h == 1 {
            break;
        }
        let (nw, nh) = ((*w / 2).max(1), (*h / 2).max(1));
        let mut out = vec![0u8; (nw * nh * 4) as usize];
        for y in 0..nh {
            for x in 0..nw {
                for c in 0..4 {
                    let mut sum = 0u32;
                    for (dx, dy) in [(0, 0), (1, 0), (0, 1), (1, 1)] {
                        let sx = (2 * x + dx).min(w - 1);
                        let sy = (2 * y + dy).min(h - 1);
                        sum += px[((sy * w + sx) * 4 + c) as usize] as u32;
                    }
                    out[((y * nw + x) * 4 + c) as usize] = ((sum + 2) / 4) as u8;
                }
            }
        }
        levels.push((nw, nh, out));
    }
    levels
}

fn texture_bind_group(gpu: &Gpu, layout: &wgpu::BindGroupLayout, t: &Texture) -> wgpu::BindGroup {
    let (min, mip) = min_filter(t.sampler.min_filter);
    let levels = if mip.is_some() {
        mip_chain(t)
    } else {
        vec![(t.width, t.height, t.rgba.clone())]
    };
    let texture = gpu.device.create_texture(&wgpu::TextureDescriptor {
        label: Some("base colour"),
        size: wgpu::Extent3d {
            width: t.width,
            height: t.height,
            depth_or_array_layers: 1,
        },
        mip_level_count: levels.len() as u32,
        sample_count: 1,
        dimension: wgpu::TextureDimension::D2,
        // glTF base-colour textures are sRGB-encoded.
        format: wgpu::TextureFormat::Rgba8UnormSrgb,
        usage: wgpu::TextureUsages::TEXTURE_BINDING | wgpu::TextureUsages::COPY_DST,
        view_formats: &[],
    });
    for (level, (w, h, px)) in levels.iter().enumerate() {
        gpu.queue.write_texture(
            wgpu::TexelCopyTextureInfo {
                texture: &texture,
                mip_level: level as u32,
                origin: wgpu::Origin3d::ZERO,
                aspect: wgpu::TextureAspect::All,
            },
            px,
            wgpu::TexelCopyBufferLayout {
                offset: 0,
                bytes_per_row: Some(w * 4),
                rows_per_image: Some(*h),
            },
            wgpu::Extent3d {
                width: *w,
                height: *h,
                depth_or_array_layers: 1,
            },
        );
    }
    let sampler = gpu.device.create_sampler(&wgpu::SamplerDescriptor {
        label: Some("base colour"),
        address_mode_u: address(t.sampler.wrap_s),
        address_mode_v: address(t.sampler.wrap_t),
        mag_filter: if t.sampler.mag_filter == 9728 {
            wgpu::FilterMode::Nearest
        } else {
            wgpu::FilterMode::Linear
        },
        min_filter: min,
        mipmap_filter: mip.unwrap_or(wgpu::MipmapFilterMode::Nearest),
        ..Default::default()
    });
    let view = texture.create_view(&Default::default());
    gpu.device.create_bind_group(&wgpu::BindGroupDescriptor {
        label: Some("base colour"),
        layout,
        entries: &[
            wgpu::BindGroupEntry {
                binding: 0,
                resource: wgpu::BindingResource::TextureView(&view),
            },
            wgpu::BindGroupEntry {
                binding: 1,
                resource: wgpu::BindingResource::Sampler(&sampler),
            },
        ],
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn scenes_beyond_the_adapters_limits_are_refused_naming_the_file_and_texture() {
        let limits = wgpu::Limits::downlevel_webgl2_defaults();
        let max = limits.max_texture_dimension_2d;
        let texture = |w: u32, h: u32| Texture {
            width: w,
            height: h,
            rgba: vec![0; (w * h * 4) as usize],
            sampler: Sampler::default(),
        };
        let scene = |textures: Vec<Texture>| Scene {
            path: "big.glb".into(),
            vertices: vec![],
            indices: vec![],
            draws: vec![],
            textures,
            instances: vec![],
            bounds: crate::scene::Aabb::EMPTY,
            extras: None,
        };
        assert!(check_limits(&limits, &scene(vec![texture(4, 4)])).is_ok());
        let e = check_limits(&limits, &scene(vec![texture(4, 4), texture(max + 1, 1)]))
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("big.glb")
                && e.contains("texture 1")
                && e.contains(&format!("{}x1", max + 1)),
            "{e}"
        );
        let mut short = texture(2, 2);
        short.rgba.pop();
        let e = check_limits(&limits, &scene(vec![short]))
            .unwrap_err()
            .to_string();
        assert!(e.contains("15 bytes for 2x2"), "{e}");
        let tiny = wgpu::Limits {
            max_buffer_size: 8,
            ..limits
        };
        let mut s = scene(vec![]);
        s.indices = vec![0; 3];
        let e = check_limits(&tiny, &s).unwrap_err().to_string();
        assert!(e.contains("index buffer is 12 bytes"), "{e}");
    }

    #[test]
    fn mip_chain_halves_to_one_texel_and_averages() {
        let t = Texture {
            width: 4,
            height: 2,
            rgba: (0..32)
                .map(|i| if (i / 4) % 2 == 0 { 0 } else { 200 })
                .collect(),
            sampler: Sampler::default(),
        };
        let levels = mip_chain(&t);
        let sizes: Vec<_> = levels.iter().map(|l| (l.0, l.1)).collect();
        assert_eq!(sizes, vec![(4, 2), (2, 1), (1, 1)]);
        assert!(levels[2].2.iter().all(|&v| v == 100));
    }
}
