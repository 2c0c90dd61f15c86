//! A drift-aware shortest-path oracle: it knows the episode's true drift
//! and disabled actions and greedily descends the geodesic field. It shows
//! the simulator and evaluator are right (it should succeed ~always) and is
//! the expert of the dataset's behaviour policy.

use super::assets::{instance_distance, sample_points, SAMPLE_POINTS};
use super::explore::Guide;
use super::NavSim;
use crate::camera::Pose;
use crate::nav::DistanceField;
use crate::sim::{Action, Goal, END};
use serde::{Deserialize, Serialize};

/// Where `action` takes `pose` under the drift, without noise.
fn predict(sim: &NavSim, pose: Pose, action: usize) -> Pose {
    let (drift_m, drift_r) = sim.spec.drift_at(sim.steps());
    let mut p = pose;
    if sim.spec.disabled & (1 << action) != 0 {
        return p;
    }
    let none = crate::sim::Noise {
        move_std: 0.0,
        rotate_std: 0.0,
    };
    let grid = &sim.assets.grid;
    // Noise is zero, so no random number is ever drawn.
    let mut rng = NoDraws;
    crate::sim::apply_action(
        &mut p,
        action,
        crate::sim::Drift::new(drift_m, drift_r),
        &none,
        &mut rng,
        |x, z| grid.is_free(x, z),
    );
    p
}

/// The generator passed to noiseless predictions: never drawn from.
struct NoDraws;

impl rand::RngCore for NoDraws {
    fn next_u32(&mut self) -> u32 {
        unreachable!("noiseless predictions draw no random numbers")
    }
    fn next_u64(&mut self) -> u64 {
        unreachable!("noiseless predictions draw no random numbers")
    }
    fn fill_bytes(&mut self, _: &mut [u8]) {
        unreachable!("noiseless predictions draw no random numbers")
    }
}

/// ObjectNav: within this geodesic distance of the goal cells (those within
/// reach of an instance and in sight of it) the oracle stops descending the
/// field and plans a view instead.
const GOAL_REGION: f32 = 0.05;

/// Poses the ObjectNav view search may visit before it gives up.
const VIEW_SEARCH_STATES: usize = 20_000;

/// Metres a step must gain to be worth it: breaks ties towards shorter
/// sequences (a sequence that starts with a no-op must not win).
const STEP_COST: f32 = 0.01;

/// The smallest `distance + STEP_COST · steps` reachable from `pose` within
/// `depth` more steps, `steps` being the count of the next one. Only
/// positions matter, so a rotation is never followed by another rotation and
/// never ends a sequence (neither can bring the agent closer): this keeps
/// the search at a few hundred predictions.
fn closest(
    sim: &NavSim,
    field: &DistanceField,
    pose: Pose,
    depth: usize,
    steps: usize,
    after_rotation: bool,
) -> f32 {
    if depth == 0 {
        return f32::INFINITY;
    }
    (0..END)
        .filter(|&a| is_move(a) || (!after_rotation && depth > 1))
        .map(|a| {
            let p = predict(sim, pose, a);
            let d = field.at(p.x, p.z) + STEP_COST * steps as f32;
            d.min(closest(sim, field, p, depth - 1, steps + 1, !is_move(a)))
        })
        .fold(f32::INFINITY, f32::min)
}

fn is_move(a: usize) -> bool {
    matches!(Action::from_index(a), Some(Action::Move(_)))
}

/// The oracle's next action for the episode `sim` is running.
pub fn oracle_action(sim: &NavSim) -> usize {
    decide(sim).0
}

/// Who labels the states a student learns from (datasets' `oracle_action`,
/// PPO's imitation term, DAgger) and who acts as the scripted agent.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Teacher {
    /// The privileged oracle (`oracle_action`): the shortest way to the goal.
    #[default]
    Oracle,
    /// ObjectNav: the exploring teacher (`explorer_action`), which acts
    /// only on what has been in view. PointNav goals are known from the
    /// GPS, so there it is the oracle.
    Explorer,
    /// ObjectNav: the reactive search (`wanderer_action`), which needs no
    /// map until the target has shown. PointNav: the oracle.
    Wanderer,
    /// ObjectNav: the reactive search whose every turn the frame and the
    /// agent's last turn explain (`scout_action`: no coin, no heading
    /// ranked out of view). PointNav: the oracle.
    Scout,
}

impl Teacher {
    /// The teacher's next action for the episode `sim` is running.
    pub fn action(self, sim: &NavSim) -> usize {
        match self {
            Teacher::Oracle => oracle_action(sim),
            Teacher::Explorer => explorer_action(sim),
            Teacher::Wanderer => wanderer_action(sim),
            Teacher::Scout => scout_action(sim),
        }
    }

    /// The name configs and reports use (`"wanderer"`, ...).
    pub fn name(self) -> &'static str {
        match self {
            Teacher::Oracle => "oracle",
            Teacher::Explorer => "explorer",
            Teacher::Wanderer => "wanderer",
            Teacher::Scout => "scout",
        }
    }
}

/// ObjectNav's reactive teacher: until an instance of the target has shown
/// in a frame it searches by the free space around it
/// (`super::wander::search_turn`: walk while the floor ahead is clear, turn
/// the least way to a clear heading when not, a tenth of the time turn
/// anyway), never by a map; once one has shown, it goes to a view of the
/// instances seen and ends, as the explorer does. Disabled actions are
/// never chosen (the teacher knows them, as the oracle knows the drift).
/// PointNav: the oracle.
pub fn wanderer_action(sim: &NavSim) -> usize {
    use super::wander::{coin, search_turn};
    reactive_search(sim, |turns| {
        search_turn(
            &sim.assets.grid,
            sim.pose,
            turns,
            coin(sim.spec.noise_seed, sim.steps()),
        )
    })
}

/// ObjectNav's scout: the wanderer with a search a student can learn
/// (`super::wander::scout_turn`: no coin, and every turn is explained by
/// the frame and the agent's own last action), the same endgame once the
/// target has shown. PointNav: the oracle.
pub fn scout_action(sim: &NavSim) -> usize {
    use super::wander::scout_turn;
    reactive_search(sim, |turns| {
        scout_turn(&sim.assets.grid, sim.pose, turns, sim.turning())
    })
}

/// The reactive teachers' shared frame: the endgame once a target has
/// shown; before, `turn` of the live rotations (each with the degrees it
/// turns the agent under the drift) or, given None, the longest live move.
fn reactive_search(sim: &NavSim, turn: impl Fn(&[(usize, f32)]) -> Option<usize>) -> usize {
    let Goal::Object { category } = &sim.spec.goal else {
        return oracle_action(sim);
    };
    if !sim.exploration().seen_targets().is_empty() {
        let guide = sim.exploration().guide(&sim.assets, sim.pose);
        if let Guide::Seen(field) = guide {
            let here = field.at(sim.pose.x, sim.pose.z);
            return object_endgame(sim, category, here).unwrap_or_else(|| descend(sim, &field).0);
        }
    }
    let live = |a: usize| sim.spec.disabled & (1 << a) == 0;
    // The live rotations and where each turns the agent under the drift.
    let turns: Vec<(usize, f32)> = (4..END)
        .filter(|&a| live(a))
        .map(|a| {
            let d = (predict(sim, sim.pose, a).yaw - sim.pose.yaw).rem_euclid(360.0);
            (a, if d > 180.0 { d - 360.0 } else { d })
        })
        .collect();
    // Else the longest live move; with every move dead, a live turn.
    turn(&turns)
        .or_else(|| [2, 1, 0].into_iter().find(|&a| live(a)))
        .or_else(|| turns.first().map(|t| t.0))
        .unwrap_or(END)
}

/// ObjectNav's exploring teacher: until an instance of the target has shown
/// in a frame it walks, drift-aware, to the nearest cell not yet in view
/// (`explore::Guide::Frontier`); once one has, it goes to a view of the
/// instances seen and ends as the oracle does. Its actions depend only on
/// what the agent's frames showed, so a student that remembers them can
/// follow it; the oracle instead walks straight to a target it never saw.
/// PointNav: the oracle.
pub fn explorer_action(sim: &NavSim) -> usize {
    let Goal::Object { category } = &sim.spec.goal else {
        return oracle_action(sim);
    };
    let guide = sim.exploration().guide(&sim.assets, sim.pose);
    match guide {
        Guide::Seen(field) => {
            let here = field.at(sim.pose.x, sim.pose.z);
            object_endgame(sim, category, here).unwrap_or_else(|| descend(sim, &field).0)
        }
        Guide::Frontier(field) => descend(sim, &field).0,
        Guide::Exhausted => oracle_action(sim),
    }
}

/// The oracle's action and, as a bitmask over action indices, every other
/// first action whose short plan ends within `tolerance` metres (geodesic
/// distance plus step cost) of the oracle's and still gains ground: the
/// actions an imitator may pick without being wrong. Where the oracle does
/// not rank actions (`End`, the ObjectNav approach, a detour) only its own
/// action is in the set; `tolerance` 0 gives `1 << oracle_action` up to
/// ties within 0.1 mm (the oracle's own tie-break).
pub fn oracle_action_set(sim: &NavSim, tolerance: f32) -> u32 {
    let (action, ranked) = decide(sim);
    let mut set = 1u32 << action;
    if let Some((reach, here)) = ranked {
        let best = reach[action];
        for (a, r) in reach.iter().enumerate() {
            if *r <= best + tolerance && r - STEP_COST < here - 1e-3 {
                set |= 1 << a;
            }
        }
    }
    set
}

/// The oracle's action and, where it ranked every non-`End` first action by
/// the closest approach of its plan, those reaches and the distance now.
fn decide(sim: &NavSim) -> (usize, Option<([f32; END], f32)>) {
    let field = sim.field();
    let here = field.at(sim.pose.x, sim.pose.z);
    match &sim.spec.goal {
        Goal::Point { .. } if here <= 0.9 * sim.config().pointnav_success_distance => {
            return (END, None)
        }
        Goal::Object { category } => {
            if let Some(a) = object_endgame(sim, category, here) {
                return (a, None);
            }
        }
        _ => {}
    }
    descend(sim, field)
}

/// ObjectNav's last steps, `here` being the distance to the goal cells:
/// `End` when it would succeed now, else the first action of the plan to a
/// view once near (None: not near yet, or no view found).
fn object_endgame(sim: &NavSim, category: &str, here: f32) -> Option<usize> {
    let pose = sim.pose;
    let reach = sim.config().objectnav_success_distance;
    let near = sim.assets.distance_to_category(category, pose.x, pose.z);
    // `End` leaves the pose as it is, so it succeeds exactly when both hold now.
    if sim.target_visible() && near <= reach {
        return Some(END);
    }
    if here <= GOAL_REGION || near <= reach {
        return find_view(sim, category, pose);
    }
    None
}

/// The first non-`End` action that descends `field` (see `decide`'s result).
fn descend(sim: &NavSim, field: &DistanceField) -> (usize, Option<([f32; END], f32)>) {
    let pose = sim.pose;
    let here = field.at(pose.x, pose.z);
    // The first action of the sequence that gets closest within a short
    // horizon (three steps near the goal, where drifted moves overshoot).
    let depth = if here < 1.0 { 3 } else { 2 };
    let mut best = (f32::INFINITY, f32::INFINITY, 3usize);
    let mut reaches = [f32::INFINITY; END];
    for (first, slot) in reaches.iter_mut().enumerate() {
        let p1 = predict(sim, pose, first);
        let now = field.at(p1.x, p1.z);
        let reach = (now + STEP_COST).min(closest(sim, field, p1, depth - 1, 2, !is_move(first)));
        *slot = reach;
        if (reach, now) < (best.0 - 1e-4, best.1) || (reach < best.0 + 1e-4 && now < best.1 - 1e-4)
        {
            best = (reach, now, first);
        }
    }
    if best.0 - STEP_COST < here - 1e-3 {
        return (best.2, Some((reaches, here)));
    }
    // Stuck in a pocket of the drifted action lattice (e.g. every move
    // overshoots): search breadth-first for the shortest detour that ends
    // clearly closer.
    (detour(sim, field, pose, here).unwrap_or(best.2), None)
}

/// ObjectNav: the first action of the shortest action sequence (a rotation
/// never followed by another) from `pose` to a pose within 95% of reach of
/// an instance of `category` that the camera would see there
/// (`predicted_in_view`), searched breadth-first; None if no such pose is
/// found within `VIEW_SEARCH_STATES` poses.
fn find_view(sim: &NavSim, category: &str, pose: Pose) -> Option<usize> {
    use std::collections::{HashSet, VecDeque};
    let reach = 0.95 * sim.config().objectnav_success_distance;
    let mut seen = HashSet::from([pose_key(&pose)]);
    let mut queue = VecDeque::from([(pose, usize::MAX, false)]);
    while let Some((p, first, after_rotation)) = queue.pop_front() {
        for a in 0..END {
            if after_rotation && !is_move(a) {
                continue;
            }
            let q = predict(sim, p, a);
            if !seen.insert(pose_key(&q)) {
                continue;
            }
            if seen.len() > VIEW_SEARCH_STATES {
                return None;
            }
            let f = if first == usize::MAX { a } else { first };
            if predicted_in_view(sim, category, &q, reach) {
                return Some(f);
            }
            queue.push_back((q, f, !is_move(a)));
        }
    }
    None
}

/// Whether an instance of `category` within `reach` of `pose` would be in
/// the frame from there: one of its sample points the eye sees past the
/// scene (`SceneAssets::sight`) projects at least a pixel inside the image.
/// A prediction for planning; success is judged on the rendered mask.
fn predicted_in_view(sim: &NavSim, category: &str, pose: &Pose, reach: f32) -> bool {
    let Some(cell) = sim.assets.grid.cell_of(pose.x, pose.z) else {
        return false;
    };
    let all = (1u16 << SAMPLE_POINTS) - 1;
    // The projection and the frame's one-pixel margin, once per pose.
    let frame = sim.camera().map(|c| {
        let margin = (1.0 - 2.0 / c.width as f32, 1.0 - 2.0 / c.height as f32);
        (c.projection() * c.view(pose), margin, c.near)
    });
    sim.assets
        .instances_of(category)
        .filter(|i| instance_distance(i, pose.x, pose.z) <= reach)
        .any(|inst| {
            let seen = sim.assets.sight(cell, inst, all);
            let Some((to_clip, (mx, my), near)) = frame else {
                // Nothing rendered yet: no heading to plan with.
                return seen != 0;
            };
            sample_points(inst)
                .iter()
                .enumerate()
                .filter(|(k, _)| seen & 1 << k != 0)
                .any(|(_, p)| {
                    let c = to_clip * p.extend(1.0);
                    c.w > near && (c.x / c.w).abs() <= mx && (c.y / c.w).abs() <= my
                })
        })
}

/// Poses within 2 cm and 2° are one state of a search.
fn pose_key(p: &Pose) -> (i32, i32, i32) {
    (
        (p.x / 0.02).round() as i32,
        (p.z / 0.02).round() as i32,
        (p.yaw / 2.0).round() as i32,
    )
}

/// First action of the shortest action sequence from `pose` to a pose at
/// least 5 cm closer to the goal (or within success range), if one exists
/// within a bounded search.
fn detour(sim: &NavSim, field: &DistanceField, pose: Pose, here: f32) -> Option<usize> {
    use std::collections::{HashSet, VecDeque};
    let target = here - 0.05;
    let mut seen = HashSet::from([pose_key(&pose)]);
    let mut queue = VecDeque::from([(pose, usize::MAX)]);
    while let Some((p, first)) = queue.pop_front() {
        if seen.len() > 20_000 {
            return None;
        }
        for a in 0..END {
            let q = predict(sim, p, a);
            if !seen.insert(pose_key(&q)) {
                continue;
            }
            let f = if first == usize::MAX { a } else { first };
            if field.at(q.x, q.z) <= target {
                return Some(f);
            }
            queue.push_back((q, f));
        }
    }
    None
}
