//! One rollout: T steps of N envs, time-major (row `t·N + e`), with what
//! the update needs to replay it (observations, starts, the initial
//! recurrent state) and to score it (log-probs, values, rewards).

use super::envs::{EpisodeStats, TrainEnvs};
use crate::models::ModelConfig;
use crate::obs::ObsTensors;
use crate::policy::{Policy, RecState};
use anyhow::Result;
use candle_core::{Device, Tensor, D};
use rand::Rng;
use render::tasks::oracle::Teacher;

pub struct Rollout {
    pub t: usize,
    pub n: usize,
    /// Observations `[T·N, ...]` as `Policy::preprocess` gives them (a
    /// frozen CNN's features, not frames, where the model has one), and goals.
    pub input: Tensor,
    pub goal: Option<Tensor>,
    /// The true drift per row (privileged; see `Obs::drift`).
    pub drift: Option<Tensor>,
    /// Odometry per row (see `Obs::odometry`).
    pub odometry: Option<Tensor>,
    pub actions: Vec<u32>,
    /// 1 where an episode starts at step t.
    pub starts: Vec<f32>,
    pub logp: Vec<f32>,
    pub values: Vec<f32>,
    pub rewards: Vec<f32>,
    /// 1 where the episode ended at step t.
    pub dones: Vec<f32>,
    /// Forward-loss targets `[T·N·k]` and mask `[T·N]`.
    pub targets: Vec<f32>,
    pub target_mask: Vec<f32>,
    /// The expert's action per row, where the update imitates it.
    pub expert: Option<Vec<u32>>,
    /// The recurrent state before step 0.
    pub init: RecState,
    /// V of the observation after the last step (0 where that starts an episode).
    pub last_values: Vec<f32>,
    pub finished: Vec<EpisodeStats>,
}

/// Draws from softmax(`logits`) (one row per env) with `rng`; returns the
/// actions and their log-probabilities.
pub fn sample_actions(logits: &Tensor, rng: &mut impl Rng) -> Result<(Vec<u32>, Vec<f32>)> {
    let logp = candle_nn::ops::log_softmax(logits, D::Minus1)?.to_vec2::<f32>()?;
    let mut actions = Vec::with_capacity(logp.len());
    let mut chosen = Vec::with_capacity(logp.len());
    for row in &logp {
        let u: f32 = rng.random();
        let mut acc = 0.0;
        let mut a = row.len() - 1;
        for (i, lp) in row.iter().enumerate() {
            acc += lp.exp();
            if u < acc {
                a = i;
                break;
            }
        }
        actions.push(a as u32);
        chosen.push(row[a]);
    }
    Ok((actions, chosen))
}

/// Steps `envs` T times with `policy`. `state` and `next_start` carry over
/// from one rollout to the next. With `expert`, the expert's action in each
/// visited state is recorded too (the policy still chooses what is done).
#[allow(clippy::too_many_arguments)] // each is one piece of the loop's state
pub fn collect(
    policy: &dyn Policy,
    envs: &mut dyn TrainEnvs,
    cfg: &ModelConfig,
    t_len: usize,
    state: &mut RecState,
    next_start: &mut Vec<f32>,
    rng: &mut impl Rng,
    expert: Option<Teacher>,
    dev: &Device,
) -> Result<Rollout> {
    let n = envs.num_envs();
    let init = state.detach();
    let (mut inputs, mut goals) = (Vec::with_capacity(t_len), Vec::with_capacity(t_len));
    let mut drifts = Vec::with_capacity(t_len);
    let mut odometry = Vec::with_capacity(t_len);
    let mut r = Rollout {
        t: t_len,
        n,
        input: Tensor::zeros(1, candle_core::DType::F32, dev)?,
        goal: None,
        drift: None,
        odometry: None,
        actions: Vec::with_capacity(t_len * n),
        starts: Vec::with_capacity(t_len * n),
        logp: Vec::with_capacity(t_len * n),
        values: Vec::with_capacity(t_len * n),
        rewards: Vec::with_capacity(t_len * n),
        dones: Vec::with_capacity(t_len * n),
        targets: Vec::with_capacity(t_len * n * envs.target_dim()),
        target_mask: Vec::with_capacity(t_len * n),
        expert: expert.map(|_| Vec::with_capacity(t_len * n)),
        init,
        last_values: Vec::new(),
        finished: Vec::new(),
    };
    for _ in 0..t_len {
        let mut obs = envs.observe(cfg, dev)?;
        obs.input = policy.preprocess(&obs.input)?;
        r.starts.extend_from_slice(next_start);
        state.mask(&Tensor::from_slice(next_start, n, dev)?.affine(-1.0, 1.0)?)?;
        let (out, next) = policy.step(&obs.as_obs(), state)?;
        *state = next.detach();
        let (actions, logp) = sample_actions(&out.logits.detach(), rng)?;
        policy.record_actions(state, &Tensor::from_slice(&actions, n, dev)?)?;
        let acts: Vec<usize> = actions.iter().map(|&a| a as usize).collect();
        if let (Some(e), Some(teacher)) = (&mut r.expert, expert) {
            e.extend(envs.expert_actions(teacher)?);
        }
        let step = envs.step(&acts)?;
        r.values.extend(out.value.detach().to_vec1::<f32>()?);
        r.actions.extend(actions);
        r.logp.extend(logp);
        r.rewards.extend(&step.rewards);
        r.dones.extend(&step.dones);
        r.targets.extend(&step.targets);
        r.target_mask.extend(&step.target_mask);
        r.finished.extend(step.finished);
        next_start.clone_from(&step.dones);
        inputs.push(obs.input);
        goals.extend(obs.goal);
        drifts.extend(obs.drift);
        odometry.extend(obs.odometry);
    }
    // Bootstrap value of the observation the next rollout starts from.
    let mut obs = envs.observe(cfg, dev)?;
    obs.input = policy.preprocess(&obs.input)?;
    let mut s = state.clone();
    s.mask(&Tensor::from_slice(next_start, n, dev)?.affine(-1.0, 1.0)?)?;
    let (out, _) = policy.step(&obs.as_obs(), &s)?;
    r.last_values = out.value.detach().to_vec1()?;
    r.input = Tensor::cat(&inputs, 0)?;
    if !goals.is_empty() {
        r.goal = Some(Tensor::cat(&goals, 0)?);
    }
    if !drifts.is_empty() {
        r.drift = Some(Tensor::cat(&drifts, 0)?);
    }
    if !odometry.is_empty() {
        r.odometry = Some(Tensor::cat(&odometry, 0)?);
    }
    Ok(r)
}

impl Rollout {
    /// Rows `t·N + e` for the envs `envs`, time-major over the subset.
    pub fn rows(&self, envs: &[usize]) -> Vec<u32> {
        super::shards::rows_of(envs, self.t, self.n)
    }

    /// Input, goal, drift and odometry of `rows`.
    pub fn obs_rows(&self, rows: &Tensor) -> Result<ObsTensors> {
        let pick = |t: &Option<Tensor>| t.as_ref().map(|g| g.index_select(rows, 0)).transpose();
        Ok(ObsTensors {
            input: self.input.index_select(rows, 0)?,
            goal: pick(&self.goal)?,
            drift: pick(&self.drift)?,
            odometry: pick(&self.odometry)?,
        })
    }

    /// The initial recurrent state of the envs `envs`.
    pub fn init_for(&self, envs: &Tensor) -> Result<RecState> {
        Ok(self.init.index_select(envs)?)
    }
}
