//! The quickstart pipeline end to end at a tiny size: dataset → pretrain →
//! PPO → eval → the shipped checkpoints' eval → report; a rerun skips
//! finished stages; `--from` redoes a stage and the ones after it.

mod common;

use common::aap;
use std::path::{Path, PathBuf};

fn stages(dir: &std::path::Path) -> Vec<String> {
    let s: serde_json::Value =
        serde_json::from_slice(&std::fs::read(dir.join("quickstart.json")).unwrap()).unwrap();
    s["done"]
        .as_array()
        .unwrap()
        .iter()
        .map(|d| d[0].as_str().unwrap().to_string())
        .collect()
}

#[test]
fn tiny_quickstart_runs_every_stage_and_resumes() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("qs");
    let o = out.to_str().unwrap();
    let first = aap(&["quickstart", "--budget", "tiny", "--out", o]);
    assert!(
        first.status.success(),
        "{}",
        String::from_utf8_lossy(&first.stderr)
    );
    let stdout = String::from_utf8_lossy(&first.stdout);
    let last = stdout.lines().last().unwrap();
    assert!(
        last.starts_with("report: "),
        "the report path comes last: {stdout}"
    );
    let html = std::fs::read_to_string(last.trim_start_matches("report: ")).unwrap();
    assert!(html.contains("<html") && html.contains("aap") && html.contains("oracle"));
    assert_eq!(
        stages(&out),
        ["dataset", "pretrain", "train", "eval", "shipped", "report"]
    );
    for f in [
        "data/train/manifest.json",
        "pretrain/checkpoint/model.safetensors",
        "train/checkpoint/env.json",
        "train/metrics.jsonl",
        "eval/aap_demo/results.json",
        "eval/oracle_demo/results.json",
    ] {
        assert!(out.join(f).exists(), "{f} missing");
    }
    let results = std::fs::read(out.join("eval/aap_demo/results.json")).unwrap();
    // Every shipped visual PointNav checkpoint is evaluated beside the
    // oracle, and reported; the particle ones are not (no houses to walk
    // in), nor the ObjectNav ones (another task).
    let pointnav = |p: &Path| {
        let env = std::fs::read_to_string(p.join("env.json")).unwrap();
        let model = common::json(&p.join("model.json"));
        env.contains("\"family\": \"nav\"") && model["config"]["goal"] == "pointnav"
    };
    let (shipped, others): (Vec<PathBuf>, Vec<PathBuf>) = std::fs::read_dir("assets/checkpoints")
        .unwrap()
        .map(|e| e.unwrap().path())
        .partition(|p| pointnav(p));
    let name = |p: &PathBuf| p.file_name().unwrap().to_string_lossy().into_owned();
    let shipped: Vec<String> = shipped.iter().map(name).collect();
    assert!(shipped.len() >= 2, "{shipped:?}");
    assert!(
        others.iter().any(|p| name(p) == "aap_objectnav"),
        "{others:?}"
    );
    for p in &others {
        assert!(
            !out.join("shipped/eval").join(name(p)).exists(),
            "{p:?} evaluated"
        );
    }
    for name in shipped.iter().map(String::as_str).chain(["oracle"]) {
        let r = out.join("shipped/eval").join(name).join("results.json");
        assert!(r.is_file(), "{} missing", r.display());
        let dir = r.parent().unwrap().display().to_string();
        assert!(html.contains(&dir), "{dir} not in the report");
    }

    // Everything done: a rerun only reports.
    let again = aap(&["quickstart", "--budget", "tiny", "--out", o]);
    assert!(again.status.success());
    assert!(String::from_utf8_lossy(&again.stderr).contains("already done"));

    // Redo evaluation: same checkpoint and splits, same results.
    let redo = aap(&[
        "quickstart",
        "--budget",
        "tiny",
        "--out",
        o,
        "--from",
        "eval",
    ]);
    assert!(
        redo.status.success(),
        "{}",
        String::from_utf8_lossy(&redo.stderr)
    );
    assert_eq!(
        std::fs::read(out.join("eval/aap_demo/results.json")).unwrap(),
        results
    );
    assert_eq!(
        stages(&out),
        ["dataset", "pretrain", "train", "eval", "shipped", "report"]
    );

    let bad = aap(&[
        "quickstart",
        "--budget",
        "tiny",
        "--out",
        o,
        "--from",
        "nope",
    ]);
    assert!(!bad.status.success());
    assert!(String::from_utf8_lossy(&bad.stderr).contains("the stages are"));
}
