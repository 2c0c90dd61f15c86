//! One rollout: T steps of N envs, time-major (row `t·N + e`), with what
//! the update needs to replay it (observations, starts, the initial
//! recurrent state) and to score it (log-probs, values, rewards).

use super::envs::{EnvStep, EpisodeStats, TrainEnvs};
use crate::models::ModelConfig;
use crate::obs::ObsTensors;
use crate::policy::{Policy, RecState};
use anyhow::Result;
use candle_core::{Device, Tensor, D};
use rand::Rng;
use render::tasks::oracle::Teacher;
use std::ops::Range;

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

/// What the policy did for one group of envs at one step.
struct Acted {
    /// The observations it acted on, its input preprocessed.
    obs: ObsTensors,
    actions: Vec<u32>,
    logp: Vec<f32>,
    values: Vec<f32>,
}

/// The policy's part of a step for one group: features, the recurrent
/// step from `state` (reset where `starts`), the sampled actions, which
/// are recorded into `state`.
fn act(
    policy: &dyn Policy,
    mut obs: ObsTensors,
    state: &mut RecState,
    starts: &[f32],
    rng: &mut impl Rng,
    dev: &Device,
) -> Result<Acted> {
    let n = starts.len();
    obs.input = policy.preprocess(&obs.input)?;
    state.mask(&Tensor::from_slice(starts, n, dev)?.affine(-1.0, 1.0)?)?;
    let (out, next) = policy.step(&obs.as_obs(), state)?;
    *state = next.detach();
    let (actions, logp) = sample_actions(&out.logits.detach(), rng)?;
    policy.record_actions(state, &Tensor::from_slice(&actions, n, dev)?)?;
    let values = out.value.detach().to_vec1::<f32>()?;
    Ok(Acted {
        obs,
        actions,
        logp,
        values,
    })
}

/// A group's actions waiting for their env step.
struct Pending {
    group: usize,
    /// The step it acted at.
    t: usize,
    actions: Vec<u32>,
}

/// The envs' part of a step for one group: the expert's labels in the
/// states acted on, the step, and the observations after it.
struct Stepped {
    expert: Option<Vec<u32>>,
    step: EnvStep,
    next: ObsTensors,
}

fn env_step(
    envs: &mut dyn TrainEnvs,
    group: Range<usize>,
    actions: &[u32],
    expert: Option<Teacher>,
    cfg: &ModelConfig,
    dev: &Device,
) -> Result<Stepped> {
    let expert = (expert.map(|t| envs.expert_actions(group.clone(), t))).transpose()?;
    let acts: Vec<usize> = actions.iter().map(|&a| a as usize).collect();
    let step = envs.step(group.clone(), &acts)?;
    let next = envs.observe(group, cfg, dev)?;
    Ok(Stepped { expert, step, next })
}

/// Steps `envs` T times with `policy`. `state` and `next_start` carry over
/// from one rollout to the next. With `expert`, the expert's action in each
/// visited state is recorded too (the policy still chooses what is done).
///
/// With `groups` > 1 the envs are cut into that many contiguous groups,
/// and one group's env step (physics, resets, rendering) runs on a second
/// rayon thread while the policy acts for the next group: the rollout is
/// otherwise one thread's work, since the policy at each step needs the
/// frame the step before rendered. The result depends on `groups` (the
/// policy runs on smaller batches) but not on the thread count; 1 is the
/// ungrouped rollout.
#[allow(clippy::too_many_arguments)] // each is one piece of the loop's state
pub fn collect<R: Rng + Send>(
    policy: &dyn Policy,
    envs: &mut dyn TrainEnvs,
    cfg: &ModelConfig,
    t_len: usize,
    groups: usize,
    state: &mut RecState,
    next_start: &mut [f32],
    rng: &mut R,
    expert: Option<Teacher>,
    dev: &Device,
) -> Result<Rollout> {
    let n = envs.num_envs();
    let k = envs.target_dim();
    let ranges = super::shards::near_equal_ranges(n, groups);
    let g_len = ranges.len();
    let init = state.detach();
    let mut states: Vec<RecState> = if g_len == 1 {
        vec![state.clone()]
    } else {
        (ranges.iter())
            .map(|r| state.narrow(r.start, r.len()))
            .collect::<candle_core::Result<_>>()?
    };
    let mut obs: Vec<Option<ObsTensors>> = (ranges.iter())
        .map(|r| envs.observe(r.clone(), cfg, dev).map(Some))
        .collect::<Result<_>>()?;
    let rows = t_len * n;
    let mut r = Rollout {
        t: t_len,
        n,
        input: Tensor::zeros(1, candle_core::DType::F32, dev)?,
        goal: None,
        drift: None,
        odometry: None,
        actions: vec![0; rows],
        starts: vec![0.0; rows],
        logp: vec![0.0; rows],
        values: vec![0.0; rows],
        rewards: vec![0.0; rows],
        dones: vec![0.0; rows],
        targets: vec![0.0; rows * k],
        target_mask: vec![0.0; rows],
        expert: expert.map(|_| vec![0; rows]),
        init,
        last_values: Vec::new(),
        finished: Vec::new(),
    };
    // The observations acted on, step by step and group by group.
    let mut seen: Vec<ObsTensors> = Vec::with_capacity(t_len * g_len);
    let kernels = crate::nn::ops::kernels();
    let parallel = g_len > 1 && dev.is_cpu() && rayon::current_num_threads() > 1;

    let mut pending: Option<Pending> = None;
    for t in 0..t_len {
        for g in 0..g_len {
            // With one group the policy needs this group's last step first.
            if let Some(p) = pending.take_if(|p| p.group == g) {
                let s = env_step(envs, ranges[g].clone(), &p.actions, expert, cfg, dev)?;
                obs[g] = Some(r.record(next_start, &ranges[g], p.t, s));
            }
            let o = obs[g]
                .take()
                .expect("each group is stepped before it acts again");
            let range = ranges[g].clone();
            let starts = next_start[range.clone()].to_vec();
            let state_g = &mut states[g];
            let rng_g = &mut *rng;
            let envs_g = &mut *envs;
            let act_g = || {
                super::shards::in_task(kernels, parallel, || {
                    act(policy, o, state_g, &starts, rng_g, dev)
                })
            };
            let a = match pending.take() {
                // The other group's env step beside the policy's.
                Some(p) => {
                    let (acted, stepped) = rayon::join(act_g, || {
                        super::shards::in_task(kernels, false, || {
                            let group = ranges[p.group].clone();
                            env_step(envs_g, group, &p.actions, expert, cfg, dev)
                        })
                    });
                    obs[p.group] = Some(r.record(next_start, &ranges[p.group], p.t, stepped?));
                    acted?
                }
                None => act_g()?,
            };
            let at = t * n + range.start;
            r.starts[at..at + range.len()].copy_from_slice(&starts);
            r.actions[at..at + range.len()].copy_from_slice(&a.actions);
            r.logp[at..at + range.len()].copy_from_slice(&a.logp);
            r.values[at..at + range.len()].copy_from_slice(&a.values);
            seen.push(a.obs);
            pending = Some(Pending {
                group: g,
                t,
                actions: a.actions,
            });
        }
    }
    if let Some(p) = pending.take() {
        let s = env_step(envs, ranges[p.group].clone(), &p.actions, expert, cfg, dev)?;
        obs[p.group] = Some(r.record(next_start, &ranges[p.group], p.t, s));
    }
    // Bootstrap value of the observation the next rollout starts from.
    for ((o, s), range) in obs.into_iter().zip(&states).zip(&ranges) {
        let mut o = o.expect("every group was stepped");
        o.input = policy.preprocess(&o.input)?;
        let mut s = s.clone();
        let keep = Tensor::from_slice(&next_start[range.clone()], range.len(), dev)?;
        s.mask(&keep.affine(-1.0, 1.0)?)?;
        let (out, _) = policy.step(&o.as_obs(), &s)?;
        r.last_values.extend(out.value.detach().to_vec1::<f32>()?);
    }
    *state = if g_len == 1 {
        states.pop().expect("one group")
    } else {
        RecState::cat(&states)?
    };
    let cat = |f: &dyn Fn(&ObsTensors) -> Option<&Tensor>| -> Result<Option<Tensor>> {
        let parts: Vec<&Tensor> = seen.iter().filter_map(f).collect();
        Ok(if parts.is_empty() {
            None
        } else {
            Some(Tensor::cat(&parts, 0)?)
        })
    };
    r.input = cat(&|o| Some(&o.input))?.expect("every step has an input");
    r.goal = cat(&|o| o.goal.as_ref())?;
    r.drift = cat(&|o| o.drift.as_ref())?;
    r.odometry = cat(&|o| o.odometry.as_ref())?;
    Ok(r)
}

impl Rollout {
    /// Writes a group's env step at step `t` into the rows of `group`,
    /// updates its `next_start` and returns the observations after it.
    fn record(
        &mut self,
        next_start: &mut [f32],
        group: &Range<usize>,
        t: usize,
        s: Stepped,
    ) -> ObsTensors {
        let k = self.targets.len() / (self.t * self.n);
        let (at, len) = (t * self.n + group.start, group.len());
        self.rewards[at..at + len].copy_from_slice(&s.step.rewards);
        self.dones[at..at + len].copy_from_slice(&s.step.dones);
        self.targets[at * k..(at + len) * k].copy_from_slice(&s.step.targets);
        self.target_mask[at..at + len].copy_from_slice(&s.step.target_mask);
        if let (Some(e), Some(x)) = (&mut self.expert, &s.expert) {
            e[at..at + len].copy_from_slice(x);
        }
        self.finished.extend(s.step.finished);
        next_start[group.clone()].copy_from_slice(&s.step.dones);
        s.next
    }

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
