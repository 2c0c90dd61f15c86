//! Python bindings (`aap._core`): the visual and particle environments, the
//! dataset reader's checks and frame decoding, and trained policies, for the
//! Gymnasium classes and helpers of the `aap` Python package
//! (`python/aap/`). Heavy work runs with the GIL released; observations are
//! handed to numpy without another copy.

use pyo3::exceptions::{PyRuntimeError, PyValueError};
use pyo3::prelude::*;

mod data;
mod nav;
mod obs;
mod particle;
mod policy;

/// An anyhow error as a Python exception, its whole chain in the message.
pub(crate) fn err(e: anyhow::Error) -> PyErr {
    PyRuntimeError::new_err(format!("{e:#}"))
}

pub(crate) fn bad(msg: impl Into<String>) -> PyErr {
    PyValueError::new_err(msg.into())
}

/// Actions from Python, checked: one per environment (`n`), each in 0..`k`.
pub(crate) fn actions(raw: &[i64], n: usize, k: usize) -> PyResult<Vec<usize>> {
    if raw.len() != n {
        return Err(bad(format!("{} actions for {n} environments", raw.len())));
    }
    raw.iter()
        .map(|&x| {
            usize::try_from(x)
                .ok()
                .filter(|&a| a < k)
                .ok_or_else(|| bad(format!("action {x} out of range 0..{k}")))
        })
        .collect()
}

#[pymodule]
fn _core(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_class::<nav::NavEnv>()?;
    m.add_class::<nav::NavVecEnv>()?;
    m.add_class::<particle::ParticleEnv>()?;
    m.add_class::<particle::ParticleVecEnv>()?;
    m.add_class::<policy::Policy>()?;
    m.add_function(wrap_pyfunction!(data::open_dataset, m)?)?;
    m.add_function(wrap_pyfunction!(data::decode_rgb, m)?)?;
    m.add_function(wrap_pyfunction!(data::decode_depth, m)?)?;
    m.add("NUM_ACTIONS", render::sim::NUM_ACTIONS)?;
    // The paper's training drifts, the environments' defaults.
    let train = render::tasks::sampler::DriftDist::PAPER_TRAIN;
    m.add("TRAIN_DRIFT_M", train.drift_m)?;
    m.add("TRAIN_DRIFT_R", train.drift_r)?;
    // Degrees the camera looks down unless told otherwise, per task.
    for (name, task) in [
        ("POINTNAV_PITCH", render::sim::TaskKind::PointNav),
        ("OBJECTNAV_PITCH", render::sim::TaskKind::ObjectNav),
    ] {
        m.add(name, render::camera::Camera::default_pitch(task))?;
    }
    m.add("PARTICLE_NUM_ACTIONS", render::envs::particle::NUM_ACTIONS)?;
    m.add(
        "OBJECTNAV_CATEGORIES",
        render::tasks::OBJECTNAV_CATEGORIES.to_vec(),
    )?;
    m.add("ASSETS", concat!(env!("CARGO_MANIFEST_DIR"), "/../assets"))?;
    Ok(())
}
