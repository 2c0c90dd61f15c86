//! `aap render` (one view to PNGs) and `aap tour`.

use anyhow::Result;
use clap::Args;
use render::gpu::{Gpu, Outputs, Renderer, View};
use render::{Camera, Pose};
use std::path::PathBuf;
use std::sync::Arc;

#[derive(Args)]
pub struct CameraArgs {
    #[arg(long, default_value_t = 224)]
    pub width: u32,
    #[arg(long, default_value_t = 224)]
    pub height: u32,
    /// Horizontal field of view, degrees.
    #[arg(value_parser = crate::finite_f32, long, default_value_t = 79.0)]
    pub hfov: f32,
    /// Camera height above the floor, metres.
    #[arg(value_parser = crate::finite_f32, long, default_value_t = 1.5)]
    pub eye_height: f32,
    /// Degrees the camera looks down from horizontal.
    #[arg(value_parser = crate::finite_f32, long, default_value_t = 0.0, allow_hyphen_values = true)]
    pub pitch: f32,
}

impl CameraArgs {
    fn camera(&self) -> Camera {
        Camera {
            width: self.width,
            height: self.height,
            hfov: self.hfov,
            eye_height: self.eye_height,
            pitch: self.pitch,
            ..Camera::default()
        }
    }
}

#[derive(Args)]
pub struct RenderArgs {
    pub scene: PathBuf,
    #[arg(value_parser = crate::finite_f32, long, allow_hyphen_values = true)]
    pub x: f32,
    #[arg(value_parser = crate::finite_f32, long, allow_hyphen_values = true)]
    pub z: f32,
    /// Degrees clockwise seen from above; 0 looks along -Z.
    #[arg(value_parser = crate::finite_f32, long, allow_hyphen_values = true, default_value_t = 0.0)]
    pub yaw: f32,
    #[command(flatten)]
    pub camera: CameraArgs,
    #[arg(long)]
    pub rgb: Option<PathBuf>,
    /// 16-bit PNG, millimetres.
    #[arg(long)]
    pub depth: Option<PathBuf>,
    /// Instance ids as colours.
    #[arg(long)]
    pub mask: Option<PathBuf>,
}

pub fn render(args: RenderArgs) -> Result<()> {
    if args.rgb.is_none() && args.depth.is_none() && args.mask.is_none() {
        anyhow::bail!("nothing to write: give --rgb, --depth and/or --mask");
    }
    let scene = render::load_scene(&args.scene)?;
    let mut renderer = Renderer::new(Arc::new(Gpu::new()?));
    let gpu_scene = renderer.upload(&scene)?;
    let outputs = Outputs {
        rgb: args.rgb.is_some(),
        depth: args.depth.is_some(),
        mask: args.mask.is_some(),
    };
    let view = View {
        scene: &gpu_scene,
        pose: Pose::new(args.x, args.z, args.yaw),
    };
    let frame = renderer
        .render(&args.camera.camera(), &[view], outputs)?
        .remove(0);
    if let Some(p) = &args.rgb {
        frame.save_rgb(p)?;
    }
    if let Some(p) = &args.depth {
        frame.save_depth(p)?;
    }
    if let Some(p) = &args.mask {
        frame.save_mask(p)?;
    }
    Ok(())
}

#[derive(Args)]
pub struct TourArgs {
    /// Default: the first shipped training scene.
    #[arg(long)]
    pub scene: Option<PathBuf>,
    #[arg(long, default_value = "out/tour")]
    pub out: PathBuf,
    /// Headings per stand-point.
    #[arg(long, default_value_t = 8)]
    pub turns: usize,
    #[command(flatten)]
    pub camera: CameraArgs,
}

impl Default for TourArgs {
    fn default() -> Self {
        TourArgs {
            scene: None,
            out: PathBuf::from("out/tour"),
            turns: 8,
            camera: CameraArgs {
                width: 224,
                height: 224,
                hfov: 79.0,
                eye_height: 1.5,
                pitch: 0.0,
            },
        }
    }
}

pub fn tour(args: TourArgs) -> Result<()> {
    let path = crate::scene_or_default(args.scene)?;
    if args.turns == 0 {
        anyhow::bail!("--turns must be at least 1");
    }
    let scene = render::load_scene(&path)?;
    let summary = render::tour::render_tour(&scene, &args.camera.camera(), args.turns, &args.out)?;
    println!(
        "rendered {} views of {} on {} in {:.1}s",
        summary.poses.len(),
        path.display(),
        summary.adapter,
        summary.seconds
    );
    println!("{}", summary.contact_sheet.display());
    Ok(())
}
