//! End-to-end: the `aap` binary as a user runs it.

mod common;

use common::{fails, ok_stdout as ok, s};
use std::path::Path;

const TARGETS: [&str; 12] = render::tasks::OBJECTNAV_CATEGORIES;

#[test]
fn generate_info_render_and_refuse_bad_input() {
    let dir = tempfile::tempdir().unwrap();
    let d = |p: &str| dir.path().join(p).to_string_lossy().into_owned();
    ok(&[
        "scenes",
        "generate",
        "--out",
        &d("a"),
        "--count",
        "2",
        "--seed",
        "9",
    ]);
    ok(&[
        "scenes",
        "generate",
        "--out",
        &d("b"),
        "--count",
        "2",
        "--seed",
        "9",
    ]);
    for name in ["house_9_000.glb", "house_9_001.glb"] {
        let a = std::fs::read(dir.path().join("a").join(name)).unwrap();
        let b = std::fs::read(dir.path().join("b").join(name)).unwrap();
        assert!(a == b, "{name} differs between two runs with the same seed");
    }
    let scene = d("a/house_9_000.glb");
    let info: serde_json::Value =
        serde_json::from_str(&ok(&["scenes", "info", &scene, "--json"])).unwrap();
    assert!(info["triangles"].as_u64().unwrap() > 500);
    for t in TARGETS {
        assert!(
            info["categories"][t].as_u64().unwrap_or(0) >= 1,
            "no {t} in {info}"
        );
    }
    // Stand in the first room's centre.
    let rooms = info["instances"].as_array().unwrap();
    assert!(!rooms.is_empty());
    let b = &info["bounds"];
    let x = (
        (b["min"][0].as_f64().unwrap() + 1.0).to_string(),
        (b["min"][2].as_f64().unwrap() + 1.0).to_string(),
    );
    ok(&[
        "render",
        &scene,
        "--x",
        &x.0,
        "--z",
        &x.1,
        "--yaw",
        "-45",
        "--width",
        "80",
        "--height",
        "60",
        "--hfov",
        "90",
        "--rgb",
        &d("rgb.png"),
        "--depth",
        &d("depth.png"),
        "--mask",
        &d("mask.png"),
    ]);
    let rgb = image::open(d("rgb.png")).unwrap();
    assert_eq!((rgb.width(), rgb.height()), (80, 60));
    let depth = image::open(d("depth.png")).unwrap();
    assert!(
        matches!(depth, image::DynamicImage::ImageLuma16(_)),
        "depth is 16-bit millimetres"
    );
    let max_mm = depth.to_luma16().pixels().map(|p| p.0[0]).max().unwrap();
    assert!(max_mm > 300 && max_mm < 20_000, "max depth {max_mm} mm");
    assert!(Path::new(&d("mask.png")).exists());

    // Bad input: clear errors naming the problem, no panic.
    let err = fails(&[
        "render",
        &d("nothere.glb"),
        "--x",
        "0",
        "--z",
        "0",
        "--rgb",
        &d("x.png"),
    ]);
    assert!(err.contains("nothere.glb"), "{err}");
    let err = fails(&[
        "render",
        &scene,
        "--x",
        "1",
        "--z",
        "1",
        "--hfov",
        "0",
        "--rgb",
        &d("x.png"),
    ]);
    assert!(err.contains("hfov"), "{err}");
    let err = fails(&["render", &scene, "--x", "1", "--z", "1"]);
    assert!(err.contains("--rgb"), "{err}");
    std::fs::write(
        dir.path().join("broken.glb"),
        b"glTF\x02\x00\x00\x00garbage",
    )
    .unwrap();
    let err = fails(&["scenes", "info", &d("broken.glb")]);
    assert!(err.contains("broken.glb"), "{err}");
    let err = fails(&[
        "scenes",
        "generate",
        "--out",
        &d("c"),
        "--min-rooms",
        "3",
        "--max-rooms",
        "2",
    ]);
    assert!(err.contains("rooms"), "{err}");
    assert!(!err.contains("panicked"), "{err}");
}

#[test]
fn bench_and_tour_write_machine_readable_summaries() {
    let out = ok(&["bench", "render", "--seconds", "0.05", "--json"]);
    let report: serde_json::Value = serde_json::from_str(&out).unwrap();
    assert!(!report["adapter"].as_str().unwrap().is_empty());
    let rows = report["rows"].as_array().unwrap();
    assert_eq!(rows.len(), 6);
    for r in rows {
        assert!(r["views_per_second"].as_f64().unwrap() > 0.0);
    }
    let dir = tempfile::tempdir().unwrap();
    let out_dir = dir.path().join("tour");
    let printed = ok(&[
        "tour",
        "--out",
        out_dir.to_str().unwrap(),
        "--turns",
        "4",
        "--width",
        "32",
        "--height",
        "32",
    ]);
    assert!(printed.trim_end().ends_with("tour.png"), "{printed}");
    let summary: serde_json::Value =
        serde_json::from_slice(&std::fs::read(out_dir.join("tour.json")).unwrap()).unwrap();
    let n = summary["poses"].as_array().unwrap().len();
    assert!(n >= 4 && n.is_multiple_of(4));
    assert!(out_dir.join("frames/000_depth.png").exists());
}

#[test]
fn shipped_scenes_load_hold_every_target_and_splits_are_disjoint() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("assets/scenes");
    let mut seeds = std::collections::BTreeMap::new();
    for split in ["train", "val", "test"] {
        let mut n = 0;
        for entry in std::fs::read_dir(root.join(split)).unwrap() {
            let path = entry.unwrap().path();
            if path.extension().is_none_or(|e| e != "glb") {
                continue;
            }
            let scene = render::load_scene(&path).unwrap();
            let info = scene.info();
            for t in TARGETS {
                assert!(
                    info.categories.contains_key(t),
                    "{}: no {t}",
                    path.display()
                );
            }
            let seed = scene.extras.as_ref().unwrap()["seed"].as_u64().unwrap();
            assert!(
                seeds.insert(seed, split).is_none(),
                "seed {seed} shipped twice"
            );
            n += 1;
        }
        assert!(n >= 2, "{split}: {n} scenes");
    }
}

#[test]
fn episodes_play_and_bench_sim() {
    let dir = tempfile::tempdir().unwrap();
    let d = |p: &str| dir.path().join(p).to_string_lossy().into_owned();
    let scenes = format!("{}/assets/scenes/val", env!("CARGO_MANIFEST_DIR"));
    for task in ["pointnav", "objectnav"] {
        let out = d(&format!("{task}.jsonl"));
        ok(&[
            "episodes",
            "sample",
            "--scenes",
            &scenes,
            "--task",
            task,
            "--count",
            "6",
            "--seed",
            "3",
            "--out",
            &out,
            "--drift-m",
            "0.1",
        ]);
        let text = std::fs::read_to_string(&out).unwrap();
        let specs: Vec<serde_json::Value> = text
            .lines()
            .map(|l| serde_json::from_str(l).unwrap())
            .collect();
        assert_eq!(specs.len(), 6);
        assert!(specs
            .iter()
            .all(|s| s["task"] == task && s["drift_m"] == 0.1));
        let g = specs[0]["geodesic"].as_f64().unwrap();
        assert!((1.0..=30.0).contains(&g), "geodesic {g}");
    }
    let err = fails(&[
        "episodes",
        "sample",
        "--scenes",
        &scenes,
        "--task",
        "fly",
        "--out",
        &d("x.jsonl"),
    ]);
    assert!(err.contains("fly"), "{err}");

    let scene = format!("{scenes}/house_2_000.glb");
    let printed = ok(&[
        "play",
        &scene,
        "--actions",
        "2,2,5,2,14,0,15",
        "--drift-m",
        "0.1",
        "--drift-r",
        "-10",
        "--width",
        "32",
        "--height",
        "32",
        "--out",
        &d("play"),
    ]);
    assert!(printed.trim_end().ends_with("map.png"), "{printed}");
    let summary: serde_json::Value =
        serde_json::from_slice(&std::fs::read(d("play/play.json")).unwrap()).unwrap();
    let steps = summary["steps"].as_array().unwrap();
    assert_eq!(steps.len(), 7);
    assert_eq!(steps[6]["action_name"], "End");
    assert!(summary["episode"]["episode_length"] == 7);
    // Rotate(60) with d_r = -10 turns 50 degrees (plus noise).
    let turn = steps[2]["motion"]["delta"][2].as_f64().unwrap();
    assert!((turn - 50.0).abs() < 3.0, "turn {turn}");
    assert!(std::path::Path::new(&d("play/frames/007.png")).exists());
    let map = image::open(d("play/map.png")).unwrap();
    assert!(map.width() > 50 && map.height() > 50);
    // The GIF: one frame per observation (start + 7 steps), each the view
    // beside the map.
    use image::AnimationDecoder;
    let gif = std::io::BufReader::new(std::fs::File::open(d("play/episode.gif")).unwrap());
    let frames = image::codecs::gif::GifDecoder::new(gif)
        .unwrap()
        .into_frames()
        .collect_frames()
        .unwrap();
    assert_eq!(frames.len(), 8);
    assert!(frames[0].buffer().width() > map.width());
    let err = fails(&["play", &scene, "--actions", "2,99", "--out", &d("play2")]);
    assert!(err.contains("99"), "{err}");

    let report: serde_json::Value =
        serde_json::from_str(&ok(&["bench", "sim", "--seconds", "0.05", "--json"])).unwrap();
    assert_eq!(report["navigation"].as_array().unwrap().len(), 5);
    assert!(
        report["navigation"][0]["steps_per_second"]
            .as_f64()
            .unwrap()
            > 0.0
    );
    assert!(!report["particle"]["rows"].as_array().unwrap().is_empty());
}

#[test]
fn every_floating_point_argument_must_be_finite() {
    let dir = tempfile::tempdir().unwrap();
    let out = s(&dir.path().join("x"));
    for (args, flag) in [
        (
            vec![
                "eval",
                "--agent",
                "oracle",
                "--particle-drifts",
                "nan,3",
                "--out",
                &out,
            ],
            "--particle-drifts",
        ),
        (
            vec![
                "episodes",
                "sample",
                "--scenes",
                "assets/scenes/val",
                "--drift-m",
                "inf",
                "--out",
                &out,
            ],
            "--drift-m",
        ),
        (
            vec![
                "bc", "--config", "c.toml", "--data", "d", "--val", "v", "--out", &out, "--lr",
                "NaN",
            ],
            "--lr",
        ),
        (
            vec!["dataset", "generate", "--out", &out, "--beta", "inf"],
            "--beta",
        ),
    ] {
        let e = fails(&args);
        assert!(
            e.contains(flag) && e.contains("not a finite number"),
            "{args:?}: {e}"
        );
    }
    assert!(
        !dir.path().join("x").exists(),
        "a refused command wrote its output"
    );
}

/// `--device` names what it cannot open and how to build for it;
/// `AAP_KERNELS` runs the composed kernels (a GPU's path) on the CPU.
#[test]
fn devices_and_kernels_are_chosen_from_the_command_line() {
    let bench = ["bench", "train", "--case", "particle", "--seconds", "0"];
    for (device, feature) in [("cuda", "cuda"), ("metal:0", "metal")] {
        let built = match feature {
            "cuda" => candle_core::utils::cuda_is_available(),
            _ => candle_core::utils::metal_is_available(),
        };
        if !built {
            let e = fails(&[&bench[..], &["--device", device]].concat());
            assert!(e.contains(&format!("--features {feature}")), "{e}");
        }
    }
    let e = fails(&[&bench[..], &["--device", "tpu"]].concat());
    assert!(e.contains("expected cpu, cuda"), "{e}");
    for kernels in ["fused", "composed"] {
        let out = common::command()
            .args(bench)
            .args(["--device", "cpu", "--json"])
            .env("AAP_KERNELS", kernels)
            .output()
            .unwrap();
        common::assert_ok(&out);
    }
    let out = common::command()
        .args(bench)
        .env("AAP_KERNELS", "gpu")
        .output()
        .unwrap();
    let e = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success() && e.contains("AAP_KERNELS"), "{e}");
    // Shards: none is refused; two run and are reported.
    let e = fails(&[&bench[..], &["--shards", "0"]].concat());
    assert!(e.contains("--shards"), "{e}");
    let out = common::command()
        .args(bench)
        .args(["--shards", "2", "--json"])
        .output()
        .unwrap();
    common::assert_ok(&out);
    let r: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(r["shards"], 2, "{r}");
}
