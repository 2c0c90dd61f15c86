//! The offline dataset pipeline: drifted trajectories rendered in the
//! simulator and written as parquet shards (LeRobot-style: shards plus a
//! JSON manifest), the split files evaluation replays, and readers for the
//! trainer. Depends on `render` only.

pub mod behaviour;
pub mod bench;
pub mod config;
pub mod folder;
pub mod generate;
pub mod manifest;
pub mod provenance;
pub mod reader;
pub mod schema;
pub mod splits;
pub mod validate;
pub mod writer;
