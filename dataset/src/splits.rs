//! `aap dataset splits`: the episode-spec files training and evaluation
//! replay, one JSON Lines file per split (its stem is the split's name).
//!
//! Train and val use their own scenes with the training and the reference
//! code's validation drifts; every unseen evaluation drift of paper §5 is
//! its own split on the test scenes (movement-only `test_dm_*`,
//! rotation-only `test_dr_*`), plus the two disabled-action splits and a
//! mid-episode drift change (beyond the paper).

use anyhow::{Context, Result};
use rand::{Rng, SeedableRng};
use render::sim::{
    write_specs, DriftChange, EpisodeSpec, TaskKind, CLOCKWISE_ROTATIONS,
    COUNTER_CLOCKWISE_ROTATIONS,
};
use render::tasks::sampler::{sample_episodes, DriftDist, SamplerConfig};
use render::tasks::{SceneAssets, TaskConfig};
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};
use std::sync::Arc;

/// The paper's unseen evaluation drifts (§5; docs/PROTOCOL.md §Evaluation splits).
pub const EVAL_DRIFT_M: [f32; 6] = [-0.1, -0.05, 0.05, 0.1, 0.2, 0.4];
pub const EVAL_DRIFT_R: [f32; 11] = [
    -135.0, -90.0, -45.0, -30.0, -15.0, 15.0, 30.0, 45.0, 90.0, 135.0, 180.0,
];

#[derive(Clone, Debug, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct SplitsConfig {
    /// Task of every episode (default PointNav).
    pub task: TaskKind,
    /// Base seed; each split samples with a seed derived from it and its position (default 0).
    pub seed: u64,
    /// Episodes in the `train` split (default 1000).
    pub train_episodes: usize,
    /// Episodes in each of the `val` and `val_seen` splits (default 100).
    pub val_episodes: usize,
    /// Episodes in each test split.
    pub test_episodes: usize,
}

impl Default for SplitsConfig {
    fn default() -> Self {
        SplitsConfig {
            task: TaskKind::PointNav,
            seed: 0,
            train_episodes: 1000,
            val_episodes: 100,
            test_episodes: 100,
        }
    }
}

/// How a split draws each episode's drift.
#[derive(Clone, Copy, Debug, Serialize)]
enum Drift {
    /// Uniform in ranges (the training distribution).
    Uniform {
        m: (f32, f32),
        r: (f32, f32),
    },
    /// Reference code's validation: d_r ~ U(30, 330), d_m ~ U(-0.2, 0.2) outside (-0.1, 0.1).
    Validation,
    Fixed {
        m: f32,
        r: f32,
        disabled: u16,
    },
    /// Starts in the training range, switches at a random step in [20, 100]
    /// to an unseen drift.
    Change,
}

#[derive(Clone, Debug, Serialize)]
pub struct SplitInfo {
    pub name: String,
    pub file: PathBuf,
    pub scenes: String,
    pub episodes: usize,
    drift: Drift,
}

#[derive(Clone, Debug, Serialize)]
pub struct SplitsSummary {
    pub config: SplitsConfig,
    /// The folders each scene set was read from.
    pub scene_folders: SceneFolders,
    pub splits: Vec<SplitInfo>,
}

/// Where the train, val and test scenes are read from. `under(root)` is the
/// shipped layout (`root/{train,val,test}`); any folder can be replaced, e.g.
/// val by the 20 houses of `aap scenes generate --count 20 --seed 2`.
#[derive(Clone, Debug, Serialize)]
pub struct SceneFolders {
    pub train: PathBuf,
    pub val: PathBuf,
    pub test: PathBuf,
}

impl SceneFolders {
    pub fn under(root: &Path) -> Self {
        SceneFolders {
            train: root.join("train"),
            val: root.join("val"),
            test: root.join("test"),
        }
    }

    fn get(&self, set: &str) -> &Path {
        match set {
            "train" => &self.train,
            "val" => &self.val,
            _ => &self.test,
        }
    }
}

fn name_of(v: f32) -> String {
    let s = format!("{v}");
    if v > 0.0 {
        format!("+{s}")
    } else {
        s
    }
}

fn plan(cfg: &SplitsConfig) -> Vec<(String, &'static str, usize, Drift)> {
    let mut v = vec![
        (
            "train".to_string(),
            "train",
            cfg.train_episodes,
            Drift::Uniform {
                m: (-0.05, 0.05),
                r: (-15.0, 15.0),
            },
        ),
        (
            "val".to_string(),
            "val",
            cfg.val_episodes,
            Drift::Validation,
        ),
    ];
    for m in EVAL_DRIFT_M {
        v.push((
            format!("test_dm_{}", name_of(m)),
            "test",
            cfg.test_episodes,
            Drift::Fixed {
                m,
                r: 0.0,
                disabled: 0,
            },
        ));
    }
    for r in EVAL_DRIFT_R {
        v.push((
            format!("test_dr_{}", name_of(r)),
            "test",
            cfg.test_episodes,
            Drift::Fixed {
                m: 0.0,
                r,
                disabled: 0,
            },
        ));
    }
    v.push((
        "test_disabled_right".into(),
        "test",
        cfg.test_episodes,
        Drift::Fixed {
            m: 0.2,
            r: 0.0,
            disabled: CLOCKWISE_ROTATIONS,
        },
    ));
    v.push((
        "test_disabled_left".into(),
        "test",
        cfg.test_episodes,
        Drift::Fixed {
            m: 0.2,
            r: 0.0,
            disabled: COUNTER_CLOCKWISE_ROTATIONS,
        },
    ));
    v.push((
        "test_drift_change".into(),
        "test",
        cfg.test_episodes,
        Drift::Change,
    ));
    // Last, so the earlier splits' seeds (by position) stay as they were:
    // the val houses at the training drifts, where a checkpoint is chosen
    // for how well it learned the task (`val` has unseen drifts).
    v.push((
        "val_seen".into(),
        "val",
        cfg.val_episodes,
        Drift::Uniform {
            m: (-0.05, 0.05),
            r: (-15.0, 15.0),
        },
    ));
    v
}

fn assign(spec: &mut EpisodeSpec, drift: Drift, rng: &mut impl Rng) {
    match drift {
        Drift::Uniform { m, r } => {
            spec.drift_m = rng.random_range(m.0..m.1);
            spec.drift_r = rng.random_range(r.0..r.1);
        }
        Drift::Validation => {
            let mag = rng.random_range(0.1..0.2);
            spec.drift_m = if rng.random::<bool>() { mag } else { -mag };
            spec.drift_r = rng.random_range(30.0..330.0);
        }
        Drift::Fixed { m, r, disabled } => {
            spec.drift_m = m;
            spec.drift_r = r;
            spec.disabled = disabled;
        }
        Drift::Change => {
            spec.drift_m = rng.random_range(-0.05..0.05);
            spec.drift_r = rng.random_range(-15.0..15.0);
            let (m, r) = if rng.random::<bool>() {
                (EVAL_DRIFT_M[rng.random_range(0..EVAL_DRIFT_M.len())], 0.0)
            } else {
                (0.0, EVAL_DRIFT_R[rng.random_range(0..EVAL_DRIFT_R.len())])
            };
            spec.drift_change = Some(DriftChange {
                step: rng.random_range(20..=100),
                drift_m: m,
                drift_r: r,
            });
        }
    }
}

/// Writes every split under `out` from the scenes of `scenes`.
pub fn write_splits(
    scenes: &SceneFolders,
    out: &Path,
    cfg: &SplitsConfig,
) -> Result<SplitsSummary> {
    let task = TaskConfig::default();
    let load = |set: &str| -> Result<Vec<(String, Arc<SceneAssets>)>> {
        let dir = scenes.get(set);
        render::scene::scene_files(dir)
            .with_context(|| format!("{}: the {set} scene folder", dir.display()))?
            .into_iter()
            .map(|p| {
                Ok((
                    p.display().to_string(),
                    Arc::new(SceneAssets::load(&p, &task)?),
                ))
            })
            .collect()
    };
    let sets = [
        ("train", load("train")?),
        ("val", load("val")?),
        ("test", load("test")?),
    ];
    std::fs::create_dir_all(out).with_context(|| format!("creating {}", out.display()))?;
    let mut splits = Vec::new();
    for (i, (name, scene_set, n, drift)) in plan(cfg).into_iter().enumerate() {
        let assets = &sets.iter().find(|(s, _)| *s == scene_set).unwrap().1;
        let seed = cfg.seed.wrapping_mul(1_000_003).wrapping_add(i as u64);
        let mut specs = sample_episodes(
            assets,
            cfg.task,
            n,
            seed,
            &SamplerConfig::default(),
            &DriftDist::NONE,
        )?;
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed ^ 0xD1F7);
        for s in &mut specs {
            assign(s, drift, &mut rng);
        }
        let file = out.join(format!("{name}.jsonl"));
        write_specs(&file, &specs)?;
        splits.push(SplitInfo {
            name,
            file,
            scenes: scene_set.into(),
            episodes: specs.len(),
            drift,
        });
    }
    let summary = SplitsSummary {
        config: cfg.clone(),
        scene_folders: scenes.clone(),
        splits,
    };
    render::atomic::write_json_atomic(&out.join("splits.json"), &summary)?;
    Ok(summary)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_protocol_split_is_planned_with_its_drift() {
        let p = plan(&SplitsConfig::default());
        let names: Vec<&str> = p.iter().map(|s| s.0.as_str()).collect();
        for n in [
            "train",
            "val",
            "test_dm_+0.4",
            "test_dm_-0.05",
            "test_dr_+180",
            "test_dr_-135",
            "test_disabled_left",
            "test_drift_change",
            "val_seen",
        ] {
            assert!(names.contains(&n), "{n} missing from {names:?}");
        }
        assert_eq!(p.len(), 2 + 6 + 11 + 3 + 1);
        assert!(
            p.iter()
                .filter(|s| s.0.starts_with("test"))
                .all(|s| s.1 == "test"),
            "test splits use test scenes only"
        );
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(1);
        for _ in 0..200 {
            let mut s: EpisodeSpec = serde_json::from_str(r#"{"id":0,"scene":"x","task":"pointnav","start":{"x":0,"z":0,"yaw":0},"goal":{"point":{"x":1,"z":1}},"drift_m":0,"drift_r":0,"noise_seed":0,"geodesic":1}"#).unwrap();
            assign(&mut s, Drift::Validation, &mut rng);
            assert!(
                s.drift_m.abs() >= 0.1
                    && s.drift_m.abs() <= 0.2
                    && (30.0..330.0).contains(&s.drift_r)
            );
            assign(&mut s, Drift::Change, &mut rng);
            let c = s.drift_change.unwrap();
            assert!((20..=100).contains(&c.step) && s.drift_m.abs() <= 0.05);
        }
    }
}
