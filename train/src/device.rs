//! Where models run: `--device cpu|cuda[:N]|metal[:N]` (train, pretrain,
//! bc, eval, bench). The CLI sets the process's device once; every stage
//! puts its model and tensors there. CUDA and Metal need a build with the
//! `cuda` or `metal` cargo feature (candle's backends); on them every op
//! of the kernel boundary (`nn::ops`) runs composed, since the fused
//! kernels are CPU code.

use anyhow::{bail, Result};
use candle_core::Device;
use std::sync::Mutex;

static DEVICE: Mutex<Option<Device>> = Mutex::new(None);

/// Parses a `--device` value into a device, opening it.
pub fn parse(s: &str) -> Result<Device> {
    let (kind, ordinal) = match s.split_once(':') {
        Some((k, n)) => match n.parse::<usize>() {
            Ok(n) => (k, n),
            Err(_) => bail!("--device {s:?}: the part after ':' must be a GPU number"),
        },
        None => (s, 0),
    };
    let opened = match kind {
        "cpu" if ordinal == 0 => return Ok(Device::Cpu),
        "cpu" => bail!("--device {s:?}: the CPU has no number"),
        "cuda" => Device::new_cuda(ordinal),
        "metal" => Device::new_metal(ordinal),
        _ => bail!("--device {s:?}: expected cpu, cuda, cuda:N, metal or metal:N"),
    };
    opened.map_err(|e| {
        let feature = if kind == "cuda" { "cuda" } else { "metal" };
        let built = if kind == "cuda" {
            candle_core::utils::cuda_is_available()
        } else {
            candle_core::utils::metal_is_available()
        };
        if built {
            anyhow::anyhow!("--device {s}: cannot open it: {e}")
        } else {
            anyhow::anyhow!(
                "--device {s}: this build has no {kind} support; rebuild with `cargo build --release --features {feature}`"
            )
        }
    })
}

/// Sets the process's device (the CLI does, from `--device`).
pub fn set(dev: Device) {
    *DEVICE.lock().unwrap() = Some(dev);
}

/// The process's device: the CPU unless `set` chose another.
pub fn current() -> Device {
    DEVICE.lock().unwrap().clone().unwrap_or(Device::Cpu)
}

/// A short name for records (`cpu`, `cuda:0`, `metal:0`).
pub fn name(dev: &Device) -> String {
    match dev.location() {
        candle_core::DeviceLocation::Cpu => "cpu".into(),
        candle_core::DeviceLocation::Cuda { gpu_id } => format!("cuda:{gpu_id}"),
        candle_core::DeviceLocation::Metal { gpu_id } => format!("metal:{gpu_id}"),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn devices_parse_and_a_missing_backend_says_how_to_build_it() {
        assert!(parse("cpu").unwrap().is_cpu());
        assert_eq!(name(&parse("cpu").unwrap()), "cpu");
        for bad in ["gpu", "cpu:1", "cuda:x", ""] {
            assert!(parse(bad).is_err(), "{bad}");
        }
        if !candle_core::utils::cuda_is_available() {
            let e = parse("cuda:0").unwrap_err().to_string();
            assert!(e.contains("--features cuda"), "{e}");
        }
        if !candle_core::utils::metal_is_available() {
            let e = parse("metal").unwrap_err().to_string();
            assert!(e.contains("--features metal"), "{e}");
        }
    }
}
