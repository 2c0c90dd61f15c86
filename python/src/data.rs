//! Datasets from Python: the folder checked as `aap` checks it (manifest,
//! every shard's size) and frames decoded by the same code the trainer uses.
//! Tables themselves are read with pyarrow on the Python side.

use crate::{bad, err};
use dataset::schema::FrameSpec;
use numpy::{IntoPyArray, PyArrayMethods};
use pyo3::prelude::*;
use pyo3::types::PyBytes;

/// Opens a dataset folder; returns its manifest as JSON (shard files are
/// relative to the folder). Fails naming the file on a missing manifest,
/// a missing or truncated shard.
#[pyfunction]
pub fn open_dataset(path: std::path::PathBuf) -> PyResult<String> {
    let r = dataset::reader::DatasetReader::open(&path).map_err(err)?;
    serde_json::to_string(r.manifest()).map_err(|e| err(e.into()))
}

fn frames(spec: &str) -> PyResult<FrameSpec> {
    serde_json::from_str(spec).map_err(|e| bad(format!("frames: not a frame spec: {e}")))
}

/// RGB frames (`manifest["frames"]` as JSON, one `bytes` per frame) →
/// `(N, H, W, 3)` uint8, decoded with the GIL released.
#[pyfunction]
pub fn decode_rgb<'py>(
    py: Python<'py>,
    frames_json: &str,
    blobs: Vec<Bound<'py, PyBytes>>,
) -> PyResult<Bound<'py, PyAny>> {
    let f = frames(frames_json)?;
    let (h, w) = (f.height as usize, f.width as usize);
    let n = blobs.len();
    let raw: Vec<&[u8]> = blobs.iter().map(|b| b.as_bytes()).collect();
    let mut out = vec![0u8; n * h * w * 3];
    py.allow_threads(|| {
        for (i, b) in raw.iter().enumerate() {
            dataset::reader::decode_rgb_into(&f, b, &mut out[i * h * w * 3..(i + 1) * h * w * 3])
                .map_err(|e| anyhow::anyhow!("frame {i}: {e:#}"))?;
        }
        anyhow::Ok(())
    })
    .map_err(err)?;
    Ok(out.into_pyarray(py).reshape([n, h, w, 3])?.into_any())
}

/// Depth frames (16-bit PNG, millimetres) → `(N, H, W, 1)` float32 metres.
#[pyfunction]
pub fn decode_depth<'py>(
    py: Python<'py>,
    frames_json: &str,
    blobs: Vec<Bound<'py, PyBytes>>,
) -> PyResult<Bound<'py, PyAny>> {
    let f = frames(frames_json)?;
    let (h, w) = (f.height as usize, f.width as usize);
    let mut out = Vec::with_capacity(blobs.len() * h * w);
    for (i, b) in blobs.iter().enumerate() {
        let mm = dataset::reader::decode_depth(&f, b.as_bytes())
            .map_err(|e| err(e.context(format!("depth frame {i}"))))?;
        out.extend(mm.iter().map(|&v| v as f32 / 1000.0));
    }
    let n = blobs.len();
    Ok(out.into_pyarray(py).reshape([n, h, w, 1])?.into_any())
}
