//! The multi-head self-attention core (softmax(QKᵀ/√d)·V per head) as one op.

use super::contiguous;
use candle_core::{CpuStorage, CustomOp1, CustomOp2, Layout, Result, Shape, Tensor, WithDType};
use num_traits::Float;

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

#[cfg(test)]
mod tests {
    use super::*;
    use crate::nn::fused::test_util::{max_diff, rand};
    use crate::nn::grad::max_fd_error;
    use candle_core::{DType, Var, D};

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
}
