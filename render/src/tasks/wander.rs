//! ObjectNav's reactive search (`oracle::wanderer_action`): before the
//! target has shown in a frame, walk ahead while the floor ahead is clear,
//! turn the least way to a clear heading when it is not, and now and then
//! turn anyway so that a room is left by more than one door. Each choice
//! depends on the free space around the agent (what its depth frame shows)
//! and on a per-step coin, not on a map of what has been seen, so a
//! student without a map can imitate it: the exploring teacher's next
//! frontier cell is a function of the whole episode, which a clone could
//! not tell from its features (docs/RESULTS.md, issue 34). The scout
//! (`oracle::scout_action`, `scout_turn` here) is the same search with the
//! coin and the out-of-frame ranking taken out: each of its choices is
//! explained by the current frame and the agent's own last turn.

use crate::camera::Pose;
use crate::nav::NavGrid;

/// Metres of free floor ahead needed to keep walking (a 0.25 m move and
/// the agent's own radius, with margin).
pub const CLEAR_AHEAD: f32 = 0.75;

/// How far the free space of a heading is looked at.
pub const LOOK: f32 = 3.0;

/// The share of clear steps on which it turns anyway.
pub const TURN_ANYWAY: f64 = 0.1;

/// Metres of free floor along the heading `rel` degrees clockwise of the
/// agent's, up to `LOOK`, sampled every half cell.
pub fn free_along(grid: &NavGrid, pose: Pose, rel: f32) -> f32 {
    let p = Pose::new(pose.x, pose.z, pose.yaw + rel).forward();
    let step = 0.5 * grid.cell_size();
    let mut d = step;
    while d <= LOOK {
        if !grid.is_navigable(pose.x + p.x * d, pose.z + p.z * d) {
            return d - step;
        }
        d += step;
    }
    LOOK
}

/// The headings, in degrees clockwise of the agent's, at which
/// `free_space` measures free floor: across the cameras' 79° field of view,
/// at the scale of the 30° turns.
pub const FREE_SPACE_HEADINGS: [f32; 5] = [-30.0, -15.0, 0.0, 15.0, 30.0];

/// The index of 0° (straight ahead) in `FREE_SPACE_HEADINGS`.
pub const FREE_SPACE_AHEAD: usize = 2;
const _: () = assert!(FREE_SPACE_HEADINGS[FREE_SPACE_AHEAD] == 0.0);

/// `free_along` at each of `FREE_SPACE_HEADINGS`: what the reactive
/// teachers read before they walk or turn, stored in shards
/// (`free_space = true`) as a label an encoder can be trained to see.
pub fn free_space(grid: &NavGrid, pose: Pose) -> [f32; FREE_SPACE_HEADINGS.len()] {
    FREE_SPACE_HEADINGS.map(|rel| free_along(grid, pose, rel))
}

/// The search's turn among `turns` — (action, degrees clockwise it turns
/// the agent, in (−180, 180]), the live rotations under the episode's
/// drift — or None to walk ahead; `coin` in [0, 1) is the step's draw.
/// Blocked ahead, it takes the least turn to a clear heading (clockwise
/// first on ties); clear ahead, it still turns on `TURN_ANYWAY` of the
/// steps, to one of the clear headings within 90°, picked by the coin.
pub fn search_turn(grid: &NavGrid, pose: Pose, turns: &[(usize, f32)], coin: f64) -> Option<usize> {
    let mut ranked: Vec<(usize, f32, f32)> = turns
        .iter()
        .map(|&(a, rel)| (a, rel, free_along(grid, pose, rel)))
        .collect();
    // Least turn first; clockwise (positive) before counter-clockwise.
    ranked.sort_by(|x, y| x.1.abs().total_cmp(&y.1.abs()).then(y.1.total_cmp(&x.1)));
    let clear = |t: &&(usize, f32, f32)| t.2 >= 2.0 * CLEAR_AHEAD;
    if free_along(grid, pose, 0.0) >= CLEAR_AHEAD {
        if coin >= TURN_ANYWAY {
            return None;
        }
        let near: Vec<usize> = ranked
            .iter()
            .filter(|t| t.1.abs() <= 90.0)
            .filter(clear)
            .map(|t| t.0)
            .collect();
        let k = ((coin / TURN_ANYWAY) * near.len() as f64) as usize;
        return near.get(k.min(near.len().saturating_sub(1))).copied();
    }
    if let Some(t) = ranked.iter().find(clear) {
        return Some(t.0);
    }
    // Nowhere clear: the freest heading, the least turn on ties.
    ranked
        .iter()
        .fold(None::<&(usize, f32, f32)>, |best, t| match best {
            Some(b) if b.2 >= t.2 => Some(b),
            _ => Some(t),
        })
        .map(|t| t.0)
}

/// The smallest turn that way (clockwise when `cw`) among `turns`, if any;
/// turns of under `MIN_TURN`° under the drift do not count.
fn least_turn(turns: &[(usize, f32)], cw: bool) -> Option<(usize, f32)> {
    turns
        .iter()
        .filter(|t| t.1.abs() >= MIN_TURN && (t.1 > 0.0) == cw)
        .min_by(|x, y| x.1.abs().total_cmp(&y.1.abs()))
        .copied()
}

/// Degrees a rotation must turn the agent, under the drift, to be a turn.
const MIN_TURN: f32 = 5.0;

/// The scout's turn (`oracle::scout_action`), or None to walk ahead: a
/// search whose every choice the current frame and the agent's own last
/// action explain, with no coin and no heading outside the frame. It
/// walks while the floor ahead is clear (`CLEAR_AHEAD`); blocked, it
/// turns by the smallest live turn towards the side whose heading at
/// that turn holds more free floor (clockwise on ties), and once turning
/// it keeps that way until the heading ahead is open as far as it looks
/// (`LOOK`: doors and corridors, so that rooms are left without a coin).
/// `turning` is `NavSim::turning`: a run of turns past 360° walks at
/// `CLEAR_AHEAD`, past 720° walks at all (nothing else is left).
pub fn scout_turn(
    grid: &NavGrid,
    pose: Pose,
    turns: &[(usize, f32)],
    turning: Option<(f32, f32)>,
) -> Option<usize> {
    let need = match turning {
        None => CLEAR_AHEAD,
        Some((_, run)) if run < 360.0 => LOOK,
        Some((_, run)) if run < 720.0 => CLEAR_AHEAD,
        Some(_) => return None,
    };
    if free_along(grid, pose, 0.0) >= need {
        return None;
    }
    let (cw, ccw) = (least_turn(turns, true), least_turn(turns, false));
    let clockwise = match (turning, cw, ccw) {
        (Some((last, _)), _, _) if last.abs() >= MIN_TURN => last > 0.0,
        (_, Some(r), Some(l)) => free_along(grid, pose, r.1) >= free_along(grid, pose, l.1),
        (_, r, _) => r.is_some(),
    };
    let (first, other) = if clockwise { (cw, ccw) } else { (ccw, cw) };
    first.or(other).map(|t| t.0)
}

/// The step's coin: a hash of the episode's noise seed and the step, so
/// the same episode draws the same coins in a dataset and an evaluation.
pub fn coin(noise_seed: u64, step: u32) -> f64 {
    let mut z = noise_seed ^ (step as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15);
    // splitmix64's finaliser.
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^= z >> 31;
    (z >> 11) as f64 / (1u64 << 53) as f64
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn coins_are_uniform_and_fixed_by_seed_and_step() {
        let draws: Vec<f64> = (0..4000).map(|t| coin(7, t)).collect();
        assert!(draws.iter().all(|c| (0.0..1.0).contains(c)));
        assert_eq!(coin(7, 12), coin(7, 12));
        assert_ne!(coin(7, 12), coin(8, 12));
        let mean = draws.iter().sum::<f64>() / draws.len() as f64;
        assert!((mean - 0.5).abs() < 0.02, "mean {mean}");
        let low = draws.iter().filter(|&&c| c < TURN_ANYWAY).count() as f64 / 4000.0;
        assert!((low - TURN_ANYWAY).abs() < 0.02, "{low}");
    }
}
