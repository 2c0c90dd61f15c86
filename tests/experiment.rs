//! `aap experiment paper` at a tiny size (RMA's two stages and the
//! `aap-learned` variant included): every job is recorded with its
//! command, steps and wall time; a rerun skips finished jobs; the report
//! compares every model evaluated in the folder.

mod common;

use common::{fails, json, ok, s};
use std::process::Command;

/// The finished jobs of `experiment.json`, in order.
fn job_names(log: &serde_json::Value) -> Vec<String> {
    log["jobs"]
        .as_array()
        .unwrap()
        .iter()
        .map(|j| j["job"].as_str().unwrap().to_string())
        .collect()
}

#[test]
fn tiny_particle_experiment_records_jobs_and_reruns_nothing() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("exp");
    let args = [
        "experiment",
        "paper",
        "--families",
        "particle",
        "--models",
        "embclip,rma,aap-learned",
        "--seeds",
        "0,1",
        "--particle-steps",
        "1000",
        "--episodes",
        "3",
        "--out",
        out.to_str().unwrap(),
    ];
    let run = || {
        Command::new(env!("CARGO_BIN_EXE_aap"))
            .env("RUST_LOG", "warn")
            .args(args)
            .output()
            .unwrap()
    };
    let o = run();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let log = json(&out.join("experiment.json"));
    let jobs = job_names(&log);
    assert_eq!(
        jobs,
        [
            "particle/train/embclip/s0",
            "particle/train/embclip/s1",
            "particle/train/rma/s0",
            "particle/train/rma-stage2/s0",
            "particle/train/rma/s1",
            "particle/train/rma-stage2/s1",
            "particle/train/aap-learned/s0",
            "particle/train/aap-learned/s1",
            "particle/eval/embclip",
            "particle/eval/rma",
            "particle/eval/aap-learned",
            "particle/eval/oracle",
        ]
    );
    let first = &log["jobs"][0];
    assert!(first["command"].as_str().unwrap().contains("--seed 0"));
    assert!(first["env_steps"].as_u64().unwrap() >= 1000);
    // Two seeds evaluated together.
    let res = json(&out.join("particle/eval/embclip/results.json"));
    assert_eq!(res["checkpoints"].as_array().unwrap().len(), 2);
    let html = std::fs::read_to_string(out.join("particle/report/report.html")).unwrap();
    assert!(html.contains("<td>rma</td>") && html.contains("<td>oracle</td>"));
    // RMA's second stage started from the first and trained only its adapter.
    let stage2 = json(&out.join("particle/runs/rma_s0/checkpoint/model.json"));
    assert_eq!(stage2["config"]["rma_stage"], 2);
    // The variant trains the AAP with its action memory starting learned.
    let learned = json(&out.join("particle/runs/aap-learned_s0/checkpoint/model.json"));
    assert_eq!(learned["model"], "aap");
    assert_eq!(learned["config"]["initial_embeddings"], "learned");
    assert!(
        html.contains("<td>aap</td>"),
        "the variant is in the report"
    );
    let line = std::fs::read_to_string(out.join("particle/runs/rma_s0/metrics.jsonl")).unwrap();
    let first: serde_json::Value = serde_json::from_str(line.lines().next().unwrap()).unwrap();
    assert!(
        first["model_loss"].as_f64().unwrap() >= 0.0,
        "stage 2 logs its latent loss"
    );
    // Everything is done: a rerun adds no job.
    let again = run();
    assert!(again.status.success());
    let log2 = json(&out.join("experiment.json"));
    assert_eq!(log2["jobs"].as_array().unwrap().len(), jobs.len());
    assert_eq!(log2["reports"].as_array().unwrap().len(), 1);
    // A later invocation naming fewer models still reports every model evaluated here.
    let mut fewer = args;
    fewer[5] = "embclip";
    let o = Command::new(env!("CARGO_BIN_EXE_aap"))
        .env("RUST_LOG", "warn")
        .args(fewer)
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let html = std::fs::read_to_string(out.join("particle/report/report.html")).unwrap();
    for model in ["embclip", "rma", "oracle"] {
        assert!(
            html.contains(&format!("<td>{model}</td>")),
            "{model} missing"
        );
    }
}

/// A visual experiment on a user's training config and an override,
/// without pretraining: the runs follow that config, the AAP starts from
/// scratch, every test split is evaluated, and the folder refuses another
/// recipe (another override included). A particle
/// config is refused as the visual family's, naming the file and field.
#[test]
fn visual_experiment_takes_its_training_config_and_keeps_it() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("exp");
    let config = dir.path().join("tiny_nav.toml");
    let scenes = concat!(env!("CARGO_MANIFEST_DIR"), "/assets/scenes/train");
    std::fs::write(
        &config,
        format!(
            "model = \"embclip\"\nseed = 5\ntotal_steps = 10\n\n[env]\nfamily = \"nav\"\n\
             scenes = \"{scenes}\"\ntask = \"pointnav\"\n\n[env.rules]\nmax_steps = 12\n\n\
             [env.drift]\ndrift_m = [-0.05, 0.05]\ndrift_r = [-15.0, 15.0]\ndisabled = 0\n\
             random_disabled = 0.5\n\n[ppo]\nnum_envs = 2\nrollout = 16\nimitation_coef = 1.0\n\
             imitation_steps = 32\n"
        ),
    )
    .unwrap();
    let run = |extra: &[&str]| {
        let mut args = vec![
            "experiment",
            "paper",
            "--families",
            "visual",
            "--models",
            "aap",
            "--seeds",
            "0",
            "--visual-steps",
            "32",
            "--episodes",
            "1",
            "--out",
            out.to_str().unwrap(),
        ];
        args.extend_from_slice(extra);
        Command::new(env!("CARGO_BIN_EXE_aap"))
            .env("RUST_LOG", "warn")
            .args(args)
            .output()
            .unwrap()
    };
    let recipe = [
        "--visual-config",
        config.to_str().unwrap(),
        "--no-visual-pretrain",
        "--visual-set",
        "env.rules.max_steps=14",
    ];
    let o = run(&recipe);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let log = json(&out.join("experiment.json"));
    let jobs = job_names(&log);
    assert_eq!(
        jobs,
        [
            "visual/train/aap/s0",
            "visual/eval/aap",
            "visual/eval/oracle"
        ],
        "no pretraining job"
    );
    let command = log["jobs"][0]["command"].as_str().unwrap();
    assert!(command.contains("tiny_nav.toml") && !command.contains("--init"));
    // The config's rules and teacher, the experiment's model, seed and steps.
    let run_dir = out.join("visual/runs/aap_s0");
    let env = json(&run_dir.join("checkpoint/env.json"));
    assert_eq!(
        env["task"]["max_steps"], 14,
        "--visual-set overrides the file: {env}"
    );
    let train = json(&run_dir.join("train.json"));
    assert_eq!(train["model"], "aap");
    assert_eq!(train["env_steps"], 32);
    assert!(train["final_log"]["imitation_coef"].as_f64().unwrap() > 0.0);
    let res = json(&out.join("visual/eval/aap/results.json"));
    assert_eq!(
        res["splits"].as_array().unwrap().len(),
        20,
        "every test split"
    );
    // The same folder with the shipped recipe is refused; nothing is trained.
    let o = run(&[]);
    assert!(!o.status.success());
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        err.contains("recipe.json") && err.contains("another --out"),
        "{err}"
    );
    let log2 = json(&out.join("experiment.json"));
    assert_eq!(log2["jobs"].as_array().unwrap().len(), jobs.len());
    // Without the override it is another recipe: refused too.
    let o = run(&recipe[..3]);
    assert!(!o.status.success());
    assert!(String::from_utf8_lossy(&o.stderr).contains("recipe.json"));
    // An override is checked like the file: an unknown key is named.
    let fresh = dir.path().join("exp2");
    let o = Command::new(env!("CARGO_BIN_EXE_aap"))
        .env("RUST_LOG", "warn")
        .args([
            "experiment",
            "paper",
            "--families",
            "visual",
            "--models",
            "aap",
        ])
        .args(["--visual-config", config.to_str().unwrap()])
        .args([
            "--visual-set",
            "env.rules.nope=1",
            "--out",
            fresh.to_str().unwrap(),
        ])
        .output()
        .unwrap();
    assert!(!o.status.success());
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(err.contains("nope"), "{err}");
    // A particle config is not a visual one.
    let particle = concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/assets/configs/train_particle_pointnav.toml"
    );
    let o = run(&["--visual-config", particle]);
    assert!(!o.status.success());
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        err.contains("train_particle_pointnav.toml") && err.contains("env.family"),
        "{err}"
    );
}

fn strs(v: &[String]) -> Vec<&str> {
    v.iter().map(String::as_str).collect()
}

/// A job array: jobs dealt to tasks by `--job-index/--num-jobs`, two
/// processes at once on one folder per phase, an eval task started before
/// its training refused by name, then `collect` builds the log and the
/// report, with the numbers one process gets.
#[test]
fn job_array_tasks_share_a_folder_and_collect_gives_one_process_numbers() {
    let dir = tempfile::tempdir().unwrap();
    let base = |out: &std::path::Path| -> Vec<String> {
        [
            "experiment",
            "paper",
            "--families",
            "particle",
            "--models",
            "embclip,aap",
            "--seeds",
            "0,1",
            "--particle-steps",
            "1000",
            "--episodes",
            "3",
            "--out",
            &s(out),
        ]
        .map(String::from)
        .to_vec()
    };
    let with = |out: &std::path::Path, extra: &[&str]| -> Vec<String> {
        let mut a = base(out);
        a.extend(extra.iter().map(|x| x.to_string()));
        a
    };
    let arr = dir.path().join("array");
    let listed = ok(&strs(&with(&arr, &["--list-jobs"])));
    let text = String::from_utf8_lossy(&listed.stdout).into_owned();
    assert_eq!(text.lines().count(), 1 + 4 + 3, "{text}");
    assert!(
        text.contains("0\ttrain\tpending\tparticle/train/embclip/s0\t"),
        "{text}"
    );
    assert!(
        text.contains(
            "eval\tpending\tparticle/eval/aap\tparticle/train/aap/s0,particle/train/aap/s1"
        ),
        "{text}"
    );
    // Evaluation before training: refused, naming the missing job.
    let err = fails(&strs(&with(
        &arr,
        &["--phase", "eval", "--job-index", "0", "--num-jobs", "1"],
    )));
    assert!(err.contains("needs particle/train/embclip/s0"), "{err}");
    let err = fails(&strs(&with(&arr, &["--job-index", "2", "--num-jobs", "2"])));
    assert!(err.contains("--job-index 2"), "{err}");
    // Each phase as an array of two tasks running at the same time.
    for phase in ["train", "eval"] {
        let tasks: Vec<_> = (0..2)
            .map(|i| {
                let i = i.to_string();
                Command::new(env!("CARGO_BIN_EXE_aap"))
                    .env("RUST_LOG", "warn")
                    .args(with(
                        &arr,
                        &["--phase", phase, "--job-index", &i, "--num-jobs", "2"],
                    ))
                    .stderr(std::process::Stdio::piped())
                    .spawn()
                    .unwrap()
            })
            .collect();
        for t in tasks {
            let o = t.wait_with_output().unwrap();
            assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        }
    }
    assert!(
        !arr.join("experiment.json").exists(),
        "tasks write records only"
    );
    let out = ok(&["experiment", "collect", "--out", &s(&arr)]);
    assert!(String::from_utf8_lossy(&out.stdout).contains("7 jobs finished"));
    let log = json(&arr.join("experiment.json"));
    let mut jobs = job_names(&log);
    jobs.sort();
    assert_eq!(
        jobs,
        [
            "particle/eval/aap",
            "particle/eval/embclip",
            "particle/eval/oracle",
            "particle/train/aap/s0",
            "particle/train/aap/s1",
            "particle/train/embclip/s0",
            "particle/train/embclip/s1",
        ]
    );
    let html = std::fs::read_to_string(arr.join("particle/report/report.html")).unwrap();
    assert!(html.contains("<td>embclip</td>") && html.contains("<td>oracle</td>"));
    let listed = ok(&strs(&with(&arr, &["--list-jobs"])));
    let text = String::from_utf8_lossy(&listed.stdout).into_owned();
    assert_eq!(text.matches("\tdone\t").count(), 7, "{text}");
    // One process on a fresh folder gets the same numbers; on the array's
    // folder it has nothing left to do.
    let one = dir.path().join("one");
    ok(&strs(&base(&one)));
    for agent in ["embclip", "aap", "oracle"] {
        let a = json(&arr.join(format!("particle/eval/{agent}/results.json")));
        let b = json(&one.join(format!("particle/eval/{agent}/results.json")));
        for (x, y) in a["splits"]
            .as_array()
            .unwrap()
            .iter()
            .zip(b["splits"].as_array().unwrap())
        {
            assert_eq!(x["aggregate"], y["aggregate"], "{agent} {}", x["name"]);
        }
    }
    let again = ok(&strs(&base(&arr)));
    assert!(!String::from_utf8_lossy(&again.stderr).contains("done in"));
    assert_eq!(
        json(&arr.join("experiment.json"))["jobs"]
            .as_array()
            .unwrap()
            .len(),
        7
    );
}
