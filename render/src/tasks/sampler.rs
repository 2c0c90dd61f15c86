//! Episode sampling following Habitat's PointNav generator: start and goal
//! on navigable floor, geodesic distance in [1, 30] m, and near-straight
//! paths (geodesic / euclidean < 1.1) mostly rejected, accepted with
//! Habitat's probability `20 · (ratio - 0.98)²`.

use super::{SceneAssets, OBJECTNAV_CATEGORIES};
use crate::camera::Pose;
use crate::sim::{EpisodeSpec, Goal, TaskKind};
use anyhow::{bail, Result};
use rand::{Rng, SeedableRng};
use serde::{Deserialize, Serialize};
use std::sync::Arc;

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct SamplerConfig {
    /// Shortest start-to-goal geodesic distance accepted, metres (default 1).
    pub min_geodesic: f32,
    /// Longest start-to-goal geodesic distance accepted, metres (default 30).
    pub max_geodesic: f32,
    /// Paths straighter than this ratio are mostly rejected.
    pub min_ratio: f32,
    /// Starts drawn per PointNav goal (one geodesic field serves them all).
    pub episodes_per_goal: usize,
    /// Attempts per episode before giving up on a scene.
    pub max_tries: usize,
}

impl Default for SamplerConfig {
    fn default() -> Self {
        SamplerConfig {
            min_geodesic: 1.0,
            max_geodesic: 30.0,
            min_ratio: 1.1,
            episodes_per_goal: 4,
            max_tries: 2000,
        }
    }
}

/// The drift an episode is given: uniform in each range (a range with equal
/// ends is a fixed value) plus a disabled-action bitmask, and optionally,
/// with probability `random_disabled`, a few more actions disabled at random
/// (`draw_random_disabled`).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DriftDist {
    /// Range `(lo, hi)` the movement drift `d_m` is drawn from, metres.
    pub drift_m: (f32, f32),
    /// Range `(lo, hi)` the rotation drift `d_r` is drawn from, degrees.
    pub drift_r: (f32, f32),
    /// Actions disabled in every episode: bit i set disables action i.
    pub disabled: u16,
    /// Share of episodes that also disable 1..=5 random actions. Not in the
    /// paper (it trains with no disabled action): it lets a drift-aware
    /// teacher show what to do when an action stops working.
    #[serde(default)]
    pub random_disabled: f32,
    /// Share of episodes whose two shorter moves (0.05 and 0.15 m) are
    /// disabled, so that every move covers 0.25 m ± d_m and the goal zone
    /// (0.2 m) must be reached with long steps, as under a large positive
    /// movement drift, while d_m itself stays in the training range. Not in
    /// the paper. Move(0.25) is never disabled in those episodes.
    #[serde(default)]
    pub long_moves: f32,
}

impl DriftDist {
    /// The paper's training drifts (its §5, docs/PROTOCOL.md §Drifts): d_m ~
    /// U(-0.05, 0.05) m, d_r ~ U(-15°, 15°), no action disabled.
    pub const PAPER_TRAIN: DriftDist = DriftDist {
        drift_m: (-0.05, 0.05),
        drift_r: (-15.0, 15.0),
        disabled: 0,
        random_disabled: 0.0,
        long_moves: 0.0,
    };

    pub const NONE: DriftDist = DriftDist {
        drift_m: (0.0, 0.0),
        drift_r: (0.0, 0.0),
        disabled: 0,
        random_disabled: 0.0,
        long_moves: 0.0,
    };

    pub fn fixed(drift_m: f32, drift_r: f32) -> DriftDist {
        DriftDist {
            drift_m: (drift_m, drift_m),
            drift_r: (drift_r, drift_r),
            disabled: 0,
            random_disabled: 0.0,
            long_moves: 0.0,
        }
    }

    /// `drift_m` and `drift_r` as given, drawn uniformly, no action disabled.
    pub fn uniform(drift_m: (f32, f32), drift_r: (f32, f32)) -> DriftDist {
        DriftDist {
            drift_m,
            drift_r,
            ..DriftDist::NONE
        }
    }

    /// Checks both ranges and the random share; the message starts with
    /// the field's name, so a caller can prefix its section.
    pub fn validate(&self) -> Result<(), String> {
        for (name, (lo, hi)) in [("drift_m", self.drift_m), ("drift_r", self.drift_r)] {
            if !(lo.is_finite() && hi.is_finite() && lo <= hi) {
                return Err(format!(
                    "{name} must be a finite range [low, high] with low <= high, got [{lo}, {hi}]"
                ));
            }
        }
        for (name, v) in [
            ("random_disabled", self.random_disabled),
            ("long_moves", self.long_moves),
        ] {
            if !(0.0..=1.0).contains(&v) {
                return Err(format!("{name} must be in [0, 1], got {v}"));
            }
        }
        Ok(())
    }

    fn draw(&self, rng: &mut impl Rng) -> (f32, f32) {
        let u = |rng: &mut _, (lo, hi): (f32, f32)| {
            if hi > lo {
                Rng::random_range(rng, lo..hi)
            } else {
                lo
            }
        };
        (u(rng, self.drift_m), u(rng, self.drift_r))
    }

    /// The episode's disabled mask: `disabled`, plus a random set with
    /// probability `random_disabled`, plus the two shorter moves with
    /// probability `long_moves` (no draw at all where a share is 0, so
    /// sampling without them is unchanged).
    fn draw_disabled(&self, rng: &mut impl Rng) -> u16 {
        let mut mask = self.disabled;
        if self.random_disabled > 0.0 && rng.random::<f32>() < self.random_disabled {
            mask |= draw_random_disabled(rng);
        }
        if self.long_moves > 0.0 && rng.random::<f32>() < self.long_moves {
            mask = (mask | SHORT_MOVES) & !LONG_MOVE;
        }
        mask
    }
}

/// `Move(0.05)` and `Move(0.15)` (actions 0 and 1), and `Move(0.25)` (2).
const SHORT_MOVES: u16 = 0b011;
const LONG_MOVE: u16 = 0b100;

/// 1..=5 distinct actions among the 15 that are not `End`, never all three
/// moves (the goal would be out of reach) and never more than 2 of the 5
/// rotations of one direction: the held-out disabled splits disable all 5
/// of one direction, so training never sees a set that holds most of
/// them and those splits stay unseen.
pub fn draw_random_disabled(rng: &mut impl Rng) -> u16 {
    use crate::sim::{CLOCKWISE_ROTATIONS, COUNTER_CLOCKWISE_ROTATIONS, END};
    const MOVES: u16 = 0b111;
    /// The most rotations of one direction a training set may disable.
    const MAX_PER_DIRECTION: u32 = 2;
    loop {
        let k = rng.random_range(1..=5);
        let picked = rand::seq::index::sample(rng, END, k);
        let mask = picked.iter().fold(0u16, |m, a| m | (1 << a));
        if mask & MOVES != MOVES
            && (mask & CLOCKWISE_ROTATIONS).count_ones() <= MAX_PER_DIRECTION
            && (mask & COUNTER_CLOCKWISE_ROTATIONS).count_ones() <= MAX_PER_DIRECTION
        {
            return mask;
        }
    }
}

/// Habitat's acceptance probability for a path of geodesic/euclid `ratio`.
pub fn accept_probability(ratio: f32, min_ratio: f32) -> f32 {
    if ratio >= min_ratio {
        1.0
    } else {
        (20.0 * (ratio - 0.98).powi(2)).min(1.0)
    }
}

fn random_cell(assets: &SceneAssets, rng: &mut impl Rng) -> (f32, f32) {
    let cells = assets.grid.navigable_cells();
    assets
        .grid
        .cell_center(cells[rng.random_range(0..cells.len())] as usize)
}

#[allow(clippy::too_many_arguments)]
fn spec(
    scene: &str,
    task: TaskKind,
    goal: Goal,
    start: (f32, f32),
    geodesic: f32,
    drift: &DriftDist,
    id: u64,
    rng: &mut impl Rng,
) -> EpisodeSpec {
    let (drift_m, drift_r) = drift.draw(rng);
    let disabled = drift.draw_disabled(rng);
    EpisodeSpec {
        id,
        scene: scene.to_string(),
        task,
        start: Pose::new(start.0, start.1, rng.random_range(0.0..360.0)),
        goal,
        drift_m,
        drift_r,
        disabled,
        noise_seed: rng.random(),
        drift_change: None,
        geodesic,
    }
}

/// `count` PointNav episodes in one scene; ids count up from `first_id`.
pub fn sample_pointnav(
    assets: &SceneAssets,
    scene: &str,
    count: usize,
    seed: u64,
    cfg: &SamplerConfig,
    drift: &DriftDist,
    first_id: u64,
) -> Result<Vec<EpisodeSpec>> {
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    let mut out = Vec::with_capacity(count);
    let mut tries = 0;
    while out.len() < count {
        let goal = random_cell(assets, &mut rng);
        let field = assets.field(&Goal::Point {
            x: goal.0,
            z: goal.1,
        })?;
        let mut found = 0;
        // At least one start per goal: with max_tries < 10 this loop once
        // never ran, `tries` never grew and sampling never gave up.
        for _ in 0..(cfg.max_tries / 10).max(1) {
            if found == cfg.episodes_per_goal || out.len() == count {
                break;
            }
            tries += 1;
            let start = random_cell(assets, &mut rng);
            let geo = field.at(start.0, start.1);
            let euclid = ((start.0 - goal.0).powi(2) + (start.1 - goal.1).powi(2)).sqrt();
            if !(geo >= cfg.min_geodesic && geo <= cfg.max_geodesic) || euclid <= 0.0 {
                continue;
            }
            if rng.random::<f32>() > accept_probability(geo / euclid, cfg.min_ratio) {
                continue;
            }
            let id = first_id + out.len() as u64;
            let g = Goal::Point {
                x: goal.0,
                z: goal.1,
            };
            out.push(spec(
                scene,
                TaskKind::PointNav,
                g,
                start,
                geo,
                drift,
                id,
                &mut rng,
            ));
            found += 1;
        }
        if out.len() < count && tries > cfg.max_tries * count.max(1) {
            bail!(
                "{}: found only {} of {count} PointNav episodes with geodesic in [{}, {}] m",
                assets.path.display(),
                out.len(),
                cfg.min_geodesic,
                cfg.max_geodesic
            );
        }
    }
    Ok(out)
}

/// `count` ObjectNav episodes in one scene, the category drawn uniformly
/// among the targets that the scene holds and the agent can reach.
pub fn sample_objectnav(
    assets: &SceneAssets,
    scene: &str,
    count: usize,
    seed: u64,
    cfg: &SamplerConfig,
    drift: &DriftDist,
    first_id: u64,
) -> Result<Vec<EpisodeSpec>> {
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    let mut goals = Vec::new();
    for c in OBJECTNAV_CATEGORIES {
        let goal = Goal::Object {
            category: c.to_string(),
        };
        if assets.instances_of(c).next().is_some() {
            if let Ok(f) = assets.field(&goal) {
                goals.push((goal, f));
            }
        }
    }
    if goals.is_empty() {
        bail!(
            "{}: no reachable ObjectNav target category",
            assets.path.display()
        );
    }
    let mut out = Vec::with_capacity(count);
    let mut tries = 0;
    while out.len() < count {
        tries += 1;
        if tries > cfg.max_tries * count.max(1) {
            bail!(
                "{}: found only {} of {count} ObjectNav episodes",
                assets.path.display(),
                out.len()
            );
        }
        let (goal, field) = &goals[rng.random_range(0..goals.len())];
        let start = random_cell(assets, &mut rng);
        let geo = field.at(start.0, start.1);
        if !(geo >= cfg.min_geodesic && geo <= cfg.max_geodesic) {
            continue;
        }
        let id = first_id + out.len() as u64;
        out.push(spec(
            scene,
            TaskKind::ObjectNav,
            goal.clone(),
            start,
            geo,
            drift,
            id,
            &mut rng,
        ));
    }
    Ok(out)
}

/// Episodes spread evenly over several scenes (scene k gets its share with
/// a seed derived from `seed` and k), ids 0..count.
pub fn sample_episodes(
    scenes: &[(String, Arc<SceneAssets>)],
    task: TaskKind,
    count: usize,
    seed: u64,
    cfg: &SamplerConfig,
    drift: &DriftDist,
) -> Result<Vec<EpisodeSpec>> {
    if scenes.is_empty() {
        bail!("no scenes to sample episodes from");
    }
    let mut out = Vec::with_capacity(count);
    for (k, (name, assets)) in scenes.iter().enumerate() {
        let n = count / scenes.len() + usize::from(k < count % scenes.len());
        let s = seed
            .wrapping_mul(0x9E37_79B9_7F4A_7C15)
            .wrapping_add(k as u64);
        let first = out.len() as u64;
        out.extend(match task {
            TaskKind::PointNav => sample_pointnav(assets, name, n, s, cfg, drift, first)?,
            TaskKind::ObjectNav => sample_objectnav(assets, name, n, s, cfg, drift, first)?,
        });
    }
    Ok(out)
}
