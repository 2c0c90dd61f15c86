//! The pretrained frame encoder as a user runs it: shards with depth →
//! `aap pretrain-encoder` (resumes to the same weights, refuses other
//! settings) → `aap train` with `[encoder]` (the CNN stays exactly the
//! pretrained one, the layer after it trains) → `aap eval` of that
//! checkpoint.

mod common;

use common::{aap, fails, ok, s, tensors, ROOT};
use std::path::{Path, PathBuf};
use std::process::Output;

/// A 40×40 dataset with depth on the validation houses.
fn dataset(dir: &Path, name: &str, seed: u64) -> PathBuf {
    common::dataset(
        dir,
        name,
        &format!(
            "seed = {seed}\nepisodes = 4\nepisodes_per_shard = 2\nmax_steps = 24\n\
             scenes = [\"{ROOT}/assets/scenes/val\"]\ndepth = true\n\
             [camera]\nwidth = 40\nheight = 40\n"
        ),
    )
}

fn pretrain(data: &Path, val: &Path, out: &Path, steps: &str, lr: &str) -> Output {
    aap(&[
        "pretrain-encoder",
        "--data",
        &s(data),
        "--val",
        &s(val),
        "--out",
        &s(out),
        "--steps",
        steps,
        "--eval-every",
        "2",
        "--batch",
        "2",
        "--window",
        "3",
        "--val-batches",
        "2",
        "--features",
        "16",
        "--lr",
        lr,
        // A finer first layer than the default 8x4 (40 → 19 → 8 → 3).
        "--conv-geometry",
        "4x2,4x2,4x2",
    ])
}

#[test]
fn pretrained_encoder_resumes_trains_frozen_under_ppo_and_evaluates() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let (train, val) = (dataset(d, "train", 1), dataset(d, "val", 2));

    // Straight to 4 steps, and 2 then 4 in two runs: the same encoder.
    let (a, b) = (d.join("enc_a"), d.join("enc_b"));
    assert!(pretrain(&train, &val, &a, "4", "1e-3").status.success());
    assert!(pretrain(&train, &val, &b, "2", "1e-3").status.success());
    assert!(pretrain(&train, &val, &b, "4", "1e-3").status.success());
    let (wa, wb) = (
        std::fs::read(a.join("encoder.safetensors")).unwrap(),
        std::fs::read(b.join("encoder.safetensors")).unwrap(),
    );
    assert!(
        wa == wb,
        "a resumed pretraining differs from a straight one"
    );
    let card: serde_json::Value =
        serde_json::from_slice(&std::fs::read(a.join("encoder.json")).unwrap()).unwrap();
    assert_eq!(card["features"], 16);
    assert_eq!(card["steps"], 4);
    let manifest: serde_json::Value =
        serde_json::from_slice(&std::fs::read(train.join("manifest.json")).unwrap()).unwrap();
    assert_eq!(
        card["camera"], manifest["config"]["camera"],
        "the card records the camera of its training frames"
    );
    assert_eq!(
        card["conv_geometry"],
        serde_json::json!([[4, 2], [4, 2], [4, 2]])
    );
    let model_card = std::fs::read_to_string(a.join("MODEL_CARD.md")).unwrap();
    assert!(
        model_card.contains("conv 4x4/2 → 32, 4x4/2 → 64, 4x4/2 → 64"),
        "{model_card}"
    );
    let scores = card["val_scores"].as_array().unwrap();
    assert_eq!(scores.len(), 2, "depth and egomotion are scored");
    for sc in scores {
        assert!(sc["loss"].as_f64().unwrap().is_finite(), "{sc}");
        assert!(sc["baseline_loss"].as_f64().unwrap() > 0.0, "{sc}");
    }
    assert!(a.join("MODEL_CARD.md").exists() && a.join("summary.json").exists());
    let metrics = std::fs::read_to_string(b.join("metrics.jsonl")).unwrap();
    assert_eq!(
        metrics.lines().count(),
        2,
        "one record per evaluation, none twice"
    );
    // TensorBoard's view of the log, cut back and extended with it on resume.
    let events = std::fs::read(b.join("events.out.tfevents.aap")).unwrap();
    let tag = b"pretrain_encoder/val/depth/explained";
    assert_eq!(events.windows(tag.len()).filter(|w| w == tag).count(), 2);

    // Other settings on the same folder are refused, naming the reason.
    let other = pretrain(&train, &val, &b, "4", "3e-4");
    assert!(!other.status.success());
    assert!(String::from_utf8_lossy(&other.stderr).contains("other settings"));
    // A dataset without depth is refused, naming the folder.
    let plain = d.join("plain.toml");
    std::fs::write(
        &plain,
        format!(
            "episodes = 2\nmax_steps = 12\nscenes = [\"{ROOT}/assets/scenes/val\"]\n\
             [camera]\nwidth = 40\nheight = 40\n"
        ),
    )
    .unwrap();
    ok(&[
        "dataset",
        "generate",
        "--config",
        &s(&plain),
        "--out",
        &s(&d.join("plain")),
    ]);
    let no_depth = pretrain(&d.join("plain"), &val, &d.join("enc_c"), "2", "1e-3");
    assert!(!no_depth.status.success());
    assert!(String::from_utf8_lossy(&no_depth.stderr).contains("stores none"));
    // A geometry the frames cannot hold, and one that does not parse, are
    // refused by name before anything is written.
    for (geometry, says) in [
        ("8x4,4x2,30x1", "conv_geometry"),
        ("8by4,4x2,3x1", "--conv-geometry"),
    ] {
        let out = d.join("enc_bad");
        let r = aap(&[
            "pretrain-encoder",
            "--data",
            &s(&train),
            "--val",
            &s(&val),
            "--out",
            &s(&out),
            "--steps",
            "2",
            "--conv-geometry",
            geometry,
        ]);
        let err = String::from_utf8_lossy(&r.stderr);
        assert!(
            !r.status.success() && err.contains(says),
            "{geometry}: {err}"
        );
        assert!(!out.join("encoder.json").exists());
    }

    // PPO with the encoder frozen: the CNN is the encoder's, bit for bit.
    let cfg = d.join("train.toml");
    std::fs::write(
        &cfg,
        common::tiny_visual_train_config(1, &format!("[encoder]\npath = \"{}\"\n", s(&a))),
    )
    .unwrap();
    let run = d.join("run");
    ok(&["train", "--config", &s(&cfg), "--out", &s(&run)]);
    let enc = tensors(&a.join("encoder.safetensors"));
    let model = tensors(&run.join("checkpoint/model.safetensors"));
    let init = {
        // The same model before training: the adapter's starting weights.
        let (vm, vb) = train::nn::seeded_var_builder(1, &candle_core::Device::Cpu);
        let tc = train::ppo::TrainConfig::load(&cfg).unwrap();
        let mc = tc.model_config().unwrap();
        let _policy = train::models::build("aap", vb, &mc).unwrap();
        let w = vm.data().lock().unwrap()["visual.adapter.weight"]
            .flatten_all()
            .unwrap()
            .to_vec1::<f32>()
            .unwrap();
        w
    };
    for (name, w) in &enc {
        assert_eq!(
            &model[&format!("visual.{name}")],
            w,
            "visual.{name} changed"
        );
    }
    assert_ne!(
        model["visual.adapter.weight"], init,
        "the adapter did not train"
    );
    let meta: serde_json::Value =
        serde_json::from_slice(&std::fs::read(run.join("checkpoint/model.json")).unwrap()).unwrap();
    assert_eq!(
        meta["config"]["frame_encoder"]["pretrained"]["frozen"], true,
        "{meta}"
    );
    assert_eq!(meta["config"]["conv_geometry"], card["conv_geometry"]);

    // The same CNN under a camera 30° down sees frames it never saw:
    // refused by `aap train` (env.camera) and `aap pretrain` (the data's),
    // naming the encoder and the field, before anything is written.
    let pitched = d.join("enc_pitched_card");
    std::fs::create_dir_all(&pitched).unwrap();
    for f in ["encoder.safetensors", "MODEL_CARD.md"] {
        std::fs::copy(a.join(f), pitched.join(f)).unwrap();
    }
    let mut down = card.clone();
    down["camera"]["pitch"] = serde_json::json!(30.0);
    std::fs::write(pitched.join("encoder.json"), down.to_string()).unwrap();
    let cfg_down = d.join("train_down.toml");
    std::fs::write(
        &cfg_down,
        common::tiny_visual_train_config(1, &format!("[encoder]\npath = \"{}\"\n", s(&pitched))),
    )
    .unwrap();
    let run_down = d.join("run_down");
    let e = fails(&["train", "--config", &s(&cfg_down), "--out", &s(&run_down)]);
    assert!(
        e.contains("enc_pitched_card") && e.contains("camera.pitch = 30"),
        "{e}"
    );
    assert!(!run_down.join("checkpoint").exists());
    let fwd = d.join("fwd_down");
    let e = fails(&[
        "pretrain",
        "--data",
        &s(&train),
        "--val",
        &s(&val),
        "--encoder",
        &s(&pitched),
        "--steps",
        "1",
        "--out",
        &s(&fwd),
    ]);
    assert!(
        e.contains("enc_pitched_card") && e.contains("--data"),
        "{e}"
    );
    assert!(!fwd.join("checkpoint").exists());

    // The checkpoint holds the CNN: evaluation needs nothing else.
    let splits = d.join("splits");
    ok(&[
        "dataset",
        "splits",
        "--out",
        &s(&splits),
        "--train-episodes",
        "1",
        "--val-episodes",
        "1",
        "--test-episodes",
        "2",
    ]);
    let out = ok(&[
        "eval",
        "--checkpoint",
        &s(&run.join("checkpoint")),
        "--splits",
        &s(&splits),
        "--split",
        "test_dr_+90",
        "--episodes",
        "2",
        "--out",
        &s(&d.join("eval")),
    ]);
    let summary: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    let sr = summary["splits"]["test_dr_+90"]["sr"]["mean"]
        .as_f64()
        .unwrap();
    assert!((0.0..=1.0).contains(&sr), "{summary}");
}

/// Semantic frames as a user makes them: ObjectNav shards with
/// `free_space = true` shards store, per row, the free floor
/// `wander::free_space` measures from the row's pose in its house's
/// navigation grid, every collision of a move ahead is blocked ahead, and
/// they validate; `--targets free_space` trains on them and scores
/// "blocked ahead" by ROC AUC; shards without the column are refused,
/// naming the folder and the setting.
#[test]
fn free_space_matches_the_grid_and_pretrains_the_free_space_target() {
    use arrow_array::cast::AsArray;
    use arrow_array::types::{Float32Type, UInt8Type};
    use dataset::reader::DatasetReader;
    use dataset::schema::{col, FREE_SPACE_LEN};
    use render::tasks::{wander, SceneAssets, TaskConfig};
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let objectnav = |seed: u64, free: bool| {
        format!(
            "seed = {seed}\nepisodes = 4\nepisodes_per_shard = 2\nmax_steps = 40\n\
             task = \"objectnav\"\nscenes = [\"{ROOT}/assets/scenes/val\"]\n\
             free_space = {free}\n[camera]\nwidth = 40\nheight = 40\npitch = 30.0\n\
             [behaviour]\nteacher = \"scout\"\nepsilon = 0.3\n"
        )
    };
    let train = common::dataset(d, "train", &objectnav(1, true));
    let val = common::dataset(d, "val", &objectnav(2, true));
    let report = common::ok_json(&["dataset", "validate", &s(&train), "--json"]);
    assert_eq!(report["errors"], serde_json::json!([]), "{report}");

    let reader = DatasetReader::open(&train).unwrap();
    let cols = [
        col::SCENE,
        col::ACTION,
        col::X,
        col::Z,
        col::YAW,
        col::COLLISION,
        col::FREE_SPACE,
    ];
    let mut houses: std::collections::HashMap<String, SceneAssets> = Default::default();
    let (mut rows, mut blocked) = (0, 0);
    for b in reader.batches(&cols).unwrap() {
        let b = b.unwrap();
        let scene = b.column(0).as_string::<i32>();
        let action = b.column(1).as_primitive::<UInt8Type>();
        let f32s = |i: usize| b.column(i).as_primitive::<Float32Type>().clone();
        let (x, z, yaw) = (f32s(2), f32s(3), f32s(4));
        let collision = b.column(5).as_boolean();
        let free = b.column(6).as_fixed_size_list();
        for r in 0..b.num_rows() {
            let house = houses.entry(scene.value(r).to_string()).or_insert_with(|| {
                SceneAssets::load(Path::new(scene.value(r)), &TaskConfig::default()).unwrap()
            });
            let pose = render::Pose::new(x.value(r), z.value(r), yaw.value(r));
            let got: Vec<f32> = free
                .value(r)
                .as_primitive::<Float32Type>()
                .values()
                .to_vec();
            assert_eq!(got.len(), FREE_SPACE_LEN);
            assert_eq!(
                got,
                wander::free_space(&house.grid, pose).to_vec(),
                "row {rows}"
            );
            let ahead = got[wander::FREE_SPACE_AHEAD];
            blocked += (ahead < wander::CLEAR_AHEAD) as usize;
            if collision.value(r) && (action.value(r) as usize) < render::sim::MOVE_DISTANCES.len()
            {
                assert!(
                    ahead < wander::CLEAR_AHEAD,
                    "a move ahead bumped at {got:?}"
                );
            }
            rows += 1;
        }
    }
    assert!(
        rows > 40 && blocked > 0 && blocked < rows,
        "{blocked} of {rows} blocked"
    );

    let pretrain_free = |data: &Path, out: &Path, targets: &str| {
        aap(&[
            "pretrain-encoder",
            "--data",
            &s(data),
            "--val",
            &s(&val),
            "--out",
            &s(out),
            "--targets",
            targets,
            "--steps",
            "2",
            "--eval-every",
            "2",
            "--batch",
            "2",
            "--window",
            "2",
            "--val-batches",
            "2",
            "--features",
            "16",
        ])
    };
    let run = pretrain_free(&train, &d.join("enc"), "free_space,depth");
    assert!(!run.status.success(), "depth was asked for but not stored");
    let plain = common::dataset(
        d,
        "plain",
        &objectnav(3, false).replace("free_space = false\n", "depth = true\n"),
    );
    let refused = pretrain_free(&plain, &d.join("enc_plain"), "free_space,depth");
    let err = String::from_utf8_lossy(&refused.stderr);
    assert!(
        !refused.status.success() && err.contains("plain") && err.contains("free_space = true"),
        "{err}"
    );
    let out = d.join("enc_free");
    common::assert_ok(&pretrain_free(&train, &out, "free_space"));
    let card = common::json(&out.join("encoder.json"));
    let score = &card["val_scores"][0];
    assert_eq!(score["target"], "free_space", "{card}");
    assert!(score["baseline_loss"].as_f64().unwrap() > 0.0, "{card}");
    let auc = score["auc_blocked"]
        .as_f64()
        .expect("free space is scored by AUC");
    assert!((0.0..=1.0).contains(&auc), "{card}");
    assert_eq!(card["detector_cells"], 0, "{card}");
    let md = std::fs::read_to_string(out.join("MODEL_CARD.md")).unwrap();
    assert!(md.contains("| 2 | free_space |"), "{md}");
}

/// `semantic = true` validate, read back as classes that agree with the
/// simulator's success rule (an episode won by `End` shows its target in
/// the frame it ended on), and train the encoder's `semantic` target; a
/// probe of that encoder trains the head alone and writes no encoder; a
/// dataset without them is refused, naming the folder.
#[test]
fn semantic_frames_agree_with_success_and_pretrain_the_semantic_target() {
    use dataset::reader::{DatasetReader, WindowConfig};
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let objectnav = |seed: u64, semantic: bool| {
        format!(
            "seed = {seed}\nepisodes = 4\nepisodes_per_shard = 2\nmax_steps = 60\n\
             task = \"objectnav\"\nscenes = [\"{ROOT}/assets/scenes/val\"]\n\
             semantic = {semantic}\n[camera]\nwidth = 40\nheight = 40\npitch = 30.0\n\
             [behaviour]\nepsilon = 0.0\nprobe_prob = 0.0\nprobe_all_at_start = false\n"
        )
    };
    let train = common::dataset(d, "train", &objectnav(1, true));
    let val = common::dataset(d, "val", &objectnav(2, true));
    let report = common::ok_json(&["dataset", "validate", &s(&train), "--json"]);
    assert_eq!(report["errors"], serde_json::json!([]), "{report}");
    let shards = report["shards"].as_array().unwrap();
    assert!(
        shards.len() == 2 && shards.iter().all(|sh| sh["ok"] == true),
        "{report}"
    );

    let reader = DatasetReader::open(&train).unwrap();
    let cfg = WindowConfig {
        len: 1,
        batch: 1,
        decode_semantic: true,
        ..Default::default()
    };
    let (mut ended_in_view, mut frames_with_targets) = (0, 0);
    for w in reader.windows(&cfg).unwrap() {
        let w = w.unwrap();
        let classes = w.semantic.unwrap();
        assert!(classes.iter().all(|&c| c <= 12), "classes above 12");
        let wanted = w.target[0].unwrap() + 1;
        frames_with_targets += classes.contains(&wanted) as usize;
        if w.done[0] && w.actions[0] as usize == render::sim::END && w.reward[0] > 1.0 {
            assert!(
                classes.contains(&wanted),
                "a won episode ended without its target in view"
            );
            ended_in_view += 1;
        }
    }
    assert!(ended_in_view >= 2, "only {ended_in_view} episodes won");
    assert!(frames_with_targets > ended_in_view);

    let out = d.join("enc");
    let pretrain_on = |data: &Path, out: &Path, targets: &str, extra: &[&str]| {
        let mut args = vec![
            "pretrain-encoder".to_string(),
            "--data".into(),
            s(data),
            "--val".into(),
            s(if data == train { &val } else { data }),
            "--out".into(),
            s(out),
        ];
        for a in [
            "--steps",
            "2",
            "--eval-every",
            "2",
            "--batch",
            "2",
            "--window",
            "2",
            "--val-batches",
            "2",
            "--features",
            "16",
            "--targets",
            targets,
        ]
        .iter()
        .chain(extra)
        {
            args.push(a.to_string());
        }
        aap(&args.iter().map(String::as_str).collect::<Vec<_>>())
    };
    let pretrain_to =
        |out: &Path, targets: &str, extra: &[&str]| pretrain_on(&train, out, targets, extra);
    let pretrain = |targets: &str| pretrain_to(&out, targets, &[]);
    let run = pretrain("depth,semantic");
    assert!(!run.status.success(), "depth was asked for but not stored");
    assert!(String::from_utf8_lossy(&run.stderr).contains("depth"));
    common::assert_ok(&pretrain("semantic"));
    let card = common::json(&out.join("encoder.json"));
    let scores = card["val_scores"].as_array().unwrap();
    assert_eq!(scores.len(), 1);
    assert_eq!(scores[0]["target"], "semantic");
    assert!(scores[0]["baseline_loss"].as_f64().unwrap() > 0.0, "{card}");
    assert!(scores[0]["loss"].as_f64().unwrap().is_finite(), "{card}");
    let auc = scores[0]["auc"]
        .as_f64()
        .expect("semantic is scored by AUC");
    assert!((0.0..=1.0).contains(&auc), "{card}");

    // The semantic head ships with the CNN as the ObjectNav detector, and
    // PPO on ObjectNav with that encoder keeps it frozen with the CNN.
    assert_eq!(card["detector_cells"], 4, "{card}");
    let enc = tensors(&out.join("encoder.safetensors"));
    assert_eq!(enc["detector.weight"].len(), 12 * 4 * 16);
    // A tiny ObjectNav PPO run on an encoder folder, into `d/name`.
    let objectnav_config = |enc: &Path, name: &str| {
        let cfg = d.join(format!("{name}.toml"));
        std::fs::write(
            &cfg,
            common::tiny_visual_train_config(1, &format!("[encoder]\npath = \"{}\"\n", s(enc)))
                .replace("task = \"pointnav\"", "task = \"objectnav\"")
                // The encoder's frames: ObjectNav's camera, 30° down.
                .replace("height = 40\n", "height = 40\npitch = 30.0\n"),
        )
        .unwrap();
        cfg
    };
    let train_objectnav_on = |enc: &Path, name: &str, extra: &[&str]| {
        let cfg = objectnav_config(enc, name);
        let run = d.join(name);
        let (cfg, out) = (s(&cfg), s(&run));
        ok(&[&["train", "--config", &cfg, "--out", &out][..], extra].concat());
        run
    };
    let run = train_objectnav_on(&out, "run_objectnav", &[]);
    let model = tensors(&run.join("checkpoint/model.safetensors"));
    for name in ["detector.weight", "detector.bias", "conv0.weight"] {
        assert_eq!(
            model[&format!("visual.{name}")],
            enc[name],
            "visual.{name} changed"
        );
    }

    // The probe of that encoder, on a finer grid: the CNN stays the
    // encoder's bit for bit, the head trains, no encoder is written.
    let probe = d.join("probe");
    common::assert_ok(&pretrain_to(
        &probe,
        "semantic",
        &["--probe", &s(&out), "--semantic-grid", "4"],
    ));
    assert!(!probe.join("encoder.safetensors").exists());
    // (The encoder's detector is not loaded: the probe trains its own head.)
    let net = tensors(&probe.join("checkpoint/net.safetensors"));
    for (name, w) in enc.iter().filter(|(n, _)| !n.starts_with("detector.")) {
        assert_eq!(
            &net[&format!("visual.{name}")],
            w,
            "the probe changed {name}"
        );
    }
    assert!(!net.contains_key("visual.detector.weight"));
    assert_eq!(
        net["semantic_head.weight"].len(),
        16 * 12 * 16,
        "12 categories × 4² cells from 16 features"
    );
    let summary = common::json(&probe.join("summary.json"));
    assert_eq!(summary["last"]["val"][0]["target"], "semantic", "{summary}");

    // The near cell: one more detector cell per category ("a pixel of it
    // within 1.5 m depth"), from depth frames, which these shards lack
    // (refused, naming depth), then from shards that hold them.
    let near_args = ["--semantic-near", "1.5"];
    let no_depth = pretrain_to(&d.join("enc_near0"), "semantic", &near_args);
    let err = String::from_utf8_lossy(&no_depth.stderr);
    assert!(
        !no_depth.status.success() && err.contains("train") && err.contains("depth = true"),
        "{err}"
    );
    let with_depth =
        objectnav(4, true).replace("semantic = true\n", "semantic = true\ndepth = true\n");
    let train_d = common::dataset(d, "train_depth", &with_depth);
    let near = d.join("enc_near");
    // (Validated on its own shards.)
    common::assert_ok(&pretrain_on(&train_d, &near, "semantic", &near_args));
    let card = common::json(&near.join("encoder.json"));
    assert_eq!(card["detector_cells"], 5, "{card}");
    assert_eq!(card["semantic_near"], 1.5, "{card}");
    assert_eq!(
        tensors(&near.join("encoder.safetensors"))["detector.weight"].len(),
        12 * 5 * 16
    );
    let md = std::fs::read_to_string(near.join("MODEL_CARD.md")).unwrap();
    assert!(md.contains("within 1.5 m depth"), "{md}");

    // A refit of that detector on other frames: a whole encoder whose CNN
    // is the old one bit for bit, whose detector starts from the old one
    // (step 0 scores it) and moves, with the old card inside the new.
    let refit = d.join("enc_refit");
    let refit_args = [
        "--refit",
        &s(&near),
        "--semantic-near",
        "1.5",
        "--lr",
        "0.01",
    ];
    common::assert_ok(&pretrain_on(&train_d, &refit, "semantic", &refit_args));
    let (old_w, new_w) = (
        tensors(&near.join("encoder.safetensors")),
        tensors(&refit.join("encoder.safetensors")),
    );
    assert_eq!(
        old_w.keys().collect::<std::collections::BTreeSet<_>>(),
        new_w.keys().collect()
    );
    for (name, w) in &old_w {
        if name.starts_with("detector.") {
            assert_ne!(&new_w[name], w, "the refit left {name} as it was");
        } else {
            assert_eq!(&new_w[name], w, "the refit changed the CNN's {name}");
        }
    }
    let card = common::json(&refit.join("encoder.json"));
    assert_eq!(card["detector_cells"], 5, "{card}");
    assert_eq!(card["refit_of"]["semantic_near"], 1.5, "{card}");
    assert_eq!(card["refit_of"]["data"], s(&train_d), "{card}");
    let summary = common::json(&refit.join("summary.json"));
    let start = &summary["start_val"][0];
    // On its own training shards, the starting detector is the near
    // encoder's last validation, to the digit.
    let near_summary = common::json(&near.join("summary.json"));
    assert_eq!(
        start["loss"], near_summary["last"]["val"][0]["loss"],
        "{summary}"
    );
    assert_ne!(
        start["loss"], summary["last"]["val"][0]["loss"],
        "{summary}"
    );
    let md = std::fs::read_to_string(refit.join("MODEL_CARD.md")).unwrap();
    assert!(
        md.contains("a refit") && md.contains("| 0 | semantic"),
        "{md}"
    );
    // Refused, by name: a detector of another shape, an encoder without one.
    let refit_refused = |encoder: &str, out: &str, extra: &[&str]| {
        let (data, out) = (s(&train_d), s(&d.join(out)));
        let mut a = vec!["pretrain-encoder", "--data", &data, "--val", &data];
        a.extend(["--out", &out, "--targets", "semantic"]);
        a.extend(extra);
        a.extend(["--refit", encoder]);
        common::fails(&a)
    };
    let err = refit_refused(&s(&near), "refit_bad", &[]);
    assert!(err.contains("--semantic-near 1.5"), "{err}");
    let err = refit_refused(&format!("{ROOT}/assets/encoders/frame64"), "refit_bad", &[]);
    assert!(
        err.contains("--refit") && err.contains("no detector"),
        "{err}"
    );
    // A refit keeps its CNN, so frames of another view are refused too.
    let tilted = d.join("near_tilted");
    std::fs::create_dir_all(&tilted).unwrap();
    for f in std::fs::read_dir(&near).unwrap() {
        let f = f.unwrap().path();
        if f.is_file() {
            std::fs::copy(&f, tilted.join(f.file_name().unwrap())).unwrap();
        }
    }
    let mut tc = common::json(&tilted.join("encoder.json"));
    let pitch = tc["camera"]["pitch"].as_f64().unwrap();
    tc["camera"]["pitch"] = serde_json::json!(pitch + 15.0);
    std::fs::write(tilted.join("encoder.json"), tc.to_string()).unwrap();
    let grid = ["--semantic-grid", "2", "--semantic-near", "1.5"];
    let err = refit_refused(&s(&tilted), "refit_tilted", &grid);
    assert!(!d.join("refit_tilted").exists());
    assert!(
        err.contains("near_tilted") && err.contains("camera.pitch") && err.contains("--data"),
        "{err}"
    );
    // An ObjectNav policy on it reads all five cells of its target.
    let run_near = train_objectnav_on(&near, "run_objectnav_near", &[]);
    let meta = common::json(&run_near.join("checkpoint/model.json"));
    assert_eq!(
        meta["config"]["frame_encoder"]["pretrained"]["detector_cells"], 5,
        "{meta}"
    );
    assert_eq!(meta["config"]["end_gate"], false, "{meta}");
    // `aap eval --oracle-detector`: the same policy reading the frames'
    // ground truth instead of its detector acts otherwise, and says so in
    // its results; a checkpoint whose detector has no near cell is refused.
    let on_splits = d.join("on_splits");
    ok(&[
        "dataset",
        "splits",
        "--scenes",
        &format!("{ROOT}/assets/scenes"),
        "--task",
        "objectnav",
        "--out",
        &s(&on_splits),
        "--train-episodes",
        "1",
        "--val-episodes",
        "3",
        "--test-episodes",
        "1",
    ]);
    let eval_near = |ckpt: &Path, name: &str, extra: &[&str]| {
        let (c, sp, o) = (s(ckpt), s(&on_splits), s(&d.join(name)));
        let base = [
            "eval",
            "--checkpoint",
            &c,
            "--splits",
            &sp,
            "--split",
            "val_seen",
            "--out",
            &o,
        ];
        common::aap(&[&base[..], extra].concat())
    };
    let ckpt_near = run_near.join("checkpoint");
    common::assert_ok(&eval_near(&ckpt_near, "eval_plain", &[]));
    common::assert_ok(&eval_near(
        &ckpt_near,
        "eval_oracle",
        &["--oracle-detector", "1.5"],
    ));
    let (plain, oracle) = (
        common::json(&d.join("eval_plain/results.json")),
        common::json(&d.join("eval_oracle/results.json")),
    );
    assert_eq!(oracle["oracle_detector"], 1.5, "{oracle}");
    assert!(plain.get("oracle_detector").is_none(), "{plain}");
    assert!(oracle["std_note"]
        .as_str()
        .unwrap()
        .contains("ORACLE DETECTOR"));
    assert_ne!(
        plain["splits"][0]["trajectories"], oracle["splits"][0]["trajectories"],
        "the ground truth did not change what the policy did"
    );
    // `--oracle-stop`: End exactly at the first step it would win, never
    // elsewhere, so every episode either wins there or runs out of steps.
    common::assert_ok(&eval_near(&ckpt_near, "eval_stop", &["--oracle-stop"]));
    let stop = common::json(&d.join("eval_stop/results.json"));
    assert_eq!(stop["oracle_stop"], true, "{stop}");
    let max_steps = stop["task"]["max_steps"].as_u64().unwrap();
    for e in stop["splits"][0]["episodes"][0].as_array().unwrap() {
        let len = e["episode_length"].as_u64().unwrap();
        assert_eq!(e["success"], e["oracle_success"], "{e}");
        match e["first_reached"].as_u64() {
            Some(step) => assert_eq!(len, step + 1, "{e}"),
            None => assert_eq!(len, max_steps, "{e}"),
        }
    }
    let refused = eval_near(
        &run.join("checkpoint"),
        "eval_no_near",
        &["--oracle-detector", "1.5"],
    );
    let err = String::from_utf8_lossy(&refused.stderr);
    assert!(
        !refused.status.success() && err.contains("--oracle-detector") && err.contains("near cell"),
        "{err}"
    );

    // That policy as the student of an ObjectNav dataset with depth and
    // semantic frames (the frames a refit trains on): its states, its
    // weights named in the manifest; a PointNav dataset refuses it by name.
    let student = run_near.join("checkpoint");
    let stu = common::dataset_with(
        d,
        "student_frames",
        &with_depth,
        &["--student", &s(&student), "--beta", "0"],
    );
    let m = common::json(&stu.join("manifest.json"));
    assert_eq!(m["config"]["behaviour"]["student"], s(&student), "{m}");
    let report = common::ok_json(&["dataset", "validate", &s(&stu), "--json"]);
    assert_eq!(report["errors"], serde_json::json!([]), "{report}");
    let pointnav = with_depth.replace("task = \"objectnav\"", "task = \"pointnav\"");
    std::fs::write(d.join("pointnav_student.toml"), &pointnav).unwrap();
    let err = common::fails(&[
        "dataset",
        "generate",
        "--config",
        &s(&d.join("pointnav_student.toml")),
        "--out",
        &s(&d.join("pointnav_student")),
        "--student",
        &s(&student),
    ]);
    assert!(
        err.contains("ObjectNav policy") && err.contains("PointNav"),
        "{err}"
    );
    // The End gate reads that near cell: trained and recorded with it, and
    // refused, by name, on the encoder without one.
    let gate = ["--set", "model_config.end_gate=true"];
    let run_gate = train_objectnav_on(&near, "run_objectnav_gate", &gate);
    let meta = common::json(&run_gate.join("checkpoint/model.json"));
    assert_eq!(meta["config"]["end_gate"], true, "{meta}");
    assert_eq!(
        meta["config"]["frame_encoder"]["pretrained"]["near_cell"], true,
        "{meta}"
    );
    let cfg = s(&objectnav_config(&out, "gate_no_near"));
    let out_no = s(&d.join("gate_no_near"));
    let refused =
        common::fails(&[&["train", "--config", &cfg, "--out", &out_no][..], &gate].concat());
    assert!(
        refused.contains("model.end_gate") && refused.contains("--semantic-near"),
        "{refused}"
    );
    assert!(
        !d.join("gate_no_near").exists(),
        "a refused run wrote its folder"
    );

    // Shards without semantic frames: refused, naming the folder.
    let plain = common::dataset(d, "plain", &objectnav(3, false));
    let refused = common::fails(&[
        "pretrain-encoder",
        "--data",
        &s(&plain),
        "--val",
        &s(&val),
        "--out",
        &s(&d.join("enc_plain")),
        "--steps",
        "2",
        "--targets",
        "semantic",
    ]);
    assert!(
        refused.contains("plain") && refused.contains("semantic = true"),
        "{refused}"
    );
}
