//! Behaviour cloning as a user runs it: oracle trajectories into shards
//! (`oracle_action` is the oracle's own choice) → `aap bc` (learns to agree
//! with the oracle, resumes to the same weights, refuses other settings)
//! → its checkpoint evaluates as it is and starts `aap train --init`.

mod common;

use common::{aap, fails, json, ok, s, tensors, ROOT};
use std::path::{Path, PathBuf};
use std::process::Output;

fn dataset_toml(seed: u64, epsilon: f32) -> String {
    format!(
        "seed = {seed}\nepisodes = 6\nepisodes_per_shard = 3\nmax_steps = 24\n\
         scenes = [\"{ROOT}/assets/scenes/val\"]\n\
         [camera]\nwidth = 40\nheight = 40\n\
         [behaviour]\nepsilon = {epsilon}\nprobe_prob = 0.0\nprobe_all_at_start = false\n"
    )
}

fn dataset(dir: &Path, name: &str, seed: u64, epsilon: f32) -> PathBuf {
    common::dataset(dir, name, &dataset_toml(seed, epsilon))
}

/// A small AAP on 40×40 frames (the config `aap train` continues with).
fn train_config(dir: &Path) -> PathBuf {
    let cfg = dir.join("train.toml");
    std::fs::write(&cfg, common::tiny_visual_train_config(3, "")).unwrap();
    cfg
}

fn bc(cfg: &Path, data: &Path, val: &Path, out: &Path, steps: &str, lr: &str) -> Output {
    bc_with(cfg, &[data], val, out, steps, lr, &[])
}

fn bc_with(
    cfg: &Path,
    data: &[&Path],
    val: &Path,
    out: &Path,
    steps: &str,
    lr: &str,
    more: &[&str],
) -> Output {
    let data: Vec<String> = data.iter().flat_map(|d| ["--data".into(), s(d)]).collect();
    let (cfg, val, out) = (s(cfg), s(val), s(out));
    let mut args: Vec<&str> = vec!["bc", "--config", &cfg];
    args.extend(data.iter().map(String::as_str));
    args.extend_from_slice(more);
    args.extend_from_slice(&[
        "--val",
        &val,
        "--out",
        &out,
        "--steps",
        steps,
        "--eval-every",
        "5",
        "--batch",
        "4",
        "--segment",
        "6",
        "--val-batches",
        "2",
        "--lr",
        lr,
    ]);
    aap(&args)
}

/// 40 clone steps validated on their own training data: it runs, and the
/// cross-entropy falls by more than 0.1 nats. Returns the metrics records.
fn fit_learns(cfg: &Path, train: &Path, fit: &Path) -> Vec<serde_json::Value> {
    let out = bc(cfg, train, train, fit, "40", "3e-3");
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let lines: Vec<serde_json::Value> = std::fs::read_to_string(fit.join("metrics.jsonl"))
        .unwrap()
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    let ce = |r: &serde_json::Value| r["val"]["cross_entropy"].as_f64().unwrap();
    assert!(
        ce(&lines[7]) < ce(&lines[0]) - 0.1,
        "cross-entropy {} → {}",
        ce(&lines[0]),
        ce(&lines[7])
    );
    lines
}

fn inspect(dir: &Path) -> serde_json::Value {
    serde_json::from_slice(&ok(&["dataset", "inspect", &s(dir), "--json"]).stdout).unwrap()
}

#[test]
fn behaviour_cloning_learns_the_oracle_resumes_and_hands_over_to_ppo() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    // With no random action the behaviour is the oracle: every label is the action taken.
    let pure = dataset(d, "pure", 5, 0.0);
    assert_eq!(inspect(&pure)["oracle_agreement"], 1.0);
    let train = dataset(d, "train", 1, 0.3);
    let agree = inspect(&train)["oracle_agreement"].as_f64().unwrap();
    assert!((0.5..0.95).contains(&agree), "{agree}");

    // It learns: validated on its own training data, the cross-entropy falls.
    let cfg = train_config(d);
    let fit = d.join("fit");
    let lines = fit_learns(&cfg, &train, &fit);
    assert_eq!(lines.len(), 8, "one record per evaluation");
    // TensorBoard's view of the same log: each record's scalars once.
    let events = std::fs::read(fit.join("events.out.tfevents.aap")).unwrap();
    let tag = b"bc/val/cross_entropy";
    assert_eq!(events.windows(tag.len()).filter(|w| w == tag).count(), 8);
    let ce = |r: &serde_json::Value| r["val"]["cross_entropy"].as_f64().unwrap();
    let vmse = |r: &serde_json::Value| r["val"]["value_mse"].as_f64().unwrap();
    assert!(
        vmse(&lines[7]) < vmse(&lines[0]),
        "the value head did not learn"
    );
    assert!(ce(&lines[0]) < 16f64.ln() + 0.5, "{}", ce(&lines[0]));
    let summary = json(&fit.join("summary.json"));
    assert_eq!(summary["steps"], 40);

    // Straight to 10 steps, and 5 then 10: the same weights.
    let val = dataset(d, "val", 2, 0.3);
    let (a, b) = (d.join("a"), d.join("b"));
    for (out, steps) in [(&a, "10"), (&b, "5"), (&b, "10")] {
        let o = bc(&cfg, &train, &val, out, steps, "1e-3");
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    }
    assert_eq!(
        tensors(&a.join("checkpoint/model.safetensors")),
        tensors(&b.join("checkpoint/model.safetensors")),
        "a resumed run differs from a straight one"
    );
    let other = bc(&cfg, &train, &val, &b, "10", "3e-4");
    assert!(!other.status.success());
    assert!(String::from_utf8_lossy(&other.stderr).contains("other settings"));

    // The checkpoint evaluates as it is (env.json is in it) ...
    let splits = d.join("splits");
    ok(&[
        "dataset",
        "splits",
        "--out",
        &s(&splits),
        "--train-episodes",
        "1",
        "--val-episodes",
        "2",
        "--test-episodes",
        "1",
    ]);
    let ckpt = a.join("checkpoint");
    let out = ok(&[
        "eval",
        "--checkpoint",
        &s(&ckpt),
        "--splits",
        &s(&splits),
        "--split",
        "val",
        "--episodes",
        "2",
        "--out",
        &s(&d.join("eval")),
    ]);
    let summary: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    let sr = summary["splits"]["val"]["sr"]["mean"].as_f64().unwrap();
    assert!((0.0..=1.0).contains(&sr), "{summary}");

    // ... and PPO starts from it: every cloned parameter is loaded.
    let run = d.join("run");
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_aap"))
        .args(["train", "--config", &s(&cfg), "--out", &s(&run)])
        .args(["--init", &s(&ckpt), "--steps", "24"])
        .env("RUST_LOG", "info")
        .output()
        .unwrap();
    let log = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{log}");
    let (before, after) = (
        tensors(&ckpt.join("model.safetensors")),
        tensors(&run.join("checkpoint/model.safetensors")),
    );
    assert_eq!(before.len(), after.len());
    assert!(
        log.contains(&format!("initialised {} parameters", before.len())),
        "{log}"
    );
    assert!(
        before.iter().any(|(k, v)| after[k] != *v),
        "PPO changed nothing"
    );

    // A particle config has no shards to clone from: refused, saying why.
    let e = fails(&[
        "bc",
        "--config",
        &format!("{ROOT}/assets/configs/train_particle_pointnav.toml"),
        "--data",
        &s(&train),
        "--val",
        &s(&val),
        "--out",
        &s(&d.join("particle")),
    ]);
    assert!(e.contains("visual models"), "{e}");
}

fn shard_checksums(dir: &Path) -> Vec<String> {
    json(&dir.join("manifest.json"))["shards"]
        .as_array()
        .unwrap()
        .iter()
        .map(|s| s["sha256"].as_str().unwrap().to_string())
        .collect()
}

#[test]
fn a_dagger_round_records_the_students_states_with_the_oracles_labels() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let train = dataset(d, "data", 1, 0.3);
    let cfg = train_config(d);
    let clone = d.join("clone");
    let o = bc(&cfg, &train, &train, &clone, "5", "1e-3");
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let student = clone.join("checkpoint");
    let st = s(&student);

    // β = 0, no random actions: the student alone acts, the oracle labels.
    let round = |name: &str, beta: &str| {
        common::dataset_with(
            d,
            name,
            &dataset_toml(7, 0.0),
            &["--student", &st, "--beta", beta],
        )
    };
    let r1 = round("round1", "0");
    let agree = inspect(&r1)["oracle_agreement"].as_f64().unwrap();
    assert!(agree < 0.9, "a 5-step clone agrees with the oracle {agree}");
    let m = json(&r1.join("manifest.json"));
    let b = &m["config"]["behaviour"];
    assert_eq!(b["student"].as_str().unwrap(), st);
    let sha = dataset::manifest::sha256_file(&student.join("model.safetensors")).unwrap();
    assert_eq!(b["student_sha256"].as_str().unwrap(), sha);
    // Deterministic: the same student and config give the same bytes.
    assert_eq!(shard_checksums(&r1), shard_checksums(&round("again", "0")));
    // β = 1: the oracle always overrides the student.
    assert_eq!(inspect(&round("oracle", "1"))["oracle_agreement"], 1.0);

    // A student for other frames, or a config naming other weights: refused.
    let big = d.join("big.toml");
    std::fs::write(
        &big,
        dataset_toml(7, 0.0).replace("width = 40", "width = 64"),
    )
    .unwrap();
    let e = fails(&[
        "dataset",
        "generate",
        "--config",
        &s(&big),
        "--out",
        &s(&d.join("big")),
        "--student",
        &st,
    ]);
    assert!(e.contains("40x40") && e.contains("64x40"), "{e}");
    let named = d.join("named.toml");
    std::fs::write(
        &named,
        format!(
            "{}student = \"{st}\"\nstudent_sha256 = \"{}\"\n",
            dataset_toml(7, 0.0),
            "0".repeat(64)
        ),
    )
    .unwrap();
    let e = fails(&[
        "dataset",
        "generate",
        "--config",
        &s(&named),
        "--out",
        &s(&d.join("named")),
    ]);
    assert!(e.contains("student_sha256"), "{e}");

    // The next clone trains on both, starting from the last one.
    let (one, two) = (d.join("one"), d.join("two"));
    let init = ["--init", st.as_str(), "--init-optimizer"];
    for (out, data) in [(&one, vec![train.as_path()]), (&two, vec![&train, &r1])] {
        // 10 steps of 4 slots × 6: about a dozen episodes drawn.
        let o = bc_with(&cfg, &data, &train, out, "10", "1e-3", &init);
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    }
    let (w1, w2) = (
        tensors(&one.join("checkpoint/model.safetensors")),
        tensors(&two.join("checkpoint/model.safetensors")),
    );
    assert!(
        w1.iter().any(|(k, v)| w2[k] != *v),
        "the round's data changed nothing"
    );
    let e = bc_with(
        &cfg,
        &[&train],
        &train,
        &d.join("x"),
        "4",
        "1e-3",
        &["--init-optimizer"],
    );
    assert!(String::from_utf8_lossy(&e.stderr).contains("--init-optimizer needs --init"));
}

/// ObjectNav: the clone is fed the rows' target category (the dataset
/// reader's `target`), learns the ObjectNav oracle, and a dataset of the
/// other task is refused naming its manifest's field.
#[test]
fn objectnav_behaviour_cloning_learns_the_oracle_and_refuses_the_other_task() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let objectnav = |seed| {
        dataset_toml(seed, 0.3)
            .replace("max_steps = 24", "max_steps = 24\ntask = \"objectnav\"")
            .replace("height = 40\n", "height = 40\npitch = 30.0\n")
    };
    let train = common::dataset(d, "train", &objectnav(1));
    let cfg = d.join("train.toml");
    let toml = common::tiny_visual_train_config(3, "")
        .replace("task = \"pointnav\"", "task = \"objectnav\"")
        .replace("height = 40\n", "height = 40\npitch = 30.0\n");
    std::fs::write(&cfg, toml).unwrap();
    let fit = d.join("fit");
    fit_learns(&cfg, &train, &fit);
    let pointnav = dataset(d, "pointnav", 2, 0.3);
    let o = bc(&cfg, &pointnav, &train, &d.join("mixed"), "5", "1e-3");
    let e = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success() && e.contains("config.task"), "{e}");
    assert!(
        !d.join("mixed").exists(),
        "a refused clone wrote its folder"
    );
    // The same task seen by a level camera is another view: refused too.
    let level_toml =
        dataset_toml(4, 0.3).replace("max_steps = 24", "max_steps = 24\ntask = \"objectnav\"");
    let level = common::dataset(d, "level", &level_toml);
    let o = bc(&cfg, &level, &train, &d.join("level_clone"), "5", "1e-3");
    let e = String::from_utf8_lossy(&o.stderr);
    assert!(
        !o.status.success() && e.contains("config.camera.pitch is 0") && e.contains("level"),
        "{e}"
    );
    assert!(!d.join("level_clone").exists());
}
