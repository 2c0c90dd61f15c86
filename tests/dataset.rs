//! The dataset pipeline as a user runs it: a generation killed mid-way and
//! rerun gives exactly the bytes of an uninterrupted run; corruption is
//! reported by name; splits cover the protocol.

mod common;

use common::{command as aap, ok_stdout as run_ok};
use std::path::Path;
use std::process::Stdio;
use std::time::{Duration, Instant};

/// Every file but `provenance.json` (it names the process: host, command).
fn files(dir: &Path) -> Vec<(String, Vec<u8>)> {
    let mut v: Vec<(String, Vec<u8>)> = std::fs::read_dir(dir)
        .unwrap()
        .filter(|e| e.as_ref().unwrap().file_name() != "provenance.json")
        .map(|e| {
            let p = e.unwrap().path();
            (
                p.file_name().unwrap().to_string_lossy().into_owned(),
                std::fs::read(&p).unwrap(),
            )
        })
        .collect();
    v.sort();
    v
}

#[test]
fn killed_generation_resumes_to_identical_bytes_and_corruption_is_named() {
    let root = env!("CARGO_MANIFEST_DIR");
    let dir = tempfile::tempdir().unwrap();
    let config = dir.path().join("tiny.toml");
    std::fs::write(
        &config,
        format!(
            "episodes = 24\nepisodes_per_shard = 3\nrow_group_rows = 64\nmax_steps = 60\nnum_envs = 3\nscenes = [\"{root}/assets/scenes/val\"]\n[camera]\nwidth = 96\nheight = 96\n"
        ),
    )
    .unwrap();
    let cfg = config.to_str().unwrap();
    let a = dir.path().join("a");
    let b = dir.path().join("b");
    run_ok(&[
        "dataset",
        "generate",
        "--config",
        cfg,
        "--out",
        a.to_str().unwrap(),
    ]);

    // Kill a second run once its second shard is complete, mid-way through the rest.
    let mut child = aap()
        .args([
            "dataset",
            "generate",
            "--config",
            cfg,
            "--out",
            b.to_str().unwrap(),
        ])
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    let start = Instant::now();
    while !b.join("shard-00001.parquet.json").exists() {
        assert!(
            start.elapsed() < Duration::from_secs(120),
            "no shard appeared"
        );
        assert!(
            child.try_wait().unwrap().is_none(),
            "generation finished before it could be killed"
        );
        std::thread::sleep(Duration::from_millis(2));
    }
    child.kill().unwrap();
    child.wait().unwrap();
    assert!(
        !b.join("manifest.json").exists(),
        "killed before the end, so no manifest"
    );
    assert!(
        !b.join("shard-00007.parquet").exists(),
        "killed before the last shard"
    );
    // Also damage a complete shard: the rerun must notice by checksum and redo it.
    let s0 = b.join("shard-00000.parquet");
    let mut bytes = std::fs::read(&s0).unwrap();
    let mid = bytes.len() / 2;
    bytes[mid] ^= 0xff;
    std::fs::write(&s0, bytes).unwrap();

    run_ok(&[
        "dataset",
        "generate",
        "--config",
        cfg,
        "--out",
        b.to_str().unwrap(),
    ]);
    let (fa, fb) = (files(&a), files(&b));
    assert_eq!(
        fa.iter().map(|f| &f.0).collect::<Vec<_>>(),
        fb.iter().map(|f| &f.0).collect::<Vec<_>>()
    );
    for ((name, x), (_, y)) in fa.iter().zip(&fb) {
        assert!(
            x == y,
            "{name} differs between the uninterrupted and the resumed run"
        );
    }
    assert!(run_ok(&["dataset", "validate", b.to_str().unwrap()]).contains("ok"));
    let prov: serde_json::Value =
        serde_json::from_slice(&std::fs::read(b.join("provenance.json")).unwrap()).unwrap();
    assert!(prov["command"]
        .as_array()
        .unwrap()
        .iter()
        .any(|a| a == "generate"));
    assert!(
        prov["adapter"].as_str().is_some_and(|a| !a.is_empty()),
        "{prov}"
    );

    // A corrupted shard is named by validate, and validate fails.
    let mut bytes = std::fs::read(b.join("shard-00003.parquet")).unwrap();
    let n = bytes.len();
    bytes.truncate(n / 2);
    std::fs::write(b.join("shard-00003.parquet"), bytes).unwrap();
    let out = aap()
        .args(["dataset", "validate", b.to_str().unwrap()])
        .output()
        .unwrap();
    assert!(!out.status.success());
    let text =
        String::from_utf8_lossy(&out.stdout).into_owned() + &String::from_utf8_lossy(&out.stderr);
    assert!(text.contains("shard-00003.parquet"), "{text}");
    // The reader refuses it too, naming it.
    let err = dataset::reader::DatasetReader::open(&b)
        .err()
        .map(|e| format!("{e:#}"))
        .unwrap_or_default();
    assert!(
        err.contains("shard-00003.parquet"),
        "reader accepted a truncated shard: {err}"
    );
}

#[test]
fn scale_out_workers_merge_into_one_dataset() {
    let root = env!("CARGO_MANIFEST_DIR");
    let dir = tempfile::tempdir().unwrap();
    let config = dir.path().join("tiny.toml");
    std::fs::write(
        &config,
        format!("episodes = 6\nepisodes_per_shard = 2\nmax_steps = 20\nscenes = [\"{root}/assets/scenes/val\"]\n"),
    )
    .unwrap();
    let cfg = config.to_str().unwrap();
    let whole = dir.path().join("whole");
    let (w0, w1) = (dir.path().join("w0"), dir.path().join("w1"));
    run_ok(&[
        "dataset",
        "generate",
        "--config",
        cfg,
        "--out",
        whole.to_str().unwrap(),
    ]);
    for (i, w) in [&w0, &w1].iter().enumerate() {
        let i = i.to_string();
        run_ok(&[
            "dataset",
            "generate",
            "--config",
            cfg,
            "--out",
            w.to_str().unwrap(),
            "--shard-index",
            &i,
            "--num-shards",
            "2",
        ]);
    }
    run_ok(&[
        "dataset",
        "merge",
        w0.to_str().unwrap(),
        w1.to_str().unwrap(),
    ]);
    let m0: serde_json::Value =
        serde_json::from_slice(&std::fs::read(w0.join("manifest.json")).unwrap()).unwrap();
    let mw: serde_json::Value =
        serde_json::from_slice(&std::fs::read(whole.join("manifest.json")).unwrap()).unwrap();
    assert_eq!(
        m0["shards"], mw["shards"],
        "the merged shards equal a single run's"
    );
    assert!(run_ok(&["dataset", "validate", w0.to_str().unwrap()]).contains("ok"));
    // Bad config values are named, with the file.
    let never = dir.path().join("never");
    let refused = |text: &str| -> String {
        std::fs::write(&config, text).unwrap();
        let out = aap()
            .args([
                "dataset",
                "generate",
                "--config",
                cfg,
                "--out",
                never.to_str().unwrap(),
            ])
            .output()
            .unwrap();
        assert!(!out.status.success(), "{text:?} was accepted");
        String::from_utf8_lossy(&out.stderr).into_owned()
    };
    let err = refused("episodes = 0\n");
    assert!(
        err.contains("tiny.toml") && err.contains("episodes"),
        "{err}"
    );
    let err = refused("episode = 3\n");
    assert!(err.contains("episode"), "{err}");
}

#[test]
fn splits_cover_the_protocol_on_disjoint_scenes() {
    let root = env!("CARGO_MANIFEST_DIR");
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("splits");
    run_ok(&[
        "dataset",
        "splits",
        "--scenes",
        &format!("{root}/assets/scenes"),
        "--out",
        out.to_str().unwrap(),
        "--train-episodes",
        "8",
        "--val-episodes",
        "4",
        "--test-episodes",
        "4",
    ]);
    let read = |name: &str| -> Vec<serde_json::Value> {
        std::fs::read_to_string(out.join(format!("{name}.jsonl")))
            .unwrap()
            .lines()
            .map(|l| serde_json::from_str(l).unwrap())
            .collect()
    };
    for s in read("test_dm_+0.4") {
        assert_eq!(
            (
                s["drift_m"].as_f64().unwrap() as f32,
                s["drift_r"].as_f64().unwrap()
            ),
            (0.4, 0.0)
        );
        assert!(s["scene"].as_str().unwrap().contains("/test/"));
    }
    for s in read("test_dr_+180") {
        assert_eq!(s["drift_r"], 180.0);
    }
    for s in read("test_disabled_left") {
        assert_eq!(s["disabled"], 0b11111 << 10);
        assert!((s["drift_m"].as_f64().unwrap() - 0.2).abs() < 1e-6);
    }
    assert!(read("test_drift_change")
        .iter()
        .all(|s| s["drift_change"]["step"].as_u64().is_some()));
    assert!(read("train")
        .iter()
        .all(|s| s["scene"].as_str().unwrap().contains("/train/")));
    assert!(read("val")
        .iter()
        .all(|s| s["scene"].as_str().unwrap().contains("/val/")));
    let seen = read("val_seen");
    assert!(seen.iter().all(|s| {
        s["scene"].as_str().unwrap().contains("/val/")
            && s["drift_m"].as_f64().unwrap().abs() <= 0.05
            && s["drift_r"].as_f64().unwrap().abs() <= 15.0
    }));
    let summary: serde_json::Value =
        serde_json::from_slice(&std::fs::read(out.join("splits.json")).unwrap()).unwrap();
    assert_eq!(summary["splits"].as_array().unwrap().len(), 23);
}

#[test]
fn splits_take_another_val_folder_and_name_a_missing_one() {
    let root = env!("CARGO_MANIFEST_DIR");
    let dir = tempfile::tempdir().unwrap();
    // Val read from the shipped test houses: its episodes name them, test's stay as they were.
    let out = dir.path().join("splits");
    let val = format!("{root}/assets/scenes/test");
    run_ok(&[
        "dataset",
        "splits",
        "--scenes",
        &format!("{root}/assets/scenes"),
        "--val-scenes",
        &val,
        "--out",
        out.to_str().unwrap(),
        "--train-episodes",
        "2",
        "--val-episodes",
        "4",
        "--test-episodes",
        "2",
    ]);
    let val_file = std::fs::read_to_string(out.join("val.jsonl")).unwrap();
    assert_eq!(val_file.lines().count(), 4);
    assert!(
        val_file.lines().all(|l| l.contains("/test/house_3_")),
        "{val_file}"
    );
    let summary: serde_json::Value =
        serde_json::from_slice(&std::fs::read(out.join("splits.json")).unwrap()).unwrap();
    assert_eq!(summary["scene_folders"]["val"], val.as_str());
    assert!(summary["scene_folders"]["train"]
        .as_str()
        .unwrap()
        .ends_with("assets/scenes/train"));
    // A folder that is not there: refused, naming it and the set; nothing written.
    let out2 = dir.path().join("splits2");
    let missing = dir.path().join("no_such_houses");
    let o = aap()
        .args(["dataset", "splits", "--val-scenes"])
        .arg(&missing)
        .arg("--out")
        .arg(&out2)
        .current_dir(root)
        .output()
        .unwrap();
    assert!(!o.status.success());
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        err.contains("no_such_houses") && err.contains("val scene folder"),
        "{err}"
    );
    assert!(!out2.exists());
}

#[test]
fn a_folder_refuses_another_config_and_names_from_files_stay_in_their_folder() {
    let root = env!("CARGO_MANIFEST_DIR");
    let dir = tempfile::tempdir().unwrap();
    let config = dir.path().join("tiny.toml");
    let text = format!(
        "episodes = 2\nepisodes_per_shard = 1\nmax_steps = 10\nscenes = [\"{root}/assets/scenes/val\"]\n"
    );
    std::fs::write(&config, &text).unwrap();
    let (cfg, out) = (config.to_str().unwrap(), dir.path().join("data"));
    let gen = |extra: &[&str]| {
        aap()
            .args(["dataset", "generate", "--config", cfg, "--out"])
            .arg(&out)
            .args(extra)
            .output()
            .unwrap()
    };
    assert!(gen(&[]).status.success());
    let before = files(&out);
    // Another seed into the same folder: refused, naming the field; nothing changed.
    let o = gen(&["--seed", "9"]);
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success());
    assert!(
        err.contains("another config") && err.contains("seed"),
        "{err}"
    );
    assert_eq!(files(&out), before);
    // The same config again: accepted, the same bytes.
    assert!(gen(&[]).status.success());
    assert_eq!(files(&out), before);

    // `validate` sees a config file that is not the manifest's.
    let cfg_file = out.join("dataset_config.json");
    let mut c: serde_json::Value =
        serde_json::from_slice(&std::fs::read(&cfg_file).unwrap()).unwrap();
    c["seed"] = 9.into();
    std::fs::write(&cfg_file, serde_json::to_vec(&c).unwrap()).unwrap();
    let v = aap()
        .args(["dataset", "validate"])
        .arg(&out)
        .output()
        .unwrap();
    let report = String::from_utf8_lossy(&v.stdout);
    assert!(report.contains("dataset_config.json"), "{report}");

    // A manifest whose shard name leaves the folder is refused by name.
    let m_path = out.join("manifest.json");
    let mut m: serde_json::Value =
        serde_json::from_slice(&std::fs::read(&m_path).unwrap()).unwrap();
    m["shards"][0]["file"] = "../outside.parquet".into();
    std::fs::write(&m_path, serde_json::to_vec(&m).unwrap()).unwrap();
    // `merge` reads the workers' part manifests.
    std::fs::copy(&m_path, out.join("manifest.part-0-of-1.json")).unwrap();
    for args in [vec!["dataset", "validate"], vec!["dataset", "merge"]] {
        let o = aap().args(&args).arg(&out).output().unwrap();
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(!o.status.success(), "{args:?} accepted it");
        assert!(
            err.contains("shards[0].file") && err.contains("plain file name"),
            "{err}"
        );
    }
    assert!(!dir.path().join("outside.parquet").exists());
}

#[test]
fn set_overrides_a_dataset_config_field_and_is_checked_like_the_file() {
    let root = env!("CARGO_MANIFEST_DIR");
    let dir = tempfile::tempdir().unwrap();
    let config = dir.path().join("tiny.toml");
    std::fs::write(
        &config,
        format!("episodes = 4\nepisodes_per_shard = 2\nmax_steps = 8\nscenes = [\"{root}/assets/scenes/val\"]\n"),
    )
    .unwrap();
    let out = dir.path().join("data");
    let gen = |sets: &[&str]| {
        let mut c = aap();
        c.args([
            "dataset",
            "generate",
            "--config",
            config.to_str().unwrap(),
            "--out",
        ])
        .arg(&out);
        for s in sets {
            c.args(["--set", s]);
        }
        c.output().unwrap()
    };
    for (set, field) in [
        ("behaviour.beta=2", "behaviour.beta"),
        ("behaviour.epsilonn=0.1", "epsilonn"),
    ] {
        let o = gen(&[set]);
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(!o.status.success(), "{set} accepted");
        assert!(
            err.contains(field) && err.contains(&format!("--set {set}")),
            "{err}"
        );
    }
    assert!(!out.exists(), "a refused config wrote its folder");
    assert!(gen(&["episodes=2", "behaviour.epsilon=0.0"])
        .status
        .success());
    let m: serde_json::Value =
        serde_json::from_slice(&std::fs::read(out.join("manifest.json")).unwrap()).unwrap();
    assert_eq!(m["config"]["episodes"], 2);
    assert_eq!(m["config"]["behaviour"]["epsilon"], 0.0);
}
