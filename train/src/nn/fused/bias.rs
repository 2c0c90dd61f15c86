//! Bias add, and bias add + relu, over the last dim.

use super::{contiguous, last_dim};
use candle_core::{CpuStorage, CustomOp1, CustomOp2, Layout, Result, Shape, Tensor, WithDType};
use num_traits::Float;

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
    add_rows(&mut out, b);
    Ok((T::to_cpu_storage_owned(out), lx.shape().clone()))
}

/// `y[r] += bias` for every row of `y` (rows as wide as `bias`).
pub(super) fn add_rows<T: Float>(y: &mut [T], bias: &[T]) {
    for row in y.chunks_exact_mut(bias.len()) {
        for (v, &b) in row.iter_mut().zip(bias) {
            *v = *v + b;
        }
    }
}

/// `out += Σ_r g[r]` over the rows of `g` (rows as wide as `out`).
pub(super) fn column_sums<T: Float>(g: &[T], out: &mut [T]) {
    for row in g.chunks_exact(out.len()) {
        for (o, &v) in out.iter_mut().zip(row) {
            *o = *o + v;
        }
    }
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
    column_sums(x, &mut out);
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

#[cfg(test)]
mod tests {
    use super::*;
    use crate::nn::fused::test_util::{max_diff, rand};
    use crate::nn::grad::max_fd_error;
    use candle_core::{DType, Var};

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
}
