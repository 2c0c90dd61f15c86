//! `aap export`: a trained checkpoint made into a shippable one — only what
//! `aap eval` and a user's loop need (`model.json`, `model.safetensors`,
//! `env.json`), a `MODEL_CARD.md` whose tables are read out of evaluation
//! results of exactly these weights, and a machine-readable `card.json`.
//! The folder is built beside its target and swapped in whole.

use crate::results::EvalResults;
use anyhow::{bail, Context, Result};
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};
use train::checkpoint;
use train::envcfg::{EnvConfig, ENV_FILE};

pub const MODEL_CARD: &str = "MODEL_CARD.md";
/// Written last: its presence marks an exported checkpoint whole.
pub const CARD_JSON: &str = "card.json";

/// One split's numbers for the exported weights.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct CardRow {
    /// The evaluation folder it comes from (`$AAP_RUNS/…` when under it).
    pub results: String,
    pub split: String,
    /// "d_m +0.10", "d_r -45°", "left turns disabled", ...
    pub drift: String,
    pub episodes: usize,
    pub sr: f64,
    pub spl: Option<f64>,
    pub soft_spl: Option<f64>,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Card {
    pub model: String,
    /// Optimiser steps of the source checkpoint.
    pub step: u64,
    pub parameters: usize,
    /// SHA-256 of `model.safetensors`, as `aap dataset generate --student`
    /// records it.
    pub weights_sha256: String,
    /// The checkpoint folder it was exported from (`$AAP_RUNS/…` when under it).
    pub source: String,
    /// Total bytes of the exported files.
    pub bytes: u64,
    pub rows: Vec<CardRow>,
}

/// Exports `from` into `out`: the checkpoint files, then the card. Every
/// `evals` folder must hold results of `from` itself (matched by path);
/// `recipe` is markdown describing how the weights were made.
pub fn export(from: &Path, out: &Path, evals: &[PathBuf], recipe: Option<&str>) -> Result<Card> {
    let src = std::fs::canonicalize(from)
        .with_context(|| format!("--checkpoint {}: no such folder", from.display()))?;
    if let Ok(o) = std::fs::canonicalize(out) {
        if o == src {
            bail!("--out {}: the same folder as --checkpoint", out.display());
        }
    }
    let loaded = checkpoint::load_policy(&src, &candle_core::Device::Cpu)?;
    let env = EnvConfig::load(&src)?.with_context(|| {
        format!(
            "{}: no {ENV_FILE}; a shipped policy must say its camera and task",
            src.display()
        )
    })?;
    let (weights, json) = checkpoint::paths(&src);
    let mut rows: Vec<CardRow> = Vec::new();
    for e in evals {
        for r in rows_for(e, &src)? {
            // The same split measured alike in two folders is one row;
            // differing measurements both stay.
            let same = |o: &CardRow| {
                (&o.split, o.episodes, o.sr, o.spl, o.soft_spl)
                    == (&r.split, r.episodes, r.sr, r.spl, r.soft_spl)
            };
            if !rows.iter().any(same) {
                rows.push(r);
            }
        }
    }
    let parameters = loaded
        .varmap
        .all_vars()
        .iter()
        .map(|v| v.as_tensor().elem_count())
        .sum();
    let mut card = Card {
        model: loaded.meta.model.clone(),
        step: loaded.meta.step,
        parameters,
        weights_sha256: dataset::manifest::sha256_file(&weights)?,
        source: portable(&src),
        bytes: 0,
        rows,
    };
    render::atomic::write_dir_atomic(out, |tmp| {
        let (w_out, j_out) = checkpoint::paths(tmp);
        for (a, b) in [(&weights, &w_out), (&json, &j_out)] {
            std::fs::copy(a, b).with_context(|| format!("copying {}", a.display()))?;
        }
        env.save(tmp)?;
        card.bytes = [w_out, j_out, tmp.join(ENV_FILE)]
            .iter()
            .map(|p| std::fs::metadata(p).map(|m| m.len()).unwrap_or(0))
            .sum();
        let md = markdown(&card, &env, &loaded.meta.config, recipe);
        render::atomic::write_atomic(&tmp.join(MODEL_CARD), md.as_bytes())?;
        render::atomic::write_json_atomic(&tmp.join(CARD_JSON), &card)?;
        Ok(())
    })?;
    Ok(card)
}

/// The rows of `eval` (a results folder or file) that belong to `ckpt`.
fn rows_for(eval: &Path, ckpt: &Path) -> Result<Vec<CardRow>> {
    let r = EvalResults::load(eval)?;
    let k = r
        .checkpoints
        .iter()
        .position(|c| std::fs::canonicalize(c).is_ok_and(|c| c == ckpt))
        .with_context(|| {
            format!(
                "--eval {}: its checkpoints {:?} do not include {}",
                eval.display(),
                r.checkpoints,
                ckpt.display()
            )
        })?;
    r.splits
        .iter()
        .map(|s| {
            let m = &s.per_checkpoint[k];
            Ok(CardRow {
                results: portable(eval),
                split: s.name.clone(),
                drift: drift_of(s, m.episodes, r.env == crate::results::EnvKind::Particle)?,
                episodes: m.episodes,
                sr: m.sr,
                spl: m.spl,
                soft_spl: m.soft_spl,
            })
        })
        .collect()
}

/// What a split changes about the actions, in the paper's terms: each
/// drift as a value, or as the range its episodes span.
pub fn drift_words(drift_m: (f32, f32), drift_r: (f32, f32), disabled: u16) -> String {
    let range = |(lo, hi): (f32, f32), digits: usize, unit: &str| {
        if lo == hi {
            format!("{lo:+.digits$}{unit}")
        } else {
            format!("{lo:+.digits$}…{hi:+.digits$}{unit}")
        }
    };
    let mut w = Vec::new();
    if disabled != 0 {
        let ids: Vec<String> = (0..16)
            .filter(|a| disabled & (1 << a) != 0)
            .map(|a| a.to_string())
            .collect();
        w.push(format!("actions {} disabled", ids.join(",")));
    }
    w.push(format!(
        "d_m {}, d_r {}",
        range(drift_m, 2, " m"),
        range(drift_r, 0, "°")
    ));
    w.join("; ")
}

/// A split's drifts: the shared value, else the range of its first
/// `episodes` specs (read from the spec file it names).
fn drift_of(s: &crate::results::SplitResult, episodes: usize, particle: bool) -> Result<String> {
    let (m, r) = match (s.drift_m, s.drift_r) {
        (Some(m), Some(r)) => ((m, m), (r, r)),
        // A particle split has a rotation drift only, and no spec file.
        (_, Some(r)) if particle => return Ok(format!("d_r {r:+.0}°")),
        _ => {
            let specs = render::sim::read_specs(Path::new(&s.source)).with_context(|| {
                format!("split {}: reading its specs for the drift range", s.name)
            })?;
            let span = |f: &dyn Fn(&render::sim::EpisodeSpec) -> f32| {
                specs
                    .iter()
                    .take(episodes)
                    .map(f)
                    .fold((f32::INFINITY, f32::NEG_INFINITY), |(lo, hi), v| {
                        (lo.min(v), hi.max(v))
                    })
            };
            let mut w = drift_words(span(&|e| e.drift_m), span(&|e| e.drift_r), s.disabled);
            if specs
                .iter()
                .take(episodes)
                .any(|e| e.drift_change.is_some())
            {
                w += ", then changing within the episode";
            }
            return Ok(w);
        }
    };
    Ok(drift_words(m, r, s.disabled))
}

/// A path as the card shows it: under `$AAP_RUNS` (the folder long runs
/// live in) relative to it, so a card says nothing of one machine's layout.
fn portable(p: &Path) -> String {
    let root = std::env::var_os("AAP_RUNS").map(PathBuf::from);
    portable_under(p, root.as_deref())
}

fn portable_under(p: &Path, root: Option<&Path>) -> String {
    let full = std::fs::canonicalize(p).unwrap_or_else(|_| p.to_path_buf());
    if let Some(root) = root.and_then(|r| std::fs::canonicalize(r).ok()) {
        if let Ok(rest) = full.strip_prefix(&root) {
            return format!("$AAP_RUNS/{}", rest.display());
        }
    }
    p.display().to_string()
}

fn pct(v: Option<f64>) -> String {
    v.map(|v| format!("{:.1}", 100.0 * v)).unwrap_or("–".into())
}

/// The task's success rule, as the card states it (and the `End` gate,
/// which changes how the policy ends).
fn success_words(cfg: &train::models::ModelConfig, task: &render::tasks::TaskConfig) -> String {
    use train::models::GoalKind;
    match cfg.goal {
        GoalKind::ObjectNav { .. } => format!(
            "ObjectNav success: `End` with an instance of the target in view and within {} m{}",
            task.objectnav_success_distance,
            if cfg.end_gate {
                "; `End`'s logit is gated by the frozen detector's near cell (`model_config.end_gate`)"
            } else {
                ""
            }
        ),
        _ => format!(
            "PointNav success within {} m",
            task.pointnav_success_distance
        ),
    }
}

fn markdown(
    card: &Card,
    env: &EnvConfig,
    cfg: &train::models::ModelConfig,
    recipe: Option<&str>,
) -> String {
    let mut s = format!("# `{}` policy (step {})\n\n", card.model, card.step);
    s += &format!(
        "- parameters: {}; weights SHA-256 `{}`\n- exported from `{}` by `aap export`\n",
        card.parameters, card.weights_sha256, card.source
    );
    match env {
        EnvConfig::Nav { task, camera } => {
            s += &format!(
                "- sees: {}x{} RGB, hfov {}°, eye height {} m, pitch {}°; goal: {:?}; {} actions{}\n- task: at most {} steps, {}\n",
                camera.width,
                camera.height,
                camera.hfov,
                camera.eye_height,
                camera.pitch,
                cfg.goal,
                cfg.num_actions,
                cfg.end_action
                    .map(|a| format!(" (End = {a})"))
                    .unwrap_or_default(),
                task.max_steps,
                success_words(cfg, task)
            );
        }
        EnvConfig::Particle { task, .. } => {
            s += &format!("- environment: the particle {task:?} task\n");
        }
    }
    let particle = matches!(env, EnvConfig::Particle { .. });
    s += if particle {
        "\nUse it: `aap eval --checkpoint <this folder> --episodes 100` (the paper's unseen drifts ±120°, ±135°, ±150°, 180°; `--particle-drifts` names others).\n"
    } else {
        "\nUse it: `aap eval --checkpoint <this folder> --splits <splits> --split <name>` (any split made by `aap dataset splits`).\n"
    };
    if let Some(r) = recipe {
        s += "\n## How it was made\n\n";
        s += r.trim_end();
        s += "\n";
    }
    if !card.rows.is_empty() {
        s += "\n## Evaluation (these weights; episodes sample their actions)\n\n| split | actions | episodes | SR % | SPL % | soft-SPL % |\n|---|---|---|---|---|---|\n";
        for r in &card.rows {
            s += &format!(
                "| {} | {} | {} | {:.1} | {} | {} |\n",
                r.split,
                r.drift,
                r.episodes,
                100.0 * r.sr,
                pct(r.spl),
                pct(r.soft_spl)
            );
        }
        let sources: std::collections::BTreeSet<&str> =
            card.rows.iter().map(|r| r.results.as_str()).collect();
        s += "\nFrom the results in: ";
        s += &sources
            .iter()
            .map(|p| format!("`{p}`"))
            .collect::<Vec<_>>()
            .join(", ");
        s += "\n";
    }
    s += if particle {
        "\n## Limits\n\nA point agent in an empty 2-D arena (the paper's modified particle environment): it knows nothing of images or houses.\n"
    } else {
        "\n## Limits\n\nTrained and evaluated on procedural houses rendered at the camera above; it has never seen a real image.\n"
    };
    s
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn paths_under_the_runs_folder_are_written_relative_to_it() {
        let dir = tempfile::tempdir().unwrap();
        let run = dir.path().join("runs/aap_s0");
        std::fs::create_dir_all(&run).unwrap();
        assert_eq!(
            portable_under(&run, Some(dir.path())),
            "$AAP_RUNS/runs/aap_s0"
        );
        let elsewhere = tempfile::tempdir().unwrap();
        assert_eq!(
            portable_under(&run, Some(elsewhere.path())),
            run.display().to_string()
        );
        assert_eq!(portable_under(&run, None), run.display().to_string());
    }

    #[test]
    fn the_success_rule_is_the_tasks() {
        use train::models::{FrameEncoder, GoalKind, ModelConfig};
        let task = render::tasks::TaskConfig::default();
        let pointnav = ModelConfig::default();
        assert_eq!(
            success_words(&pointnav, &task),
            "PointNav success within 0.2 m"
        );
        let mut objectnav = ModelConfig {
            goal: GoalKind::ObjectNav { categories: 12 },
            ..ModelConfig::default()
        };
        let words = success_words(&objectnav, &task);
        assert!(
            words.contains("ObjectNav") && words.contains("within 1 m"),
            "{words}"
        );
        assert!(!words.contains("gate"), "{words}");
        objectnav.end_gate = true;
        objectnav.frame_encoder = FrameEncoder::Pretrained {
            features: 8,
            frozen: true,
            detector_cells: 5,
            near_cell: true,
        };
        assert!(success_words(&objectnav, &task).contains("end_gate"));
    }

    #[test]
    fn drift_words_name_what_the_split_changes() {
        assert_eq!(
            drift_words((0.0, 0.0), (-45.0, -45.0), 0),
            "d_m +0.00 m, d_r -45°"
        );
        assert_eq!(
            drift_words((0.1, 0.1), (-15.0, 15.0), 0b101),
            "actions 0,2 disabled; d_m +0.10 m, d_r -15…+15°"
        );
    }
}
