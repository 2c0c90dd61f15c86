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
        #[arg(value_parser = crate::finite_f64, long, default_value_t = 2.0)]
        seconds: f64,
        #[arg(long)]
        json: bool,
    },
    /// Dataset generation frames/s vs rendering alone, and peak memory.
    Dataset {
        /// Default: the shipped assets/configs/dataset.toml.
        #[arg(long)]
        config: Option<PathBuf>,
        #[arg(long, default_value_t = 32)]
        episodes: usize,
        #[arg(long)]
        json: bool,
    },
    /// Evaluation env steps/s: an untrained model (default ModelConfig)
    /// against the oracle, same episodes.
    Eval {
        #[command(flatten)]
        compute: crate::compute::ComputeArgs,
        /// Default: the first shipped training scene.
        #[arg(long)]
        scene: Option<PathBuf>,
        #[arg(long, default_value = "aap")]
        model: String,
        #[arg(long, default_value_t = 8)]
        envs: usize,
        #[arg(long, default_value_t = 32)]
        episodes: usize,
        #[arg(long, default_value_t = 64)]
        resolution: u32,
        #[arg(long)]
        json: bool,
    },
    /// Training-update samples/s (evaluate_sequence + PPO loss + backward +
    /// Adam): visual AAP at 64², T=32, B=16 and particle AAP, T=128, B=16,
    /// against a baseline model measured in the same run.
    Train {
        #[command(flatten)]
        compute: crate::compute::ComputeArgs,
        /// Models to measure besides the baseline.
        #[arg(long, value_delimiter = ',', default_value = "aap")]
        models: Vec<String>,
        #[arg(long, default_value = "embclip")]
        baseline: String,
        /// Only the cases whose name contains this (`visual`, `particle`).
        #[arg(long)]
        case: Option<String>,
        /// Seconds measured per row (after one warm-up update).
        #[arg(value_parser = crate::finite_f64, long, default_value_t = 3.0)]
        seconds: f64,
        /// Split each update's envs into this many shards, each replayed and
        /// differentiated on its own thread (`ppo.shards` of a training config).
        #[arg(long, default_value_t = 1)]
        shards: usize,
        #[arg(long)]
        json: bool,
    },
    /// Simulator steps/s: navigation without and with rendering, particle env.
    Sim {
        /// Default: the first shipped training scene.
        #[arg(long)]
        scene: Option<PathBuf>,
        /// Seconds measured per row.
        #[arg(value_parser = crate::finite_f64, long, default_value_t = 2.0)]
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
            let path = crate::scene_or_default(scene)?;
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
        BenchCmd::Dataset {
            config,
            episodes,
            json,
        } => {
            let path = config.unwrap_or_else(|| crate::assets_dir().join("configs/dataset.toml"));
            let cfg = dataset::config::DatasetConfig::load(&path)?;
            let scratch =
                std::env::temp_dir().join(format!("aap-bench-dataset-{}", std::process::id()));
            let report = dataset::bench::bench_dataset(&cfg, &[64, 128], episodes, &scratch)?;
            let _ = std::fs::remove_dir_all(&scratch);
            if json {
                println!("{}", serde_json::to_string_pretty(&report)?);
            } else {
                println!("{} — {} envs per batch", report.adapter, report.num_envs);
                for r in &report.rows {
                    println!(
                        "  {0}x{0} {1:>4} episodes {2:>6} frames  {3:>7.0} frames/s  render-only {4:>6.0}/s  ratio {5:.2}  peak RSS {6:.0} MB  {7:.0} B/frame",
                        r.resolution, r.episodes, r.frames, r.frames_per_second, r.render_only_views_per_second, r.ratio_to_rendering, r.peak_rss_mb, r.bytes_per_frame
                    );
                }
            }
            Ok(())
        }
        BenchCmd::Eval {
            scene,
            model,
            envs,
            episodes,
            resolution,
            json,
            compute,
        } => {
            compute.apply()?;
            let path = crate::scene_or_default(scene)?;
            let r = eval::bench::bench_eval(&path, &model, envs, episodes, resolution, resolution)?;
            if json {
                println!("{}", serde_json::to_string_pretty(&r)?);
            } else {
                println!(
                    "{} — {}, {} at {}, {} envs, {} threads",
                    r.adapter, r.scene, r.model, r.resolution, r.envs, r.threads
                );
                for row in &r.rows {
                    println!(
                        "  {:<8} {:>4} episodes {:>6} steps {:>7.2} s {:>8.1} steps/s",
                        row.agent, row.episodes, row.steps, row.seconds, row.steps_per_second
                    );
                }
            }
            Ok(())
        }
        BenchCmd::Train {
            models,
            baseline,
            case,
            seconds,
            shards,
            json,
            compute,
        } => {
            compute.apply()?;
            if shards == 0 {
                anyhow::bail!("--shards must be at least 1");
            }
            let r =
                train::bench::bench_train(&models, &baseline, seconds, case.as_deref(), shards)?;
            if json {
                println!("{}", serde_json::to_string_pretty(&r)?);
            } else {
                println!(
                    "training update, {} threads, {} shard(s), baseline {}",
                    r.threads, r.shards, r.baseline
                );
                println!(
                    "  {:<20} {:<17} {:>4} {:>3} {:>7} {:>8} {:>10} {:>8}",
                    "case", "model", "T", "B", "updates", "s/update", "samples/s", "vs base"
                );
                for row in &r.rows {
                    println!(
                        "  {:<20} {:<17} {:>4} {:>3} {:>7} {:>8.3} {:>10.0} {:>7.2}x",
                        row.case,
                        row.model,
                        row.t,
                        row.b,
                        row.updates,
                        row.seconds_per_update,
                        row.samples_per_second,
                        row.vs_baseline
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
            let path = crate::scene_or_default(scene)?;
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
