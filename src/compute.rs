//! `--device` (and `AAP_KERNELS`): where and how models compute.

use anyhow::Result;

/// The compute flags of every command that runs a model.
#[derive(clap::Args, Clone, Debug)]
pub struct ComputeArgs {
    /// Where models run: `cpu`, `cuda[:N]` (a build with `--features cuda`)
    /// or `metal[:N]` (`--features metal`).
    #[arg(long, default_value = "cpu", value_name = "DEVICE")]
    pub device: String,
}

impl Default for ComputeArgs {
    fn default() -> Self {
        ComputeArgs {
            device: "cpu".into(),
        }
    }
}

impl ComputeArgs {
    /// Opens the device and makes it the process's.
    pub fn apply(&self) -> Result<()> {
        let dev = train::device::parse(&self.device)?;
        log::info!("models run on {}", train::device::name(&dev));
        train::device::set(dev);
        Ok(())
    }
}

/// `AAP_KERNELS=fused|composed`: the CPU's implementation of the kernel
/// boundary (`train::nn::ops`); composed is what a GPU runs.
pub fn kernels_from_env() -> Result<()> {
    if let Ok(k) = std::env::var("AAP_KERNELS") {
        let k: train::nn::ops::Kernels = k
            .parse()
            .map_err(|e: String| anyhow::anyhow!("AAP_KERNELS: {e}"))?;
        train::nn::ops::set_kernels(k);
    }
    Ok(())
}
