//! MPE point-mass dynamics (PettingZoo `mpe/_mpe_utils/core.py`,
//! `World.step`): forces from actions and soft contacts, then
//! `vel *= 1 - damping; vel += force / mass * dt; pos += vel * dt`,
//! followed by this project's inelastic arena walls.

use super::ParticleConfig;

/// One disc's kinematic state.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct Body {
    pub pos: [f32; 2],
    pub vel: [f32; 2],
}

/// Beyond this many margins of clearance the softplus contact force is
/// below 1e2 · e^-30 · 1e-3 ≈ 1e-14 (invisible in f32 next to any real
/// force), so it is set to exactly zero: far-apart bodies never interact
/// and the `exp` is skipped on the hot path.
const CONTACT_CUTOFF_MARGINS: f32 = 30.0;

/// Numerically stable `ln(1 + e^x)` (MPE's `np.logaddexp(0, x)`).
#[inline]
fn softplus(x: f32) -> f32 {
    if x > 15.0 {
        x + (-x).exp().ln_1p()
    } else {
        x.exp().ln_1p()
    }
}

/// MPE's `get_collision_force`: the force on `a` from `b` (the force on `b`
/// is its negative): `contact_force · softplus(-(dist - dist_min)/k) · k ·
/// (a - b)/dist`. Coincident centres (MPE would produce NaN) push `a`
/// along +x so the result stays finite.
#[inline]
pub fn contact_force(a: &Body, b: &Body, dist_min: f32, cfg: &ParticleConfig) -> [f32; 2] {
    let dx = a.pos[0] - b.pos[0];
    let dy = a.pos[1] - b.pos[1];
    let d2 = dx * dx + dy * dy;
    let k = cfg.contact_margin;
    let reach = dist_min + CONTACT_CUTOFF_MARGINS * k;
    if d2 > reach * reach {
        return [0.0, 0.0];
    }
    let dist = d2.sqrt();
    let penetration = softplus(-(dist - dist_min) / k) * k;
    let mag = cfg.contact_force * penetration;
    if dist < 1e-9 {
        return [mag, 0.0];
    }
    [mag * dx / dist, mag * dy / dist]
}

/// MPE's `integrate_state` for one body, then the wall: the centre is
/// clamped to `±(arena_half - size)` and a velocity component pushing into
/// the wall is zeroed.
#[inline]
pub fn integrate(body: &mut Body, force: [f32; 2], mass: f32, size: f32, cfg: &ParticleConfig) {
    let keep = 1.0 - cfg.damping;
    let lim = cfg.arena_half - size;
    for (i, f) in force.into_iter().enumerate() {
        let mut v = body.vel[i] * keep + f / mass * cfg.dt;
        let mut p = body.pos[i] + v * cfg.dt;
        if p > lim {
            p = lim;
            v = v.min(0.0);
        } else if p < -lim {
            p = -lim;
            v = v.max(0.0);
        }
        body.vel[i] = v;
        body.pos[i] = p;
    }
}

/// One world step. `accel` is the drifted action acceleration; its force is
/// `accel · accel_sensitivity` (MPE's `u · sensitivity`). With a ball, the
/// contact force is computed from the pre-step positions and applied equal
/// and opposite; the ball gets no other force.
#[inline]
pub fn step_world(
    agent: &mut Body,
    ball: Option<&mut Body>,
    accel: [f32; 2],
    cfg: &ParticleConfig,
) {
    let s = cfg.accel_sensitivity;
    let mut fa = [accel[0] * s, accel[1] * s];
    if let Some(ball) = ball {
        let fc = contact_force(agent, ball, cfg.agent_size + cfg.ball_size, cfg);
        fa[0] += fc[0];
        fa[1] += fc[1];
        integrate(ball, [-fc[0], -fc[1]], cfg.ball_mass, cfg.ball_size, cfg);
    }
    integrate(agent, fa, cfg.agent_mass, cfg.agent_size, cfg);
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn one_step_from_rest_matches_hand_computed_mpe_update() {
        let cfg = ParticleConfig::default();
        let mut a = Body {
            pos: [0.1, -0.2],
            vel: [0.0, 0.0],
        };
        step_world(&mut a, None, [0.8, 0.0], &cfg);
        // force = 0.8·2.5 = 2.0; v = 0·0.75 + 2.0/1·0.1 = 0.2; p = 0.1 + 0.2·0.1 = 0.12.
        assert!((a.vel[0] - 0.2).abs() < 1e-7 && a.vel[1] == 0.0);
        assert!((a.pos[0] - 0.12).abs() < 1e-7 && a.pos[1] == -0.2);
        // Second step: v = 0.2·0.75 + 0.2 = 0.35; p = 0.12 + 0.035 = 0.155.
        step_world(&mut a, None, [0.8, 0.0], &cfg);
        assert!((a.vel[0] - 0.35).abs() < 1e-6 && (a.pos[0] - 0.155).abs() < 1e-6);
    }

    #[test]
    fn mass_divides_the_force() {
        let cfg = ParticleConfig {
            agent_mass: 2.0,
            ..Default::default()
        };
        let mut a = Body::default();
        step_world(&mut a, None, [0.0, -0.4], &cfg);
        assert!((a.vel[1] + 0.05).abs() < 1e-7, "{:?}", a.vel);
    }

    #[test]
    fn damping_decays_velocity_geometrically() {
        let cfg = ParticleConfig::default();
        let mut a = Body {
            pos: [0.0, 0.0],
            vel: [0.3, -0.1],
        };
        let mut expect_pos = [0.0f64, 0.0];
        for k in 1..=20 {
            step_world(&mut a, None, [0.0, 0.0], &cfg);
            let f = 0.75f64.powi(k);
            assert!((a.vel[0] as f64 - 0.3 * f).abs() < 1e-6, "k={k}");
            assert!((a.vel[1] as f64 + 0.1 * f).abs() < 1e-6, "k={k}");
            expect_pos[0] += 0.3 * f * 0.1;
            expect_pos[1] -= 0.1 * f * 0.1;
        }
        assert!((a.pos[0] as f64 - expect_pos[0]).abs() < 1e-5);
        assert!((a.pos[1] as f64 - expect_pos[1]).abs() < 1e-5);
    }

    #[test]
    fn contact_force_is_mpe_softplus_and_opposite() {
        let cfg = ParticleConfig::default();
        let a = Body {
            pos: [0.0, 0.0],
            vel: [0.0; 2],
        };
        let b = Body {
            pos: [0.09, 0.0],
            vel: [0.0; 2],
        };
        // penetration 0.01 = 10 margins: 1e2 · ln(1 + e^10) · 1e-3, pointing from b to a (-x).
        let f = contact_force(&a, &b, 0.1, &cfg);
        let expect = 100.0 * (1.0 + 10f64.exp()).ln() * 1e-3;
        assert!((f[0] as f64 + expect).abs() < 1e-5, "{f:?}");
        assert!(f[1].abs() < 1e-9);
        let g = contact_force(&b, &a, 0.1, &cfg);
        assert_eq!(g, [-f[0], -f[1]]);
        let far = Body {
            pos: [0.5, 0.5],
            vel: [0.0; 2],
        };
        assert_eq!(contact_force(&a, &far, 0.1, &cfg), [0.0, 0.0]);
        let same = contact_force(&a, &a, 0.1, &cfg);
        assert!(same[0].is_finite() && same[0] > 0.0);
    }

    #[test]
    fn walls_are_inelastic_and_keep_the_disc_inside() {
        let cfg = ParticleConfig::default();
        let mut a = Body {
            pos: [0.94, -0.94],
            vel: [0.8, -0.8],
        };
        step_world(&mut a, None, [0.8, 0.0], &cfg);
        assert_eq!(a.pos, [0.95, -0.95]);
        assert_eq!(a.vel, [0.0, 0.0]);
        // Leaving the wall works at once.
        step_world(&mut a, None, [-0.8, 0.0], &cfg);
        assert!(a.pos[0] < 0.95 && a.vel[0] < 0.0);
    }
}
