//! The simulator end to end on shipped houses: free space is never left,
//! episodes replay exactly, rewards and success follow the rules, the
//! vectorised env equals single envs, and an oracle that knows the drift
//! succeeds while a random policy does not.

use rand::{Rng, SeedableRng};
use render::camera::Camera;
use render::envs::nav::{NavEnv, VecNavEnv};
use render::envs::Env;
use render::gpu::Gpu;
use render::sim::{EpisodeSpec, Goal, TaskKind, CLOCKWISE_ROTATIONS, END};
use render::tasks::oracle::oracle_action;
use render::tasks::sampler::{sample_objectnav, sample_pointnav, DriftDist, SamplerConfig};
use render::tasks::{NavSim, SceneAssets, TaskConfig};
use std::sync::Arc;

fn scene(name: &str) -> String {
    format!("{}/../assets/scenes/{name}", env!("CARGO_MANIFEST_DIR"))
}

fn assets(name: &str) -> Arc<SceneAssets> {
    Arc::new(SceneAssets::load(std::path::Path::new(&scene(name)), &TaskConfig::default()).unwrap())
}

fn pointnav(
    a: &SceneAssets,
    name: &str,
    n: usize,
    seed: u64,
    drift: DriftDist,
) -> Vec<EpisodeSpec> {
    sample_pointnav(
        a,
        &scene(name),
        n,
        seed,
        &SamplerConfig::default(),
        &drift,
        0,
    )
    .unwrap()
}

#[test]
fn random_actions_under_random_drift_never_leave_free_space() {
    let cfg = Arc::new(TaskConfig::default());
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(11);
    let mut steps = 0;
    for name in [
        "train/house_1_000.glb",
        "val/house_2_001.glb",
        "test/house_3_002.glb",
    ] {
        let a = assets(name);
        for mut spec in pointnav(&a, name, 40, 3, DriftDist::NONE) {
            for _ in 0..10 {
                spec.drift_m = rng.random_range(-0.3..0.5);
                spec.drift_r = rng.random_range(-180.0..180.0);
                spec.disabled = rng.random::<u16>() & 0x7fff;
                spec.noise_seed = rng.random();
                let mut sim = NavSim::new(a.clone(), spec.clone(), cfg.clone()).unwrap();
                for _ in 0..60 {
                    sim.step(rng.random_range(0..END));
                    steps += 1;
                    assert!(
                        a.grid.is_free(sim.pose.x, sim.pose.z),
                        "left free space at {:?}",
                        sim.pose
                    );
                }
            }
        }
    }
    assert!(steps >= 70_000, "{steps} steps");
}

#[test]
fn specs_and_episodes_replay_exactly() {
    let name = "train/house_1_002.glb";
    let a = assets(name);
    let d = DriftDist {
        drift_m: (-0.05, 0.05),
        drift_r: (-15.0, 15.0),
        disabled: 0,
        random_disabled: 0.0,
        long_moves: 0.0,
    };
    let specs = pointnav(&a, name, 12, 5, d);
    assert_eq!(specs, pointnav(&a, name, 12, 5, d));
    assert_ne!(specs, pointnav(&a, name, 12, 6, d));
    assert!(specs
        .iter()
        .all(|s| s.geodesic >= 1.0 && s.geodesic <= 30.0));
    let run = |spec: &EpisodeSpec| {
        let mut sim =
            NavSim::new(a.clone(), spec.clone(), Arc::new(TaskConfig::default())).unwrap();
        let mut r = rand_chacha::ChaCha8Rng::seed_from_u64(1);
        (0..100)
            .map(|_| (sim.step(r.random_range(0..END)).0, sim.pose))
            .collect::<Vec<_>>()
    };
    assert_eq!(run(&specs[0]), run(&specs[0]));
    let mut other = specs[0].clone();
    other.noise_seed ^= 1;
    assert_ne!(run(&specs[0]), run(&other), "the noise seed matters");
}

/// `coverage_reward` is paid once per floor square: on the steps whose
/// pose enters a square the episode had not visited, never for turns in
/// place or for coming back.
#[test]
fn coverage_reward_is_paid_once_per_new_floor_square() {
    let name = "train/house_1_000.glb";
    let a = assets(name);
    let cfg = Arc::new(TaskConfig {
        coverage_reward: 1.0,
        ..Default::default()
    });
    let mut spec = pointnav(&a, name, 1, 9, DriftDist::NONE).remove(0);
    spec.noise_seed = 4;
    let mut sim = NavSim::new(a.clone(), spec.clone(), cfg).unwrap();
    let square = |x: f32, z: f32| {
        let c = render::tasks::COVERAGE_CELL;
        ((x / c).floor() as i32, (z / c).floor() as i32)
    };
    let mut seen = std::collections::HashSet::from([square(spec.start.x, spec.start.z)]);
    let mut paid = 0;
    // Ahead, a turn in place, ahead, ... and back the way it came.
    let plan = [2, 2, 5, 2, 2, 2, 2, 9, 2, 2, 2, 2, 2, 2];
    for &act in plan.iter() {
        let before = sim.distance();
        let (r, _, _, info) = sim.step(act);
        let bonus = r - (-0.01 + before - info.distance);
        let new = seen.insert(square(info.pose.x, info.pose.z));
        assert!(
            (bonus - if new { 1.0 } else { 0.0 }).abs() < 1e-4,
            "action {act}: bonus {bonus}, new square {new}"
        );
        paid += new as usize;
    }
    assert!(
        paid >= 2,
        "only {paid} new squares: the bonus went untested"
    );
}

#[test]
fn reward_success_and_disabled_action_accounting() {
    let name = "train/house_1_000.glb";
    let a = assets(name);
    let cfg = Arc::new(TaskConfig::default());
    let mut spec = pointnav(&a, name, 1, 9, DriftDist::NONE).remove(0);
    spec.noise_seed = 4;
    let mut sim = NavSim::new(a.clone(), spec.clone(), cfg.clone()).unwrap();
    let d0 = sim.distance();
    let (r, t, u, info) = sim.step(2);
    assert!(
        (r - (-0.01 + d0 - info.distance)).abs() < 1e-5,
        "reward {r}"
    );
    assert!(!t && !u && info.episode.is_none());
    // End far from the goal: terminated, no success.
    let (r, t, _, info) = sim.step(END);
    assert!(t && !info.success && (r - (-0.01)).abs() < 1e-5);
    let m = info.episode.unwrap();
    assert_eq!((m.success, m.spl, m.episode_length), (false, 0.0, 2));

    // Start on the goal: End succeeds with +10 and SPL 1.
    let Goal::Point { x, z } = spec.goal else {
        unreachable!()
    };
    let mut at_goal = spec.clone();
    at_goal.start.x = x;
    at_goal.start.z = z;
    at_goal.geodesic = 0.0;
    let mut sim = NavSim::new(a.clone(), at_goal, cfg.clone()).unwrap();
    let (r, _, _, info) = sim.step(END);
    assert!(info.success && (r - 9.99).abs() < 1e-4, "{r}");

    // Disabled actions: nothing moves, each use is counted.
    let mut dis = spec.clone();
    dis.disabled = CLOCKWISE_ROTATIONS;
    let mut sim = NavSim::new(a.clone(), dis, cfg.clone()).unwrap();
    let before = sim.pose;
    for act in [5, 5, 6] {
        let (_, _, _, info) = sim.step(act);
        assert_eq!(info.pose, before);
    }
    let m = sim.step(END).3.episode.unwrap();
    assert_eq!((m.disabled_uses, m.max_disabled_uses), (3, 2));

    // Bad specs are refused with the episode named.
    let mut bad = spec.clone();
    bad.start.x = -50.0;
    let err = NavSim::new(a.clone(), bad, cfg.clone())
        .err()
        .unwrap()
        .to_string();
    assert!(
        err.contains("episode 0") && err.contains("free space"),
        "{err}"
    );
    let mut bad = spec.clone();
    bad.goal = Goal::Point { x: -50.0, z: 0.0 };
    assert!(NavSim::new(a.clone(), bad, cfg.clone()).is_err());
    let mut bad = spec;
    bad.task = TaskKind::ObjectNav;
    assert!(
        NavSim::new(a, bad, cfg).is_err(),
        "task and goal must agree"
    );
}

#[test]
fn oracle_succeeds_under_unseen_drift_and_random_policy_does_not() {
    let name = "test/house_3_000.glb";
    let a = assets(name);
    let cfg = Arc::new(TaskConfig::default());
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(2);
    for drift in [
        DriftDist::fixed(0.0, 0.0),
        DriftDist::fixed(-0.1, 0.0),
        DriftDist::fixed(0.4, 0.0),
        DriftDist::fixed(0.0, 135.0),
        DriftDist {
            disabled: CLOCKWISE_ROTATIONS,
            ..DriftDist::fixed(0.2, 0.0)
        },
        DriftDist {
            random_disabled: 1.0,
            ..DriftDist::fixed(0.0, 0.0)
        },
        DriftDist {
            long_moves: 1.0,
            ..DriftDist::fixed(0.05, 0.0)
        },
    ] {
        let specs = pointnav(&a, name, 12, 21, drift);
        let (mut oracle, mut random) = (0, 0);
        for spec in &specs {
            let mut sim = NavSim::new(a.clone(), spec.clone(), cfg.clone()).unwrap();
            while !sim.is_done() {
                let act = oracle_action(&sim);
                if let (
                    _,
                    _,
                    _,
                    NavInfo {
                        episode: Some(m), ..
                    },
                ) = sim.step(act)
                {
                    oracle += m.success as usize;
                }
            }
            let mut sim = NavSim::new(a.clone(), spec.clone(), cfg.clone()).unwrap();
            while !sim.is_done() {
                if let Some(m) = sim.step(rng.random_range(0..16)).3.episode {
                    random += m.success as usize;
                }
            }
        }
        assert!(oracle >= 11, "{drift:?}: oracle succeeded {oracle}/12");
        assert!(random <= 2, "{drift:?}: random succeeded {random}/12");
    }
}

use render::tasks::NavInfo;

/// Random disabled sets: drawn at the asked rate, never every move, never
/// most of one rotation direction (the held-out splits disable all of one).
#[test]
fn random_disabled_sets_keep_the_goal_reachable_and_the_test_splits_unseen() {
    use render::sim::COUNTER_CLOCKWISE_ROTATIONS;
    use render::tasks::sampler::draw_random_disabled;
    let name = "train/house_1_002.glb";
    let a = assets(name);
    let none = DriftDist::fixed(0.0, 0.0);
    let all = DriftDist {
        random_disabled: 1.0,
        ..none
    };
    let half = DriftDist {
        random_disabled: 0.5,
        ..none
    };
    assert!(pointnav(&a, name, 40, 3, all)
        .iter()
        .all(|s| s.disabled != 0));
    let some = pointnav(&a, name, 40, 3, half)
        .iter()
        .filter(|s| s.disabled != 0)
        .count();
    assert!(
        (10..=30).contains(&some),
        "{some}/40 episodes disable actions"
    );
    // Long-move episodes: both shorter moves off, Move(0.25) always on,
    // whatever the random set drew.
    let long = DriftDist {
        long_moves: 1.0,
        ..all
    };
    for s in pointnav(&a, name, 40, 3, long) {
        assert_eq!(s.disabled & 0b111, 0b011, "{:#b}", s.disabled);
    }
    let some = pointnav(
        &a,
        name,
        40,
        3,
        DriftDist {
            long_moves: 0.5,
            ..none
        },
    )
    .iter()
    .filter(|s| s.disabled == 0b011)
    .count();
    assert!((10..=30).contains(&some), "{some}/40 long-move episodes");
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(9);
    let mut sizes = [0usize; 6];
    for _ in 0..20_000 {
        let m = draw_random_disabled(&mut rng);
        assert_ne!(m & 0b111, 0b111, "every move disabled");
        for dir in [CLOCKWISE_ROTATIONS, COUNTER_CLOCKWISE_ROTATIONS] {
            assert!((m & dir).count_ones() <= 2, "{m:#b}: most of one direction");
        }
        assert_eq!(m & (1 << END), 0, "End disabled");
        sizes[m.count_ones() as usize] += 1;
    }
    assert_eq!(sizes[0], 0);
    // Sets of 5 pass the rule a fifth of the time (600 of the 3,003).
    assert!(sizes[1..].iter().all(|&n| n > 600), "{sizes:?}");
}

/// Oracle success marks episodes that reached the goal, stopped or not;
/// `steps_at_goal` and `left_goal` count what the agent did there.
#[test]
fn oracle_success_counts_reaching_the_goal_without_stopping() {
    let name = "test/house_3_001.glb";
    let a = assets(name);
    let cfg = Arc::new(TaskConfig::default());
    let run = |spec: &EpisodeSpec, policy: &dyn Fn(&NavSim) -> usize| {
        let mut sim = NavSim::new(a.clone(), spec.clone(), cfg.clone()).unwrap();
        loop {
            if let Some(m) = sim.step(policy(&sim)).3.episode {
                return m;
            }
        }
    };
    for spec in pointnav(&a, name, 6, 4, DriftDist::fixed(0.4, 0.0)) {
        let stops = run(&spec, &|s| oracle_action(s));
        assert!(stops.success && stops.oracle_success, "{}", spec.id);
        // The oracle, with `End` swapped for a fixed action the moment the
        // episode's own success test would pass.
        let at_goal = |s: &NavSim, then: usize| {
            if s.distance() <= s.config().pointnav_success_distance {
                then
            } else {
                oracle_action(s)
            }
        };
        // Stopping on arrival: `End` is its first action at the goal.
        let prompt = run(&spec, &|s| at_goal(s, END));
        assert!(prompt.success, "{}: {prompt:?}", spec.id);
        assert_eq!(prompt.first_reached, Some(prompt.episode_length - 1));
        assert_eq!((prompt.steps_at_goal, prompt.left_goal), (0, 0));
        // `Rotate(0)` instead: it turns on the spot until it times out, and
        // never leaves.
        let never_stops = run(&spec, &|s| at_goal(s, 3));
        assert!(
            !never_stops.success && never_stops.oracle_success,
            "{}: {never_stops:?}",
            spec.id
        );
        let arrived = never_stops.first_reached.unwrap();
        assert_eq!(
            never_stops.steps_at_goal,
            never_stops.episode_length - arrived
        );
        assert_eq!(never_stops.left_goal, 0);
        // The shortest move instead (turning about on odd steps, as a goal
        // by a wall can block one way): under d_m = 0.4 it covers 0.45 m,
        // more than the 0.4 m zone, so it leaves and the oracle brings it back.
        let shuffles = run(&spec, &|s| {
            at_goal(s, if s.steps() % 2 == 0 { 0 } else { 9 })
        });
        assert!(!shuffles.success && shuffles.oracle_success);
        assert!(
            shuffles.left_goal >= 1 && shuffles.left_goal <= shuffles.steps_at_goal,
            "{}: {shuffles:?}",
            spec.id
        );
        // Turning on the spot never comes near a goal at least 1 m away.
        let spins = run(&spec, &|_| 4);
        assert!(!spins.success && !spins.oracle_success, "{}", spec.id);
        assert_eq!((spins.first_reached, spins.steps_at_goal), (None, 0));
    }
}

#[test]
fn objectnav_success_needs_visibility_and_distance() {
    let name = "train/house_1_001.glb";
    let a = assets(name);
    let specs = sample_objectnav(
        &a,
        &scene(name),
        6,
        3,
        &SamplerConfig::default(),
        &DriftDist::NONE,
        0,
    )
    .unwrap();
    let gpu = Arc::new(Gpu::new().unwrap());
    // Looking 30° down, as AI2-THOR's ObjectNav agents do, so that objects
    // within 1 m are in view.
    let cam = Camera {
        pitch: 30.0,
        ..Camera::with_size(64, 64)
    };
    let mut env = NavEnv::new(gpu, TaskConfig::default(), cam, false).unwrap();
    let (mut successes, mut checked_far, mut checked_hidden) = (0, 0, 0);
    for spec in specs {
        let Goal::Object { category } = &spec.goal else {
            unreachable!()
        };
        // Walk the oracle to the object: it Ends only when in reach and in view.
        env.reset(&spec).unwrap();
        loop {
            let sim = env.sim().unwrap();
            let act = oracle_action(sim);
            if act == END {
                let sim = env.sim().unwrap();
                assert!(sim.target_visible());
                assert!(a.distance_to_category(category, sim.pose.x, sim.pose.z) <= 1.0);
            }
            let s = env.step(act).unwrap();
            if s.done() {
                successes += s.info.success as usize;
                break;
            }
        }
        // Same place, turned around: in reach but (usually) not in view.
        let sim = env.sim().unwrap();
        let mut turned = spec.clone();
        turned.start = sim.pose;
        turned.start.yaw = (sim.pose.yaw + 180.0) % 360.0;
        let obs = env.reset(&turned).unwrap();
        assert_eq!(obs.target, render::tasks::category_index(category));
        if !env.sim().unwrap().target_visible() {
            checked_hidden += 1;
            assert!(
                !env.step(END).unwrap().info.success,
                "ended without seeing the {category}"
            );
        }
        // Back at the start (geodesic ≥ 1 m away): End fails even if the object is in view.
        env.reset(&spec).unwrap();
        if a.distance_to_category(category, spec.start.x, spec.start.z) > 1.0 {
            checked_far += 1;
            assert!(!env.step(END).unwrap().info.success);
        }
    }
    assert!(successes >= 5, "oracle ObjectNav successes {successes}/6");
    assert!(
        checked_hidden >= 2 && checked_far >= 3,
        "hidden {checked_hidden} far {checked_far}"
    );
}

/// The ObjectNav oracle plans a view: under unseen drift and with one
/// rotation direction disabled it reaches an instance, turns it into the
/// 64² frame (one mask pixel) and calls `End` only when that succeeds.
#[test]
fn objectnav_oracle_finds_a_view_under_unseen_drift() {
    use render::sim::COUNTER_CLOCKWISE_ROTATIONS;
    let mut env = objectnav_env();
    for name in ["train/house_1_000.glb", "train/house_1_005.glb"] {
        let a = assets(name);
        for drift in [
            DriftDist::fixed(0.0, 0.0),
            DriftDist::fixed(0.0, 90.0),
            DriftDist::fixed(0.4, 0.0),
            DriftDist {
                disabled: COUNTER_CLOCKWISE_ROTATIONS,
                ..DriftDist::fixed(0.0, 0.0)
            },
        ] {
            let specs =
                sample_objectnav(&a, &scene(name), 6, 3, &SamplerConfig::default(), &drift, 0)
                    .unwrap();
            for spec in specs {
                env.reset(&spec).unwrap();
                loop {
                    let act = oracle_action(env.sim().unwrap());
                    let s = env.step(act).unwrap();
                    if s.done() {
                        // On the shipped splits it succeeds in all of 2,200 episodes.
                        assert!(
                            act == END && s.info.success,
                            "{name} {drift:?}: the oracle failed episode {} ({:?})",
                            spec.id,
                            spec.goal
                        );
                        break;
                    }
                }
            }
        }
    }
}

#[test]
fn vec_env_matches_single_envs_and_resets_from_the_stream() {
    let name = "train/house_1_003.glb";
    let a = assets(name);
    let specs = pointnav(&a, name, 5, 8, DriftDist::fixed(0.05, 10.0));
    let gpu = Arc::new(Gpu::new().unwrap());
    let cam = Camera::with_size(32, 32);
    let mut vec = VecNavEnv::new(
        gpu.clone(),
        3,
        TaskConfig {
            max_steps: 12,
            ..Default::default()
        },
        cam,
        true,
        specs.clone(),
    )
    .unwrap();
    let first = vec.reset().unwrap();
    let mut singles: Vec<NavEnv> = (0..3)
        .map(|_| {
            NavEnv::new(
                gpu.clone(),
                TaskConfig {
                    max_steps: 12,
                    ..Default::default()
                },
                cam,
                true,
            )
            .unwrap()
        })
        .collect();
    for (k, env) in singles.iter_mut().enumerate() {
        let o = env.reset(&specs[k]).unwrap();
        assert!(
            Some(&o.rgb) == first[k].as_ref().map(|o| &o.rgb),
            "env {k}: first frames differ"
        );
    }
    let mut finished = Vec::new();
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(4);
    for t in 0..40 {
        let actions: Vec<usize> = (0..3).map(|_| rng.random_range(0..END)).collect();
        let steps = vec.step(&actions).unwrap();
        for (k, s) in steps.into_iter().enumerate() {
            let Some(s) = s else { continue };
            if t < 11 {
                // Before any reset, env k runs spec k exactly as a single env does.
                let single = singles[k].step(actions[k]).unwrap();
                assert_eq!(
                    (s.reward, s.info.pose),
                    (single.reward, single.info.pose),
                    "env {k} step {t}"
                );
                assert!(
                    s.obs.rgb == single.obs.rgb,
                    "env {k} step {t}: frames differ"
                );
            }
            if let Some(m) = s.info.episode {
                finished.push(m.id);
            }
        }
    }
    finished.sort();
    assert_eq!(
        finished,
        vec![0, 1, 2, 3, 4],
        "every spec of the stream ran once"
    );
    assert!(vec.sims().all(|s| s.is_none()));
}

/// Stepping the slots in two ranges, one after the other, is one `step` of
/// all: the same frames, rewards and poses, and ended episodes replaced by
/// the same specs in the same slots.
#[test]
fn vec_env_step_range_in_two_parts_is_one_step_of_all() {
    let name = "train/house_1_003.glb";
    let a = assets(name);
    let specs = pointnav(&a, name, 9, 3, DriftDist::fixed(0.05, 10.0));
    let gpu = Arc::new(Gpu::new().unwrap());
    let cfg = TaskConfig {
        max_steps: 7,
        ..Default::default()
    };
    let cam = Camera::with_size(16, 16);
    let make = || VecNavEnv::new(gpu.clone(), 4, cfg.clone(), cam, false, specs.clone()).unwrap();
    let (mut whole, mut parts) = (make(), make());
    assert_eq!(whole.reset().unwrap(), parts.reset().unwrap());
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(9);
    let mut ended = 0;
    for t in 0..20 {
        let actions: Vec<usize> = (0..4).map(|_| rng.random_range(0..=END)).collect();
        let all = whole.step(&actions).unwrap();
        let mut split = parts.step_range(0..1, &actions[..1]).unwrap();
        split.extend(parts.step_range(1..4, &actions[1..]).unwrap());
        for (k, (x, y)) in all.iter().zip(&split).enumerate() {
            type NavStep = render::envs::Step<render::envs::nav::NavObs, render::tasks::NavInfo>;
            let key = |s: &Option<NavStep>| {
                s.as_ref()
                    .map(|s| (s.obs.clone(), s.reward, s.info.clone()))
            };
            assert!(key(x) == key(y), "slot {k}, step {t}");
            ended += x.as_ref().is_some_and(|s| s.info.episode.is_some()) as usize;
        }
        let ids = |v: &VecNavEnv| v.sims().map(|s| s.map(|s| s.spec.id)).collect::<Vec<_>>();
        assert_eq!(ids(&whole), ids(&parts), "step {t}");
    }
    assert!(
        ended >= 5,
        "only {ended} episodes ended: the resets went untested"
    );
    assert!(parts.step_range(3..5, &[0, 0]).is_err());
    assert!(parts.step_range(0..2, &[0]).is_err());
}

/// The imitation target's action sets: the oracle's own action always, a
/// superset as the tolerance grows, and never an action whose plan loses
/// ground; with no tolerance, (almost always) the oracle's action alone.
#[test]
fn oracle_action_sets_grow_with_tolerance_and_hold_the_oracles_action() {
    use render::tasks::oracle::oracle_action_set;
    let name = "train/house_1_002.glb";
    let a = assets(name);
    let cfg = Arc::new(TaskConfig::default());
    let drift = DriftDist {
        drift_m: (-0.05, 0.05),
        drift_r: (-15.0, 15.0),
        ..DriftDist::NONE
    };
    let (mut states, mut singletons) = (0, 0);
    let mut sizes = [0usize; 4];
    for spec in pointnav(&a, name, 8, 5, drift) {
        let mut sim = NavSim::new(a.clone(), spec.clone(), cfg.clone()).unwrap();
        while !sim.is_done() {
            let act = oracle_action(&sim);
            let sets = [0.0, 0.02, 0.05, 0.1].map(|t| oracle_action_set(&sim, t));
            for w in sets.windows(2) {
                assert_eq!(w[0] & w[1], w[0], "{}: not a superset", spec.id);
            }
            for (n, s) in sizes.iter_mut().zip(sets) {
                assert!(s & (1 << act) != 0, "{}: oracle's action left out", spec.id);
                *n += s.count_ones() as usize;
            }
            if act != END {
                assert_eq!(sets[3] & (1 << END), 0, "{}: End in a ranked set", spec.id);
            }
            singletons += (sets[0] == 1 << act) as usize;
            states += 1;
            sim.step(act);
        }
    }
    assert!(singletons * 10 >= states * 9, "{singletons}/{states}");
    assert!(sizes[3] > sizes[0], "a 10 cm tolerance adds no action");
}

fn objectnav_env() -> NavEnv {
    let cam = Camera {
        pitch: Camera::default_pitch(TaskKind::ObjectNav),
        ..Camera::with_size(64, 64)
    };
    NavEnv::new(
        Arc::new(Gpu::new().unwrap()),
        TaskConfig::default(),
        cam,
        false,
    )
    .unwrap()
}

/// The exploring teacher acts only on what has been in view: the same start,
/// drift and noise with another target category gives the same actions
/// until one of the two episodes has seen its target.
#[test]
fn objectnav_explorer_ignores_the_target_until_it_has_seen_it() {
    ignores_the_target_until_it_has_seen_it(render::tasks::oracle::explorer_action);
}

/// The reactive teacher too: its search is blind to the category.
#[test]
fn objectnav_wanderer_ignores_the_target_until_it_has_seen_it() {
    ignores_the_target_until_it_has_seen_it(render::tasks::oracle::wanderer_action);
}

/// And the scout's.
#[test]
fn objectnav_scout_ignores_the_target_until_it_has_seen_it() {
    ignores_the_target_until_it_has_seen_it(render::tasks::oracle::scout_action);
}

fn ignores_the_target_until_it_has_seen_it(teacher: fn(&NavSim) -> usize) {
    let name = "train/house_1_000.glb";
    let a = assets(name);
    let mut categories: Vec<String> = a
        .scene
        .instances
        .iter()
        .map(|i| i.category.clone())
        .collect();
    categories.sort();
    categories.dedup();
    let specs = sample_objectnav(
        &a,
        &scene(name),
        4,
        5,
        &SamplerConfig::default(),
        &DriftDist::fixed(0.0, 30.0),
        0,
    )
    .unwrap();
    let mut env = objectnav_env();
    let mut compared = 0;
    for spec in specs {
        let Goal::Object { category } = &spec.goal else {
            unreachable!()
        };
        let Some(other) = categories.iter().find(|c| {
            *c != category
                && render::tasks::category_index(c).is_some()
                && !a.goal_cells(c).is_empty()
        }) else {
            continue;
        };
        let twin = EpisodeSpec {
            goal: Goal::Object {
                category: other.clone(),
            },
            ..spec.clone()
        };
        let run = |env: &mut NavEnv, spec: &EpisodeSpec| {
            env.reset(spec).unwrap();
            let mut acts = Vec::new();
            loop {
                let sim = env.sim().unwrap();
                if !sim.exploration().seen_targets().is_empty() || acts.len() >= 150 {
                    return acts;
                }
                let act = teacher(sim);
                acts.push(act);
                if env.step(act).unwrap().done() {
                    return acts;
                }
            }
        };
        let (x, y) = (run(&mut env, &spec), run(&mut env, &twin));
        let n = x.len().min(y.len());
        assert_eq!(
            x[..n],
            y[..n],
            "episode {}: {category} against {other}",
            spec.id
        );
        compared += n;
    }
    assert!(compared >= 20, "only {compared} steps compared");
}

/// Runs one episode with a teacher; (success, steps).
fn run_teacher(env: &mut NavEnv, spec: &EpisodeSpec, teacher: fn(&NavSim) -> usize) -> (bool, u32) {
    env.reset(spec).unwrap();
    loop {
        let s = env.step(teacher(env.sim().unwrap())).unwrap();
        if let Some(m) = s.info.episode {
            return (m.success, m.episode_length);
        }
    }
}

/// ObjectNav episodes under drifts no training episode has: d_r 90°,
/// d_m +0.4 m and the counter-clockwise turns disabled, in two houses.
fn unseen_drift_objectnav_specs() -> Vec<EpisodeSpec> {
    use render::sim::COUNTER_CLOCKWISE_ROTATIONS;
    let mut specs = Vec::new();
    for name in ["train/house_1_000.glb", "train/house_1_005.glb"] {
        let a = assets(name);
        for drift in [
            DriftDist::fixed(0.0, 90.0),
            DriftDist::fixed(0.4, 0.0),
            DriftDist {
                disabled: COUNTER_CLOCKWISE_ROTATIONS,
                ..DriftDist::fixed(0.0, 0.0)
            },
        ] {
            specs.extend(
                sample_objectnav(&a, &scene(name), 4, 3, &SamplerConfig::default(), &drift, 0)
                    .unwrap(),
            );
        }
    }
    specs
}

/// It still finds the target: it searches the house, then plans a view as
/// the oracle does, under unseen drift and with a rotation direction disabled.
#[test]
fn objectnav_explorer_searches_and_succeeds_under_unseen_drift() {
    use render::tasks::oracle::explorer_action;
    let mut env = objectnav_env();
    let (mut wins, mut episodes, mut steps, mut oracle_steps) = (0, 0, 0, 0);
    for spec in unseen_drift_objectnav_specs() {
        let (won, n) = run_teacher(&mut env, &spec, explorer_action);
        (wins, episodes, steps) = (wins + won as u32, episodes + 1, steps + n);
        oracle_steps += run_teacher(&mut env, &spec, oracle_action).1;
    }
    assert!(
        wins * 10 >= episodes * 9,
        "the explorer succeeded in {wins} of {episodes}"
    );
    assert!(
        steps > oracle_steps,
        "a search takes longer than the oracle's straight walk ({steps} vs {oracle_steps} steps)"
    );
}

/// The reactive teacher finds the target without a map, under unseen
/// drift and with a rotation direction disabled, slower than the explorer;
/// while it searches it walks only where the floor ahead is clear, turns
/// only to live rotations, and draws the same choices for the same episode.
#[test]
fn objectnav_wanderer_searches_by_free_space_and_succeeds_under_unseen_drift() {
    use render::tasks::wander::{free_along, CLEAR_AHEAD};
    searches_without_a_map(render::tasks::oracle::wanderer_action, |sim, act| {
        if act <= 2 {
            assert!(
                free_along(&sim.assets.grid, sim.pose, 0.0) >= CLEAR_AHEAD,
                "walked at a wall"
            );
        }
    });
}

/// The scout as well, and its choices are the ones the frame explains: it
/// walks where the floor ahead is clear, a run of turns keeps one way, and
/// a run ends only where the heading is open as far as it looks (doors).
#[test]
fn objectnav_scout_turns_one_way_until_the_heading_is_open() {
    use render::tasks::wander::{free_along, CLEAR_AHEAD, LOOK};
    let mut runs = 0;
    searches_without_a_map(render::tasks::oracle::scout_action, |sim, act| {
        let ahead = free_along(&sim.assets.grid, sim.pose, 0.0);
        match (act <= 2, sim.turning()) {
            (true, None) => assert!(ahead >= CLEAR_AHEAD, "walked at a wall"),
            (true, Some((_, run))) => {
                runs += 1;
                assert!(
                    ahead >= LOOK || run >= 360.0,
                    "stopped turning after {run}° at {ahead} m of floor"
                );
            }
            (false, _) => {}
        }
    });
    assert!(runs > 0, "the scout never turned");
}

/// The scout's runs of turns keep one way: no turn undoes the last.
#[test]
fn objectnav_scout_never_turns_back() {
    use render::tasks::oracle::scout_action;
    let mut env = objectnav_env();
    for spec in unseen_drift_objectnav_specs().into_iter().take(4) {
        env.reset(&spec).unwrap();
        loop {
            let sim = env.sim().unwrap();
            let last = sim.turning();
            let searching = sim.exploration().seen_targets().is_empty();
            let s = env.step(scout_action(env.sim().unwrap())).unwrap();
            if s.info.episode.is_some() {
                break;
            }
            let now = env.sim().unwrap().turning();
            if let (true, Some((a, _)), Some((b, _))) = (searching, last, now) {
                assert!(a * b >= 0.0, "turned {a}° then {b}° in episode {}", spec.id);
            }
        }
    }
}

/// Runs `teacher` on the unseen-drift episodes: it succeeds in ≥ 70% of
/// them, slower than the explorer (it has no map), never picks a dead
/// action, replays the same actions for the same episode, and `check`
/// sees each search step (before any target has shown) with its action.
fn searches_without_a_map(teacher: fn(&NavSim) -> usize, mut check: impl FnMut(&NavSim, usize)) {
    use render::tasks::oracle::explorer_action;
    let mut env = objectnav_env();
    let (mut wins, mut episodes, mut steps, mut explorer_steps) = (0, 0, 0, 0);
    for spec in unseen_drift_objectnav_specs() {
        env.reset(&spec).unwrap();
        let mut acts = Vec::new();
        let (won, n) = loop {
            let sim = env.sim().unwrap();
            let act = teacher(sim);
            assert_eq!(act, teacher(sim), "one choice per state");
            assert_eq!(spec.disabled & (1 << act), 0, "a dead action chosen");
            if sim.exploration().seen_targets().is_empty() {
                check(sim, act);
            }
            acts.push(act);
            let s = env.step(act).unwrap();
            if let Some(m) = s.info.episode {
                break (m.success, m.episode_length);
            }
        };
        // The same episode again: the same actions.
        env.reset(&spec).unwrap();
        for &want in &acts {
            let got = teacher(env.sim().unwrap());
            assert_eq!(got, want, "episode {} replayed otherwise", spec.id);
            env.step(got).unwrap();
        }
        (wins, episodes, steps) = (wins + won as u32, episodes + 1, steps + n);
        explorer_steps += run_teacher(&mut env, &spec, explorer_action).1;
    }
    assert!(
        wins * 10 >= episodes * 7,
        "the teacher succeeded in {wins} of {episodes}"
    );
    assert!(
        steps > explorer_steps,
        "a search without a map takes longer ({steps} vs the explorer's {explorer_steps} steps)"
    );
}

/// The semantic sensor shows what the success rule sees: the target's class
/// is in the frame exactly when the episode says the target is visible.
#[test]
fn semantic_frames_hold_the_target_exactly_when_it_is_visible() {
    let name = "train/house_1_005.glb";
    let a = assets(name);
    let specs = sample_objectnav(
        &a,
        &scene(name),
        3,
        4,
        &SamplerConfig::default(),
        &DriftDist::fixed(0.0, 0.0),
        0,
    )
    .unwrap();
    let mut env = objectnav_env().with_semantic(true);
    let (mut visible, mut frames) = (0, 0);
    for spec in specs {
        let mut obs = env.reset(&spec).unwrap();
        loop {
            let sim = env.sim().unwrap();
            let wanted = sim.target().unwrap() + 1;
            let classes = obs
                .semantic
                .as_ref()
                .expect("semantic frames were asked for");
            assert_eq!(classes.len(), 64 * 64);
            assert_eq!(classes.contains(&wanted), sim.target_visible());
            assert!(classes.iter().all(|&c| c <= 12));
            (visible, frames) = (visible + sim.target_visible() as u32, frames + 1);
            let s = env.step(oracle_action(sim)).unwrap();
            if s.done() {
                break;
            }
            obs = s.obs;
        }
    }
    assert!(
        visible > 0 && visible < frames,
        "{visible} of {frames} frames show the target"
    );
}
