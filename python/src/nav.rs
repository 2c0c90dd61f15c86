//! Visual PointNav / ObjectNav in glTF houses: `NavEnv` (one episode at a
//! time, Gymnasium's `Env`) and `NavVecEnv` (N environments, one batched
//! render a step, autoreset from the episode stream as `VecNavEnv` does).
//! Episodes are sampled by the trainer's own stream (`NavSpecStream`), so a
//! Python run sees the episodes `aap train` would under the same seed.

use crate::obs::{nav_batch, nav_obs};
use crate::{bad, err};
use numpy::IntoPyArray;
use pyo3::prelude::*;
use pyo3::types::PyDict;
use render::camera::Camera;
use render::envs::nav::{NavEnv as RustNavEnv, VecNavEnv};
use render::envs::Env;
use render::gpu::Gpu;
use render::sim::{EpisodeSpec, TaskKind};
use render::tasks::sampler::{DriftDist, SamplerConfig};
use render::tasks::TaskConfig;
use std::path::PathBuf;
use std::sync::Arc;
use train::ppo::envs::NavSpecStream;

/// What the constructor arguments build: the task rules, camera, drift.
struct Settings {
    task: TaskKind,
    rules: TaskConfig,
    camera: Camera,
    drift: DriftDist,
}

#[allow(clippy::too_many_arguments)]
fn settings(
    task: &str,
    width: u32,
    height: u32,
    hfov: f32,
    pitch: f32,
    drift_m: (f32, f32),
    drift_r: (f32, f32),
    disabled: u16,
    max_steps: u32,
) -> PyResult<Settings> {
    let task = match task {
        "pointnav" => TaskKind::PointNav,
        "objectnav" => TaskKind::ObjectNav,
        t => {
            return Err(bad(format!(
                "task {t:?}: expected \"pointnav\" or \"objectnav\""
            )))
        }
    };
    let drift = DriftDist {
        disabled,
        ..DriftDist::uniform(drift_m, drift_r)
    };
    drift.validate().map_err(bad)?;
    let rules = TaskConfig {
        max_steps,
        ..TaskConfig::default()
    };
    rules.validate().map_err(bad)?;
    let camera = Camera {
        width,
        height,
        hfov,
        pitch,
        ..Camera::default()
    };
    camera.validate().map_err(bad)?;
    Ok(Settings {
        task,
        rules,
        camera,
        drift,
    })
}

fn stream(scenes: &std::path::Path, s: &Settings, seed: u64) -> PyResult<NavSpecStream> {
    NavSpecStream::new(
        scenes,
        s.task,
        &s.rules,
        SamplerConfig::default(),
        s.drift,
        seed,
    )
    .map_err(err)
}

/// `info` of a step: Δs, collision, pose, distance, success and, at the
/// end, the episode's metrics, as JSON (the Python side turns it into a dict).
fn info_json(info: &render::tasks::NavInfo) -> PyResult<String> {
    serde_json::to_string(info).map_err(|e| err(e.into()))
}

/// One visual navigation episode at a time.
#[pyclass(module = "aap._core")]
pub struct NavEnv {
    env: RustNavEnv,
    stream: NavSpecStream,
    spec: Option<EpisodeSpec>,
    camera: Camera,
}

#[pymethods]
impl NavEnv {
    #[new]
    #[pyo3(signature = (scenes, task="pointnav", width=64, height=64, hfov=79.0, pitch=0.0, depth=false, drift_m=DriftDist::PAPER_TRAIN.drift_m, drift_r=DriftDist::PAPER_TRAIN.drift_r, disabled=0, max_steps=500, seed=0, semantic=false))]
    #[allow(clippy::too_many_arguments)]
    fn new(
        scenes: PathBuf,
        task: &str,
        width: u32,
        height: u32,
        hfov: f32,
        pitch: f32,
        depth: bool,
        drift_m: (f32, f32),
        drift_r: (f32, f32),
        disabled: u16,
        max_steps: u32,
        seed: u64,
        semantic: bool,
    ) -> PyResult<Self> {
        let s = settings(
            task, width, height, hfov, pitch, drift_m, drift_r, disabled, max_steps,
        )?;
        let stream = stream(&scenes, &s, seed)?;
        let gpu = Arc::new(Gpu::new().map_err(err)?);
        let env = RustNavEnv::with_scenes(gpu, s.rules, s.camera, depth, stream.cache())
            .map_err(err)?
            .with_semantic(semantic);
        Ok(NavEnv {
            env,
            stream,
            spec: None,
            camera: s.camera,
        })
    }

    /// Starts an episode: `spec` (an `EpisodeSpec` as JSON) if given, else
    /// the next of the stream, restarted from `seed` if given. Returns the
    /// observation and the episode's spec as JSON.
    #[pyo3(signature = (seed=None, spec=None))]
    fn reset<'py>(
        &mut self,
        py: Python<'py>,
        seed: Option<u64>,
        spec: Option<String>,
    ) -> PyResult<(Bound<'py, PyDict>, String)> {
        let spec = match spec {
            Some(j) => serde_json::from_str::<EpisodeSpec>(&j)
                .map_err(|e| bad(format!("options[\"spec\"]: not an episode spec: {e}")))?,
            None => {
                if let Some(s) = seed {
                    self.stream.reseed(s);
                }
                self.stream.next().ok_or_else(|| {
                    err(anyhow::anyhow!(
                        "no episode could be sampled: {}",
                        self.stream.failure_reason().unwrap_or_default()
                    ))
                })?
            }
        };
        let json = serde_json::to_string(&spec).map_err(|e| err(e.into()))?;
        let env = &mut self.env;
        let obs = py.allow_threads(|| env.reset(&spec)).map_err(err)?;
        self.spec = Some(spec);
        let (h, w) = (self.camera.height as usize, self.camera.width as usize);
        Ok((nav_obs(py, obs, h, w)?, json))
    }

    /// One action (0..16): `(obs, reward, terminated, truncated, info_json)`.
    fn step<'py>(
        &mut self,
        py: Python<'py>,
        action: i64,
    ) -> PyResult<(Bound<'py, PyDict>, f32, bool, bool, String)> {
        let a = crate::actions(&[action], 1, render::sim::NUM_ACTIONS)?[0];
        let env = &mut self.env;
        let step = py.allow_threads(|| env.step(a)).map_err(err)?;
        let (h, w) = (self.camera.height as usize, self.camera.width as usize);
        Ok((
            nav_obs(py, step.obs, h, w)?,
            step.reward,
            step.terminated,
            step.truncated,
            info_json(&step.info)?,
        ))
    }

    /// The running episode's top-down pose `(x, z, yaw degrees)`.
    fn pose(&self) -> Option<(f32, f32, f32)> {
        self.env.sim().map(|s| (s.pose.x, s.pose.z, s.pose.yaw))
    }
}

/// N environments stepped together with one render batch; a finished
/// episode's slot starts the next episode at once (its first observation is
/// what `step` returns there: Gymnasium's same-step autoreset).
#[pyclass(module = "aap._core")]
pub struct NavVecEnv {
    /// Behind a lock only because Python objects must be shareable; one
    /// caller steps it at a time.
    env: std::sync::Mutex<VecNavEnv>,
    camera: Camera,
    depth: bool,
    semantic: bool,
    objectnav: bool,
}

#[pymethods]
impl NavVecEnv {
    /// `specs`: a spec file (`aap dataset splits`, `aap episodes sample`)
    /// replayed once in order instead of sampling (slots go inactive after).
    #[new]
    #[pyo3(signature = (scenes, num_envs, task="pointnav", width=64, height=64, hfov=79.0, pitch=0.0, depth=false, drift_m=DriftDist::PAPER_TRAIN.drift_m, drift_r=DriftDist::PAPER_TRAIN.drift_r, disabled=0, max_steps=500, seed=0, specs=None, semantic=false))]
    #[allow(clippy::too_many_arguments)]
    fn new(
        scenes: PathBuf,
        num_envs: usize,
        task: &str,
        width: u32,
        height: u32,
        hfov: f32,
        pitch: f32,
        depth: bool,
        drift_m: (f32, f32),
        drift_r: (f32, f32),
        disabled: u16,
        max_steps: u32,
        seed: u64,
        specs: Option<PathBuf>,
        semantic: bool,
    ) -> PyResult<Self> {
        let s = settings(
            task, width, height, hfov, pitch, drift_m, drift_r, disabled, max_steps,
        )?;
        let gpu = Arc::new(Gpu::new().map_err(err)?);
        let env = match specs {
            Some(file) => {
                let list = render::sim::read_specs(&file).map_err(err)?;
                VecNavEnv::new(gpu, num_envs, s.rules, s.camera, depth, list)
            }
            None => {
                let st = stream(&scenes, &s, seed)?;
                let cache = st.cache();
                VecNavEnv::with_scenes(gpu, num_envs, s.rules, s.camera, depth, st, cache)
            }
        }
        .map_err(err)?
        .with_semantic(semantic);
        Ok(NavVecEnv {
            env: std::sync::Mutex::new(env),
            camera: s.camera,
            depth,
            semantic,
            objectnav: s.task == TaskKind::ObjectNav,
        })
    }

    fn reset<'py>(&mut self, py: Python<'py>) -> PyResult<Bound<'py, PyDict>> {
        let env = self
            .env
            .get_mut()
            .map_err(|_| bad("a previous call panicked"))?;
        let obs = py.allow_threads(|| env.reset()).map_err(err)?;
        let (h, w) = (self.camera.height as usize, self.camera.width as usize);
        nav_batch(py, &obs, h, w, self.depth, self.semantic, self.objectnav)
    }

    /// `(obs, rewards, terminated, truncated, infos)`; `infos` holds arrays
    /// `delta (N, 3)`, `collided`, `success`, `distance`, `active` and
    /// `episode`, a list with each finished episode's metrics as JSON.
    #[allow(clippy::type_complexity)]
    fn step<'py>(
        &mut self,
        py: Python<'py>,
        actions: Vec<i64>,
    ) -> PyResult<(
        Bound<'py, PyDict>,
        Bound<'py, PyAny>,
        Bound<'py, PyAny>,
        Bound<'py, PyAny>,
        Bound<'py, PyDict>,
    )> {
        let env = self
            .env
            .get_mut()
            .map_err(|_| bad("a previous call panicked"))?;
        let n = env.num_envs();
        let a = crate::actions(&actions, n, render::sim::NUM_ACTIONS)?;
        let steps = py.allow_threads(|| env.step(&a)).map_err(err)?;
        let mut rewards = vec![0f32; n];
        let mut term = vec![false; n];
        let mut trunc = vec![false; n];
        let mut delta = vec![0f32; n * 3];
        let mut collided = vec![false; n];
        let mut success = vec![false; n];
        let mut distance = vec![0f32; n];
        let mut active = vec![false; n];
        let mut episodes: Vec<Option<String>> = vec![None; n];
        let mut obs = Vec::with_capacity(n);
        for (i, s) in steps.into_iter().enumerate() {
            let Some(s) = s else {
                obs.push(None);
                continue;
            };
            active[i] = true;
            rewards[i] = s.reward;
            term[i] = s.terminated;
            trunc[i] = s.truncated;
            delta[i * 3..i * 3 + 3].copy_from_slice(&s.info.motion.delta);
            collided[i] = s.info.motion.collided;
            success[i] = s.info.success;
            distance[i] = s.info.distance;
            if let Some(m) = &s.info.episode {
                episodes[i] = Some(serde_json::to_string(m).map_err(|e| err(e.into()))?);
            }
            obs.push(Some(s.obs));
        }
        let (h, w) = (self.camera.height as usize, self.camera.width as usize);
        let o = nav_batch(py, &obs, h, w, self.depth, self.semantic, self.objectnav)?;
        let info = PyDict::new(py);
        info.set_item(
            "delta",
            numpy::PyArrayMethods::reshape(&delta.into_pyarray(py), [n, 3])?,
        )?;
        info.set_item("collided", collided.into_pyarray(py))?;
        info.set_item("success", success.into_pyarray(py))?;
        info.set_item("distance", distance.into_pyarray(py))?;
        info.set_item("active", active.into_pyarray(py))?;
        info.set_item("episode", episodes)?;
        Ok((
            o,
            rewards.into_pyarray(py).into_any(),
            term.into_pyarray(py).into_any(),
            trunc.into_pyarray(py).into_any(),
            info,
        ))
    }

    #[getter]
    fn num_envs(&self) -> usize {
        self.env.lock().map_or(0, |e| e.num_envs())
    }
}
