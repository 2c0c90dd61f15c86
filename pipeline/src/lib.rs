//! Orchestration: the whole loop, above every stage. It generates data
//! (`dataset`), pretrains and trains (`train`), evaluates and reports
//! (`eval`), and records which stage or job finished, so a rerun resumes.
//! Nothing depends on it but the `aap` CLI.
//!
//! - [`quickstart`]: `cargo run --release` — a small dataset, forward-loss
//!   pretraining, PPO, evaluation beside the oracle and the shipped
//!   checkpoints, and the HTML report.
//! - [`experiment`]: `aap experiment paper` — the paper's comparison over
//!   models and seeds as planned jobs in three phases (pretrain, train,
//!   eval), runnable as job arrays on a cluster.

pub mod experiment;
pub mod quickstart;
