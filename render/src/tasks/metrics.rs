//! Per-episode metrics, as Habitat and the paper define them.

use serde::{Deserialize, Serialize};

/// What one finished episode scored.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct EpisodeMetrics {
    pub id: u64,
    pub success: bool,
    /// Some state of the episode would have succeeded had the agent called
    /// `End` there: VLN's oracle success (Anderson et al. 2018). Its rate
    /// minus SR counts episodes that reached the goal but did not stop.
    pub oracle_success: bool,
    /// Steps taken before `End` would first have succeeded (None: never).
    pub first_reached: Option<u32>,
    /// Actions other than `End` chosen where `End` would have succeeded:
    /// time spent at the goal without stopping.
    pub steps_at_goal: u32,
    /// Of `steps_at_goal`, those after which `End` no longer would have
    /// succeeded (the agent moved out of the success zone).
    pub left_goal: u32,
    pub spl: f32,
    /// Clamped at 0 as in Habitat (the reference code does not clamp).
    pub soft_spl: f32,
    /// Metres actually travelled (P).
    pub path_length: f32,
    /// Shortest path from the start (L).
    pub shortest_path: f32,
    pub episode_length: u32,
    pub total_reward: f32,
    /// Geodesic distance to the goal at the end, metres.
    pub final_distance: f32,
    /// Steps spent on disabled actions (summed over episodes: DAU).
    pub disabled_uses: u32,
    /// Most uses of any single disabled action (ADR counts episodes where ≤ 1).
    pub max_disabled_uses: u32,
    pub collisions: u32,
}

/// SPL of one episode: `S · L / max(P, L)`.
pub fn spl(success: bool, shortest: f32, taken: f32) -> f32 {
    if !success {
        return 0.0;
    }
    efficiency(shortest, taken)
}

/// soft-SPL of one episode: `max(0, 1 - d_end / d_start) · L / max(P, L)`.
pub fn soft_spl(d_start: f32, d_end: f32, shortest: f32, taken: f32) -> f32 {
    let progress = if d_start > 0.0 {
        (1.0 - d_end / d_start).max(0.0)
    } else {
        1.0
    };
    progress * efficiency(shortest, taken)
}

fn efficiency(shortest: f32, taken: f32) -> f32 {
    let denom = shortest.max(taken);
    if denom <= 0.0 {
        1.0
    } else {
        shortest / denom
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn spl_and_soft_spl_follow_the_formulas() {
        // Shortest 4 m, walked 5 m, success: 4/5.
        assert!((spl(true, 4.0, 5.0) - 0.8).abs() < 1e-6);
        assert_eq!(spl(false, 4.0, 5.0), 0.0);
        // Walked less than the shortest path (cannot beat it, but clamp): 1.
        assert!((spl(true, 4.0, 3.9) - 1.0).abs() < 1e-6);
        // Halfway there over a 6 m walk: 0.5 · 4/6.
        assert!((soft_spl(4.0, 2.0, 4.0, 6.0) - 0.5 * 4.0 / 6.0).abs() < 1e-6);
        // Ending farther away than the start clamps at 0.
        assert_eq!(soft_spl(4.0, 5.0, 4.0, 6.0), 0.0);
    }
}
