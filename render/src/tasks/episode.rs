//! One navigation episode as a state machine: apply an action, score it,
//! decide whether the episode is over, and keep the metrics.
//! Rendering is not done here: the environment renders after `step` and
//! tells the episode what the agent saw (`observe_mask`).

use super::explore::Exploration;
use super::metrics::{soft_spl, spl, EpisodeMetrics};
use super::{category_index, SceneAssets, TaskConfig};
use crate::camera::{Camera, Pose};
use crate::nav::DistanceField;
use crate::sim::{
    apply_action, Action, Drift, EpisodeSpec, Goal, Motion, TaskKind, END, NUM_ACTIONS,
};
use anyhow::{bail, Result};
use rand::SeedableRng;
use serde::Serialize;
use std::sync::{Arc, Mutex, MutexGuard};

/// What a step tells besides the observation.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct NavInfo {
    pub action: usize,
    /// Δs and collision of this step.
    pub motion: Motion,
    pub pose: Pose,
    /// Geodesic distance to the goal after the step.
    pub distance: f32,
    pub success: bool,
    /// Set on the step that ends the episode.
    pub episode: Option<EpisodeMetrics>,
}

pub struct NavSim {
    pub assets: Arc<SceneAssets>,
    pub spec: EpisodeSpec,
    pub pose: Pose,
    cfg: Arc<TaskConfig>,
    field: Arc<DistanceField>,
    rng: rand_chacha::ChaCha8Rng,
    target: Option<u8>,
    /// Whether an instance of the target category was in the last frame.
    target_visible: bool,
    /// The camera that rendered it (ObjectNav: the oracle plans views with it).
    camera: Option<Camera>,
    /// ObjectNav: what has been in view so far (the exploring teacher's
    /// memory; behind a lock because teachers only read the episode).
    exploration: Mutex<Exploration>,
    steps: u32,
    path_length: f32,
    start_distance: f32,
    distance: f32,
    total_reward: f32,
    disabled_uses: [u32; NUM_ACTIONS],
    collisions: u32,
    /// The first step at which `End` would have succeeded (set: OSR).
    first_reached: Option<u32>,
    /// Non-`End` actions chosen where `End` would have succeeded.
    steps_at_goal: u32,
    /// Of those, the ones after which it no longer would.
    left_goal: u32,
    /// Whether the last action was one of `steps_at_goal`.
    acted_at_goal: bool,
    /// Δs of the last action (zeros before the first).
    odometry: [f32; 3],
    /// The run of rotations that ended the history so far: the degrees
    /// the last one turned the agent (clockwise positive) and the sum of
    /// their sizes; None when the last action was not a rotation.
    turning: Option<(f32, f32)>,
    /// The `COVERAGE_CELL` squares visited so far (tracked only while
    /// `coverage_reward` pays for them).
    visited: std::collections::HashSet<(i32, i32)>,
    done: bool,
}

/// The `COVERAGE_CELL` square a floor point lies in.
fn coverage_cell(x: f32, z: f32) -> (i32, i32) {
    let c = super::COVERAGE_CELL;
    ((x / c).floor() as i32, (z / c).floor() as i32)
}

impl NavSim {
    /// Starts the episode a spec describes; refuses specs that cannot be run
    /// (start not in free space, goal unreachable), naming the episode.
    pub fn new(
        assets: Arc<SceneAssets>,
        spec: EpisodeSpec,
        cfg: Arc<TaskConfig>,
    ) -> Result<NavSim> {
        let name = || format!("episode {} ({})", spec.id, spec.scene);
        let target = match (&spec.task, &spec.goal) {
            (TaskKind::PointNav, Goal::Point { .. }) => None,
            (TaskKind::ObjectNav, Goal::Object { category }) => match category_index(category) {
                Some(i) => Some(i),
                None => bail!("{}: {category:?} is not an ObjectNav category", name()),
            },
            (task, goal) => bail!("{}: task {task:?} does not take goal {goal:?}", name()),
        };
        if !assets.grid.is_free(spec.start.x, spec.start.z) {
            bail!(
                "{}: start ({}, {}) is not in free space",
                name(),
                spec.start.x,
                spec.start.z
            );
        }
        let field = assets.field(&spec.goal).map_err(|e| e.context(name()))?;
        let distance = field.at(spec.start.x, spec.start.z);
        if !distance.is_finite() {
            bail!("{}: the goal cannot be reached from the start", name());
        }
        // Only tracked when paid, as in `step`.
        let visited = if cfg.coverage_reward > 0.0 {
            [coverage_cell(spec.start.x, spec.start.z)].into()
        } else {
            Default::default()
        };
        Ok(NavSim {
            rng: rand_chacha::ChaCha8Rng::seed_from_u64(spec.noise_seed),
            pose: spec.start,
            assets,
            cfg,
            field,
            target,
            target_visible: false,
            camera: None,
            exploration: Mutex::default(),
            steps: 0,
            path_length: 0.0,
            start_distance: distance,
            distance,
            total_reward: 0.0,
            disabled_uses: [0; NUM_ACTIONS],
            collisions: 0,
            first_reached: None,
            steps_at_goal: 0,
            left_goal: 0,
            acted_at_goal: false,
            odometry: [0.0; 3],
            turning: None,
            visited,
            done: false,
            spec,
        })
    }

    /// When the last action was a rotation: the degrees it turned the agent
    /// (clockwise positive) and the total size of the run of rotations it
    /// ended (the scout's memory of its own turn, which a student has in
    /// its previous actions).
    pub fn turning(&self) -> Option<(f32, f32)> {
        self.turning
    }

    /// ObjectNav target category index (None for PointNav).
    pub fn target(&self) -> Option<u8> {
        self.target
    }

    pub fn is_done(&self) -> bool {
        self.done
    }

    /// Steps taken so far.
    pub fn steps(&self) -> u32 {
        self.steps
    }

    /// Geodesic distance to the goal now.
    pub fn distance(&self) -> f32 {
        self.distance
    }

    /// The geodesic field towards this episode's goal.
    pub fn field(&self) -> &DistanceField {
        &self.field
    }

    pub fn config(&self) -> &TaskConfig {
        &self.cfg
    }

    /// Whether the last rendered frame showed the ObjectNav target.
    pub fn target_visible(&self) -> bool {
        self.target_visible
    }

    /// GPS+compass: (ρ, φ) to a PointNav goal in the agent's frame; ρ in
    /// metres, φ in radians, positive to the agent's right. (0, 0) for ObjectNav.
    pub fn gps_compass(&self) -> [f32; 2] {
        match self.spec.goal {
            Goal::Point { x, z } => {
                let d = crate::sim::delta_in_frame(&self.pose, &Pose::new(x, z, self.pose.yaw));
                [(d[0] * d[0] + d[1] * d[1]).sqrt(), d[0].atan2(d[1])]
            }
            Goal::Object { .. } => [0.0, 0.0],
        }
    }

    /// The agent-state change Δs the last action caused, as an odometry
    /// sensor reads it (zeros at the episode's start).
    pub fn odometry(&self) -> [f32; 3] {
        self.odometry
    }

    /// The camera of the last observed frame (None before the first).
    pub fn camera(&self) -> Option<&Camera> {
        self.camera.as_ref()
    }

    /// Records what the agent sees now through `camera` (needed for
    /// ObjectNav success).
    pub fn observe_mask(&mut self, mask: &[u32], camera: &Camera) {
        self.camera = Some(*camera);
        if let Some(t) = self.target {
            let it = &self.assets.instance_target;
            let is_target = |id: &u32| it.get(*id as usize).copied().flatten() == Some(t);
            self.target_visible = mask.iter().any(is_target);
            let shown = self.target_visible.then(|| {
                let mut ids: Vec<u32> = mask.iter().copied().filter(is_target).collect();
                ids.sort_unstable();
                ids.dedup();
                ids
            });
            self.exploration
                .get_mut()
                .expect("the exploration lock is never held across a panic")
                .observe(self.pose, camera, shown.into_iter().flatten());
        }
    }

    /// ObjectNav: the record of what this episode's frames showed.
    pub fn exploration(&self) -> MutexGuard<'_, Exploration> {
        self.exploration
            .lock()
            .expect("the exploration lock is never held across a panic")
    }

    /// Whether `End` now would succeed (the goal rule on the state the
    /// agent is in: what OSR counts, and what an oracle stop reads).
    pub fn succeeded_at_end(&self) -> bool {
        match &self.spec.goal {
            Goal::Point { .. } => self.distance <= self.cfg.pointnav_success_distance,
            Goal::Object { category } => {
                self.target_visible
                    && self
                        .assets
                        .distance_to_category(category, self.pose.x, self.pose.z)
                        <= self.cfg.objectnav_success_distance
            }
        }
    }

    /// Applies one action. Returns (reward, terminated, truncated, info).
    pub fn step(&mut self, action: usize) -> (f32, bool, bool, NavInfo) {
        assert!(
            action < NUM_ACTIONS,
            "action {action} out of range 0..{NUM_ACTIONS}"
        );
        assert!(
            !self.done,
            "episode {} stepped after it ended",
            self.spec.id
        );
        // Checked on the state the agent chose in, so that `End` there is
        // exactly what it would have scored (success implies oracle success).
        // ObjectNav success needs the frame the agent saw, so whether an
        // action left the goal is known only at the next step: the last
        // action of a truncated episode is not counted in `left_goal`.
        let at_goal = self.succeeded_at_end();
        if self.acted_at_goal && !at_goal {
            self.left_goal += 1;
        }
        if at_goal {
            self.first_reached.get_or_insert(self.steps);
        }
        self.acted_at_goal = at_goal && action != END;
        self.steps_at_goal += self.acted_at_goal as u32;
        let (drift_m, drift_r) = self.spec.drift_at(self.steps);
        if self.spec.disabled & (1 << action) != 0 {
            self.disabled_uses[action] += 1;
        }
        let grid = &self.assets.grid;
        let motion = apply_action(
            &mut self.pose,
            action,
            Drift {
                m: drift_m,
                r: drift_r,
                disabled: self.spec.disabled,
            },
            &self.cfg.noise,
            &mut self.rng,
            |x, z| grid.is_free(x, z),
        );
        self.steps += 1;
        self.path_length += motion.travelled;
        self.collisions += motion.collided as u32;
        self.odometry = motion.delta;
        self.turning = match Action::from_index(action) {
            Some(Action::Rotate(_)) => {
                let run = self.turning.map_or(0.0, |t| t.1);
                Some((motion.delta[2], run + motion.delta[2].abs()))
            }
            _ => None,
        };
        let previous = self.distance;
        self.distance = self.field.at(self.pose.x, self.pose.z);
        let terminated = action == END;
        let success = terminated && self.succeeded_at_end();
        // Only tracked when paid: every other run skips the set on this hot path.
        let new_cell = self.cfg.coverage_reward > 0.0
            && self.visited.insert(coverage_cell(self.pose.x, self.pose.z));
        let reward = -self.cfg.step_penalty
            + (previous - self.distance)
            + if new_cell {
                self.cfg.coverage_reward
            } else {
                0.0
            }
            + if success {
                self.cfg.success_reward
            } else {
                0.0
            };
        self.total_reward += reward;
        let truncated = !terminated && self.steps >= self.cfg.max_steps;
        self.done = terminated || truncated;
        let episode = self.done.then(|| self.metrics(success));
        let info = NavInfo {
            action,
            motion,
            pose: self.pose,
            distance: self.distance,
            success,
            episode,
        };
        (reward, terminated, truncated, info)
    }

    fn metrics(&self, success: bool) -> EpisodeMetrics {
        let shortest = if self.spec.geodesic > 0.0 {
            self.spec.geodesic
        } else {
            self.start_distance
        };
        let disabled: Vec<u32> = (0..NUM_ACTIONS)
            .filter(|&a| self.spec.disabled & (1 << a) != 0)
            .map(|a| self.disabled_uses[a])
            .collect();
        EpisodeMetrics {
            id: self.spec.id,
            success,
            oracle_success: self.first_reached.is_some(),
            first_reached: self.first_reached,
            steps_at_goal: self.steps_at_goal,
            left_goal: self.left_goal,
            spl: spl(success, shortest, self.path_length),
            soft_spl: soft_spl(
                self.start_distance,
                self.distance,
                shortest,
                self.path_length,
            ),
            path_length: self.path_length,
            shortest_path: shortest,
            episode_length: self.steps,
            total_reward: self.total_reward,
            final_distance: self.distance,
            disabled_uses: disabled.iter().sum(),
            max_disabled_uses: disabled.iter().copied().max().unwrap_or(0),
            collisions: self.collisions,
        }
    }
}
