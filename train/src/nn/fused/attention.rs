//! The multi-head self-attention core (softmax(QKᵀ/√d)·V per head) as one op.

use super::contiguous;
use candle_core::{CpuStorage, CustomOp1, CustomOp2, Layout, Result, Shape, Tensor, WithDType};
use num_traits::Float;
use rayon::prelude::*;

// ---- multi-head self-attention core ---------------------------------------

/// `softmax(q kᵀ / √dh) v` per head from the in-projection's output `qkv`
/// `[b, n, 3d]` (columns q | k | v, head h at `h·dh..`) to the context `[b, n, d]`
/// in the layout the out-projection reads (heads side by side). Replaces the
/// composed reshape/permute/copy, two batched matmuls over `b·h` tiny matrices,
/// softmax and transposes (≈10 big ops, each with gradient accumulation) with one
/// op forward and one backward (`AttentionBwd`, which recomputes the
/// probabilities rather than storing them).
struct AttentionOp {
    heads: usize,
}

/// One sample's shape: `n` tokens of width `d` in `h` heads of `dh`.
#[derive(Clone, Copy)]
pub(super) struct AttnDims {
    n: usize,
    d: usize,
    h: usize,
    dh: usize,
}

impl AttnDims {
    pub(super) fn new(n: usize, d: usize, heads: usize) -> Self {
        AttnDims {
            n,
            d,
            h: heads,
            dh: d / heads,
        }
    }

    /// Samples in `rows`, `[b, n, 3d]` flat.
    fn samples<T>(&self, rows: &[T]) -> usize {
        rows.len() / (self.n * 3 * self.d).max(1)
    }
}

/// (samples, shape) of a `[b, n, 3d]` input.
fn attn_dims(l: &Layout, heads: usize) -> Result<(usize, AttnDims)> {
    let (b, n, d3) = l.shape().dims3()?;
    if heads == 0 || !d3.is_multiple_of(3 * heads) {
        candle_core::bail!("attention: last dim {d3} is not 3 · heads({heads}) · dh");
    }
    Ok((b, AttnDims::new(n, d3 / 3, heads)))
}

/// One sample's q, k and v in *head lanes*: entry (t, i, h) of each at
/// `t·d + i·heads + h`, dimension i of head h side by side for all heads.
/// Why: a head is 16 wide here and a sample 17 tokens, so the per-head dot
/// products and axpys were short loops each ending in a horizontal sum
/// (the attention kernels were a quarter of a visual AAP update, measured,
/// docs/BENCHMARKS.md). With the heads as the innermost index every step
/// below is one vector operation over all heads, and sums run down, never
/// across, a vector.
struct Lanes<T> {
    q: Vec<T>,
    k: Vec<T>,
    v: Vec<T>,
}

impl<T: Float> Lanes<T> {
    fn new(a: &AttnDims) -> Self {
        let z = vec![T::zero(); a.n * a.d];
        Lanes {
            q: z.clone(),
            k: z.clone(),
            v: z,
        }
    }

    /// q, k and v of one sample's `[n, 3d]` rows `xs`, in lanes.
    #[inline(always)]
    fn load(&mut self, xs: &[T], a: &AttnDims) {
        let d = a.d;
        for t in 0..a.n {
            let row = &xs[t * 3 * d..(t + 1) * 3 * d];
            let dst = t * d..(t + 1) * d;
            to_lanes(&row[..d], &mut self.q[dst.clone()], a);
            to_lanes(&row[d..2 * d], &mut self.k[dst.clone()], a);
            to_lanes(&row[2 * d..], &mut self.v[dst], a);
        }
    }
}

/// A token's `d` entries, heads side by side (`h·dh + i`), into lanes (`i·heads + h`).
#[inline(always)]
fn to_lanes<T: Copy>(src: &[T], dst: &mut [T], a: &AttnDims) {
    for h in 0..a.h {
        for i in 0..a.dh {
            dst[i * a.h + h] = src[h * a.dh + i];
        }
    }
}

/// [`to_lanes`]' inverse.
#[inline(always)]
fn from_lanes<T: Copy>(src: &[T], dst: &mut [T], a: &AttnDims) {
    for h in 0..a.h {
        for i in 0..a.dh {
            dst[h * a.dh + i] = src[i * a.h + h];
        }
    }
}

/// `s[h] = Σ_i x[i·heads + h] · y[i·heads + h]`: one head-lane dot product
/// per head. `H` is the head count where it is 4, 8 or 16 ([`by_heads`]) and
/// 0 (any, read from `s`) otherwise: at a compile-time width the
/// accumulators stay in registers (measured: with a run-time width they went
/// through memory, and the kernels were slower than per-head dot products).
#[inline(always)]
fn lane_dots<T: Float, const H: usize>(x: &[T], y: &[T], s: &mut [T]) {
    if H == 0 {
        s.fill(T::zero());
        for (xi, yi) in x.chunks_exact(s.len()).zip(y.chunks_exact(s.len())) {
            for ((s, &x), &y) in s.iter_mut().zip(xi).zip(yi) {
                *s = *s + x * y;
            }
        }
        return;
    }
    let mut acc = [T::zero(); H];
    for (xi, yi) in x.chunks_exact(H).zip(y.chunks_exact(H)) {
        for j in 0..H {
            acc[j] = acc[j] + xi[j] * yi[j];
        }
    }
    s[..H].copy_from_slice(&acc);
}

/// `o[i·heads + h] += w[h] · x[i·heads + h]`: one axpy per head (`H` as in [`lane_dots`]).
#[inline(always)]
fn lane_axpy<T: Float, const H: usize>(w: &[T], x: &[T], o: &mut [T]) {
    if H == 0 {
        for (oi, xi) in o.chunks_exact_mut(w.len()).zip(x.chunks_exact(w.len())) {
            for ((o, &x), &w) in oi.iter_mut().zip(xi).zip(w) {
                *o = *o + w * x;
            }
        }
        return;
    }
    let mut wl = [T::zero(); H];
    wl.copy_from_slice(&w[..H]);
    for (oi, xi) in o.chunks_exact_mut(H).zip(x.chunks_exact(H)) {
        for j in 0..H {
            oi[j] = oi[j] + wl[j] * xi[j];
        }
    }
}

/// Calls `$f::<T, H>(args)` with `H` the head count `$h` where it is 4, 8
/// or 16 (the particle AAP's, the visual AAP's, the paper's), else `H = 0`.
macro_rules! by_heads {
    ($h:expr, $f:ident ( $($arg:expr),* )) => {
        match $h {
            4 => $f::<T, 4>($($arg),*),
            8 => $f::<T, 8>($($arg),*),
            16 => $f::<T, 16>($($arg),*),
            _ => $f::<T, 0>($($arg),*),
        }
    };
}

/// Probabilities `p[(t·n + u)·heads + h]` = softmax_u(q_t · k_u · scale) of head h.
/// `mx` and `z` are `heads` wide scratch.
#[inline(always)]
fn lane_probs<T: Float, const H: usize>(
    l: &Lanes<T>,
    a: &AttnDims,
    p: &mut [T],
    mx: &mut [T],
    z: &mut [T],
) {
    let (n, d, h) = (a.n, a.d, a.h);
    let scale = T::from(1.0 / (a.dh as f64).sqrt()).unwrap();
    for t in 0..n {
        let q = &l.q[t * d..(t + 1) * d];
        let row = &mut p[t * n * h..(t + 1) * n * h];
        mx.fill(T::neg_infinity());
        for (u, s) in row.chunks_exact_mut(h).enumerate() {
            lane_dots::<T, H>(q, &l.k[u * d..(u + 1) * d], s);
            for (s, m) in s.iter_mut().zip(mx.iter_mut()) {
                *s = *s * scale;
                *m = Float::max(*m, *s);
            }
        }
        z.fill(T::zero());
        for s in row.chunks_exact_mut(h) {
            for ((s, &m), z) in s.iter_mut().zip(mx.iter()).zip(z.iter_mut()) {
                *s = (*s - m).exp();
                *z = *z + *s;
            }
        }
        for z in z.iter_mut() {
            *z = T::one() / *z;
        }
        for s in row.chunks_exact_mut(h) {
            for (s, &z) in s.iter_mut().zip(z.iter()) {
                *s = *s * z;
            }
        }
    }
}

/// Runs `$kernel(args)` compiled for the widest SIMD this CPU has: AVX-512,
/// else AVX2, else the build's baseline (SSE2 on x86-64, which the build
/// targets so the binary runs on any x86-64). The head-lane loops are plain
/// element-wise loops that the compiler vectorises at whatever width it is
/// given; with no fused multiply-add contraction in Rust, every path does
/// the same float operations in the same order, so the results are
/// bit-identical whichever runs (tested).
macro_rules! widest_simd {
    ($name:ident => $kernel:ident ($($arg:ident : $ty:ty),*)) => {
        fn $name<T: Float>($($arg: $ty),*) {
            #[cfg(target_arch = "x86_64")]
            {
                #[target_feature(enable = "avx512f")]
                unsafe fn avx512<T: Float>($($arg: $ty),*) {
                    $kernel($($arg),*)
                }
                #[target_feature(enable = "avx2")]
                unsafe fn avx2<T: Float>($($arg: $ty),*) {
                    $kernel($($arg),*)
                }
                if std::is_x86_feature_detected!("avx512f") {
                    // SAFETY: the CPU has the features the function is compiled for.
                    return unsafe { avx512($($arg),*) };
                }
                if std::is_x86_feature_detected!("avx2") {
                    // SAFETY: as above.
                    return unsafe { avx2($($arg),*) };
                }
            }
            $kernel($($arg),*)
        }
    };
}

fn attn_fwd<T: WithDType + Float>(
    x: &CpuStorage,
    lx: &Layout,
    heads: usize,
) -> Result<(CpuStorage, Shape)> {
    let (b, a) = attn_dims(lx, heads)?;
    let x = contiguous::<T>(x, lx)?;
    let mut out = vec![T::zero(); b * a.n * a.d];
    attention_rows(x, &a, &mut out);
    Ok((T::to_cpu_storage_owned(out), Shape::from((b, a.n, a.d))))
}

/// The attention core on plain rows: `x` holds samples of `n` tokens of
/// `[q | k | v]` (`3d` wide), `out` (zeroed, `d` wide) gets the context.
pub(super) fn attention_rows<T: Float + Send + Sync>(x: &[T], a: &AttnDims, out: &mut [T]) {
    attention_rows_chunked(x, a, out, samples_per_thread(a.samples(x)))
}

/// [`attention_rows`] in rayon tasks of `per` samples.
fn attention_rows_chunked<T: Float + Send + Sync>(
    x: &[T],
    a: &AttnDims,
    out: &mut [T],
    per: usize,
) {
    if per >= a.samples(x) {
        return attention_rows_serial(x, a, out);
    }
    x.par_chunks(per * a.n * 3 * a.d)
        .zip(out.par_chunks_mut(per * a.n * a.d))
        .for_each(|(xs, os)| attention_rows_serial(xs, a, os));
}

/// Samples per rayon task: the samples split evenly over the thread count
/// candle's matmul uses (`RAYON_NUM_THREADS`, else the physical cores), so
/// one thread runs them all in one task.
/// Every sample is computed the same way whatever the split: the results
/// do not depend on the thread count.
fn samples_per_thread(samples: usize) -> usize {
    samples
        .div_ceil(candle_core::utils::get_num_threads().max(1))
        .max(1)
}

widest_simd!(attention_rows_serial => attention_rows_lanes(x: &[T], a: &AttnDims, out: &mut [T]));

#[inline(always)]
fn attention_rows_lanes<T: Float>(x: &[T], a: &AttnDims, out: &mut [T]) {
    by_heads!(a.h, attention_rows_heads(x, a, out))
}

#[inline(always)]
fn attention_rows_heads<T: Float, const H: usize>(x: &[T], a: &AttnDims, out: &mut [T]) {
    let (n, d, h) = (a.n, a.d, a.h);
    let mut p = vec![T::zero(); n * n * h];
    let (mut mx, mut z) = (vec![T::zero(); h], vec![T::zero(); h]);
    let mut ctx = vec![T::zero(); d];
    let mut l = Lanes::new(a);
    for (xs, os) in x.chunks_exact(n * 3 * d).zip(out.chunks_exact_mut(n * d)) {
        l.load(xs, a);
        lane_probs::<T, H>(&l, a, &mut p, &mut mx, &mut z);
        for t in 0..n {
            ctx.fill(T::zero());
            for u in 0..n {
                let w = &p[(t * n + u) * h..(t * n + u + 1) * h];
                lane_axpy::<T, H>(w, &l.v[u * d..(u + 1) * d], &mut ctx);
            }
            from_lanes(&ctx, &mut os[t * d..(t + 1) * d], a);
        }
    }
}

impl CustomOp1 for AttentionOp {
    fn name(&self) -> &'static str {
        "fused-self-attention"
    }

    fn cpu_fwd(&self, x: &CpuStorage, lx: &Layout) -> Result<(CpuStorage, Shape)> {
        by_dtype!(x, attn_fwd(x, lx, self.heads))
    }

    fn bwd(&self, qkv: &Tensor, _res: &Tensor, grad: &Tensor) -> Result<Option<Tensor>> {
        let g = grad.contiguous()?;
        Ok(Some(qkv.apply_op2_no_bwd(
            &g,
            &AttentionBwd { heads: self.heads },
        )?))
    }
}

/// (qkv, d ctx) → d qkv.
struct AttentionBwd {
    heads: usize,
}

fn attn_bwd<T: WithDType + Float>(
    x: &CpuStorage,
    lx: &Layout,
    g: &CpuStorage,
    lg: &Layout,
    heads: usize,
) -> Result<(CpuStorage, Shape)> {
    let (_, a) = attn_dims(lx, heads)?;
    let (x, g) = (contiguous::<T>(x, lx)?, contiguous::<T>(g, lg)?);
    let mut out = vec![T::zero(); x.len()];
    attention_rows_bwd(x, g, &a, &mut out);
    Ok((T::to_cpu_storage_owned(out), lx.shape().clone()))
}

/// [`attention_rows`]' backward: d qkv (`out`, fully overwritten) from the
/// rows `x` and the context's gradient `g`.
pub(super) fn attention_rows_bwd<T: Float + Send + Sync>(
    x: &[T],
    g: &[T],
    a: &AttnDims,
    out: &mut [T],
) {
    attention_rows_bwd_chunked(x, g, a, out, samples_per_thread(a.samples(x)))
}

/// [`attention_rows_bwd`] in rayon tasks of `per` samples.
fn attention_rows_bwd_chunked<T: Float + Send + Sync>(
    x: &[T],
    g: &[T],
    a: &AttnDims,
    out: &mut [T],
    per: usize,
) {
    if per >= a.samples(x) {
        return attention_rows_bwd_serial(x, g, a, out);
    }
    let (n, d) = (a.n, a.d);
    x.par_chunks(per * n * 3 * d)
        .zip(g.par_chunks(per * n * d))
        .zip(out.par_chunks_mut(per * n * 3 * d))
        .for_each(|((xs, gs), os)| attention_rows_bwd_serial(xs, gs, a, os));
}

widest_simd!(attention_rows_bwd_serial => attention_rows_bwd_lanes(
    x: &[T], g: &[T], a: &AttnDims, out: &mut [T]
));

#[inline(always)]
fn attention_rows_bwd_lanes<T: Float>(x: &[T], g: &[T], a: &AttnDims, out: &mut [T]) {
    by_heads!(a.h, attention_rows_bwd_heads(x, g, a, out))
}

#[inline(always)]
fn attention_rows_bwd_heads<T: Float, const H: usize>(
    x: &[T],
    g: &[T],
    a: &AttnDims,
    out: &mut [T],
) {
    let (n, d, h) = (a.n, a.d, a.h);
    let scale = T::from(1.0 / (a.dh as f64).sqrt()).unwrap();
    let mut p = vec![T::zero(); n * n * h];
    let mut ds = vec![T::zero(); n * n * h];
    let (mut mx, mut z) = (vec![T::zero(); h], vec![T::zero(); h]);
    let mut pdp = vec![T::zero(); h];
    let mut l = Lanes::new(a);
    // The context's gradient in lanes, then d q, d k, d v.
    let mut gl = vec![T::zero(); n * d];
    let mut dl = Lanes::new(a);
    for ((xs, gs), dxs) in x
        .chunks_exact(n * 3 * d)
        .zip(g.chunks_exact(n * d))
        .zip(out.chunks_exact_mut(n * 3 * d))
    {
        l.load(xs, a);
        lane_probs::<T, H>(&l, a, &mut p, &mut mx, &mut z);
        for t in 0..n {
            to_lanes(&gs[t * d..(t + 1) * d], &mut gl[t * d..(t + 1) * d], a);
        }
        for v in [&mut dl.q, &mut dl.k, &mut dl.v] {
            v.fill(T::zero());
        }
        // dp = dctx vᵀ; dv = pᵀ dctx; ds = p ⊙ (dp - Σ_u p dp) · scale.
        for t in 0..n {
            let gt = &gl[t * d..(t + 1) * d];
            let prow = &p[t * n * h..(t + 1) * n * h];
            let srow = &mut ds[t * n * h..(t + 1) * n * h];
            pdp.fill(T::zero());
            for (u, (w, dp)) in prow
                .chunks_exact(h)
                .zip(srow.chunks_exact_mut(h))
                .enumerate()
            {
                lane_dots::<T, H>(gt, &l.v[u * d..(u + 1) * d], dp);
                for ((s, &w), &dp) in pdp.iter_mut().zip(w).zip(dp.iter()) {
                    *s = *s + w * dp;
                }
                lane_axpy::<T, H>(w, gt, &mut dl.v[u * d..(u + 1) * d]);
            }
            for (w, s) in prow.chunks_exact(h).zip(srow.chunks_exact_mut(h)) {
                for ((s, &w), &m) in s.iter_mut().zip(w).zip(pdp.iter()) {
                    *s = w * (*s - m) * scale;
                }
            }
        }
        // dq = ds k; dk = dsᵀ q (the scale is already in ds).
        for t in 0..n {
            let (td, tn) = (t * d..(t + 1) * d, t * n * h);
            for u in 0..n {
                let w = &ds[tn + u * h..tn + (u + 1) * h];
                let ud = u * d..(u + 1) * d;
                lane_axpy::<T, H>(w, &l.k[ud.clone()], &mut dl.q[td.clone()]);
                lane_axpy::<T, H>(w, &l.q[td.clone()], &mut dl.k[ud]);
            }
        }
        for t in 0..n {
            let row = &mut dxs[t * 3 * d..(t + 1) * 3 * d];
            let s = t * d..(t + 1) * d;
            from_lanes(&dl.q[s.clone()], &mut row[..d], a);
            from_lanes(&dl.k[s.clone()], &mut row[d..2 * d], a);
            from_lanes(&dl.v[s], &mut row[2 * d..], a);
        }
    }
}

impl CustomOp2 for AttentionBwd {
    fn name(&self) -> &'static str {
        "fused-self-attention-bwd"
    }

    fn cpu_fwd(
        &self,
        x: &CpuStorage,
        lx: &Layout,
        g: &CpuStorage,
        lg: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        by_dtype!(x, attn_bwd(x, lx, g, lg, self.heads))
    }
}

/// Multi-head self-attention without projections: `qkv` `[b, n, 3d]` → `[b, n, d]`
/// (`softmax(q kᵀ/√dh) v` per head, no mask); differentiable in `qkv`.
pub fn self_attention(qkv: &Tensor, heads: usize) -> Result<Tensor> {
    qkv.contiguous()?.apply_op1(AttentionOp { heads })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::nn::fused::test_util::{composed, max_diff, rand};
    use crate::nn::grad::max_fd_error;
    use candle_core::{DType, Var};

    fn composed_attention(qkv: &Tensor, h: usize) -> Result<Tensor> {
        composed(|| crate::nn::ops::self_attention(qkv, h))
    }

    #[test]
    fn attention_equals_composed_values_and_gradients() -> Result<()> {
        let x = Var::from_tensor(&rand(17, &[3, 5, 24], DType::F64)?)?;
        let c = rand(18, &[3, 5, 8], DType::F64)?;
        let fused = self_attention(&x, 2)?;
        let composed = composed_attention(&x, 2)?;
        assert!(max_diff(&fused, &composed)? < 1e-12);
        let gf = (&fused * &c)?.sum_all()?.backward()?;
        let gc = (&composed * &c)?.sum_all()?.backward()?;
        assert!(max_diff(gf.get(&x).unwrap(), gc.get(&x).unwrap())? < 1e-12);
        // f32 too, as the models run it.
        let x32 = x.to_dtype(DType::F32)?;
        let e = max_diff(&self_attention(&x32, 4)?, &composed_attention(&x32, 4)?)?;
        assert!(e < 1e-5, "{e}");
        Ok(())
    }

    /// dh = 16 and 12 at 2 heads, and the visual AAP's 8 heads of 16.
    #[test]
    fn attention_equals_composed_at_wide_heads() -> Result<()> {
        for (seed, d3, h) in [(21, 96, 2), (23, 72, 2), (27, 384, 8)] {
            let x = Var::from_tensor(&rand(seed, &[2, 13, d3], DType::F64)?)?;
            let c = rand(seed + 1, &[2, 13, d3 / 3], DType::F64)?;
            let fused = self_attention(&x, h)?;
            let composed = composed_attention(&x, h)?;
            assert!(max_diff(&fused, &composed)? < 1e-12);
            let gf = (&fused * &c)?.sum_all()?.backward()?;
            let gc = (&composed * &c)?.sum_all()?.backward()?;
            assert!(max_diff(gf.get(&x).unwrap(), gc.get(&x).unwrap())? < 1e-12);
        }
        Ok(())
    }

    /// Split over threads, the kernels give bit-identical results.
    #[test]
    fn attention_results_do_not_depend_on_the_split() -> Result<()> {
        let (b, n, d) = (7, 5, 16);
        let a = AttnDims::new(n, d, 2);
        let x = rand(25, &[b * n * 3 * d], DType::F32)?.to_vec1::<f32>()?;
        let g = rand(26, &[b * n * d], DType::F32)?.to_vec1::<f32>()?;
        let mut want = vec![0f32; b * n * d];
        attention_rows_serial(&x, &a, &mut want);
        let mut want_bwd = vec![0f32; b * n * 3 * d];
        attention_rows_bwd_serial(&x, &g, &a, &mut want_bwd);
        for per in [1, 2, 3, 7] {
            let mut got = vec![0f32; b * n * d];
            attention_rows_chunked(&x, &a, &mut got, per);
            assert_eq!(got, want, "forward, {per} per task");
            let mut got = vec![0f32; b * n * 3 * d];
            attention_rows_bwd_chunked(&x, &g, &a, &mut got, per);
            assert_eq!(got, want_bwd, "backward, {per} per task");
        }
        Ok(())
    }

    /// The dispatched kernels (AVX-512 or AVX2 where the CPU has them) give
    /// the bits of the same kernels built for the baseline.
    #[test]
    fn attention_is_bit_identical_on_every_simd_path() -> Result<()> {
        for (b, n, d, heads) in [
            (3, 17, 128, 8),
            (2, 5, 48, 3),
            (2, 9, 64, 4),
            (2, 6, 64, 16),
        ] {
            let a = AttnDims::new(n, d, heads);
            let x = rand(41, &[b * n * 3 * d], DType::F32)?.to_vec1::<f32>()?;
            let g = rand(42, &[b * n * d], DType::F32)?.to_vec1::<f32>()?;
            let (mut fast, mut base) = (vec![0f32; b * n * d], vec![0f32; b * n * d]);
            attention_rows_serial(&x, &a, &mut fast);
            attention_rows_lanes(&x, &a, &mut base);
            assert_eq!(fast, base, "forward, {heads} heads");
            let (mut fast, mut base) = (vec![0f32; x.len()], vec![0f32; x.len()]);
            attention_rows_bwd_serial(&x, &g, &a, &mut fast);
            attention_rows_bwd_lanes(&x, &g, &a, &mut base);
            assert_eq!(fast, base, "backward, {heads} heads");
        }
        Ok(())
    }

    #[test]
    fn attention_gradients_match_finite_differences() -> Result<()> {
        let x = Var::from_tensor(&rand(19, &[2, 4, 12], DType::F64)?)?;
        let c = rand(20, &[2, 4, 4], DType::F64)?;
        let loss = || (self_attention(&x, 2)? * &c)?.sum_all();
        let e = max_fd_error(&x, &loss, 1e-5)?;
        assert!(e < 1e-7, "{e}");
        assert!(self_attention(&x, 5).is_err());
        Ok(())
    }
}
