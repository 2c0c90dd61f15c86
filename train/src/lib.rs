//! Models and learning: the Action Adaptive Policy, its baselines and their
//! parts in candle (`models`, on the layers of `nn`, whose hot ops sit
//! behind one kernel boundary, `nn::ops`), checkpoints and run folders
//! (`checkpoint`, `run_dir`), the env→model contract (`obs`), where models
//! run (`device`), and the training stages: the frame encoder's pretext
//! pretraining (`encoder`), forward-loss pretraining (`pretrain`),
//! behaviour cloning from the oracle (`bc`) and PPO (`ppo`).
//! Depends on `dataset` and `render`; `eval`, `pipeline` and the CLI
//! depend on it.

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
