//! Pretraining end to end on a tiny generated dataset: it trains, writes
//! metrics and a checkpoint, resumes where it stopped, and refuses a
//! run with other settings (model or learning rate); a torn metrics line is dropped.

use dataset::config::DatasetConfig;
use dataset::generate::{generate, GenerateOptions};
use render::Camera;
use train::models::ModelConfig;
use train::pretrain::{pretrain, PretrainConfig};

fn tiny_dataset(dir: &std::path::Path, seed: u64, drift_r: (f32, f32)) {
    let root = env!("CARGO_MANIFEST_DIR");
    let cfg = DatasetConfig {
        seed,
        episodes: 4,
        episodes_per_shard: 2,
        max_steps: 30,
        scenes: vec![format!("{root}/../assets/scenes/val").into()],
        camera: Camera::with_size(40, 40),
        drift_r,
        ..Default::default()
    };
    generate(&cfg, dir, &GenerateOptions::default()).unwrap();
}

#[test]
fn pretrain_runs_resumes_and_refuses_another_config() {
    let dir = tempfile::tempdir().unwrap();
    let (train_dir, val_dir, out) = (
        dir.path().join("train"),
        dir.path().join("val"),
        dir.path().join("run"),
    );
    tiny_dataset(&train_dir, 1, (-15.0, 15.0));
    tiny_dataset(&val_dir, 2, (30.0, 60.0));
    let mut cfg = PretrainConfig {
        data: train_dir,
        val: val_dir,
        out: out.clone(),
        steps: 2,
        batch: 2,
        window: 6,
        lr: 1e-3,
        grad_clip: 1.0,
        seed: 0,
        eval_every: 2,
        val_batches: 2,
        model: ModelConfig::tiny(40, 40),
        encoder: None,
    };
    let first = pretrain(&cfg, false).unwrap();
    let rec = first.last.unwrap();
    assert_eq!(rec.step, 2);
    assert!(rec.val_mse.is_finite() && rec.train_mse.is_finite());
    assert!(rec.buckets.iter().any(|b| b.bucket == "all" && b.steps > 0));
    assert!(
        rec.buckets
            .iter()
            .any(|b| b.bucket.starts_with("|d_r| 15-45")),
        "{:?}",
        rec.buckets
    );
    // A kill while a line was appended by an older build: a torn last line,
    // dropped by the resume.
    let m = out.join("metrics.jsonl");
    let text = std::fs::read_to_string(&m).unwrap();
    std::fs::write(&m, format!("{text}{{\"step\":3,\"tr")).unwrap();
    cfg.steps = 4;
    let second = pretrain(&cfg, false).unwrap();
    assert_eq!(second.last.unwrap().step, 4);
    let lines = std::fs::read_to_string(out.join("metrics.jsonl")).unwrap();
    let steps: Vec<u64> = lines
        .lines()
        .map(|l| {
            serde_json::from_str::<serde_json::Value>(l).unwrap()["step"]
                .as_u64()
                .unwrap()
        })
        .collect();
    assert_eq!(steps, vec![2, 4], "the second run resumed at step 2");
    let meta = train::checkpoint::read_meta(&out.join("checkpoint"), "aap").unwrap();
    assert_eq!(meta.step, 4);
    // The resumed run ends with exactly the weights of an uninterrupted one.
    let straight = dir.path().join("straight");
    let mut once = cfg.clone();
    once.out = straight.clone();
    pretrain(&once, false).unwrap();
    let w = |d: &std::path::Path| {
        let map = candle_core::safetensors::load(
            d.join("checkpoint/model.safetensors"),
            &candle_core::Device::Cpu,
        )
        .unwrap();
        let mut v: Vec<(String, Vec<f32>)> = map
            .into_iter()
            .map(|(k, t)| (k, t.flatten_all().unwrap().to_vec1::<f32>().unwrap()))
            .collect();
        v.sort_by(|a, b| a.0.cmp(&b.0));
        v
    };
    let mut again = once.clone();
    again.out = dir.path().join("again");
    pretrain(&again, false).unwrap();
    assert!(
        w(&again.out) == w(&straight),
        "two uninterrupted runs differ"
    );
    assert!(
        w(&out) == w(&straight),
        "resumed and uninterrupted runs differ"
    );
    // Other settings are refused: the model, or only the learning rate.
    let mut other = cfg.clone();
    other.model.impact = 32;
    other.model.oi_heads = 4;
    let err = pretrain(&other, false).unwrap_err().to_string();
    assert!(err.contains("other settings"), "{err}");
    let mut other = cfg.clone();
    other.lr *= 2.0;
    let err = pretrain(&other, false).unwrap_err().to_string();
    assert!(err.contains("other settings"), "{err}");
    assert!(out.join("checkpoint/state.json").exists());
}
