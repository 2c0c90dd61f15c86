//! A trained checkpoint acting in someone's Python loop: `Policy.load`,
//! `reset()` at an episode's start, `act(obs)` keeping the recurrent state.
//! It runs through the evaluator's own agent (`eval::agents::PolicyAgent`),
//! so its actions are `aap eval`'s on the same observations.

use crate::{bad, err};
use eval::agents::{Agent, PolicyAgent, View};
use numpy::{PyReadonlyArrayDyn, PyUntypedArrayMethods};
use pyo3::prelude::*;
use pyo3::types::PyDict;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use render::camera::Camera;
use render::envs::nav::NavObs;
use render::envs::particle::{ParticleConfig, ParticleTask};
use train::envcfg::EnvConfig;
use train::models::{GoalKind, InputKind};

enum Kind {
    Nav {
        width: usize,
        height: usize,
    },
    Particle {
        task: ParticleTask,
        config: ParticleConfig,
        dim: usize,
    },
}

/// Unsendable: candle's model objects stay on the thread that made them.
#[pyclass(module = "aap._core", unsendable)]
pub struct Policy {
    agent: PolicyAgent,
    kind: Kind,
    rng: ChaCha8Rng,
    model: String,
    /// The last action's effect a particle observation does not carry.
    odometry: [f32; 4],
    /// An error only where the Python envs cannot build its camera.
    env_kwargs: Result<EnvKwargs, String>,
}

/// The keyword arguments of the Python env class this policy was trained in.
enum EnvKwargs {
    Nav {
        task: &'static str,
        camera: Camera,
        max_steps: u32,
    },
    Particle {
        task: &'static str,
        max_steps: u32,
    },
}

/// What the Python envs can set, from the checkpoint's env; a camera they
/// cannot build (another eye height, near or far plane) is refused by name.
fn env_kwargs(env: &EnvConfig, goal: &GoalKind) -> Result<EnvKwargs, String> {
    Ok(match env {
        EnvConfig::Nav { task, camera } => {
            let d = Camera::default();
            for (field, got, want) in [
                ("eye_height", camera.eye_height, d.eye_height),
                ("near", camera.near, d.near),
                ("far", camera.far, d.far),
            ] {
                if got != want {
                    return Err(format!(
                        "env.json camera.{field} = {got}: the Python envs render at {want}"
                    ));
                }
            }
            EnvKwargs::Nav {
                task: match goal {
                    GoalKind::ObjectNav { .. } => "objectnav",
                    _ => "pointnav",
                },
                camera: *camera,
                max_steps: task.max_steps,
            }
        }
        EnvConfig::Particle { task, config } => EnvKwargs::Particle {
            task: match task {
                ParticleTask::PointNav => "pointnav",
                ParticleTask::ObjectPush => "objectpush",
            },
            max_steps: config.max_steps,
        },
    })
}

fn array_f32(d: &Bound<'_, PyDict>, key: &str, len: usize) -> PyResult<Vec<f32>> {
    let v = d
        .get_item(key)?
        .ok_or_else(|| bad(format!("obs[{key:?}] is missing")))?;
    let a: Vec<f32> = v
        .extract()
        .or_else(|_| v.call_method0("tolist")?.extract())
        .map_err(|_| bad(format!("obs[{key:?}]: expected {len} floats")))?;
    if a.len() != len {
        return Err(bad(format!(
            "obs[{key:?}]: {} values, expected {len}",
            a.len()
        )));
    }
    Ok(a)
}

#[pymethods]
impl Policy {
    /// `greedy`: act by the argmax of the logits (else sample, as `aap
    /// eval` does, from `softmax(logits / temperature)`); `seed` seeds the
    /// sampling.
    #[staticmethod]
    #[pyo3(signature = (checkpoint, greedy=false, seed=0, temperature=1.0))]
    fn load(
        checkpoint: std::path::PathBuf,
        greedy: bool,
        seed: u64,
        temperature: f32,
    ) -> PyResult<Policy> {
        let dev = candle_core::Device::Cpu;
        let loaded = train::checkpoint::load_policy(&checkpoint, &dev).map_err(err)?;
        let cfg = loaded.meta.config.clone();
        let env = EnvConfig::of_checkpoint(&checkpoint, &cfg).map_err(err)?;
        let kind = match (cfg.input, &env) {
            (InputKind::Visual { width, height }, _) => Kind::Nav { width, height },
            (InputKind::State { dim }, EnvConfig::Particle { task, config }) => Kind::Particle {
                task: *task,
                config: config.clone(),
                dim,
            },
            (InputKind::State { .. }, EnvConfig::Nav { .. }) => {
                return Err(bad(format!(
                    "{}: a state model with a visual env.json",
                    checkpoint.display()
                )))
            }
        };
        let env_kwargs =
            env_kwargs(&env, &cfg.goal).map_err(|e| format!("{}: {e}", checkpoint.display()));
        let model = loaded.meta.model.clone();
        let agent = PolicyAgent::new(&model, loaded.policy, cfg, 1)
            .map_err(err)?
            .greedy(greedy)
            .temperature(temperature)
            .map_err(|e| bad(format!("{e:#}")))?;
        let mut p = Policy {
            agent,
            kind,
            rng: ChaCha8Rng::seed_from_u64(seed),
            model,
            odometry: [0.0; 4],
            env_kwargs,
        };
        p.reset(None)?;
        Ok(p)
    }

    /// A new episode: the recurrent state and the previous action cleared
    /// (and the sampling generator reseeded if `seed` is given).
    #[pyo3(signature = (seed=None))]
    fn reset(&mut self, seed: Option<u64>) -> PyResult<()> {
        if let Some(s) = seed {
            self.rng = ChaCha8Rng::seed_from_u64(s);
        }
        self.odometry = [0.0; 4];
        self.agent.begin_split(1).map_err(err)?;
        self.agent.begin_episode(0).map_err(err)
    }

    /// The action for this observation: a navigation env's dict (`rgb`
    /// H×W×3 uint8, `gps_compass`, `odometry`) or a particle env's vector.
    /// For particles, `delta` is the last action's true state change (the
    /// env's `info["delta"]`; zeros at the start) that Meta-RL adapts from.
    #[pyo3(signature = (obs, delta=None))]
    fn act(&mut self, obs: &Bound<'_, PyAny>, delta: Option<Vec<f32>>) -> PyResult<usize> {
        let mut rngs = [Some(self.rng.clone())];
        let decision = match &self.kind {
            Kind::Nav { width, height } => {
                let d = obs
                    .downcast::<PyDict>()
                    .map_err(|_| bad("a navigation policy takes the env's observation dict"))?;
                let rgb_obj = d
                    .get_item("rgb")?
                    .ok_or_else(|| bad("obs[\"rgb\"] is missing"))?;
                let rgb: PyReadonlyArrayDyn<u8> = rgb_obj
                    .extract()
                    .map_err(|_| bad("obs[\"rgb\"]: expected a uint8 array"))?;
                let want = [*height, *width, 3];
                if rgb.shape() != want {
                    return Err(bad(format!(
                        "obs[\"rgb\"]: shape {:?}, the model sees {want:?}",
                        rgb.shape()
                    )));
                }
                let gps = array_f32(d, "gps_compass", 2)?;
                let odo = match d.get_item("odometry")? {
                    Some(_) => array_f32(d, "odometry", 3)?,
                    None => vec![0.0; 3],
                };
                let target = match d.get_item("target")? {
                    Some(t) => Some(t.extract::<u8>()?),
                    None => None,
                };
                let o = NavObs {
                    rgb: rgb
                        .as_slice()
                        .map_err(|_| bad("obs[\"rgb\"] is not contiguous"))?
                        .to_vec(),
                    depth: None,
                    semantic: None,
                    gps_compass: [gps[0], gps[1]],
                    target,
                    odometry: [odo[0], odo[1], odo[2]],
                };
                let slots = [Some(o)];
                let view = View::Nav {
                    obs: &slots,
                    sims: &[None],
                };
                self.agent.act(&view, &mut rngs).map_err(err)?
            }
            Kind::Particle { task, config, dim } => {
                let state: Vec<f32> = obs
                    .extract()
                    .or_else(|_| obs.call_method0("tolist")?.extract())
                    .map_err(|_| bad("a particle policy takes the env's observation vector"))?;
                if state.len() != *dim {
                    return Err(bad(format!(
                        "{} observation values, the model takes {dim}",
                        state.len()
                    )));
                }
                if let Some(dl) = delta {
                    if dl.len() != 4 {
                        return Err(bad("delta: 4 values (Δpos, Δvel)"));
                    }
                    self.odometry.copy_from_slice(&dl);
                }
                let view = View::Particle {
                    states: &state,
                    dim: *dim,
                    drifts: &[0.0],
                    odometry: &self.odometry,
                    config,
                    task: *task,
                };
                self.agent.act(&view, &mut rngs).map_err(err)?
            }
        };
        if let Some(r) = rngs[0].take() {
            self.rng = r;
        }
        Ok(decision.actions[0])
    }

    #[getter]
    fn model(&self) -> &str {
        &self.model
    }

    /// The env it was trained in, as keyword arguments of `NavEnv` /
    /// `NavVectorEnv` (task, width, height, hfov, pitch, max_steps) or of
    /// `ParticleEnv` (task, max_steps).
    #[getter]
    fn env_kwargs<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyDict>> {
        let d = PyDict::new(py);
        match self.env_kwargs.as_ref().map_err(|e| bad(e.clone()))? {
            EnvKwargs::Nav {
                task,
                camera,
                max_steps,
            } => {
                d.set_item("task", task)?;
                d.set_item("width", camera.width)?;
                d.set_item("height", camera.height)?;
                d.set_item("hfov", camera.hfov)?;
                d.set_item("pitch", camera.pitch)?;
                d.set_item("max_steps", max_steps)?;
            }
            EnvKwargs::Particle { task, max_steps } => {
                d.set_item("task", task)?;
                d.set_item("max_steps", max_steps)?;
            }
        }
        Ok(d)
    }
}
