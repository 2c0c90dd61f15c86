//! Batched offscreen rendering: many camera poses per submit.
//!
//! A batch draws each view into its own layer of array textures, all in one
//! command buffer: one submit and one readback copy per observation for the
//! whole batch. Every view is drawn at the same window coordinates as a
//! single view would be, so a view's pixels do not depend on the batch it
//! was rendered in (an atlas of viewports shifts the rasteriser's
//! arithmetic and moved texture samples by a rounding step).

use super::frame::{Frame, Outputs};
use super::upload::{vertex_layout, GpuScene};
use super::Gpu;
use crate::camera::{Camera, Pose};
use crate::scene::Scene;
use anyhow::{bail, Context, Result};
use std::sync::Arc;

/// One view of a batch: which scene, from where.
#[derive(Clone, Copy)]
pub struct View<'a> {
    pub scene: &'a GpuScene,
    pub pose: Pose,
}

const COLOR_FORMAT: wgpu::TextureFormat = wgpu::TextureFormat::Rgba8UnormSrgb;
/// Linear depth is written as the bits of an f32 into an integer target:
/// GLES drivers need an extension to render to R32Float, not to R32Uint.
const DEPTH_FORMAT: wgpu::TextureFormat = wgpu::TextureFormat::R32Uint;
const MASK_FORMAT: wgpu::TextureFormat = wgpu::TextureFormat::R32Uint;
const ZBUF_FORMAT: wgpu::TextureFormat = wgpu::TextureFormat::Depth32Float;

#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
struct ViewUniform {
    view: [[f32; 4]; 4],
    proj: [[f32; 4]; 4],
}

/// Render targets (one array layer per view) and readback buffers for one
/// view size and batch size, reused across calls.
struct Layers {
    tile: (u32, u32),
    count: u32,
    color: wgpu::Texture,
    depth: wgpu::Texture,
    mask: wgpu::Texture,
    /// Per layer: colour, depth, mask attachment views.
    views: Vec<[wgpu::TextureView; 3]>,
    /// One z-buffer, cleared by every view's pass.
    zbuf: wgpu::TextureView,
    /// Readback for colour, depth, mask (all 4 bytes per pixel).
    readback: [wgpu::Buffer; 3],
    padded_row: u32,
}

impl Layers {
    fn new(device: &wgpu::Device, tile: (u32, u32), count: u32) -> Layers {
        // wgpu's GL backend turns square 2-D textures whose layer count is a
        // multiple of 6 into cube maps (a heuristic in wgpu-hal), and
        // rendering into their layers then yields black frames: allocate
        // one spare layer instead.
        let count = if tile.0 == tile.1 && count.is_multiple_of(6) {
            count + 1
        } else {
            count
        };
        let target = |label, format, extra: wgpu::TextureUsages, layers| {
            device.create_texture(&wgpu::TextureDescriptor {
                label: Some(label),
                size: wgpu::Extent3d {
                    width: tile.0,
                    height: tile.1,
                    depth_or_array_layers: layers,
                },
                mip_level_count: 1,
                sample_count: 1,
                dimension: wgpu::TextureDimension::D2,
                format,
                usage: wgpu::TextureUsages::RENDER_ATTACHMENT | extra,
                view_formats: &[],
            })
        };
        let src = wgpu::TextureUsages::COPY_SRC;
        let color = target("colour", COLOR_FORMAT, src, count);
        let depth = target("depth", DEPTH_FORMAT, src, count);
        let mask = target("mask", MASK_FORMAT, src, count);
        let zbuf = target("z-buffer", ZBUF_FORMAT, wgpu::TextureUsages::empty(), 1)
            .create_view(&Default::default());
        let layer = |t: &wgpu::Texture, i| {
            t.create_view(&wgpu::TextureViewDescriptor {
                dimension: Some(wgpu::TextureViewDimension::D2),
                base_array_layer: i,
                array_layer_count: Some(1),
                ..Default::default()
            })
        };
        let views = (0..count)
            .map(|i| [layer(&color, i), layer(&depth, i), layer(&mask, i)])
            .collect();
        let align = wgpu::COPY_BYTES_PER_ROW_ALIGNMENT;
        let padded_row = (tile.0 * 4).div_ceil(align) * align;
        let readback = ["colour readback", "depth readback", "mask readback"].map(|label| {
            device.create_buffer(&wgpu::BufferDescriptor {
                label: Some(label),
                size: padded_row as u64 * tile.1 as u64 * count as u64,
                usage: wgpu::BufferUsages::COPY_DST | wgpu::BufferUsages::MAP_READ,
                mapped_at_creation: false,
            })
        });
        Layers {
            tile,
            count,
            color,
            depth,
            mask,
            views,
            zbuf,
            readback,
            padded_row,
        }
    }
}

/// Owns the pipeline and reusable targets; renders batches of views.
pub struct Renderer {
    gpu: Arc<Gpu>,
    /// `[writes][double_sided]`: `writes` has bit 0 for depth and bit 1 for
    /// the mask (colour is always written); skipping the stores of what is
    /// not read back is measurable on a CPU rasteriser. Single-sided
    /// (glTF's default) cull back faces.
    pipelines: Vec<[wgpu::RenderPipeline; 2]>,
    view_layout: wgpu::BindGroupLayout,
    texture_layout: wgpu::BindGroupLayout,
    /// Per-view uniforms at a dynamic offset: (buffer, bind group, capacity).
    uniforms: Option<(wgpu::Buffer, wgpu::BindGroup, usize)>,
    uniform_stride: u64,
    layers: Option<Layers>,
}

impl Renderer {
    pub fn new(gpu: Arc<Gpu>) -> Renderer {
        let device = &gpu.device;
        let shader = device.create_shader_module(wgpu::include_wgsl!("shader.wgsl"));
        let view_layout = device.create_bind_group_layout(&wgpu::BindGroupLayoutDescriptor {
            label: Some("view"),
            entries: &[wgpu::BindGroupLayoutEntry {
                binding: 0,
                visibility: wgpu::ShaderStages::VERTEX,
                ty: wgpu::BindingType::Buffer {
                    ty: wgpu::BufferBindingType::Uniform,
                    has_dynamic_offset: true,
                    min_binding_size: wgpu::BufferSize::new(
                        std::mem::size_of::<ViewUniform>() as u64
                    ),
                },
                count: None,
            }],
        });
        let texture_layout = device.create_bind_group_layout(&wgpu::BindGroupLayoutDescriptor {
            label: Some("texture"),
            entries: &[
                wgpu::BindGroupLayoutEntry {
                    binding: 0,
                    visibility: wgpu::ShaderStages::FRAGMENT,
                    ty: wgpu::BindingType::Texture {
                        sample_type: wgpu::TextureSampleType::Float { filterable: true },
                        view_dimension: wgpu::TextureViewDimension::D2,
                        multisampled: false,
                    },
                    count: None,
                },
                wgpu::BindGroupLayoutEntry {
                    binding: 1,
                    visibility: wgpu::ShaderStages::FRAGMENT,
                    ty: wgpu::BindingType::Sampler(wgpu::SamplerBindingType::Filtering),
                    count: None,
                },
            ],
        });
        let layout = device.create_pipeline_layout(&wgpu::PipelineLayoutDescriptor {
            label: Some("scene"),
            bind_group_layouts: &[Some(&view_layout), Some(&texture_layout)],
            immediate_size: 0,
        });
        let target = |format, on: bool| {
            Some(wgpu::ColorTargetState {
                format,
                blend: None,
                write_mask: if on {
                    wgpu::ColorWrites::ALL
                } else {
                    wgpu::ColorWrites::empty()
                },
            })
        };
        let pipeline = |cull_mode, writes: usize| {
            device.create_render_pipeline(&wgpu::RenderPipelineDescriptor {
                label: Some("scene"),
                layout: Some(&layout),
                vertex: wgpu::VertexState {
                    module: &shader,
                    entry_point: Some("vs_main"),
                    compilation_options: Default::default(),
                    buffers: &[Some(vertex_layout())],
                },
                primitive: wgpu::PrimitiveState {
                    cull_mode,
                    ..Default::default()
                },
                depth_stencil: Some(wgpu::DepthStencilState {
                    format: ZBUF_FORMAT,
                    depth_write_enabled: Some(true),
                    depth_compare: Some(wgpu::CompareFunction::Less),
                    stencil: Default::default(),
                    bias: Default::default(),
                }),
                multisample: Default::default(),
                fragment: Some(wgpu::FragmentState {
                    module: &shader,
                    entry_point: Some("fs_main"),
                    compilation_options: Default::default(),
                    targets: &[
                        target(COLOR_FORMAT, true),
                        target(DEPTH_FORMAT, writes & 1 != 0),
                        target(MASK_FORMAT, writes & 2 != 0),
                    ],
                }),
                multiview_mask: None,
                cache: None,
            })
        };
        // glTF: single-sided materials are culled; it also halves the
        // triangles a CPU rasteriser must set up inside closed rooms.
        let pipelines = (0..4)
            .map(|w| [pipeline(Some(wgpu::Face::Back), w), pipeline(None, w)])
            .collect();
        let align = gpu.limits.min_uniform_buffer_offset_alignment as u64;
        let uniform_stride = (std::mem::size_of::<ViewUniform>() as u64).div_ceil(align) * align;
        Renderer {
            gpu,
            pipelines,
            view_layout,
            texture_layout,
            uniforms: None,
            uniform_stride,
            layers: None,
        }
    }

    pub fn gpu(&self) -> &Gpu {
        &self.gpu
    }

    /// Uploads a scene once; any number of views may then share it.
    /// A scene beyond the adapter's limits is an error naming the file.
    pub fn upload(&self, scene: &Scene) -> anyhow::Result<GpuScene> {
        GpuScene::new(&self.gpu, &self.texture_layout, scene)
    }

    /// Renders every view with the same camera intrinsics, in order.
    pub fn render(&mut self, camera: &Camera, views: &[View], out: Outputs) -> Result<Vec<Frame>> {
        camera.validate().map_err(anyhow::Error::msg)?;
        let max = self.gpu.limits.max_texture_dimension_2d;
        let (w, h) = (camera.width, camera.height);
        if w > max || h > max {
            bail!("camera {w}x{h} exceeds this GPU's texture limit {max}");
        }
        let per_batch = self.gpu.limits.max_texture_array_layers.clamp(1, 256) as usize;
        let mut frames = Vec::with_capacity(views.len());
        for chunk in views.chunks(per_batch) {
            frames.extend(self.render_batch(camera, chunk, out)?);
        }
        Ok(frames)
    }

    fn ensure_uniforms(&mut self, n: usize) {
        if self.uniforms.as_ref().is_some_and(|u| u.2 >= n) {
            return;
        }
        let capacity = n.next_power_of_two().max(16);
        let buffer = self.gpu.device.create_buffer(&wgpu::BufferDescriptor {
            label: Some("views"),
            size: self.uniform_stride * capacity as u64,
            usage: wgpu::BufferUsages::UNIFORM | wgpu::BufferUsages::COPY_DST,
            mapped_at_creation: false,
        });
        let group = self
            .gpu
            .device
            .create_bind_group(&wgpu::BindGroupDescriptor {
                label: Some("views"),
                layout: &self.view_layout,
                entries: &[wgpu::BindGroupEntry {
                    binding: 0,
                    resource: wgpu::BindingResource::Buffer(wgpu::BufferBinding {
                        buffer: &buffer,
                        offset: 0,
                        size: wgpu::BufferSize::new(std::mem::size_of::<ViewUniform>() as u64),
                    }),
                }],
            });
        self.uniforms = Some((buffer, group, capacity));
    }

    fn ensure_layers(&mut self, tile: (u32, u32), n: usize) {
        let fits = self
            .layers
            .as_ref()
            .is_some_and(|l| l.tile == tile && l.count as usize >= n);
        if !fits {
            self.layers = Some(Layers::new(&self.gpu.device, tile, n as u32));
        }
    }

    fn render_batch(
        &mut self,
        camera: &Camera,
        views: &[View],
        out: Outputs,
    ) -> Result<Vec<Frame>> {
        let (w, h) = (camera.width, camera.height);
        self.ensure_uniforms(views.len());
        self.ensure_layers((w, h), views.len());
        let (ubuf, ugroup, _) = self.uniforms.as_ref().unwrap();
        let layers = self.layers.as_ref().unwrap();
        let gpu = &self.gpu;

        let proj = camera.projection().to_cols_array_2d();
        let mut bytes = vec![0u8; self.uniform_stride as usize * views.len()];
        for (i, v) in views.iter().enumerate() {
            let u = ViewUniform {
                view: camera.view(&v.pose).to_cols_array_2d(),
                proj,
            };
            let at = i * self.uniform_stride as usize;
            bytes[at..at + std::mem::size_of::<ViewUniform>()]
                .copy_from_slice(bytemuck::bytes_of(&u));
        }
        gpu.queue.write_buffer(ubuf, 0, &bytes);

        let pipelines = &self.pipelines[out.depth as usize | (out.mask as usize) << 1];
        let mut encoder = gpu.device.create_command_encoder(&Default::default());
        let attach = |view, c| {
            Some(wgpu::RenderPassColorAttachment {
                view,
                depth_slice: None,
                resolve_target: None,
                ops: wgpu::Operations {
                    load: wgpu::LoadOp::Clear(c),
                    store: wgpu::StoreOp::Store,
                },
            })
        };
        let none = wgpu::Color::TRANSPARENT;
        for (i, v) in views.iter().enumerate() {
            let [color, depth, mask] = &layers.views[i];
            let attachments = [
                attach(color, wgpu::Color::BLACK),
                attach(depth, none),
                attach(mask, none),
            ];
            let mut pass = encoder.begin_render_pass(&wgpu::RenderPassDescriptor {
                label: Some("view"),
                color_attachments: &attachments,
                depth_stencil_attachment: Some(wgpu::RenderPassDepthStencilAttachment {
                    view: &layers.zbuf,
                    depth_ops: Some(wgpu::Operations {
                        load: wgpu::LoadOp::Clear(1.0),
                        store: wgpu::StoreOp::Discard,
                    }),
                    stencil_ops: None,
                }),
                timestamp_writes: None,
                occlusion_query_set: None,
                multiview_mask: None,
            });
            pass.set_bind_group(0, ugroup, &[(i as u64 * self.uniform_stride) as u32]);
            pass.set_vertex_buffer(0, v.scene.vertices.slice(..));
            pass.set_index_buffer(v.scene.indices.slice(..), wgpu::IndexFormat::Uint32);
            let mut culled = None;
            for &(double, group, first, count) in &v.scene.draws {
                if culled != Some(!double) {
                    pass.set_pipeline(&pipelines[double as usize]);
                    culled = Some(!double);
                }
                pass.set_bind_group(1, &v.scene.bind_groups[group], &[]);
                pass.draw_indexed(first..first + count, 0, 0..1);
            }
        }
        let wanted = [out.rgb, out.depth, out.mask];
        let textures = [&layers.color, &layers.depth, &layers.mask];
        let size = wgpu::Extent3d {
            width: w,
            height: h,
            depth_or_array_layers: views.len() as u32,
        };
        for k in (0..3).filter(|&k| wanted[k]) {
            encoder.copy_texture_to_buffer(
                textures[k].as_image_copy(),
                wgpu::TexelCopyBufferInfo {
                    buffer: &layers.readback[k],
                    layout: wgpu::TexelCopyBufferLayout {
                        offset: 0,
                        bytes_per_row: Some(layers.padded_row),
                        rows_per_image: Some(h),
                    },
                },
                size,
            );
        }
        gpu.queue.submit([encoder.finish()]);
        for k in (0..3).filter(|&k| wanted[k]) {
            layers.readback[k]
                .slice(..)
                .map_async(wgpu::MapMode::Read, |r| {
                    if let Err(e) = r {
                        log::error!("readback failed: {e}");
                    }
                });
        }
        gpu.device
            .poll(wgpu::PollType::wait_indefinitely())
            .context("waiting for the GPU")?;

        let mut frames: Vec<Frame> = (0..views.len())
            .map(|_| Frame {
                width: w,
                height: h,
                ..Default::default()
            })
            .collect();
        for k in (0..3).filter(|&k| wanted[k]) {
            let buf = &layers.readback[k];
            {
                let data = buf.get_mapped_range(..).context("mapping readback")?;
                for (i, frame) in frames.iter_mut().enumerate() {
                    let rows = (0..h).map(|r| {
                        let at = ((i as u32 * h + r) * layers.padded_row) as usize;
                        &data[at..at + (w * 4) as usize]
                    });
                    match k {
                        0 => {
                            let mut rgb = Vec::with_capacity((w * h * 3) as usize);
                            for row in rows {
                                for px in row.chunks_exact(4) {
                                    rgb.extend_from_slice(&px[..3]);
                                }
                            }
                            frame.rgb = Some(rgb);
                        }
                        1 => {
                            let mut d = Vec::with_capacity((w * h) as usize);
                            for row in rows {
                                d.extend(
                                    row.chunks_exact(4)
                                        .map(|b| f32::from_le_bytes(b.try_into().unwrap())),
                                );
                            }
                            frame.depth = Some(d);
                        }
                        _ => {
                            let mut m = Vec::with_capacity((w * h) as usize);
                            for row in rows {
                                m.extend(
                                    row.chunks_exact(4)
                                        .map(|b| u32::from_le_bytes(b.try_into().unwrap())),
                                );
                            }
                            frame.mask = Some(m);
                        }
                    }
                }
            }
            buf.unmap();
        }
        Ok(frames)
    }
}
