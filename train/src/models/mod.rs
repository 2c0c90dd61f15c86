//! The models, named as in the paper. Each is one struct per module with
//! `new(vb, cfg)` and `forward`, built from `ModelConfig`.

pub mod aap;
pub mod baselines;
pub mod config;
pub mod encoders;
pub mod end_gate;
pub mod heads;
pub mod impact;
pub mod meta_rl;
pub mod rma;

pub use aap::{Aap, ActorCriticHead};
pub use baselines::{ActionSemantics, EmbClip, ModelBased};
pub use config::{
    conv_output, FrameEncoder, GoalKind, InitialEmbeddings, InputKind, ModelConfig,
    DEFAULT_CONV_GEOMETRY,
};

use crate::policy::Policy;
use candle_nn::VarBuilder;

/// Model names as the CLI and checkpoints spell them.
pub const MODEL_NAMES: [&str; 7] = [
    "aap",
    "lac",
    "action-semantics",
    "embclip",
    "model-based",
    "rma",
    "meta-rl",
];

/// Builds the model called `name` behind the shared policy interface.
pub fn build(
    name: &str,
    vb: VarBuilder,
    cfg: &ModelConfig,
) -> candle_core::Result<Box<dyn Policy>> {
    let model: Box<dyn Policy> = match name {
        "aap" => Box::new(Aap::new(vb, cfg)?),
        "lac" => Box::new(Aap::lac(vb, cfg)?),
        "action-semantics" => Box::new(ActionSemantics::new(vb, cfg)?),
        "embclip" => Box::new(EmbClip::new(vb, cfg)?),
        "model-based" => Box::new(ModelBased::new(vb, cfg)?),
        "rma" => Box::new(rma::Rma::new(vb, cfg)?),
        "meta-rl" => Box::new(meta_rl::MetaRl::new(vb, cfg)?),
        other => candle_core::bail!("unknown model {other:?}; known: {}", MODEL_NAMES.join(", ")),
    };
    Ok(if cfg.end_gate {
        Box::new(end_gate::EndGate::new(model, cfg)?)
    } else {
        model
    })
}

/// Whether the optimiser trains the parameter `name` of `policy` (built
/// from `cfg`): not a frozen pretrained CNN's, nor one the model's own
/// stage freezes (RMA's second).
pub fn trains(policy: &dyn Policy, cfg: &ModelConfig, name: &str) -> bool {
    policy.trainable(name) && !cfg.is_frozen_parameter(name)
}

#[cfg(test)]
mod tests;
