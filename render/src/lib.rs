//! The Habitat-like simulator: glTF scenes (loaded or procedurally
//! generated) and the headless wgpu renderer that turns camera poses into
//! RGB, metric depth and instance masks.

pub mod camera;
pub mod envs;
pub mod gpu;
pub mod nav;
pub mod scene;
pub mod sim;
pub mod tasks;

pub use camera::{Camera, Pose};
pub use scene::{load_scene, Scene, SceneError};
pub mod bench;
pub mod play;
pub mod tour;
