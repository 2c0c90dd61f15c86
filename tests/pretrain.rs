//! `aap pretrain` (the action-impact encoder's forward loss) as a user runs
//! it: a run continued in steps ends with the weights of a straight one, a
//! torn metrics line is dropped, other settings are refused.

mod common;

use common::{aap, tensors, ROOT};
use std::path::{Path, PathBuf};
use std::process::Output;

fn dataset(dir: &Path, name: &str, seed: u64) -> PathBuf {
    common::dataset(
        dir,
        name,
        &format!(
            "seed = {seed}\nepisodes = 4\nepisodes_per_shard = 2\nmax_steps = 20\n\
             scenes = [\"{ROOT}/assets/scenes/val\"]\n[camera]\nwidth = 40\nheight = 40\n"
        ),
    )
}

fn pretrain(data: &Path, val: &Path, out: &Path, steps: &str, lr: &str) -> Output {
    let (data, val, out) = (common::s(data), common::s(val), common::s(out));
    aap(&[
        "pretrain",
        "--data",
        &data,
        "--val",
        &val,
        "--out",
        &out,
        "--steps",
        steps,
        "--lr",
        lr,
        "--batch",
        "2",
        "--window",
        "4",
        "--eval-every",
        "2",
        "--val-batches",
        "1",
    ])
}

#[test]
fn pretraining_resumes_to_the_same_weights_and_refuses_other_settings() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let (train, val) = (dataset(d, "train", 1), dataset(d, "val", 2));
    let (a, b) = (d.join("a"), d.join("b"));
    let run = |out: &Path, steps: &str, lr: &str| {
        let o = pretrain(&train, &val, out, steps, lr);
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    };
    run(&a, "4", "1e-3");
    run(&b, "2", "1e-3");
    // A kill while a line was appended by an older build: a torn last line.
    let m = b.join("metrics.jsonl");
    let text = std::fs::read_to_string(&m).unwrap();
    std::fs::write(&m, format!("{text}{{\"step\":3,\"tr")).unwrap();
    run(&b, "4", "1e-3");
    assert_eq!(
        tensors(&a.join("checkpoint/model.safetensors")),
        tensors(&b.join("checkpoint/model.safetensors")),
        "a resumed run differs from a straight one"
    );
    let lines = |p: &Path| std::fs::read_to_string(p.join("metrics.jsonl")).unwrap();
    assert_eq!(lines(&b).lines().count(), 2, "{}", lines(&b));
    assert!(b.join("checkpoint/state.json").exists());
    let o = pretrain(&train, &val, &b, "4", "3e-4");
    assert!(!o.status.success());
    assert!(String::from_utf8_lossy(&o.stderr).contains("other settings"));
}
