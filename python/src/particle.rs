//! The paper's particle environments (PointNav and ObjectPush with a
//! rotation drift on the acceleration): `ParticleEnv`, one episode at a
//! time, and `ParticleVecEnv`, N envs with same-step autoreset that keeps
//! each finished episode's last observation.

use crate::{bad, err};
use numpy::{IntoPyArray, PyArrayMethods};
use pyo3::prelude::*;
use pyo3::types::PyDict;
use render::envs::particle::{
    ParticleConfig, ParticleEnv as RustParticleEnv, ParticleSpec, ParticleStart, ParticleTask,
    ParticleVecEnv as RustVec, SpecSource,
};
use render::envs::Env;

fn task_of(name: &str) -> PyResult<ParticleTask> {
    match name {
        "pointnav" => Ok(ParticleTask::PointNav),
        "objectpush" => Ok(ParticleTask::ObjectPush),
        t => Err(bad(format!(
            "task {t:?}: expected \"pointnav\" or \"objectpush\""
        ))),
    }
}

fn config(max_steps: Option<u32>) -> ParticleConfig {
    let mut c = ParticleConfig::default();
    if let Some(m) = max_steps {
        c.max_steps = m;
    }
    c
}

/// The spec of an episode: the training drift U(-90°, 90°) drawn from
/// `seed` unless `drift_deg` fixes it.
fn spec_of(task: ParticleTask, drift_deg: Option<f32>, seed: u64) -> PyResult<ParticleSpec> {
    match drift_deg {
        None => Ok(ParticleSpec::train(task, seed)),
        Some(d) if d.is_finite() => Ok(ParticleSpec::sample(task, d, seed)),
        Some(d) => Err(bad(format!("drift_deg {d} is not finite"))),
    }
}

#[pyclass(module = "aap._core")]
pub struct ParticleEnv {
    env: RustParticleEnv,
    task: ParticleTask,
    drift_deg: Option<f32>,
}

#[pymethods]
impl ParticleEnv {
    #[new]
    #[pyo3(signature = (task="pointnav", drift_deg=None, max_steps=None))]
    fn new(task: &str, drift_deg: Option<f32>, max_steps: Option<u32>) -> PyResult<Self> {
        let task = task_of(task)?;
        let env = RustParticleEnv::new(config(max_steps)).map_err(|e| bad(e.to_string()))?;
        spec_of(task, drift_deg, 0)?;
        Ok(ParticleEnv {
            env,
            task,
            drift_deg,
        })
    }

    /// Starts the episode of `seed`; `start` (JSON `{"agent": [x, y],
    /// "target": [x, y], "ball": [x, y]}`) places the bodies instead.
    /// Returns `(obs, spec_json)`.
    #[pyo3(signature = (seed, drift_deg=None, start=None))]
    fn reset<'py>(
        &mut self,
        py: Python<'py>,
        seed: u64,
        drift_deg: Option<f32>,
        start: Option<String>,
    ) -> PyResult<(Bound<'py, PyAny>, String)> {
        let mut spec = spec_of(self.task, drift_deg.or(self.drift_deg), seed)?;
        if let Some(j) = start {
            let s: ParticleStart =
                serde_json::from_str(&j).map_err(|e| bad(format!("options[\"start\"]: {e}")))?;
            spec.start = Some(s);
        }
        let obs = self.env.reset(&spec).map_err(err)?;
        let json = serde_json::to_string(&spec).map_err(|e| err(e.into()))?;
        Ok((obs.as_slice().to_vec().into_pyarray(py).into_any(), json))
    }

    /// `(obs, reward, terminated, truncated, info_json)`.
    fn step<'py>(
        &mut self,
        py: Python<'py>,
        action: i64,
    ) -> PyResult<(Bound<'py, PyAny>, f32, bool, bool, String)> {
        let a = crate::actions(&[action], 1, render::envs::particle::NUM_ACTIONS)?[0];
        if self.env.is_done() {
            return Err(bad("the episode has ended: reset first"));
        }
        let s = self.env.step(a).map_err(err)?;
        let info = serde_json::to_string(&s.info).map_err(|e| err(e.into()))?;
        Ok((
            s.obs.as_slice().to_vec().into_pyarray(py).into_any(),
            s.reward,
            s.terminated,
            s.truncated,
            info,
        ))
    }

    #[getter]
    fn obs_dim(&self) -> usize {
        self.task.obs_dim()
    }
}

#[pyclass(module = "aap._core")]
pub struct ParticleVecEnv {
    /// Behind a lock only because Python objects must be shareable.
    env: std::sync::Mutex<RustVec>,
    len: usize,
    obs_dim: usize,
}

#[pymethods]
impl ParticleVecEnv {
    /// Episode k (in reset order) is the spec of seed `seed + k`.
    #[new]
    #[pyo3(signature = (num_envs, task="pointnav", drift_deg=None, max_steps=None, seed=0))]
    fn new(
        num_envs: usize,
        task: &str,
        drift_deg: Option<f32>,
        max_steps: Option<u32>,
        seed: u64,
    ) -> PyResult<Self> {
        let task = task_of(task)?;
        spec_of(task, drift_deg, 0)?;
        let mut next = seed;
        let source: SpecSource = Box::new(move |_| {
            let s = match drift_deg {
                None => ParticleSpec::train(task, next),
                Some(d) => ParticleSpec::sample(task, d, next),
            };
            next = next.wrapping_add(1);
            s
        });
        let env = RustVec::new(config(max_steps), task, num_envs, source).map_err(err)?;
        Ok(ParticleVecEnv {
            len: env.len(),
            obs_dim: env.obs_dim(),
            env: std::sync::Mutex::new(env),
        })
    }

    fn reset<'py>(&mut self, py: Python<'py>) -> PyResult<Bound<'py, PyAny>> {
        let (n, d) = (self.len, self.obs_dim);
        let env = self
            .env
            .get_mut()
            .map_err(|_| bad("a previous call panicked"))?;
        let obs = env.reset_all().map_err(err)?.to_vec();
        Ok(obs.into_pyarray(py).reshape([n, d])?.into_any())
    }

    /// `(obs, rewards, terminated, truncated, infos)`; `infos` holds
    /// `delta (N, 4)`, `final_obs (N, d)` (the last observation of the
    /// episodes that just ended) and `episode` (each one's summary as JSON).
    #[allow(clippy::type_complexity)]
    fn step<'py>(
        &mut self,
        py: Python<'py>,
        actions: Vec<i64>,
    ) -> PyResult<(
        Bound<'py, PyAny>,
        Bound<'py, PyAny>,
        Bound<'py, PyAny>,
        Bound<'py, PyAny>,
        Bound<'py, PyDict>,
    )> {
        let (n, d) = (self.len, self.obs_dim);
        let env = self
            .env
            .get_mut()
            .map_err(|_| bad("a previous call panicked"))?;
        let a = crate::actions(&actions, n, render::envs::particle::NUM_ACTIONS)?;
        env.step(&a).map_err(err)?;
        let info = PyDict::new(py);
        let dd = render::envs::particle::DELTA_DIM;
        info.set_item(
            "delta",
            env.deltas().to_vec().into_pyarray(py).reshape([n, dd])?,
        )?;
        info.set_item(
            "final_obs",
            env.final_obs().to_vec().into_pyarray(py).reshape([n, d])?,
        )?;
        let mut episodes: Vec<Option<String>> = vec![None; n];
        for (i, s) in env.finished() {
            episodes[*i] = Some(serde_json::to_string(s).map_err(|e| err(e.into()))?);
        }
        info.set_item("episode", episodes)?;
        Ok((
            env.obs()
                .to_vec()
                .into_pyarray(py)
                .reshape([n, d])?
                .into_any(),
            env.rewards().to_vec().into_pyarray(py).into_any(),
            env.terminated().to_vec().into_pyarray(py).into_any(),
            env.truncated().to_vec().into_pyarray(py).into_any(),
            info,
        ))
    }

    #[getter]
    fn num_envs(&self) -> usize {
        self.len
    }

    #[getter]
    fn obs_dim(&self) -> usize {
        self.obs_dim
    }
}
