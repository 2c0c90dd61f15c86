//! The Habitat-like simulator: glTF scenes (loaded or procedurally
//! generated), the headless wgpu renderer that turns camera poses into RGB,
//! metric depth and instance masks, the navigation grid, the drifted
//! actions, the PointNav/ObjectNav tasks and the environments built on them.

pub mod atomic;
pub mod bench;
pub mod camera;
pub mod envs;
pub mod gpu;
pub mod nav;
pub mod play;
pub mod scene;
pub mod sim;
pub mod tasks;
pub mod tour;

pub use camera::{Camera, Pose};
pub use scene::{load_scene, Scene, SceneError};
