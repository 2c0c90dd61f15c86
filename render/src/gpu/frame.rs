//! One rendered view and how it is written to disk.

use anyhow::{anyhow, Context, Result};
use std::path::Path;

/// Which observations to read back (all three are always rendered; reading
/// back only what is needed is where the time goes on a CPU rasteriser).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Outputs {
    pub rgb: bool,
    pub depth: bool,
    pub mask: bool,
}

impl Outputs {
    pub const ALL: Outputs = Outputs {
        rgb: true,
        depth: true,
        mask: true,
    };
    pub const RGB: Outputs = Outputs {
        rgb: true,
        depth: false,
        mask: false,
    };
    pub const RGB_DEPTH: Outputs = Outputs {
        rgb: true,
        depth: true,
        mask: false,
    };
}

/// A view's observations, row-major from the top-left pixel.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Frame {
    pub width: u32,
    pub height: u32,
    /// sRGB-encoded RGB8, `width * height * 3` bytes.
    pub rgb: Option<Vec<u8>>,
    /// Distance along the optical axis in metres; 0 where nothing was hit.
    pub depth: Option<Vec<f32>>,
    /// Instance id per pixel (see `Scene::instance`); 0 where nothing was hit.
    pub mask: Option<Vec<u32>>,
}

impl Frame {
    pub fn save_rgb(&self, path: &Path) -> Result<()> {
        let rgb = self
            .rgb
            .clone()
            .ok_or_else(|| anyhow!("frame has no RGB"))?;
        let img = image::RgbImage::from_raw(self.width, self.height, rgb)
            .ok_or_else(|| anyhow!("RGB buffer has the wrong size"))?;
        img.save(path)
            .with_context(|| format!("writing {}", path.display()))
    }

    /// 16-bit grayscale PNG in millimetres (the format depth datasets use).
    pub fn save_depth(&self, path: &Path) -> Result<()> {
        let depth = self
            .depth
            .as_ref()
            .ok_or_else(|| anyhow!("frame has no depth"))?;
        let mm: Vec<u16> = depth
            .iter()
            .map(|d| (d * 1000.0).round().clamp(0.0, 65535.0) as u16)
            .collect();
        let img = image::ImageBuffer::<image::Luma<u16>, _>::from_raw(self.width, self.height, mm)
            .ok_or_else(|| anyhow!("depth buffer has the wrong size"))?;
        img.save(path)
            .with_context(|| format!("writing {}", path.display()))
    }

    /// Instance ids as distinct colours (id 0 is black).
    pub fn save_mask(&self, path: &Path) -> Result<()> {
        let mask = self
            .mask
            .as_ref()
            .ok_or_else(|| anyhow!("frame has no mask"))?;
        let rgb: Vec<u8> = mask.iter().flat_map(|&id| id_colour(id)).collect();
        let img = image::RgbImage::from_raw(self.width, self.height, rgb)
            .ok_or_else(|| anyhow!("mask buffer has the wrong size"))?;
        img.save(path)
            .with_context(|| format!("writing {}", path.display()))
    }
}

/// A stable, well-spread colour for an instance id.
pub fn id_colour(id: u32) -> [u8; 3] {
    if id == 0 {
        return [0, 0, 0];
    }
    let h = id.wrapping_mul(0x9E37_79B9);
    [
        (h >> 24) as u8 | 0x20,
        (h >> 16) as u8 | 0x20,
        (h >> 8) as u8 | 0x20,
    ]
}
