//! The models, named as in the paper. Each is one struct per module with
//! `new(vb, cfg)` and `forward`, built from `ModelConfig`.

pub mod aap;
pub mod config;
pub mod encoders;
pub mod heads;
pub mod impact;

pub use aap::Aap;
pub use config::{GoalKind, InputKind, ModelConfig};

#[cfg(test)]
mod tests;
