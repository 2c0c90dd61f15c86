//! Splits pooled by drift size. With 20 episodes a split, one split's SR
//! has a binomial standard error near ±10 points, too wide to show a drift
//! effect; pooling the episodes of every split in one drift range (and of
//! every checkpoint) narrows it. `results.md` ends with this table.

use crate::metrics::{EpisodeRecord, MeanStd, SplitMetrics};
use crate::results::{EvalResults, SplitResult};
use std::collections::BTreeMap;

/// A drift range; splits are sorted into the first that fits.
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord)]
pub enum DriftGroup {
    /// |d_m| ≤ 0.05 m and |d_r| ≤ 15°: the visual training range.
    Small,
    MoveMid,
    MoveLarge,
    TurnMid,
    TurnLarge,
    /// Both a movement and a rotation drift beyond the small range.
    Both,
    /// The drift changes partway through the episodes.
    Changes,
    /// Older results that do not say how a split's drifts vary.
    Varies,
    Disabled,
}

impl DriftGroup {
    pub fn of(split: &SplitResult) -> DriftGroup {
        if split.disabled != 0 {
            return DriftGroup::Disabled;
        }
        if split.drift_changes {
            return DriftGroup::Changes;
        }
        // Episodes that draw their own drifts go by the largest; the particle
        // env has no movement drift, so `None` there means 0.
        let (m, r) = match (split.drift_m, split.drift_r, split.drift_extent) {
            (_, _, Some([m, r])) => (m, r),
            (None, None, None) => return DriftGroup::Varies,
            (m, r, None) => (m.unwrap_or(0.0).abs(), r.unwrap_or(0.0).abs()),
        };
        // Split drifts are written as decimals (0.05): compare with slack.
        let small_m = m <= 0.05 + 1e-4;
        let small_r = r <= 15.0 + 1e-3;
        match (small_m, small_r) {
            (true, true) => DriftGroup::Small,
            (false, true) if m <= 0.2 + 1e-4 => DriftGroup::MoveMid,
            (false, true) => DriftGroup::MoveLarge,
            (true, false) if r <= 45.0 + 1e-3 => DriftGroup::TurnMid,
            (true, false) => DriftGroup::TurnLarge,
            (false, false) => DriftGroup::Both,
        }
    }

    /// Table labels (no `|`: they go in markdown cells).
    pub fn label(self) -> &'static str {
        match self {
            DriftGroup::Small => "d_m within ±0.05 m, d_r within ±15°",
            DriftGroup::MoveMid => "d_m ±0.05–0.2 m",
            DriftGroup::MoveLarge => "d_m beyond ±0.2 m",
            DriftGroup::TurnMid => "d_r ±15–45°",
            DriftGroup::TurnLarge => "d_r beyond ±45°",
            DriftGroup::Both => "movement and rotation drift",
            DriftGroup::Changes => "drift changes within the episode",
            DriftGroup::Varies => "drift drawn per episode or changing (older results)",
            DriftGroup::Disabled => "actions disabled",
        }
    }
}

/// One drift range's episodes, all checkpoints together.
#[derive(Clone, Debug, PartialEq)]
pub struct PooledGroup {
    pub group: DriftGroup,
    pub splits: Vec<String>,
    /// The split metrics of the pooled episodes.
    pub metrics: SplitMetrics,
    /// sqrt(p (1 − p) / n) over the pooled episodes: the spread of the
    /// episodes, not of the seeds.
    pub sr_se: f64,
    /// SR of the pooled episodes of each checkpoint (seed): the spread
    /// across seeds that the paper's mean ± std reports.
    pub checkpoint_sr: Vec<f64>,
}

/// The splits of `results` pooled by drift range, in `DriftGroup` order.
pub fn pooled(results: &EvalResults) -> Vec<PooledGroup> {
    let mut by_group: BTreeMap<DriftGroup, Vec<&SplitResult>> = BTreeMap::new();
    for split in &results.splits {
        by_group
            .entry(DriftGroup::of(split))
            .or_default()
            .push(split);
    }
    by_group
        .into_iter()
        .map(|(group, splits)| {
            let records: Vec<EpisodeRecord> = splits
                .iter()
                .flat_map(|s| s.episodes.iter().flatten().cloned())
                .collect();
            let metrics = SplitMetrics::from_records(&records);
            let p = metrics.sr;
            let checkpoints = splits.iter().map(|s| s.episodes.len()).max().unwrap_or(0);
            let checkpoint_sr = (0..checkpoints)
                .map(|k| {
                    let mine: Vec<EpisodeRecord> = splits
                        .iter()
                        .filter_map(|s| s.episodes.get(k))
                        .flatten()
                        .cloned()
                        .collect();
                    SplitMetrics::from_records(&mine).sr
                })
                .collect();
            PooledGroup {
                group,
                splits: splits.iter().map(|s| s.name.clone()).collect(),
                sr_se: (p * (1.0 - p) / records.len().max(1) as f64).sqrt(),
                metrics,
                checkpoint_sr,
            }
        })
        .collect()
}

/// The pooled table as markdown.
pub fn pooled_markdown(groups: &[PooledGroup]) -> String {
    let mut s = String::from(
        "## Pooled by drift size\n\nEvery episode of every split in a range and of every \
         checkpoint; ± is the binomial standard error of those episodes, not a spread across \
         seeds. The last column is the SR of each checkpoint's pooled episodes, as mean ± sample \
         std across checkpoints (seeds). OSR: episodes that reached the goal at some step, \
         stopped there or not.\n\n\
         | drift range | splits | episodes | SR % | OSR % | SPL % | ADR % | DAU | SR % across checkpoints |\n\
         |---|---|---|---|---|---|---|---|---|\n",
    );
    let pct = |v: Option<f64>| v.map(|v| format!("{:.1}", 100.0 * v)).unwrap_or("–".into());
    for g in groups {
        let m = &g.metrics;
        s.push_str(&format!(
            "| {} | {} | {} | {:.1} ± {:.1} | {} | {} | {} | {} | {} |\n",
            g.group.label(),
            g.splits.join(", "),
            m.episodes,
            100.0 * m.sr,
            100.0 * g.sr_se,
            pct(m.osr),
            pct(m.spl),
            pct(m.adr),
            m.dau.map(|v| format!("{v:.1}")).unwrap_or("–".into()),
            MeanStd::of(&g.checkpoint_sr).map_or("–".into(), |m| m.show(true)),
        ));
    }
    s
}

#[cfg(test)]
mod tests {
    use super::*;

    fn episode(success: bool, disabled: Option<(u32, u32)>) -> EpisodeRecord {
        EpisodeRecord {
            id: 0,
            success,
            oracle_success: Some(true),
            first_reached: Some(5),
            steps_at_goal: Some(0),
            left_goal: Some(0),
            spl: Some(if success { 0.5 } else { 0.0 }),
            soft_spl: None,
            episode_length: 10,
            total_reward: 0.0,
            final_distance: 0.0,
            path_length: None,
            collisions: None,
            disabled_uses: disabled.map(|d| d.0),
            max_disabled_uses: disabled.map(|d| d.1),
            scene: None,
        }
    }

    /// A split whose checkpoints succeed in `wins[k]` of `n` episodes.
    fn split(
        name: &str,
        m: Option<f32>,
        r: Option<f32>,
        disabled: u16,
        wins: &[usize],
    ) -> SplitResult {
        let n = 4;
        let episodes: Vec<Vec<EpisodeRecord>> = wins
            .iter()
            .map(|&w| {
                (0..n)
                    .map(|i| episode(i < w, (disabled != 0).then_some((i as u32, i as u32))))
                    .collect()
            })
            .collect();
        SplitResult {
            drift_m: m,
            drift_r: r,
            disabled,
            ..SplitResult::from_episodes(name.into(), String::new(), episodes)
        }
    }

    #[test]
    fn splits_fall_into_their_drift_range() {
        let g = |m, r, d| DriftGroup::of(&split("s", m, r, d, &[0]));
        assert_eq!(g(Some(0.05), Some(0.0), 0), DriftGroup::Small);
        assert_eq!(g(Some(-0.05), Some(0.0), 0), DriftGroup::Small);
        assert_eq!(g(Some(0.0), Some(-15.0), 0), DriftGroup::Small);
        assert_eq!(g(Some(-0.1), Some(0.0), 0), DriftGroup::MoveMid);
        assert_eq!(g(Some(0.2), Some(0.0), 0), DriftGroup::MoveMid);
        assert_eq!(g(Some(0.4), Some(0.0), 0), DriftGroup::MoveLarge);
        assert_eq!(g(Some(0.0), Some(45.0), 0), DriftGroup::TurnMid);
        assert_eq!(g(Some(0.0), Some(-90.0), 0), DriftGroup::TurnLarge);
        // Particle splits carry no movement drift.
        assert_eq!(g(None, Some(180.0), 0), DriftGroup::TurnLarge);
        assert_eq!(g(None, Some(0.0), 0), DriftGroup::Small);
        assert_eq!(g(Some(0.1), Some(30.0), 0), DriftGroup::Both);
        assert_eq!(g(None, None, 0), DriftGroup::Varies);
        // Drifts drawn per episode go by the largest of them.
        let drawn = |extent: [f32; 2], changes: bool| {
            let mut s = split("s", None, None, 0, &[0]);
            s.drift_extent = Some(extent);
            s.drift_changes = changes;
            DriftGroup::of(&s)
        };
        assert_eq!(drawn([0.05, 15.0], false), DriftGroup::Small);
        assert_eq!(drawn([0.2, 180.0], false), DriftGroup::Both);
        assert_eq!(drawn([0.05, 15.0], true), DriftGroup::Changes);
        assert_eq!(g(Some(0.2), Some(0.0), 0b110), DriftGroup::Disabled);
    }

    #[test]
    fn pooling_counts_every_episode_of_every_split_and_checkpoint() {
        let results = EvalResults {
            format_version: crate::results::FORMAT_VERSION,
            model: "aap".into(),
            env: crate::results::EnvKind::Nav,
            checkpoints: vec!["a".into(), "b".into()],
            seed: 0,
            camera: None,
            task: None,
            soft_spl_note: String::new(),
            oracle_detector: None,
            oracle_stop: false,
            temperature: None,
            std_note: String::new(),
            splits: vec![
                split("test_dr_+90", Some(0.0), Some(90.0), 0, &[1, 2]),
                split("test_dm_+0.05", Some(0.05), Some(0.0), 0, &[4, 4]),
                split("test_dr_-135", Some(0.0), Some(-135.0), 0, &[0, 3]),
                split("test_disabled_left", Some(0.2), Some(0.0), 1, &[2, 2]),
            ],
            probe: None,
            steps: 0,
            seconds: 0.0,
        };
        let groups = pooled(&results);
        let names: Vec<_> = groups.iter().map(|g| g.group).collect();
        assert_eq!(
            names,
            [
                DriftGroup::Small,
                DriftGroup::TurnLarge,
                DriftGroup::Disabled
            ]
        );
        let large = &groups[1];
        assert_eq!(large.splits, ["test_dr_+90", "test_dr_-135"]);
        // 2 splits × 2 checkpoints × 4 episodes, 1 + 2 + 0 + 3 successes.
        assert_eq!(large.metrics.episodes, 16);
        assert!((large.metrics.sr - 6.0 / 16.0).abs() < 1e-12);
        assert!((large.sr_se - (0.375f64 * 0.625 / 16.0).sqrt()).abs() < 1e-12);
        // Per checkpoint: (1 + 0) / 8 and (2 + 3) / 8.
        assert_eq!(large.checkpoint_sr, [0.125, 0.625]);
        assert!((large.metrics.spl.unwrap() - 3.0 / 16.0).abs() < 1e-12);
        assert_eq!((large.metrics.adr, large.metrics.dau), (None, None));
        assert_eq!((groups[0].metrics.sr, groups[0].sr_se), (1.0, 0.0));
        // Disabled uses 0, 1, 2, 3 per checkpoint: ADR 2 of 4, DAU 1.5.
        let dis = &groups[2];
        assert_eq!((dis.metrics.adr, dis.metrics.dau), (Some(0.5), Some(1.5)));
        let md = pooled_markdown(&groups);
        assert!(
            md.contains(
                "| d_r beyond ±45° | test_dr_+90, test_dr_-135 | 16 | 37.5 ± 12.1 | 100.0 | 18.8 | – | – | 37.5 ± 35.4 |"
            ),
            "{md}"
        );
        assert!(
            md.contains(
                "| actions disabled | test_disabled_left | 8 | 50.0 ± 17.7 | 100.0 | 25.0 | 50.0 | 1.5 | 50.0 ± 0.0 |"
            ),
            "{md}"
        );
    }
}
