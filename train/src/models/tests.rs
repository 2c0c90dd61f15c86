//! The properties the paper's argument rests on, checked on the real model.

use super::*;
use crate::nn;
use crate::policy::{Obs, Policy, RecState};
use candle_core::{DType, Device, Tensor};
use candle_nn::VarMap;

fn small() -> ModelConfig {
    ModelConfig {
        // Meta-RL's inner step fires within a few steps.
        meta_every: 2,
        ..ModelConfig::tiny(40, 40)
    }
}

/// Odometry readings `[b, k]`, as the envs give them.
fn odometry(b: usize, k: usize) -> Tensor {
    Tensor::from_vec(
        (0..b * k)
            .map(|i| (i as f32 * 0.61).cos())
            .collect::<Vec<_>>(),
        (b, k),
        &Device::Cpu,
    )
    .unwrap()
}

fn build(cfg: &ModelConfig, seed: u64) -> (VarMap, Aap) {
    let (varmap, vb) = nn::seeded_var_builder(seed, &Device::Cpu);
    let model = Aap::new(vb, cfg).unwrap();
    (varmap, model)
}

fn frames(b: usize, cfg: &ModelConfig, seed: u64) -> Tensor {
    let InputKind::Visual { width, height } = cfg.input else {
        unreachable!()
    };
    let n = b * 3 * width * height;
    let v: Vec<f32> = (0..n)
        .map(|i| (((i as u64 * 2654435761 + seed * 97) % 1000) as f32) / 1000.0)
        .collect();
    Tensor::from_vec(v, (b, 3, height, width), &Device::Cpu).unwrap()
}

fn goal(b: usize) -> Tensor {
    Tensor::from_vec(
        (0..2 * b).map(|i| 0.5 + i as f32 * 0.1).collect::<Vec<_>>(),
        (b, 2),
        &Device::Cpu,
    )
    .unwrap()
}

/// A true drift per row, as training feeds RMA's first stage.
fn drift(b: usize) -> Tensor {
    Tensor::from_vec(
        (0..2 * b)
            .map(|i| (i as f32 * 0.37).sin())
            .collect::<Vec<_>>(),
        (b, 2),
        &Device::Cpu,
    )
    .unwrap()
}

fn max_diff(a: &Tensor, b: &Tensor) -> f32 {
    (a - b)
        .unwrap()
        .abs()
        .unwrap()
        .flatten_all()
        .unwrap()
        .max(0)
        .unwrap()
        .to_scalar::<f32>()
        .unwrap()
}

#[test]
fn permuting_action_embeddings_permutes_logits_and_keeps_the_value() {
    let cfg = small();
    let (_vm, model) = build(&cfg, 1);
    let (b, a, d) = (3, cfg.num_actions, cfg.impact);
    let det = |n: usize, k: u64| -> Vec<f32> {
        (0..n)
            .map(|i| (((i as u64 * 7919 + k) % 200) as f32) / 100.0 - 1.0)
            .collect()
    };
    let emb = Tensor::from_vec(det(b * a * d, 3), (b, a, d), &Device::Cpu).unwrap();
    let belief = Tensor::from_vec(det(b * cfg.belief, 5), (b, cfg.belief), &Device::Cpu).unwrap();
    let ActorCriticHead::OrderInvariant(head) = &model.head else {
        unreachable!()
    };
    let (logits, value) = head.forward(&emb, &belief).unwrap();
    let perm: Vec<u32> = (0..a as u32).rev().map(|i| (i * 7) % a as u32).collect();
    let mut seen = perm.clone();
    seen.sort();
    assert_eq!(seen, (0..a as u32).collect::<Vec<_>>(), "a permutation");
    let idx = Tensor::new(perm.as_slice(), &Device::Cpu).unwrap();
    let (l2, v2) = head
        .forward(&emb.index_select(&idx, 1).unwrap(), &belief)
        .unwrap();
    assert!(max_diff(&l2, &logits.index_select(&idx, 1).unwrap()) < 1e-5);
    assert!(max_diff(&v2, &value) < 1e-5);
}

#[test]
fn only_the_taken_actions_embedding_changes_and_all_start_equal() {
    let cfg = small();
    let (_vm, model) = build(&cfg, 2);
    let b = 2;
    let g = goal(b);
    let s0 = model.initial_state(b).unwrap();
    let (out0, mut s1) = model
        .step(
            &Obs {
                input: &frames(b, &cfg, 0),
                goal: Some(&g),
                drift: None,
                odometry: None,
            },
            &s0,
        )
        .unwrap();
    // t = 0: every action (but End's learned constant) has the same embedding.
    let emb0 = out0.embeddings.unwrap();
    let rows: Vec<Tensor> = (0..15).map(|i| emb0.narrow(1, i, 1).unwrap()).collect();
    for r in &rows[1..] {
        assert!(max_diff(r, &rows[0]) < 1e-7);
    }
    // Take action 4 in env 0 and action 9 in env 1.
    let taken = [4u32, 9];
    model
        .record_actions(&mut s1, &Tensor::new(&taken, &Device::Cpu).unwrap())
        .unwrap();
    let (out1, _) = model
        .step(
            &Obs {
                input: &frames(b, &cfg, 1),
                goal: Some(&g),
                drift: None,
                odometry: None,
            },
            &s1,
        )
        .unwrap();
    let emb1 = out1.embeddings.unwrap();
    for (env, &took) in taken.iter().enumerate() {
        for i in 0..cfg.num_actions {
            let d = max_diff(
                &emb0.get(env).unwrap().get(i).unwrap(),
                &emb1.get(env).unwrap().get(i).unwrap(),
            );
            if i as u32 == took {
                assert!(
                    d > 1e-4,
                    "env {env}: the taken action {i}'s embedding did not change"
                );
            } else {
                assert!(
                    d < 1e-7,
                    "env {env}: action {i} was not taken but changed by {d}"
                );
            }
        }
    }
}

#[test]
fn learned_initial_embeddings_differ_at_the_start_and_only_the_taken_one_changes() {
    let cfg = ModelConfig {
        initial_embeddings: InitialEmbeddings::Learned,
        ..small()
    };
    let (_vm, model) = build(&cfg, 2);
    let b = 2;
    let g = goal(b);
    let obs = |t| frames(b, &cfg, t);
    let step = |input: &Tensor, s: &RecState| {
        model
            .step(
                &Obs {
                    input,
                    goal: Some(&g),
                    drift: None,
                    odometry: None,
                },
                s,
            )
            .unwrap()
    };
    let (out0, mut s1) = step(&obs(0), &model.initial_state(b).unwrap());
    let emb0 = out0.embeddings.unwrap();
    let row = |e: &Tensor, env: usize, i: usize| e.get(env).unwrap().get(i).unwrap();
    assert!(max_diff(&row(&emb0, 0, 1), &row(&emb0, 0, 2)) > 1e-3);
    let logits: Vec<f32> = out0.logits.get(0).unwrap().to_vec1().unwrap();
    assert!((logits[1] - logits[2]).abs() > 1e-6, "{logits:?}");
    model
        .record_actions(&mut s1, &Tensor::new(&[4u32, 9], &Device::Cpu).unwrap())
        .unwrap();
    let (out1, mut s2) = step(&obs(1), &s1);
    let emb1 = out1.embeddings.unwrap();
    for (env, took) in [(0, 4), (1, 9)] {
        for i in 0..cfg.num_actions {
            let d = max_diff(&row(&emb0, env, i), &row(&emb1, env, i));
            assert_eq!(d > 1e-4, i == took, "env {env} action {i}: changed by {d}");
        }
    }
    // A reset brings back the learned start, not zeros.
    s2.reset_env(0).unwrap();
    let (out2, _) = step(&obs(2), &s2);
    let emb2 = out2.embeddings.unwrap();
    assert!(max_diff(&row(&emb2, 0, 4), &row(&emb0, 0, 4)) < 1e-6);
}

#[test]
fn every_parameter_receives_a_gradient() {
    for initial_embeddings in [InitialEmbeddings::Equal, InitialEmbeddings::Learned] {
        every_parameter_receives_a_gradient_with(ModelConfig {
            initial_embeddings,
            ..small()
        });
    }
}

fn every_parameter_receives_a_gradient_with(cfg: ModelConfig) {
    let (varmap, model) = build(&cfg, 3);
    let b = 2;
    let g = goal(b);
    let mut s = model.initial_state(b).unwrap();
    let mut loss = Tensor::new(0f32, &Device::Cpu).unwrap();
    for t in 0..3 {
        let (out, next) = model
            .step(
                &Obs {
                    input: &frames(b, &cfg, t),
                    goal: Some(&g),
                    drift: None,
                    odometry: None,
                },
                &s,
            )
            .unwrap();
        // Repeat actions, so memory rows are updated from non-zero states.
        let actions = Tensor::new(
            &[[2u32, 2, 5][t as usize], [15u32, 3, 3][t as usize]],
            &Device::Cpu,
        )
        .unwrap();
        let target = Tensor::ones((b, cfg.forward_out), DType::F32, &Device::Cpu).unwrap();
        let mask = Tensor::new(&[1f32, if t == 0 { 0.0 } else { 1.0 }], &Device::Cpu).unwrap();
        let fl = model
            .forward_head
            .loss(out.forward.as_ref().unwrap(), &actions, &target, &mask)
            .unwrap();
        let logp = candle_nn::ops::log_softmax(&out.logits, 1).unwrap();
        loss =
            (loss + fl + logp.mean_all().unwrap() + out.value.sqr().unwrap().mean_all().unwrap())
                .unwrap();
        s = next;
        model.record_actions(&mut s, &actions).unwrap();
    }
    let grads = loss.backward().unwrap();
    let missing = nn::grads_all_nonzero(&grads, &varmap);
    assert!(
        missing.is_empty(),
        "parameters without gradient: {missing:?}"
    );
}

#[test]
fn save_load_gives_identical_outputs_and_refuses_another_model() {
    let cfg = small();
    let (varmap, model) = build(&cfg, 4);
    let dir = tempfile::tempdir().unwrap();
    let meta = crate::checkpoint::CheckpointMeta {
        format_version: crate::checkpoint::FORMAT_VERSION,
        model: "aap".into(),
        config: cfg.clone(),
        step: 7,
    };
    crate::checkpoint::save(dir.path(), &varmap, &meta).unwrap();
    let read = crate::checkpoint::read_meta(dir.path(), "aap").unwrap();
    assert_eq!(read, meta);
    let (mut vm2, model2) = build(&read.config, 99);
    crate::checkpoint::load_weights(dir.path(), &mut vm2).unwrap();
    let g = goal(2);
    let x = frames(2, &cfg, 5);
    let (a, _) = model
        .step(
            &Obs {
                input: &x,
                goal: Some(&g),
                drift: None,
                odometry: None,
            },
            &model.initial_state(2).unwrap(),
        )
        .unwrap();
    let (b, _) = model2
        .step(
            &Obs {
                input: &x,
                goal: Some(&g),
                drift: None,
                odometry: None,
            },
            &model2.initial_state(2).unwrap(),
        )
        .unwrap();
    assert_eq!(max_diff(&a.logits, &b.logits), 0.0);
    let err = crate::checkpoint::read_meta(dir.path(), "embclip")
        .unwrap_err()
        .to_string();
    assert!(err.contains("aap") && err.contains("embclip"), "{err}");
}

#[test]
fn particle_sizes_run_on_state_vectors() {
    let cfg = ModelConfig::particle(6);
    let (_vm, model) = build(&cfg, 5);
    let x = Tensor::from_vec(
        (0..24).map(|i| i as f32 / 24.0).collect::<Vec<_>>(),
        (4, 6),
        &Device::Cpu,
    )
    .unwrap();
    let (out, _) = model
        .step(
            &Obs {
                input: &x,
                goal: None,
                drift: None,
                odometry: None,
            },
            &model.initial_state(4).unwrap(),
        )
        .unwrap();
    assert_eq!(out.logits.dims(), &[4, 12]);
    assert_eq!(out.forward.unwrap().dims(), &[4, 12, 4]);
}

#[test]
fn every_named_model_runs_and_every_parameter_learns() {
    let cfg = small();
    for name in MODEL_NAMES {
        let (varmap, vb) = nn::seeded_var_builder(6, &Device::Cpu);
        let model = super::build(name, vb, &cfg).unwrap();
        let b = 2;
        let g = goal(b);
        let mut s = model.initial_state(b).unwrap();
        let mut loss = Tensor::new(0f32, &Device::Cpu).unwrap();
        for t in 0..3usize {
            let (out, next) = model
                .step(
                    &Obs {
                        input: &frames(b, &cfg, t as u64),
                        goal: Some(&g),
                        drift: Some(&drift(b)),
                        odometry: Some(&odometry(b, cfg.forward_out)),
                    },
                    &s,
                )
                .unwrap();
            assert_eq!(out.logits.dims(), &[b, cfg.num_actions], "{name}");
            // Pick each logit differently so a shared logit bias would show.
            let w = Tensor::arange(0f32, cfg.num_actions as f32, &Device::Cpu)
                .unwrap()
                .unsqueeze(0)
                .unwrap();
            let l = out
                .logits
                .broadcast_mul(&w)
                .unwrap()
                .sqr()
                .unwrap()
                .mean_all()
                .unwrap();
            let v = out.value.sqr().unwrap().mean_all().unwrap();
            loss = ((loss + l).unwrap() + v).unwrap();
            if let Some(f) = &out.forward {
                loss = (loss + f.sqr().unwrap().mean_all().unwrap()).unwrap();
            }
            s = next;
            let actions = Tensor::new(&[[2u32, 2, 5][t], [7u32, 3, 3][t]], &Device::Cpu).unwrap();
            model.record_actions(&mut s, &actions).unwrap();
        }
        let grads = loss.backward().unwrap();
        let mut missing = nn::grads_all_nonzero(&grads, &varmap);
        // Parameters of a later stage (RMA's adapter) learn from that stage's loss.
        missing.retain(|n| model.trainable(n));
        assert!(
            missing.is_empty(),
            "{name}: parameters without gradient: {missing:?}"
        );
    }
}

/// `small()` with a pretrained CNN of 24 features, frozen or fine-tuned.
fn pretrained(frozen: bool) -> ModelConfig {
    ModelConfig {
        frame_encoder: FrameEncoder::Pretrained {
            features: 24,
            frozen,
            detector_cells: 0,
            near_cell: false,
        },
        ..small()
    }
}

/// A frozen CNN is the fine-tuned model with the CNN run ahead: the same
/// weights give the same outputs from its features as from the frames,
/// while no gradient reaches the CNN and the optimiser leaves it out.
#[test]
fn a_frozen_cnn_gives_the_same_outputs_from_features_and_gets_no_gradient() {
    use crate::policy::Sequence;
    let (t, b) = (4, 2);
    for (mi, name) in MODEL_NAMES.iter().enumerate() {
        let run = |frozen: bool| {
            let cfg = pretrained(frozen);
            let (vm, vb) = nn::seeded_var_builder(20 + mi as u64, &Device::Cpu);
            let model = super::build(name, vb, &cfg).unwrap();
            let input = model.preprocess(&frames(t * b, &cfg, 5)).unwrap();
            let g = goal(t * b);
            let dr = drift(t * b);
            let odo = odometry(t * b, cfg.forward_out);
            let actions: Vec<u32> = (0..t * b).map(|i| (i * 3 % 16) as u32).collect();
            let actions = Tensor::from_vec(actions, (t, b), &Device::Cpu).unwrap();
            let starts = Tensor::zeros((t, b), DType::F32, &Device::Cpu).unwrap();
            let seq = Sequence {
                obs: Obs {
                    input: &input,
                    goal: Some(&g),
                    drift: Some(&dr),
                    odometry: Some(&odo),
                },
                actions: &actions,
                starts: &starts,
                t,
                b,
            };
            let init = model.initial_state(b).unwrap();
            let out = model.evaluate_sequence(&seq, &init).unwrap();
            let grads = out.logits.sum_all().unwrap().backward().unwrap();
            let trained: Vec<String> = nn::sorted_vars(&vm)
                .into_iter()
                .filter(|(n, _)| super::trains(model.as_ref(), &cfg, n))
                .map(|(n, _)| n)
                .collect();
            let reached: Vec<String> = nn::sorted_vars(&vm)
                .into_iter()
                .filter(|(_, v)| grads.get(v.as_tensor()).is_some())
                .map(|(n, _)| n)
                .collect();
            (input.dims().to_vec(), out.logits, trained, reached)
        };
        let (dims_f, logits_f, trained_f, reached_f) = run(true);
        let (dims_t, logits_t, trained_t, reached_t) = run(false);
        assert_eq!(dims_f, vec![t * b, 24], "{name}: a rollout keeps features");
        assert_eq!(dims_t.len(), 4, "{name}: fine-tuning keeps frames");
        assert!(max_diff(&logits_f, &logits_t) < 1e-5, "{name}");
        let cnn = |n: &String| n.starts_with("visual.") && !n.starts_with("visual.adapter.");
        assert!(
            trained_t.iter().any(cnn),
            "{name}: fine-tuning trains the CNN"
        );
        assert!(
            !trained_f.iter().any(cnn),
            "{name}: the frozen CNN is not trained"
        );
        assert!(
            !reached_f.iter().any(cnn),
            "{name}: a gradient reached the frozen CNN"
        );
        assert!(
            reached_t.iter().any(cnn),
            "{name}: no gradient reached the fine-tuned CNN"
        );
        let adapter = "visual.adapter.weight".to_string();
        assert!(
            trained_f.contains(&adapter) && reached_f.contains(&adapter),
            "{name}"
        );
        assert_eq!(
            trained_t.len(),
            trained_f.len() + 8,
            "{name}: 3 convs + fc, weight and bias"
        );
    }
}

#[test]
fn sequence_evaluation_equals_stepping_for_every_model() {
    use crate::policy::{step_by_step, Sequence};
    let (t, b) = (5, 3);
    let particle = ModelConfig {
        meta_every: 2,
        ..ModelConfig::particle(6)
    };
    let learned = ModelConfig {
        initial_embeddings: InitialEmbeddings::Learned,
        ..small()
    };
    let frozen = pretrained(true);
    for (ci, cfg) in [small(), particle, learned, frozen].into_iter().enumerate() {
        for (mi, name) in MODEL_NAMES.iter().enumerate() {
            let (_vm, vb) = nn::seeded_var_builder(10 + mi as u64, &Device::Cpu);
            let model = super::build(name, vb, &cfg).unwrap();
            let input = match cfg.input {
                InputKind::Visual { .. } => frames(t * b, &cfg, 3),
                InputKind::State { dim } => Tensor::from_vec(
                    (0..t * b * dim)
                        .map(|i| ((i * 37 % 100) as f32) / 50.0 - 1.0)
                        .collect::<Vec<_>>(),
                    (t * b, dim),
                    &Device::Cpu,
                )
                .unwrap(),
            };
            let input = model.preprocess(&input).unwrap();
            let g = goal(t * b);
            let goal_in = (cfg.goal == GoalKind::PointNav).then_some(&g);
            let dr = drift(t * b);
            let odo = odometry(t * b, cfg.forward_out);
            let actions: Vec<u32> = (0..t * b)
                .map(|i| (i * 5 % cfg.num_actions) as u32)
                .collect();
            let actions = Tensor::from_vec(actions, (t, b), &Device::Cpu).unwrap();
            // Env 1 starts a new episode at t = 2, env 2 at t = 0 and 3.
            let mut starts = vec![0f32; t * b];
            starts[2 * b + 1] = 1.0;
            starts[2] = 1.0;
            starts[3 * b + 2] = 1.0;
            let starts = Tensor::from_vec(starts, (t, b), &Device::Cpu).unwrap();
            // Start mid-episode: a state after two real steps.
            let mut init = model.initial_state(b).unwrap();
            for k in 0..2 {
                let gk = goal_in.map(|g| g.narrow(0, k * b, b).unwrap());
                let dk = dr.narrow(0, k * b, b).unwrap();
                let o = Obs {
                    input: &input.narrow(0, k * b, b).unwrap(),
                    goal: gk.as_ref(),
                    drift: Some(&dk),
                    odometry: Some(&odo.narrow(0, k * b, b).unwrap()),
                };
                init = model.step(&o, &init).unwrap().1;
                model
                    .record_actions(&mut init, &actions.get(4 - k).unwrap())
                    .unwrap();
            }
            let seq = Sequence {
                obs: Obs {
                    input: &input,
                    goal: goal_in,
                    drift: Some(&dr),
                    odometry: Some(&odo),
                },
                actions: &actions,
                starts: &starts,
                t,
                b,
            };
            let fast = model.evaluate_sequence(&seq, &init).unwrap();
            let slow = step_by_step(model.as_ref(), &seq, &init).unwrap();
            let what = format!("{name} (config {ci})");
            assert!(max_diff(&fast.logits, &slow.logits) < 1e-5, "{what} logits");
            assert!(max_diff(&fast.value, &slow.value) < 1e-5, "{what} value");
            match (fast.forward, slow.forward) {
                (Some(a), Some(b)) => assert!(max_diff(&a, &b) < 1e-5, "{what} forward"),
                (None, None) => {}
                _ => panic!("{what}: forward present in one evaluation only"),
            }
        }
    }
}

#[test]
fn rma_stage_two_trains_only_its_adapter_and_needs_no_true_drift() {
    use crate::policy::Sequence;
    let cfg = ModelConfig {
        rma_stage: 2,
        ..ModelConfig::particle(6)
    };
    let (varmap, vb) = nn::seeded_var_builder(3, &Device::Cpu);
    let model = super::build("rma", vb, &cfg).unwrap();
    let (t, b) = (20, 2);
    let input = Tensor::from_vec(
        (0..t * b * 6)
            .map(|i| ((i * 13 % 29) as f32) / 29.0)
            .collect::<Vec<_>>(),
        (t * b, 6),
        &Device::Cpu,
    )
    .unwrap();
    // Evaluation gives no drift: stage 2 acts from its history alone.
    let s = model.initial_state(b).unwrap();
    let obs = Obs {
        input: &input.narrow(0, 0, b).unwrap(),
        goal: None,
        drift: None,
        odometry: None,
    };
    assert!(model.step(&obs, &s).is_ok());
    let actions = Tensor::from_vec(
        (0..t * b).map(|i| (i % 12) as u32).collect::<Vec<_>>(),
        (t, b),
        &Device::Cpu,
    )
    .unwrap();
    let starts = Tensor::zeros((t, b), candle_core::DType::F32, &Device::Cpu).unwrap();
    let dr = drift(t * b);
    let out = model
        .evaluate_sequence(
            &Sequence {
                obs: Obs {
                    input: &input,
                    goal: None,
                    drift: Some(&dr),
                    odometry: None,
                },
                actions: &actions,
                starts: &starts,
                t,
                b,
            },
            &s,
        )
        .unwrap();
    assert!(!model.trains_rl());
    let loss = out.extra_loss.expect("stage 2 regresses the latent");
    let grads = loss.backward().unwrap();
    let missing = nn::grads_all_nonzero(&grads, &varmap);
    let trained: Vec<_> = nn::sorted_vars(&varmap)
        .into_iter()
        .map(|(n, _)| n)
        .filter(|n| model.trainable(n))
        .collect();
    assert!(!trained.is_empty() && trained.iter().all(|n| n.starts_with("rma.adapter")));
    assert!(
        trained.iter().all(|n| !missing.contains(n)),
        "adapter without gradient: {missing:?}"
    );
    // Stage 1 without the true drift is refused with a reason.
    let (_v1, vb1) = nn::seeded_var_builder(3, &Device::Cpu);
    let s1 = super::build("rma", vb1, &ModelConfig::particle(6)).unwrap();
    let err = s1.step(&obs, &s1.initial_state(b).unwrap()).err().unwrap();
    assert!(err.to_string().contains("true drift"), "{err}");
}

/// Supervised, the policy path (goal embedder → GRU → actor) learns an
/// action that depends on the goal alone: the turn that faces it. A check
/// that imitation's gradient reaches the goal input through the GRU. The
/// AAP starts from learned embeddings: with the paper's equal start, its
/// order-invariant head gives every action not yet taken the same logit.
#[test]
fn a_goal_dependent_action_is_learned_by_imitation() {
    use crate::policy::Sequence;
    let cfg = ModelConfig {
        initial_embeddings: InitialEmbeddings::Learned,
        ..ModelConfig::tiny(40, 40)
    };
    let (t, b) = (8, 8);
    let n = t * b;
    let phi: Vec<f32> = (0..n)
        .map(|i| ((i * 37 % 64) as f32 / 64.0 - 0.5) * 6.2)
        .collect();
    let g: Vec<f32> = phi
        .iter()
        .enumerate()
        .flat_map(|(i, &p)| [1.0 + (i % 5) as f32, p])
        .collect();
    let goal_t = Tensor::from_vec(g, (n, 2), &Device::Cpu).unwrap();
    let labels: Vec<u32> = phi
        .iter()
        .map(|p| 3 + ((p.to_degrees() / 30.0).round() as i32).rem_euclid(12) as u32)
        .collect();
    let labels = Tensor::from_vec(labels, n, &Device::Cpu).unwrap();
    let input = frames(n, &cfg, 1);
    let actions = Tensor::zeros((t, b), DType::U32, &Device::Cpu).unwrap();
    let starts = Tensor::zeros((t, b), DType::F32, &Device::Cpu).unwrap();
    let odo = odometry(n, cfg.forward_out);
    for name in ["embclip", "aap"] {
        let (varmap, vb) = nn::seeded_var_builder(5, &Device::Cpu);
        let model = super::build(name, vb, &cfg).unwrap();
        let mut opt = crate::optim::Adam::new(&varmap, 3e-3).unwrap();
        let ce = |model: &dyn Policy| {
            let seq = Sequence {
                obs: Obs {
                    input: &input,
                    goal: Some(&goal_t),
                    drift: None,
                    odometry: Some(&odo),
                },
                actions: &actions,
                starts: &starts,
                t,
                b,
            };
            let out = model
                .evaluate_sequence(&seq, &model.initial_state(b).unwrap())
                .unwrap();
            crate::ppo::loss::imitation_loss(&out.logits, &labels).unwrap()
        };
        let first = ce(model.as_ref()).to_scalar::<f32>().unwrap();
        for _ in 0..300 {
            opt.step(&ce(model.as_ref()).backward().unwrap()).unwrap();
        }
        let last = ce(model.as_ref()).to_scalar::<f32>().unwrap();
        eprintln!("{name}: imitation CE {first:.3} -> {last:.3}");
        assert!(last < 0.3 * first, "{name}: {first} -> {last}");
    }
}

/// With a pretrained detector, every model's ObjectNav goal reads the
/// detector's logits of the target category and of no other: raising
/// another category's logit leaves the policy as it was.
#[test]
fn an_objectnav_goal_reads_the_detector_at_its_own_category_only() {
    let (n, cells, target) = (3, 4, 5u32);
    let cfg = ModelConfig {
        goal: GoalKind::ObjectNav { categories: 12 },
        frame_encoder: FrameEncoder::Pretrained {
            features: 24,
            frozen: true,
            detector_cells: cells,
            near_cell: false,
        },
        ..small()
    };
    let dev = Device::Cpu;
    for (mi, name) in MODEL_NAMES.iter().enumerate() {
        let (_vm, vb) = nn::seeded_var_builder(40 + mi as u64, &dev);
        let model = super::build(name, vb, &cfg).unwrap();
        let input = model.preprocess(&frames(n, &cfg, 7)).unwrap();
        assert_eq!(input.dims(), &[n, 24 + 12 * cells], "{name}");
        let g = Tensor::from_vec(vec![target; n], n, &dev).unwrap();
        let (dr, odo) = (drift(n), odometry(n, cfg.forward_out));
        let logits = |x: &Tensor| {
            let obs = Obs {
                input: x,
                goal: Some(&g),
                drift: Some(&dr),
                odometry: Some(&odo),
            };
            let s = model.initial_state(n).unwrap();
            model.step(&obs, &s).unwrap().0.logits
        };
        let bump = |col: usize| {
            let mut v = vec![0f32; 24 + 12 * cells];
            v[col] = 5.0;
            let d = Tensor::from_vec(v, (1, 24 + 12 * cells), &dev).unwrap();
            input.broadcast_add(&d).unwrap()
        };
        let base = logits(&input);
        let other = logits(&bump(24 + 7 * cells + 1));
        let own = logits(&bump(24 + target as usize * cells + 1));
        assert_eq!(
            max_diff(&other, &base),
            0.0,
            "{name}: read another category"
        );
        assert!(
            max_diff(&own, &base) > 1e-6,
            "{name}: ignored its target's cells"
        );
    }
}
