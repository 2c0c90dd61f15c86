//! The agent and its 16 actions under drift, noise and disabled actions.
//!
//! `Move(d)` travels `d + d_m + n_d` along the heading in 0.01 m sub-steps
//! and stops at the first collision (so any drifted distance is realisable,
//! as in Habitat); `Rotate(θ)` turns `θ + d_r + n_θ` clockwise; a disabled
//! action does nothing but still spends the step; `End` ends the episode.
//! Drift and the disabled set come from the episode spec, noise from its seed.

mod spec;

pub use spec::{parse_specs, read_specs, write_specs, DriftChange, EpisodeSpec, Goal, TaskKind};

use crate::camera::Pose;
use rand::Rng;
use serde::{Deserialize, Serialize};

/// Number of actions: 3 moves, 12 rotations, `End`.
pub const NUM_ACTIONS: usize = 16;
/// Index of `End`.
pub const END: usize = 15;
/// Nominal forward distances of actions 0..3, metres.
pub const MOVE_DISTANCES: [f32; 3] = [0.05, 0.15, 0.25];
/// Sub-step length of a move, metres.
pub const SUB_STEP: f32 = 0.01;

/// What action `i` nominally does.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Action {
    Move(f32),
    /// Clockwise degrees: 0, 30, ..., 330 (330 = 30 counter-clockwise).
    Rotate(f32),
    End,
}

impl Action {
    pub fn from_index(i: usize) -> Option<Action> {
        match i {
            0..=2 => Some(Action::Move(MOVE_DISTANCES[i])),
            3..=14 => Some(Action::Rotate(30.0 * (i - 3) as f32)),
            END => Some(Action::End),
            _ => None,
        }
    }

    /// "Move(0.25)", "Rotate(-30)" (counter-clockwise shown negative), "End".
    pub fn name(i: usize) -> String {
        match Action::from_index(i) {
            Some(Action::Move(d)) => format!("Move({d})"),
            Some(Action::Rotate(t)) => format!("Rotate({})", if t > 180.0 { t - 360.0 } else { t }),
            Some(Action::End) => "End".into(),
            None => format!("invalid({i})"),
        }
    }
}

/// Bitmask of the clockwise rotations 30..150° (the "right disabled" split).
pub const CLOCKWISE_ROTATIONS: u16 = 0b11111 << 4;
/// Bitmask of the counter-clockwise rotations -30..-150° (= 330..210°).
pub const COUNTER_CLOCKWISE_ROTATIONS: u16 = 0b11111 << 10;

/// Actuator noise (RoboTHOR's defaults).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct Noise {
    /// Std of the added move distance, metres.
    pub move_std: f32,
    /// Std of the added rotation, degrees.
    pub rotate_std: f32,
}

impl Default for Noise {
    fn default() -> Self {
        Noise {
            move_std: 0.005,
            rotate_std: 0.5,
        }
    }
}

/// One standard normal draw (Box–Muller; one value per call keeps the
/// stream simple to reproduce).
pub fn gaussian(rng: &mut impl Rng) -> f32 {
    let u1: f32 = rng.random::<f32>().max(f32::MIN_POSITIVE);
    let u2: f32 = rng.random();
    (-2.0 * u1.ln()).sqrt() * (std::f32::consts::TAU * u2).cos()
}

/// `std · N(0, 1)`; no draw at all when `std` is 0, so noiseless
/// predictions (the oracle's) cost no random numbers.
fn draw(std: f32, rng: &mut impl Rng) -> f32 {
    if std == 0.0 {
        0.0
    } else {
        std * gaussian(rng)
    }
}

/// The true effect of one step, in the frame of the pose before it.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct Motion {
    /// Δs = (dx to the agent's right, dz forward, dyaw clockwise degrees):
    /// the forward-loss target.
    pub delta: [f32; 3],
    pub collided: bool,
    /// Distance actually travelled, metres.
    pub travelled: f32,
}

/// Wraps degrees into [0, 360).
pub fn wrap_degrees(a: f32) -> f32 {
    let w = a.rem_euclid(360.0);
    if w >= 360.0 {
        0.0
    } else {
        w
    }
}

/// Signed smallest difference `b - a` in degrees, in (-180, 180].
pub fn angle_diff(a: f32, b: f32) -> f32 {
    let d = (b - a).rem_euclid(360.0);
    if d > 180.0 {
        d - 360.0
    } else {
        d
    }
}

/// What changed about the actions in an episode: the paper's drift
/// (`d_m` metres, `d_r` degrees) and the disabled set (bit i: action i).
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct Drift {
    pub m: f32,
    pub r: f32,
    pub disabled: u16,
}

impl Drift {
    pub fn new(m: f32, r: f32) -> Drift {
        Drift { m, r, disabled: 0 }
    }
}

/// Applies action `i` to `pose`. `free(x, z)` says whether the agent's
/// centre may stand at a point. `End` and disabled actions leave the pose.
pub fn apply_action(
    pose: &mut Pose,
    i: usize,
    drift: Drift,
    noise: &Noise,
    rng: &mut impl Rng,
    free: impl Fn(f32, f32) -> bool,
) -> Motion {
    let before = *pose;
    let mut motion = Motion::default();
    if drift.disabled & (1 << i) != 0 {
        return motion;
    }
    match Action::from_index(i) {
        Some(Action::Move(d)) => {
            let total = d + drift.m + draw(noise.move_std, rng);
            let n = (total.abs() / SUB_STEP).ceil().max(1.0) as usize;
            let step = total / n as f32;
            let f = before.forward();
            for _ in 0..n {
                let (x, z) = (pose.x + f.x * step, pose.z + f.z * step);
                if !free(x, z) {
                    motion.collided = true;
                    break;
                }
                pose.x = x;
                pose.z = z;
            }
        }
        Some(Action::Rotate(t)) => {
            pose.yaw = wrap_degrees(pose.yaw + t + drift.r + draw(noise.rotate_std, rng));
        }
        Some(Action::End) | None => {}
    }
    motion.delta = delta_in_frame(&before, pose);
    motion.travelled = ((pose.x - before.x).powi(2) + (pose.z - before.z).powi(2)).sqrt();
    motion
}

/// The change from `a` to `b` seen from `a`: (right, forward, dyaw).
pub fn delta_in_frame(a: &Pose, b: &Pose) -> [f32; 3] {
    let (dx, dz) = (b.x - a.x, b.z - a.z);
    let r = a.yaw.to_radians();
    let (s, c) = r.sin_cos();
    // forward = (sin, -cos), right = (cos, sin) in (x, z).
    [dx * c + dz * s, dx * s - dz * c, angle_diff(a.yaw, b.yaw)]
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    fn rng() -> rand_chacha::ChaCha8Rng {
        rand_chacha::ChaCha8Rng::seed_from_u64(3)
    }

    #[test]
    fn action_table_matches_the_paper() {
        assert_eq!(Action::from_index(0), Some(Action::Move(0.05)));
        assert_eq!(Action::from_index(2), Some(Action::Move(0.25)));
        assert_eq!(Action::from_index(3), Some(Action::Rotate(0.0)));
        assert_eq!(Action::from_index(14), Some(Action::Rotate(330.0)));
        assert_eq!(Action::from_index(15), Some(Action::End));
        assert_eq!(Action::from_index(16), None);
        assert_eq!(Action::name(14), "Rotate(-30)");
        // Right disabled = Rotate(30..150) = indices 4..=8; left = Rotate(210..330) = 10..=14.
        assert_eq!((4..=8).map(|i| 1u16 << i).sum::<u16>(), CLOCKWISE_ROTATIONS);
        assert_eq!(
            (10..=14).map(|i| 1u16 << i).sum::<u16>(),
            COUNTER_CLOCKWISE_ROTATIONS
        );
    }

    #[test]
    fn move_drift_mean_is_nominal_plus_drift() {
        let mut r = rng();
        let n = 4000;
        let mut sum = 0.0;
        for _ in 0..n {
            let mut p = Pose::new(0.0, 0.0, 37.0);
            let m = apply_action(
                &mut p,
                2,
                Drift::new(0.1, 0.0),
                &Noise::default(),
                &mut r,
                |_, _| true,
            );
            sum += m.delta[1];
            assert!(m.delta[0].abs() < 1e-4, "no sideways motion: {:?}", m.delta);
        }
        let mean = sum / n as f32;
        assert!((mean - 0.35).abs() < 0.001, "mean {mean}");
    }

    #[test]
    fn negative_drift_moves_backwards_and_rotation_drift_adds() {
        let none = Noise {
            move_std: 0.0,
            rotate_std: 0.0,
        };
        let mut p = Pose::new(1.0, 1.0, 0.0);
        let m = apply_action(
            &mut p,
            0,
            Drift::new(-0.1, 0.0),
            &none,
            &mut rng(),
            |_, _| true,
        );
        assert!((m.delta[1] + 0.05).abs() < 1e-5, "{m:?}");
        assert!(
            (p.z - 1.05).abs() < 1e-5,
            "yaw 0 faces -z, so backwards is +z"
        );
        let mut p = Pose::new(0.0, 0.0, 350.0);
        let m = apply_action(
            &mut p,
            4,
            Drift::new(0.0, 45.0),
            &none,
            &mut rng(),
            |_, _| true,
        );
        assert!(
            (p.yaw - 65.0).abs() < 1e-4 && (m.delta[2] - 75.0).abs() < 1e-4,
            "{p:?} {m:?}"
        );
    }

    #[test]
    fn disabled_actions_change_nothing_and_collisions_stop_the_move() {
        let mut p = Pose::new(0.0, 0.0, 90.0);
        let m = apply_action(
            &mut p,
            5,
            Drift {
                m: 0.0,
                r: 10.0,
                disabled: CLOCKWISE_ROTATIONS,
            },
            &Noise::default(),
            &mut rng(),
            |_, _| true,
        );
        assert_eq!(p, Pose::new(0.0, 0.0, 90.0));
        assert_eq!(m, Motion::default());
        // A wall at x = 0.1 stops a move along +x (yaw 90) before it.
        let none = Noise {
            move_std: 0.0,
            rotate_std: 0.0,
        };
        let m = apply_action(&mut p, 2, Drift::default(), &none, &mut rng(), |x, _| {
            x < 0.1
        });
        assert!(m.collided && p.x < 0.1 && p.x > 0.08, "{p:?}");
        assert!((m.travelled - p.x).abs() < 1e-6);
    }

    #[test]
    fn same_seed_same_noise() {
        let run = |seed| {
            let mut r = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
            let mut p = Pose::new(0.0, 0.0, 0.0);
            for i in [2, 5, 1, 9, 0] {
                apply_action(
                    &mut p,
                    i,
                    Drift::new(0.02, 3.0),
                    &Noise::default(),
                    &mut r,
                    |_, _| true,
                );
            }
            p
        };
        assert_eq!(run(1), run(1));
        assert_ne!(run(1), run(2));
    }

    #[test]
    fn delta_is_in_the_agent_frame() {
        // Facing +x (yaw 90), moving +x is forward, +z is to the right.
        let a = Pose::new(0.0, 0.0, 90.0);
        let d = delta_in_frame(&a, &Pose::new(1.0, 0.5, 80.0));
        assert!(
            (d[0] - 0.5).abs() < 1e-6 && (d[1] - 1.0).abs() < 1e-6 && (d[2] + 10.0).abs() < 1e-4,
            "{d:?}"
        );
    }
}
