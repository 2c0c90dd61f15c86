//! PPO as a user runs it: a training run killed mid-way and resumed with
//! `--resume` ends with exactly the weights and metrics of an uninterrupted
//! run (particle and visual envs); bad configs are refused by field.

mod common;

use common::{assert_ok, command as aap};
use std::path::Path;
use std::process::Stdio;
use std::time::{Duration, Instant};

fn train(cfg: &Path, out: &Path, extra: &[&str]) -> std::process::Output {
    aap()
        .args([
            "train",
            "--config",
            cfg.to_str().unwrap(),
            "--out",
            out.to_str().unwrap(),
        ])
        .args(extra)
        .output()
        .unwrap()
}

/// metrics.jsonl without the wall-clock fields.
fn metrics(run: &Path) -> Vec<serde_json::Value> {
    std::fs::read_to_string(run.join("metrics.jsonl"))
        .unwrap()
        .lines()
        .map(|l| {
            let mut v: serde_json::Value = serde_json::from_str(l).unwrap();
            for k in ["steps_per_second", "rollout_seconds", "learn_seconds"] {
                v.as_object_mut().unwrap().remove(k);
            }
            v
        })
        .collect()
}

fn kill_and_resume_matches(cfg_text: &str, updates: usize) {
    let dir = tempfile::tempdir().unwrap();
    let cfg = dir.path().join("train.toml");
    std::fs::write(&cfg, cfg_text).unwrap();
    let (a, b) = (dir.path().join("a"), dir.path().join("b"));
    assert_ok(&train(&cfg, &a, &[]));
    assert_eq!(metrics(&a).len(), updates);

    // Kill a second run once it has written its first checkpoint.
    let mut child = aap()
        .args([
            "train",
            "--config",
            cfg.to_str().unwrap(),
            "--out",
            b.to_str().unwrap(),
        ])
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    let t0 = Instant::now();
    while !b.join("checkpoint/train_state.json").exists() {
        assert!(
            t0.elapsed() < Duration::from_secs(120),
            "no checkpoint written"
        );
        std::thread::sleep(Duration::from_millis(5));
    }
    child.kill().unwrap();
    child.wait().unwrap();
    assert!(!b.join("train.json").exists(), "killed before the end");
    let state: serde_json::Value = serde_json::from_slice(
        &std::fs::read(b.join("checkpoint/train_state.json"))
            .or_else(|_| std::fs::read(b.join("checkpoint.old/train_state.json")))
            .unwrap(),
    )
    .unwrap();
    let at = state["update"].as_u64().unwrap() as usize;
    assert!(at < updates, "killed after the last update ({at})");
    // Without --resume an existing run is refused, not overwritten.
    let refused = train(&cfg, &b, &[]);
    assert!(!refused.status.success());
    assert!(String::from_utf8_lossy(&refused.stderr).contains("--resume"));
    assert_ok(&train(&cfg, &b, &["--resume"]));

    assert_eq!(metrics(&a), metrics(&b), "metrics differ after resume");
    for f in [
        "model.safetensors",
        "optimizer.safetensors",
        "recurrent.safetensors",
    ] {
        let (x, y) = (
            std::fs::read(a.join("checkpoint").join(f)).unwrap(),
            std::fs::read(b.join("checkpoint").join(f)).unwrap(),
        );
        assert!(x == y, "{f} differs after resume");
    }
    // The checkpoint carries what evaluation needs.
    assert!(a.join("checkpoint/env.json").exists());
    assert!(a.join("metrics.csv").exists());
}

#[test]
fn killed_particle_run_resumes_to_identical_weights_and_metrics() {
    kill_and_resume_matches(
        "model = \"aap\"\nseed = 3\ntotal_steps = 768\ncheckpoint_every = 1\n\
         [env]\nfamily = \"particle\"\ntask = \"object_push\"\n\
         [ppo]\nnum_envs = 4\nrollout = 16\nepochs = 2\nminibatches = 2\nlr = 1e-3\nshards = 2\n\
         [model_config]\nbelief = 16\nimpact = 16\nstate_change = 16\nvisual_features = 16\noi_heads = 2\noi_ff = 16\noi_layers = 1\n",
        12,
    );
}

/// `ppo.shards` replays the shards of a minibatch on rayon's threads and
/// `ppo.env_groups` steps one group of envs while the policy acts for
/// another; the settings, not the thread count, decide the result, and a
/// sharded run is not the unsharded one's (float sums in another order).
#[test]
fn a_sharded_run_gives_the_same_bits_on_one_thread_and_on_two() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = dir.path().join("train.toml");
    std::fs::write(
        &cfg,
        "model = \"aap\"\nseed = 2\ntotal_steps = 192\n\
         [env]\nfamily = \"particle\"\ntask = \"object_push\"\n\
         [ppo]\nnum_envs = 4\nrollout = 16\nepochs = 2\nlr = 1e-3\nenv_groups = 2\n\
         [model_config]\nbelief = 16\nimpact = 16\nstate_change = 16\nvisual_features = 16\noi_heads = 2\noi_ff = 16\noi_layers = 1\n",
    )
    .unwrap();
    let run = |threads: &str, shards: &str| {
        let out = dir.path().join(format!("t{threads}_s{shards}"));
        let o = aap()
            .args(["train", "--config", cfg.to_str().unwrap(), "--out"])
            .arg(&out)
            .args(["--set", &format!("ppo.shards={shards}")])
            .env("RAYON_NUM_THREADS", threads)
            .env("CANDLE_NUM_THREADS", threads)
            .output()
            .unwrap();
        assert_ok(&o);
        let weights = std::fs::read(out.join("checkpoint/model.safetensors")).unwrap();
        (metrics(&out), weights)
    };
    let (one, two) = (run("1", "2"), run("2", "2"));
    assert_eq!(one.0, two.0, "metrics differ between 1 and 2 threads");
    assert!(one.1 == two.1, "weights differ between 1 and 2 threads");
    let unsharded = run("2", "1");
    assert!(
        unsharded.1 != two.1,
        "the shards changed nothing: was the config read?"
    );
}

#[test]
fn killed_visual_run_resumes_to_identical_weights_and_metrics() {
    let root = env!("CARGO_MANIFEST_DIR");
    kill_and_resume_matches(
        &format!(
            "model = \"aap\"\nseed = 1\ntotal_steps = 192\ncheckpoint_every = 1\n\
             [env]\nfamily = \"nav\"\nscenes = \"{root}/assets/scenes/val\"\ntask = \"pointnav\"\n\
             [env.rules]\nmax_steps = 20\n\
             [env.camera]\nwidth = 40\nheight = 40\n\
             [ppo]\nnum_envs = 3\nrollout = 8\nepochs = 1\nimitation_coef = 0.5\nimitation_steps = 96\nenv_groups = 2\n\
             [model_config]\nconv_channels = [4, 4, 4]\nbelief = 16\nimpact = 16\nstate_change = 16\nvisual_features = 16\noi_heads = 2\noi_ff = 16\noi_layers = 1\nforward_hidden = 8\n"
        ),
        8,
    );
}

/// With `ppo.imitation_coef` the policy learns the expert's actions on its
/// own states (the cross-entropy falls) while β decays as configured.
#[test]
fn imitation_of_the_expert_is_learned_and_its_weight_decays() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = dir.path().join("train.toml");
    std::fs::write(
        &cfg,
        "model = \"embclip\"\nseed = 2\ntotal_steps = 6144\ncheckpoint_every = 100\n\
         [env]\nfamily = \"particle\"\ntask = \"point_nav\"\n\
         [ppo]\nnum_envs = 8\nrollout = 32\nepochs = 4\nminibatches = 2\nlr = 1e-3\n\
         imitation_coef = 1.0\nimitation_steps = 6144\n",
    )
    .unwrap();
    let run = dir.path().join("run");
    assert_ok(&train(&cfg, &run, &[]));
    let m = metrics(&run);
    assert_eq!(m.len(), 24);
    let f = |i: usize, k: &str| m[i][k].as_f64().unwrap();
    // β = 1 - steps before the update / 6144, 256 steps per update.
    for (i, want) in [(0, 1.0), (12, 0.5), (23, 1.0 / 24.0)] {
        assert!(
            (f(i, "imitation_coef") - want).abs() < 1e-6,
            "update {i}: {:?}",
            m[i]
        );
    }
    let first = f(0, "imitation_loss");
    let last = (21..24).map(|i| f(i, "imitation_loss")).sum::<f64>() / 3.0;
    let blind = (21..24).map(|i| f(i, "expert_entropy")).sum::<f64>() / 3.0;
    eprintln!("imitation loss {first:.3} -> {last:.3}; expert's action entropy {blind:.3}");
    assert!(last < 0.65 * first, "{first} -> {last}");
    // Below what matching the expert's action frequencies alone would give.
    assert!(last < blind - 0.1, "{last} against the state-blind {blind}");
}

/// A finished run resumed with a larger `--steps` goes on from its last
/// update; a shorter one, or any other change, is refused.
#[test]
fn a_finished_run_extends_with_more_steps() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = dir.path().join("train.toml");
    std::fs::write(
        &cfg,
        "model = \"embclip\"\nseed = 2\ntotal_steps = 384\ncheckpoint_every = 2\n\
         [env]\nfamily = \"particle\"\ntask = \"point_nav\"\n\
         [ppo]\nnum_envs = 4\nrollout = 16\nepochs = 1\nlr = 1e-3\n\
         [model_config]\nbelief = 16\nvisual_features = 16\n",
    )
    .unwrap();
    let run = dir.path().join("run");
    assert_ok(&train(&cfg, &run, &[]));
    let first = metrics(&run);
    assert_eq!(first.len(), 6);
    let refused = train(&cfg, &run, &["--resume", "--steps", "192"]);
    assert!(!refused.status.success());
    assert!(
        String::from_utf8_lossy(&refused.stderr).contains("total_steps = 384"),
        "{}",
        String::from_utf8_lossy(&refused.stderr)
    );
    let refused = train(&cfg, &run, &["--resume", "--steps", "768", "--seed", "3"]);
    assert!(String::from_utf8_lossy(&refused.stderr).contains("another config"));

    // A kill mid-append leaves a torn last line: the resume drops it.
    for f in ["metrics.jsonl", "window.jsonl"] {
        let mut text = std::fs::read_to_string(run.join(f)).unwrap();
        text.push_str("{\"update\":7,\"env_st");
        std::fs::write(run.join(f), text).unwrap();
    }
    assert_ok(&train(&cfg, &run, &["--resume", "--steps", "768"]));
    let extended = metrics(&run);
    let csv = std::fs::read_to_string(run.join("metrics.csv")).unwrap();
    assert_eq!(csv.lines().count(), 13, "a header and one row per update");
    assert_eq!(extended.len(), 12);
    assert_eq!(
        extended[..6],
        first[..],
        "the first 6 updates were rewritten"
    );
    assert_eq!(extended[11]["env_steps"], 768);
    // The decay restarts over the new length: update 6 of 12 at half the rate.
    let lr = extended[6]["lr"].as_f64().unwrap();
    assert!((lr - 0.5e-3).abs() < 1e-9, "lr {lr}");
    let summary: serde_json::Value =
        serde_json::from_slice(&std::fs::read(run.join("train.json")).unwrap()).unwrap();
    assert_eq!(summary["env_steps"], 768);
    // Provenance: the exact command line, this machine's threads, no GPU
    // for a particle run.
    let p = &summary["provenance"];
    let command: Vec<&str> = p["command"]
        .as_array()
        .unwrap()
        .iter()
        .map(|a| a.as_str().unwrap())
        .collect();
    assert!(
        command.contains(&"train") && command.contains(&"--resume"),
        "{p}"
    );
    assert!(p["threads"]["cores"].as_u64().unwrap() >= 1, "{p}");
    assert!(p["adapter"].is_null() && p["device"] == "cpu", "{p}");
}

/// `keep_checkpoint_every_steps` keeps a copy of the checkpoint at each
/// update that passes a multiple of it; the interval may be added when a
/// run is extended.
#[test]
fn checkpoints_are_kept_at_the_steps_asked_for() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = dir.path().join("train.toml");
    std::fs::write(
        &cfg,
        "model = \"embclip\"\nseed = 2\ntotal_steps = 384\ncheckpoint_every = 4\n\
         keep_checkpoint_every_steps = 100\n\
         [env]\nfamily = \"particle\"\ntask = \"point_nav\"\n\
         [ppo]\nnum_envs = 4\nrollout = 16\nepochs = 1\nlr = 1e-3\n\
         [model_config]\nbelief = 16\nvisual_features = 16\n",
    )
    .unwrap();
    let run = dir.path().join("run");
    assert_ok(&train(&cfg, &run, &[]));
    let kept = |run: &Path| -> Vec<(String, u64)> {
        let mut v: Vec<(String, u64)> = std::fs::read_dir(run.join("checkpoints"))
            .unwrap()
            .map(|e| {
                let p = e.unwrap().path();
                let st: serde_json::Value =
                    serde_json::from_slice(&std::fs::read(p.join("train_state.json")).unwrap())
                        .unwrap();
                let name = p.file_name().unwrap().to_string_lossy().into_owned();
                (name, st["env_steps"].as_u64().unwrap())
            })
            .collect();
        v.sort();
        v
    };
    // 64 steps per update: 128, 256 and 320 pass 100, 200 and 300.
    let want = |steps: &[u64]| -> Vec<(String, u64)> {
        steps
            .iter()
            .map(|&s| (format!("step_{s:010}"), s))
            .collect()
    };
    assert_eq!(kept(&run), want(&[128, 256, 320]));
    // The last kept copy is the checkpoint as it was then, whole.
    let final_weights = std::fs::read(run.join("checkpoint/model.safetensors")).unwrap();
    let at_320 = std::fs::read(run.join("checkpoints/step_0000000320/model.safetensors")).unwrap();
    assert_ne!(
        final_weights, at_320,
        "the copy at 320 was overwritten by update 384"
    );

    // Extending the run may change the interval: 448 passes 400.
    assert_ok(&train(
        &cfg,
        &run,
        &[
            "--resume",
            "--steps",
            "512",
            "--set",
            "keep_checkpoint_every_steps=200",
        ],
    ));
    assert_eq!(kept(&run), want(&[128, 256, 320, 448]));
    let o = aap()
        .args(["eval", "--checkpoint"])
        .arg(run.join("checkpoints/step_0000000256"))
        .args(["--particle-drifts", "0", "--episodes", "2", "--out"])
        .arg(dir.path().join("eval"))
        .output()
        .unwrap();
    assert_ok(&o);
}

/// Adam's step count saved in a run's checkpoint.
fn optimizer_step(run: &Path) -> f32 {
    let t = candle_core::safetensors::load(
        run.join("checkpoint/optimizer.safetensors"),
        &candle_core::Device::Cpu,
    )
    .unwrap();
    t["step"].to_vec1::<f32>().unwrap()[0]
}

#[test]
fn a_fine_tune_continues_its_inits_optimiser_when_asked() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = dir.path().join("train.toml");
    std::fs::write(
        &cfg,
        "model = \"embclip\"\nseed = 2\ntotal_steps = 128\n\
         [env]\nfamily = \"particle\"\ntask = \"point_nav\"\n\
         [ppo]\nnum_envs = 4\nrollout = 16\nepochs = 2\nlr = 1e-3\nenv_groups = 2\n\
         [model_config]\nbelief = 16\nvisual_features = 16\n",
    )
    .unwrap();
    let a = dir.path().join("a");
    assert_ok(&train(&cfg, &a, &[]));
    let init = a.join("checkpoint");
    let init = init.to_str().unwrap();
    let steps = optimizer_step(&a);
    assert!(steps > 0.0);

    let kept = dir.path().join("kept");
    assert_ok(&train(&cfg, &kept, &["--init", init, "--init-optimizer"]));
    assert_eq!(optimizer_step(&kept), 2.0 * steps, "the step count went on");
    let fresh = dir.path().join("fresh");
    assert_ok(&train(&cfg, &fresh, &["--init", init]));
    assert_eq!(
        optimizer_step(&fresh),
        steps,
        "a plain --init restarts Adam"
    );
    assert_ne!(
        metrics(&kept)[0]["approx_kl"],
        metrics(&fresh)[0]["approx_kl"],
        "the moments changed the first update"
    );

    let o = train(&cfg, &dir.path().join("x"), &["--init-optimizer"]);
    assert!(!o.status.success());
    assert!(String::from_utf8_lossy(&o.stderr).contains("--init"));
    // A folder of weights without Adam's state is refused naming the file.
    let bare = dir.path().join("bare");
    std::fs::create_dir(&bare).unwrap();
    for f in ["model.safetensors", "model.json"] {
        std::fs::copy(a.join("checkpoint").join(f), bare.join(f)).unwrap();
    }
    let o = train(
        &cfg,
        &dir.path().join("y"),
        &["--init", bare.to_str().unwrap(), "--init-optimizer"],
    );
    assert!(!o.status.success());
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(err.contains("bare/optimizer.safetensors"), "{err}");
}

#[test]
fn bad_training_configs_are_refused_by_field() {
    let dir = tempfile::tempdir().unwrap();
    let cases = [
        ("model = \"nope\"\ntotal_steps = 10\n[env]\nfamily = \"particle\"\ntask = \"point_nav\"\n", "model \"nope\""),
        ("model = \"aap\"\ntotal_steps = 10\n[env]\nfamily = \"particle\"\ntask = \"point_nav\"\n[ppo]\nnum_envs = 6\nminibatches = 4\n", "ppo.minibatches"),
        ("model = \"aap\"\ntotal_steps = 10\n[env]\nfamily = \"particle\"\ntask = \"point_nav\"\n[ppo]\nlr = -1.0\n", "ppo.lr"),
        ("model = \"aap\"\ntotal_steps = 10\n[env]\nfamily = \"particle\"\ntask = \"point_nav\"\n[ppo]\nshards = 0\n", "ppo.shards"),
        ("model = \"aap\"\ntotal_steps = 10\n[env]\nfamily = \"particle\"\ntask = \"point_nav\"\n[ppo]\nnum_envs = 2\nenv_groups = 3\n", "ppo.env_groups"),
        ("model = \"aap\"\ntotal_steps = 10\n[env]\nfamily = \"particle\"\ntask = \"point_nav\"\n[model_config]\nbeleif = 3\n", "model_config.beleif"),
        ("model = \"aap\"\ntotal_steps = 10\n[env]\nfamily = \"particle\"\ntask = \"point_nav\"\n[ppo]\nnum_env = 3\n", "num_env"),
        ("model = \"aap\"\ntotal_steps = 10\n[env]\nfamily = \"particle\"\ntask = \"point_nav\"\n[ppo]\nimitation_coef = -1.0\n", "ppo.imitation_coef"),
        ("model = \"aap\"\ntotal_steps = 10\n[env]\nfamily = \"particle\"\ntask = \"object_push\"\n[ppo]\nimitation_coef = 1.0\n", "ppo.imitation_coef: particle"),
        ("model = \"aap\"\ntotal_steps = 10\nkeep_checkpoint_every_steps = 0\n[env]\nfamily = \"particle\"\ntask = \"point_nav\"\n", "keep_checkpoint_every_steps"),
        // Typos in nested tables are refused too.
        ("model = \"aap\"\ntotal_steps = 10\n[env]\nfamily = \"particle\"\ntask = \"point_nav\"\n[env.config]\nagent_sizee = 1.0\n", "agent_sizee"),
        ("model = \"aap\"\ntotal_steps = 10\n[env]\nfamily = \"nav\"\nscenes = \"x\"\ntask = \"pointnav\"\n[env.rules]\nmax_stepz = 3\n", "max_stepz"),
        ("model = \"aap\"\ntotal_steps = 10\n[env]\nfamily = \"nav\"\nscenes = \"x\"\ntask = \"pointnav\"\n[env.drift]\ndrift_mm = [0.0, 0.0]\n", "drift_mm"),
        ("model = \"aap\"\ntotal_steps = 10\n[env]\nfamily = \"nav\"\nscenes = \"x\"\ntask = \"pointnav\"\n[env.sampler]\nmin_geodesik = 1.0\n", "min_geodesik"),
    ];
    for (i, (text, field)) in cases.iter().enumerate() {
        let cfg = dir.path().join(format!("c{i}.toml"));
        std::fs::write(&cfg, text).unwrap();
        let o = train(&cfg, &dir.path().join(format!("r{i}")), &[]);
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(!o.status.success(), "case {i} accepted");
        assert!(
            err.contains(field) && err.contains(&format!("c{i}.toml")),
            "case {i}: {err}"
        );
    }
}

/// Scenes that cannot give the sampler's episodes stop the run with the
/// sampler's reason and the scene, not only "the stream ran dry".
#[test]
fn an_impossible_episode_sampler_is_reported_with_its_reason() {
    let root = env!("CARGO_MANIFEST_DIR");
    let dir = tempfile::tempdir().unwrap();
    let cfg = dir.path().join("c.toml");
    std::fs::write(
        &cfg,
        format!(
            "model = \"embclip\"\ntotal_steps = 24\n\
             [env]\nfamily = \"nav\"\nscenes = \"{root}/assets/scenes/val\"\ntask = \"pointnav\"\n\
             [env.sampler]\nmin_geodesic = 200.0\nmax_geodesic = 300.0\nmax_tries = 2\n\
             [env.camera]\nwidth = 40\nheight = 40\n\
             [ppo]\nnum_envs = 3\nrollout = 8\nepochs = 1\n"
        ),
    )
    .unwrap();
    let o = train(&cfg, &dir.path().join("r"), &[]);
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success());
    assert!(
        err.contains("ran dry: sampling training episodes")
            && err.contains("found only 0 of")
            && err.contains(".glb"),
        "{err}"
    );
}

#[test]
fn non_finite_steps_are_skipped_and_ten_in_a_row_stop_the_run() {
    // A learning rate of 1e30 blows the weights up within an update.
    let dir = tempfile::tempdir().unwrap();
    let cfg = dir.path().join("train.toml");
    std::fs::write(
        &cfg,
        "model = \"aap\"\nseed = 3\ntotal_steps = 4096\ncheckpoint_every = 1\n\
         [env]\nfamily = \"particle\"\ntask = \"object_push\"\n\
         [ppo]\nnum_envs = 4\nrollout = 16\nepochs = 2\nminibatches = 2\nlr = 1e30\nanneal_lr = false\n\
         [model_config]\nbelief = 16\nimpact = 16\nstate_change = 16\nvisual_features = 16\noi_heads = 2\noi_ff = 16\noi_layers = 1\n",
    )
    .unwrap();
    let out = train(&cfg, &dir.path().join("run"), &[]);
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success());
    assert!(err.contains("step skipped"), "{err}");
    assert!(
        err.contains("10 non-finite steps in a row, the last at update"),
        "{err}"
    );
    assert!(err.contains("last good checkpoint"), "{err}");
    // The checkpoint of the last update that finished is kept.
    let failed: u64 = err
        .split("the last at update ")
        .nth(1)
        .and_then(|t| t.split(' ').next())
        .and_then(|n| n.parse().ok())
        .unwrap();
    let state: serde_json::Value = serde_json::from_slice(
        &std::fs::read(dir.path().join("run/checkpoint/train_state.json")).unwrap(),
    )
    .unwrap();
    assert_eq!(state["update"], failed - 1, "{err}");
}
