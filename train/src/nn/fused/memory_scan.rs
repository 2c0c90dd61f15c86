//! The action-impact memory over a whole rollout as one op: per step, the
//! shared GRU updates only the row of the action taken before (Sec. 4.2).
//!
//! Why (measured, docs/BENCHMARKS.md): the step loop was ~20 small graph
//! nodes per step (one-hot read, GRU step, one-hot write), each with
//! candle's zero-then-add gradient bookkeeping: about a fifth of a
//! particle AAP update (LAC, which has the loop but not the transformer
//! head, against EmbCLIP, which has neither). Here the loop runs once
//! forward, keeping what the backward needs, and once backward.
//!
//! Per step t and sample b, with `M` the memory `[B, A, H]` and `h0` the
//! learned start rows (zero for the paper's equal start):
//! `M ← M · keep[t,b]` (an episode starts), and where `valid[t,b]` (a step
//! before exists) row `a = prev_action[t,b]` becomes
//! `GRU(x[t,b], M[a] + h0[a]) − h0[a]`. The output is `M` after every step,
//! `[T·B, A, H]`. The GRU is `nn::GruCell`'s (PyTorch's equations) with the
//! input already projected (`x = W_ih f + b_ih`, `[T·B, 3H]`).

use super::{contiguous, Exp, Stash};
use candle_core::{CpuStorage, CustomOp3, Layout, Result, Shape, Tensor, WithDType};
use num_traits::Float;
use std::sync::Arc;

/// What does not need a gradient: the schedule of the scan.
#[derive(Clone)]
struct Schedule {
    t: usize,
    b: usize,
    a: usize,
    h: usize,
    /// `[T·B]` each.
    prev_action: Arc<Vec<u32>>,
    valid: Arc<Vec<bool>>,
    keep: Arc<Vec<bool>>,
    learned_start: bool,
}

impl Schedule {
    /// Elements of the flat parameters: `W_hh` `[3H, H]`, `b_hh` `[3H]`, then `h0` `[A, H]`.
    fn param_count(&self) -> usize {
        let h = self.h;
        3 * h * h + 3 * h + if self.learned_start { self.a * h } else { 0 }
    }
}

struct Params<'a, T> {
    whh: &'a [T],
    bhh: &'a [T],
    h0: Option<&'a [T]>,
}

impl<'a, T> Params<'a, T> {
    fn new(p: &'a [T], s: &Schedule) -> Self {
        let h = s.h;
        let (whh, rest) = p.split_at(3 * h * h);
        let (bhh, rest) = rest.split_at(3 * h);
        Params {
            whh,
            bhh,
            h0: s.learned_start.then_some(rest),
        }
    }
}

#[inline(always)]
fn sigmoid<T: Exp>(v: T) -> T {
    T::one() / (T::one() + (-v).fast_exp())
}

/// `tanh` through `exp`, as the sigmoids are, without a branch. Why: glibc's
/// `tanhf` goes through `expm1f`, and the two were 11% of a learned-CNN EmbCLIP
/// update, against 1.3% for the sigmoids' `expf` (measured, docs/BENCHMARKS.md).
/// Within 2e-7 of `tanh` in f32 and 1e-15 in f64 (tested; absolute: near 0
/// the form cancels, which the GRU's `n + z (h − n)` does not feel). Clamped
/// at ±20, where `tanh` is ±1 in both. Acting steps the GRU through candle's
/// `tanh` (`nn::ops::gru_cell`); the two paths agree to that bound, and the
/// tests comparing a rollout's steps with its sequence still pass.
#[inline(always)]
fn tanh<T: Exp>(x: T) -> T {
    let lim = T::from(20.0).unwrap();
    // Comparisons rather than max/min, which would turn a NaN into ±20.
    let x = if x > lim {
        lim
    } else if x < -lim {
        -lim
    } else {
        x
    };
    let t = (-(x + x)).fast_exp();
    (T::one() - t) / (T::one() + t)
}

/// The forward's per-step values the backward reads, `[T·B, H]` each.
struct Cache<T> {
    row: Vec<T>,
    r: Vec<T>,
    z: Vec<T>,
    n: Vec<T>,
    ghn: Vec<T>,
}

// The forward compiled for the widest SIMD found at run time (the gates'
// loops vectorise, `exp` included: `Exp::fast_exp`).
widest_simd!(scan_fwd<T: Exp> => scan_fwd_kernel(
    x: &[T], m0: &[T], p: &Params<T>, s: &Schedule
) -> (Vec<T>, Cache<T>));

#[inline(always)]
fn scan_fwd_kernel<T: Exp>(x: &[T], m0: &[T], p: &Params<T>, s: &Schedule) -> (Vec<T>, Cache<T>) {
    let (bsz, a, h) = (s.b, s.a, s.h);
    let mut out = vec![T::zero(); s.t * bsz * a * h];
    let z = || vec![T::zero(); s.t * bsz * h];
    let mut c = Cache {
        row: z(),
        r: z(),
        z: z(),
        n: z(),
        ghn: z(),
    };
    let mut mem = m0.to_vec();
    let mut gh = vec![T::zero(); bsz * 3 * h];
    // W_hhᵀ `[H, 3H]` once, so that each step's product reads it unpacked.
    let whh_t = super::transposed(p.whh, 3 * h, h);
    for t in 0..s.t {
        let base = t * bsz;
        // Reset, then gather each sample's row of its previous action.
        for b in 0..bsz {
            if !s.keep[base + b] {
                mem[b * a * h..(b + 1) * a * h].fill(T::zero());
            }
            let act = s.prev_action[base + b] as usize;
            let row = &mut c.row[(base + b) * h..(base + b + 1) * h];
            row.copy_from_slice(&mem[(b * a + act) * h..(b * a + act + 1) * h]);
            if let Some(h0) = p.h0 {
                for (v, &o) in row.iter_mut().zip(&h0[act * h..(act + 1) * h]) {
                    *v = *v + o;
                }
            }
        }
        let rows = &c.row[base * h..(base + bsz) * h];
        super::encoder_layer::matmul(&mut gh, (bsz, 3 * h, h), rows, false, &whh_t, false, false);
        for b in 0..bsz {
            let i = base + b;
            let (xg, g) = (
                &x[i * 3 * h..(i + 1) * 3 * h],
                &gh[b * 3 * h..(b + 1) * 3 * h],
            );
            let act = s.prev_action[i] as usize;
            // One pass per gate over contiguous rows, so that each loop
            // (its `exp` included) vectorises.
            let j = i * h..(i + 1) * h;
            let (r, z) = (&mut c.r[j.clone()], &mut c.z[j.clone()]);
            let (n, ghn) = (&mut c.n[j.clone()], &mut c.ghn[j.clone()]);
            for k in 0..h {
                ghn[k] = g[2 * h + k] + p.bhh[2 * h + k];
            }
            for k in 0..h {
                r[k] = sigmoid(xg[k] + g[k] + p.bhh[k]);
            }
            for k in 0..h {
                z[k] = sigmoid(xg[h + k] + g[h + k] + p.bhh[h + k]);
            }
            for k in 0..h {
                n[k] = tanh(xg[2 * h + k] + r[k] * ghn[k]);
            }
            if s.valid[i] {
                let row = &c.row[j];
                let slot = &mut mem[(b * a + act) * h..(b * a + act + 1) * h];
                for k in 0..h {
                    slot[k] = n[k] + z[k] * (row[k] - n[k]);
                }
                if let Some(h0) = p.h0 {
                    for (v, &o) in slot.iter_mut().zip(&h0[act * h..(act + 1) * h]) {
                        *v = *v - o;
                    }
                }
            }
        }
        out[base * a * h..(base + bsz) * a * h].copy_from_slice(&mem);
    }
    (out, c)
}

/// `[dx | dm0 | dparams]`, flat, from d out.
fn scan_bwd<T: 'static + Float>(p: &Params<T>, c: &Cache<T>, dout: &[T], s: &Schedule) -> Vec<T> {
    let (bsz, a, h) = (s.b, s.a, s.h);
    let nx = s.t * bsz * 3 * h;
    let nm = bsz * a * h;
    let mut all = vec![T::zero(); nx + nm + s.param_count()];
    let (dx, rest) = all.split_at_mut(nx);
    let (dm, dp) = rest.split_at_mut(nm);
    let (dwhh, rest) = dp.split_at_mut(3 * h * h);
    let (dbhh, dh0) = rest.split_at_mut(3 * h);
    // dm: the gradient of the memory after step t (from the output and later steps).
    let mut dgh = vec![T::zero(); bsz * 3 * h];
    let mut drow = vec![T::zero(); bsz * h];
    for t in (0..s.t).rev() {
        let base = t * bsz;
        for (g, &o) in dm.iter_mut().zip(&dout[base * a * h..(base + bsz) * a * h]) {
            *g = *g + o;
        }
        // Through the written row's GRU; the row's slot itself gets its
        // gradient only through the GRU (it was overwritten).
        dgh.fill(T::zero());
        for b in 0..bsz {
            let i = base + b;
            if !s.valid[i] {
                continue;
            }
            let act = s.prev_action[i] as usize;
            let slot = &mut dm[(b * a + act) * h..(b * a + act + 1) * h];
            let dxi = &mut dx[i * 3 * h..(i + 1) * 3 * h];
            let g = &mut dgh[b * 3 * h..(b + 1) * 3 * h];
            for k in 0..h {
                let j = i * h + k;
                let (r, zz, n, ghn, row) = (c.r[j], c.z[j], c.n[j], c.ghn[j], c.row[j]);
                let dnew = slot[k];
                if p.h0.is_some() {
                    dh0[act * h + k] = dh0[act * h + k] - dnew;
                }
                let dn = dnew * (T::one() - zz);
                let dz = dnew * (row - n);
                let dan = dn * (T::one() - n * n);
                let dar = dan * ghn * r * (T::one() - r);
                let daz = dz * zz * (T::one() - zz);
                (dxi[k], dxi[h + k], dxi[2 * h + k]) = (dar, daz, dan);
                (g[k], g[h + k], g[2 * h + k]) = (dar, daz, dan * r);
                // The direct path h' = … + z · row; the GRU's own path is added below.
                slot[k] = dnew * zz;
            }
        }
        let rows = &c.row[base * h..(base + bsz) * h];
        super::encoder_layer::matmul(dwhh, (3 * h, h, bsz), &dgh, true, rows, false, true);
        super::bias::column_sums(&dgh, dbhh);
        super::encoder_layer::matmul(&mut drow, (bsz, h, 3 * h), &dgh, false, p.whh, false, false);
        for b in 0..bsz {
            let i = base + b;
            if s.valid[i] {
                let act = s.prev_action[i] as usize;
                for k in 0..h {
                    let v = drow[b * h + k];
                    dm[(b * a + act) * h + k] = dm[(b * a + act) * h + k] + v;
                    if p.h0.is_some() {
                        // row = M[a] + h0[a]: h0 gets the row's whole gradient.
                        dh0[act * h + k] = dh0[act * h + k] + dm[(b * a + act) * h + k];
                    }
                }
            }
            if !s.keep[i] {
                dm[b * a * h..(b + 1) * a * h].fill(T::zero());
            }
        }
    }
    all
}

// ---- the candle op ---------------------------------------------------------------

struct MemoryScanOp {
    s: Schedule,
    /// Filled by the forward only when a backward can follow.
    cache: Stash,
    keep: bool,
}

fn fwd<T: WithDType + Exp>(
    op: &MemoryScanOp,
    x: &CpuStorage,
    lx: &Layout,
    m0: &CpuStorage,
    lm: &Layout,
    p: &CpuStorage,
    lp: &Layout,
) -> Result<(CpuStorage, Shape)> {
    let s = &op.s;
    let (xs, ms, ps) = (
        contiguous::<T>(x, lx)?,
        contiguous::<T>(m0, lm)?,
        contiguous::<T>(p, lp)?,
    );
    if xs.len() != s.t * s.b * 3 * s.h || ms.len() != s.b * s.a * s.h || ps.len() != s.param_count()
    {
        candle_core::bail!("memory scan: input sizes do not match the schedule");
    }
    let (out, cache) = scan_fwd(xs, ms, &Params::new(ps, s), s);
    if op.keep {
        op.cache.put(cache);
    }
    Ok((
        T::to_cpu_storage_owned(out),
        Shape::from((s.t * s.b, s.a, s.h)),
    ))
}

fn bwd<T: WithDType + Exp>(
    op: &MemoryScanOp,
    x: &Tensor,
    m0: &Tensor,
    p: &Tensor,
    grad: &Tensor,
) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
    let s = &op.s;
    let flat = |t: &Tensor| t.flatten_all()?.to_vec1::<T>();
    let (ps, gs) = (flat(p)?, flat(grad)?);
    let params = Params::new(&ps, s);
    let cache = match op.cache.take::<Cache<T>>() {
        Some(c) => c,
        None => scan_fwd(&flat(x)?, &flat(m0)?, &params, s).1,
    };
    let mut all = scan_bwd(&params, &cache, &gs, s);
    let dp = all.split_off(x.elem_count() + m0.elem_count());
    let dm = all.split_off(x.elem_count());
    let dev = x.device();
    Ok((
        Some(Tensor::from_vec(all, x.shape(), dev)?),
        Some(Tensor::from_vec(dm, m0.shape(), dev)?),
        Some(Tensor::from_vec(dp, p.shape(), dev)?),
    ))
}

impl CustomOp3 for MemoryScanOp {
    fn name(&self) -> &'static str {
        "fused-memory-scan"
    }

    fn cpu_fwd(
        &self,
        x: &CpuStorage,
        lx: &Layout,
        m0: &CpuStorage,
        lm: &Layout,
        p: &CpuStorage,
        lp: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        by_dtype!(x, fwd(self, x, lx, m0, lm, p, lp))
    }

    fn bwd(
        &self,
        x: &Tensor,
        m0: &Tensor,
        p: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        match x.dtype() {
            candle_core::DType::F32 => bwd::<f32>(self, x, m0, p, grad),
            candle_core::DType::F64 => bwd::<f64>(self, x, m0, p, grad),
            d => candle_core::bail!("memory scan: {d:?} is not supported"),
        }
    }
}

/// The memory after every step, `[T·B, A, H]`, from the projected GRU input
/// `x` `[T·B, 3H]`, the start memory `m0` `[B, A, H]`, the GRU's hidden
/// weights `w_hh` `[3H, H]` and `b_hh` `[3H]`, the learned start rows `h0`
/// `[A, H]` (`None`: the paper's equal start) and, per step (`[T, B]`,
/// u32 and f32 0/1): the previous action, whether it exists (`valid`) and
/// whether the state carries over (`keep`). Differentiable in every tensor
/// but the schedule.
#[allow(clippy::too_many_arguments)]
pub fn memory_scan(
    x: &Tensor,
    m0: &Tensor,
    w_hh: &Tensor,
    b_hh: &Tensor,
    h0: Option<&Tensor>,
    prev_action: &Tensor,
    valid: &Tensor,
    keep: &Tensor,
) -> Result<Tensor> {
    let (t, b) = prev_action.dims2()?;
    let (_, a, h) = m0.dims3()?;
    let flag = |m: &Tensor| -> Result<Arc<Vec<bool>>> {
        Ok(Arc::new(
            m.flatten_all()?
                .to_dtype(candle_core::DType::F32)?
                .to_vec1::<f32>()?
                .into_iter()
                .map(|v| v != 0.0)
                .collect(),
        ))
    };
    let prev: Vec<u32> = prev_action.flatten_all()?.to_vec1::<u32>()?;
    if prev.iter().any(|&p| p as usize >= a) {
        candle_core::bail!("memory scan: an action index is not below {a}");
    }
    let mut parts = vec![w_hh.flatten_all()?, b_hh.clone()];
    if let Some(h0) = h0 {
        parts.push(h0.flatten_all()?);
    }
    let params = Tensor::cat(&parts, 0)?;
    let op = MemoryScanOp {
        s: Schedule {
            t,
            b,
            a,
            h,
            prev_action: Arc::new(prev),
            valid: flag(valid)?,
            keep: flag(keep)?,
            learned_start: h0.is_some(),
        },
        cache: Stash::default(),
        keep: x.track_op() || m0.track_op() || params.track_op(),
    };
    x.contiguous()?.apply_op3(&m0.contiguous()?, &params, op)
}

#[cfg(test)]
mod tests {
    #[test]
    fn tanh_through_exp_is_within_2e7_of_tanh() {
        let (mut worst32, mut worst64) = (0f64, 0f64);
        for i in -40_000..=40_000 {
            // Dense near 0, out to ±20 and past it.
            let v = f64::from(i) * 1e-5 * (1.0 + (f64::from(i) / 4e3).powi(2));
            let v32 = v as f32;
            let got32 = f64::from(super::tanh(v32));
            worst32 = worst32.max((got32 - f64::from(v32).tanh()).abs());
            worst64 = worst64.max((super::tanh(v) - v.tanh()).abs());
        }
        assert!(worst32 < 2e-7, "f32: {worst32}");
        assert!(worst64 < 1e-15, "f64: {worst64}");
        assert_eq!(super::tanh(0.0f32), 0.0);
        assert_eq!(super::tanh(f32::INFINITY), 1.0);
        assert_eq!(super::tanh(-50.0f64), -1.0);
        assert!(super::tanh(f32::NAN).is_nan());
    }
}
