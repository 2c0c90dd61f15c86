//! The paper's modified MPE particle world, state-only: PointNav (drive a
//! point mass to a target) and ObjectPush (push a ball onto a target).
//!
//! This file holds the shared vocabulary: the config, the 12 actions and
//! the drift rotation, observation / info types. Episode specs and start
//! sampling are in [`spec`], physics in [`physics`], the single env in
//! [`env`], the batched env in [`vec_env`], scripted oracle controllers in
//! [`scripted`] and the throughput benchmark in [`bench`].
//!
//! Choices where the paper (Appendix F) and the calibration
//! (docs/PROTOCOL.md §Particle calibration) are silent (all documented here once):
//! - Walls: every body's centre is clamped to `[-h + size, h - size]` (the
//!   whole disc stays in the arena `[-h, h]²`) and the velocity component
//!   pointing into the wall is zeroed (inelastic, no bounce). MPE itself has
//!   no walls.
//! - Starts: agent and target uniform in `[-start_extent, start_extent]²`,
//!   the ball in `[-ball_extent, ball_extent]²` (kept off the walls so it can
//!   be pushed in any direction); agent–goal and ball–target at least
//!   `min_start_separation` apart, agent–ball at least sizes +
//!   `min_start_separation` apart. Rejection sampling from a ChaCha8 stream
//!   seeded by `spec.seed`. Velocities start at zero.
//! - ObjectPush observation follows the paper's list (agent pos, agent vel,
//!   ball pos, ball vel, GPS) with the GPS being `target - ball`.
//! - Contact: MPE's softplus force exactly, except that it is set to zero
//!   beyond 30 margins of clearance (it is < 1e-14 there), so a ball that
//!   is not touched stays exactly still.
//! - Success is checked after every step (never at reset; starts are at
//!   least `min_start_separation` > `success_radius` away). Physics runs
//!   in f32.

pub mod bench;
pub mod env;
pub mod physics;
pub mod scripted;
pub mod spec;
pub mod vec_env;

pub use bench::{bench_particle, ParticleBench};
pub use env::ParticleEnv;
pub use spec::{ParticleSpec, ParticleStart};
pub use vec_env::{ParticleVecEnv, SpecSource};

use serde::{Deserialize, Serialize};

/// Largest observation (ObjectPush).
pub const OBS_MAX: usize = 10;
/// PointNav: `[pos(2), vel(2), goal - pos(2)]`.
pub const POINTNAV_OBS_DIM: usize = 6;
/// ObjectPush: `[agent pos(2), agent vel(2), ball pos(2), ball vel(2), target - ball(2)]`.
pub const OBJECTPUSH_OBS_DIM: usize = 10;
/// Δs of the agent: `[Δpos(2), Δvel(2)]`.
pub const DELTA_DIM: usize = 4;

/// The 12 actions (accelerations before drift and sensitivity), in index
/// order: 0..=5 along x (+0.2, -0.2, +0.5, -0.5, +0.8, -0.8), 6..=11 along y
/// (same magnitudes and signs).
pub const ACTIONS: [[f32; 2]; 12] = [
    [0.2, 0.0],
    [-0.2, 0.0],
    [0.5, 0.0],
    [-0.5, 0.0],
    [0.8, 0.0],
    [-0.8, 0.0],
    [0.0, 0.2],
    [0.0, -0.2],
    [0.0, 0.5],
    [0.0, -0.5],
    [0.0, 0.8],
    [0.0, -0.8],
];
pub const NUM_ACTIONS: usize = ACTIONS.len();

/// Training drift range of the paper: `d_r ~ U(-90°, 90°)`.
pub const TRAIN_DRIFT_DEG: (f32, f32) = (-90.0, 90.0);
/// The paper's unseen evaluation drifts.
pub const EVAL_DRIFTS_DEG: [f32; 7] = [120.0, -120.0, 135.0, -135.0, 150.0, -150.0, 180.0];

/// Applies the rotation drift as the paper writes it (Appendix F, Eq. 1):
/// `a_env = [[cos d, sin d], [-sin d, cos d]] a`. With x right and y up a
/// positive `d` turns the acceleration clockwise (`(1, 0)` at 90° → `(0, -1)`).
#[inline]
pub fn drift_accel(a: [f32; 2], cos_d: f32, sin_d: f32) -> [f32; 2] {
    [cos_d * a[0] + sin_d * a[1], -sin_d * a[0] + cos_d * a[1]]
}

/// `(cos d, sin d)` of a drift in degrees; exact at multiples of 90° so that
/// 180° is an exact reversal.
pub fn drift_cos_sin(drift_deg: f32) -> (f32, f32) {
    let d = (drift_deg as f64).rem_euclid(360.0);
    for (deg, c, s) in [
        (0.0, 1.0, 0.0),
        (90.0, 0.0, 1.0),
        (180.0, -1.0, 0.0),
        (270.0, 0.0, -1.0),
        (360.0, 1.0, 0.0),
    ] {
        if d == deg {
            return (c, s);
        }
    }
    let r = d.to_radians();
    (r.cos() as f32, r.sin() as f32)
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ParticleTask {
    PointNav,
    ObjectPush,
}

impl ParticleTask {
    pub fn obs_dim(self) -> usize {
        match self {
            ParticleTask::PointNav => POINTNAV_OBS_DIM,
            ParticleTask::ObjectPush => OBJECTPUSH_OBS_DIM,
        }
    }
    pub fn name(self) -> &'static str {
        match self {
            ParticleTask::PointNav => "point_nav",
            ParticleTask::ObjectPush => "object_push",
        }
    }
}

/// World and task constants. Defaults: the calibration's point mass and
/// MPE's defaults for sizes, masses and contact.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ParticleConfig {
    /// Integration time step of one env step (MPE `world.dt`; default 0.1).
    pub dt: f32,
    /// Fraction of velocity lost per step (MPE `world.damping`).
    pub damping: f32,
    /// Force = action acceleration × sensitivity (MPE's `u * sensitivity`).
    pub accel_sensitivity: f32,
    /// The arena is `[-arena_half, arena_half]²`.
    pub arena_half: f32,
    /// Success: agent→goal (PointNav) or ball→target (ObjectPush) within this (default 0.1).
    pub success_radius: f32,
    /// Steps after which an episode that has not succeeded is truncated (default 100).
    pub max_steps: u32,
    /// Agent disc radius (MPE `size`; default 0.05).
    pub agent_size: f32,
    /// Agent mass: the force is divided by it (default 1).
    pub agent_mass: f32,
    /// Ball disc radius, ObjectPush only (default 0.05).
    pub ball_size: f32,
    /// Ball mass, ObjectPush only (default 1).
    pub ball_mass: f32,
    /// Scale of MPE's softplus contact force on agent and ball (default 100; 0: no contact).
    pub contact_force: f32,
    /// Length scale `k` of the softplus contact, smaller is stiffer (MPE's; default 1e-3).
    pub contact_margin: f32,
    /// Reward added on the step that succeeds (default 10).
    pub success_bonus: f32,
    /// Agent and target starts are drawn in `[-start_extent, start_extent]²`.
    pub start_extent: f32,
    /// Ball starts are drawn in `[-ball_extent, ball_extent]²`.
    pub ball_extent: f32,
    /// Least start distance agent–goal and ball–target, and least gap between the agent's
    /// and the ball's discs (default 0.2).
    pub min_start_separation: f32,
    /// ObjectPush only: reward per metre the agent closes on the ball, a
    /// potential-based shaping term (Ng et al. 1999: it leaves the optimal
    /// policy unchanged) for a reward that is otherwise zero until the
    /// first contact. 0 is the plain task reward.
    pub approach_reward: f32,
}

impl Default for ParticleConfig {
    fn default() -> Self {
        Self {
            dt: 0.1,
            damping: 0.25,
            accel_sensitivity: 2.5,
            arena_half: 1.0,
            success_radius: 0.1,
            max_steps: 100,
            agent_size: 0.05,
            agent_mass: 1.0,
            ball_size: 0.05,
            ball_mass: 1.0,
            contact_force: 1e2,
            contact_margin: 1e-3,
            success_bonus: 10.0,
            start_extent: 0.9,
            ball_extent: 0.6,
            min_start_separation: 0.2,
            approach_reward: 0.0,
        }
    }
}

/// A config or spec value that cannot work; `field` names it.
#[derive(Clone, Debug, PartialEq, thiserror::Error)]
#[error("invalid particle config: `{field}` {reason}")]
pub struct ParticleConfigError {
    pub field: &'static str,
    pub reason: String,
}

fn bad(field: &'static str, reason: impl Into<String>) -> ParticleConfigError {
    ParticleConfigError {
        field,
        reason: reason.into(),
    }
}

impl ParticleConfig {
    pub fn validate(&self) -> Result<(), ParticleConfigError> {
        let pos = |field: &'static str, v: f32| {
            if v.is_finite() && v > 0.0 {
                Ok(())
            } else {
                Err(bad(field, format!("must be finite and > 0, got {v}")))
            }
        };
        pos("dt", self.dt)?;
        if !(self.damping >= 0.0 && self.damping < 1.0) {
            return Err(bad(
                "damping",
                format!("must be in [0, 1), got {}", self.damping),
            ));
        }
        pos("accel_sensitivity", self.accel_sensitivity)?;
        pos("arena_half", self.arena_half)?;
        pos("success_radius", self.success_radius)?;
        if self.max_steps == 0 {
            return Err(bad("max_steps", "must be > 0"));
        }
        pos("agent_size", self.agent_size)?;
        pos("agent_mass", self.agent_mass)?;
        pos("ball_size", self.ball_size)?;
        pos("ball_mass", self.ball_mass)?;
        if !(self.contact_force.is_finite() && self.contact_force >= 0.0) {
            return Err(bad(
                "contact_force",
                format!("must be finite and >= 0, got {}", self.contact_force),
            ));
        }
        pos("contact_margin", self.contact_margin)?;
        if !self.success_bonus.is_finite() {
            return Err(bad("success_bonus", "must be finite"));
        }
        if !(self.approach_reward.is_finite() && self.approach_reward >= 0.0) {
            return Err(bad(
                "approach_reward",
                format!("must be finite and >= 0, got {}", self.approach_reward),
            ));
        }
        pos("start_extent", self.start_extent)?;
        if self.start_extent > self.arena_half - self.agent_size {
            return Err(bad(
                "start_extent",
                "must leave the agent inside the arena (<= arena_half - agent_size)",
            ));
        }
        pos("ball_extent", self.ball_extent)?;
        if self.ball_extent > self.arena_half - self.ball_size {
            return Err(bad(
                "ball_extent",
                "must leave the ball inside the arena (<= arena_half - ball_size)",
            ));
        }
        // Above the success radius so no episode starts solved; below the
        // box extents so rejection sampling stays cheap.
        if !(self.min_start_separation > self.success_radius
            && self.min_start_separation < self.ball_extent.min(self.start_extent))
        {
            return Err(bad(
                "min_start_separation",
                "must be in (success_radius, min(start_extent, ball_extent))",
            ));
        }
        Ok(())
    }
}

/// A fixed-size observation (no heap); `as_slice` gives the task's dims.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ParticleObs {
    pub data: [f32; OBS_MAX],
    pub dim: usize,
}

impl ParticleObs {
    pub fn as_slice(&self) -> &[f32] {
        &self.data[..self.dim]
    }
}

/// End-of-episode summary (on the step that terminates or truncates).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct EpisodeSummary {
    pub success: bool,
    pub steps: u32,
    pub total_reward: f32,
    /// Agent→goal (PointNav) or ball→target (ObjectPush) at the end.
    pub final_distance: f32,
}

/// Per-step info.
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub struct ParticleInfo {
    /// The agent's true state change over this step, `[Δpos(2), Δvel(2)]`,
    /// raw (world frame = the point mass's own frame: it has no heading).
    /// This is the forward-loss target; the calibration prototype found scaling
    /// it ×10 helped (docs/PROTOCOL.md §Particle calibration) — that scaling is
    /// the trainer's business, not done here.
    pub delta: [f32; DELTA_DIM],
    pub success: bool,
    /// Steps taken in this episode, this one included.
    pub steps: u32,
    /// Current task distance (agent→goal or ball→target).
    pub distance: f32,
    pub episode: Option<EpisodeSummary>,
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn default_config_is_valid_and_roundtrips() {
        let c = ParticleConfig::default();
        c.validate().unwrap();
        let s = serde_json::to_string(&c).unwrap();
        assert_eq!(serde_json::from_str::<ParticleConfig>(&s).unwrap(), c);
        // Missing fields fall back to the defaults.
        let partial: ParticleConfig = serde_json::from_str(r#"{"dt": 0.05}"#).unwrap();
        assert_eq!(partial.dt, 0.05);
        assert_eq!(partial.damping, 0.25);
    }

    #[test]
    fn validation_names_the_field() {
        type Edit = Box<dyn Fn(&mut ParticleConfig)>;
        let cases: Vec<(&str, Edit)> = vec![
            ("dt", Box::new(|c| c.dt = 0.0)),
            ("damping", Box::new(|c| c.damping = 1.0)),
            (
                "accel_sensitivity",
                Box::new(|c| c.accel_sensitivity = -1.0),
            ),
            ("success_radius", Box::new(|c| c.success_radius = f32::NAN)),
            ("max_steps", Box::new(|c| c.max_steps = 0)),
            ("ball_mass", Box::new(|c| c.ball_mass = 0.0)),
            ("contact_margin", Box::new(|c| c.contact_margin = 0.0)),
            ("start_extent", Box::new(|c| c.start_extent = 0.99)),
            (
                "min_start_separation",
                Box::new(|c| c.min_start_separation = 5.0),
            ),
        ];
        for (field, edit) in cases {
            let mut c = ParticleConfig::default();
            edit(&mut c);
            let err = c.validate().unwrap_err();
            assert_eq!(err.field, field);
            assert!(err.to_string().contains(field), "{err}");
        }
    }

    #[test]
    fn drift_matrix_sign_convention() {
        // Hand-computed: d = 90°, a = (0.5, 0.2) → (cos·ax + sin·ay, -sin·ax + cos·ay) = (0.2, -0.5).
        let (c, s) = drift_cos_sin(90.0);
        assert_eq!(drift_accel([0.5, 0.2], c, s), [0.2, -0.5]);
        let (c, s) = drift_cos_sin(180.0);
        assert_eq!(drift_accel([0.5, 0.2], c, s), [-0.5, -0.2]);
        let (c, s) = drift_cos_sin(-90.0);
        assert_eq!(drift_accel([0.5, 0.2], c, s), [-0.2, 0.5]);
        let (c, s) = drift_cos_sin(30.0);
        let r = drift_accel([1.0, 0.0], c, s);
        assert!((r[0] - 0.866_025_4).abs() < 1e-6 && (r[1] + 0.5).abs() < 1e-6);
    }
}
