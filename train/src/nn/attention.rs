//! Multi-head self-attention and a post-norm Transformer encoder (PyTorch layout), for
//! the AAP's Order-Invariant head.
//!
//! No mask and no positional encoding, by design: the head must be permutation
//! equivariant over its action tokens (permuting the actions permutes the logits).
//! candle has no attention with backward (`ops::sdpa` and `softmax_last_dim` drop the
//! gradient), so the core `softmax(q kᵀ/√dh) v` is our fused op with a hand-written
//! backward (`nn::fused::self_attention`, checked against the composed matmul +
//! softmax version and finite differences).
//!
//! Parameter names follow `torch.nn.TransformerEncoder`: `layers.{i}.self_attn.
//! {in_proj_weight,in_proj_bias,out_proj.weight,out_proj.bias}`, `layers.{i}.linear1`,
//! `linear2`, `norm1`, `norm2`, so PyTorch state dicts map one-to-one.

use candle_core::{Module, Result, Tensor};
use candle_nn::{Init, VarBuilder};

use super::init::{xavier_uniform, Linear};
use super::norm::LayerNorm;

/// `nn.MultiheadAttention(d_model, heads, batch_first=True)` used as self-attention.
/// Input and output `[batch, tokens, d_model]`.
#[derive(Debug, Clone)]
pub struct MultiHeadSelfAttention {
    in_proj: Linear,
    out_proj: Linear,
    d_model: usize,
    heads: usize,
}

impl MultiHeadSelfAttention {
    pub fn new(vb: VarBuilder, d_model: usize, heads: usize) -> Result<Self> {
        if heads == 0 || !d_model.is_multiple_of(heads) {
            candle_core::bail!("d_model {d_model} must be divisible by heads {heads}");
        }
        // PyTorch init: xavier-uniform in-projection, zero biases, default Linear weight
        // for the out-projection.
        let w = vb.get_with_hints(
            (3 * d_model, d_model),
            "in_proj_weight",
            xavier_uniform(d_model, 3 * d_model),
        )?;
        let b = vb.get_with_hints(3 * d_model, "in_proj_bias", Init::Const(0.0))?;
        let ovb = vb.pp("out_proj");
        let ow = ovb.get_with_hints(
            (d_model, d_model),
            "weight",
            super::init::pytorch_linear_init(d_model),
        )?;
        let ob = ovb.get_with_hints(d_model, "bias", Init::Const(0.0))?;
        Ok(Self {
            in_proj: Linear::from_tensors(w, Some(b)),
            out_proj: Linear::from_tensors(ow, Some(ob)),
            d_model,
            heads,
        })
    }

    pub fn d_model(&self) -> usize {
        self.d_model
    }

    pub fn heads(&self) -> usize {
        self.heads
    }
}

impl Module for MultiHeadSelfAttention {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let (_, _, d) = x.dims3()?;
        if d != self.d_model {
            candle_core::bail!("attention expects last dim {}, got {d}", self.d_model);
        }
        // One fused op from the in-projection to the context (nn::fused: the
        // composed version was ~10 big ops and a measured hot spot).
        let ctx = super::ops::self_attention(&self.in_proj.forward(x)?, self.heads)?;
        self.out_proj.forward(&ctx)
    }
}

/// `nn.TransformerEncoderLayer(d, heads, ff, dropout=0, activation=relu,
/// norm_first=False, batch_first=True)`:
/// `x = LN1(x + SA(x)); x = LN2(x + linear2(relu(linear1(x))))`.
#[derive(Debug, Clone)]
pub struct TransformerEncoderLayer {
    self_attn: MultiHeadSelfAttention,
    linear1: Linear,
    linear2: Linear,
    norm1: LayerNorm,
    norm2: LayerNorm,
}

impl TransformerEncoderLayer {
    pub fn new(vb: VarBuilder, d_model: usize, heads: usize, ff: usize) -> Result<Self> {
        Ok(Self {
            self_attn: MultiHeadSelfAttention::new(vb.pp("self_attn"), d_model, heads)?,
            linear1: Linear::new(vb.pp("linear1"), d_model, ff)?,
            linear2: Linear::new(vb.pp("linear2"), ff, d_model)?,
            norm1: LayerNorm::new(vb.pp("norm1"), d_model)?,
            norm2: LayerNorm::new(vb.pp("norm2"), d_model)?,
        })
    }
}

impl TransformerEncoderLayer {
    /// The parameters as one flat tensor in `fused::encoder_layer`'s order
    /// (a differentiable `cat`: gradients reach each tensor).
    fn flat_params(&self) -> Result<Tensor> {
        let bias = |l: &Linear| -> Result<Tensor> {
            l.bias()
                .cloned()
                .ok_or_else(|| candle_core::Error::msg("encoder layer: linear without bias"))
        };
        let (a, l1, l2) = (&self.self_attn, &self.linear1, &self.linear2);
        let parts = [
            a.in_proj.weight().flatten_all()?,
            bias(&a.in_proj)?,
            a.out_proj.weight().flatten_all()?,
            bias(&a.out_proj)?,
            l1.weight().flatten_all()?,
            bias(l1)?,
            l2.weight().flatten_all()?,
            bias(l2)?,
            self.norm1.weight().clone(),
            self.norm1.bias().clone(),
            self.norm2.weight().clone(),
            self.norm2.bias().clone(),
        ];
        Tensor::cat(&parts, 0)
    }

    /// The same layer from candle ops and the smaller fused ops (the
    /// reference `forward` is tested against).
    pub fn forward_composed(&self, x: &Tensor) -> Result<Tensor> {
        let x = self.norm1.forward(&(x + self.self_attn.forward(x)?)?)?;
        let ff = self.linear2.forward(&self.linear1.forward_relu(&x)?)?;
        self.norm2.forward(&(x + ff)?)
    }
}

impl Module for TransformerEncoderLayer {
    /// One fused op for the whole layer (`nn::fused::encoder_layer`: the
    /// composed layer's gradient bookkeeping was a third of an AAP update).
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let ff = self.linear1.weight().dim(0)?;
        super::ops::encoder_layer(
            x,
            &self.flat_params()?,
            self.self_attn.heads,
            ff,
            self.norm1.eps(),
        )
    }
}

/// A stack of [`TransformerEncoderLayer`]s (no final norm, like PyTorch's default
/// `norm=None`). Input/output `[batch, tokens, d_model]`.
#[derive(Debug, Clone)]
pub struct TransformerEncoder {
    pub layers: Vec<TransformerEncoderLayer>,
}

impl TransformerEncoder {
    pub fn new(
        vb: VarBuilder,
        layers: usize,
        d_model: usize,
        heads: usize,
        ff: usize,
    ) -> Result<Self> {
        let lvb = vb.pp("layers");
        let layers = (0..layers)
            .map(|i| TransformerEncoderLayer::new(lvb.pp(i.to_string()), d_model, heads, ff))
            .collect::<Result<Vec<_>>>()?;
        Ok(Self { layers })
    }
}

impl Module for TransformerEncoder {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let mut x = x.clone();
        for l in &self.layers {
            x = l.forward(&x)?;
        }
        Ok(x)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::nn::grad::grads_all_nonzero;
    use crate::nn::init::seeded_var_builder;
    use candle_core::{DType, Device};

    fn rand_input(seed: u64, shape: (usize, usize, usize)) -> Result<Tensor> {
        use rand::{Rng, SeedableRng};
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        let n = shape.0 * shape.1 * shape.2;
        let v: Vec<f32> = (0..n).map(|_| rng.random::<f32>() * 2.0 - 1.0).collect();
        Tensor::from_vec(v, shape, &Device::Cpu)
    }

    fn max_abs_diff(a: &Tensor, b: &Tensor) -> Result<f32> {
        (a - b)?.abs()?.flatten_all()?.max(0)?.to_scalar::<f32>()
    }

    fn assert_equivariant(m: &dyn Module, x: &Tensor) -> Result<()> {
        let perm = Tensor::new(&[3u32, 0, 4, 1, 2], &Device::Cpu)?;
        let y = m.forward(x)?;
        let y_of_perm = m.forward(&x.index_select(&perm, 1)?)?;
        let perm_of_y = y.index_select(&perm, 1)?;
        let err = max_abs_diff(&y_of_perm, &perm_of_y)?;
        assert!(err < 1e-5, "not permutation equivariant: {err}");
        // And the test can fail: the output is not permutation *invariant*.
        assert!(max_abs_diff(&y_of_perm, &y)? > 1e-3);
        Ok(())
    }

    #[test]
    fn attention_matches_single_head_hand_computation() -> Result<()> {
        let dev = Device::Cpu;
        let (_vm, vb) = seeded_var_builder(0, &dev);
        let att = MultiHeadSelfAttention::new(vb, 4, 2)?;
        let x = rand_input(1, (1, 3, 4))?;
        let y = att.forward(&x)?.get(0)?.to_vec2::<f32>()?;
        // Reference: per head, softmax(q kᵀ/√dh) v with plain loops.
        let w = att.in_proj.weight().to_vec2::<f32>()?;
        let bi = att.in_proj.bias().unwrap().to_vec1::<f32>()?;
        let xs = x.get(0)?.to_vec2::<f32>()?;
        let proj = |row: usize, t: usize| -> f32 {
            bi[row] + (0..4).map(|j| w[row][j] * xs[t][j]).sum::<f32>()
        };
        let mut ctx = vec![vec![0f32; 4]; 3];
        for head in 0..2 {
            #[allow(clippy::needless_range_loop)] // t indexes ctx and is proj's argument
            for t in 0..3 {
                let s: Vec<f32> = (0..3)
                    .map(|u| {
                        (0..2)
                            .map(|c| proj(head * 2 + c, t) * proj(4 + head * 2 + c, u))
                            .sum::<f32>()
                            / 2f32.sqrt()
                    })
                    .collect();
                let mx = s.iter().cloned().fold(f32::MIN, f32::max);
                let e: Vec<f32> = s.iter().map(|v| (v - mx).exp()).collect();
                let z: f32 = e.iter().sum();
                for c in 0..2 {
                    ctx[t][head * 2 + c] =
                        (0..3).map(|u| e[u] / z * proj(8 + head * 2 + c, u)).sum();
                }
            }
        }
        let ow = att.out_proj.weight().to_vec2::<f32>()?;
        let ob = att.out_proj.bias().unwrap().to_vec1::<f32>()?;
        for t in 0..3 {
            for o in 0..4 {
                let want = ob[o] + (0..4).map(|j| ow[o][j] * ctx[t][j]).sum::<f32>();
                assert!((y[t][o] - want).abs() < 1e-5, "{} vs {want}", y[t][o]);
            }
        }
        Ok(())
    }

    #[test]
    fn attention_is_permutation_equivariant() -> Result<()> {
        let (_vm, vb) = seeded_var_builder(2, &Device::Cpu);
        let att = MultiHeadSelfAttention::new(vb, 16, 4)?;
        assert_equivariant(&att, &rand_input(3, (2, 5, 16))?)
    }

    #[test]
    fn encoder_is_permutation_equivariant() -> Result<()> {
        let (_vm, vb) = seeded_var_builder(4, &Device::Cpu);
        let enc = TransformerEncoder::new(vb, 2, 16, 4, 32)?;
        assert_equivariant(&enc, &rand_input(5, (2, 5, 16))?)
    }

    #[test]
    fn every_encoder_parameter_gets_a_gradient() -> Result<()> {
        let (vm, vb) = seeded_var_builder(6, &Device::Cpu);
        let enc = TransformerEncoder::new(vb, 2, 16, 4, 32)?;
        // 2 layers × (4 attention + 4 linear + 4 norm) tensors, PyTorch names.
        assert_eq!(vm.all_vars().len(), 24);
        assert!(vm
            .data()
            .lock()
            .unwrap()
            .contains_key("layers.1.self_attn.out_proj.weight"));
        let x = rand_input(7, (2, 5, 16))?;
        let c = rand_input(8, (2, 5, 16))?;
        let loss = (enc.forward(&x)? * c)?.sum_all()?;
        let g = loss.backward()?;
        let bad = grads_all_nonzero(&g, &vm);
        assert!(bad.is_empty(), "no gradient for {bad:?}");
        // The whole-tensor check cannot see a softmax without backward: the v rows of
        // in_proj_weight would still get a gradient. Check the q and k blocks separately.
        for (name, var) in crate::nn::init::sorted_vars(&vm) {
            if name.ends_with("in_proj_weight") {
                let gw = g.get(var.as_tensor()).unwrap();
                for (block, what) in [(0, "q"), (1, "k"), (2, "v")] {
                    let m = gw
                        .narrow(0, block * 16, 16)?
                        .abs()?
                        .max_all()?
                        .to_scalar::<f32>()?;
                    assert!(m > 0.0, "{name}: no gradient in the {what} rows");
                }
            }
        }
        Ok(())
    }

    #[test]
    fn encoder_gradients_match_finite_differences() -> Result<()> {
        use crate::nn::grad::max_fd_error;
        use crate::nn::init::{seeded_var_builder_with_dtype, sorted_vars};
        use candle_core::Var;
        let dev = Device::Cpu;
        let (vm, vb) = seeded_var_builder_with_dtype(9, DType::F64, &dev);
        let enc = TransformerEncoder::new(vb, 1, 4, 2, 8)?;
        let x = Var::from_tensor(&rand_input(10, (2, 3, 4))?.to_dtype(DType::F64)?)?;
        let c = rand_input(11, (2, 3, 4))?.to_dtype(DType::F64)?;
        let loss = || (enc.forward(x.as_tensor())? * &c)?.sum_all();
        let e = max_fd_error(&x, &loss, 1e-5)?;
        assert!(e < 1e-6, "input: {e}");
        for (name, var) in sorted_vars(&vm) {
            let e = max_fd_error(&var, &loss, 1e-5)?;
            assert!(e < 1e-6, "{name}: {e}");
        }
        Ok(())
    }

    /// The fused layer against the composed one: values and every gradient,
    /// in f64 and at the particle AAP's widths in f32; a second backward over
    /// the same graph (the forward's cache spent) gives the same gradients.
    #[test]
    fn fused_layer_equals_composed_layer() -> Result<()> {
        use crate::nn::fused::test_util::max_diff;
        use crate::nn::init::{seeded_var_builder_with_dtype, sorted_vars};
        let dev = Device::Cpu;
        for (dtype, (b, n, d, h, f), tol) in [
            (DType::F64, (3, 5, 8, 2, 12), 1e-11),
            (DType::F32, (4, 13, 64, 4, 128), 2e-4),
        ] {
            let (vm, vb) = seeded_var_builder_with_dtype(12, dtype, &dev);
            let layer = TransformerEncoderLayer::new(vb, d, h, f)?;
            let x = candle_core::Var::from_tensor(&rand_input(13, (b, n, d))?.to_dtype(dtype)?)?;
            let c = rand_input(14, (b, n, d))?.to_dtype(dtype)?;
            let fused = layer.forward(x.as_tensor())?;
            let composed = layer.forward_composed(x.as_tensor())?;
            assert!(max_diff(&fused, &composed)? < tol, "{dtype:?} values");
            let lf = (&fused * &c)?.sum_all()?;
            let gf = lf.backward()?;
            let gf2 = lf.backward()?;
            let gc = (&composed * &c)?.sum_all()?.backward()?;
            let mut vars = vec![("input".to_string(), x.clone())];
            vars.extend(sorted_vars(&vm));
            assert_eq!(vars.len(), 13);
            for (name, v) in vars {
                let (a, want) = (
                    gf.get(v.as_tensor()).unwrap(),
                    gc.get(v.as_tensor()).unwrap(),
                );
                let scale = want
                    .abs()?
                    .max_all()?
                    .to_dtype(DType::F64)?
                    .to_scalar::<f64>()?;
                let e = max_diff(a, want)? / scale.max(1.0);
                assert!(e < tol, "{dtype:?} {name}: {e}");
                assert_eq!(max_diff(a, gf2.get(v.as_tensor()).unwrap())?, 0.0, "{name}");
            }
        }
        Ok(())
    }

    #[test]
    fn rejects_bad_shapes() -> Result<()> {
        let (_vm, vb) = seeded_var_builder(0, &Device::Cpu);
        assert!(MultiHeadSelfAttention::new(vb.pp("a"), 10, 3).is_err());
        let att = MultiHeadSelfAttention::new(vb.pp("b"), 8, 2)?;
        assert!(att
            .forward(&Tensor::zeros((2, 3, 6), DType::F32, &Device::Cpu)?)
            .is_err());
        Ok(())
    }
}
