//! Evaluation: replay the held-out drift splits with any trained model (or
//! the scripted oracle / a random agent), aggregate the paper's metrics
//! (SR, SPL, clamped soft-SPL, episode length, reward, final distance; ADR
//! and DAU on disabled-action splits) per split and as mean ± std across
//! checkpoints, write them as JSON / CSV / markdown, and turn one result
//! folder per model into a self-contained HTML report with plots, top-down
//! trajectory maps, frame strips and the action-embedding probe.
//!
//! Depends on `train` (models, checkpoints, observation tensors, run
//! folders), `dataset` (shards, splits) and `render` (environments, oracle,
//! renderer, atomic writes). `pipeline` (the whole loop) and the `aap` CLI
//! depend on it.
//!
//! - [`agents`]: who acts (policy through the `Policy` trait, oracle, random).
//! - [`replay`]: one split replayed exactly, per-episode RNG.
//! - [`metrics`]: episode records → split metrics → mean ± std.
//! - [`pooled`]: splits pooled by drift range (narrower error bars).
//! - [`results`]: what an evaluation found; [`result_files`]: its JSON, CSV and markdown files.
//! - [`plots`]: SVG + PNG line charts and scatters (plotters, shipped font).
//! - [`evaluate`]: `aap eval` end to end.
//! - [`report`]: the HTML report ([`summary`]: its first screen); [`examples`]: its maps and frame strips.
//! - [`probe`]: PCA of action embeddings labelled by true effect;
//!   [`decode`]: how well that effect decodes from them (cross-validated ridge).
//! - [`model_card`]: `aap export`, a checkpoint made shippable with its card.
//! - [`bench`]: evaluation speed; untrained checkpoints for tests.

pub mod agents;
pub mod bench;
pub mod curves;
pub mod decode;
pub mod evaluate;
pub mod examples;
pub mod failures;
pub mod metrics;
pub mod model_card;
pub mod per_scene;
pub mod plots;
pub mod pooled;
pub mod probe;
pub mod replay;
pub mod report;
pub mod result_files;
pub mod results;
pub mod split_jobs;
pub mod summary;

pub use evaluate::{evaluate, AgentSpec, EvalConfig, SplitSource};
pub use results::EvalResults;
