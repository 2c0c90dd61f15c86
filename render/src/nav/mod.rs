//! Navigation: where the agent may stand and how far (geodesically) it is
//! from a goal.
//!
//! A [`NavGrid`] is a top-down occupancy grid built from a scene's
//! triangles: a cell is *blocked* when geometry in the agent's height band
//! overlaps it, *free* when its centre is at least `agent_radius` from every
//! blocked cell (the obstacles dilated by a disk), and *navigable* when it
//! is free and in the largest 4-connected free component. A
//! [`DistanceField`] holds, for every navigable cell, the geodesic distance
//! to a goal point or goal region, and answers PointNav/ObjectNav distance,
//! success and reward queries and shortest-path look-ups.
//!
//! Submodules: `geom` (the grid's placement, cell ↔ world), `raster`
//! (triangle → blocked cells), `grid` (the grid and its
//! masks), `geodesic` (Dijkstra over a 32-direction move set, distance
//! fields, line of sight and string pulling).

mod geodesic;
mod geom;
mod grid;
mod raster;
#[cfg(test)]
mod tests;

pub use geodesic::{path_length, DistanceField};
pub use grid::NavGrid;

use serde::{Deserialize, Serialize};
use std::path::PathBuf;

/// How a scene is turned into a navigation grid. Heights are measured from
/// the floor (`floor_y`, or the scene's lowest point when `None`).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct NavConfig {
    /// Cell edge in metres.
    pub cell: f32,
    /// Agent cylinder radius in metres: the centre keeps this far from obstacles.
    pub agent_radius: f32,
    /// Geometry below this height above the floor (rugs, the floor itself) does not block.
    pub min_height: f32,
    /// Geometry above this height (lintels, ceilings) does not block; the eye height.
    pub max_height: f32,
    /// Floor height; `None` uses `scene.bounds.min[1]`.
    pub floor_y: Option<f32>,
}

impl Default for NavConfig {
    fn default() -> Self {
        NavConfig {
            cell: 0.05,
            agent_radius: 0.2,
            min_height: 0.1,
            max_height: 1.5,
            floor_y: None,
        }
    }
}

/// Grids beyond this many cells are refused (a typo in `cell` would
/// otherwise allocate gigabytes).
pub const MAX_CELLS: usize = 50_000_000;

impl NavConfig {
    /// Checks every field; the message names the field and the value.
    pub fn validate(&self) -> Result<(), String> {
        if !(self.cell.is_finite() && self.cell > 0.0) {
            return Err(format!(
                "cell must be a positive number of metres, got {}",
                self.cell
            ));
        }
        if !(self.agent_radius.is_finite() && self.agent_radius >= 0.0) {
            return Err(format!(
                "agent_radius must be a non-negative number of metres, got {}",
                self.agent_radius
            ));
        }
        if !(self.min_height.is_finite() && self.min_height >= 0.0) {
            return Err(format!(
                "min_height must be a non-negative number of metres, got {}",
                self.min_height
            ));
        }
        if !(self.max_height.is_finite() && self.max_height > self.min_height) {
            return Err(format!(
                "max_height must be finite and above min_height ({}), got {}",
                self.min_height, self.max_height
            ));
        }
        if let Some(y) = self.floor_y {
            if !y.is_finite() {
                return Err(format!("floor_y must be finite when set, got {y}"));
            }
        }
        Ok(())
    }
}

/// Why a grid or a field could not be made. Messages name the scene file or
/// the point.
#[derive(Debug, thiserror::Error)]
pub enum NavError {
    #[error("{}: no free cell for an agent anywhere in the scene", scene.display())]
    NoFreeSpace { scene: PathBuf },
    #[error("point ({x}, {z}) is not navigable (blocked, too close to an obstacle, off the grid, or cut off from the main free area)")]
    NotNavigable { x: f32, z: f32 },
    #[error("point ({x}, {z}) cannot reach the goal")]
    Unreachable { x: f32, z: f32 },
    #[error("{}: invalid navigation config: {message}", scene.display())]
    InvalidConfig { scene: PathBuf, message: String },
}

#[cfg(test)]
mod config_tests {
    use super::*;

    #[test]
    fn default_validates_and_bad_fields_are_named() {
        NavConfig::default().validate().unwrap();
        let bad = |f: fn(&mut NavConfig), name: &str| {
            let mut c = NavConfig::default();
            f(&mut c);
            let e = c.validate().unwrap_err();
            assert!(e.contains(name), "{e:?} should name {name}");
        };
        bad(|c| c.cell = 0.0, "cell");
        bad(|c| c.cell = f32::NAN, "cell");
        bad(|c| c.agent_radius = -0.1, "agent_radius");
        bad(|c| c.min_height = -1.0, "min_height");
        bad(|c| c.max_height = 0.05, "max_height");
        bad(|c| c.floor_y = Some(f32::INFINITY), "floor_y");
    }

    #[test]
    fn config_round_trips_through_json() {
        let c = NavConfig {
            floor_y: Some(0.5),
            ..NavConfig::default()
        };
        let s = serde_json::to_string(&c).unwrap();
        let back: NavConfig = serde_json::from_str(&s).unwrap();
        assert_eq!(back, c);
        let partial: NavConfig = serde_json::from_str(r#"{"cell": 0.1}"#).unwrap();
        assert_eq!(partial.cell, 0.1);
        assert_eq!(partial.agent_radius, 0.2);
    }
}
