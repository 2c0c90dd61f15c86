//! The headless GPU: adapter choice, scene upload, batched offscreen views.
//!
//! Runs unchanged on Mesa llvmpipe (GL, no display) and on Vulkan GPUs.
//! `WGPU_BACKEND=gl|vulkan` restricts the backends wgpu considers.

mod frame;
mod renderer;
mod upload;

pub use frame::{Frame, Outputs};
pub use renderer::{Renderer, View};
pub use upload::{check_limits, GpuScene};

use anyhow::{anyhow, Context, Result};

/// A device and queue plus what the user should know about them.
pub struct Gpu {
    pub device: wgpu::Device,
    pub queue: wgpu::Queue,
    pub info: wgpu::AdapterInfo,
    pub limits: wgpu::Limits,
}

/// Discrete GPUs first, then integrated, virtual, and CPU rasterisers.
fn rank(info: &wgpu::AdapterInfo) -> u32 {
    let kind = match info.device_type {
        wgpu::DeviceType::DiscreteGpu => 4,
        wgpu::DeviceType::IntegratedGpu => 3,
        wgpu::DeviceType::VirtualGpu => 2,
        wgpu::DeviceType::Cpu => 1,
        wgpu::DeviceType::Other => 0,
    };
    // Same kind: on GPUs prefer Vulkan; on CPU rasterisers prefer GL, which
    // measured ~5-10% faster than lavapipe here (docs/BENCHMARKS.md).
    let preferred = if info.device_type == wgpu::DeviceType::Cpu {
        wgpu::Backend::Gl
    } else {
        wgpu::Backend::Vulkan
    };
    kind * 2 + u32::from(info.backend == preferred)
}

impl Gpu {
    /// Opens the best adapter the environment allows and logs which it is.
    pub fn new() -> Result<Gpu> {
        let desc = wgpu::InstanceDescriptor::new_without_display_handle_from_env();
        let backends = desc.backends;
        let instance = wgpu::Instance::new(desc);
        let adapters = pollster::block_on(instance.enumerate_adapters(backends));
        for a in &adapters {
            let i = a.get_info();
            log::debug!(
                "candidate adapter: {} ({:?}, {:?})",
                i.name,
                i.backend,
                i.device_type
            );
        }
        let adapter = adapters
            .into_iter()
            .filter(|a| {
                let f = a.get_texture_format_features(wgpu::TextureFormat::R32Uint);
                f.allowed_usages
                    .contains(wgpu::TextureUsages::RENDER_ATTACHMENT)
            })
            .max_by_key(|a| rank(&a.get_info()))
            .ok_or_else(|| {
                anyhow!(
                    "no usable GPU adapter (need one that renders to R32Uint). On a CPU-only \
                     machine install Mesa (llvmpipe: libegl-mesa0 libgl1-mesa-dri) or \
                     lavapipe (mesa-vulkan-drivers); WGPU_BACKEND={:?}",
                    std::env::var("WGPU_BACKEND").unwrap_or_default()
                )
            })?;
        let info = adapter.get_info();
        log::info!(
            "GPU adapter: {} ({:?}, {:?}, driver {} {})",
            info.name,
            info.backend,
            info.device_type,
            info.driver,
            info.driver_info
        );
        let limits = adapter.limits();
        let (device, queue) = pollster::block_on(adapter.request_device(&wgpu::DeviceDescriptor {
            label: Some("aap"),
            required_limits: limits.clone(),
            ..Default::default()
        }))
        .with_context(|| format!("opening device on adapter {}", info.name))?;
        Ok(Gpu {
            device,
            queue,
            info,
            limits,
        })
    }

    /// "llvmpipe (LLVM 15.0.6, 256 bits) [Gl, Cpu]"
    pub fn describe(&self) -> String {
        format!(
            "{} [{:?}, {:?}]",
            self.info.name, self.info.backend, self.info.device_type
        )
    }
}
