//! A GRU cell with PyTorch's `nn.GRUCell` weights and equations, split so the input
//! projection can run for all T steps in one matmul.
//!
//! candle_nn's GRU keeps its weights private and projects the input inside every `step`,
//! i.e. T small matmuls instead of one. Here a caller does
//! `let xp = cell.project_input(&x_btd)?;` once, then `cell.step(&xp.i((.., t))?, &h)?`
//! per step (recurrences with resets/per-action memories stay the caller's loop).
//!
//! PyTorch equations (gates r, z, n in that order in the 3h rows):
//!   r = σ(W_ir x + b_ir + W_hr h + b_hr)
//!   z = σ(W_iz x + b_iz + W_hz h + b_hz)
//!   n = tanh(W_in x + b_in + r ⊙ (W_hn h + b_hn))
//!   h' = (1 - z) ⊙ n + z ⊙ h

use candle_core::{Result, Tensor};
use candle_nn::VarBuilder;

use super::init::pytorch_linear_init;

/// Parameters `weight_ih` `[3h, in]`, `weight_hh` `[3h, h]`, `bias_ih` `[3h]`,
/// `bias_hh` `[3h]`, all ~ U(±1/√h) like PyTorch.
#[derive(Debug, Clone)]
pub struct GruCell {
    weight_ih: Tensor,
    weight_hh: Tensor,
    bias_ih: Tensor,
    bias_hh: Tensor,
    input_size: usize,
    hidden_size: usize,
}

impl GruCell {
    pub fn new(vb: VarBuilder, input_size: usize, hidden_size: usize) -> Result<Self> {
        let init = pytorch_linear_init(hidden_size);
        let h3 = 3 * hidden_size;
        Ok(Self {
            weight_ih: vb.get_with_hints((h3, input_size), "weight_ih", init)?,
            weight_hh: vb.get_with_hints((h3, hidden_size), "weight_hh", init)?,
            bias_ih: vb.get_with_hints(h3, "bias_ih", init)?,
            bias_hh: vb.get_with_hints(h3, "bias_hh", init)?,
            input_size,
            hidden_size,
        })
    }

    pub fn input_size(&self) -> usize {
        self.input_size
    }

    pub fn hidden_size(&self) -> usize {
        self.hidden_size
    }

    /// `W_hh` `[3h, h]` (for fused scans over the cell).
    pub fn weight_hh(&self) -> &Tensor {
        &self.weight_hh
    }

    /// `b_hh` `[3h]`.
    pub fn bias_hh(&self) -> &Tensor {
        &self.bias_hh
    }

    /// `x W_ihᵀ + b_ih` for `x` of shape `[..., in]` (any leading dims, e.g. `[B, T, in]`
    /// or `[T·B, in]`), returning `[..., 3h]`. One matmul for all leading positions.
    pub fn project_input(&self, x: &Tensor) -> Result<Tensor> {
        let dims = x.dims().to_vec();
        let in_dim = *dims.last().expect("GRU input must have rank >= 1");
        if in_dim != self.input_size {
            candle_core::bail!("GRU expects input size {}, got {in_dim}", self.input_size);
        }
        let lead: usize = dims[..dims.len() - 1].iter().product();
        let y = x.reshape((lead, in_dim))?.matmul(&self.weight_ih.t()?)?;
        let y = super::ops::add_bias(&y, &self.bias_ih)?;
        let mut out = dims;
        *out.last_mut().unwrap() = 3 * self.hidden_size;
        y.reshape(out)
    }

    /// One step from a projected input `x_proj` `[B, 3h]` and hidden state `h` `[B, h]`;
    /// returns the new hidden state `[B, h]`.
    pub fn step(&self, x_proj: &Tensor, h: &Tensor) -> Result<Tensor> {
        super::ops::gru_cell(x_proj, h, &self.weight_hh, &self.bias_hh)
    }

    /// Convenience: `step(project_input(x), h)` for `x` `[B, in]`.
    pub fn forward(&self, x: &Tensor, h: &Tensor) -> Result<Tensor> {
        self.step(&self.project_input(x)?, h)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::nn::grad::{grads_all_nonzero, max_fd_error};
    use crate::nn::init::{seeded_var_builder, seeded_var_builder_with_dtype, sorted_vars};
    use candle_core::{DType, Device, IndexOp, Var};

    fn sig(v: f64) -> f64 {
        1.0 / (1.0 + (-v).exp())
    }

    #[test]
    fn step_matches_hand_computation() -> Result<()> {
        let dev = Device::Cpu;
        let (_vm, vb) = seeded_var_builder_with_dtype(0, DType::F64, &dev);
        let (ni, nh) = (3, 2);
        let cell = GruCell::new(vb, ni, nh)?;
        let wi = cell.weight_ih.to_vec2::<f64>()?;
        let wh = cell.weight_hh.to_vec2::<f64>()?;
        let bi = cell.bias_ih.to_vec1::<f64>()?;
        let bh = cell.bias_hh.to_vec1::<f64>()?;
        let xs = [[0.5, -1.0, 2.0], [1.5, 0.2, -0.3]];
        let hs = [[0.1, -0.4], [0.9, 0.3]];
        let x = Tensor::new(&xs, &dev)?;
        let h = Tensor::new(&hs, &dev)?;
        let got = cell.forward(&x, &h)?.to_vec2::<f64>()?;
        for b in 0..2 {
            let gi = |row: usize| bi[row] + (0..ni).map(|j| wi[row][j] * xs[b][j]).sum::<f64>();
            let gh = |row: usize| bh[row] + (0..nh).map(|j| wh[row][j] * hs[b][j]).sum::<f64>();
            for k in 0..nh {
                let r = sig(gi(k) + gh(k));
                let z = sig(gi(nh + k) + gh(nh + k));
                let n = (gi(2 * nh + k) + r * gh(2 * nh + k)).tanh();
                let want = (1.0 - z) * n + z * hs[b][k];
                assert!((got[b][k] - want).abs() < 1e-12, "{} vs {want}", got[b][k]);
            }
        }
        Ok(())
    }

    #[test]
    fn projected_steps_equal_forward() -> Result<()> {
        let dev = Device::Cpu;
        let (_vm, vb) = seeded_var_builder(1, &dev);
        let cell = GruCell::new(vb, 4, 3)?;
        let (b, t) = (2, 5);
        let x = Tensor::arange(0f32, (b * t * 4) as f32, &dev)?
            .affine(0.05, -1.0)?
            .sin()?
            .reshape((b, t, 4))?;
        let xp = cell.project_input(&x)?; // [b, t, 3h] in one matmul
        assert_eq!(xp.dims(), &[b, t, 9]);
        let mut h1 = Tensor::zeros((b, 3), DType::F32, &dev)?;
        let mut h2 = h1.clone();
        for s in 0..t {
            h1 = cell.step(&xp.i((.., s))?, &h1)?;
            h2 = cell.forward(&x.i((.., s))?, &h2)?;
        }
        let d = (h1 - h2)?
            .abs()?
            .flatten_all()?
            .max(0)?
            .to_scalar::<f32>()?;
        assert!(d < 1e-6, "{d}");
        Ok(())
    }

    #[test]
    fn gradients_flow_to_all_parameters_and_match_fd() -> Result<()> {
        let dev = Device::Cpu;
        let (vm, vb) = seeded_var_builder_with_dtype(2, DType::F64, &dev);
        let cell = GruCell::new(vb, 3, 2)?;
        let x = Var::from_tensor(&Tensor::new(&[[0.3, -0.8, 1.1], [0.0, 0.4, -0.2]], &dev)?)?;
        let h0 = Var::from_tensor(&Tensor::new(&[[0.2, -0.5], [0.7, 0.1]], &dev)?)?;
        let c = Tensor::new(&[[1.0, -2.0], [0.5, 1.5]], &dev)?;
        // Two steps so the h-path through weight_hh is exercised twice.
        let loss = || {
            let h1 = cell.forward(x.as_tensor(), h0.as_tensor())?;
            let h2 = cell.forward(x.as_tensor(), &h1)?;
            (h2 * &c)?.sum_all()
        };
        let g = loss()?.backward()?;
        assert_eq!(vm.all_vars().len(), 4);
        assert!(grads_all_nonzero(&g, &vm).is_empty());
        for v in [&x, &h0] {
            assert!(max_fd_error(v, &loss, 1e-5)? < 1e-6);
        }
        for (name, v) in sorted_vars(&vm) {
            let e = max_fd_error(&v, &loss, 1e-5)?;
            assert!(e < 1e-6, "{name}: {e}");
        }
        Ok(())
    }
}
