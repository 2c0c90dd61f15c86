//! On-policy PPO fine-tuning with the forward loss (`L = L_PPO + α L_forward`)
//! over vectorised environments, for any model behind the `Policy` trait.

pub mod config;
pub mod envs;
pub mod gae;
#[cfg(test)]
mod gradient_tests;
pub mod log;
pub mod loss;
pub mod rollout;
#[cfg(test)]
mod rollout_tests;
pub mod shards;

pub use config::{EnvSection, PpoConfig, TrainConfig};
pub mod state;
pub mod trainer;

pub use trainer::{train, TrainOptions, TrainSummary, UpdateLog};
