//! Which environment a policy was trained in, saved next to its checkpoint
//! (`env.json`) so evaluation rebuilds the same task rules and camera.

use crate::models::{InputKind, ModelConfig};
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

    /// The environment a checkpoint runs in: its `env.json`, else the
    /// defaults for the model's input (a camera of the model's size, hfov
    /// 79°; or the particle task its state width implies).
    pub fn of_checkpoint(dir: &Path, cfg: &ModelConfig) -> Result<EnvConfig> {
        if let Some(e) = EnvConfig::load(dir)? {
            return Ok(e);
        }
        Ok(match cfg.input {
            InputKind::Visual { width, height } => EnvConfig::Nav {
                task: TaskConfig::default(),
                camera: Camera::with_size(width as u32, height as u32),
            },
            InputKind::State { dim } => {
                let task = [ParticleTask::PointNav, ParticleTask::ObjectPush]
                    .into_iter()
                    .find(|t| t.obs_dim() == dim)
                    .with_context(|| {
                        format!(
                            "{}: a state model of width {dim} and no env.json: which particle task?",
                            dir.display()
                        )
                    })?;
                EnvConfig::Particle {
                    task,
                    config: ParticleConfig::default(),
                }
            }
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_checkpoint_without_env_json_gets_its_inputs_defaults() {
        let dir = tempfile::tempdir().unwrap();
        let visual = ModelConfig {
            input: InputKind::Visual {
                width: 32,
                height: 48,
            },
            ..ModelConfig::default()
        };
        match EnvConfig::of_checkpoint(dir.path(), &visual).unwrap() {
            EnvConfig::Nav { task, camera } => {
                assert_eq!(task, TaskConfig::default());
                assert_eq!(camera, Camera::with_size(32, 48));
            }
            e => panic!("{e:?}"),
        }
        let dim = ParticleTask::ObjectPush.obs_dim();
        let got = EnvConfig::of_checkpoint(dir.path(), &ModelConfig::particle(dim)).unwrap();
        assert!(matches!(
            got,
            EnvConfig::Particle {
                task: ParticleTask::ObjectPush,
                ..
            }
        ));
        let err = EnvConfig::of_checkpoint(dir.path(), &ModelConfig::particle(3)).unwrap_err();
        assert!(
            format!("{err:#}").contains("which particle task"),
            "{err:#}"
        );

        // env.json wins over the defaults.
        let saved = EnvConfig::Nav {
            task: TaskConfig::default(),
            camera: Camera {
                pitch: 30.0,
                ..Camera::with_size(64, 64)
            },
        };
        saved.save(dir.path()).unwrap();
        assert_eq!(
            EnvConfig::of_checkpoint(dir.path(), &visual).unwrap(),
            saved
        );
    }
}
