//! `aap bc`.

use anyhow::Result;
use clap::Args;
use std::path::PathBuf;
use train::bc::{behaviour_clone, BcConfig};
use train::ppo::TrainConfig;

#[derive(Args)]
pub struct BcArgs {
    #[command(flatten)]
    pub compute: crate::compute::ComputeArgs,
    /// The training config whose model, sizes, frame encoder, environment
    /// and seed the clone takes (the one `aap train --init` continues with).
    #[arg(long)]
    pub config: PathBuf,
    /// Overrides one config field, as `aap train --set`.
    #[arg(long = "set", value_name = "KEY=VALUE")]
    pub sets: Vec<String>,
    /// Overrides the config's `model`.
    #[arg(long)]
    pub model: Option<String>,
    /// Overrides the config's `seed`.
    #[arg(long)]
    pub seed: Option<u64>,
    /// Training dataset with the oracle's actions (training houses and
    /// drifts); repeat to mix several (the oracle's episodes and DAgger
    /// rounds', episode by episode in proportion to their sizes).
    #[arg(long, required = true)]
    pub data: Vec<PathBuf>,
    /// Validation dataset on the val houses.
    #[arg(long)]
    pub val: PathBuf,
    /// Start from this checkpoint's weights (an earlier round's clone).
    #[arg(long)]
    pub init: Option<PathBuf>,
    /// With --init: continue its Adam moments too.
    #[arg(long)]
    pub init_optimizer: bool,
    /// Output folder: checkpoint/, metrics.jsonl, summary.json.
    #[arg(long)]
    pub out: PathBuf,
    #[arg(long, default_value_t = 2000)]
    pub steps: usize,
    /// Episodes played back side by side (as PPO's envs).
    #[arg(long, default_value_t = 16)]
    pub batch: usize,
    /// Steps per segment (BPTT length); the recurrent state carries
    /// across segments, so episodes are seen whole.
    #[arg(long, default_value_t = 32)]
    pub segment: usize,
    #[arg(value_parser = crate::finite_f64, long, default_value_t = 1e-3)]
    pub lr: f64,
    #[arg(long, default_value_t = 250)]
    pub eval_every: usize,
    #[arg(long, default_value_t = 16)]
    pub val_batches: usize,
}

pub fn run(a: BcArgs) -> Result<()> {
    a.compute.apply()?;
    let mut t = TrainConfig::load_with(&a.config, &a.sets)?;
    if let Some(m) = a.model {
        t.model = m;
    }
    if let Some(s) = a.seed {
        t.seed = s;
    }
    t.validate()?;
    let cfg = BcConfig {
        data: a.data,
        val: a.val,
        out: a.out.clone(),
        init: a.init,
        init_optimizer: a.init_optimizer,
        model: t.model.clone(),
        model_config: t.model_config()?,
        encoder: t.encoder.as_ref().map(|e| e.path.clone()),
        env: t.env_config(),
        steps: a.steps,
        batch: a.batch,
        segment: a.segment,
        lr: a.lr,
        grad_clip: t.ppo.max_grad_norm,
        forward_coef: t.ppo.forward_coef as f64,
        value_coef: t.ppo.value_coef as f64,
        gamma: t.ppo.gamma as f64,
        seed: t.seed,
        eval_every: a.eval_every,
        val_batches: a.val_batches,
    };
    let s = behaviour_clone(&cfg, true)?;
    if let Some(last) = &s.last {
        println!(
            "step {}: train loss {:.4}, val cross-entropy {:.4}, agreement with the oracle {:.1}%, value MSE {:.3}",
            last.step,
            last.train_loss,
            last.val.cross_entropy,
            100.0 * last.val.agreement,
            last.val.value_mse
        );
    }
    println!(
        "checkpoint: {} (aap train --init, aap eval --checkpoint)",
        s.checkpoint.display()
    );
    println!("{}", a.out.join("summary.json").display());
    Ok(())
}
