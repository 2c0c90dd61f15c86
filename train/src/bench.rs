//! `aap bench train`: samples per second of one training update — what the
//! PPO trainer does per minibatch: `Policy::evaluate_sequence` over a
//! `[T, B]` rollout, the PPO loss (+ the forward loss for models with a
//! forward head), backward, gradient clipping and `optim::Adam::step`.
//!
//! Inputs are random (the cost does not depend on the values); the weights
//! change every update like in training. Every case is measured after one
//! warm-up update, and a baseline model (`embclip`) is measured in the same
//! run on the same inputs so that results read as ratios.

use crate::models::{self, ModelConfig};
use crate::nn::{grad_norm, seeded_var_builder};
use crate::optim::Adam;
use crate::policy::{Obs, Sequence};
use crate::ppo::loss::{ppo_loss, PpoBatch};
use anyhow::Result;
use candle_core::{DType, Tensor};
use rand::{Rng, SeedableRng};
use serde::Serialize;
use std::time::Instant;

#[derive(Debug, Clone, Serialize)]
pub struct TrainBenchRow {
    /// `visual-64x64`, `visual-64x64-frozen` or `particle`.
    pub case: String,
    pub model: String,
    pub t: usize,
    pub b: usize,
    pub updates: usize,
    pub seconds_per_update: f64,
    /// T·B samples per update / seconds per update.
    pub samples_per_second: f64,
    /// samples/s against the baseline model of the same case, same run.
    pub vs_baseline: f64,
}

#[derive(Debug, Clone, Serialize)]
pub struct TrainBenchReport {
    pub threads: usize,
    /// Shards per update (`ppo::shards`; 1: unsharded).
    pub shards: usize,
    pub baseline: String,
    pub rows: Vec<TrainBenchRow>,
}

/// The cases the benchmark runs: name, config, T, B.
pub fn cases() -> Vec<(&'static str, ModelConfig, usize, usize)> {
    vec![
        ("visual-64x64", ModelConfig::default(), 32, 16),
        // A frozen pretrained CNN: the update starts from its features.
        (
            "visual-64x64-frozen",
            ModelConfig {
                frame_encoder: models::FrameEncoder::Pretrained {
                    features: 256,
                    frozen: true,
                    detector_cells: 0,
                    near_cell: false,
                },
                ..ModelConfig::default()
            },
            32,
            16,
        ),
        ("particle", ModelConfig::particle(6), 128, 16),
    ]
}

/// Random rollout data of one case (fixed seed).
struct Data {
    input: Tensor,
    goal: Option<Tensor>,
    drift: Tensor,
    odometry: Tensor,
    actions: Tensor,
    starts: Tensor,
    old_logp: Tensor,
    old_values: Tensor,
    advantages: Tensor,
    returns: Tensor,
    targets: Tensor,
    target_mask: Tensor,
}

fn data(cfg: &ModelConfig, t: usize, b: usize) -> Result<Data> {
    let dev = crate::device::current();
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(0);
    let n = t * b;
    let mut uniform = |len: usize, lo: f32, hi: f32| -> Vec<f32> {
        (0..len).map(|_| rng.random_range(lo..hi)).collect()
    };
    let input = match cfg.input {
        models::InputKind::Visual { width, height } => Tensor::from_vec(
            uniform(n * 3 * width * height, 0.0, 1.0),
            (n, 3, height, width),
            &dev,
        )?,
        models::InputKind::State { dim } => {
            Tensor::from_vec(uniform(n * dim, -1.0, 1.0), (n, dim), &dev)?
        }
    };
    let goal = match cfg.goal {
        models::GoalKind::PointNav => {
            Some(Tensor::from_vec(uniform(n * 2, 0.0, 3.0), (n, 2), &dev)?)
        }
        models::GoalKind::ObjectNav { .. } => Some(Tensor::zeros(n, DType::U32, &dev)?),
        models::GoalKind::None => None,
    };
    let k = cfg.forward_out;
    let (old_logp, old_values, advantages, returns, targets) = (
        uniform(n, -3.0, -2.0),
        uniform(n, -1.0, 1.0),
        uniform(n, -1.0, 1.0),
        uniform(n, -1.0, 1.0),
        uniform(n * k, -1.0, 1.0),
    );
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(1);
    let a = cfg.num_actions as u32;
    let actions: Vec<u32> = (0..n).map(|_| rng.random_range(0..a)).collect();
    // Episodes of about 50 steps: a reset now and then.
    let starts: Vec<f32> = (0..n)
        .map(|_| f32::from(rng.random_range(0..50) == 0))
        .collect();
    let drift = Tensor::from_vec(uniform(n * 2, -1.0, 1.0), (n, 2), &dev)?;
    let odometry = Tensor::from_vec(uniform(n * k, -1.0, 1.0), (n, k), &dev)?;
    Ok(Data {
        input,
        goal,
        drift,
        odometry,
        actions: Tensor::from_vec(actions, (t, b), &dev)?,
        starts: Tensor::from_vec(starts, (t, b), &dev)?,
        old_logp: Tensor::from_vec(old_logp, n, &dev)?,
        old_values: Tensor::from_vec(old_values, n, &dev)?,
        advantages: Tensor::from_vec(advantages, n, &dev)?,
        returns: Tensor::from_vec(returns, n, &dev)?,
        targets: Tensor::from_vec(targets, (n, k), &dev)?,
        target_mask: Tensor::ones(n, DType::F32, &dev)?,
    })
}

/// Runs updates of `model` for about `seconds` after one warm-up update,
/// its `b` envs split into `shards` (`ppo::shards`; 1: the unsharded
/// update); returns (updates, seconds per update).
pub fn time_updates(
    model: &str,
    cfg: &ModelConfig,
    t: usize,
    b: usize,
    seconds: f64,
    shards: usize,
) -> Result<(usize, f64)> {
    let d = data(cfg, t, b)?;
    let (varmap, vb) = seeded_var_builder(0, &crate::device::current());
    let policy = models::build(model, vb, cfg)?;
    let mut opt = Adam::new_filtered(&varmap, 2.5e-4, |n| models::trains(policy.as_ref(), cfg, n))?;
    let vars = opt.vars();
    // What a rollout keeps: a frozen CNN's features, computed once.
    let input = policy.preprocess(&d.input)?;
    let init = policy.initial_state(b)?;
    let mut update = || -> Result<()> {
        let grads = update_gradients(policy.as_ref(), &d, &input, &init, t, b, shards, &vars)?;
        let norm = grad_norm(&grads, &vars)?;
        opt.step_clipped(&grads, norm, 0.5)?;
        Ok(())
    };
    update()?; // warm-up: first-touch allocations
    let t0 = Instant::now();
    let mut n = 0;
    while n < 2 || t0.elapsed().as_secs_f64() < seconds {
        update()?;
        n += 1;
    }
    Ok((n, t0.elapsed().as_secs_f64() / n as f64))
}

/// The gradients of one update on `d` with its `b` envs in `shards`
/// shards, as the trainer's `ppo::loss::minibatch_gradients`.
#[allow(clippy::too_many_arguments)] // one update's inputs
fn update_gradients(
    policy: &dyn crate::policy::Policy,
    d: &Data,
    input: &Tensor,
    init: &crate::policy::RecState,
    t: usize,
    b: usize,
    shards: usize,
    vars: &[candle_core::Var],
) -> Result<candle_core::backprop::GradStore> {
    if shards <= 1 {
        return Ok(update_loss(policy, d, input, init, t, b)?.backward()?);
    }
    let all: Vec<usize> = (0..b).collect();
    let parts = crate::ppo::shards::split(&all, shards, t, b);
    let rows = crate::ppo::shards::rows(&parts);
    let dev = input.device();
    let rows_t = Tensor::from_slice(&rows, rows.len(), dev)?;
    let (_, grads) = crate::ppo::shards::backward(
        &parts,
        vars,
        |s| {
            let r = Tensor::from_slice(&s.rows, s.rows.len(), dev)?;
            let e = Tensor::from_vec(
                s.envs.iter().map(|&e| e as u32).collect(),
                s.envs.len(),
                dev,
            )?;
            let by_step = |x: &Tensor| {
                x.flatten_all()?
                    .index_select(&r, 0)?
                    .reshape((t, s.envs.len()))
            };
            let (input, drift, odometry) = (
                input.index_select(&r, 0)?,
                d.drift.index_select(&r, 0)?,
                d.odometry.index_select(&r, 0)?,
            );
            let goal = d.goal.as_ref().map(|g| g.index_select(&r, 0)).transpose()?;
            let (actions, starts) = (by_step(&d.actions)?, by_step(&d.starts)?);
            let seq = Sequence {
                obs: Obs {
                    input: &input,
                    goal: goal.as_ref(),
                    drift: Some(&drift),
                    odometry: Some(&odometry),
                },
                actions: &actions,
                starts: &starts,
                t,
                b: s.envs.len(),
            };
            Ok(policy.evaluate_sequence(&seq, &init.index_select(&e)?)?)
        },
        |out| {
            let pick = |x: &Tensor| x.index_select(&rows_t, 0);
            let total = loss_of(
                out,
                &pick(&d.actions.flatten_all()?)?,
                &pick(&d.old_logp)?,
                &pick(&d.old_values)?,
                &pick(&d.advantages)?,
                &pick(&d.returns)?,
                &pick(&d.targets)?,
                &pick(&d.target_mask)?,
            )?;
            Ok((total, ()))
        },
    )?;
    Ok(grads)
}

/// The whole PPO + forward loss of one update on `d` (`input` as the
/// rollout keeps it, after `preprocess`).
fn update_loss(
    policy: &dyn crate::policy::Policy,
    d: &Data,
    input: &Tensor,
    init: &crate::policy::RecState,
    t: usize,
    b: usize,
) -> Result<Tensor> {
    let seq = Sequence {
        obs: Obs {
            input,
            goal: d.goal.as_ref(),
            drift: Some(&d.drift),
            odometry: Some(&d.odometry),
        },
        actions: &d.actions,
        starts: &d.starts,
        t,
        b,
    };
    let out = policy.evaluate_sequence(&seq, init)?;
    loss_of(
        &out,
        &d.actions.flatten_all()?,
        &d.old_logp,
        &d.old_values,
        &d.advantages,
        &d.returns,
        &d.targets,
        &d.target_mask,
    )
}

/// The PPO loss (+ the forward loss) of `out` against per-row constants.
#[allow(clippy::too_many_arguments)] // the loss's inputs
fn loss_of(
    out: &crate::policy::SequenceOutput,
    actions: &Tensor,
    old_logp: &Tensor,
    old_values: &Tensor,
    advantages: &Tensor,
    returns: &Tensor,
    targets: &Tensor,
    target_mask: &Tensor,
) -> Result<Tensor> {
    let l = ppo_loss(
        &PpoBatch {
            logits: &out.logits,
            values: &out.value,
            actions,
            old_logp,
            old_values,
            advantages,
            returns,
        },
        0.2,
    )?;
    let mut total = ((&l.policy + (&l.value * 0.5)?)? - (&l.entropy * 0.01)?)?;
    if let Some(pred) = &out.forward {
        let f = models::heads::forward_loss(pred, actions, targets, target_mask)?;
        total = (total + f)?;
    }
    Ok(total)
}

/// Every case (whose name contains `only`, when given) for each of
/// `models` plus `baseline` (measured first).
pub fn bench_train(
    models_: &[String],
    baseline: &str,
    seconds: f64,
    only: Option<&str>,
    shards: usize,
) -> Result<TrainBenchReport> {
    let mut rows = Vec::new();
    for (case, cfg, t, b) in cases() {
        if only.is_some_and(|o| !case.contains(o)) {
            continue;
        }
        let mut names = vec![baseline.to_string()];
        names.extend(models_.iter().filter(|m| *m != baseline).cloned());
        let mut base = None;
        for m in names {
            let (updates, spu) = time_updates(&m, &cfg, t, b, seconds, shards)?;
            let sps = (t * b) as f64 / spu;
            let base_sps = *base.get_or_insert(sps);
            rows.push(TrainBenchRow {
                case: case.to_string(),
                model: m,
                t,
                b,
                updates,
                seconds_per_update: spu,
                samples_per_second: sps,
                vs_baseline: sps / base_sps,
            });
        }
    }
    Ok(TrainBenchReport {
        threads: candle_core::utils::get_num_threads(),
        shards,
        baseline: baseline.to_string(),
        rows,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    /// What a GPU runs (the composed side of `nn::ops`) gives every model
    /// the loss and the gradients the fused CPU kernels give.
    #[test]
    fn every_model_has_the_same_loss_and_gradients_on_both_kernel_paths() -> Result<()> {
        use crate::nn::ops::{with_kernels, Kernels};
        for cfg in [ModelConfig::tiny(36, 36), ModelConfig::particle(6)] {
            let (t, b) = (3, 2);
            let d = data(&cfg, t, b)?;
            for m in models::MODEL_NAMES {
                let (varmap, vb) = seeded_var_builder(0, &candle_core::Device::Cpu);
                let policy = models::build(m, vb, &cfg)?;
                let init = policy.initial_state(b)?;
                let run = |k| {
                    with_kernels(k, || -> Result<_> {
                        let input = policy.preprocess(&d.input)?;
                        let loss = update_loss(policy.as_ref(), &d, &input, &init, t, b)?;
                        Ok((loss.to_scalar::<f32>()?, loss.backward()?))
                    })
                };
                let (lf, gf) = run(Kernels::Fused)?;
                let (lc, gc) = run(Kernels::Composed)?;
                assert!(
                    (lf - lc).abs() <= 1e-4 * lf.abs().max(1.0),
                    "{m}: loss {lf} vs {lc}"
                );
                for (name, v) in crate::nn::sorted_vars(&varmap) {
                    match (gf.get(&v), gc.get(&v)) {
                        (Some(a), Some(c)) => {
                            let e = (a - c)?.abs()?.flatten_all()?.max(0)?.to_scalar::<f32>()?;
                            let scale = a.abs()?.flatten_all()?.max(0)?.to_scalar::<f32>()?;
                            assert!(
                                e <= 1e-3 * scale.max(1e-3),
                                "{m} {name}: gradients differ by {e} (max {scale})"
                            );
                        }
                        (None, None) => {}
                        (a, c) => panic!(
                            "{m} {name}: a gradient on one path only ({} / {})",
                            a.is_some(),
                            c.is_some()
                        ),
                    }
                }
            }
        }
        Ok(())
    }

    #[test]
    fn every_model_runs_a_timed_update() -> Result<()> {
        for m in models::MODEL_NAMES {
            let (n, spu) = time_updates(m, &ModelConfig::tiny(36, 36), 3, 2, 0.0, 2)?;
            assert_eq!(n, 2);
            assert!(spu > 0.0 && spu.is_finite());
            let (n, _) = time_updates(m, &ModelConfig::particle(6), 3, 2, 0.0, 1)?;
            assert_eq!(n, 2);
        }
        Ok(())
    }
}
