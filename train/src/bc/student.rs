//! A trained checkpoint as the student of a DAgger round: it acts in
//! `aap dataset generate --student`, the oracle labels its states, and
//! `aap bc` then trains on them with the earlier data.

use crate::checkpoint::{self, LoadedPolicy};
use crate::models::{GoalKind, InputKind, ModelConfig};
use crate::policy::{Policy, RecState};
use anyhow::{bail, Context, Result};
use candle_core::{Device, Tensor};
use dataset::behaviour::Student;
use dataset::config::DatasetConfig;
use render::envs::nav::NavObs;
use render::sim::TaskKind;
use std::path::Path;

/// A visual navigation policy (PointNav or ObjectNav) acting by its
/// logits, recurrent state per slot.
pub struct PolicyStudent {
    policy: Box<dyn Policy>,
    config: ModelConfig,
    state: Option<RecState>,
    device: Device,
}

impl PolicyStudent {
    /// Loads the checkpoint folder `dir` (any model).
    pub fn load(dir: &Path) -> Result<PolicyStudent> {
        let device = Device::Cpu;
        let LoadedPolicy { meta, policy, .. } = checkpoint::load_policy(dir, &device)?;
        if !matches!(meta.config.input, InputKind::Visual { .. })
            || matches!(meta.config.goal, GoalKind::None)
        {
            bail!(
                "{}: a DAgger student must be a visual PointNav or ObjectNav policy",
                dir.display()
            );
        }
        Ok(PolicyStudent {
            policy,
            config: meta.config,
            state: None,
            device,
        })
    }

    /// The student `cfg.behaviour.student` names, if any: loaded, its
    /// weights' checksum written into (or, if the config has one, checked
    /// against) `behaviour.student_sha256`, its frame size checked against
    /// the camera's.
    pub fn for_dataset(cfg: &mut DatasetConfig) -> Result<Option<PolicyStudent>> {
        let Some(dir) = cfg.behaviour.student.clone() else {
            return Ok(None);
        };
        let student = PolicyStudent::load(&dir)?;
        let (weights, _) = checkpoint::paths(&dir);
        let sha = dataset::manifest::sha256_file(&weights)?;
        match &cfg.behaviour.student_sha256 {
            Some(want) if *want != sha => bail!(
                "{}: its SHA-256 is {sha}, not the behaviour.student_sha256 {want} the config names",
                weights.display()
            ),
            _ => cfg.behaviour.student_sha256 = Some(sha),
        }
        let goal_task = match student.config.goal {
            GoalKind::PointNav => TaskKind::PointNav,
            _ => TaskKind::ObjectNav,
        };
        if goal_task != cfg.task {
            bail!(
                "{}: the student is a {goal_task:?} policy but the dataset's task is {:?}",
                dir.display(),
                cfg.task
            );
        }
        let InputKind::Visual { width, height } = student.config.input else {
            unreachable!("checked on load");
        };
        let cam = (cfg.camera.width as usize, cfg.camera.height as usize);
        if cam != (width, height) {
            bail!(
                "{}: the student takes {width}x{height} frames but the dataset's camera is {}x{}",
                dir.display(),
                cam.0,
                cam.1
            );
        }
        Ok(Some(student))
    }

    fn state(&mut self) -> Result<&mut RecState> {
        self.state
            .as_mut()
            .context("the student acted before a shard began")
    }
}

impl Student for PolicyStudent {
    fn begin(&mut self, slots: usize) -> Result<()> {
        self.state = Some(self.policy.initial_state(slots)?);
        Ok(())
    }

    fn begin_episode(&mut self, slot: usize) -> Result<()> {
        Ok(self.state()?.reset_env(slot)?)
    }

    fn logits(&mut self, obs: &[Option<&NavObs>]) -> Result<Vec<Vec<f32>>> {
        let mut t = crate::obs::nav_slot_tensors(obs, &self.config, &self.device)?;
        t.input = self.policy.preprocess(&t.input)?;
        let state = self.state()?.clone();
        let (out, next) = self.policy.step(&t.as_obs(), &state)?;
        // Detached, as in evaluation: an attached state would keep every
        // step's graph alive.
        self.state = Some(next.detach());
        Ok(out.logits.to_vec2::<f32>()?)
    }

    fn record(&mut self, actions: &[usize]) -> Result<()> {
        let a: Vec<u32> = actions.iter().map(|&a| a as u32).collect();
        let a = Tensor::from_vec(a, actions.len(), &self.device)?;
        let policy = &self.policy;
        let state = self
            .state
            .as_mut()
            .context("the student acted before a shard began")?;
        Ok(policy.record_actions(state, &a)?)
    }
}
