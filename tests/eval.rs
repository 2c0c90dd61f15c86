//! End-to-end: `aap eval` and `aap report` as a user runs them, on small
//! splits, 64×64 frames and untrained checkpoints (the evaluator must not
//! care whether weights are trained).

mod common;

use common::{aap, fails, ok_json as ok, s};
use std::path::{Path, PathBuf};
use train::envcfg::EnvConfig;
use train::models::ModelConfig;

/// Split files with 12 episodes per test split.
fn splits(dir: &Path) -> PathBuf {
    let out = dir.join("splits");
    let o = aap(&[
        "dataset",
        "splits",
        "--out",
        &s(&out),
        "--train-episodes",
        "1",
        "--val-episodes",
        "1",
        "--test-episodes",
        "12",
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    out
}

fn checkpoint(dir: &Path, model: &str, cfg: &ModelConfig, seed: u64) -> String {
    eval::bench::write_untrained(dir, model, cfg, seed).unwrap();
    s(dir)
}

fn sr(summary: &serde_json::Value, split: &str) -> f64 {
    summary["splits"][split]["sr"]["mean"].as_f64().unwrap()
}

#[test]
fn eval_is_reproducible_oracle_succeeds_random_fails_and_report_has_every_section() {
    let dir = tempfile::tempdir().unwrap();
    let sp = s(&splits(dir.path()));
    let tiny = ModelConfig::tiny(64, 64);
    let aap1 = checkpoint(&dir.path().join("aap_s1"), "aap", &tiny, 1);
    let aap2 = checkpoint(&dir.path().join("aap_s2"), "aap", &tiny, 2);
    let emb = checkpoint(&dir.path().join("embclip"), "embclip", &tiny, 1);
    let split_args = [
        "--split",
        "test_dm_+0.1",
        "--split",
        "test_dr_+90",
        "--split",
        "test_disabled_right",
    ];
    let run = |out: &str, ckpts: &[&str], envs: &str| -> serde_json::Value {
        let mut a = vec!["eval"];
        for c in ckpts {
            a.extend(["--checkpoint", c]);
        }
        a.extend(["--splits", &sp, "--episodes", "4", "--envs", envs]);
        a.extend(split_args);
        a.extend(["--probe-step", "3", "--out", out]);
        ok(&a)
    };
    let d = |p: &str| s(&dir.path().join(p));
    // Two seeds of one model: mean ± std across them.
    let first = run(&d("eval_aap"), &[&aap1, &aap2], "3");
    run(&d("eval_aap_again"), &[&aap1, &aap2], "3");
    let a = std::fs::read(dir.path().join("eval_aap/results.json")).unwrap();
    let b = std::fs::read(dir.path().join("eval_aap_again/results.json")).unwrap();
    assert!(a == b, "two evaluations of the same checkpoints differ");
    // Batching does not change the result either (per-episode RNG).
    run(&d("eval_aap_envs1"), &[&aap1, &aap2], "1");
    let c: serde_json::Value = serde_json::from_slice(
        &std::fs::read(dir.path().join("eval_aap_envs1/results.json")).unwrap(),
    )
    .unwrap();
    let a: serde_json::Value = serde_json::from_slice(&a).unwrap();
    assert_eq!(a["splits"], c["splits"], "results depend on --envs");
    let results = &a;
    assert_eq!(results["model"], "aap");
    assert_eq!(
        results["splits"][0]["per_checkpoint"]
            .as_array()
            .unwrap()
            .len(),
        2
    );
    assert_eq!(results["splits"][0]["aggregate"]["sr"]["n"], 2);
    assert!(
        results["probe"]["groups"].as_array().unwrap().len() == 2,
        "AAP has a probe"
    );
    // At step 3 an episode has used at most 3 distinct actions, and some.
    let mut taken = std::collections::BTreeMap::new();
    for g in results["probe"]["groups"].as_array().unwrap() {
        for p in g["points"].as_array().unwrap() {
            let key = (p["split"].to_string(), p["episode"].as_u64().unwrap());
            *taken.entry(key).or_insert(0) += p["taken"].as_bool().unwrap() as usize;
            // Navigation records what each taken action realized.
            assert_eq!(p["taken"].as_bool(), Some(!p["realized"].is_null()), "{p}");
        }
    }
    assert!(
        !taken.is_empty() && taken.values().all(|&n| n <= 3),
        "{taken:?}"
    );
    assert!(taken.values().any(|&n| n > 0), "{taken:?}");
    assert!(first["splits"]["test_disabled_right"]["adr"].is_object());
    assert!(first["splits"]["test_dm_+0.1"].get("adr").is_none());
    for f in [
        "results.json",
        "results.csv",
        "results.md",
        "provenance.json",
    ] {
        assert!(dir.path().join("eval_aap").join(f).is_file(), "{f}");
    }
    // A navigation evaluation names the adapter it rendered with.
    let prov = common::json(&dir.path().join("eval_aap/provenance.json"));
    assert!(
        prov["adapter"].as_str().is_some_and(|a| !a.is_empty()),
        "{prov}"
    );
    assert!(prov["command"]
        .as_array()
        .unwrap()
        .iter()
        .any(|a| a == "eval"));
    // The binary names the commit it was built from (this checkout's HEAD,
    // which built the binary these tests run).
    if let Some(head) = dataset::provenance::git_revision() {
        assert_eq!(prov["build_revision"], head.as_str(), "{prov}");
    }
    let md = std::fs::read_to_string(dir.path().join("eval_aap/results.md")).unwrap();
    assert!(
        md.contains("| test_disabled_right | 4 |")
            && md.contains("clamp")
            && md.contains("## Embedding probe (step 3)"),
        "{md}"
    );
    // The test houses each hold some of a split's episodes: one row each, every split a column.
    let ep = &results["splits"][0]["episodes"][0][0];
    assert!(ep["scene"].as_str().unwrap().ends_with(".glb"), "{ep}");
    let failed = md
        .split("## How episodes failed")
        .nth(1)
        .expect("a failures table");
    assert!(failed.contains("| test_disabled_right | 8 |"), "{md}");
    let scenes = md.split("## Per scene").nth(1).expect("a per-scene table");
    assert!(
        scenes.contains("| scene | test_dm_+0.1 | test_dr_+90 | test_disabled_right |")
            && scenes.contains("| house_3_000.glb |"),
        "{md}"
    );

    ok(&[
        "eval",
        "--checkpoint",
        &emb,
        "--splits",
        &sp,
        "--episodes",
        "4",
        "--envs",
        "4",
        split_args[0],
        split_args[1],
        split_args[2],
        split_args[3],
        split_args[4],
        split_args[5],
        // A second d_m and d_r: lines need two points.
        "--split",
        "test_dm_-0.1",
        "--split",
        "test_dr_-45",
        "--out",
        &d("eval_embclip"),
    ]);
    // The oracle solves the split; a random agent does not.
    let oracle = ok(&[
        "eval",
        "--agent",
        "oracle",
        "--splits",
        &sp,
        "--split",
        "test_dm_+0.1",
        "--split",
        "test_disabled_right",
        "--out",
        &d("eval_oracle"),
    ]);
    assert!(sr(&oracle, "test_dm_+0.1") >= 11.0 / 12.0, "{oracle}");
    assert!(
        sr(&oracle, "test_disabled_right") >= 11.0 / 12.0,
        "{oracle}"
    );
    let random = ok(&[
        "eval",
        "--agent",
        "random",
        "--splits",
        &sp,
        "--split",
        "test_dm_+0.1",
        "--out",
        &d("eval_random"),
    ]);
    assert!(sr(&random, "test_dm_+0.1") <= 1.0 / 12.0, "{random}");
    // The oracle stops where it arrives (OSR = SR); reaching the goal is
    // never rarer than stopping there. Every navigation record says whether
    // it reached the goal.
    let osr = |v: &serde_json::Value, split: &str| v["splits"][split]["osr"]["mean"].as_f64();
    assert_eq!(
        osr(&oracle, "test_dm_+0.1"),
        Some(sr(&oracle, "test_dm_+0.1"))
    );
    assert!(osr(&random, "test_dm_+0.1").unwrap() >= sr(&random, "test_dm_+0.1"));
    for split in results["splits"].as_array().unwrap() {
        // One list of records per checkpoint.
        for checkpoint in split["episodes"].as_array().unwrap() {
            for e in checkpoint.as_array().unwrap() {
                let reached = e["oracle_success"].as_bool().unwrap();
                let success = e["success"].as_bool().unwrap();
                assert!(reached || !success, "{e}");
                // Time at the goal: counted from the first arrival, never
                // including the final `End`; only steps there can leave it.
                let first = e["first_reached"].as_u64();
                assert_eq!(first.is_some(), reached, "{e}");
                let at_goal = e["steps_at_goal"].as_u64().unwrap();
                let length = e["episode_length"].as_u64().unwrap();
                assert!(e["left_goal"].as_u64().unwrap() <= at_goal, "{e}");
                let after = first.map_or(0, |f| length - f - success as u64);
                assert!(at_goal <= after, "{e}");
            }
        }
    }
    assert!(md.contains("| OSR % |"), "{md}");
    assert!(md.contains("| steps at goal | left goal % |"), "{md}");

    let rep = ok(&[
        "report",
        &d("eval_aap"),
        &d("eval_embclip"),
        &d("eval_oracle"),
        "--out",
        &d("report"),
    ]);
    // A split name read from a results file never becomes a path out of the report.
    let evil = dir.path().join("eval_evil");
    std::fs::create_dir_all(&evil).unwrap();
    let text = std::fs::read_to_string(dir.path().join("eval_oracle/results.json")).unwrap();
    let text = text.replace("\"test_dm_+0.1\"", "\"../../evil\"");
    std::fs::write(evil.join("results.json"), text).unwrap();
    let e = fails(&["report", &s(&evil), "--out", &d("report_evil")]);
    assert!(
        e.contains("splits[0].name") && e.contains("plain file name"),
        "{e}"
    );
    assert!(!dir.path().join("evil_0_0.png").exists());
    let html = std::fs::read_to_string(dir.path().join("report/report.html")).unwrap();
    for id in ["dm", "dr", "disabled", "splits", "examples", "probe"] {
        assert!(
            html.contains(&format!("<section id=\"{id}\">")),
            "no section {id}"
        );
    }
    assert!(html.contains("<svg"), "no inline SVG plot");
    // The first screen: one row per split of any model, the best learned
    // model bolded on each, never the oracle's reference 100%.
    let at = |id: &str| html.find(&format!("<section id=\"{id}\">")).unwrap();
    assert!(at("summary") < at("dm"), "the summary comes first");
    let summary = &html[at("summary")..at("dm")];
    let emb = common::json(&dir.path().join("eval_embclip/results.json"));
    let names: Vec<&str> = emb["splits"]
        .as_array()
        .unwrap()
        .iter()
        .map(|s| s["name"].as_str().unwrap())
        .collect();
    assert!(names.len() >= 3);
    for n in &names {
        assert!(
            summary.contains(&format!("<tr><td>{n}</td>")),
            "{n}: {summary}"
        );
    }
    assert!(
        summary.matches("<td><b>").count() >= names.len(),
        "{summary}"
    );
    assert!(
        !summary.contains("<b>100.0"),
        "the oracle is bolded: {summary}"
    );
    assert!(dir.path().join("report/plots/summary_sr.png").is_file());
    let images = html.matches("src=\"data:image/png;base64,").count();
    // A map and a frame strip per model, for two example episodes.
    assert!(images >= 6, "{images} inline PNGs");
    for link in ["src=\"http", "href=\"http", "url(http", "@import"] {
        assert!(
            !html.contains(link),
            "the page must not need the network: {link}"
        );
    }
    assert!(html.contains("embclip") && html.contains("oracle"));
    assert!(rep["frames_note"].is_null(), "{rep}");
    // Each example episode of each model as a GIF, linked from the page:
    // the view beside the map of the path so far, frame by frame.
    let gifs: Vec<String> = html
        .match_indices("<a href=\"maps/")
        .map(|(i, _)| {
            let rest = &html[i + "<a href=\"".len()..];
            rest[..rest.find('"').unwrap()].to_string()
        })
        .collect();
    assert!(
        gifs.len() >= 3 && gifs.iter().all(|g| g.ends_with(".gif")),
        "{gifs:?}"
    );
    for g in &gifs {
        use image::AnimationDecoder;
        let f = std::fs::File::open(dir.path().join("report").join(g)).unwrap();
        let frames = image::codecs::gif::GifDecoder::new(std::io::BufReader::new(f))
            .unwrap()
            .into_frames()
            .collect_frames()
            .unwrap();
        assert!(frames.len() > 1, "{g}: {} frames", frames.len());
        let (w, h) = frames[0].buffer().dimensions();
        assert!(w > h && h >= 64, "{g}: {w}x{h}: a view beside a map");
    }
    for p in [
        "sr_vs_dm.png",
        "sr_vs_dm.svg",
        "soft_spl_vs_dr.png",
        "probe_aap_rotate.svg",
    ] {
        assert!(dir.path().join("report/plots").join(p).is_file(), "{p}");
    }
}

#[test]
fn particle_eval_uses_fixed_specs_per_drift() {
    let dir = tempfile::tempdir().unwrap();
    let ck = dir.path().join("particle");
    checkpoint(&ck, "aap", &ModelConfig::particle(6), 3);
    EnvConfig::Particle {
        task: render::envs::particle::ParticleTask::PointNav,
        config: Default::default(),
    }
    .save(&ck)
    .unwrap();
    let out = s(&dir.path().join("eval"));
    let summary = ok(&[
        "eval",
        "--checkpoint",
        &s(&ck),
        "--particle-drifts",
        "120,-135,180",
        "--episodes",
        "6",
        "--envs",
        "4",
        "--probe-step",
        "2",
        "--out",
        &out,
    ]);
    for name in ["particle_dr_+120", "particle_dr_-135", "particle_dr_+180"] {
        assert_eq!(summary["splits"][name]["episodes"], 6, "{summary}");
        assert!(summary["splits"][name].get("spl").is_none());
    }
    let oracle = ok(&[
        "eval",
        "--agent",
        "oracle",
        "--particle-drifts",
        "180",
        "--episodes",
        "8",
        "--out",
        &s(&dir.path().join("oracle")),
    ]);
    assert!(sr(&oracle, "particle_dr_+180") >= 7.0 / 8.0, "{oracle}");
    // Without --particle-drifts a particle checkpoint gets the paper's drifts.
    let all = ok(&[
        "eval",
        "--checkpoint",
        &s(&ck),
        "--episodes",
        "2",
        "--out",
        &s(&dir.path().join("all")),
    ]);
    assert_eq!(all["splits"].as_object().unwrap().len(), 7);
    let html_dir = dir.path().join("report");
    ok(&["report", &out, "--out", &s(&html_dir)]);
    let html = std::fs::read_to_string(html_dir.join("report.html")).unwrap();
    assert!(html.contains("<section id=\"particle\">") && html.contains("<section id=\"probe\">"));
}

#[test]
fn eval_errors_name_the_file_or_field() {
    let dir = tempfile::tempdir().unwrap();
    let sp = splits(dir.path());
    let out = s(&dir.path().join("out"));
    let e = fails(&[
        "eval",
        "--agent",
        "oracle",
        "--splits",
        &s(&sp),
        "--split",
        "test_dm_+7",
        "--out",
        &out,
    ]);
    assert!(
        e.contains("test_dm_+7.jsonl") && e.contains("test_dm_+0.1"),
        "{e}"
    );
    let empty = dir.path().join("not_a_checkpoint");
    std::fs::create_dir_all(&empty).unwrap();
    let e = fails(&[
        "eval",
        "--checkpoint",
        &s(&empty),
        "--splits",
        &s(&sp),
        "--out",
        &out,
    ]);
    assert!(e.contains("model.json"), "{e}");
    let e = fails(&[
        "eval",
        "--agent",
        "oracle",
        "--splits",
        &s(&dir.path().join("nope")),
        "--out",
        &out,
    ]);
    assert!(e.contains("nope"), "{e}");
    let bad = dir.path().join("bad.jsonl");
    std::fs::write(&bad, "{\"id\": 1}\n").unwrap();
    let e = fails(&[
        "eval",
        "--agent",
        "oracle",
        "--splits",
        &s(dir.path()),
        "--split",
        "bad",
        "--out",
        &out,
    ]);
    assert!(e.contains("bad.jsonl") && e.contains("line 1"), "{e}");
    let e = fails(&["report", &s(&dir.path().join("missing")), "--out", &out]);
    assert!(e.contains("results.json"), "{e}");
}

/// A tiny untrained checkpoint and the splits of `dir`, for the sampling
/// tests: (checkpoint, splits).
fn sampling_fixture(dir: &Path) -> (String, String) {
    let sp = s(&splits(dir));
    let ckpt = checkpoint(&dir.join("aap"), "aap", &ModelConfig::tiny(64, 64), 1);
    (ckpt, sp)
}

/// `aap eval` of 3 episodes of `test_dr_+90` into `dir/name`, with `extra`.
fn eval_args(
    fix: &(String, String),
    dir: &Path,
    name: &str,
    seed: &str,
    extra: &[&str],
) -> Vec<String> {
    let (ckpt, sp) = fix;
    let mut a = vec!["eval", "--checkpoint", ckpt, "--splits", sp];
    a.extend(["--split", "test_dr_+90", "--episodes", "3", "--seed", seed]);
    let out = s(&dir.join(name));
    a.extend(["--out", &out]);
    a.extend(extra);
    a.iter().map(|x| x.to_string()).collect()
}

/// Runs `eval_args` and reads its results.json.
fn eval_results(
    fix: &(String, String),
    dir: &Path,
    name: &str,
    seed: &str,
    extra: &[&str],
) -> serde_json::Value {
    let a = eval_args(fix, dir, name, seed, extra);
    ok(&a.iter().map(String::as_str).collect::<Vec<_>>());
    serde_json::from_slice(&std::fs::read(dir.join(name).join("results.json")).unwrap()).unwrap()
}

/// `--greedy` takes the argmax: the sampling seed no longer matters, and
/// the report says how actions were chosen.
#[test]
fn greedy_eval_ignores_the_sampling_seed() {
    let dir = tempfile::tempdir().unwrap();
    let fix = sampling_fixture(dir.path());
    let run = |name: &str, seed: &str, greedy: bool| {
        let extra: &[&str] = if greedy { &["--greedy"] } else { &[] };
        eval_results(&fix, dir.path(), name, seed, extra)
    };
    let (g0, g1) = (run("g0", "0", true), run("g1", "1", true));
    assert_eq!(
        g0["splits"], g1["splits"],
        "greedy actions depend on --seed"
    );
    assert!(g0["std_note"].as_str().unwrap().contains("argmax"));
    let (s0, s1) = (run("s0", "0", false), run("s1", "1", false));
    assert_ne!(s0["splits"], s1["splits"], "sampled actions ignore --seed");
    assert!(s0["std_note"].as_str().unwrap().contains("sampled"));
}

/// `--temperature` divides the logits before sampling: near 0 it acts as
/// `--greedy` does, at 1 it is the default, elsewhere it changes the
/// actions; it is recorded, and 0 or a negative value is refused.
#[test]
fn temperature_scales_the_sampled_logits() {
    let dir = tempfile::tempdir().unwrap();
    let fix = sampling_fixture(dir.path());
    let run = |name: &str, extra: &[&str]| eval_results(&fix, dir.path(), name, "0", extra);
    let greedy = run("greedy", &["--greedy"]);
    let cold = run("cold", &["--temperature", "1e-6"]);
    assert_eq!(greedy["splits"], cold["splits"], "T → 0 is not the argmax");
    assert_eq!(cold["temperature"].as_f64().map(|t| t as f32), Some(1e-6));
    assert!(cold["std_note"].as_str().unwrap().contains("logits / "));
    let unit = run("unit", &["--temperature", "1"]);
    let default = run("default", &[]);
    assert_eq!(unit, default, "T = 1 is not the default");
    assert!(default.get("temperature").is_none());
    let hot = run("hot", &["--temperature", "5"]);
    assert_ne!(hot["splits"], default["splits"], "T = 5 sampled as T = 1");
    for bad in ["0", "-1"] {
        let a = eval_args(&fix, dir.path(), "bad", "0", &["--temperature", bad]);
        let e = fails(&a.iter().map(String::as_str).collect::<Vec<_>>());
        assert!(e.contains("--temperature"), "{e}");
    }
    assert!(!dir.path().join("bad").join("results.json").exists());
}

#[test]
fn export_ships_only_the_policy_with_a_card_read_from_its_own_results() {
    let dir = tempfile::tempdir().unwrap();
    let sp = s(&splits(dir.path()));
    let tiny = ModelConfig::tiny(64, 64);
    let run = dir.path().join("run/checkpoint");
    let ck = checkpoint(&run, "aap", &tiny, 5);
    let other = checkpoint(&dir.path().join("other"), "aap", &tiny, 6);
    // What a training run leaves beside the weights must not ship.
    std::fs::write(run.join("optimizer.safetensors"), b"not shipped").unwrap();
    EnvConfig::Nav {
        task: render::tasks::TaskConfig::default(),
        camera: render::camera::Camera {
            width: 64,
            height: 64,
            ..Default::default()
        },
    }
    .save(&run)
    .unwrap();
    let d = |p: &str| s(&dir.path().join(p));
    let eval = |out: &str, c: &str| {
        ok(&[
            "eval",
            "--checkpoint",
            c,
            "--splits",
            &sp,
            "--split",
            "test_dr_+90",
            "--split",
            "test_disabled_left",
            "--episodes",
            "3",
            "--out",
            out,
        ])
    };
    let before = eval(&d("eval_run"), &ck);
    eval(&d("eval_other"), &other);
    let shipped = d("shipped/aap");
    let recipe = dir.path().join("recipe.md");
    std::fs::write(&recipe, "Cloned, then PPO.\n").unwrap();
    let out = common::ok(&[
        "export",
        "--checkpoint",
        &ck,
        "--out",
        &shipped,
        "--eval",
        &d("eval_run"),
        // The same results twice: one row per split still.
        "--eval",
        &d("eval_run"),
        "--recipe",
        &s(&recipe),
    ]);
    let card: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    let mut files: Vec<String> = std::fs::read_dir(&shipped)
        .unwrap()
        .map(|e| e.unwrap().file_name().into_string().unwrap())
        .collect();
    files.sort();
    assert_eq!(
        files,
        [
            "MODEL_CARD.md",
            "card.json",
            "env.json",
            "model.json",
            "model.safetensors"
        ]
    );
    assert_eq!(common::json(&Path::new(&shipped).join("card.json")), card);
    // The card's rows are this checkpoint's measured numbers.
    let rows = card["rows"].as_array().unwrap();
    assert_eq!(rows.len(), 2);
    let sr = |v: &serde_json::Value, split: &str| sr(v, split);
    for r in rows {
        let split = r["split"].as_str().unwrap();
        assert_eq!(r["sr"].as_f64().unwrap(), sr(&before, split), "{split}");
        assert_eq!(r["episodes"], 3);
    }
    assert!(
        rows.iter().any(|r| r["drift"]
            .as_str()
            .unwrap()
            .ends_with("disabled; d_m +0.20 m, d_r +0°")),
        "{rows:?}"
    );
    let md = std::fs::read_to_string(Path::new(&shipped).join("MODEL_CARD.md")).unwrap();
    assert!(
        md.contains("Cloned, then PPO.") && md.contains("| test_dr_+90 |"),
        "{md}"
    );
    // The shipped folder evaluates exactly as the run's checkpoint did.
    let after = eval(&d("eval_shipped"), &shipped);
    assert_eq!(before["splits"], after["splits"]);
    // Results of other weights are refused, naming the folder; the earlier
    // export is left whole.
    let err = common::fails(&[
        "export",
        "--checkpoint",
        &ck,
        "--out",
        &shipped,
        "--eval",
        &d("eval_other"),
    ]);
    assert!(
        err.contains("eval_other") && err.contains("do not include"),
        "{err}"
    );
    assert!(Path::new(&shipped).join("card.json").is_file());
    // A checkpoint without env.json cannot say what it sees.
    let err = common::fails(&["export", "--checkpoint", &other, "--out", &d("x")]);
    assert!(err.contains("env.json"), "{err}");
}

/// `aap eval` as a job array over splits: two tasks at once on one
/// folder, `--collect` refusing while a split is missing and then writing
/// the bytes one process writes; a task's rerun replays nothing; a part
/// written with other settings is refused, not mixed in.
#[test]
fn eval_job_array_over_splits_collects_the_bytes_of_one_process() {
    let dir = tempfile::tempdir().unwrap();
    let mut cks = Vec::new();
    for seed in [3, 4] {
        let ck = dir.path().join(format!("particle_s{seed}"));
        checkpoint(&ck, "aap", &ModelConfig::particle(6), seed);
        EnvConfig::Particle {
            task: render::envs::particle::ParticleTask::PointNav,
            config: Default::default(),
        }
        .save(&ck)
        .unwrap();
        cks.push(s(&ck));
    }
    let args = |out: &Path, extra: &[&str]| -> Vec<String> {
        let mut a: Vec<String> = vec!["eval".into()];
        for c in &cks {
            a.extend(["--checkpoint".to_string(), c.clone()]);
        }
        a.extend(
            [
                "--particle-drifts",
                "0,120,-135,180",
                "--episodes",
                "4",
                "--probe-step",
                "2",
                "--out",
                &s(out),
            ]
            .map(String::from),
        );
        a.extend(extra.iter().map(|x| x.to_string()));
        a
    };
    let run = |v: Vec<String>| aap(&v.iter().map(String::as_str).collect::<Vec<_>>());
    let one = dir.path().join("one");
    assert!(run(args(&one, &[])).status.success());
    let arr = dir.path().join("array");
    // Task 1 of 2 alone: collect names what is missing.
    assert!(run(args(&arr, &["--job-index", "1", "--num-jobs", "2"]))
        .status
        .success());
    let o = run(args(&arr, &["--collect"]));
    assert!(!o.status.success());
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        err.contains("2 of 4 splits") && err.contains("0: particle_dr_0"),
        "{err}"
    );
    let o = run(args(&arr, &["--list-jobs"]));
    let text = String::from_utf8_lossy(&o.stdout).into_owned();
    assert!(
        text.contains("0\tpending\tparticle_dr_0") && text.contains("1\tdone\tparticle_dr_+120"),
        "{text}"
    );
    // Both tasks at once (task 1's parts are there: it replays nothing).
    let tasks: Vec<_> = (0..2)
        .map(|i| {
            let v = args(&arr, &["--job-index", &i.to_string(), "--num-jobs", "2"]);
            std::process::Command::new(env!("CARGO_BIN_EXE_aap"))
                .args(v)
                .env("RUST_LOG", "warn")
                .stderr(std::process::Stdio::piped())
                .spawn()
                .unwrap()
        })
        .collect();
    let outs: Vec<_> = tasks
        .into_iter()
        .map(|t| t.wait_with_output().unwrap())
        .collect();
    for o in &outs {
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    }
    assert!(String::from_utf8_lossy(&outs[1].stderr).contains("replayed 0 split(s)"));
    assert!(run(args(&arr, &["--collect"])).status.success());
    for f in ["results.json", "results.csv", "results.md"] {
        assert_eq!(
            std::fs::read(one.join(f)).unwrap(),
            std::fs::read(arr.join(f)).unwrap(),
            "{f}"
        );
    }
    // Other settings into the same folder: refused, naming the part.
    let mut other = args(&arr, &["--job-index", "0", "--num-jobs", "2"]);
    let at = other.iter().position(|a| a == "--episodes").unwrap();
    other[at + 1] = "3".into();
    let o = run(other);
    assert!(!o.status.success());
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        err.contains("jobs/particle_dr_0.json") && err.contains("other settings"),
        "{err}"
    );
}

/// ObjectNav splits: the scripted oracle's camera looks down as the task's
/// does (30°), and there it succeeds in every episode; a level camera
/// (`--pitch 0`) does not see objects on the floor within reach.
#[test]
fn objectnav_oracle_eval_looks_down_by_default_and_succeeds() {
    let dir = tempfile::tempdir().unwrap();
    let sp = dir.path().join("splits");
    #[rustfmt::skip]
    let o = aap(&["dataset", "splits", "--task", "objectnav", "--out", &s(&sp),
        "--train-episodes", "1", "--val-episodes", "1", "--test-episodes", "12"]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let splits = ["test_dr_+90", "test_disabled_left", "test_dm_+0.4"];
    let run = |out: &str, splits: &[&str], extra: &[&str]| {
        let out = s(&dir.path().join(out));
        let mut a = vec![
            "eval",
            "--agent",
            "oracle",
            "--splits",
            sp.to_str().unwrap(),
        ];
        for split in splits {
            a.extend(["--split", split]);
        }
        a.extend(extra);
        a.extend(["--out", &out]);
        ok(&a)
    };
    let down = run("down", &splits, &[]);
    for split in splits {
        assert_eq!(sr(&down, split), 1.0, "{split}: {}", down["splits"][split]);
    }
    // Failures run to the step limit, so a few episodes of one split.
    let level = run("level", &splits[..1], &["--pitch", "0", "--episodes", "6"]);
    assert!(
        sr(&level, splits[0]) < 1.0,
        "a level camera: {}",
        level["splits"][splits[0]]
    );
}
