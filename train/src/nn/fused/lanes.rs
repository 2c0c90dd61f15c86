//! The attention core's kernels, one sample at a time, in head lanes.

use super::attention::AttnDims;
use num_traits::Float;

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

widest_simd!(pub(super) attention_rows_serial<T: Float> => attention_rows_lanes(
    x: &[T], a: &AttnDims, out: &mut [T]
));

#[inline(always)]
pub(super) fn attention_rows_lanes<T: Float>(x: &[T], a: &AttnDims, out: &mut [T]) {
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

widest_simd!(pub(super) attention_rows_bwd_serial<T: Float> => attention_rows_bwd_lanes(
    x: &[T], g: &[T], a: &AttnDims, out: &mut [T]
));

#[inline(always)]
pub(super) fn attention_rows_bwd_lanes<T: Float>(x: &[T], g: &[T], a: &AttnDims, out: &mut [T]) {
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
