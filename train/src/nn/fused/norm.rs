//! Layer norm and softmax over the last dim, one op each way.

use super::{contiguous, last_dim};
use candle_core::{
    CpuStorage, CustomOp1, CustomOp2, CustomOp3, Layout, Result, Shape, Tensor, WithDType,
};
use num_traits::Float;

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
    let eps = T::from(eps).unwrap();
    let mut out = vec![T::zero(); x.len()];
    let mut xhat = vec![T::zero(); d];
    for (xr, yr) in x.chunks_exact(d).zip(out.chunks_exact_mut(d)) {
        ln_row(xr, w, b, eps, &mut xhat, yr);
    }
    Ok((T::to_cpu_storage_owned(out), lx.shape().clone()))
}

/// x̂ = (x - mean) / σ of one row into `xhat` (biased variance); returns 1/σ.
fn normalize_row<T: Float>(x: &[T], eps: T, xhat: &mut [T]) -> T {
    let inv_d = T::from(1.0 / x.len() as f64).unwrap();
    let mean = x.iter().fold(T::zero(), |s, &v| s + v) * inv_d;
    let var = x
        .iter()
        .fold(T::zero(), |s, &v| s + (v - mean) * (v - mean))
        * inv_d;
    let rstd = T::one() / (var + eps).sqrt();
    for (o, &v) in xhat.iter_mut().zip(x) {
        *o = (v - mean) * rstd;
    }
    rstd
}

/// One row's layer norm: x̂ into `xhat`, `y = x̂ · w + b`; returns 1/σ.
pub(super) fn ln_row<T: Float>(
    x: &[T],
    w: &[T],
    b: &[T],
    eps: T,
    xhat: &mut [T],
    y: &mut [T],
) -> T {
    let rstd = normalize_row(x, eps, xhat);
    for i in 0..x.len() {
        y[i] = xhat[i] * w[i] + b[i];
    }
    rstd
}

/// One row's backward from x̂ and 1/σ: dx into `dx`, dw and db accumulated.
pub(super) fn ln_row_bwd<T: Float>(
    dy: &[T],
    xhat: &[T],
    rstd: T,
    w: &[T],
    dw: &mut [T],
    db: &mut [T],
    dx: &mut [T],
) {
    let d = dy.len();
    let inv_d = T::from(1.0 / d as f64).unwrap();
    // dx = rstd · (gy - mean(gy) - x̂ · mean(gy · x̂)), gy = dy · w.
    let (mut s1, mut s2) = (T::zero(), T::zero());
    for i in 0..d {
        let gy = dy[i] * w[i];
        s1 = s1 + gy;
        s2 = s2 + gy * xhat[i];
        dw[i] = dw[i] + dy[i] * xhat[i];
        db[i] = db[i] + dy[i];
    }
    let (m1, m2) = (s1 * inv_d, s2 * inv_d);
    for i in 0..d {
        dx[i] = rstd * (dy[i] * w[i] - m1 - xhat[i] * m2);
    }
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
        let rstd = normalize_row(xr, eps, &mut xhat);
        ln_row_bwd(gr, &xhat, rstd, w, dw, db, dxr);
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

#[cfg(test)]
mod tests {
    use super::*;
    use crate::nn::fused::test_util::{composed, max_diff, rand};
    use crate::nn::grad::max_fd_error;
    use candle_core::{DType, Var, D};

    #[test]
    fn layer_norm_equals_composed_values_and_gradients() -> Result<()> {
        let x = Var::from_tensor(&rand(0, &[3, 5, 8], DType::F32)?)?;
        let w = Var::from_tensor(&rand(1, &[8], DType::F32)?)?;
        let b = Var::from_tensor(&rand(2, &[8], DType::F32)?)?;
        let c = rand(3, &[3, 5, 8], DType::F32)?;
        let fused = layer_norm(&x, &w, &b, 1e-5)?;
        let composed = composed(|| crate::nn::ops::layer_norm(&x, &w, &b, 1e-5))?;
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
}
