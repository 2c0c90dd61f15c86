//! The PPO objective (Schulman et al. 2017) as CleanRL's `ppo.py` writes
//! it: clipped surrogate, clipped value loss, entropy bonus; and one
//! minibatch's whole loss, `L_clip + c_v L_value - c_e H + α L_forward
//! + β L_imitation` (the paper, §4.4 "Training Strategy": L = L_PPO + α L_forward).

use crate::models::heads::forward_loss;
use crate::policy::Sequence;
use candle_core::{Result, Tensor, D};
use candle_nn::ops::log_softmax;

/// The losses of one minibatch (tensors with gradients) and diagnostics.
pub struct PpoLoss {
    pub policy: Tensor,
    pub value: Tensor,
    pub entropy: Tensor,
    /// `mean((r - 1) - log r)`, the low-variance KL estimate.
    pub approx_kl: f32,
    /// Share of samples whose ratio left `[1 - ε, 1 + ε]`.
    pub clip_fraction: f32,
}

/// Inputs over N samples: `logits` `[N, A]`, `values` `[N]` (new, with
/// gradients); `actions` `[N]` u32; `old_logp`, `old_values`, `advantages`,
/// `returns` `[N]` (constants from the rollout).
pub struct PpoBatch<'a> {
    pub logits: &'a Tensor,
    pub values: &'a Tensor,
    pub actions: &'a Tensor,
    pub old_logp: &'a Tensor,
    pub old_values: &'a Tensor,
    pub advantages: &'a Tensor,
    pub returns: &'a Tensor,
}

pub fn ppo_loss(b: &PpoBatch, clip: f32) -> Result<PpoLoss> {
    let logp_all = log_softmax(b.logits, D::Minus1)?;
    let a = b.logits.dim(1)?;
    let onehot = crate::models::impact::one_hot(b.actions, a, logp_all.dtype())?;
    let logp = (&logp_all * &onehot)?.sum(1)?;
    let log_ratio = (&logp - b.old_logp)?;
    let ratio = log_ratio.exp()?;
    let eps = clip as f64;
    // Policy loss: max(-A·r, -A·clip(r, 1 ± ε)).
    let pg1 = (b.advantages.neg()? * &ratio)?;
    let pg2 = (b.advantages.neg()? * ratio.clamp(1.0 - eps, 1.0 + eps)?)?;
    let policy = pg1.maximum(&pg2)?.mean_all()?;
    // Value loss: 0.5 · max((v - R)², (v_old + clip(v - v_old, ±ε) - R)²).
    let v_unclipped = (b.values - b.returns)?.sqr()?;
    let v_clipped =
        ((b.old_values + (b.values - b.old_values)?.clamp(-eps, eps)?)? - b.returns)?.sqr()?;
    let value = (v_unclipped.maximum(&v_clipped)?.mean_all()? * 0.5)?;
    // Entropy of the new policy: -Σ p log p.
    let p = logp_all.exp()?;
    let entropy = (&p * &logp_all)?.sum(1)?.neg()?.mean_all()?;
    // Diagnostics without gradients.
    let lr: Vec<f32> = log_ratio.detach().to_vec1()?;
    let n = lr.len().max(1) as f32;
    let approx_kl = lr.iter().map(|&l| l.exp() - 1.0 - l).sum::<f32>() / n;
    let clip_fraction = lr.iter().filter(|&&l| (l.exp() - 1.0).abs() > clip).count() as f32 / n;
    Ok(PpoLoss {
        policy,
        value,
        entropy,
        approx_kl,
        clip_fraction,
    })
}

/// Advantages scaled to zero mean and unit variance (within the minibatch).
pub fn normalize(adv: &[f32]) -> Vec<f32> {
    let n = adv.len().max(1) as f32;
    let mean = adv.iter().sum::<f32>() / n;
    // PyTorch's `std()` is the unbiased estimate; CleanRL adds 1e-8.
    let var = adv.iter().map(|a| (a - mean).powi(2)).sum::<f32>() / (n - 1.0).max(1.0);
    adv.iter()
        .map(|a| (a - mean) / (var.sqrt() + 1e-8))
        .collect()
}

/// The imitation term: `-mean log π(a*|s)` of the expert's actions
/// `expert` `[N]` u32 under `logits` `[N, A]` (cross-entropy to a one-hot
/// teacher, as kickstarting and AllenAct's imitation loss write it).
pub fn imitation_loss(logits: &Tensor, expert: &Tensor) -> Result<Tensor> {
    let logp_all = log_softmax(logits, D::Minus1)?;
    let onehot = crate::models::impact::one_hot(expert, logits.dim(1)?, logp_all.dtype())?;
    (&logp_all * &onehot)?.sum(1)?.neg()?.mean_all()
}

/// One minibatch's loss: `L_clip + c_v L_value - c_e H + α L_forward
/// + β L_imitation` over the whole sequences of the envs `chunk`.
pub struct MinibatchLoss {
    pub total: Tensor,
    pub ppo: PpoLoss,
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

impl MinibatchLoss {
    /// Each loss by name, then the gradient norm `norm` (what the
    /// non-finite guard checks).
    pub fn named_values(&self, norm: f64) -> Vec<(String, f64)> {
        let mut v: Vec<(String, f64)> = (self.scalars.iter())
            .map(|(n, x)| (format!("{n} loss"), *x as f64))
            .collect();
        v.push(("gradient norm".into(), norm));
        v
    }
}

/// The model's outputs over the whole sequences of the envs `envs`
/// (rows `ro.rows(envs)`, time-major).
pub fn replay(
    policy: &dyn crate::policy::Policy,
    ro: &super::rollout::Rollout,
    envs: &[usize],
    dev: &candle_core::Device,
) -> anyhow::Result<crate::policy::SequenceOutput> {
    let rows = ro.rows(envs);
    let rows_t = Tensor::from_slice(&rows, rows.len(), dev)?;
    let envs_t = Tensor::from_vec(
        envs.iter().map(|&e| e as u32).collect::<Vec<_>>(),
        envs.len(),
        dev,
    )?;
    let obs = ro.obs_rows(&rows_t)?;
    let actions: Vec<u32> = rows.iter().map(|&r| ro.actions[r as usize]).collect();
    let actions_t = Tensor::from_vec(actions, (ro.t, envs.len()), dev)?;
    let starts: Vec<f32> = rows.iter().map(|&r| ro.starts[r as usize]).collect();
    let starts_t = Tensor::from_vec(starts, (ro.t, envs.len()), dev)?;
    let seq = Sequence {
        obs: obs.as_obs(),
        actions: &actions_t,
        starts: &starts_t,
        t: ro.t,
        b: envs.len(),
    };
    Ok(policy.evaluate_sequence(&seq, &ro.init_for(&envs_t)?)?)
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
    dev: &candle_core::Device,
) -> anyhow::Result<MinibatchLoss> {
    let out = replay(policy, ro, chunk, dev)?;
    let rows = ro.rows(chunk);
    loss_of_outputs(policy, ro, &out, &rows, adv, returns, p, imitation, k, dev)
}

/// One minibatch's loss and gradients with its envs `chunk` split into
/// `p.shards` shards (`shards::backward`): each shard's forward and backward
/// on its own rayon task, the loss once over all of them.
#[allow(clippy::too_many_arguments)] // the update's inputs, each used once
pub fn minibatch_gradients(
    policy: &dyn crate::policy::Policy,
    ro: &super::rollout::Rollout,
    adv: &[f32],
    returns: &[f32],
    chunk: &[usize],
    p: &super::PpoConfig,
    imitation: f32,
    k: usize,
    vars: &[candle_core::Var],
    dev: &candle_core::Device,
) -> anyhow::Result<(MinibatchLoss, candle_core::backprop::GradStore)> {
    if p.shards <= 1 {
        let mb = minibatch_loss(policy, ro, adv, returns, chunk, p, imitation, k, dev)?;
        let grads = mb.total.backward()?;
        return Ok((mb, grads));
    }
    let shards = super::shards::split(chunk, p.shards, ro.t, ro.n);
    let rows = super::shards::rows(&shards);
    super::shards::backward(
        &shards,
        vars,
        |s| replay(policy, ro, &s.envs, dev),
        |out| {
            let mb = loss_of_outputs(policy, ro, out, &rows, adv, returns, p, imitation, k, dev)?;
            Ok((mb.total.clone(), mb))
        },
    )
}

/// The loss of `out`, the model's outputs at the rollout's `rows` (in that
/// order), against the rollout's actions, advantages and targets there.
#[allow(clippy::too_many_arguments)] // the update's inputs, each used once
fn loss_of_outputs(
    policy: &dyn crate::policy::Policy,
    ro: &super::rollout::Rollout,
    out: &crate::policy::SequenceOutput,
    rows: &[u32],
    adv: &[f32],
    returns: &[f32],
    p: &super::PpoConfig,
    imitation: f32,
    k: usize,
    dev: &candle_core::Device,
) -> anyhow::Result<MinibatchLoss> {
    let pick = |v: &[f32]| rows.iter().map(|&r| v[r as usize]).collect::<Vec<f32>>();
    let m = rows.len();
    let flat_actions = Tensor::from_vec(pick_u32(&ro.actions, rows), m, dev)?;
    let mb_adv = if p.normalize_advantages {
        normalize(&pick(adv))
    } else {
        pick(adv)
    };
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
            anyhow::bail!("imitation is on but the rollout recorded no expert actions");
        };
        let expert = Tensor::from_vec(pick_u32(expert, rows), m, dev)?;
        let i = imitation_loss(&out.logits, &expert)?;
        total = (total + (&i * imitation as f64)?)?;
        imit = Some(i);
    }
    // A model-specific term; a model that does not train on PPO (RMA's
    // second stage) optimises it alone.
    let extra = out.extra_loss.clone();
    match (&extra, policy.trains_rl()) {
        (Some(e), true) => total = (total + e)?,
        (Some(e), false) => total = e.clone(),
        (None, false) => anyhow::bail!("the model trains no RL loss and gives no loss of its own"),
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

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;

    fn t(v: &[f32]) -> Tensor {
        Tensor::from_slice(v, v.len(), &Device::Cpu).unwrap()
    }

    #[test]
    fn clipped_loss_equals_hand_computed_values() {
        // Two samples, two actions. New logits [0, ln 3] → p = (1/4, 3/4);
        // logits [0, 0] → p = (1/2, 1/2).
        let logits =
            Tensor::from_slice(&[0.0f32, 3f32.ln(), 0.0, 0.0], (2, 2), &Device::Cpu).unwrap();
        let actions = Tensor::from_slice(&[1u32, 0], 2, &Device::Cpu).unwrap();
        // Old probabilities of the taken actions: 1/2 and 1/2.
        // Ratios: (3/4)/(1/2) = 1.5 and (1/2)/(1/2) = 1.
        let old_logp = t(&[0.5f32.ln(), 0.5f32.ln()]);
        let adv = t(&[2.0, -1.0]);
        let values = t(&[1.0, 0.0]);
        let old_values = t(&[0.5, 0.0]);
        let returns = t(&[2.0, 1.0]);
        let l = ppo_loss(
            &PpoBatch {
                logits: &logits,
                values: &values,
                actions: &actions,
                old_logp: &old_logp,
                old_values: &old_values,
                advantages: &adv,
                returns: &returns,
            },
            0.2,
        )
        .unwrap();
        // Sample 0: max(-2·1.5, -2·1.2) = -2.4; sample 1: max(1, 1) = 1 → mean -0.7.
        let pl = l.policy.to_scalar::<f32>().unwrap();
        assert!((pl + 0.7).abs() < 1e-5, "policy {pl}");
        // Value: sample 0 unclipped (1-2)² = 1, clipped (0.5+0.2-2)² = 1.69 → 1.69;
        // sample 1: (0-1)² both → 1. 0.5 · mean(1.69, 1) = 0.6725.
        let vl = l.value.to_scalar::<f32>().unwrap();
        assert!((vl - 0.6725).abs() < 1e-5, "value {vl}");
        // Entropy: H(1/4, 3/4) and ln 2.
        let h0 = -(0.25f32 * 0.25f32.ln() + 0.75 * 0.75f32.ln());
        let el = l.entropy.to_scalar::<f32>().unwrap();
        assert!((el - (h0 + 2f32.ln()) / 2.0).abs() < 1e-5, "entropy {el}");
        // KL estimate: ((1.5 - 1) - ln 1.5 + 0) / 2; one of two ratios clipped.
        assert!((l.approx_kl - (0.5 - 1.5f32.ln()) / 2.0).abs() < 1e-5);
        assert_eq!(l.clip_fraction, 0.5);
    }

    #[test]
    fn normalised_advantages_have_zero_mean_unit_std() {
        let a = normalize(&[1.0, 2.0, 3.0, 6.0]);
        let m: f32 = a.iter().sum::<f32>() / 4.0;
        let v: f32 = a.iter().map(|x| (x - m).powi(2)).sum::<f32>() / 3.0;
        assert!(m.abs() < 1e-6 && (v - 1.0).abs() < 1e-5);
    }

    #[test]
    fn imitation_is_the_experts_mean_negative_log_probability() {
        let dev = Device::Cpu;
        // Row 0: p = (1/4, 3/4), expert 0; row 1: p = (1/2, 1/2), expert 1.
        let logits = Tensor::new(&[[0.0f32, 3f32.ln()], [0.0, 0.0]], &dev).unwrap();
        let expert = Tensor::new(&[0u32, 1], &dev).unwrap();
        let got = imitation_loss(&logits, &expert)
            .unwrap()
            .to_scalar::<f32>()
            .unwrap();
        let want = -(0.25f32.ln() + 0.5f32.ln()) / 2.0;
        assert!((got - want).abs() < 1e-6, "{got} vs {want}");
        // Its gradient pushes the expert's logit up: p - onehot.
        let v = candle_core::Var::from_tensor(&logits).unwrap();
        let g = imitation_loss(v.as_tensor(), &expert)
            .unwrap()
            .backward()
            .unwrap();
        let g = g.get(v.as_tensor()).unwrap().to_vec2::<f32>().unwrap();
        let want = [[(0.25 - 1.0) / 2.0, 0.75 / 2.0], [0.25, (0.5 - 1.0) / 2.0]];
        for (r, w) in g.iter().zip(want) {
            for (a, b) in r.iter().zip(w) {
                assert!((a - b).abs() < 1e-6, "{g:?}");
            }
        }
    }
}
