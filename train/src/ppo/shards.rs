//! Data-parallel backward of one minibatch. Its envs are split into shards;
//! each shard's sequences are replayed (`Policy::evaluate_sequence`) and
//! differentiated on its own rayon task, so two cores each run a whole
//! forward and backward instead of meeting at a barrier after every op.
//!
//! The loss is still computed once, over every shard's outputs: they are
//! detached into leaves, the loss is differentiated down to them, and each
//! shard then back-propagates its slice of that gradient with
//! `Σ out_s ⊙ ∂L/∂out_s` (whose gradient below `out_s` is the chain rule's).
//! So advantage normalisation, the forward loss's mask and every mean see
//! the whole minibatch, and the gradient is the unsharded one up to the
//! order of float sums. The shard count is a setting, not the thread count,
//! and the shards' gradients are summed in shard order: the result does not
//! depend on how many threads run them.

use crate::policy::SequenceOutput;
use anyhow::Result;
use candle_core::backprop::GradStore;
use candle_core::{Tensor, Var};
use rayon::prelude::*;

/// Envs of one shard and their rows in the rollout (`t·n + e`, time-major).
#[derive(Clone, Debug, PartialEq)]
pub struct Shard {
    pub envs: Vec<usize>,
    pub rows: Vec<u32>,
}

/// `envs` cut into `shards` contiguous parts of near-equal size (fewer when
/// there are fewer envs), over a rollout of `t` steps of `n` envs.
pub fn split(envs: &[usize], shards: usize, t: usize, n: usize) -> Vec<Shard> {
    (near_equal_ranges(envs.len(), shards).into_iter())
        .map(|r| {
            let part = envs[r].to_vec();
            let rows = rows_of(&part, t, n);
            Shard { envs: part, rows }
        })
        .collect()
}

/// `0..len` cut into `parts` contiguous ranges whose lengths differ by at
/// most one, the longer first (fewer, never empty, when `len < parts`;
/// one empty range when `len` is 0).
pub fn near_equal_ranges(len: usize, parts: usize) -> Vec<std::ops::Range<usize>> {
    let k = parts.clamp(1, len.max(1));
    let (base, extra) = (len / k, len % k);
    let mut at = 0;
    (0..k)
        .map(|i| {
            let l = base + usize::from(i < extra);
            at += l;
            at - l..at
        })
        .collect()
}

/// Rows `s·n + e` of the envs `envs` over `t` steps of `n` envs, time-major.
pub fn rows_of(envs: &[usize], t: usize, n: usize) -> Vec<u32> {
    (0..t)
        .flat_map(|s| envs.iter().map(move |&e| (s * n + e) as u32))
        .collect()
}

/// The rows of `shards` in the order their outputs are concatenated.
pub fn rows(shards: &[Shard]) -> Vec<u32> {
    shards.iter().flat_map(|s| s.rows.iter().copied()).collect()
}

/// Runs a shard's work on a rayon thread with the caller's `kernels` and,
/// when the shards run in `parallel`, candle's element-wise ops inline: the
/// shards are then the parallelism (measured: two shards sharing candle's
/// barrier pool queued on its lock while its worker spun on a core they
/// needed, and two threads trained a small model slower than one).
pub(super) fn in_task<R>(
    kernels: crate::nn::ops::Kernels,
    parallel: bool,
    f: impl FnOnce() -> R,
) -> R {
    crate::nn::ops::with_kernels(kernels, || {
        if parallel {
            candle_core::utils::without_barrier_pool(f)
        } else {
            f()
        }
    })
}

/// Runs `forward` on every shard (in parallel on a CPU), computes `loss` on
/// their concatenated outputs (shard by shard, in `rows(shards)` order) and
/// returns its result with the summed gradients of `vars`.
///
/// `loss` returns the total to differentiate and whatever else the caller
/// wants from it. A model's `extra_loss` must be a mean over its rows: the
/// whole minibatch's is the shards' weighted by their row counts.
pub fn backward<L>(
    shards: &[Shard],
    vars: &[Var],
    forward: impl Fn(&Shard) -> Result<SequenceOutput> + Sync,
    loss: impl FnOnce(&SequenceOutput) -> Result<(Tensor, L)>,
) -> Result<(L, GradStore)> {
    if shards.is_empty() {
        anyhow::bail!("a minibatch needs at least one shard");
    }
    // On one thread the tasks would only move the work off the caller's
    // thread (and its allocator heap): run them in place, to the same bits.
    let parallel =
        shards.len() > 1 && crate::device::current().is_cpu() && rayon::current_num_threads() > 1;
    let kernels = crate::nn::ops::kernels();
    let run = |s: &Shard| in_task(kernels, parallel, || forward(s));
    let outs: Vec<SequenceOutput> = if parallel {
        shards.par_iter().map(run).collect::<Result<_>>()?
    } else {
        shards.iter().map(run).collect::<Result<_>>()?
    };

    // The loss on leaves holding the outputs' values.
    let total_rows: usize = shards.iter().map(|s| s.rows.len()).sum();
    let weights: Vec<f64> = (shards.iter())
        .map(|s| s.rows.len() as f64 / total_rows as f64)
        .collect();
    // One model gives every shard the same kinds of output.
    if outs.iter().any(|o| {
        (o.forward.is_some(), o.extra_loss.is_some())
            != (outs[0].forward.is_some(), outs[0].extra_loss.is_some())
    }) {
        anyhow::bail!("the shards of one minibatch gave different kinds of output");
    }
    // A leaf of every shard's output, when the model gives one.
    let leaf = |f: &dyn Fn(&SequenceOutput) -> Option<&Tensor>| -> Result<Option<Var>> {
        let Some(parts) = outs
            .iter()
            .map(|o| f(o).map(Tensor::detach))
            .collect::<Option<Vec<_>>>()
        else {
            return Ok(None);
        };
        Ok(Some(Var::from_tensor(&Tensor::cat(&parts, 0)?)?))
    };
    let logits = leaf(&|o| Some(&o.logits))?.expect("every model gives logits");
    let value = leaf(&|o| Some(&o.value))?.expect("every model gives values");
    let fwd = leaf(&|o| o.forward.as_ref())?;
    // The whole minibatch's extra loss: the shards' means weighted by rows.
    let mut extra_sum = None::<Tensor>;
    for (o, w) in outs.iter().zip(&weights) {
        let Some(e) = &o.extra_loss else { continue };
        let e = (e.detach() * *w)?;
        extra_sum = Some(match extra_sum {
            Some(s) => (s + e)?,
            None => e,
        });
    }
    let extra = extra_sum.map(|s| Var::from_tensor(&s)).transpose()?;
    let joined = SequenceOutput {
        logits: logits.as_tensor().clone(),
        value: value.as_tensor().clone(),
        forward: fwd.as_ref().map(|v| v.as_tensor().clone()),
        extra_loss: extra.as_ref().map(|v| v.as_tensor().clone()),
    };
    let (total, result) = loss(&joined)?;
    let g = total.backward()?;
    // A leaf the loss does not reach (RMA's second stage trains on its own
    // loss only) has no gradient and is left out of the shards' backward.
    let grad_of = |v: &Var| g.get(v.as_tensor()).cloned();
    let (g_logits, g_value) = (grad_of(&logits), grad_of(&value));
    let g_fwd = fwd.as_ref().and_then(grad_of);
    let g_extra = extra.as_ref().and_then(grad_of);

    // Each shard back-propagates its slice of those gradients.
    let mut offsets = Vec::with_capacity(shards.len());
    let mut at = 0;
    for s in shards {
        offsets.push(at);
        at += s.rows.len();
    }
    // Each task owns its shard's graph and keeps only the parameters'
    // gradients, so the graph is freed on the thread that walked it.
    let back = |(i, o): (usize, SequenceOutput)| -> Result<Vec<Option<Tensor>>> {
        in_task(kernels, parallel, || {
            let (at, len) = (offsets[i], shards[i].rows.len());
            let mut terms = Vec::new();
            for (out, g) in [
                (Some(&o.logits), &g_logits),
                (Some(&o.value), &g_value),
                (o.forward.as_ref(), &g_fwd),
            ] {
                if let (Some(out), Some(g)) = (out, g) {
                    terms.push((out * g.narrow(0, at, len)?)?.sum_all()?);
                }
            }
            if let (Some(out), Some(g)) = (&o.extra_loss, &g_extra) {
                terms.push((out * (g * weights[i])?)?);
            }
            let Some(mut target) = terms.pop() else {
                return Ok(vec![None; vars.len()]);
            };
            for t in terms {
                target = (target + t)?;
            }
            let store = target.backward()?;
            Ok(vars
                .iter()
                .map(|v| store.get(v.as_tensor()).cloned())
                .collect())
        })
    };
    let per_shard: Vec<Vec<Option<Tensor>>> = if parallel {
        outs.into_par_iter()
            .enumerate()
            .map(back)
            .collect::<Result<_>>()?
    } else {
        outs.into_iter()
            .enumerate()
            .map(back)
            .collect::<Result<_>>()?
    };
    // Summed in shard order, whichever thread made each.
    let mut grads = GradStore::default();
    for (j, v) in vars.iter().enumerate() {
        let mut sum = None::<Tensor>;
        for g in per_shard.iter().filter_map(|s| s[j].as_ref()) {
            sum = Some(match sum {
                Some(acc) => (acc + g)?,
                None => g.clone(),
            });
        }
        if let Some(g) = sum {
            grads.insert(v.as_tensor(), g);
        }
    }
    Ok((result, grads))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn split_covers_every_env_once_in_near_equal_parts() {
        let envs = [3, 0, 2, 1, 4];
        let s = split(&envs, 2, 2, 5);
        assert_eq!(s.len(), 2);
        assert_eq!(s[0].envs, vec![3, 0, 2]);
        assert_eq!(s[1].envs, vec![1, 4]);
        // Rows are time-major within a shard: t·n + e.
        assert_eq!(s[1].rows, vec![1, 4, 6, 9]);
        assert_eq!(rows(&s).len(), 10);
        // More shards than envs: one env each.
        assert_eq!(split(&envs[..2], 4, 1, 5).len(), 2);
        assert_eq!(split(&envs, 1, 1, 5)[0].envs, envs.to_vec());
    }
}
