//! `aap bench …`.

use anyhow::Result;
use clap::Subcommand;
use std::path::PathBuf;

#[derive(Subcommand)]
pub enum BenchCmd {
    /// Views/s at 64², 128², 224² with 1 and 16 views per submit.
    Render {
        /// Default: the first shipped training scene.
        #[arg(long)]
        scene: Option<PathBuf>,
        /// Seconds measured per row.
        #[arg(long, default_value_t = 2.0)]
        seconds: f64,
        #[arg(long)]
        json: bool,
    },
    /// Simulator steps/s: navigation without and with rendering, particle env.
    Sim {
        /// Default: the first shipped training scene.
        #[arg(long)]
        scene: Option<PathBuf>,
        /// Seconds measured per row.
        #[arg(long, default_value_t = 2.0)]
        seconds: f64,
        #[arg(long)]
        json: bool,
    },
}

pub fn run(cmd: BenchCmd) -> Result<()> {
    match cmd {
        BenchCmd::Render {
            scene,
            seconds,
            json,
        } => {
            let path = match scene {
                Some(p) => p,
                None => crate::default_scene()?,
            };
            let scene = render::load_scene(&path)?;
            let report = render::bench::bench_render(&scene, seconds, &[1, 16])?;
            if json {
                println!("{}", serde_json::to_string_pretty(&report)?);
            } else {
                println!(
                    "{} — {} ({} triangles), {}",
                    report.adapter, report.scene, report.triangles, report.outputs
                );
                println!(
                    "{:>6} {:>8} {:>10} {:>9}",
                    "res", "batch", "views/s", "vs batch 1"
                );
                for r in &report.rows {
                    println!(
                        "{:>6} {:>8} {:>10.0} {:>9.2}x",
                        format!("{0}²", r.resolution),
                        r.views_per_submit,
                        r.views_per_second,
                        r.speedup_vs_single
                    );
                }
            }
            Ok(())
        }
        BenchCmd::Sim {
            scene,
            seconds,
            json,
        } => {
            let path = match scene {
                Some(p) => p,
                None => crate::default_scene()?,
            };
            let report = render::bench::bench_sim(&path, seconds)?;
            if json {
                println!("{}", serde_json::to_string_pretty(&report)?);
            } else {
                println!("{} — {}", report.adapter, report.scene);
                for r in &report.navigation {
                    println!(
                        "  navigation {:<14} envs {:>3}  {:>10.0} steps/s",
                        r.mode, r.envs, r.steps_per_second
                    );
                }
                println!("  particle: {}", serde_json::to_string(&report.particle)?);
            }
            Ok(())
        }
    }
}
