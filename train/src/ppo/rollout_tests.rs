//! Grouped rollouts (`PpoConfig::env_groups`): the same episodes as the
//! ungrouped rollout, and the same bits on one thread as on two.

use super::envs::make_envs;
use super::rollout::{collect, Rollout};
use super::EnvSection;
use crate::models::ModelConfig;
use crate::policy::RecState;
use candle_core::Device;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use render::camera::Camera;
use render::sim::TaskKind;
use render::tasks::oracle::Teacher;
use render::tasks::sampler::DriftDist;
use render::tasks::TaskConfig;

/// What two rollouts `collect`ed: the rollouts, the state after them, and
/// where the envs stand.
struct Run {
    rollouts: Vec<Rollout>,
    state: RecState,
    snapshot: super::envs::EnvSnapshot,
}

fn particle_env() -> EnvSection {
    EnvSection::Particle {
        task: render::envs::particle::ParticleTask::PointNav,
        config: render::envs::particle::ParticleConfig {
            max_steps: 7,
            ..Default::default()
        },
        drift_deg: (-90.0, 90.0),
    }
}

fn nav_env() -> EnvSection {
    EnvSection::Nav {
        scenes: concat!(env!("CARGO_MANIFEST_DIR"), "/../assets/scenes/val").into(),
        task: TaskKind::PointNav,
        rules: TaskConfig {
            max_steps: 9,
            ..TaskConfig::default()
        },
        camera: Camera::with_size(40, 40),
        drift: DriftDist::PAPER_TRAIN,
        sampler: Default::default(),
        train_success_distance: None,
    }
}

fn small_particle() -> ModelConfig {
    super::gradient_tests::small_config(6)
}

/// Two rollouts of `t` steps of `n` envs in `groups` groups, run in a
/// rayon pool of `threads`.
#[allow(clippy::too_many_arguments)]
fn run(
    model: &str,
    cfg: &ModelConfig,
    env: &EnvSection,
    n: usize,
    t: usize,
    groups: usize,
    threads: usize,
    expert: Option<Teacher>,
) -> Run {
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .build()
        .unwrap();
    pool.install(|| {
        let dev = Device::Cpu;
        let (_varmap, vb) = crate::nn::seeded_var_builder(3, &dev);
        let policy = crate::models::build(model, vb, cfg).unwrap();
        let mut envs = make_envs(env, n, 5, None).unwrap();
        let mut state = policy.initial_state(n).unwrap();
        let mut starts = vec![1.0; n];
        let mut rng = ChaCha8Rng::seed_from_u64(7);
        let rollouts = (0..2)
            .map(|_| {
                let (p, e) = (policy.as_ref(), envs.as_mut());
                collect(
                    p,
                    e,
                    cfg,
                    t,
                    groups,
                    &mut state,
                    &mut starts,
                    &mut rng,
                    expert,
                    &dev,
                )
                .unwrap()
            })
            .collect();
        Run {
            rollouts,
            state,
            snapshot: envs.snapshot(),
        }
    })
}

fn flat(t: &candle_core::Tensor) -> Vec<f32> {
    let t = t.to_dtype(candle_core::DType::F32).unwrap();
    t.flatten_all().unwrap().to_vec1().unwrap()
}

fn state_values(s: &RecState) -> Vec<Vec<f32>> {
    s.tensors().iter().map(|(_, t)| flat(t)).collect()
}

/// The rollouts' episodes: everything the envs decided, and the actions.
fn episodes(r: &Rollout) -> impl PartialEq + std::fmt::Debug {
    (
        r.actions.clone(),
        r.starts.clone(),
        r.rewards.clone(),
        r.dones.clone(),
        r.targets.clone(),
        r.target_mask.clone(),
        r.expert.clone(),
        r.finished.clone(),
        flat(&r.input),
        r.goal.as_ref().map(flat),
        r.drift.as_ref().map(flat),
        r.odometry.as_ref().map(flat),
    )
}

fn close(a: &[f32], b: &[f32], what: &str) {
    assert_eq!(a.len(), b.len(), "{what}: lengths");
    for (i, (x, y)) in a.iter().zip(b).enumerate() {
        assert!(
            (x - y).abs() <= 1e-4 * (1.0 + x.abs()),
            "{what}[{i}]: {x} against {y}"
        );
    }
}

/// Grouped, the rollout runs the same episodes as ungrouped (the policy's
/// outputs equal up to the float rounding of smaller batches).
fn grouped_matches_ungrouped(
    model: &str,
    cfg: &ModelConfig,
    env: &EnvSection,
    n: usize,
    expert: Option<Teacher>,
) {
    let one = run(model, cfg, env, n, 12, 1, 2, expert);
    let mut ended = 0;
    for groups in [2, 3] {
        let g = run(model, cfg, env, n, 12, groups, 2, expert);
        assert_eq!(
            g.snapshot, one.snapshot,
            "{model}, {groups} groups: the envs"
        );
        for (a, b) in g.rollouts.iter().zip(&one.rollouts) {
            assert_eq!(episodes(a), episodes(b), "{model}, {groups} groups");
            close(&a.values, &b.values, "values");
            close(&a.logp, &b.logp, "logp");
            close(&a.last_values, &b.last_values, "last values");
            ended += a.finished.len();
        }
        for (x, y) in state_values(&g.state).iter().zip(state_values(&one.state)) {
            close(x, &y, "state");
        }
    }
    assert!(
        ended > 0,
        "{model}: no episode ended, the resets went untested"
    );
}

#[test]
fn grouped_particle_rollouts_run_the_ungrouped_episodes_for_every_model() {
    for model in crate::models::MODEL_NAMES {
        grouped_matches_ungrouped(model, &small_particle(), &particle_env(), 5, None);
    }
}

#[test]
fn grouped_visual_rollouts_run_the_ungrouped_episodes_with_the_oracle() {
    let cfg = ModelConfig::tiny(40, 40);
    for model in ["aap", "embclip"] {
        grouped_matches_ungrouped(model, &cfg, &nav_env(), 4, Some(Teacher::Oracle));
    }
}

#[test]
fn a_grouped_rollout_gives_the_same_bits_on_one_thread_and_two() {
    let cases = [
        ("aap", ModelConfig::tiny(40, 40), nav_env()),
        ("meta-rl", small_particle(), particle_env()),
    ];
    for (model, cfg, env) in cases {
        let a = run(model, &cfg, &env, 4, 10, 2, 1, None);
        let b = run(model, &cfg, &env, 4, 10, 2, 2, None);
        assert_eq!(a.snapshot, b.snapshot, "{model}");
        for (x, y) in a.rollouts.iter().zip(&b.rollouts) {
            assert_eq!(episodes(x), episodes(y), "{model}");
            assert_eq!(
                (&x.values, &x.logp, &x.last_values),
                (&y.values, &y.logp, &y.last_values)
            );
        }
        assert_eq!(state_values(&a.state), state_values(&b.state), "{model}");
    }
}
