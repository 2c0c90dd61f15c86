//! Fused CPU ops with hand-written backward passes, for the training hot path.
//!
//! Why (measured, `aap bench train`, docs/BENCHMARKS.md): the order-invariant
//! transformer head over `[T·B, A+1, d]` tokens dominated a particle AAP update
//! (1.9 s of which embclip, without the head, needs 0.23 s), and the time was per-op
//! overhead, not arithmetic: candle's broadcast binary ops (`binary_map_vec_par`),
//! one fresh buffer per op (memset, page faults) and the thread pool's spinning
//! barrier once per op. A composed layer norm is 9 ops forward and ~20 backward, a
//! composed softmax 5 + ~10, a broadcast bias add's backward a slow strided
//! reduction. Each op here is one pass over its input forward and one backward.
//!
//! Every op is checked against the composed candle version (values) and against
//! finite differences (gradients) in the tests below. Inputs are made contiguous
//! first (a no-op when they already are); f32 and f64 are supported.

use candle_core::{
    CpuStorage, CustomOp1, CustomOp2, CustomOp3, Layout, Result, Shape, Tensor, WithDType,
};
use num_traits::Float;

fn contiguous<'a, T: WithDType>(s: &'a CpuStorage, l: &Layout) -> Result<&'a [T]> {
    match l.contiguous_offsets() {
        Some((a, b)) => Ok(&s.as_slice::<T>()?[a..b]),
        None => candle_core::bail!("fused op: input is not contiguous"),
    }
}

/// Calls `$f::<f32>` or `$f::<f64>` by the storage's dtype.
macro_rules! by_dtype {
    ($s:expr, $f:ident ( $($arg:expr),* )) => {
        match $s {
            CpuStorage::F32(_) => $f::<f32>($($arg),*),
            CpuStorage::F64(_) => $f::<f64>($($arg),*),
            _ => candle_core::bail!("fused op: only f32 and f64 are supported"),
        }
    };
}

fn last_dim(l: &Layout) -> Result<usize> {
    match l.dims().last() {
        Some(&d) if d > 0 => Ok(d),
        _ => candle_core::bail!("fused op: needs a non-empty last dimension"),
    }
}

// ---- layer norm ------------------------------------------------------------

/// `y = (x - mean) / sqrt(var + eps) * w + b` over the last dim (biased variance),
/// as one op; backward in one pass too (`LayerNormBwd`).
struct LayerNormOp {
    eps: f64,
}

fn ln_fwd<T: WithDType + Float>(
    x: &CpuStorage,
    lx: &Layout,
    w: &CpuStorage,
    lw: &Layout,
    b: &CpuStorage,
    lb: &Layout,
    eps: f64,
) -> Result<(CpuStorage, Shape)> {
    let d = last_dim(lx)?;
    let (x, w, b) = (
        contiguous::<T>(x, lx)?,
        contiguous::<T>(w, lw)?,
        contiguous::<T>(b, lb)?,
    );
    if w.len() != d || b.len() != d {
        candle_core::bail!("layer norm: weight/bias must have {d} elements");
    }
    let inv_d = T::from(1.0 / d as f64).unwrap();
    let eps = T::from(eps).unwrap();
    let mut out = vec![T::zero(); x.len()];
    for (xr, yr) in x.chunks_exact(d).zip(out.chunks_exact_mut(d)) {
        let mean = xr.iter().fold(T::zero(), |s, &v| s + v) * inv_d;
        let var = xr
            .iter()
            .fold(T::zero(), |s, &v| s + (v - mean) * (v - mean))
            * inv_d;
        let rstd = T::one() / (var + eps).sqrt();
        for i in 0..d {
            yr[i] = (xr[i] - mean) * rstd * w[i] + b[i];
        }
    }
    Ok((T::to_cpu_storage_owned(out), lx.shape().clone()))
}

impl CustomOp3 for LayerNormOp {
    fn name(&self) -> &'static str {
        "fused-layer-norm"
    }

    fn cpu_fwd(
        &self,
        x: &CpuStorage,
        lx: &Layout,
        w: &CpuStorage,
        lw: &Layout,
        b: &CpuStorage,
        lb: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        by_dtype!(x, ln_fwd(x, lx, w, lw, b, lb, self.eps))
    }

    fn bwd(
        &self,
        x: &Tensor,
        w: &Tensor,
        _b: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let d = w.elem_count();
        let rows = x.elem_count() / d;
        let grad = grad.contiguous()?;
        let all = x.apply_op3_no_bwd(w, &grad, &LayerNormBwd { eps: self.eps })?;
        let dx = all.narrow(0, 0, rows)?.reshape(x.shape())?;
        let dw = all.get(rows)?;
        let db = all.get(rows + 1)?;
        Ok((Some(dx), Some(dw), Some(db)))
    }
}

/// Layer norm backward from (x, w, dy): `[rows + 2, d]` = dx rows, then dw, then db.
struct LayerNormBwd {
    eps: f64,
}

fn ln_bwd<T: WithDType + Float>(
    x: &CpuStorage,
    lx: &Layout,
    w: &CpuStorage,
    lw: &Layout,
    g: &CpuStorage,
    lg: &Layout,
    eps: f64,
) -> Result<(CpuStorage, Shape)> {
    let d = last_dim(lx)?;
    let (x, w, g) = (
        contiguous::<T>(x, lx)?,
        contiguous::<T>(w, lw)?,
        contiguous::<T>(g, lg)?,
    );
    let rows = x.len() / d;
    let inv_d = T::from(1.0 / d as f64).unwrap();
    let eps = T::from(eps).unwrap();
    let mut out = vec![T::zero(); (rows + 2) * d];
    let (dx, dwb) = out.split_at_mut(rows * d);
    let (dw, db) = dwb.split_at_mut(d);
    let mut xhat = vec![T::zero(); d];
    for ((xr, gr), dxr) in x
        .chunks_exact(d)
        .zip(g.chunks_exact(d))
        .zip(dx.chunks_exact_mut(d))
    {
        let mean = xr.iter().fold(T::zero(), |s, &v| s + v) * inv_d;
        let var = xr
            .iter()
            .fold(T::zero(), |s, &v| s + (v - mean) * (v - mean))
            * inv_d;
        let rstd = T::one() / (var + eps).sqrt();
        // dx = rstd · (gy - mean(gy) - x̂ · mean(gy · x̂)), gy = dy · w.
        let (mut s1, mut s2) = (T::zero(), T::zero());
        for i in 0..d {
            xhat[i] = (xr[i] - mean) * rstd;
            let gy = gr[i] * w[i];
            s1 += gy;
            s2 += gy * xhat[i];
            dw[i] += gr[i] * xhat[i];
            db[i] += gr[i];
        }
        let (m1, m2) = (s1 * inv_d, s2 * inv_d);
        for i in 0..d {
            dxr[i] = rstd * (gr[i] * w[i] - m1 - xhat[i] * m2);
        }
    }
    Ok((T::to_cpu_storage_owned(out), Shape::from((rows + 2, d))))
}

impl CustomOp3 for LayerNormBwd {
    fn name(&self) -> &'static str {
        "fused-layer-norm-bwd"
    }

    fn cpu_fwd(
        &self,
        x: &CpuStorage,
        lx: &Layout,
        w: &CpuStorage,
        lw: &Layout,
        g: &CpuStorage,
        lg: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        by_dtype!(x, ln_bwd(x, lx, w, lw, g, lg, self.eps))
    }
}

/// Layer norm over the last dim of `x` with `weight`, `bias` `[d]`; differentiable
/// in all three.
pub fn layer_norm(x: &Tensor, weight: &Tensor, bias: &Tensor, eps: f64) -> Result<Tensor> {
    x.contiguous()?.apply_op3(
        &weight.contiguous()?,
        &bias.contiguous()?,
        LayerNormOp { eps },
    )
}

// ---- softmax over the last dim -------------------------------------------

/// Softmax over the last dim (max-subtracted); backward
/// `dx = y · (dy - Σ dy·y)` in one pass (`SoftmaxBwd`).
struct SoftmaxOp;

fn softmax_fwd<T: WithDType + Float>(x: &CpuStorage, lx: &Layout) -> Result<(CpuStorage, Shape)> {
    let d = last_dim(lx)?;
    let x = contiguous::<T>(x, lx)?;
    let mut out = vec![T::zero(); x.len()];
    for (xr, yr) in x.chunks_exact(d).zip(out.chunks_exact_mut(d)) {
        let mx = xr.iter().fold(T::neg_infinity(), |m, &v| Float::max(m, v));
        let mut z = T::zero();
        for i in 0..d {
            yr[i] = (xr[i] - mx).exp();
            z += yr[i];
        }
        let inv = T::one() / z;
        for v in yr.iter_mut() {
            *v *= inv;
        }
    }
    Ok((T::to_cpu_storage_owned(out), lx.shape().clone()))
}

impl CustomOp1 for SoftmaxOp {
    fn name(&self) -> &'static str {
        "fused-softmax-last-dim"
    }

    fn cpu_fwd(&self, x: &CpuStorage, lx: &Layout) -> Result<(CpuStorage, Shape)> {
        by_dtype!(x, softmax_fwd(x, lx))
    }

    fn bwd(&self, _x: &Tensor, res: &Tensor, grad: &Tensor) -> Result<Option<Tensor>> {
        Ok(Some(
            res.apply_op2_no_bwd(&grad.contiguous()?, &SoftmaxBwd)?,
        ))
    }
}

struct SoftmaxBwd;

fn softmax_bwd<T: WithDType + Float>(
    y: &CpuStorage,
    ly: &Layout,
    g: &CpuStorage,
    lg: &Layout,
) -> Result<(CpuStorage, Shape)> {
    let d = last_dim(ly)?;
    let (y, g) = (contiguous::<T>(y, ly)?, contiguous::<T>(g, lg)?);
    let mut out = vec![T::zero(); y.len()];
    for ((yr, gr), dr) in y
        .chunks_exact(d)
        .zip(g.chunks_exact(d))
        .zip(out.chunks_exact_mut(d))
    {
        let s = (0..d).fold(T::zero(), |s, i| s + yr[i] * gr[i]);
        for i in 0..d {
            dr[i] = yr[i] * (gr[i] - s);
        }
    }
    Ok((T::to_cpu_storage_owned(out), ly.shape().clone()))
}

impl CustomOp2 for SoftmaxBwd {
    fn name(&self) -> &'static str {
        "fused-softmax-bwd"
    }

    fn cpu_fwd(
        &self,
        y: &CpuStorage,
        ly: &Layout,
        g: &CpuStorage,
        lg: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        by_dtype!(y, softmax_bwd(y, ly, g, lg))
    }
}

/// Softmax over the last dim, with a backward (candle's `softmax_last_dim` has none).
pub fn softmax_last_dim(x: &Tensor) -> Result<Tensor> {
    x.contiguous()?.apply_op1(SoftmaxOp)
}

// ---- bias add --------------------------------------------------------------

/// `x + b` with `b` `[d]` broadcast over every row of `x` `[..., d]`. Backward:
/// dx = dy (no copy), db = Σ_rows dy in one contiguous pass (`ColumnSum`): candle's
/// broadcast backward reduces with a slow strided, single-threaded sum.
struct AddBiasOp;

fn add_bias_fwd<T: WithDType + Float>(
    x: &CpuStorage,
    lx: &Layout,
    b: &CpuStorage,
    lb: &Layout,
) -> Result<(CpuStorage, Shape)> {
    let d = last_dim(lx)?;
    let (x, b) = (contiguous::<T>(x, lx)?, contiguous::<T>(b, lb)?);
    if b.len() != d {
        candle_core::bail!("add_bias: bias has {} elements, rows have {d}", b.len());
    }
    let mut out = x.to_vec();
    for r in out.chunks_exact_mut(d) {
        for (v, &bi) in r.iter_mut().zip(b) {
            *v += bi;
        }
    }
    Ok((T::to_cpu_storage_owned(out), lx.shape().clone()))
}

impl CustomOp2 for AddBiasOp {
    fn name(&self) -> &'static str {
        "fused-add-bias"
    }

    fn cpu_fwd(
        &self,
        x: &CpuStorage,
        lx: &Layout,
        b: &CpuStorage,
        lb: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        by_dtype!(x, add_bias_fwd(x, lx, b, lb))
    }

    fn bwd(
        &self,
        _x: &Tensor,
        b: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>)> {
        let db = grad
            .contiguous()?
            .apply_op1_no_bwd(&ColumnSum)?
            .reshape(b.shape())?;
        Ok((Some(grad.clone()), Some(db)))
    }
}

/// `[..., d]` → `[d]`: the sum over every row.
struct ColumnSum;

fn column_sum<T: WithDType + Float>(x: &CpuStorage, lx: &Layout) -> Result<(CpuStorage, Shape)> {
    let d = last_dim(lx)?;
    let x = contiguous::<T>(x, lx)?;
    let mut out = vec![T::zero(); d];
    for r in x.chunks_exact(d) {
        for (o, &v) in out.iter_mut().zip(r) {
            *o += v;
        }
    }
    Ok((T::to_cpu_storage_owned(out), Shape::from(d)))
}

impl CustomOp1 for ColumnSum {
    fn name(&self) -> &'static str {
        "fused-column-sum"
    }

    fn cpu_fwd(&self, x: &CpuStorage, lx: &Layout) -> Result<(CpuStorage, Shape)> {
        by_dtype!(x, column_sum(x, lx))
    }
}

/// `x + bias` over the last dim; differentiable in both.
pub fn add_bias(x: &Tensor, bias: &Tensor) -> Result<Tensor> {
    x.contiguous()?.apply_op2(&bias.contiguous()?, AddBiasOp)
}

// ---- bias add + relu -------------------------------------------------------

/// `relu(x + b)`: candle's relu backward is four full-size ops (zeros, compare,
/// cast, multiply) plus the broadcast-bias reduction; here it is one masked pass
/// (`ReluBwd`, from the output) and one column sum.
struct AddBiasReluOp;

fn add_bias_relu_fwd<T: WithDType + Float>(
    x: &CpuStorage,
    lx: &Layout,
    b: &CpuStorage,
    lb: &Layout,
) -> Result<(CpuStorage, Shape)> {
    let (mut out, shape) = add_bias_fwd::<T>(x, lx, b, lb)?;
    if let Ok(v) = out_slice_mut::<T>(&mut out) {
        for e in v.iter_mut() {
            *e = Float::max(*e, T::zero());
        }
    }
    Ok((out, shape))
}

fn out_slice_mut<T: WithDType>(s: &mut CpuStorage) -> Result<&mut [T]> {
    // Only used on storages this module just built from a Vec<T>.
    match s {
        CpuStorage::F32(v) if T::DTYPE == candle_core::DType::F32 => {
            // SAFETY: T is f32 here (checked through DTYPE).
            Ok(unsafe { std::slice::from_raw_parts_mut(v.as_mut_ptr() as *mut T, v.len()) })
        }
        CpuStorage::F64(v) if T::DTYPE == candle_core::DType::F64 => {
            // SAFETY: T is f64 here (checked through DTYPE).
            Ok(unsafe { std::slice::from_raw_parts_mut(v.as_mut_ptr() as *mut T, v.len()) })
        }
        _ => candle_core::bail!("fused op: storage dtype mismatch"),
    }
}

impl CustomOp2 for AddBiasReluOp {
    fn name(&self) -> &'static str {
        "fused-add-bias-relu"
    }

    fn cpu_fwd(
        &self,
        x: &CpuStorage,
        lx: &Layout,
        b: &CpuStorage,
        lb: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        by_dtype!(x, add_bias_relu_fwd(x, lx, b, lb))
    }

    fn bwd(
        &self,
        _x: &Tensor,
        b: &Tensor,
        res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>)> {
        let dx = res.apply_op2_no_bwd(&grad.contiguous()?, &ReluBwd)?;
        let db = dx.apply_op1_no_bwd(&ColumnSum)?.reshape(b.shape())?;
        Ok((Some(dx), Some(db)))
    }
}

/// (y = relu output, dy) → dy where y > 0, else 0.
struct ReluBwd;

fn relu_bwd<T: WithDType + Float>(
    y: &CpuStorage,
    ly: &Layout,
    g: &CpuStorage,
    lg: &Layout,
) -> Result<(CpuStorage, Shape)> {
    let (y, g) = (contiguous::<T>(y, ly)?, contiguous::<T>(g, lg)?);
    let out: Vec<T> = y
        .iter()
        .zip(g)
        .map(|(&y, &g)| if y > T::zero() { g } else { T::zero() })
        .collect();
    Ok((T::to_cpu_storage_owned(out), ly.shape().clone()))
}

impl CustomOp2 for ReluBwd {
    fn name(&self) -> &'static str {
        "fused-relu-bwd"
    }

    fn cpu_fwd(
        &self,
        y: &CpuStorage,
        ly: &Layout,
        g: &CpuStorage,
        lg: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        by_dtype!(y, relu_bwd(y, ly, g, lg))
    }
}

/// `relu(x + bias)` over the last dim; differentiable in both. The gradient at
/// exactly 0 is 0 (PyTorch's choice; candle's relu passes it), a measure-zero
/// difference.
pub fn add_bias_relu(x: &Tensor, bias: &Tensor) -> Result<Tensor> {
    x.contiguous()?
        .apply_op2(&bias.contiguous()?, AddBiasReluOp)
}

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

struct AttnDims {
    b: usize,
    n: usize,
    d: usize,
    h: usize,
    dh: usize,
}

fn attn_dims(l: &Layout, heads: usize) -> Result<AttnDims> {
    let (b, n, d3) = l.shape().dims3()?;
    if heads == 0 || !d3.is_multiple_of(3 * heads) {
        candle_core::bail!("attention: last dim {d3} is not 3 · heads({heads}) · dh");
    }
    let d = d3 / 3;
    Ok(AttnDims {
        b,
        n,
        d,
        h: heads,
        dh: d / heads,
    })
}

/// Probabilities of one (sample, head): `p[t·n + u]`.
fn attn_probs<T: WithDType + Float>(x: &[T], a: &AttnDims, head: usize, scale: T, p: &mut [T]) {
    let (n, d, dh) = (a.n, a.d, a.dh);
    let q0 = head * dh;
    let k0 = d + head * dh;
    for t in 0..n {
        let q = &x[t * 3 * d + q0..t * 3 * d + q0 + dh];
        let row = &mut p[t * n..(t + 1) * n];
        let mut mx = T::neg_infinity();
        for (u, r) in row.iter_mut().enumerate() {
            let k = &x[u * 3 * d + k0..u * 3 * d + k0 + dh];
            let s = q.iter().zip(k).fold(T::zero(), |s, (&a, &b)| s + a * b) * scale;
            *r = s;
            mx = Float::max(mx, s);
        }
        let mut z = T::zero();
        for r in row.iter_mut() {
            *r = (*r - mx).exp();
            z += *r;
        }
        let inv = T::one() / z;
        for r in row.iter_mut() {
            *r *= inv;
        }
    }
}

fn attn_fwd<T: WithDType + Float>(
    x: &CpuStorage,
    lx: &Layout,
    heads: usize,
) -> Result<(CpuStorage, Shape)> {
    let a = attn_dims(lx, heads)?;
    let x = contiguous::<T>(x, lx)?;
    let (n, d, dh) = (a.n, a.d, a.dh);
    let scale = T::from(1.0 / (dh as f64).sqrt()).unwrap();
    let mut out = vec![T::zero(); a.b * n * d];
    let mut p = vec![T::zero(); n * n];
    for (xs, os) in x.chunks_exact(n * 3 * d).zip(out.chunks_exact_mut(n * d)) {
        for head in 0..a.h {
            attn_probs(xs, &a, head, scale, &mut p);
            let v0 = 2 * d + head * dh;
            for t in 0..n {
                let o = &mut os[t * d + head * dh..t * d + head * dh + dh];
                for u in 0..n {
                    let w = p[t * n + u];
                    let v = &xs[u * 3 * d + v0..u * 3 * d + v0 + dh];
                    for (oc, &vc) in o.iter_mut().zip(v) {
                        *oc += w * vc;
                    }
                }
            }
        }
    }
    Ok((T::to_cpu_storage_owned(out), Shape::from((a.b, n, d))))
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
    let a = attn_dims(lx, heads)?;
    let (x, g) = (contiguous::<T>(x, lx)?, contiguous::<T>(g, lg)?);
    let (n, d, dh) = (a.n, a.d, a.dh);
    let scale = T::from(1.0 / (dh as f64).sqrt()).unwrap();
    let mut out = vec![T::zero(); x.len()];
    let mut p = vec![T::zero(); n * n];
    let mut ds = vec![T::zero(); n * n];
    for ((xs, gs), dxs) in x
        .chunks_exact(n * 3 * d)
        .zip(g.chunks_exact(n * d))
        .zip(out.chunks_exact_mut(n * 3 * d))
    {
        for head in 0..a.h {
            attn_probs(xs, &a, head, scale, &mut p);
            let (q0, k0, v0) = (head * dh, d + head * dh, 2 * d + head * dh);
            let c0 = head * dh;
            // dp = dctx vᵀ; dv = pᵀ dctx; ds = p ⊙ (dp - Σ_u p dp).
            for t in 0..n {
                let gt = &gs[t * d + c0..t * d + c0 + dh];
                let mut dot = T::zero();
                for u in 0..n {
                    let v = &xs[u * 3 * d + v0..u * 3 * d + v0 + dh];
                    let dp = gt.iter().zip(v).fold(T::zero(), |s, (&a, &b)| s + a * b);
                    let w = p[t * n + u];
                    ds[t * n + u] = dp;
                    dot += w * dp;
                    let dv = &mut dxs[u * 3 * d + v0..u * 3 * d + v0 + dh];
                    for (o, &gc) in dv.iter_mut().zip(gt) {
                        *o += w * gc;
                    }
                }
                for u in 0..n {
                    ds[t * n + u] = p[t * n + u] * (ds[t * n + u] - dot) * scale;
                }
            }
            // dq = ds k; dk = dsᵀ q (the scale is already in ds).
            for t in 0..n {
                for u in 0..n {
                    let w = ds[t * n + u];
                    for c in 0..dh {
                        let kc = xs[u * 3 * d + k0 + c];
                        let qc = xs[t * 3 * d + q0 + c];
                        dxs[t * 3 * d + q0 + c] += w * kc;
                        dxs[u * 3 * d + k0 + c] += w * qc;
                    }
                }
            }
        }
    }
    Ok((T::to_cpu_storage_owned(out), lx.shape().clone()))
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

// ---- convolution as im2col + matmul ---------------------------------------

/// `[N, C, H, W]` (any strides) → columns `[N·OH·OW, C·K·K]` (rows n, oh, ow;
/// columns c, kh, kw: the order of a `[O, C, K, K]` weight), no padding.
struct Im2Col {
    k: usize,
    stride: usize,
}

impl Im2Col {
    fn out_hw(&self, h: usize, w: usize) -> (usize, usize) {
        (
            (h - self.k) / self.stride + 1,
            (w - self.k) / self.stride + 1,
        )
    }
}

fn im2col<T: WithDType + Float>(
    x: &CpuStorage,
    lx: &Layout,
    op: &Im2Col,
) -> Result<(CpuStorage, Shape)> {
    let (n, c, h, w) = lx.shape().dims4()?;
    if h < op.k || w < op.k {
        candle_core::bail!("conv: input {h}x{w} smaller than kernel {}", op.k);
    }
    let (oh, ow) = op.out_hw(h, w);
    let x = x.as_slice::<T>()?;
    let st = lx.stride();
    let o0 = lx.start_offset();
    let (k, s) = (op.k, op.stride);
    let cols = c * k * k;
    let mut out = vec![T::zero(); n * oh * ow * cols];
    let mut r = 0;
    for ni in 0..n {
        for y in 0..oh {
            for xo in 0..ow {
                let row = &mut out[r * cols..(r + 1) * cols];
                let mut j = 0;
                for ci in 0..c {
                    let base = o0 + ni * st[0] + ci * st[1];
                    for kh in 0..k {
                        let b = base + (y * s + kh) * st[2] + xo * s * st[3];
                        for kw in 0..k {
                            row[j] = x[b + kw * st[3]];
                            j += 1;
                        }
                    }
                }
                r += 1;
            }
        }
    }
    Ok((
        T::to_cpu_storage_owned(out),
        Shape::from((n * oh * ow, cols)),
    ))
}

impl CustomOp1 for Im2Col {
    fn name(&self) -> &'static str {
        "fused-im2col"
    }

    fn cpu_fwd(&self, x: &CpuStorage, lx: &Layout) -> Result<(CpuStorage, Shape)> {
        by_dtype!(x, im2col(x, lx, self))
    }
}

/// The adjoint of [`Im2Col`]: columns `[N·OH·OW, C·K·K]` → `[N, C, H, W]`
/// (contiguous), overlapping windows summed.
struct Col2Im {
    k: usize,
    stride: usize,
    n: usize,
    c: usize,
    h: usize,
    w: usize,
}

fn col2im<T: WithDType + Float>(
    g: &CpuStorage,
    lg: &Layout,
    op: &Col2Im,
) -> Result<(CpuStorage, Shape)> {
    let g = contiguous::<T>(g, lg)?;
    let (k, s, c, h, w) = (op.k, op.stride, op.c, op.h, op.w);
    let (oh, ow) = ((h - k) / s + 1, (w - k) / s + 1);
    let cols = c * k * k;
    if g.len() != op.n * oh * ow * cols {
        candle_core::bail!("col2im: gradient has the wrong size");
    }
    let mut out = vec![T::zero(); op.n * c * h * w];
    let mut r = 0;
    for ni in 0..op.n {
        for y in 0..oh {
            for xo in 0..ow {
                let row = &g[r * cols..(r + 1) * cols];
                let mut j = 0;
                for ci in 0..c {
                    let base = (ni * c + ci) * h * w;
                    for kh in 0..k {
                        let b = base + (y * s + kh) * w + xo * s;
                        for kw in 0..k {
                            out[b + kw] += row[j];
                            j += 1;
                        }
                    }
                }
                r += 1;
            }
        }
    }
    Ok((T::to_cpu_storage_owned(out), Shape::from((op.n, c, h, w))))
}

impl CustomOp1 for Col2Im {
    fn name(&self) -> &'static str {
        "fused-col2im"
    }

    fn cpu_fwd(&self, g: &CpuStorage, lg: &Layout) -> Result<(CpuStorage, Shape)> {
        by_dtype!(g, col2im(g, lg, self))
    }
}

/// Attaches the convolution's backward to `y = cols · Wᵀ` computed without a graph:
/// forward copies `y`; backward gives dW = dyᵀ · cols and, only when asked,
/// dx = col2im(dy · W). candle's matmul backward would always form the (large,
/// useless for the image) column gradient.
struct ConvGrad {
    cols: Tensor,
    input_grad: bool,
    k: usize,
    stride: usize,
}

fn copy_out<T: WithDType>(y: &CpuStorage, ly: &Layout) -> Result<(CpuStorage, Shape)> {
    Ok((
        T::to_cpu_storage_owned(contiguous::<T>(y, ly)?.to_vec()),
        ly.shape().clone(),
    ))
}

impl CustomOp3 for ConvGrad {
    fn name(&self) -> &'static str {
        "fused-conv-grad"
    }

    fn cpu_fwd(
        &self,
        y: &CpuStorage,
        ly: &Layout,
        _x: &CpuStorage,
        _lx: &Layout,
        _w: &CpuStorage,
        _lw: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        match y {
            CpuStorage::F32(_) => copy_out::<f32>(y, ly),
            CpuStorage::F64(_) => copy_out::<f64>(y, ly),
            _ => candle_core::bail!("fused op: only f32 and f64 are supported"),
        }
    }

    fn bwd(
        &self,
        _y: &Tensor,
        x: &Tensor,
        w: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let o = w.dim(0)?;
        let wf = w.reshape((o, ()))?;
        let g = grad.contiguous()?;
        let dw = g.t()?.matmul(&self.cols)?.reshape(w.shape())?;
        let dx = if self.input_grad {
            let (n, c, h, wd) = x.dims4()?;
            let op = Col2Im {
                k: self.k,
                stride: self.stride,
                n,
                c,
                h,
                w: wd,
            };
            Some(g.matmul(&wf)?.apply_op1_no_bwd(&op)?)
        } else {
            None
        };
        Ok((None, dx, Some(dw)))
    }
}

/// `relu(conv2d(x, w, stride) + b)` (no padding, square kernel `w` `[O, C, K, K]`)
/// as im2col + one matmul. Returns `[N, O, OH, OW]` as a strided view of an NHWC
/// buffer (the next call reads it without a copy). `input_grad: false` skips dx
/// (the image). Measured: candle's conv backward (a naive transposed convolution,
/// computed for the image too) dominated the visual update (STACK.md).
pub fn conv2d_relu(
    x: &Tensor,
    w: &Tensor,
    b: &Tensor,
    stride: usize,
    input_grad: bool,
) -> Result<Tensor> {
    let (o, c, k, k2) = w.dims4()?;
    let (n, xc, h, wd) = x.dims4()?;
    if k != k2 || c != xc {
        candle_core::bail!("conv2d_relu: weight {:?} vs input {:?}", w.dims(), x.dims());
    }
    let im = Im2Col { k, stride };
    let (oh, ow) = im.out_hw(h, wd);
    let cols = x.detach().apply_op1_no_bwd(&im)?;
    let wf = w.detach().reshape((o, ()))?;
    let y = cols.matmul(&wf.t()?)?;
    let y = y.apply_op3(
        x,
        w,
        ConvGrad {
            cols,
            input_grad,
            k,
            stride,
        },
    )?;
    add_bias_relu(&y, b)?
        .reshape((n, oh, ow, o))?
        .permute((0, 3, 1, 2))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::nn::grad::max_fd_error;
    use candle_core::{DType, Device, Var, D};

    fn rand(seed: u64, shape: &[usize], dtype: DType) -> Result<Tensor> {
        use rand::{Rng, SeedableRng};
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        let n: usize = shape.iter().product();
        let v: Vec<f64> = (0..n).map(|_| rng.random::<f64>() * 4.0 - 2.0).collect();
        Tensor::from_vec(v, shape, &Device::Cpu)?.to_dtype(dtype)
    }

    fn max_diff(a: &Tensor, b: &Tensor) -> Result<f64> {
        (a - b)?
            .abs()?
            .flatten_all()?
            .max(0)?
            .to_dtype(DType::F64)?
            .to_scalar::<f64>()
    }

    fn composed_layer_norm(x: &Tensor, w: &Tensor, b: &Tensor, eps: f64) -> Result<Tensor> {
        let mean = x.mean_keepdim(D::Minus1)?;
        let xc = x.broadcast_sub(&mean)?;
        let var = xc.sqr()?.mean_keepdim(D::Minus1)?;
        xc.broadcast_div(&var.affine(1.0, eps)?.sqrt()?)?
            .broadcast_mul(w)?
            .broadcast_add(b)
    }

    #[test]
    fn layer_norm_equals_composed_values_and_gradients() -> Result<()> {
        let x = Var::from_tensor(&rand(0, &[3, 5, 8], DType::F32)?)?;
        let w = Var::from_tensor(&rand(1, &[8], DType::F32)?)?;
        let b = Var::from_tensor(&rand(2, &[8], DType::F32)?)?;
        let c = rand(3, &[3, 5, 8], DType::F32)?;
        let fused = layer_norm(&x, &w, &b, 1e-5)?;
        let composed = composed_layer_norm(&x, &w, &b, 1e-5)?;
        assert!(max_diff(&fused, &composed)? < 1e-5);
        let gf = (fused * &c)?.sum_all()?.backward()?;
        let gc = (composed * &c)?.sum_all()?.backward()?;
        for v in [&x, &w, &b] {
            let e = max_diff(gf.get(v).unwrap(), gc.get(v).unwrap())?;
            assert!(e < 1e-4, "gradient differs by {e}");
        }
        Ok(())
    }

    #[test]
    fn layer_norm_gradients_match_finite_differences() -> Result<()> {
        let x = Var::from_tensor(&rand(4, &[2, 3, 5], DType::F64)?)?;
        let w = Var::from_tensor(&rand(5, &[5], DType::F64)?)?;
        let b = Var::from_tensor(&rand(6, &[5], DType::F64)?)?;
        let c = rand(7, &[2, 3, 5], DType::F64)?;
        let loss = || (layer_norm(&x, &w, &b, 1e-5)? * &c)?.sum_all();
        for (name, v) in [("x", &x), ("w", &w), ("b", &b)] {
            let e = max_fd_error(v, &loss, 1e-5)?;
            assert!(e < 1e-7, "{name}: {e}");
        }
        Ok(())
    }

    #[test]
    fn softmax_equals_candle_and_gradients_match_finite_differences() -> Result<()> {
        let x = Var::from_tensor(&rand(8, &[4, 3, 7], DType::F64)?)?;
        let c = rand(9, &[4, 3, 7], DType::F64)?;
        let fused = softmax_last_dim(&x)?;
        let composed = candle_nn::ops::softmax(&x, D::Minus1)?;
        assert!(max_diff(&fused, &composed)? < 1e-12);
        let gf = (&fused * &c)?.sum_all()?.backward()?;
        let gc = (&composed * &c)?.sum_all()?.backward()?;
        assert!(max_diff(gf.get(&x).unwrap(), gc.get(&x).unwrap())? < 1e-12);
        let loss = || (softmax_last_dim(&x)? * &c)?.sum_all();
        let e = max_fd_error(&x, &loss, 1e-5)?;
        assert!(e < 1e-7, "{e}");
        // Large inputs do not overflow (max subtraction).
        let big = (rand(10, &[2, 5], DType::F32)? * 1e4)?;
        let y = softmax_last_dim(&big)?;
        let s = y.sum(D::Minus1)?.to_vec1::<f32>()?;
        assert!(s.iter().all(|v| (v - 1.0).abs() < 1e-5), "{s:?}");
        Ok(())
    }

    #[test]
    fn add_bias_equals_broadcast_add_and_gradients_match() -> Result<()> {
        let x = Var::from_tensor(&rand(11, &[3, 4, 6], DType::F64)?)?;
        let b = Var::from_tensor(&rand(12, &[6], DType::F64)?)?;
        let c = rand(13, &[3, 4, 6], DType::F64)?;
        let fused = add_bias(&x, &b)?;
        assert_eq!(max_diff(&fused, &x.broadcast_add(&b)?)?, 0.0);
        let loss = || (add_bias(&x, &b)? * &c)?.sum_all();
        for (name, v) in [("x", &x), ("b", &b)] {
            let e = max_fd_error(v, &loss, 1e-5)?;
            assert!(e < 1e-8, "{name}: {e}");
        }
        Ok(())
    }

    /// The composed candle version of `self_attention` (what attention.rs did).
    fn composed_attention(qkv: &Tensor, h: usize) -> Result<Tensor> {
        let (b, n, d3) = qkv.dims3()?;
        let (d, dh) = (d3 / 3, d3 / 3 / h);
        let qkv = qkv
            .reshape((b, n, 3, h, dh))?
            .permute((2, 0, 3, 1, 4))?
            .contiguous()?;
        let q = qkv.get(0)?.affine(1.0 / (dh as f64).sqrt(), 0.0)?;
        let k_t = qkv.get(1)?.t()?.contiguous()?;
        let attn = candle_nn::ops::softmax(&q.matmul(&k_t)?, D::Minus1)?;
        attn.matmul(&qkv.get(2)?)?
            .transpose(1, 2)?
            .contiguous()?
            .reshape((b, n, d))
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

    #[test]
    fn conv_equals_candle_conv_values_and_gradients() -> Result<()> {
        let x = Var::from_tensor(&rand(21, &[2, 3, 11, 9], DType::F64)?)?;
        let w = Var::from_tensor(&rand(22, &[4, 3, 3, 3], DType::F64)?)?;
        let b = Var::from_tensor(&rand(23, &[4], DType::F64)?)?;
        let w2 = Var::from_tensor(&rand(24, &[5, 4, 2, 2], DType::F64)?)?;
        let b2 = Var::from_tensor(&rand(25, &[5], DType::F64)?)?;
        // Two layers: the second reads the first's strided NHWC view.
        let fused = |x: &Tensor| -> Result<Tensor> {
            let y = conv2d_relu(x, &w, &b, 2, true)?;
            conv2d_relu(&y, &w2, &b2, 1, true)
        };
        let composed = |x: &Tensor| -> Result<Tensor> {
            let y = x
                .conv2d(&w, 0, 2, 1, 1)?
                .broadcast_add(&b.reshape((1, 4, 1, 1))?)?;
            y.relu()?
                .conv2d(&w2, 0, 1, 1, 1)?
                .broadcast_add(&b2.reshape((1, 5, 1, 1))?)?
                .relu()
        };
        let yf = fused(&x)?;
        let yc = composed(&x)?;
        assert_eq!(yf.dims(), yc.dims());
        assert!(max_diff(&yf, &yc)? < 1e-12);
        let c = rand(26, yc.dims(), DType::F64)?;
        let gf = (&yf * &c)?.sum_all()?.backward()?;
        let gc = (&yc * &c)?.sum_all()?.backward()?;
        for v in [&x, &w, &b, &w2, &b2] {
            let e = max_diff(gf.get(v).unwrap(), gc.get(v).unwrap())?;
            assert!(e < 1e-10, "gradient differs by {e}");
        }
        let loss = || (fused(&x)? * &c)?.sum_all();
        for (name, v) in [("x", &x), ("w", &w), ("w2", &w2), ("b2", &b2)] {
            let e = max_fd_error(v, &loss, 1e-6)?;
            assert!(e < 1e-6, "{name}: {e}");
        }
        // Without the input gradient, no gradient for x (and the rest unchanged).
        let g = (conv2d_relu(&x, &w, &b, 2, false)?.sum_all()?).backward()?;
        assert!(g.get(&x).is_none());
        assert!(g.get(&w).is_some());
        Ok(())
    }

    #[test]
    fn add_bias_relu_equals_composed_and_gradients_match() -> Result<()> {
        let x = Var::from_tensor(&rand(27, &[3, 4, 6], DType::F64)?)?;
        let b = Var::from_tensor(&rand(28, &[6], DType::F64)?)?;
        let c = rand(29, &[3, 4, 6], DType::F64)?;
        let fused = add_bias_relu(&x, &b)?;
        let composed = x.broadcast_add(&b)?.relu()?;
        assert_eq!(max_diff(&fused, &composed)?, 0.0);
        let gf = (&fused * &c)?.sum_all()?.backward()?;
        let gc = (&composed * &c)?.sum_all()?.backward()?;
        for v in [&x, &b] {
            assert!(max_diff(gf.get(v).unwrap(), gc.get(v).unwrap())? < 1e-12);
        }
        let loss = || (add_bias_relu(&x, &b)? * &c)?.sum_all();
        for (name, v) in [("x", &x), ("b", &b)] {
            let e = max_fd_error(v, &loss, 1e-6)?;
            assert!(e < 1e-6, "{name}: {e}");
        }
        Ok(())
    }

    #[test]
    fn non_contiguous_inputs_are_accepted() -> Result<()> {
        let x = rand(14, &[4, 6], DType::F32)?.t()?; // [6, 4], strided
        let w = rand(15, &[4], DType::F32)?;
        let b = rand(16, &[4], DType::F32)?;
        let want = composed_layer_norm(&x, &w, &b, 1e-5)?;
        assert!(max_diff(&layer_norm(&x, &w, &b, 1e-5)?, &want)? < 1e-5);
        let sm = candle_nn::ops::softmax(&x, D::Minus1)?;
        assert!(max_diff(&softmax_last_dim(&x)?, &sm)? < 1e-6);
        assert_eq!(max_diff(&add_bias(&x, &b)?, &x.broadcast_add(&b)?)?, 0.0);
        Ok(())
    }
}
