//! The PPO loop, top to bottom like CleanRL's `ppo.py`: collect a rollout,
//! compute GAE, then several epochs of minibatch updates over whole env
//! sequences (BPTT) with `L = L_clip + c_v L_value - c_e H + α L_forward`.

use super::envs::{make_envs, EpisodeStats};
use super::gae::gae;
pub use super::log::UpdateLog;
use super::log::{Accum, MetricsFiles, WINDOW};
use super::loss::minibatch_gradients;
use super::rollout::collect;
use super::state::{self, TrainState};
use super::TrainConfig;
use crate::checkpoint::{CheckpointMeta, FORMAT_VERSION};
use crate::run_dir::{RunDir, Stage};
use crate::{models, nn, optim::Adam};
use anyhow::{bail, Context, Result};
use rand::seq::SliceRandom;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};
use std::collections::VecDeque;
use std::path::PathBuf;

pub struct TrainOptions {
    /// Run folder (created if missing): checkpoints, metrics logs and `train.json`.
    pub out: PathBuf,
    /// Start from these weights (e.g. a pretraining run's checkpoint):
    /// every parameter with the same name and shape is loaded.
    pub init: Option<PathBuf>,
    /// Also continue the Adam moments saved with `init` (a fine-tune
    /// without the optimiser's restart); needs `init`.
    pub init_optimizer: bool,
    /// Continue `out`'s checkpoint.
    pub resume: bool,
    /// Show a progress bar on the terminal.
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
    let dev = crate::device::current();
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
    let restored = state::start(
        cfg,
        &opts.out,
        opts.resume,
        opts.init.as_deref(),
        opts.init_optimizer,
        num_updates,
        &mut varmap,
        &mut opt,
        &dev,
    )?;
    let first_update = restored.as_ref().map_or(0, |r| r.state.update);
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
        && !RunDir::new(&opts.out).kept(env_steps).exists()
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
            p.env_groups,
            &mut rec,
            &mut next_start,
            &mut rng,
            (imitation > 0.0).then_some(p.teacher),
            &dev,
        )?;
        env_steps += per_update;
        let rollout_seconds = t0.elapsed().as_secs_f64();
        episodes += push_window(&mut recent, &ro.finished);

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
                let (mb, grads) = minibatch_gradients(
                    policy.as_ref(),
                    &ro,
                    &adv,
                    &returns,
                    chunk,
                    p,
                    imitation,
                    k,
                    &vars,
                    &dev,
                )?;
                let norm = nn::grad_norm(&grads, &vars)?;
                // A non-finite loss or gradient skips the step (and names it).
                let values = mb.named_values(norm);
                let values: Vec<(&str, f64)> =
                    values.iter().map(|(n, v)| (n.as_str(), *v)).collect();
                let last_good = || match state::find(&opts.out) {
                    Some(d) => format!("the last good checkpoint is {}", d.display()),
                    None => "no checkpoint had been written yet".to_string(),
                };
                if !guard.check(&format!("update {}", update + 1), &values, last_good)? {
                    continue;
                }
                opt.step_clipped(&grads, norm, p.max_grad_norm)?;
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
        checkpoint: RunDir::new(&opts.out).checkpoint(),
        provenance: Some(match cfg.env {
            super::EnvSection::Nav { .. } => dataset::provenance::Provenance::with_gpu(),
            _ => dataset::provenance::Provenance::here(None),
        }),
    };
    render::atomic::write_json_atomic(&RunDir::new(&opts.out).summary(Stage::Ppo), &summary)?;
    Ok(summary)
}

/// Appends `finished` to the window of recent episodes; returns how many.
fn push_window(recent: &mut VecDeque<EpisodeStats>, finished: &[EpisodeStats]) -> u64 {
    for ep in finished {
        recent.push_back(*ep);
        if recent.len() > WINDOW {
            recent.pop_front();
        }
    }
    finished.len() as u64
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
