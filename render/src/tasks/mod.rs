//! PointNav and ObjectNav on top of the scene, the navigation grid and the
//! agent: observations' non-visual parts, reward, success, episode metrics.
//!
//! Reward per step: `-0.01 + 10·success + (d_{t-1} - d_t)` with `d` the
//! geodesic distance to the goal (for ObjectNav, to the nearest point from
//! which an instance of the category counts as reached).

mod assets;
mod episode;
pub mod explore;
pub mod metrics;
pub mod oracle;
pub mod sampler;
pub mod wander;

pub use assets::{SceneAssets, SceneCache};
pub use episode::{NavInfo, NavSim};
pub use metrics::EpisodeMetrics;

use crate::nav::NavConfig;
use crate::sim::Noise;
use serde::{Deserialize, Serialize};

/// RoboTHOR's 12 ObjectNav target categories, in the order of their index.
pub const OBJECTNAV_CATEGORIES: [&str; 12] = crate::scene::procgen::TARGET_CATEGORIES;

/// Index of an ObjectNav category.
pub fn category_index(name: &str) -> Option<u8> {
    OBJECTNAV_CATEGORIES
        .iter()
        .position(|c| *c == name)
        .map(|i| i as u8)
}

/// The side of the floor squares `TaskConfig::coverage_reward` counts, metres.
pub const COVERAGE_CELL: f32 = 0.5;

/// The task's rules, shared by every episode of a run.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct TaskConfig {
    /// Steps after which an episode that has not ended is truncated (default 500).
    pub max_steps: u32,
    /// PointNav: `End` within this geodesic distance of the goal succeeds.
    pub pointnav_success_distance: f32,
    /// ObjectNav: `End` within this distance of a visible instance succeeds.
    pub objectnav_success_distance: f32,
    /// Reward subtracted on every step (default 0.01).
    pub step_penalty: f32,
    /// Reward added when `End` succeeds (default 10).
    pub success_reward: f32,
    /// Reward added on each step that ends in a `COVERAGE_CELL` square of
    /// the floor the episode had not yet visited (default 0: the paper's
    /// reward). An exploration bonus for ObjectNav's search, where the
    /// distance shaping says little until a target is near.
    pub coverage_reward: f32,
    /// Actuator noise added to every move and rotation.
    pub noise: Noise,
    /// How each scene is turned into its navigation grid.
    pub nav: NavConfig,
}

impl Default for TaskConfig {
    fn default() -> Self {
        TaskConfig {
            max_steps: 500,
            pointnav_success_distance: 0.2,
            objectnav_success_distance: 1.0,
            step_penalty: 0.01,
            success_reward: 10.0,
            coverage_reward: 0.0,
            noise: Noise::default(),
            nav: NavConfig::default(),
        }
    }
}

impl TaskConfig {
    /// Checks every field a user can set; the message names the field.
    pub fn validate(&self) -> Result<(), String> {
        if self.max_steps == 0 {
            return Err("task.max_steps must be at least 1".into());
        }
        for (name, v) in [
            ("pointnav_success_distance", self.pointnav_success_distance),
            (
                "objectnav_success_distance",
                self.objectnav_success_distance,
            ),
            ("noise.move_std", self.noise.move_std),
            ("noise.rotate_std", self.noise.rotate_std),
            ("step_penalty", self.step_penalty),
            ("success_reward", self.success_reward),
            ("coverage_reward", self.coverage_reward),
        ] {
            if !(v.is_finite() && v >= 0.0) {
                return Err(format!("task.{name} must be finite and >= 0, got {v}"));
            }
        }
        self.nav.validate().map_err(|e| format!("task.nav: {e}"))
    }
}
