//! Episode specs: everything that determines an episode, and their files.
//!
//! A spec file is JSON Lines (one `EpisodeSpec` per line), so splits of any
//! size stream and diff well; errors name the file and the line.

use crate::camera::Pose;
use anyhow::{bail, Context, Result};
use serde::{Deserialize, Serialize};
use std::io::{BufRead, Write};
use std::path::Path;

#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum TaskKind {
    PointNav,
    ObjectNav,
}

impl std::str::FromStr for TaskKind {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s.to_ascii_lowercase().as_str() {
            "pointnav" => Ok(TaskKind::PointNav),
            "objectnav" => Ok(TaskKind::ObjectNav),
            _ => Err(format!(
                "unknown task {s:?}: expected pointnav or objectnav"
            )),
        }
    }
}

/// Where the agent must go.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Goal {
    /// PointNav: a point on the floor.
    Point { x: f32, z: f32 },
    /// ObjectNav: any instance of a category.
    Object { category: String },
}

/// A drift that replaces the episode's drift from `step` on (the
/// "mid-episode drift change" split; beyond the paper).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct DriftChange {
    pub step: u32,
    pub drift_m: f32,
    pub drift_r: f32,
}

/// Fully determines an episode: replaying it gives the same episode.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct EpisodeSpec {
    pub id: u64,
    /// Scene file, as given to the sampler (relative paths resolve against
    /// the working directory of the run).
    pub scene: String,
    pub task: TaskKind,
    pub start: Pose,
    pub goal: Goal,
    /// Movement drift `d_m`, metres.
    pub drift_m: f32,
    /// Rotation drift `d_r`, degrees.
    pub drift_r: f32,
    /// Bit i set: action i is disabled.
    #[serde(default)]
    pub disabled: u16,
    pub noise_seed: u64,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub drift_change: Option<DriftChange>,
    /// Shortest-path length from the start, metres (L in SPL), as sampled.
    pub geodesic: f32,
}

impl EpisodeSpec {
    /// The drift in force at `step`.
    pub fn drift_at(&self, step: u32) -> (f32, f32) {
        match self.drift_change {
            Some(c) if step >= c.step => (c.drift_m, c.drift_r),
            _ => (self.drift_m, self.drift_r),
        }
    }
}

/// Reads a JSON Lines spec file.
pub fn read_specs(path: &Path) -> Result<Vec<EpisodeSpec>> {
    let file = std::fs::File::open(path).with_context(|| format!("opening {}", path.display()))?;
    parse_specs(std::io::BufReader::new(file), path)
}

/// Episode specs from JSON Lines text read from `path` (named in errors).
pub fn parse_specs(text: impl BufRead, path: &Path) -> Result<Vec<EpisodeSpec>> {
    let mut specs = Vec::new();
    for (n, line) in text.lines().enumerate() {
        let line = line.with_context(|| format!("{}: reading line {}", path.display(), n + 1))?;
        if line.trim().is_empty() {
            continue;
        }
        let spec: EpisodeSpec = serde_json::from_str(&line)
            .with_context(|| format!("{}: line {}: not an episode spec", path.display(), n + 1))?;
        if !(spec.drift_m.is_finite() && spec.drift_r.is_finite() && spec.geodesic.is_finite()) {
            bail!(
                "{}: line {}: drift_m, drift_r and geodesic must be finite",
                path.display(),
                n + 1
            );
        }
        specs.push(spec);
    }
    Ok(specs)
}

/// Writes a spec file atomically (`atomic`), so a killed run never leaves
/// a partial file under the final name.
pub fn write_specs(path: &Path, specs: &[EpisodeSpec]) -> Result<()> {
    if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    }
    crate::atomic::write_atomic_with(path, |tmp| {
        let mut f = std::io::BufWriter::new(
            std::fs::File::create(tmp).with_context(|| format!("creating {}", tmp.display()))?,
        );
        for s in specs {
            serde_json::to_writer(&mut f, s)?;
            f.write_all(b"\n")?;
        }
        Ok(f.flush()?)
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn spec() -> EpisodeSpec {
        EpisodeSpec {
            id: 7,
            scene: "assets/scenes/test/house_3_000.glb".into(),
            task: TaskKind::PointNav,
            start: Pose::new(1.0, 2.0, 90.0),
            goal: Goal::Point { x: 3.0, z: 4.0 },
            drift_m: 0.1,
            drift_r: -15.0,
            disabled: super::super::CLOCKWISE_ROTATIONS,
            noise_seed: 99,
            drift_change: Some(DriftChange {
                step: 10,
                drift_m: 0.0,
                drift_r: 30.0,
            }),
            geodesic: 3.5,
        }
    }

    #[test]
    fn round_trip_and_errors_name_file_and_line() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("a.jsonl");
        let mut b = spec();
        b.goal = Goal::Object {
            category: "Apple".into(),
        };
        b.task = TaskKind::ObjectNav;
        b.drift_change = None;
        write_specs(&p, &[spec(), b.clone()]).unwrap();
        assert_eq!(read_specs(&p).unwrap(), vec![spec(), b]);
        assert_eq!(spec().drift_at(9), (0.1, -15.0));
        assert_eq!(spec().drift_at(10), (0.0, 30.0));
        let mut text = std::fs::read_to_string(&p).unwrap();
        text.push_str("{\"id\": 1}\n");
        std::fs::write(&p, text).unwrap();
        let err = format!("{:#}", read_specs(&p).unwrap_err());
        assert!(err.contains("a.jsonl") && err.contains("line 3"), "{err}");
    }
}
