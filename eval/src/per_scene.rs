//! SR per scene. A split's SR is an average over its scenes, and one hard
//! house can hold most of its failures (docs/RESULTS.md found one of the
//! two val houses where every model got stuck), so `results.md` shows each
//! scene's SR in each split, every checkpoint pooled.

use crate::metrics::EpisodeRecord;
use crate::results::EvalResults;
use std::collections::BTreeMap;
use std::path::Path;

/// One scene's episodes: per split (in the results' split order) and over all.
#[derive(Clone, Debug, PartialEq)]
pub struct SceneRow {
    /// The scene file as the specs name it.
    pub scene: String,
    /// `(episodes, successes)` per split; (0, 0) where the split has none here.
    pub per_split: Vec<(usize, usize)>,
    pub episodes: usize,
    pub successes: usize,
    /// Collisions over steps, every episode here.
    pub collisions_per_step: Option<f64>,
}

/// Rows sorted by scene; empty unless the episodes name at least two scenes.
pub fn per_scene(results: &EvalResults) -> Vec<SceneRow> {
    let mut rows: BTreeMap<&str, Vec<Vec<&EpisodeRecord>>> = BTreeMap::new();
    let n = results.splits.len();
    for (k, split) in results.splits.iter().enumerate() {
        for e in split.episodes.iter().flatten() {
            if let Some(scene) = &e.scene {
                rows.entry(scene).or_insert_with(|| vec![vec![]; n])[k].push(e);
            }
        }
    }
    if rows.len() < 2 {
        return vec![];
    }
    rows.into_iter()
        .map(|(scene, splits)| {
            let count = |v: &[&EpisodeRecord]| (v.len(), v.iter().filter(|e| e.success).count());
            let per_split: Vec<(usize, usize)> = splits.iter().map(|v| count(v)).collect();
            let all: Vec<&EpisodeRecord> = splits.into_iter().flatten().collect();
            let steps: u64 = all.iter().map(|e| e.episode_length as u64).sum();
            let collisions: Option<u64> = all.iter().map(|e| e.collisions.map(u64::from)).sum();
            SceneRow {
                scene: scene.to_string(),
                episodes: all.len(),
                successes: all.iter().filter(|e| e.success).count(),
                per_split,
                collisions_per_step: collisions
                    .filter(|_| steps > 0)
                    .map(|c| c as f64 / steps as f64),
            }
        })
        .collect()
}

/// The table as markdown (empty when there is no second scene).
pub fn per_scene_markdown(results: &EvalResults) -> String {
    let rows = per_scene(results);
    if rows.is_empty() {
        return String::new();
    }
    let mut s = String::from(
        "## Per scene\n\nSR % of each split's episodes in each scene, every checkpoint pooled \
         (episodes in brackets); the last columns pool every split.\n\n| scene |",
    );
    for split in &results.splits {
        s.push_str(&format!(" {} |", split.name));
    }
    s.push_str(" episodes | SR % | collisions per step |\n|---|");
    s.push_str(&"---|".repeat(results.splits.len() + 3));
    s.push('\n');
    let pct = |(n, k): (usize, usize)| 100.0 * k as f64 / n.max(1) as f64;
    for r in &rows {
        let name = Path::new(&r.scene)
            .file_name()
            .map_or(r.scene.clone(), |f| f.to_string_lossy().into_owned());
        s.push_str(&format!("| {name} |"));
        for &c in &r.per_split {
            if c.0 == 0 {
                s.push_str(" – |");
            } else {
                s.push_str(&format!(" {:.0} ({}) |", pct(c), c.0));
            }
        }
        s.push_str(&format!(
            " {} | {:.1} | {} |\n",
            r.episodes,
            pct((r.episodes, r.successes)),
            r.collisions_per_step
                .map_or("–".into(), |c| format!("{c:.2}"))
        ));
    }
    s
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::results::{EnvKind, SplitResult, FORMAT_VERSION};

    fn episode(scene: Option<&str>, success: bool, collisions: u32) -> EpisodeRecord {
        EpisodeRecord {
            id: 0,
            success,
            oracle_success: Some(success),
            first_reached: None,
            steps_at_goal: Some(0),
            left_goal: Some(0),
            spl: Some(0.0),
            soft_spl: Some(0.0),
            episode_length: 10,
            total_reward: 0.0,
            final_distance: 0.0,
            path_length: Some(1.0),
            collisions: Some(collisions),
            disabled_uses: None,
            max_disabled_uses: None,
            scene: scene.map(String::from),
        }
    }

    fn results(splits: Vec<(&str, Vec<Vec<EpisodeRecord>>)>) -> EvalResults {
        EvalResults {
            format_version: FORMAT_VERSION,
            model: "aap".into(),
            env: EnvKind::Nav,
            checkpoints: vec!["a".into(), "b".into()],
            seed: 0,
            camera: None,
            task: None,
            soft_spl_note: String::new(),
            oracle_detector: None,
            oracle_stop: false,
            temperature: None,
            std_note: String::new(),
            splits: splits
                .into_iter()
                .map(|(name, episodes)| {
                    SplitResult::from_episodes(name.into(), String::new(), episodes)
                })
                .collect(),
            probe: None,
            steps: 0,
            seconds: 0.0,
        }
    }

    #[test]
    fn each_scene_counts_its_episodes_of_every_split_and_checkpoint() {
        let (a, b) = (Some("val/house_a.glb"), Some("val/house_b.glb"));
        let r = results(vec![
            (
                "val",
                vec![
                    vec![episode(a, true, 0), episode(b, false, 5)],
                    vec![episode(a, true, 1), episode(b, true, 0)],
                ],
            ),
            (
                "val_seen",
                vec![vec![episode(a, false, 4)], vec![episode(a, true, 0)]],
            ),
        ]);
        let rows = per_scene(&r);
        assert_eq!(rows.len(), 2);
        assert_eq!(rows[0].scene, "val/house_a.glb");
        assert_eq!(rows[0].per_split, vec![(2, 2), (2, 1)]);
        assert_eq!((rows[0].episodes, rows[0].successes), (4, 3));
        assert_eq!(rows[0].collisions_per_step, Some(5.0 / 40.0));
        assert_eq!(rows[1].per_split, vec![(2, 1), (0, 0)]);
        let md = per_scene_markdown(&r);
        assert!(
            md.contains("| house_a.glb | 100 (2) | 50 (2) | 4 | 75.0 | 0.12 |"),
            "{md}"
        );
        assert!(
            md.contains("| house_b.glb | 50 (2) | – | 2 | 50.0 | 0.25 |"),
            "{md}"
        );
    }

    #[test]
    fn one_scene_or_none_named_gives_no_table() {
        let one = results(vec![("val", vec![vec![episode(Some("h.glb"), true, 0)]])]);
        assert!(per_scene(&one).is_empty() && per_scene_markdown(&one).is_empty());
        let old = results(vec![("val", vec![vec![episode(None, true, 0)]])]);
        assert!(per_scene_markdown(&old).is_empty());
    }
}
