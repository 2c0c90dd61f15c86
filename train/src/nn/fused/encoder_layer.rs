//! A whole post-norm transformer encoder layer as one op:
//! `x1 = LN1(x + SA(x)); out = LN2(x1 + W2 relu(W1 x1 + b1) + b2)`.
//!
//! Why (measured, docs/BENCHMARKS.md): after the per-op fusions the
//! order-invariant head's remaining cost was candle's bookkeeping, not
//! arithmetic: every graph node's gradient is a fresh zeroed buffer plus an
//! add (`GradStore::or_insert` then `Tensor::add`), ~19 `[rows, d]`-sized
//! buffers per layer, about a quarter of a particle AAP update with the
//! page faults and copies around them. Here the layer is one node: the forward
//! keeps what the backward needs, the backward writes each gradient once,
//! and the matmuls go straight to `gemm` (the crate candle's CPU matmul
//! calls).
//!
//! The parameters travel as one flat tensor so that the op has two inputs
//! (PyTorch's layout and names, in this order: `self_attn.in_proj_weight`,
//! `in_proj_bias`, `out_proj.weight`, `out_proj.bias`, `linear1.weight`,
//! `linear1.bias`, `linear2.weight`, `linear2.bias`, `norm1.weight`,
//! `norm1.bias`, `norm2.weight`, `norm2.bias`); its gradient flows back to
//! the layer's tensors through the `cat` that builds it.

use super::attention::{attention_rows, attention_rows_bwd, AttnDims};
use super::bias::{add_rows, column_sums};
use super::norm::{ln_row, ln_row_bwd};
use super::{contiguous, Stash};
use candle_core::{CpuStorage, CustomOp2, CustomOp3, Layout, Result, Shape, Tensor, WithDType};
use num_traits::Float;

/// Sizes of the layer: tokens per sample `n`, width `d`, heads, feed-forward width `f`.
#[derive(Clone, Copy, Debug)]
struct Dims {
    n: usize,
    d: usize,
    heads: usize,
    f: usize,
    eps: f64,
}

impl Dims {
    /// Element counts of the flat parameters' pieces (the module doc's order).
    fn sizes(&self) -> [usize; 12] {
        let (d, f) = (self.d, self.f);
        [3 * d * d, 3 * d, d * d, d, f * d, f, d * f, d, d, d, d, d]
    }

    fn param_count(&self) -> usize {
        self.sizes().iter().sum()
    }
}

/// The flat parameter vector cut into its pieces.
struct Params<'a, T> {
    wqkv: &'a [T],
    bqkv: &'a [T],
    wo: &'a [T],
    bo: &'a [T],
    w1: &'a [T],
    b1: &'a [T],
    w2: &'a [T],
    b2: &'a [T],
    g1: &'a [T],
    be1: &'a [T],
    g2: &'a [T],
    be2: &'a [T],
}

fn split<'a, T>(mut p: &'a [T], sizes: &[usize; 12]) -> [&'a [T]; 12] {
    let mut out: [&[T]; 12] = [&[]; 12];
    for (o, &s) in out.iter_mut().zip(sizes) {
        let (a, rest) = p.split_at(s);
        *o = a;
        p = rest;
    }
    out
}

impl<'a, T> Params<'a, T> {
    fn new(p: &'a [T], dims: &Dims) -> Self {
        let [wqkv, bqkv, wo, bo, w1, b1, w2, b2, g1, be1, g2, be2] = split(p, &dims.sizes());
        Params {
            wqkv,
            bqkv,
            wo,
            bo,
            w1,
            b1,
            w2,
            b2,
            g1,
            be1,
            g2,
            be2,
        }
    }
}

// ---- small kernels -----------------------------------------------------------

/// `c[m, n] (+)= op(a) · op(b)`, row-major; `op(a)` is `[m, k]`, stored as
/// `[k, m]` when `ta`; `op(b)` is `[k, n]`, stored as `[n, k]` when `tb`.
#[allow(clippy::too_many_arguments)]
pub(super) fn matmul<T: 'static + Float>(
    c: &mut [T],
    (m, n, k): (usize, usize, usize),
    a: &[T],
    ta: bool,
    b: &[T],
    tb: bool,
    accumulate: bool,
) {
    assert!(c.len() >= m * n && a.len() >= m * k && b.len() >= k * n);
    let (a_rs, a_cs) = if ta { (1, m) } else { (k, 1) };
    let (b_rs, b_cs) = if tb { (1, k) } else { (n, 1) };
    let threads = candle_core::utils::get_num_threads();
    let par = if threads > 1 {
        gemm::Parallelism::Rayon(threads)
    } else {
        gemm::Parallelism::None
    };
    // SAFETY: the asserts above keep every index the strides reach in bounds;
    // `c` does not alias `a` or `b` (a `&mut` and two `&`).
    unsafe {
        gemm::gemm(
            m,
            n,
            k,
            c.as_mut_ptr(),
            1,
            n as isize,
            accumulate,
            a.as_ptr(),
            a_cs as isize,
            a_rs as isize,
            b.as_ptr(),
            b_cs as isize,
            b_rs as isize,
            T::one(),
            T::one(),
            false,
            false,
            false,
            par,
        );
    }
}

/// Layer norm of the rows of `s` into `y`, keeping x̂ and 1/σ for the backward.
fn ln_rows<T: Float>(
    s: &[T],
    g: &[T],
    b: &[T],
    eps: f64,
    xhat: &mut [T],
    rstd: &mut [T],
    y: &mut [T],
) {
    let (d, eps) = (g.len(), T::from(eps).unwrap());
    for (((sr, xr), yr), r) in s
        .chunks_exact(d)
        .zip(xhat.chunks_exact_mut(d))
        .zip(y.chunks_exact_mut(d))
        .zip(rstd.iter_mut())
    {
        *r = ln_row(sr, g, b, eps, xr, yr);
    }
}

/// Layer norm backward over rows: `ds` (overwritten) from `dy`; dγ, dβ accumulated.
fn ln_rows_bwd<T: Float>(
    dy: &[T],
    xhat: &[T],
    rstd: &[T],
    g: &[T],
    dg: &mut [T],
    db: &mut [T],
    ds: &mut [T],
) {
    let d = g.len();
    for (((dyr, xr), dsr), &r) in dy
        .chunks_exact(d)
        .zip(xhat.chunks_exact(d))
        .zip(ds.chunks_exact_mut(d))
        .zip(rstd)
    {
        ln_row_bwd(dyr, xr, r, g, dg, db, dsr);
    }
}

// ---- forward and backward ------------------------------------------------------

/// What the backward reads: the forward's intermediates, `[rows, ·]` each.
struct Cache<T> {
    qkv: Vec<T>,
    ctx: Vec<T>,
    xhat1: Vec<T>,
    rstd1: Vec<T>,
    x1: Vec<T>,
    h: Vec<T>,
    xhat2: Vec<T>,
    rstd2: Vec<T>,
}

fn layer_fwd<T: 'static + Float + Send + Sync>(
    x: &[T],
    p: &Params<T>,
    dm: &Dims,
) -> (Vec<T>, Cache<T>) {
    let (d, f) = (dm.d, dm.f);
    let rows = x.len() / d;
    let z = |w: usize| vec![T::zero(); rows * w];
    let mut qkv = z(3 * d);
    matmul(&mut qkv, (rows, 3 * d, d), x, false, p.wqkv, true, false);
    add_rows(&mut qkv, p.bqkv);
    let mut ctx = z(d);
    attention_rows(&qkv, &AttnDims::new(dm.n, d, dm.heads), &mut ctx);
    // s1 = x + ctx Woᵀ + bo
    let mut s1 = x.to_vec();
    matmul(&mut s1, (rows, d, d), &ctx, false, p.wo, true, true);
    add_rows(&mut s1, p.bo);
    let (mut xhat1, mut rstd1, mut x1) = (z(d), vec![T::zero(); rows], z(d));
    ln_rows(&s1, p.g1, p.be1, dm.eps, &mut xhat1, &mut rstd1, &mut x1);
    let mut h = z(f);
    matmul(&mut h, (rows, f, d), &x1, false, p.w1, true, false);
    add_rows(&mut h, p.b1);
    for v in h.iter_mut() {
        *v = Float::max(*v, T::zero());
    }
    // s2 = x1 + h W2ᵀ + b2 (reuses s1's buffer)
    let mut s2 = s1;
    s2.copy_from_slice(&x1);
    matmul(&mut s2, (rows, d, f), &h, false, p.w2, true, true);
    add_rows(&mut s2, p.b2);
    let (mut xhat2, mut rstd2, mut out) = (z(d), vec![T::zero(); rows], z(d));
    ln_rows(&s2, p.g2, p.be2, dm.eps, &mut xhat2, &mut rstd2, &mut out);
    let cache = Cache {
        qkv,
        ctx,
        xhat1,
        rstd1,
        x1,
        h,
        xhat2,
        rstd2,
    };
    (out, cache)
}

/// `[dx | dparams]` from the input, the parameters, the cache and d out.
fn layer_bwd<T: 'static + Float + Send + Sync>(
    x: &[T],
    p: &Params<T>,
    c: &Cache<T>,
    dout: &[T],
    dm: &Dims,
) -> Vec<T> {
    let (d, f) = (dm.d, dm.f);
    let rows = x.len() / d;
    let mut all = vec![T::zero(); x.len() + dm.param_count()];
    let (dx, dp) = all.split_at_mut(x.len());
    let sizes = dm.sizes();
    let mut pieces: Vec<&mut [T]> = Vec::with_capacity(12);
    let mut rest = dp;
    for &s in &sizes {
        let (a, r) = rest.split_at_mut(s);
        pieces.push(a);
        rest = r;
    }
    let [dwqkv, dbqkv, dwo, dbo, dw1, db1, dw2, db2, dg1, dbe1, dg2, dbe2]: [&mut [T]; 12] =
        pieces.try_into().unwrap_or_else(|_| unreachable!());
    let z = |w: usize| vec![T::zero(); rows * w];
    // LN2, then the feed-forward block.
    let mut ds2 = z(d);
    ln_rows_bwd(dout, &c.xhat2, &c.rstd2, p.g2, dg2, dbe2, &mut ds2);
    matmul(dw2, (d, f, rows), &ds2, true, &c.h, false, true);
    column_sums(&ds2, db2);
    let mut dh = z(f);
    matmul(&mut dh, (rows, f, d), &ds2, false, p.w2, false, false);
    for (g, &hv) in dh.iter_mut().zip(&c.h) {
        if hv <= T::zero() {
            *g = T::zero();
        }
    }
    matmul(dw1, (f, d, rows), &dh, true, &c.x1, false, true);
    column_sums(&dh, db1);
    let mut dx1 = ds2;
    matmul(&mut dx1, (rows, d, f), &dh, false, p.w1, false, true);
    drop(dh);
    // LN1, then self-attention.
    let mut ds1 = z(d);
    ln_rows_bwd(&dx1, &c.xhat1, &c.rstd1, p.g1, dg1, dbe1, &mut ds1);
    matmul(dwo, (d, d, rows), &ds1, true, &c.ctx, false, true);
    column_sums(&ds1, dbo);
    let mut dctx = dx1;
    matmul(&mut dctx, (rows, d, d), &ds1, false, p.wo, false, false);
    let mut dqkv = z(3 * d);
    attention_rows_bwd(&c.qkv, &dctx, &AttnDims::new(dm.n, d, dm.heads), &mut dqkv);
    matmul(dwqkv, (3 * d, d, rows), &dqkv, true, x, false, true);
    column_sums(&dqkv, dbqkv);
    dx.copy_from_slice(&ds1);
    matmul(dx, (rows, d, 3 * d), &dqkv, false, p.wqkv, false, true);
    all
}

// ---- the candle ops ------------------------------------------------------------

struct EncoderLayerOp {
    dims: Dims,
    /// Filled by the forward only when a backward can follow.
    cache: Stash,
    keep: bool,
}

fn check(lx: &Layout, lp: &Layout, dm: &Dims) -> Result<()> {
    let (_, n, d) = lx.shape().dims3()?;
    if n != dm.n || d != dm.d {
        candle_core::bail!(
            "encoder layer: input [_, {n}, {d}], expected [_, {}, {}]",
            dm.n,
            dm.d
        );
    }
    if lp.shape().elem_count() != dm.param_count() {
        candle_core::bail!(
            "encoder layer: {} parameters, expected {}",
            lp.shape().elem_count(),
            dm.param_count()
        );
    }
    Ok(())
}

fn fwd<T: WithDType + Float>(
    op: &EncoderLayerOp,
    x: &CpuStorage,
    lx: &Layout,
    p: &CpuStorage,
    lp: &Layout,
) -> Result<(CpuStorage, Shape)> {
    check(lx, lp, &op.dims)?;
    let (xs, ps) = (contiguous::<T>(x, lx)?, contiguous::<T>(p, lp)?);
    let (out, cache) = layer_fwd(xs, &Params::new(ps, &op.dims), &op.dims);
    if op.keep {
        op.cache.put(cache);
    }
    Ok((T::to_cpu_storage_owned(out), lx.shape().clone()))
}

impl CustomOp2 for EncoderLayerOp {
    fn name(&self) -> &'static str {
        "fused-encoder-layer"
    }

    fn cpu_fwd(
        &self,
        x: &CpuStorage,
        lx: &Layout,
        p: &CpuStorage,
        lp: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        by_dtype!(x, fwd(self, x, lx, p, lp))
    }

    fn bwd(
        &self,
        x: &Tensor,
        p: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>)> {
        let all = x.apply_op3_no_bwd(p, &grad.contiguous()?, &EncoderLayerBwd(self))?;
        let n = x.elem_count();
        let dx = all.narrow(0, 0, n)?.reshape(x.shape())?;
        let dp = all.narrow(0, n, p.elem_count())?;
        Ok((Some(dx), Some(dp)))
    }
}

/// (x, params, d out) → `[dx | dparams]`, flat, with the forward's stash.
struct EncoderLayerBwd<'a>(&'a EncoderLayerOp);

fn bwd<T: WithDType + Float>(
    op: &EncoderLayerOp,
    x: &CpuStorage,
    lx: &Layout,
    p: &CpuStorage,
    lp: &Layout,
    g: &CpuStorage,
    lg: &Layout,
) -> Result<(CpuStorage, Shape)> {
    let (xs, ps, gs) = (
        contiguous::<T>(x, lx)?,
        contiguous::<T>(p, lp)?,
        contiguous::<T>(g, lg)?,
    );
    let params = Params::new(ps, &op.dims);
    let cache = match op.cache.take::<Cache<T>>() {
        Some(c) => c,
        None => layer_fwd(xs, &params, &op.dims).1,
    };
    let all = layer_bwd(xs, &params, &cache, gs, &op.dims);
    let n = all.len();
    Ok((T::to_cpu_storage_owned(all), Shape::from(n)))
}

impl CustomOp3 for EncoderLayerBwd<'_> {
    fn name(&self) -> &'static str {
        "fused-encoder-layer-bwd"
    }

    fn cpu_fwd(
        &self,
        x: &CpuStorage,
        lx: &Layout,
        p: &CpuStorage,
        lp: &Layout,
        g: &CpuStorage,
        lg: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        by_dtype!(x, bwd(self.0, x, lx, p, lp, g, lg))
    }
}

/// The layer on `x` `[b, n, d]` with `params` in the module doc's order (flat,
/// `[3d·d + 3d + d·d + d + f·d + f + d·f + d + 4d]`); differentiable in both.
pub fn encoder_layer(
    x: &Tensor,
    params: &Tensor,
    heads: usize,
    ff: usize,
    eps: f64,
) -> Result<Tensor> {
    let (_, n, d) = x.dims3()?;
    if heads == 0 || !d.is_multiple_of(heads) {
        candle_core::bail!("encoder layer: d_model {d} is not a multiple of heads {heads}");
    }
    let op = EncoderLayerOp {
        dims: Dims {
            n,
            d,
            heads,
            f: ff,
            eps,
        },
        cache: Stash::default(),
        keep: x.track_op() || params.track_op(),
    };
    x.contiguous()?.apply_op2(&params.contiguous()?, op)
}
