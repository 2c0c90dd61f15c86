//! `aap pretrain`.

use anyhow::{bail, Result};
use clap::Args;
use std::path::PathBuf;
use train::models::ModelConfig;
use train::pretrain::{pretrain, PretrainConfig};

#[derive(Args)]
pub struct PretrainArgs {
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
    #[arg(long, default_value_t = 3e-4)]
    pub lr: f64,
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    #[arg(long, default_value_t = 50)]
    pub eval_every: usize,
    #[arg(long, default_value_t = 8)]
    pub val_batches: usize,
}

pub fn run(a: PretrainArgs) -> Result<()> {
    if a.model != "aap" {
        bail!(
            "--model {:?}: only \"aap\" has an action-impact encoder to pretrain in this build",
            a.model
        );
    }
    let frames = dataset::reader::DatasetReader::open(&a.data)?.frames();
    let model = ModelConfig {
        input: train::models::InputKind::Visual {
            width: frames.width as usize,
            height: frames.height as usize,
        },
        ..ModelConfig::default()
    };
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
