//! Visual navigation environments: one (`NavEnv`, the `Env` trait) or many
//! stepping together (`VecNavEnv`) with one batched render per step.

use super::{Env, Step};
use crate::camera::Camera;
use crate::gpu::{Gpu, GpuScene, Outputs, Renderer, View};
use crate::sim::{EpisodeSpec, TaskKind};
use crate::tasks::{NavInfo, NavSim, SceneCache, TaskConfig};
use anyhow::{anyhow, Result};
use rayon::prelude::*;
use std::collections::HashMap;
use std::ops::Range;
use std::sync::Arc;

/// What the agent perceives.
#[derive(Clone, Debug, PartialEq)]
pub struct NavObs {
    /// sRGB RGB8, `camera.width * camera.height * 3`.
    pub rgb: Vec<u8>,
    /// Metres along the optical axis, if the environment renders depth.
    pub depth: Option<Vec<f32>>,
    /// Per pixel, 1 + the ObjectNav category index of the instance seen
    /// there, 0 for anything else (`semantic_classes`); `None` unless the
    /// environment was built `with_semantic`.
    pub semantic: Option<Vec<u8>>,
    /// PointNav GPS+compass (ρ metres, φ radians, positive to the right).
    pub gps_compass: [f32; 2],
    /// ObjectNav target category index.
    pub target: Option<u8>,
    /// Δs of the last action (`NavSim::odometry`; zeros at an episode's start).
    pub odometry: [f32; 3],
}

/// Scene uploads and the renderer, shared by the environments of a run.
struct Eyes {
    renderer: Renderer,
    camera: Camera,
    depth: bool,
    semantic: bool,
    uploads: HashMap<String, GpuScene>,
}

impl Eyes {
    /// Checks the task and camera (the message names the field) and opens a renderer.
    fn new(gpu: Arc<Gpu>, cfg: &TaskConfig, camera: Camera, depth: bool) -> Result<Eyes> {
        cfg.validate().map_err(|e| anyhow!(e))?;
        camera.validate().map_err(|e| anyhow!(e))?;
        Ok(Eyes {
            renderer: Renderer::new(gpu),
            camera,
            depth,
            semantic: false,
            uploads: HashMap::new(),
        })
    }

    fn upload(&mut self, sim: &NavSim) -> Result<()> {
        if !self.uploads.contains_key(&sim.spec.scene) {
            let g = self.renderer.upload(&sim.assets.scene)?;
            self.uploads.insert(sim.spec.scene.clone(), g);
        }
        Ok(())
    }

    /// Renders every sim in one batch and returns their observations.
    fn observe(&mut self, sims: &mut [&mut NavSim]) -> Result<Vec<NavObs>> {
        for s in sims.iter() {
            self.upload(s)?;
        }
        let mask = self.semantic || sims.iter().any(|s| s.spec.task == TaskKind::ObjectNav);
        let outputs = Outputs {
            rgb: true,
            depth: self.depth,
            mask,
        };
        let views: Vec<View> = sims
            .iter()
            .map(|s| View {
                scene: &self.uploads[&s.spec.scene],
                pose: s.pose,
            })
            .collect();
        let frames = self.renderer.render(&self.camera, &views, outputs)?;
        Ok(sims
            .iter_mut()
            .zip(frames)
            .map(|(s, f)| {
                if let Some(m) = &f.mask {
                    s.observe_mask(m, &self.camera);
                }
                let semantic = match (&f.mask, self.semantic) {
                    (Some(m), true) => Some(semantic_classes(m, &s.assets.instance_target)),
                    _ => None,
                };
                NavObs {
                    rgb: f.rgb.unwrap_or_default(),
                    depth: f.depth,
                    semantic,
                    gps_compass: s.gps_compass(),
                    target: s.target(),
                    odometry: s.odometry(),
                }
            })
            .collect())
    }
}

/// N environments stepped together: physics in parallel, one render batch,
/// automatic reset from a stream of episode specs.
pub struct VecNavEnv {
    eyes: Eyes,
    cfg: Arc<TaskConfig>,
    scenes: Arc<SceneCache>,
    sims: Vec<Option<NavSim>>,
    specs: Box<dyn Iterator<Item = EpisodeSpec> + Send>,
}

impl VecNavEnv {
    /// `depth`: also render depth into the observations.
    pub fn new(
        gpu: Arc<Gpu>,
        num_envs: usize,
        cfg: TaskConfig,
        camera: Camera,
        depth: bool,
        specs: impl IntoIterator<Item = EpisodeSpec, IntoIter: Send + 'static>,
    ) -> Result<VecNavEnv> {
        Self::with_scenes(gpu, num_envs, cfg, camera, depth, specs, Arc::default())
    }

    /// Like `new`, sharing loaded scenes (and their cached geodesic fields)
    /// with whoever else holds `scenes`. The cache must have been filled
    /// with the same `cfg`.
    pub fn with_scenes(
        gpu: Arc<Gpu>,
        num_envs: usize,
        cfg: TaskConfig,
        camera: Camera,
        depth: bool,
        specs: impl IntoIterator<Item = EpisodeSpec, IntoIter: Send + 'static>,
        scenes: Arc<SceneCache>,
    ) -> Result<VecNavEnv> {
        if num_envs == 0 {
            return Err(anyhow!("num_envs must be at least 1"));
        }
        Ok(VecNavEnv {
            eyes: Eyes::new(gpu, &cfg, camera, depth)?,
            cfg: Arc::new(cfg),
            scenes,
            sims: (0..num_envs).map(|_| None).collect(),
            specs: Box::new(specs.into_iter()),
        })
    }

    /// Also put the semantic frame (`NavObs::semantic`) into the observations.
    pub fn with_semantic(mut self, on: bool) -> Self {
        self.eyes.semantic = on;
        self
    }

    pub fn num_envs(&self) -> usize {
        self.sims.len()
    }

    /// The running episodes (None where the spec stream has run dry).
    pub fn sims(&self) -> impl Iterator<Item = Option<&NavSim>> {
        self.sims.iter().map(Option::as_ref)
    }

    fn next_sim(&mut self) -> Result<Option<NavSim>> {
        match self.specs.next() {
            None => Ok(None),
            Some(spec) => {
                let assets = self.scenes.get(&spec.scene, &self.cfg)?;
                NavSim::new(assets, spec, self.cfg.clone()).map(Some)
            }
        }
    }

    fn observe_all(&mut self) -> Result<Vec<Option<NavObs>>> {
        self.observe_range(0..self.sims.len())
    }

    /// Renders the slots `envs` in one batch.
    fn observe_range(&mut self, envs: Range<usize>) -> Result<Vec<Option<NavObs>>> {
        let slots = &mut self.sims[envs];
        let mut active: Vec<&mut NavSim> = slots.iter_mut().flatten().collect();
        let mut obs = self.eyes.observe(&mut active)?.into_iter();
        Ok(slots
            .iter()
            .map(|s| s.as_ref().and_then(|_| obs.next()))
            .collect())
    }

    /// Starts an episode in every environment. A slot is None once the spec
    /// stream is exhausted.
    pub fn reset(&mut self) -> Result<Vec<Option<NavObs>>> {
        for k in 0..self.sims.len() {
            self.sims[k] = self.next_sim()?;
        }
        self.observe_all()
    }

    /// Puts every slot back where a run left it: slot k restarts episode
    /// `slots[k].0` and replays its actions `slots[k].1` (the simulator is
    /// deterministic given the spec, so the state is exactly the one left,
    /// noise included). Returns the current observations. The spec stream
    /// continues where the caller positioned it.
    pub fn restore(
        &mut self,
        slots: Vec<(EpisodeSpec, Vec<usize>)>,
    ) -> Result<Vec<Option<NavObs>>> {
        if slots.len() != self.sims.len() {
            return Err(anyhow!(
                "{} saved slots for {} environments",
                slots.len(),
                self.sims.len()
            ));
        }
        for (k, (spec, actions)) in slots.into_iter().enumerate() {
            let assets = self.scenes.get(&spec.scene, &self.cfg)?;
            let id = spec.id;
            let mut sim = NavSim::new(assets, spec, self.cfg.clone())?;
            for &a in &actions {
                if a >= crate::sim::NUM_ACTIONS {
                    return Err(anyhow!("episode {id}: saved action {a} out of range"));
                }
                let (_, t, u, _) = sim.step(a);
                if t || u {
                    return Err(anyhow!(
                        "episode {id}: the saved actions end the episode; the snapshot is not from this run"
                    ));
                }
            }
            self.sims[k] = Some(sim);
        }
        self.observe_all()
    }

    /// Steps every running environment with its action (idle slots ignore
    /// theirs). An environment whose episode ended is reset at once: its
    /// step holds the final `info.episode` and the new episode's first
    /// observation.
    pub fn step(&mut self, actions: &[usize]) -> Result<Vec<Option<Step<NavObs, NavInfo>>>> {
        self.step_range(0..self.sims.len(), actions)
    }

    /// `step` for the slots `envs` only (one action each, in order); the
    /// others stand still. Ended episodes are replaced from the spec stream
    /// in slot order, so stepping `0..k` and then `k..n` draws the same
    /// episodes into the same slots as one `step` of all n.
    pub fn step_range(
        &mut self,
        envs: Range<usize>,
        actions: &[usize],
    ) -> Result<Vec<Option<Step<NavObs, NavInfo>>>> {
        if envs.end > self.sims.len() || envs.start > envs.end {
            return Err(anyhow!("environments {envs:?} of {}", self.sims.len()));
        }
        if actions.len() != envs.len() {
            return Err(anyhow!(
                "{} actions for {} environments",
                actions.len(),
                envs.len()
            ));
        }
        let results: Vec<Option<(f32, bool, bool, NavInfo)>> = self.sims[envs.clone()]
            .par_iter_mut()
            .zip(actions.par_iter())
            .map(|(sim, &a)| sim.as_mut().map(|s| s.step(a)))
            .collect();
        for (k, r) in envs.clone().zip(&results) {
            if matches!(r, Some((_, t, u, _)) if *t || *u) {
                self.sims[k] = self.next_sim()?;
            }
        }
        let obs = self.observe_range(envs)?;
        Ok(results
            .into_iter()
            .zip(obs)
            .map(|(r, o)| match (r, o) {
                (Some((reward, terminated, truncated, info)), Some(obs)) => Some(Step {
                    obs,
                    reward,
                    terminated,
                    truncated,
                    info,
                }),
                // The last episode of a dry stream: its final step has no next observation.
                (Some((reward, terminated, truncated, info)), None) => Some(Step {
                    obs: NavObs {
                        rgb: Vec::new(),
                        depth: None,
                        semantic: None,
                        gps_compass: [0.0; 2],
                        target: None,
                        odometry: [0.0; 3],
                    },
                    reward,
                    terminated,
                    truncated,
                    info,
                }),
                (None, _) => None,
            })
            .collect())
    }
}

/// The semantic frame of an instance mask: per pixel 1 + the ObjectNav
/// category index of the instance there (`instance_target`: mask id →
/// category), 0 for the background and every other instance.
pub fn semantic_classes(mask: &[u32], instance_target: &[Option<u8>]) -> Vec<u8> {
    mask.iter()
        .map(
            |&id| match instance_target.get(id as usize).copied().flatten() {
                Some(c) => c + 1,
                None => 0,
            },
        )
        .collect()
}

/// One visual environment behind the Gymnasium-shaped `Env` trait.
pub struct NavEnv {
    eyes: Eyes,
    cfg: Arc<TaskConfig>,
    scenes: Arc<SceneCache>,
    sim: Option<NavSim>,
}

impl NavEnv {
    pub fn new(gpu: Arc<Gpu>, cfg: TaskConfig, camera: Camera, depth: bool) -> Result<NavEnv> {
        Self::with_scenes(gpu, cfg, camera, depth, Arc::default())
    }

    /// Like `new`, sharing loaded scenes with whoever else holds `scenes`
    /// (e.g. the episode sampler). The cache must be filled with `cfg`.
    pub fn with_scenes(
        gpu: Arc<Gpu>,
        cfg: TaskConfig,
        camera: Camera,
        depth: bool,
        scenes: Arc<SceneCache>,
    ) -> Result<NavEnv> {
        Ok(NavEnv {
            eyes: Eyes::new(gpu, &cfg, camera, depth)?,
            cfg: Arc::new(cfg),
            scenes,
            sim: None,
        })
    }

    /// Also put the semantic frame (`NavObs::semantic`) into the observations.
    pub fn with_semantic(mut self, on: bool) -> Self {
        self.eyes.semantic = on;
        self
    }

    pub fn sim(&self) -> Option<&NavSim> {
        self.sim.as_ref()
    }
}

impl Env for NavEnv {
    type Spec = EpisodeSpec;
    type Obs = NavObs;
    type Info = NavInfo;

    fn num_actions(&self) -> usize {
        crate::sim::NUM_ACTIONS
    }

    fn reset(&mut self, spec: &EpisodeSpec) -> Result<NavObs> {
        let assets = self.scenes.get(&spec.scene, &self.cfg)?;
        let sim = self
            .sim
            .insert(NavSim::new(assets, spec.clone(), self.cfg.clone())?);
        Ok(self.eyes.observe(&mut [sim])?.remove(0))
    }

    fn step(&mut self, action: usize) -> Result<Step<NavObs, NavInfo>> {
        let sim = self
            .sim
            .as_mut()
            .ok_or_else(|| anyhow!("step before reset"))?;
        if sim.is_done() {
            return Err(anyhow!("episode {} has ended: reset first", sim.spec.id));
        }
        let (reward, terminated, truncated, info) = sim.step(action);
        let obs = self.eyes.observe(&mut [sim])?.remove(0);
        Ok(Step {
            obs,
            reward,
            terminated,
            truncated,
            info,
        })
    }
}
