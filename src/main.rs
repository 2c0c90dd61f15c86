//! `aap`: the command line. Parses arguments and calls the crates; no logic
//! of its own lives here.

mod bc_cmd;
mod bench;
mod compute;
mod dataset_cmd;
mod episodes;
mod eval_cmd;
mod experiment_cmd;
mod export_cmd;
mod plot_cmd;
mod pretrain_cmd;
mod quickstart_cmd;
mod render_cmd;
mod report_cmd;
mod scenes;
mod train_cmd;

/// mimalloc instead of glibc malloc: training allocates and frees one large
/// buffer per tensor op; with glibc each big free unmapped pages (page faults,
/// TLB-shootdown IPIs across threads in the profile). Measured in
/// docs/BENCHMARKS.md ("Training update").
#[global_allocator]
static GLOBAL: mimalloc::MiMalloc = mimalloc::MiMalloc;

// mimalloc's own option setter (linked in by libmimalloc-sys; the Rust crate
// does not name the purge options, "for stability").
extern "C" {
    fn mi_option_set(option: std::ffi::c_int, value: std::ffi::c_long);
}
/// `mi_option_purge_delay` in the mimalloc v3 that libmimalloc-sys 0.1.49 builds.
const MI_OPTION_PURGE_DELAY: std::ffi::c_int = 15;

/// Keeps freed memory mapped: by default mimalloc hands it back to the OS
/// after a delay and every update faults it in again, the kernel zeroing
/// each page (a quarter of a particle AAP update in the profile; 52k page
/// faults in 6 s, 0.8k without purging; docs/BENCHMARKS.md). Peak memory
/// is unchanged: only memory that was already in use is kept.
fn keep_freed_memory() {
    // SAFETY: called first thing in `main`, before any other thread exists.
    unsafe { mi_option_set(MI_OPTION_PURGE_DELAY, -1) }
}

use anyhow::Result;
use clap::{Parser, Subcommand};
use std::path::PathBuf;

#[derive(Parser)]
#[command(
    name = "aap",
    version,
    about = "Action Adaptive Policy: navigation robust to action drift"
)]
struct Cli {
    #[command(subcommand)]
    command: Option<Command>,
}

#[derive(Subcommand)]
enum Command {
    /// Generate or inspect scenes.
    #[command(subcommand)]
    Scenes(scenes::ScenesCmd),
    /// Render one view of a scene to PNG files.
    Render(render_cmd::RenderArgs),
    /// The whole loop: dataset, pretraining, PPO, evaluation, HTML report
    /// (what `aap` with no arguments runs).
    Quickstart(quickstart_cmd::QuickstartArgs),
    /// Look around every room of a scene.
    Tour(render_cmd::TourArgs),
    /// Offline datasets: generate, merge, splits, inspect, validate.
    #[command(subcommand)]
    Dataset(dataset_cmd::DatasetCmd),
    /// Sample episode specs.
    #[command(subcommand)]
    Episodes(episodes::EpisodesCmd),
    /// Play an action sequence; writes frames, a top-down map and a GIF of both.
    Play(episodes::PlayArgs),
    /// Pretrain the action-impact encoder on the forward loss from shards.
    Pretrain(pretrain_cmd::PretrainArgs),
    /// Pretrain the frame encoder (the policy's CNN) on depth and egomotion from shards.
    PretrainEncoder(pretrain_cmd::PretrainEncoderArgs),
    /// Behaviour cloning from the drift-aware oracle's actions in shards.
    Bc(bc_cmd::BcArgs),
    /// Fine-tune with PPO + the forward loss in vectorised environments.
    Train(train_cmd::TrainArgs),
    /// Replay held-out drift splits with checkpoints; metrics per split.
    Eval(eval_cmd::EvalArgs),
    /// Make a trained checkpoint shippable: its files and a model card
    /// whose tables come from evaluations of those weights.
    Export(export_cmd::ExportArgs),
    /// One self-contained HTML report comparing evaluation folders.
    Report(report_cmd::ReportArgs),
    /// Experiments: the paper's comparison over models and seeds (resumable).
    #[command(subcommand)]
    Experiment(experiment_cmd::ExperimentCmd),
    /// Training curves of one or more runs as PNG and SVG.
    Plot(plot_cmd::PlotArgs),
    /// Benchmarks (numbers are measured in the run that prints them).
    #[command(subcommand)]
    Bench(bench::BenchCmd),
}

/// The shipped assets: `./assets` when run from the repository, else the
/// copy next to the sources this binary was built from.
/// Every floating-point argument's parser: a number, and finite (NaN or an
/// infinity would be written to spec files as `null`, or poison a run).
pub fn finite_f64(s: &str) -> std::result::Result<f64, String> {
    let v: f64 = s.trim().parse().map_err(|e| format!("{s:?}: {e}"))?;
    if v.is_finite() {
        Ok(v)
    } else {
        Err(format!("{s:?} is not a finite number"))
    }
}

pub fn finite_f32(s: &str) -> std::result::Result<f32, String> {
    let v = finite_f64(s)?;
    if v.abs() > f32::MAX as f64 {
        return Err(format!("{s:?} is out of range"));
    }
    Ok(v as f32)
}

pub fn assets_dir() -> PathBuf {
    let local = PathBuf::from("assets");
    if local.join("scenes").is_dir() {
        local
    } else {
        PathBuf::from(concat!(env!("CARGO_MANIFEST_DIR"), "/assets"))
    }
}

/// `scene` if given, else the first shipped training scene.
pub fn scene_or_default(scene: Option<PathBuf>) -> Result<PathBuf> {
    match scene {
        Some(p) => Ok(p),
        None => default_scene(),
    }
}

/// The first shipped training scene (sorted by name).
pub fn default_scene() -> Result<PathBuf> {
    let dir = assets_dir().join("scenes/train");
    let mut scenes: Vec<PathBuf> = std::fs::read_dir(&dir)
        .map_err(|e| anyhow::anyhow!("{}: {e}", dir.display()))?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.extension().is_some_and(|x| x == "glb"))
        .collect();
    scenes.sort();
    scenes
        .into_iter()
        .next()
        .ok_or_else(|| anyhow::anyhow!("{}: no .glb scenes", dir.display()))
}

fn main() -> Result<()> {
    keep_freed_memory();
    dataset::provenance::set_build_revision(env!("AAP_BUILD_REVISION"));
    env_logger::Builder::from_env(
        env_logger::Env::default().default_filter_or("info,wgpu_core=warn,wgpu_hal=warn,naga=warn"),
    )
    .format_timestamp(None)
    .init();
    let cli = Cli::parse();
    compute::kernels_from_env()?;
    match cli.command {
        None => quickstart_cmd::run(quickstart_cmd::QuickstartArgs::default()),
        Some(Command::Quickstart(args)) => quickstart_cmd::run(args),
        Some(Command::Scenes(cmd)) => scenes::run(cmd),
        Some(Command::Render(args)) => render_cmd::render(args),
        Some(Command::Tour(args)) => render_cmd::tour(args),
        Some(Command::Dataset(cmd)) => dataset_cmd::run(cmd),
        Some(Command::Episodes(cmd)) => episodes::run(cmd),
        Some(Command::Play(args)) => episodes::play(args),
        Some(Command::Pretrain(args)) => pretrain_cmd::run(args),
        Some(Command::PretrainEncoder(args)) => pretrain_cmd::run_encoder(args),
        Some(Command::Bc(args)) => bc_cmd::run(args),
        Some(Command::Train(args)) => train_cmd::run(args),
        Some(Command::Eval(args)) => eval_cmd::run(args),
        Some(Command::Report(args)) => report_cmd::run(args),
        Some(Command::Export(args)) => export_cmd::run(args),
        Some(Command::Plot(args)) => plot_cmd::run(args),
        Some(Command::Experiment(cmd)) => experiment_cmd::run_cmd(cmd),
        Some(Command::Bench(cmd)) => bench::run(cmd),
    }
}
