//! What each fuzz target runs, one function per input format, so the
//! regression test (`tests/fuzz_regressions.rs`) replays every saved input
//! through exactly the code the fuzzer ran. Each must return for any bytes:
//! a value or an error, never a panic, a hang or an unbounded allocation.

use std::path::Path;

/// Bytes → scene: the glTF/GLB loader, then the checks an upload runs
/// against a small adapter's limits (WebGL2's).
pub fn gltf_load(data: &[u8]) {
    // External buffers and images resolve next to this made-up path.
    if let Ok(scene) = render::scene::load_scene_bytes(data, Path::new("fuzz/in.glb")) {
        let limits = wgpu::Limits::downlevel_webgl2_defaults();
        let _ = render::gpu::check_limits(&limits, &scene);
    }
}

/// Bytes → episode specs (the JSON Lines split files `aap eval` and
/// `aap train` replay).
pub fn episode_specs(data: &[u8]) {
    let _ = render::sim::parse_specs(data, Path::new("fuzz.jsonl"));
}

/// Text → training and dataset configs, parsed and validated as
/// `--config` files are.
pub fn config_toml(data: &[u8]) {
    let Ok(text) = std::str::from_utf8(data) else {
        return;
    };
    let _ = train::ppo::TrainConfig::from_toml(text, "fuzz.toml");
    let _ = dataset::config::DatasetConfig::from_toml(text, "fuzz.toml");
}

/// Bytes → results.json → HTML report, as `aap report` reads and reports
/// an evaluation, in a temporary folder (split names become file names
/// there, so nothing may land outside it).
pub fn results_report(data: &[u8]) {
    let dir = tempfile::tempdir().expect("a temporary folder");
    let eval_dir = dir.path().join("eval");
    std::fs::create_dir_all(&eval_dir).expect("creating the eval folder");
    let file = eval_dir.join("results.json");
    // Only what the reader accepts reaches the report.
    if eval::EvalResults::from_slice(data, &file).is_err() {
        return;
    }
    std::fs::write(&file, data).expect("writing results.json");
    let _ = eval::report::report(&[eval_dir], &dir.path().join("report"));
}
