//! `aap pretrain` and `aap pretrain-encoder`.

use anyhow::{bail, Result};
use clap::Args;
use std::path::PathBuf;
use train::encoder::pretrain::{pretrain_encoder, EncoderPretrainConfig, Target};
use train::models::ModelConfig;
use train::pretrain::{pretrain, PretrainConfig};

#[derive(Args)]
pub struct PretrainArgs {
    #[command(flatten)]
    pub compute: crate::compute::ComputeArgs,
    /// Training dataset folder (from `aap dataset generate`).
    #[arg(long)]
    pub data: PathBuf,
    /// Held-out-drift dataset for validation (e.g. from assets/configs/dataset_val.toml).
    #[arg(long)]
    pub val: PathBuf,
    #[arg(long, default_value = "aap")]
    pub model: String,
    #[arg(long)]
    pub out: PathBuf,
    #[arg(long, default_value_t = 300)]
    pub steps: usize,
    /// Windows per batch.
    #[arg(long, default_value_t = 8)]
    pub batch: usize,
    /// Steps per window.
    #[arg(long, default_value_t = 16)]
    pub window: usize,
    #[arg(value_parser = crate::finite_f64, long, default_value_t = 3e-4)]
    pub lr: f64,
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    #[arg(long, default_value_t = 50)]
    pub eval_every: usize,
    #[arg(long, default_value_t = 8)]
    pub val_batches: usize,
    /// A pretrained frame encoder (`aap pretrain-encoder --out`): the CNN is
    /// loaded from it and frozen.
    #[arg(long)]
    pub encoder: Option<PathBuf>,
}

pub fn run(a: PretrainArgs) -> Result<()> {
    a.compute.apply()?;
    if a.model != "aap" {
        bail!(
            "--model {:?}: only \"aap\" has an action-impact encoder to pretrain in this build",
            a.model
        );
    }
    let data = dataset::reader::DatasetReader::open(&a.data)?;
    let frames = data.frames();
    let mut model = ModelConfig {
        input: train::models::InputKind::Visual {
            width: frames.width as usize,
            height: frames.height as usize,
        },
        ..ModelConfig::default()
    };
    if let Some(e) = &a.encoder {
        let card = train::encoder::read_card(e)?;
        if (card.width, card.height) != (frames.width as usize, frames.height as usize) {
            bail!(
                "--encoder {}: takes {}x{} frames but --data holds {}x{}",
                e.display(),
                card.width,
                card.height,
                frames.width,
                frames.height
            );
        }
        let whose = format!("--data {}'s camera", a.data.display());
        card.check_camera(e, &data.manifest().config.camera, &whose)?;
        card.apply(&mut model, false);
    }
    let cfg = PretrainConfig {
        data: a.data,
        val: a.val,
        out: a.out.clone(),
        steps: a.steps,
        batch: a.batch,
        window: a.window,
        lr: a.lr,
        grad_clip: 1.0,
        seed: a.seed,
        eval_every: a.eval_every,
        val_batches: a.val_batches,
        model,
        encoder: a.encoder,
    };
    let s = pretrain(&cfg, true)?;
    if let Some(last) = &s.last {
        println!(
            "step {}: train MSE {:.4}, val MSE {:.4}",
            last.step, last.train_mse, last.val_mse
        );
        println!(
            "{:<16} {:>7} {:>9} {:>11} {:>11}",
            "bucket", "steps", "AAP", "mean", "per-action"
        );
        for b in &last.buckets {
            println!(
                "{:<16} {:>7} {:>9.4} {:>11.4} {:>11.4}",
                b.bucket, b.steps, b.mse, b.mean_baseline, b.per_action_baseline
            );
        }
    }
    println!("{}", a.out.join("pretrain.json").display());
    Ok(())
}

#[derive(Args)]
pub struct PretrainEncoderArgs {
    #[command(flatten)]
    pub compute: crate::compute::ComputeArgs,
    /// Training dataset folder, stored with depth (`aap dataset generate` with `depth = true`).
    #[arg(long)]
    pub data: PathBuf,
    /// Validation dataset on other houses (chooses the targets and the step).
    #[arg(long)]
    pub val: PathBuf,
    /// Output folder: encoder.safetensors, encoder.json, MODEL_CARD.md, summary.json.
    #[arg(long)]
    pub out: PathBuf,
    /// Pretext targets, comma-separated: depth, egomotion, semantic, free_space
    /// (semantic needs a dataset generated with `semantic = true`, free_space one
    /// with `free_space = true`).
    #[arg(long, value_delimiter = ',', default_value = "depth,egomotion")]
    pub targets: Vec<Target>,
    #[arg(long, default_value_t = 2000)]
    pub steps: usize,
    /// Windows per batch.
    #[arg(long, default_value_t = 16)]
    pub batch: usize,
    /// Consecutive frames per window.
    #[arg(long, default_value_t = 4)]
    pub window: usize,
    #[arg(value_parser = crate::finite_f64, long, default_value_t = 1e-3)]
    pub lr: f64,
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    #[arg(long, default_value_t = 250)]
    pub eval_every: usize,
    #[arg(long, default_value_t = 16)]
    pub val_batches: usize,
    /// Output size of the CNN.
    #[arg(long, default_value_t = 256)]
    pub features: usize,
    /// Output channels of the CNN's three conv layers, comma-separated.
    #[arg(long, value_delimiter = ',', default_values_t = [32, 64, 64])]
    pub conv_channels: Vec<usize>,
    /// Kernel and stride of the three conv layers, as KxS, comma-separated
    /// (no padding; a finer first layer such as 4x2,4x2,4x2 keeps objects of
    /// a few pixels apart at 64x64, at several times the FLOPs).
    #[arg(long, value_delimiter = ',', value_parser = parse_kernel_stride,
          default_values = ["8x4", "4x2", "3x1"])]
    pub conv_geometry: Vec<[usize; 2]>,
    /// G of the semantic target's G×G grid of category presence.
    #[arg(long, default_value_t = train::encoder::pretrain::SEMANTIC_GRID)]
    pub semantic_grid: usize,
    /// With `semantic`: one more detector cell per category, "a pixel of it
    /// within this depth in metres" (needs depth frames); 1.5 covers 90% of
    /// the views ObjectNav's winning `End`s see their target in.
    #[arg(long)]
    pub semantic_near: Option<f32>,
    /// Probe a finished encoder folder instead: its CNN frozen, only the
    /// targets' heads train (a linear probe of its features); writes the
    /// scores (metrics.jsonl, summary.json), no encoder.
    #[arg(long)]
    pub probe: Option<PathBuf>,
    /// Refit a finished encoder folder's detector on --data: its CNN
    /// frozen and unchanged, the detector trained on from the folder's,
    /// and a whole encoder written to --out (the val scores at step 0 are
    /// the old detector's), so policies trained on its features can read
    /// the new detector. Needs --targets semantic and its grid and near depth.
    #[arg(long, conflicts_with = "probe")]
    pub refit: Option<PathBuf>,
}

/// `KxS` (kernel and stride of one conv layer), e.g. `8x4`.
fn parse_kernel_stride(s: &str) -> std::result::Result<[usize; 2], String> {
    let bad = || format!("{s:?}: expected KxS, kernel and stride at least 1 (e.g. 8x4)");
    let (k, st) = s.split_once('x').ok_or_else(bad)?;
    let (k, st): (usize, usize) = (
        k.parse().map_err(|_| bad())?,
        st.parse().map_err(|_| bad())?,
    );
    if k == 0 || st == 0 {
        return Err(bad());
    }
    Ok([k, st])
}

pub fn run_encoder(a: PretrainEncoderArgs) -> Result<()> {
    a.compute.apply()?;
    let cfg = EncoderPretrainConfig {
        data: a.data,
        val: a.val,
        out: a.out.clone(),
        targets: a.targets,
        steps: a.steps,
        batch: a.batch,
        window: a.window,
        lr: a.lr,
        seed: a.seed,
        eval_every: a.eval_every,
        val_batches: a.val_batches,
        features: a.features,
        conv_channels: a
            .conv_channels
            .try_into()
            .map_err(|_| anyhow::anyhow!("--conv-channels takes three numbers"))?,
        conv_geometry: a
            .conv_geometry
            .try_into()
            .map_err(|_| anyhow::anyhow!("--conv-geometry takes three KxS pairs"))?,
        semantic_grid: a.semantic_grid,
        semantic_near: a.semantic_near,
        probe: a.probe,
        refit: a.refit,
        ..EncoderPretrainConfig::default()
    };
    let command = std::env::args().collect::<Vec<_>>().join(" ");
    let s = pretrain_encoder(&cfg, &command, true)?;
    let table = |val: &[train::encoder::pretrain::Score]| {
        println!(
            "{:<10} {:>9} {:>9} {:>10} {:>6} {:>10} {:>9} {:>12}",
            "target",
            "val error",
            "mean",
            "explained",
            "AUC",
            "AUC large",
            "AUC near",
            "AUC blocked"
        );
        for v in val {
            let [auc, large, near, blocked] = v.auc_cells();
            println!(
                "{:<10} {:>9.4} {:>9.4} {:>9.1}% {auc:>6} {large:>10} {near:>9} {blocked:>12}",
                v.target.name(),
                v.loss,
                v.baseline_loss,
                100.0 * v.explained,
            );
        }
    };
    if let Some(start) = &s.start_val {
        println!("step 0 (the detector refit starts from):");
        table(start);
    }
    if let Some(last) = &s.last {
        println!("step {}: train loss {:.4}", last.step, last.train_loss);
        table(&last.val);
    }
    println!("{}", a.out.join("summary.json").display());
    Ok(())
}
