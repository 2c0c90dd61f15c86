//! How navigation episodes failed. SR alone cannot tell a policy that
//! never finds the goal from one that finds it and calls `End` a few
//! centimetres outside the zone; docs/RESULTS.md found both, at different
//! drifts, and they call for different fixes. `results.md` shows, per
//! split, the failed episodes split three ways.

use crate::metrics::EpisodeRecord;
use crate::results::EvalResults;

/// Beyond the PointNav success radius, the band a failed `End` counts as
/// "just outside" in (metres): the longest nominal move (0.25 m) plus a
/// margin, so these are `End`s one move from a success.
pub const NEAR_BAND: f32 = 0.3;

/// One split's failures, every checkpoint pooled.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct Failures {
    pub episodes: usize,
    /// Ran to the step limit without `End`.
    pub timed_out: usize,
    /// Called `End` outside the zone but within `NEAR_BAND` of its edge.
    pub end_near: usize,
    /// Called `End` farther from the goal.
    pub end_far: usize,
}

impl Failures {
    pub fn failed(&self) -> usize {
        self.timed_out + self.end_near + self.end_far
    }
}

/// Counts `episodes` given the task's step limit and PointNav radius.
pub fn failures<'a>(
    episodes: impl IntoIterator<Item = &'a EpisodeRecord>,
    max_steps: u32,
    radius: f32,
) -> Failures {
    let mut f = Failures::default();
    for e in episodes {
        f.episodes += 1;
        if e.success {
            continue;
        }
        if e.episode_length >= max_steps {
            f.timed_out += 1;
        } else if e.final_distance <= radius + NEAR_BAND {
            f.end_near += 1;
        } else {
            f.end_far += 1;
        }
    }
    f
}

/// The table as markdown; empty outside navigation (no task rules). The
/// band is PointNav's: the results do not name the task, so for ObjectNav
/// "just outside" counts failed `End`s within 0.5 m of the goal.
pub fn failures_markdown(results: &EvalResults) -> String {
    let Some(task) = &results.task else {
        return String::new();
    };
    let r = task.pointnav_success_distance;
    let mut s = format!(
        "## How episodes failed\n\nEvery checkpoint's episodes pooled, % of the split's episodes: \
         ran to the {}-step limit; called `End` outside the zone but within {NEAR_BAND} m of its \
         edge (PointNav: final distance ≤ {:.2} m, one move from a success); called `End` \
         farther away.\n\n| split | episodes | failed % | timed out % | `End` just outside % | \
         `End` farther % |\n|---|---|---|---|---|---|\n",
        task.max_steps,
        r + NEAR_BAND
    );
    for split in &results.splits {
        let f = failures(split.episodes.iter().flatten(), task.max_steps, r);
        let pct = |k: usize| 100.0 * k as f64 / f.episodes.max(1) as f64;
        s.push_str(&format!(
            "| {} | {} | {:.1} | {:.1} | {:.1} | {:.1} |\n",
            split.name,
            f.episodes,
            pct(f.failed()),
            pct(f.timed_out),
            pct(f.end_near),
            pct(f.end_far)
        ));
    }
    s
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A record with only what `failures` reads (the particle record has
    /// no navigation fields).
    fn episode(success: bool, length: u32, distance: f32) -> EpisodeRecord {
        let summary = render::envs::particle::EpisodeSummary {
            success,
            steps: length,
            total_reward: 0.0,
            final_distance: distance,
        };
        EpisodeRecord::from_particle(0, &summary)
    }

    #[test]
    fn failures_split_into_timeouts_near_and_far_ends() {
        let eps = [
            episode(true, 40, 0.1),
            episode(false, 500, 0.1), // at the goal, never called End
            episode(false, 30, 0.21),
            episode(false, 30, 0.5),
            episode(false, 30, 0.51),
            episode(false, 499, 3.0),
        ];
        let f = failures(&eps, 500, 0.2);
        assert_eq!(
            f,
            Failures {
                episodes: 6,
                timed_out: 1,
                end_near: 2,
                end_far: 2
            }
        );
        assert_eq!(f.failed(), 5);
    }
}
