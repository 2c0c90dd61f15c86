//! Which environment a policy was trained in, saved next to its checkpoint
//! (`env.json`) so evaluation rebuilds the same task rules and camera.

use anyhow::{Context, Result};
use render::camera::Camera;
use render::envs::particle::{ParticleConfig, ParticleTask};
use render::tasks::TaskConfig;
use serde::{Deserialize, Serialize};
use std::path::Path;

pub const ENV_FILE: &str = "env.json";

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(tag = "family", rename_all = "snake_case", deny_unknown_fields)]
pub enum EnvConfig {
    /// Visual PointNav/ObjectNav in the glTF houses.
    Nav { task: TaskConfig, camera: Camera },
    /// The state-only particle environment.
    Particle {
        task: ParticleTask,
        config: ParticleConfig,
    },
}

impl EnvConfig {
    pub fn save(&self, checkpoint: &Path) -> Result<()> {
        render::atomic::write_json_atomic(&checkpoint.join(ENV_FILE), self)
    }

    /// `None` if the checkpoint has no `env.json` (e.g. a pretraining run).
    pub fn load(checkpoint: &Path) -> Result<Option<EnvConfig>> {
        let p = checkpoint.join(ENV_FILE);
        if !p.exists() {
            return Ok(None);
        }
        let bytes = std::fs::read(&p).with_context(|| format!("reading {}", p.display()))?;
        let cfg = serde_json::from_slice(&bytes).with_context(|| format!("{}", p.display()))?;
        Ok(Some(cfg))
    }
}
