//! One segment of recorded steps as the policy's tensors, its loss, and
//! the recurrent state it leaves.

use super::stream::Segment;
use super::BcConfig;
use crate::models::heads::forward_loss;
use crate::models::GoalKind;
use crate::obs::scaled_nav_delta;
use crate::policy::{Obs, Policy, RecState, Sequence};
use crate::ppo::loss::imitation_loss;
use anyhow::Result;
use candle_core::{Device, Tensor, D};
use render::sim::END;

/// A segment as a `Sequence`'s tensors, time-major (row `t·B + b`).
pub(super) struct Batch {
    input: Tensor,
    goal: Tensor,
    drift: Tensor,
    odometry: Tensor,
    /// `[L, B]` u32, the actions taken.
    actions: Tensor,
    /// `[L, B]`, 1 where an episode starts.
    starts: Tensor,
    /// `[L·B]` u32, the oracle's actions.
    expert: Tensor,
    expert_ids: Vec<u32>,
    target: Tensor,
    target_mask: Tensor,
    /// `[L·B]` discounted returns.
    returns: Tensor,
    b: usize,
    l: usize,
}

pub(super) fn to_batch(
    policy: &dyn Policy,
    seg: &Segment,
    (w, h): (usize, usize),
    goal_kind: GoalKind,
    dev: &Device,
) -> Result<Batch> {
    let (b, l) = (seg.b, seg.l);
    let mut rgb = Vec::with_capacity(l * b * w * h * 3);
    let (mut gps, mut drift, mut odo) = (vec![], vec![], vec![]);
    let (mut actions, mut expert, mut target, mut mask) = (vec![], vec![], vec![], vec![]);
    let mut returns = Vec::with_capacity(l * b);
    for (step, prev) in seg.steps.iter().zip(&seg.odometry) {
        returns.push(step.ret);
        rgb.extend_from_slice(&step.rgb);
        gps.extend(step.gps);
        drift.push(step.drift);
        odo.extend(scaled_nav_delta(*prev));
        actions.push(step.action as u32);
        expert.push(step.oracle as u32);
        target.extend(scaled_nav_delta(step.delta));
        mask.push(if step.action as usize == END {
            0f32
        } else {
            1.0
        });
    }
    let frames = crate::obs::frames_to_tensor(&rgb, l * b, h, w, dev)?;
    // behaviour_clone checked that every dataset plays the model's task.
    let goal = match goal_kind {
        GoalKind::PointNav => Tensor::from_vec(gps, (l * b, 2), dev)?,
        GoalKind::ObjectNav { categories } => {
            crate::obs::category_tensor(seg.steps.iter().map(|s| s.target), categories, dev)?
        }
        GoalKind::None => unreachable!("validated: aap bc models take a goal"),
    };
    Ok(Batch {
        input: policy.preprocess(&frames)?,
        goal,
        drift: crate::obs::drift_tensor(&drift, dev)?,
        odometry: Tensor::from_vec(odo, (l * b, 3), dev)?,
        actions: Tensor::from_vec(actions, (l, b), dev)?,
        starts: Tensor::from_slice(&seg.starts, (l, b), dev)?,
        expert: Tensor::from_slice(&expert, l * b, dev)?,
        expert_ids: expert,
        target: Tensor::from_vec(target, (l * b, 3), dev)?,
        target_mask: Tensor::from_vec(mask, l * b, dev)?,
        returns: Tensor::from_vec(returns, l * b, dev)?,
        b,
        l,
    })
}

impl Batch {
    fn obs(&self) -> Obs<'_> {
        Obs {
            input: &self.input,
            goal: Some(&self.goal),
            drift: Some(&self.drift),
            odometry: Some(&self.odometry),
        }
    }
}

/// The recurrent state after the segment (no gradient): what the next
/// segment starts from, as `step` carries it in a rollout.
pub(super) fn advance(policy: &dyn Policy, batch: &Batch, init: &RecState) -> Result<RecState> {
    let b = batch.b;
    let mut state = init.clone();
    for t in 0..batch.l {
        state.mask(&batch.starts.get(t)?.affine(-1.0, 1.0)?)?;
        let rows = |x: &Tensor| x.narrow(0, t * b, b);
        let (input, goal, drift, odo) = (
            rows(&batch.input)?,
            rows(&batch.goal)?,
            rows(&batch.drift)?,
            rows(&batch.odometry)?,
        );
        let obs = Obs {
            input: &input,
            goal: Some(&goal),
            drift: Some(&drift),
            odometry: Some(&odo),
        };
        let (_, next) = policy.step(&obs, &state)?;
        state = next.detach();
        policy.record_actions(&mut state, &batch.actions.get(t)?)?;
    }
    Ok(state.detach())
}

/// One segment's losses: the total (with gradients), the cross-entropy,
/// the value MSE and the number of steps where the policy's argmax is the
/// oracle's action.
pub(super) fn loss(
    policy: &dyn Policy,
    batch: &Batch,
    init: &RecState,
    cfg: &BcConfig,
) -> Result<(Tensor, f32, f32, usize)> {
    let seq = Sequence {
        obs: batch.obs(),
        actions: &batch.actions,
        starts: &batch.starts,
        t: batch.l,
        b: batch.b,
    };
    let out = policy.evaluate_sequence(&seq, init)?;
    let ce = imitation_loss(&out.logits, &batch.expert)?;
    let value = (&out.value - &batch.returns)?.sqr()?.mean_all()?;
    let mut total = (&ce + (&value * (0.5 * cfg.value_coef))?)?;
    if let (Some(pred), true) = (&out.forward, cfg.forward_coef > 0.0) {
        let flat = batch.actions.flatten_all()?;
        let f = forward_loss(pred, &flat, &batch.target, &batch.target_mask)?;
        total = (total + (f * cfg.forward_coef)?)?;
    }
    // A model-specific term, as in PPO (RMA's second stage trains it alone).
    match (&out.extra_loss, policy.trains_rl()) {
        (Some(e), true) => total = (total + e)?,
        (Some(e), false) => total = e.clone(),
        (None, _) => {}
    }
    let best: Vec<u32> = out.logits.argmax(D::Minus1)?.to_vec1()?;
    let agree = best
        .iter()
        .zip(&batch.expert_ids)
        .filter(|(a, b)| a == b)
        .count();
    Ok((
        total,
        ce.to_scalar::<f32>()?,
        value.to_scalar::<f32>()?,
        agree,
    ))
}
