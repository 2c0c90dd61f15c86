//! Layer normalisation over the last dimension, with a backward (`nn::ops::layer_norm`:
//! a fused kernel on the CPU, mean/sub/sqr/sqrt/div/mul/add elsewhere).
//!
//! candle_nn::LayerNorm::forward (contiguous input with bias) and candle_nn's
//! ops::layer_norm use a fused kernel without backward: the gradient silently vanishes.
//! This one matches PyTorch's `nn.LayerNorm(d)` (biased variance, eps inside the sqrt,
//! weight 1 / bias 0 init).

use candle_core::{Module, Result, Tensor};
use candle_nn::{Init, VarBuilder};

/// PyTorch's default `nn.LayerNorm` epsilon.
pub const LAYER_NORM_EPS: f64 = 1e-5;

/// `y = (x - mean) / sqrt(var + eps) * weight + bias` over the last dim (size `dim`).
/// Parameters `weight` `[dim]` (init 1) and `bias` `[dim]` (init 0).
#[derive(Debug, Clone)]
pub struct LayerNorm {
    weight: Tensor,
    bias: Tensor,
    eps: f64,
}

impl LayerNorm {
    pub fn new(vb: VarBuilder, dim: usize) -> Result<Self> {
        Self::with_eps(vb, dim, LAYER_NORM_EPS)
    }

    pub fn with_eps(vb: VarBuilder, dim: usize, eps: f64) -> Result<Self> {
        let weight = vb.get_with_hints(dim, "weight", Init::Const(1.0))?;
        let bias = vb.get_with_hints(dim, "bias", Init::Const(0.0))?;
        Ok(Self { weight, bias, eps })
    }
}

impl Module for LayerNorm {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        // On the CPU one fused op with a hand-written backward: the composed version
        // was ~30 ops per call forward + backward and a measured hot spot of the
        // transformer head (nn::fused).
        super::ops::layer_norm(x, &self.weight, &self.bias, self.eps)
    }
}

impl LayerNorm {
    pub fn weight(&self) -> &Tensor {
        &self.weight
    }

    pub fn bias(&self) -> &Tensor {
        &self.bias
    }

    pub fn eps(&self) -> f64 {
        self.eps
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::nn::grad::{grads_all_nonzero, max_fd_error};
    use crate::nn::init::{seeded_var_builder_with_dtype, sorted_vars};
    use candle_core::D;
    use candle_core::{DType, Device, Var};

    #[test]
    fn forward_matches_hand_computation() -> Result<()> {
        let dev = Device::Cpu;
        let (vm, vb) = seeded_var_builder_with_dtype(0, DType::F64, &dev);
        let ln = LayerNorm::new(vb, 4)?;
        let w = [0.5, -1.0, 2.0, 1.5];
        let b = [0.1, 0.2, -0.3, 0.0];
        for (name, var) in sorted_vars(&vm) {
            let v: &[f64] = if name == "weight" { &w } else { &b };
            var.set(&Tensor::new(v, &dev)?)?;
        }
        let rows = [[1.0, 2.0, 3.0, 4.0], [-2.0, 0.0, 5.0, 1.0]];
        let x = Tensor::new(&rows, &dev)?;
        let y = ln.forward(&x)?.to_vec2::<f64>()?;
        for (r, row) in rows.iter().enumerate() {
            let m = row.iter().sum::<f64>() / 4.0;
            let var = row.iter().map(|v| (v - m) * (v - m)).sum::<f64>() / 4.0;
            for i in 0..4 {
                let want = (row[i] - m) / (var + 1e-5).sqrt() * w[i] + b[i];
                assert!((y[r][i] - want).abs() < 1e-12, "{} vs {want}", y[r][i]);
            }
        }
        Ok(())
    }

    #[test]
    fn gradients_match_finite_differences() -> Result<()> {
        let dev = Device::Cpu;
        let (vm, vb) = seeded_var_builder_with_dtype(1, DType::F64, &dev);
        let ln = LayerNorm::new(vb, 5)?;
        // Non-trivial affine parameters so d/dx depends on them.
        for (i, (_, var)) in sorted_vars(&vm).into_iter().enumerate() {
            let vals: Vec<f64> = (0..5).map(|j| 0.3 + 0.4 * j as f64 - i as f64).collect();
            var.set(&Tensor::new(vals.as_slice(), &dev)?)?;
        }
        let x = Var::from_tensor(&Tensor::new(
            &[[[0.3, -1.2, 2.0, 0.7, 0.1]], [[1.5, 1.4, -0.6, 0.0, 3.3]]],
            &dev,
        )?)?;
        let c = Tensor::new(
            &[[[1.0, -2.0, 0.5, 3.0, -0.7]], [[0.2, 0.9, -1.1, 2.0, 1.3]]],
            &dev,
        )?;
        // Random projection: Σ LN(x) alone would have a trivial gradient.
        let loss = || (ln.forward(x.as_tensor())? * &c)?.sum_all();
        let ex = max_fd_error(&x, &loss, 1e-5)?;
        assert!(ex < 1e-6, "input grad error {ex}");
        for (name, var) in sorted_vars(&vm) {
            let e = max_fd_error(&var, &loss, 1e-5)?;
            assert!(e < 1e-6, "{name} grad error {e}");
        }
        let g = loss()?.backward()?;
        assert!(grads_all_nonzero(&g, &vm).is_empty());
        Ok(())
    }

    #[test]
    fn output_is_normalised_at_init() -> Result<()> {
        let (_vm, vb) = seeded_var_builder_with_dtype(0, DType::F32, &Device::Cpu);
        let ln = LayerNorm::new(vb, 8)?;
        let x = Tensor::arange(0f32, 16., &Device::Cpu)?
            .reshape((2, 8))?
            .sqr()?;
        let y = ln.forward(&x)?;
        let m = y.mean_keepdim(D::Minus1)?.flatten_all()?.to_vec1::<f32>()?;
        let v = y
            .sqr()?
            .mean_keepdim(D::Minus1)?
            .flatten_all()?
            .to_vec1::<f32>()?;
        for i in 0..2 {
            assert!(
                m[i].abs() < 1e-5 && (v[i] - 1.0).abs() < 1e-3,
                "{m:?} {v:?}"
            );
        }
        Ok(())
    }
}
