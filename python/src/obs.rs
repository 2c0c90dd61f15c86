//! Observations as numpy: one env's dict, or a batch's.

use numpy::{IntoPyArray, PyArrayMethods};
use pyo3::prelude::*;
use pyo3::types::PyDict;
use render::envs::nav::NavObs;

/// `{"rgb": (H, W, 3) uint8, "gps_compass": (2,), "odometry": (3,),
/// ["depth": (H, W, 1) float32], ["semantic": (H, W) uint8, 1 + ObjectNav
/// category, 0 elsewhere], ["target": int]}`; the frame moves into
/// numpy without a copy.
pub fn nav_obs<'py>(
    py: Python<'py>,
    o: NavObs,
    h: usize,
    w: usize,
) -> PyResult<Bound<'py, PyDict>> {
    let d = PyDict::new(py);
    let rgb = if o.rgb.is_empty() {
        vec![0u8; h * w * 3]
    } else {
        o.rgb
    };
    d.set_item("rgb", rgb.into_pyarray(py).reshape([h, w, 3])?)?;
    d.set_item("gps_compass", o.gps_compass.to_vec().into_pyarray(py))?;
    d.set_item("odometry", o.odometry.to_vec().into_pyarray(py))?;
    if let Some(depth) = o.depth {
        d.set_item("depth", depth.into_pyarray(py).reshape([h, w, 1])?)?;
    }
    if let Some(c) = o.semantic {
        d.set_item("semantic", c.into_pyarray(py).reshape([h, w])?)?;
    }
    if let Some(t) = o.target {
        d.set_item("target", t as i64)?;
    }
    Ok(d)
}

/// A batch: the same keys with a leading env axis; an inactive slot (its
/// spec list ran out) is zeros. Each frame is copied once, into the batch.
pub fn nav_batch<'py>(
    py: Python<'py>,
    obs: &[Option<NavObs>],
    h: usize,
    w: usize,
    depth: bool,
    semantic: bool,
    objectnav: bool,
) -> PyResult<Bound<'py, PyDict>> {
    let n = obs.len();
    let frame = h * w * 3;
    let mut rgb = vec![0u8; n * frame];
    let mut gps = vec![0f32; n * 2];
    let mut odo = vec![0f32; n * 3];
    let mut dep = if depth {
        vec![0f32; n * h * w]
    } else {
        Vec::new()
    };
    let mut sem = if semantic {
        vec![0u8; n * h * w]
    } else {
        Vec::new()
    };
    let mut target = vec![0i64; n];
    for (i, o) in obs.iter().enumerate() {
        let Some(o) = o else { continue };
        if o.rgb.len() == frame {
            rgb[i * frame..(i + 1) * frame].copy_from_slice(&o.rgb);
        }
        gps[i * 2..i * 2 + 2].copy_from_slice(&o.gps_compass);
        odo[i * 3..i * 3 + 3].copy_from_slice(&o.odometry);
        if let (true, Some(d)) = (depth, &o.depth) {
            dep[i * h * w..(i + 1) * h * w].copy_from_slice(d);
        }
        if let (true, Some(c)) = (semantic, &o.semantic) {
            sem[i * h * w..(i + 1) * h * w].copy_from_slice(c);
        }
        target[i] = o.target.map_or(0, |t| t as i64);
    }
    let d = PyDict::new(py);
    d.set_item("rgb", rgb.into_pyarray(py).reshape([n, h, w, 3])?)?;
    d.set_item("gps_compass", gps.into_pyarray(py).reshape([n, 2])?)?;
    d.set_item("odometry", odo.into_pyarray(py).reshape([n, 3])?)?;
    if depth {
        d.set_item("depth", dep.into_pyarray(py).reshape([n, h, w, 1])?)?;
    }
    if semantic {
        d.set_item("semantic", sem.into_pyarray(py).reshape([n, h, w])?)?;
    }
    if objectnav {
        d.set_item("target", target.into_pyarray(py))?;
    }
    Ok(d)
}
