//! The PPO loop, top to bottom like CleanRL's `ppo.py`: collect a rollout,
//! compute GAE, then several epochs of minibatch updates over whole env
//! sequences (BPTT) with `L = L_clip + c_v L_value - c_e H + α L_forward`.

use super::envs::{make_envs, EpisodeStats};
use super::gae::gae;
pub use super::log::UpdateLog;
use super::log::{Accum, MetricsFiles, WINDOW};
use super::loss::{normalize, ppo_loss, PpoBatch};
use super::rollout::collect;
use super::state::{self, TrainState};
use super::TrainConfig;
use crate::checkpoint::{CheckpointMeta, FORMAT_VERSION};
use crate::models::heads::forward_loss;
use crate::policy::Sequence;
use crate::{models, nn, optim::Adam};
use anyhow::{bail, Context, Result};
use candle_core::{Device, Tensor};
use rand::seq::SliceRandom;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};
use std::collections::VecDeque;
use std::path::PathBuf;

pub struct TrainOptions {
    pub out: PathBuf,
    /// Start from these weights (e.g. a pretraining run's checkpoint):
    /// every parameter with the same name and shape is loaded.
    pub init: Option<PathBuf>,
    /// Also continue the Adam moments saved with `init` (a fine-tune
    /// without the optimiser's restart); needs `init`.
    pub init_optimizer: bool,
    /// Continue `out`'s checkpoint.
    pub resume: bool,
    pub progress: bool,
}

#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct TrainSummary {
    pub model: String,
    pub updates: u64,
    pub env_steps: u64,
    pub wall_seconds: f64,
    pub final_log: Option<UpdateLog>,
    pub checkpoint: PathBuf,
    /// Revision, host, adapter, threads and command line of this process.
    #[serde(default)]
    pub provenance: Option<dataset::provenance::Provenance>,
}

pub fn train(cfg: &TrainConfig, opts: &TrainOptions) -> Result<TrainSummary> {
    cfg.validate()?;
    let dev = Device::Cpu;
    let p = &cfg.ppo;
    let model_cfg = cfg.model_config()?;
    let per_update = (p.num_envs * p.rollout) as u64;
    let num_updates = cfg.total_steps.div_ceil(per_update);
    std::fs::create_dir_all(&opts.out)
        .with_context(|| format!("creating {}", opts.out.display()))?;

    // Model, optimiser, and where the run starts.
    let (mut varmap, vb) = nn::seeded_var_builder(cfg.seed, &dev);
    let policy = models::build(&cfg.model, vb, &model_cfg)?;
    // Models with frozen stages (RMA's second) name what they train; a
    // frozen pretrained CNN trains nothing.
    let mut opt = Adam::new_filtered(&varmap, p.lr, |n| {
        models::trains(policy.as_ref(), &model_cfg, n)
    })?;
    if opt.vars().is_empty() {
        bail!(
            "model {:?} trains no parameter in this configuration",
            cfg.model
        );
    }
    let vars = opt.vars();
    let mut guard = nn::SkipNonFinite::default();
    let existing = state::find(&opts.out);
    let (restored, first_update) = match (existing, opts.resume) {
        (Some(dir), true) => {
            let r = state::load(&dir, &cfg.model, &mut varmap, &mut opt, &dev)?;
            let started = &r.state.config;
            // Only the length may differ (a larger `total_steps` extends the
            // run), and which checkpoints are kept, which changes no update.
            let length_only = TrainConfig {
                total_steps: cfg.total_steps,
                keep_checkpoint_every_steps: cfg.keep_checkpoint_every_steps,
                ..started.clone()
            } == *cfg;
            if !length_only {
                bail!(
                    "{}: the run was started with another config; resume with the same one or use a new --out",
                    dir.display()
                );
            }
            if cfg.total_steps < started.total_steps {
                bail!(
                    "{}: the run was started for total_steps = {}; resume it with at least that many, or use a new --out",
                    dir.display(),
                    started.total_steps
                );
            }
            let u = r.state.update;
            if cfg.total_steps > started.total_steps {
                log::info!(
                    "extending {} from {} to {} steps: the linear learning-rate decay restarts from update {u} of {num_updates}",
                    opts.out.display(),
                    started.total_steps,
                    cfg.total_steps
                );
            }
            (Some(r), u)
        }
        (Some(dir), false) => bail!(
            "{} already holds a run; pass --resume to continue it or choose a new --out",
            dir.display()
        ),
        (None, _) => {
            if let Some(init) = &opts.init {
                let n = crate::checkpoint::load_matching(init, &varmap, &dev)?;
                log::info!("initialised {n} parameters from {}", init.display());
            }
            // The pretrained CNN last, so it is the card's whatever --init held.
            if let Some(e) = &cfg.encoder {
                let n = crate::encoder::load_into(&e.path, &varmap, &dev)?;
                log::info!(
                    "loaded the {n} tensors of the frame encoder {}",
                    e.path.display()
                );
            }
            if opts.init_optimizer {
                let Some(init) = &opts.init else {
                    bail!("--init-optimizer needs --init (the run whose optimiser to continue)");
                };
                opt.load(&state::optimizer_path(init)).context(
                    "--init-optimizer: the init's Adam state must cover every trained parameter (a run of the same model); without the flag Adam starts fresh",
                )?;
                log::info!(
                    "continuing Adam's moments of {} at its step {}",
                    init.display(),
                    opt.step
                );
            }
            (None, 0)
        }
    };
    let mut envs = make_envs(
        &cfg.env,
        p.num_envs,
        cfg.seed,
        restored.as_ref().map(|r| r.state.envs.clone()),
    )?;
    let n = envs.num_envs();
    if envs.num_actions() != model_cfg.num_actions {
        bail!(
            "model_config.num_actions is {} but the environment has {} actions",
            model_cfg.num_actions,
            envs.num_actions()
        );
    }
    let mut rng = ChaCha8Rng::seed_from_u64(cfg.seed ^ 0xA11C_E5ED);
    let (mut rec, mut next_start, mut env_steps) = match restored {
        Some(r) => {
            rng.set_word_pos(r.state.rng_word_pos);
            (r.rec, r.state.next_start, r.state.env_steps)
        }
        None => (policy.initial_state(n)?, vec![1.0; n], 0),
    };
    // A kill between a checkpoint and its kept copy: make the copy now.
    if first_update > 0
        && passes_keep(cfg.keep_checkpoint_every_steps, env_steps, per_update)
        && !state::kept_dir(&opts.out, env_steps).exists()
    {
        state::keep(&opts.out, env_steps)?;
    }
    let logs = MetricsFiles::open(&opts.out, first_update)?;
    let mut recent: VecDeque<EpisodeStats> = logs.recent_episodes.clone();
    let mut episodes = logs.episodes;
    let mut logs = logs;

    let bar = progress_bar(opts.progress, num_updates * per_update, env_steps);
    let started = std::time::Instant::now();
    let meta = CheckpointMeta {
        format_version: FORMAT_VERSION,
        model: cfg.model.clone(),
        config: model_cfg.clone(),
        step: first_update,
    };
    let mut last = None;
    for update in first_update..num_updates {
        let t0 = std::time::Instant::now();
        // Linear learning-rate decay to 0.
        if p.anneal_lr {
            opt.lr = p.lr * (1.0 - update as f64 / num_updates as f64);
        }

        // β of the imitation term at the start of this update (0: off).
        let imitation = p.imitation_at(env_steps);

        // 1. Rollout.
        let ro = collect(
            policy.as_ref(),
            envs.as_mut(),
            &model_cfg,
            p.rollout,
            &mut rec,
            &mut next_start,
            &mut rng,
            imitation > 0.0,
            &dev,
        )?;
        env_steps += per_update;
        let rollout_seconds = t0.elapsed().as_secs_f64();
        for ep in &ro.finished {
            recent.push_back(*ep);
            if recent.len() > WINDOW {
                recent.pop_front();
            }
        }
        episodes += ro.finished.len() as u64;

        // 2. Advantages.
        let (adv, returns) = gae(
            &ro.rewards,
            &ro.values,
            &ro.dones,
            &ro.last_values,
            n,
            p.gamma,
            p.gae_lambda,
        );

        // 3. Epochs of minibatches, each a set of whole env sequences.
        let mb_envs = n / p.minibatches;
        let k = envs.target_dim();
        let mut acc = Accum::default();
        for _epoch in 0..p.epochs {
            let mut order: Vec<usize> = (0..n).collect();
            order.shuffle(&mut rng);
            for chunk in order.chunks(mb_envs) {
                let mb = minibatch_loss(
                    policy.as_ref(),
                    &ro,
                    &adv,
                    &returns,
                    chunk,
                    p,
                    imitation,
                    k,
                    &dev,
                )?;
                let mut grads = mb.total.backward()?;
                let norm = nn::clip_grad_norm(&mut grads, &vars, p.max_grad_norm)?;
                let names: Vec<String> = mb
                    .scalars
                    .iter()
                    .map(|(n, _)| format!("{n} loss"))
                    .collect();
                let mut values: Vec<(&str, f64)> = (names.iter())
                    .zip(&mb.scalars)
                    .map(|(n, (_, v))| (n.as_str(), *v as f64))
                    .collect();
                values.push(("gradient norm", norm));
                let take =
                    guard.check(
                        &format!("update {}", update + 1),
                        &values,
                        || match state::find(&opts.out) {
                            Some(d) => format!("the last good checkpoint is {}", d.display()),
                            None => "no checkpoint had been written yet".to_string(),
                        },
                    )?;
                if !take {
                    continue;
                }
                opt.step(&grads)?;
                acc.add(&mb, imitation, norm);
            }
        }

        // 4. Log, checkpoint.
        let done = update + 1;
        let mut log = acc.log(
            done,
            env_steps,
            per_update as f64 / t0.elapsed().as_secs_f64(),
            &recent,
            episodes,
            opt.lr,
        );
        log.expert_entropy = ro.expert.as_deref().map(super::log::marginal_entropy);
        log.rollout_seconds = rollout_seconds;
        log.learn_seconds = t0.elapsed().as_secs_f64() - rollout_seconds;
        logs.append(&log, &recent, episodes)?;
        bar.set_position(env_steps);
        bar.set_message(format!(
            "SR {} · ent {:.2}",
            log.success_rate
                .map_or("-".into(), |s| format!("{:.0}%", 100.0 * s)),
            log.entropy
        ));
        let keep = passes_keep(cfg.keep_checkpoint_every_steps, env_steps, per_update);
        if done % cfg.checkpoint_every == 0 || done == num_updates || keep {
            let st = TrainState {
                update: done,
                env_steps,
                rng_word_pos: rng.get_word_pos(),
                envs: envs.snapshot(),
                next_start: next_start.clone(),
                config: cfg.clone(),
            };
            let meta = CheckpointMeta {
                step: done,
                ..meta.clone()
            };
            state::save(
                &opts.out,
                &varmap,
                &meta,
                &cfg.env_config(),
                &opt,
                &rec,
                &st,
            )?;
            if keep {
                state::keep(&opts.out, env_steps)?;
            }
        }
        last = Some(log);
    }
    bar.finish();
    let summary = TrainSummary {
        model: cfg.model.clone(),
        updates: num_updates,
        env_steps,
        wall_seconds: started.elapsed().as_secs_f64(),
        final_log: last,
        checkpoint: state::checkpoint_dir(&opts.out),
        provenance: Some(match cfg.env {
            super::EnvSection::Nav { .. } => dataset::provenance::Provenance::with_gpu(),
            _ => dataset::provenance::Provenance::here(None),
        }),
    };
    dataset::manifest::write_json_atomic(&opts.out.join("train.json"), &summary)?;
    Ok(summary)
}

/// One minibatch's loss: `L_clip + c_v L_value - c_e H + α L_forward
/// + β L_imitation` over the whole sequences of the envs `chunk`.
pub struct MinibatchLoss {
    pub total: Tensor,
    pub ppo: super::loss::PpoLoss,
    /// Whether a forward loss was part of `total`.
    pub forward: bool,
    /// (name, value) of the policy, value, entropy, forward, model-specific
    /// and imitation losses.
    pub scalars: [(&'static str, f32); 6],
    /// Whether a model-specific loss was part of `total`.
    pub extra: bool,
    /// Whether the imitation term was part of `total`.
    pub imitation: bool,
}

#[allow(clippy::too_many_arguments)] // the update's inputs, each used once
pub fn minibatch_loss(
    policy: &dyn crate::policy::Policy,
    ro: &super::rollout::Rollout,
    adv: &[f32],
    returns: &[f32],
    chunk: &[usize],
    p: &super::PpoConfig,
    imitation: f32,
    k: usize,
    dev: &Device,
) -> Result<MinibatchLoss> {
    let rows = ro.rows(chunk);
    let pick = |v: &[f32]| rows.iter().map(|&r| v[r as usize]).collect::<Vec<f32>>();
    let rows_t = Tensor::from_slice(&rows, rows.len(), dev)?;
    let envs_t = Tensor::from_vec(
        chunk.iter().map(|&e| e as u32).collect::<Vec<_>>(),
        chunk.len(),
        dev,
    )?;
    let obs = ro.obs_rows(&rows_t)?;
    let m = rows.len();
    let actions: Vec<u32> = rows.iter().map(|&r| ro.actions[r as usize]).collect();
    let actions_t = Tensor::from_vec(actions, (ro.t, chunk.len()), dev)?;
    let starts_t = Tensor::from_vec(pick(&ro.starts), (ro.t, chunk.len()), dev)?;
    let seq = Sequence {
        obs: obs.as_obs(),
        actions: &actions_t,
        starts: &starts_t,
        t: ro.t,
        b: chunk.len(),
    };
    let out = policy.evaluate_sequence(&seq, &ro.init_for(&envs_t)?)?;
    let mb_adv = if p.normalize_advantages {
        normalize(&pick(adv))
    } else {
        pick(adv)
    };
    let flat_actions = actions_t.flatten_all()?;
    let l = ppo_loss(
        &PpoBatch {
            logits: &out.logits,
            values: &out.value,
            actions: &flat_actions,
            old_logp: &Tensor::from_vec(pick(&ro.logp), m, dev)?,
            old_values: &Tensor::from_vec(pick(&ro.values), m, dev)?,
            advantages: &Tensor::from_vec(mb_adv, m, dev)?,
            returns: &Tensor::from_vec(pick(returns), m, dev)?,
        },
        p.clip,
    )?;
    let mut total =
        ((&l.policy + (&l.value * p.value_coef as f64)?)? - (&l.entropy * p.entropy_coef as f64)?)?;
    let mut fwd = None;
    if let (Some(pred), true) = (&out.forward, p.forward_coef > 0.0) {
        let target: Vec<f32> = rows
            .iter()
            .flat_map(|&r| ro.targets[r as usize * k..(r as usize + 1) * k].to_vec())
            .collect();
        let f = forward_loss(
            pred,
            &flat_actions,
            &Tensor::from_vec(target, (m, k), dev)?,
            &Tensor::from_vec(pick(&ro.target_mask), m, dev)?,
        )?;
        total = (total + (&f * p.forward_coef as f64)?)?;
        fwd = Some(f);
    }
    // Imitation of the expert on the policy's own states (kickstarting).
    let mut imit = None;
    if imitation > 0.0 {
        let Some(expert) = &ro.expert else {
            bail!("imitation is on but the rollout recorded no expert actions");
        };
        let expert = Tensor::from_vec(pick_u32(expert, &rows), m, dev)?;
        let i = super::loss::imitation_loss(&out.logits, &expert)?;
        total = (total + (&i * imitation as f64)?)?;
        imit = Some(i);
    }
    // A model-specific term; a model that does not train on PPO (RMA's
    // second stage) optimises it alone.
    let extra = out.extra_loss.clone();
    match (&extra, policy.trains_rl()) {
        (Some(e), true) => total = (total + e)?,
        (Some(e), false) => total = e.clone(),
        (None, false) => bail!("the model trains no RL loss and gives no loss of its own"),
        (None, true) => {}
    }
    let scalars = [
        ("policy", l.policy.to_scalar::<f32>()?),
        ("value", l.value.to_scalar::<f32>()?),
        ("entropy", l.entropy.to_scalar::<f32>()?),
        (
            "forward",
            fwd.as_ref().map_or(Ok(0.0), |f| f.to_scalar::<f32>())?,
        ),
        (
            "model-specific",
            extra.as_ref().map_or(Ok(0.0), |f| f.to_scalar::<f32>())?,
        ),
        (
            "imitation",
            imit.as_ref().map_or(Ok(0.0), |f| f.to_scalar::<f32>())?,
        ),
    ];
    Ok(MinibatchLoss {
        total,
        ppo: l,
        forward: fwd.is_some(),
        extra: extra.is_some(),
        imitation: imit.is_some(),
        scalars,
    })
}

fn pick_u32(v: &[u32], rows: &[u32]) -> Vec<u32> {
    rows.iter().map(|&r| v[r as usize]).collect()
}

/// Whether the update that brought the run to `env_steps` passed a multiple
/// of `every` (the kept checkpoints' schedule).
fn passes_keep(every: Option<u64>, env_steps: u64, per_update: u64) -> bool {
    every.is_some_and(|k| env_steps / k > env_steps.saturating_sub(per_update) / k)
}

fn progress_bar(show: bool, total: u64, pos: u64) -> indicatif::ProgressBar {
    let bar = if show {
        indicatif::ProgressBar::new(total)
    } else {
        indicatif::ProgressBar::hidden()
    };
    bar.set_style(
        indicatif::ProgressStyle::with_template(
            "train {bar:30} {human_pos}/{human_len} steps {per_sec} {msg} eta {eta}",
        )
        .unwrap(),
    );
    bar.set_position(pos);
    bar
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::ppo::envs::make_envs;
    use crate::ppo::rollout::collect;
    use crate::ppo::EnvSection;

    /// The whole PPO + forward loss of a real particle rollout reaches every
    /// parameter of every model (candle drops gradients silently otherwise).
    #[test]
    fn every_parameter_of_every_model_gets_a_ppo_gradient() {
        let dev = Device::Cpu;
        let env = EnvSection::Particle {
            task: render::envs::particle::ParticleTask::ObjectPush,
            config: Default::default(),
            drift_deg: (-90.0, 90.0),
        };
        let p = crate::ppo::PpoConfig {
            num_envs: 3,
            rollout: 6,
            ..Default::default()
        };
        let cfg = crate::models::ModelConfig {
            belief: 16,
            impact: 16,
            state_change: 16,
            visual_features: 16,
            oi_heads: 2,
            oi_ff: 16,
            oi_layers: 1,
            // Meta-RL's inner step fires inside the rollouts.
            meta_every: 3,
            ..crate::models::ModelConfig::particle(10)
        };
        for name in crate::models::MODEL_NAMES {
            let (varmap, vb) = nn::seeded_var_builder(1, &dev);
            let policy = models::build(name, vb, &cfg).unwrap();
            let mut envs = make_envs(&env, p.num_envs, 0, None).unwrap();
            let mut rec = policy.initial_state(3).unwrap();
            let mut starts = vec![1.0; 3];
            let mut rng = ChaCha8Rng::seed_from_u64(0);
            // Two rollouts, so the second starts mid-episode.
            let mut ro = None;
            for _ in 0..2 {
                ro = Some(
                    collect(
                        policy.as_ref(),
                        envs.as_mut(),
                        &cfg,
                        p.rollout,
                        &mut rec,
                        &mut starts,
                        &mut rng,
                        false,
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
                3,
                0.99,
                0.95,
            );
            let mb = minibatch_loss(policy.as_ref(), &ro, &adv, &ret, &[2, 0], &p, 0.0, 4, &dev)
                .unwrap();
            let has_forward = !["embclip", "action-semantics", "rma"].contains(&name);
            assert_eq!(mb.forward, has_forward, "{name}");
            let grads = mb.total.backward().unwrap();
            let mut missing = nn::grads_all_nonzero(&grads, &varmap);
            missing.retain(|n| policy.trainable(n));
            assert!(missing.is_empty(), "{name}: no gradient for {missing:?}");
        }
    }
}
