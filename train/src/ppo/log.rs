//! What a training run writes as it goes: one `UpdateLog` per update to
//! `metrics.jsonl`, `metrics.csv` and TensorBoard's event file, and the
//! recent-episode window, all cut back to the checkpoint on resume.

use super::envs::EpisodeStats;
use anyhow::{bail, Context, Result};
use serde::{Deserialize, Serialize};
use std::collections::VecDeque;
use std::io::Write;
use std::path::Path;

/// Episodes the logged SR/SPL/reward/length average over.
pub const WINDOW: usize = 100;

/// One line of `metrics.jsonl` (and a row of `metrics.csv`).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct UpdateLog {
    pub update: u64,
    pub env_steps: u64,
    pub steps_per_second: f64,
    /// Wall time of this update's rollout and of its learning epochs.
    pub rollout_seconds: f64,
    pub learn_seconds: f64,
    /// Over the last 100 finished episodes (NaN-free: null before any).
    pub success_rate: Option<f32>,
    pub spl: Option<f32>,
    pub episode_reward: Option<f32>,
    pub episode_length: Option<f32>,
    pub episodes: u64,
    pub policy_loss: f32,
    pub value_loss: f32,
    pub entropy: f32,
    pub forward_loss: Option<f32>,
    /// A model's own loss (RMA stage 2's latent regression).
    #[serde(default)]
    pub model_loss: Option<f32>,
    /// The imitation term and its β this update (where imitation is on).
    #[serde(default)]
    pub imitation_loss: Option<f32>,
    #[serde(default)]
    pub imitation_coef: Option<f32>,
    /// Entropy of the expert's actions over this update's rollout: the
    /// cross-entropy of the best policy that ignores the state, so an
    /// `imitation_loss` below it is imitation of the state, not of the
    /// action frequencies.
    #[serde(default)]
    pub expert_entropy: Option<f32>,
    pub approx_kl: f32,
    pub clip_fraction: f32,
    pub grad_norm: f32,
    pub lr: f64,
}

/// Means of the minibatch losses of one update.
#[derive(Default)]
pub struct Accum {
    n: f32,
    sums: [f32; 6],
    fwd: bool,
    extra: bool,
    imitation: Option<f32>,
    kl: f32,
    clip: f32,
    norm: f32,
}

impl Accum {
    /// One minibatch's losses; `beta` is the imitation β it was weighted by.
    pub fn add(&mut self, mb: &super::loss::MinibatchLoss, beta: f32, norm: f64) {
        self.extra |= mb.extra;
        self.fwd |= mb.forward;
        if mb.imitation {
            self.imitation = Some(beta);
        }
        self.n += 1.0;
        for (i, (_, v)) in mb.scalars.iter().enumerate() {
            self.sums[i] += v;
        }
        self.kl += mb.ppo.approx_kl;
        self.clip += mb.ppo.clip_fraction;
        self.norm += norm as f32;
    }

    pub fn log(
        &self,
        update: u64,
        env_steps: u64,
        sps: f64,
        recent: &VecDeque<EpisodeStats>,
        episodes: u64,
        lr: f64,
    ) -> UpdateLog {
        let n = self.n.max(1.0);
        let mean = |f: &dyn Fn(&EpisodeStats) -> Option<f32>| -> Option<f32> {
            let v: Vec<f32> = recent.iter().filter_map(f).collect();
            (!v.is_empty()).then(|| v.iter().sum::<f32>() / v.len() as f32)
        };
        UpdateLog {
            update,
            env_steps,
            steps_per_second: sps,
            rollout_seconds: 0.0,
            learn_seconds: 0.0,
            success_rate: mean(&|e| Some(e.success as u8 as f32)),
            spl: mean(&|e| e.spl),
            episode_reward: mean(&|e| Some(e.reward)),
            episode_length: mean(&|e| Some(e.length as f32)),
            episodes,
            policy_loss: self.sums[0] / n,
            value_loss: self.sums[1] / n,
            entropy: self.sums[2] / n,
            forward_loss: self.fwd.then(|| self.sums[3] / n),
            model_loss: self.extra.then(|| self.sums[4] / n),
            imitation_loss: self.imitation.map(|_| self.sums[5] / n),
            imitation_coef: self.imitation,
            expert_entropy: None,
            approx_kl: self.kl / n,
            clip_fraction: self.clip / n,
            grad_norm: self.norm / n,
            lr,
        }
    }
}

/// Entropy in nats of the frequencies of `actions` (`UpdateLog::expert_entropy`).
pub fn marginal_entropy(actions: &[u32]) -> f32 {
    let mut counts = std::collections::BTreeMap::new();
    for &a in actions {
        *counts.entry(a).or_insert(0usize) += 1;
    }
    let n = actions.len() as f64;
    counts
        .values()
        .map(|&c| {
            let p = c as f64 / n;
            -p * p.ln()
        })
        .sum::<f64>() as f32
}

fn append(p: &Path) -> Result<std::fs::File> {
    std::fs::OpenOptions::new()
        .append(true)
        .open(p)
        .with_context(|| format!("opening {}", p.display()))
}

/// `metrics.jsonl` (the record) and `metrics.csv`. On resume both are cut
/// back to the checkpoint's update, so a resumed run's files equal an
/// uninterrupted run's (timings aside); the recent-episode window is kept
/// in `episodes.jsonl` for the same reason.
pub struct MetricsFiles {
    jsonl: std::fs::File,
    events: crate::tensorboard::EventWriter,
    /// Rollout and learning seconds of the logged updates: the events'
    /// wall times (see `tensorboard`).
    seconds: f64,
    csv: csv::Writer<std::fs::File>,
    window: std::fs::File,
    pub recent_episodes: VecDeque<EpisodeStats>,
    pub episodes: u64,
}

#[derive(Serialize, Deserialize)]
struct WindowLine {
    update: u64,
    episodes: u64,
    recent: Vec<EpisodeStats>,
}

impl MetricsFiles {
    pub fn open(out: &Path, keep_until: u64) -> Result<MetricsFiles> {
        let jp = crate::run_dir::RunDir::new(out).metrics();
        let wp = out.join("window.jsonl");
        // Read tolerantly (a torn last line from a kill is dropped), cut back
        // to the checkpoint, rewritten atomically, then appended to.
        let mut kept: Vec<UpdateLog> = crate::jsonl::read_records(&jp)?;
        kept.retain(|l| l.update <= keep_until);
        let mut kept_w: Vec<WindowLine> = crate::jsonl::read_records(&wp)?;
        kept_w.retain(|w| w.update <= keep_until);
        if keep_until > 0 && kept_w.last().map(|w| w.update) != Some(keep_until) {
            bail!(
                "{}: no record of update {keep_until}; the run's files do not match its checkpoint",
                wp.display()
            );
        }
        crate::jsonl::write_records(&jp, &kept)?;
        crate::jsonl::write_records(&wp, &kept_w)?;
        let cp = crate::run_dir::RunDir::new(out).metrics_csv();
        let csv = if kept.is_empty() {
            csv::Writer::from_path(&cp)?
        } else {
            render::atomic::write_atomic_with(&cp, |tmp| {
                let mut w = csv::Writer::from_path(tmp)?;
                for l in &kept {
                    w.serialize(l)?;
                }
                Ok(w.flush()?)
            })?;
            csv::WriterBuilder::new()
                .has_headers(false)
                .from_writer(append(&cp)?)
        };
        let mut seconds = 0.0;
        let points: Vec<_> = kept
            .iter()
            .map(|l| point(l, &mut seconds))
            .collect::<Result<_>>()?;
        let events = crate::tensorboard::EventWriter::rewrite(out, &points)?;
        let (jsonl, wf) = (append(&jp)?, append(&wp)?);
        let window = kept_w.pop();
        let (recent, episodes) =
            window.map_or((VecDeque::new(), 0), |w| (w.recent.into(), w.episodes));
        Ok(MetricsFiles {
            jsonl,
            events,
            seconds,
            csv,
            window: wf,
            recent_episodes: recent,
            episodes,
        })
    }

    pub fn append(
        &mut self,
        l: &UpdateLog,
        recent: &VecDeque<EpisodeStats>,
        episodes: u64,
    ) -> Result<()> {
        writeln!(self.jsonl, "{}", serde_json::to_string(l)?)?;
        self.events.append(&point(l, &mut self.seconds)?)?;
        self.csv.serialize(l)?;
        self.csv.flush()?;
        let w = WindowLine {
            update: l.update,
            episodes,
            recent: recent.iter().copied().collect(),
        };
        writeln!(self.window, "{}", serde_json::to_string(&w)?)?;
        Ok(())
    }
}

/// An update's TensorBoard point: every number of its log line under
/// `train/`, at its env steps.
fn point(l: &UpdateLog, seconds: &mut f64) -> Result<crate::tensorboard::Point> {
    *seconds += l.rollout_seconds + l.learn_seconds;
    let mut scalars = Vec::new();
    crate::tensorboard::scalars("train", &serde_json::to_value(l)?, &mut scalars);
    Ok(crate::tensorboard::Point {
        step: l.env_steps,
        seconds: *seconds,
        scalars,
    })
}

#[cfg(test)]
mod tests {
    use super::marginal_entropy;

    #[test]
    fn marginal_entropy_is_zero_for_one_action_and_ln_k_for_k_equal_ones() {
        assert_eq!(marginal_entropy(&[3, 3, 3]), 0.0);
        assert!((marginal_entropy(&[0, 1, 2, 3, 0, 1, 2, 3]) - 4f32.ln()).abs() < 1e-6);
        // 3/4, 1/4.
        let want = -(0.75f32 * 0.75f32.ln() + 0.25 * 0.25f32.ln());
        assert!((marginal_entropy(&[5, 5, 9, 5]) - want).abs() < 1e-6);
    }
}
