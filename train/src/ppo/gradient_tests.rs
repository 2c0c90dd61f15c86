//! Gradient tests of the PPO loss on real particle rollouts: every
//! parameter gets one, and sharded minibatches (`shards`) match unsharded ones.

use super::loss::*;
use crate::nn;
use crate::ppo::envs::make_envs;
use crate::ppo::gae::gae;
use crate::ppo::rollout::collect;
use crate::ppo::EnvSection;
use candle_core::Device;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

struct Setup {
    varmap: candle_nn::VarMap,
    policy: Box<dyn crate::policy::Policy>,
    ro: crate::ppo::rollout::Rollout,
    adv: Vec<f32>,
    ret: Vec<f32>,
}

/// A particle model of a few thousand parameters over `state_dim`-d states
/// (ObjectPush's 10, PointNav's 6), for the PPO tests.
pub(super) fn small_config(state_dim: usize) -> crate::models::ModelConfig {
    crate::models::ModelConfig {
        belief: 16,
        impact: 16,
        state_change: 16,
        visual_features: 16,
        oi_heads: 2,
        oi_ff: 16,
        oi_layers: 1,
        // Meta-RL's inner step fires inside the rollouts.
        meta_every: 3,
        ..crate::models::ModelConfig::particle(state_dim)
    }
}

/// `name` with fresh weights and the second of two particle ObjectPush
/// rollouts of `envs` envs (so it starts mid-episode), with its GAE.
fn setup(name: &str, cfg: &crate::models::ModelConfig, envs: usize, rollout: usize) -> Setup {
    let dev = Device::Cpu;
    let env = EnvSection::Particle {
        task: render::envs::particle::ParticleTask::ObjectPush,
        config: Default::default(),
        drift_deg: (-90.0, 90.0),
    };
    let (varmap, vb) = nn::seeded_var_builder(1, &dev);
    let policy = crate::models::build(name, vb, cfg).unwrap();
    let mut envs_ = make_envs(&env, envs, 0, None).unwrap();
    let mut rec = policy.initial_state(envs).unwrap();
    let mut starts = vec![1.0; envs];
    let mut rng = ChaCha8Rng::seed_from_u64(0);
    let mut ro = None;
    for _ in 0..2 {
        ro = Some(
            collect(
                policy.as_ref(),
                envs_.as_mut(),
                cfg,
                rollout,
                1,
                &mut rec,
                &mut starts,
                &mut rng,
                None,
                &dev,
            )
            .unwrap(),
        );
    }
    let ro = ro.unwrap();
    let (adv, ret) = gae(
        &ro.rewards,
        &ro.values,
        &ro.dones,
        &ro.last_values,
        envs,
        0.99,
        0.95,
    );
    Setup {
        varmap,
        policy,
        ro,
        adv,
        ret,
    }
}

/// The whole PPO + forward loss of a real particle rollout reaches every
/// parameter of every model (candle drops gradients silently otherwise).
#[test]
fn every_parameter_of_every_model_gets_a_ppo_gradient() {
    let dev = Device::Cpu;
    let p = crate::ppo::PpoConfig {
        num_envs: 3,
        rollout: 6,
        ..Default::default()
    };
    let cfg = small_config(10);
    for name in crate::models::MODEL_NAMES {
        let Setup {
            varmap,
            policy,
            ro,
            adv,
            ret,
        } = setup(name, &cfg, p.num_envs, p.rollout);
        let mb =
            minibatch_loss(policy.as_ref(), &ro, &adv, &ret, &[2, 0], &p, 0.0, 4, &dev).unwrap();
        let has_forward = !["embclip", "action-semantics", "rma"].contains(&name);
        assert_eq!(mb.forward, has_forward, "{name}");
        let grads = mb.total.backward().unwrap();
        let mut missing = nn::grads_all_nonzero(&grads, &varmap);
        missing.retain(|n| policy.trainable(n));
        assert!(missing.is_empty(), "{name}: no gradient for {missing:?}");
    }
}

/// Sharded minibatches (`ppo::shards`) give every model the unsharded
/// loss and gradients up to float rounding, and the same bits on one
/// thread as on two: RMA's second stage (a loss of its own) included.
#[test]
fn sharded_gradients_match_the_unsharded_ones_on_any_thread_count() {
    let dev = Device::Cpu;
    let base = crate::ppo::PpoConfig {
        num_envs: 5,
        rollout: 6,
        ..Default::default()
    };
    let chunk = [4, 0, 2, 1, 3];
    let mut cases: Vec<(String, crate::models::ModelConfig)> = crate::models::MODEL_NAMES
        .iter()
        .map(|m| (m.to_string(), small_config(10)))
        .collect();
    cases.push((
        "rma".into(),
        crate::models::ModelConfig {
            rma_stage: 2,
            ..small_config(10)
        },
    ));
    let pool = |n| {
        rayon::ThreadPoolBuilder::new()
            .num_threads(n)
            .build()
            .unwrap()
    };
    for (name, cfg) in cases {
        let s = setup(&name, &cfg, base.num_envs, base.rollout);
        let vars = crate::optim::Adam::new_filtered(&s.varmap, 1e-3, |n| {
            crate::models::trains(s.policy.as_ref(), &cfg, n)
        })
        .unwrap()
        .vars();
        let grads = |p: &crate::ppo::PpoConfig| {
            let (mb, g) = minibatch_gradients(
                s.policy.as_ref(),
                &s.ro,
                &s.adv,
                &s.ret,
                &chunk,
                p,
                0.0,
                4,
                &vars,
                &dev,
            )
            .unwrap();
            let g: Vec<Vec<f32>> = vars
                .iter()
                .map(|v| match g.get(v.as_tensor()) {
                    Some(t) => t.flatten_all().unwrap().to_vec1().unwrap(),
                    None => vec![],
                })
                .collect();
            (mb.total.to_scalar::<f32>().unwrap(), g)
        };
        let (l1, g1) = grads(&base);
        for shards in [2, 3] {
            let p = crate::ppo::PpoConfig {
                shards,
                ..base.clone()
            };
            let (l, g) = pool(1).install(|| grads(&p));
            let (l2, g2) = pool(2).install(|| grads(&p));
            assert_eq!(
                (l, &g),
                (l2, &g2),
                "{name}, {shards} shards: 1 and 2 threads differ"
            );
            assert!(
                (l - l1).abs() <= 1e-5 * l1.abs().max(1.0),
                "{name}: loss {l} vs {l1}"
            );
            for (i, (a, b)) in g.iter().zip(&g1).enumerate() {
                assert_eq!(
                    a.len(),
                    b.len(),
                    "{name}: var {i} has a gradient on one side only"
                );
                let scale = b.iter().fold(1e-3f32, |m, x| m.max(x.abs()));
                for (x, y) in a.iter().zip(b) {
                    assert!(
                        (x - y).abs() <= 1e-4 * scale,
                        "{name}, {shards} shards, var {i}: {x} vs {y} (max {scale})"
                    );
                }
            }
        }
    }
}
