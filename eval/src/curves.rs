//! `aap plot RUN...`: training curves from the runs' `metrics.jsonl`, one
//! line per run, against environment steps, as PNG and SVG.

use crate::plots::{line_chart, Series};
use anyhow::{bail, Context, Result};
use std::path::{Path, PathBuf};
use train::ppo::UpdateLog;

/// (file stem, title, y label, the value of one update).
type Curve = (
    &'static str,
    &'static str,
    &'static str,
    fn(&UpdateLog) -> Option<f32>,
);

const CURVES: [Curve; 12] = [
    (
        "success_rate",
        "Success rate (last 100 episodes)",
        "SR",
        |l| l.success_rate,
    ),
    ("spl", "SPL (last 100 episodes)", "SPL", |l| l.spl),
    ("episode_reward", "Episode reward", "reward", |l| {
        l.episode_reward
    }),
    ("episode_length", "Episode length", "steps", |l| {
        l.episode_length
    }),
    ("policy_loss", "Policy loss", "loss", |l| {
        Some(l.policy_loss)
    }),
    ("value_loss", "Value loss", "loss", |l| Some(l.value_loss)),
    ("entropy", "Policy entropy", "nats", |l| Some(l.entropy)),
    ("forward_loss", "Forward loss", "MSE (scaled Δs)", |l| {
        l.forward_loss
    }),
    ("approx_kl", "Approximate KL", "KL", |l| Some(l.approx_kl)),
    (
        "model_loss",
        "Model-specific loss (RMA stage 2: latent MSE)",
        "loss",
        |l| l.model_loss,
    ),
    (
        "imitation_loss",
        "Imitation loss (cross-entropy to the expert's action)",
        "nats",
        |l| l.imitation_loss,
    ),
    (
        "imitation_gain",
        "Imitation beyond the expert's action frequencies (entropy − cross-entropy)",
        "nats",
        |l| Some(l.expert_entropy? - l.imitation_loss?),
    ),
];

pub fn read_log(run: &Path) -> Result<Vec<UpdateLog>> {
    let p = train::run_dir::RunDir::new(run).metrics();
    let text = std::fs::read_to_string(&p).with_context(|| format!("reading {}", p.display()))?;
    text.lines()
        .enumerate()
        .map(|(i, l)| {
            serde_json::from_str(l).with_context(|| format!("{} line {}", p.display(), i + 1))
        })
        .collect()
}

/// Writes `out/<curve>.png|svg` for every curve some run has; returns the files.
pub fn plot_runs(runs: &[PathBuf], out: &Path) -> Result<Vec<PathBuf>> {
    if runs.is_empty() {
        bail!("no runs to plot");
    }
    let logs = runs
        .iter()
        .map(|r| Ok((label(r), read_log(r)?)))
        .collect::<Result<Vec<_>>>()?;
    std::fs::create_dir_all(out).with_context(|| format!("creating {}", out.display()))?;
    let mut written = Vec::new();
    for (stem, title, y, get) in CURVES {
        let series: Vec<Series> = logs
            .iter()
            .map(|(name, log)| Series {
                label: name.clone(),
                points: log
                    .iter()
                    .filter_map(|l| get(l).map(|v| (l.env_steps as f64, v as f64, 0.0)))
                    .collect(),
            })
            .filter(|s| !s.points.is_empty())
            .collect();
        if series.is_empty() {
            continue;
        }
        let range = (stem == "success_rate" || stem == "spl").then_some((0.0, 1.0));
        let plot = line_chart(title, "environment steps", y, &series, range)?;
        for (ext, bytes) in [("png", plot.png.as_slice()), ("svg", plot.svg.as_bytes())] {
            let p = out.join(format!("{stem}.{ext}"));
            std::fs::write(&p, bytes).with_context(|| format!("writing {}", p.display()))?;
            written.push(p);
        }
    }
    Ok(written)
}

/// A run's legend label: its folder name.
fn label(run: &Path) -> String {
    run.file_name().map_or_else(
        || run.display().to_string(),
        |n| n.to_string_lossy().into_owned(),
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn plots_every_curve_a_run_has_and_names_a_broken_log() {
        let dir = tempfile::tempdir().unwrap();
        let run = dir.path().join("run_a");
        std::fs::create_dir_all(&run).unwrap();
        let line = |u: u64, sr: Option<f32>| UpdateLog {
            update: u,
            env_steps: u * 100,
            steps_per_second: 1.0,
            rollout_seconds: 0.0,
            learn_seconds: 0.0,
            success_rate: sr,
            spl: None,
            episode_reward: sr,
            episode_length: sr,
            episodes: u,
            policy_loss: 0.1,
            value_loss: 0.2,
            entropy: 1.0,
            forward_loss: None,
            model_loss: None,
            imitation_loss: None,
            imitation_coef: None,
            expert_entropy: None,
            approx_kl: 0.01,
            clip_fraction: 0.1,
            grad_norm: 0.5,
            lr: 1e-3,
        };
        let text: String = [line(1, None), line(2, Some(0.5)), line(3, Some(0.9))]
            .iter()
            .map(|l| serde_json::to_string(l).unwrap() + "\n")
            .collect();
        std::fs::write(run.join("metrics.jsonl"), text).unwrap();
        let files = plot_runs(std::slice::from_ref(&run), &dir.path().join("plots")).unwrap();
        let names: Vec<String> = files
            .iter()
            .map(|p| p.file_name().unwrap().to_string_lossy().into_owned())
            .collect();
        assert!(names.contains(&"success_rate.png".to_string()));
        assert!(names.contains(&"entropy.svg".to_string()));
        // No run logged SPL or a forward loss: no empty plots for them.
        assert!(!names
            .iter()
            .any(|n| n.starts_with("spl.") || n.starts_with("forward_loss.")));
        let svg = std::fs::read_to_string(dir.path().join("plots/success_rate.svg")).unwrap();
        assert!(svg.contains("run_a"), "legend names the run");
        std::fs::write(run.join("metrics.jsonl"), "{not json\n").unwrap();
        let err = plot_runs(&[run], &dir.path().join("p2")).unwrap_err();
        assert!(
            format!("{err:#}").contains("metrics.jsonl line 1"),
            "{err:#}"
        );
    }
}
