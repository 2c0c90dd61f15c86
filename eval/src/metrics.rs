//! Per-episode records and their aggregation: per split (SR, OSR, steps
//! at goal and the share that left it, SPL, soft-SPL, length, reward,
//! final distance, ADR, DAU) and across checkpoints (mean ± std, as the
//! paper reports over 3 training seeds).

use render::envs::particle::EpisodeSummary;
use render::tasks::EpisodeMetrics;
use serde::{Deserialize, Serialize};

/// What one evaluated episode scored (one row of the per-episode log).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct EpisodeRecord {
    /// The spec's id (particle: the episode's index in its split).
    pub id: u64,
    pub success: bool,
    /// Navigation: `End` would have succeeded at some step (None in the
    /// particle environment, where reaching the target ends the episode;
    /// absent in results written before it was recorded).
    #[serde(default)]
    pub oracle_success: Option<bool>,
    /// Navigation: steps taken before `End` would first have succeeded
    /// (None also when it never would have).
    #[serde(default)]
    pub first_reached: Option<u32>,
    /// Navigation: actions other than `End` chosen where `End` would have
    /// succeeded, and how many of them left the success zone.
    #[serde(default)]
    pub steps_at_goal: Option<u32>,
    #[serde(default)]
    pub left_goal: Option<u32>,
    /// None in the particle environment (it has no shortest paths).
    pub spl: Option<f32>,
    /// Clamped at 0 as Habitat does (the reference code does not clamp).
    pub soft_spl: Option<f32>,
    pub episode_length: u32,
    pub total_reward: f32,
    /// Distance to the target at the end (navigation: geodesic, metres).
    pub final_distance: f32,
    pub path_length: Option<f32>,
    pub collisions: Option<u32>,
    /// Steps spent on disabled actions; None when the episode disables none.
    pub disabled_uses: Option<u32>,
    /// Most uses of any single disabled action; None when none is disabled.
    pub max_disabled_uses: Option<u32>,
    /// Navigation: the spec's scene file (absent in the particle
    /// environment and in results written before it was recorded).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub scene: Option<String>,
}

impl EpisodeRecord {
    /// A navigation episode's record; `has_disabled`: its spec disables
    /// actions; `scene`: its spec's scene file.
    pub fn from_nav(m: &EpisodeMetrics, has_disabled: bool, scene: &str) -> EpisodeRecord {
        EpisodeRecord {
            id: m.id,
            success: m.success,
            oracle_success: Some(m.oracle_success),
            first_reached: m.first_reached,
            steps_at_goal: Some(m.steps_at_goal),
            left_goal: Some(m.left_goal),
            spl: Some(m.spl),
            soft_spl: Some(m.soft_spl),
            episode_length: m.episode_length,
            total_reward: m.total_reward,
            final_distance: m.final_distance,
            path_length: Some(m.path_length),
            collisions: Some(m.collisions),
            disabled_uses: has_disabled.then_some(m.disabled_uses),
            max_disabled_uses: has_disabled.then_some(m.max_disabled_uses),
            scene: Some(scene.to_string()),
        }
    }

    pub fn from_particle(id: u64, s: &EpisodeSummary) -> EpisodeRecord {
        EpisodeRecord {
            id,
            success: s.success,
            oracle_success: None,
            first_reached: None,
            steps_at_goal: None,
            left_goal: None,
            spl: None,
            soft_spl: None,
            episode_length: s.steps,
            total_reward: s.total_reward,
            final_distance: s.final_distance,
            path_length: None,
            collisions: None,
            disabled_uses: None,
            max_disabled_uses: None,
            scene: None,
        }
    }
}

/// The metrics of one split for one checkpoint. Rates are fractions in
/// [0, 1] (tables show percent). Optional metrics are None where the
/// split's episodes do not define them.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct SplitMetrics {
    pub episodes: usize,
    pub sr: f64,
    /// Oracle success rate: the share of episodes that reached the goal at
    /// some step, stopped there or not (OSR - SR: failures to stop).
    #[serde(default)]
    pub osr: Option<f64>,
    /// Actions other than `End` taken at the goal, per episode that reached
    /// it: how long agents linger before stopping (None: none reached it).
    #[serde(default)]
    pub steps_at_goal: Option<f64>,
    /// Share of those actions that left the success zone (None: none taken).
    #[serde(default)]
    pub left_goal: Option<f64>,
    pub spl: Option<f64>,
    /// Mean clamped soft-SPL.
    pub soft_spl: Option<f64>,
    pub episode_length: f64,
    pub reward: f64,
    pub final_distance: f64,
    /// Share of episodes in which no disabled action is used more than once.
    pub adr: Option<f64>,
    /// Uses of disabled actions, averaged over episodes.
    pub dau: Option<f64>,
}

/// Metric names in table order, with a column title.
pub const METRICS: [(&str, &str); 11] = [
    ("sr", "SR %"),
    ("osr", "OSR %"),
    ("steps_at_goal", "steps at goal"),
    ("left_goal", "left goal %"),
    ("spl", "SPL %"),
    ("soft_spl", "soft-SPL % (clamped)"),
    ("episode_length", "length"),
    ("reward", "reward"),
    ("final_distance", "final dist."),
    ("adr", "ADR %"),
    ("dau", "DAU"),
];

/// Whether a metric is a rate shown in percent.
pub fn is_percent(metric: &str) -> bool {
    matches!(
        metric,
        "sr" | "osr" | "left_goal" | "spl" | "soft_spl" | "adr"
    )
}

fn mean(v: impl Iterator<Item = f64>) -> Option<f64> {
    let (s, n) = v.fold((0.0, 0usize), |(s, n), x| (s + x, n + 1));
    (n > 0).then(|| s / n as f64)
}

impl SplitMetrics {
    /// Aggregates episode records. ADR and DAU are over the episodes that
    /// disable actions (None when there are none); SPL and soft-SPL over
    /// the episodes that define them.
    pub fn from_records(r: &[EpisodeRecord]) -> SplitMetrics {
        let all = |f: fn(&EpisodeRecord) -> f64| mean(r.iter().map(f)).unwrap_or(0.0);
        let disabled: Vec<(u32, u32)> = r
            .iter()
            .filter_map(|e| Some((e.disabled_uses?, e.max_disabled_uses?)))
            .collect();
        // Per episode that reached the goal: (steps at goal, of which left).
        let at_goal: Vec<(u32, u32)> = r
            .iter()
            .filter(|e| e.first_reached.is_some())
            .filter_map(|e| Some((e.steps_at_goal?, e.left_goal?)))
            .collect();
        let (steps, left) = at_goal
            .iter()
            .fold((0, 0), |(s, l), &(a, b)| (s + a, l + b));
        SplitMetrics {
            episodes: r.len(),
            sr: all(|e| e.success as u8 as f64),
            osr: mean(
                r.iter()
                    .filter_map(|e| e.oracle_success.map(|o| o as u8 as f64)),
            ),
            steps_at_goal: mean(at_goal.iter().map(|&(s, _)| s as f64)),
            left_goal: (steps > 0).then(|| left as f64 / steps as f64),
            spl: mean(r.iter().filter_map(|e| e.spl.map(f64::from))),
            soft_spl: mean(r.iter().filter_map(|e| e.soft_spl.map(f64::from))),
            episode_length: all(|e| e.episode_length as f64),
            reward: all(|e| e.total_reward as f64),
            final_distance: all(|e| e.final_distance as f64),
            adr: mean(disabled.iter().map(|&(_, m)| (m <= 1) as u8 as f64)),
            dau: mean(disabled.iter().map(|&(u, _)| u as f64)),
        }
    }

    /// A metric by its name in [`METRICS`].
    pub fn get(&self, metric: &str) -> Option<f64> {
        match metric {
            "sr" => Some(self.sr),
            "osr" => self.osr,
            "steps_at_goal" => self.steps_at_goal,
            "left_goal" => self.left_goal,
            "spl" => self.spl,
            "soft_spl" => self.soft_spl,
            "episode_length" => Some(self.episode_length),
            "reward" => Some(self.reward),
            "final_distance" => Some(self.final_distance),
            "adr" => self.adr,
            "dau" => self.dau,
            _ => None,
        }
    }
}

/// Mean and sample standard deviation (n - 1; 0 for a single value).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct MeanStd {
    pub mean: f64,
    pub std: f64,
    pub n: usize,
}

impl MeanStd {
    pub fn of(v: &[f64]) -> Option<MeanStd> {
        let n = v.len();
        let m = mean(v.iter().copied())?;
        let var = if n > 1 {
            v.iter().map(|x| (x - m).powi(2)).sum::<f64>() / (n - 1) as f64
        } else {
            0.0
        };
        Some(MeanStd {
            mean: m,
            std: var.sqrt(),
            n,
        })
    }

    /// "96.0 ± 1.1" (percent metrics scaled by 100).
    pub fn show(&self, percent: bool) -> String {
        self.show_with(percent, 1)
    }

    /// As `show` with `decimals` digits.
    pub fn show_with(&self, percent: bool, decimals: usize) -> String {
        let k = if percent { 100.0 } else { 1.0 };
        if self.n > 1 {
            format!("{:.d$} ± {:.d$}", self.mean * k, self.std * k, d = decimals)
        } else {
            format!("{:.d$}", self.mean * k, d = decimals)
        }
    }

    /// How `metric` is shown in tables: percent for rates, metres to 2 decimals.
    pub fn show_metric(&self, metric: &str) -> String {
        let decimals = if metric == "final_distance" { 2 } else { 1 };
        self.show_with(is_percent(metric), decimals)
    }
}

/// One split's metrics across checkpoints (e.g. 3 training seeds).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct AggregateMetrics {
    pub checkpoints: usize,
    pub sr: MeanStd,
    #[serde(default)]
    pub osr: Option<MeanStd>,
    #[serde(default)]
    pub steps_at_goal: Option<MeanStd>,
    #[serde(default)]
    pub left_goal: Option<MeanStd>,
    pub spl: Option<MeanStd>,
    pub soft_spl: Option<MeanStd>,
    pub episode_length: MeanStd,
    pub reward: MeanStd,
    pub final_distance: MeanStd,
    pub adr: Option<MeanStd>,
    pub dau: Option<MeanStd>,
}

impl AggregateMetrics {
    /// Mean ± std of each metric over `runs` (one per checkpoint; at least one).
    /// A metric is present if every run defines it.
    pub fn across(runs: &[SplitMetrics]) -> AggregateMetrics {
        assert!(!runs.is_empty(), "aggregating zero checkpoints");
        let of = |name: &str| -> Option<MeanStd> {
            let v: Option<Vec<f64>> = runs.iter().map(|r| r.get(name)).collect();
            MeanStd::of(&v?)
        };
        let req = |name: &str| of(name).expect("always defined");
        AggregateMetrics {
            checkpoints: runs.len(),
            sr: req("sr"),
            osr: of("osr"),
            steps_at_goal: of("steps_at_goal"),
            left_goal: of("left_goal"),
            spl: of("spl"),
            soft_spl: of("soft_spl"),
            episode_length: req("episode_length"),
            reward: req("reward"),
            final_distance: req("final_distance"),
            adr: of("adr"),
            dau: of("dau"),
        }
    }

    pub fn get(&self, metric: &str) -> Option<MeanStd> {
        match metric {
            "sr" => Some(self.sr),
            "osr" => self.osr,
            "steps_at_goal" => self.steps_at_goal,
            "left_goal" => self.left_goal,
            "spl" => self.spl,
            "soft_spl" => self.soft_spl,
            "episode_length" => Some(self.episode_length),
            "reward" => Some(self.reward),
            "final_distance" => Some(self.final_distance),
            "adr" => self.adr,
            "dau" => self.dau,
            _ => None,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn nav(id: u64, success: bool, spl: f32, len: u32, uses: u32, max_uses: u32) -> EpisodeRecord {
        EpisodeRecord::from_nav(
            &EpisodeMetrics {
                id,
                success,
                // Episode 3 reaches the goal but never stops there.
                oracle_success: success || id == 3,
                // Steps at goal (of which left): 1 (0), 9 (2), -, 39 (4).
                first_reached: [Some(38), Some(50), None, Some(60)]
                    .get(id as usize)
                    .copied()
                    .flatten(),
                steps_at_goal: [1, 9, 0, 39].get(id as usize).copied().unwrap_or(0),
                left_goal: [0, 2, 0, 4].get(id as usize).copied().unwrap_or(0),
                spl,
                soft_spl: spl / 2.0,
                path_length: 5.0,
                shortest_path: 4.0,
                episode_length: len,
                total_reward: if success { 10.0 } else { -1.0 },
                final_distance: if success { 0.1 } else { 3.0 },
                disabled_uses: uses,
                max_disabled_uses: max_uses,
                collisions: 0,
            },
            true,
            "house.glb",
        )
    }

    #[test]
    fn split_metrics_match_hand_computed_values() {
        // Four episodes of a disabled-action split.
        let r = vec![
            nav(0, true, 0.8, 40, 0, 0),   // no disabled use: counts for ADR
            nav(1, true, 0.6, 60, 1, 1),   // one use: still counts
            nav(2, false, 0.0, 500, 7, 4), // 4 uses of one action: does not
            nav(3, false, 0.0, 100, 2, 1), // two actions once each: counts
        ];
        let m = SplitMetrics::from_records(&r);
        assert_eq!(m.episodes, 4);
        assert!((m.sr - 0.5).abs() < 1e-12);
        assert!((m.osr.unwrap() - 0.75).abs() < 1e-12);
        // Over the three episodes that reached the goal.
        assert!((m.steps_at_goal.unwrap() - 49.0 / 3.0).abs() < 1e-12);
        assert!((m.left_goal.unwrap() - 6.0 / 49.0).abs() < 1e-12);
        assert!((m.spl.unwrap() - 0.35).abs() < 1e-6);
        assert!((m.soft_spl.unwrap() - 0.175).abs() < 1e-6);
        assert!((m.episode_length - 175.0).abs() < 1e-12);
        assert!((m.reward - 4.5).abs() < 1e-6);
        assert!((m.final_distance - 1.55).abs() < 1e-6);
        assert!((m.adr.unwrap() - 0.75).abs() < 1e-12);
        assert!((m.dau.unwrap() - 2.5).abs() < 1e-12);
    }

    #[test]
    fn splits_without_disabled_actions_or_paths_omit_those_metrics() {
        let mut a = nav(0, true, 1.0, 10, 0, 0);
        a.disabled_uses = None;
        a.max_disabled_uses = None;
        let m = SplitMetrics::from_records(&[a]);
        assert_eq!((m.adr, m.dau), (None, None));
        let p = EpisodeRecord::from_particle(
            3,
            &EpisodeSummary {
                success: false,
                steps: 100,
                total_reward: 0.5,
                final_distance: 0.7,
            },
        );
        let m = SplitMetrics::from_records(&[p]);
        assert_eq!((m.spl, m.soft_spl, m.osr, m.sr), (None, None, None, 0.0));
        assert_eq!((m.steps_at_goal, m.left_goal), (None, None));
        assert_eq!(m.episode_length, 100.0);
    }

    #[test]
    fn across_checkpoints_is_mean_and_sample_std() {
        let runs: Vec<SplitMetrics> = [0.9, 0.96, 0.99]
            .iter()
            .map(|&sr| SplitMetrics {
                episodes: 100,
                sr,
                osr: None,
                steps_at_goal: None,
                left_goal: None,
                spl: Some(sr / 2.0),
                soft_spl: None,
                episode_length: 50.0,
                reward: 1.0,
                final_distance: 0.2,
                adr: None,
                dau: None,
            })
            .collect();
        let a = AggregateMetrics::across(&runs);
        assert_eq!(a.checkpoints, 3);
        assert!((a.sr.mean - 0.95).abs() < 1e-12);
        // Sample std of (0.9, 0.96, 0.99): sqrt((0.0025 + 0.0001 + 0.0016) / 2).
        assert!((a.sr.std - 0.0021f64.sqrt()).abs() < 1e-12);
        assert_eq!(a.sr.show(true), "95.0 ± 4.6");
        assert!((a.spl.unwrap().mean - 0.475).abs() < 1e-12);
        assert_eq!(a.soft_spl, None);
        assert_eq!(a.episode_length.std, 0.0);
        assert_eq!(MeanStd::of(&[0.5]).unwrap().show(true), "50.0");
    }
}
