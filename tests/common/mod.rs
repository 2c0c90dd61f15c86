//! What the end-to-end tests share: running the `aap` binary as a user
//! does, and reading what it wrote.
#![allow(dead_code)] // each test file uses a part

use std::path::Path;
use std::process::{Command, Output};

/// The repository root (assets, configs).
pub const ROOT: &str = env!("CARGO_MANIFEST_DIR");

/// The `aap` binary as a command, quiet (warnings only), for tests that
/// spawn, time or kill it.
pub fn command() -> Command {
    let mut c = Command::new(env!("CARGO_BIN_EXE_aap"));
    c.env("RUST_LOG", "warn").env_remove("RUST_BACKTRACE");
    c
}

/// Runs `aap ARGS` quietly (warnings only) and returns what it did.
pub fn aap(args: &[&str]) -> Output {
    command().args(args).output().expect("running aap")
}

/// Asserts a finished `aap` succeeded; the failure message carries its stderr.
pub fn assert_ok(out: &Output) {
    assert!(
        out.status.success(),
        "aap failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
}

/// `aap` that must succeed; the failure message carries its stderr.
pub fn ok(args: &[&str]) -> Output {
    let out = aap(args);
    assert!(
        out.status.success(),
        "aap {args:?} failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    out
}

/// `ok`'s stdout as text.
pub fn ok_stdout(args: &[&str]) -> String {
    String::from_utf8(ok(args).stdout).expect("UTF-8 on stdout")
}

/// `ok`'s stdout as the JSON summary commands print.
pub fn ok_json(args: &[&str]) -> serde_json::Value {
    serde_json::from_slice(&ok(args).stdout).expect("a JSON summary on stdout")
}

/// `aap` that must fail; returns its stderr.
pub fn fails(args: &[&str]) -> String {
    let out = aap(args);
    assert!(!out.status.success(), "aap {args:?} succeeded");
    String::from_utf8_lossy(&out.stderr).into_owned()
}

pub fn s(p: &Path) -> String {
    p.to_string_lossy().into_owned()
}

/// Every tensor of a safetensors file, flattened.
pub fn tensors(path: &Path) -> std::collections::HashMap<String, Vec<f32>> {
    candle_core::safetensors::load(path, &candle_core::Device::Cpu)
        .unwrap()
        .into_iter()
        .map(|(k, v)| (k, v.flatten_all().unwrap().to_vec1::<f32>().unwrap()))
        .collect()
}

pub fn json(path: &Path) -> serde_json::Value {
    let bytes = std::fs::read(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    serde_json::from_slice(&bytes).unwrap_or_else(|e| panic!("{}: {e}", path.display()))
}

/// A training config for a small AAP on 40×40 frames in the val houses
/// (48 steps, 3 envs × 8), with `extra` TOML tables before `[model_config]`.
pub fn tiny_visual_train_config(seed: u64, extra: &str) -> String {
    format!(
        "model = \"aap\"\nseed = {seed}\ntotal_steps = 48\ncheckpoint_every = 1\n\
         [env]\nfamily = \"nav\"\nscenes = \"{ROOT}/assets/scenes/val\"\ntask = \"pointnav\"\n\
         [env.rules]\nmax_steps = 20\n\
         [env.camera]\nwidth = 40\nheight = 40\n\
         [ppo]\nnum_envs = 3\nrollout = 8\nepochs = 1\n\
         {extra}\
         [model_config]\nbelief = 16\nimpact = 16\nstate_change = 16\nvisual_features = 16\noi_heads = 2\noi_ff = 16\noi_layers = 1\nforward_hidden = 8\n"
    )
}

/// Generates a dataset from a config written as `toml` into `dir/NAME.toml`.
pub fn dataset(dir: &Path, name: &str, toml: &str) -> std::path::PathBuf {
    dataset_with(dir, name, toml, &[])
}

/// `dataset` with more `aap dataset generate` arguments (e.g. `--student`).
#[allow(dead_code)]
pub fn dataset_with(dir: &Path, name: &str, toml: &str, args: &[&str]) -> std::path::PathBuf {
    let cfg = dir.join(format!("{name}.toml"));
    std::fs::write(&cfg, toml).unwrap();
    let out = dir.join(name);
    let (cfg, out_s) = (s(&cfg), s(&out));
    let mut all = vec!["dataset", "generate", "--config", &cfg, "--out", &out_s];
    all.extend_from_slice(args);
    ok(&all);
    out
}
