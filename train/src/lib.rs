//! Models and learning: the Action Adaptive Policy and its parts in candle,
//! checkpoints, and the training stages: the frame encoder's pretext
//! pretraining (`encoder`), forward-loss pretraining (`pretrain`),
//! behaviour cloning from the oracle (`bc`) and PPO (`ppo`).
//! Depends on `dataset` and `render`; nothing depends on it but `eval`.

pub mod bc;
pub mod bench;
pub mod checkpoint;
pub mod device;
pub mod encoder;
pub mod envcfg;
pub mod jsonl;
pub mod models;
pub mod nn;
pub mod obs;
pub mod optim;
pub mod policy;
pub mod ppo;
pub mod pretrain;
pub mod run_dir;
pub mod tensorboard;
