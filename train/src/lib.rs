//! Models and learning: the Action Adaptive Policy and its parts in candle,
//! checkpoints, and (with later issues) forward-loss pretraining and PPO.
//! Depends on `dataset` and `render`; nothing depends on it but `eval`.

pub mod bench;
pub mod checkpoint;
pub mod encoder;
pub mod envcfg;
pub mod models;
pub mod nn;
pub mod obs;
pub mod optim;
pub mod policy;
pub mod ppo;
pub mod pretrain;
