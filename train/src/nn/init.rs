//! Seeded parameter creation and a PyTorch-initialised `Linear`.
//!
//! candle's `Init::var` draws from candle's own global RNG and `Device::Cpu.set_seed`
//! errors, so runs built on a plain `VarMap` are not reproducible. [`seeded_var_builder`]
//! returns a `VarBuilder` whose backend creates every missing variable from a ChaCha8
//! stream keyed by `(seed, parameter name)`, then stores it in an ordinary `VarMap`
//! (save/load, `all_vars` for the optimiser work as usual).
//!
//! Keying the stream by name (not one sequential RNG) makes a parameter's initial value
//! independent of the order in which modules are constructed: adding a new sub-module
//! does not change the initial weights of the existing ones.

use candle_core::{DType, Device, Result, Shape, Tensor, Var};
use candle_nn::init::NormalOrUniform;
use candle_nn::{Init, Module, VarBuilder, VarMap};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// FNV-1a: a stable (cross-run, cross-platform) hash of a parameter name. std's
/// `DefaultHasher` is not guaranteed stable across Rust releases.
fn fnv1a(name: &str) -> u64 {
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    for b in name.bytes() {
        h ^= b as u64;
        h = h.wrapping_mul(0x0000_0100_0000_01b3);
    }
    h
}

/// The RNG used for the parameter `name` under `seed`.
pub(crate) fn param_rng(seed: u64, name: &str) -> ChaCha8Rng {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    rng.set_stream(fnv1a(name));
    rng
}

fn uniform(rng: &mut ChaCha8Rng, n: usize, lo: f64, up: f64) -> Vec<f64> {
    (0..n)
        .map(|_| lo + (up - lo) * rng.random::<f64>())
        .collect()
}

/// Box–Muller (rand_distr is not a dependency).
fn normal(rng: &mut ChaCha8Rng, n: usize, mean: f64, stdev: f64) -> Vec<f64> {
    let mut out = Vec::with_capacity(n + 1);
    while out.len() < n {
        // 1 - u in (0, 1] keeps ln finite.
        let u1 = 1.0 - rng.random::<f64>();
        let u2 = rng.random::<f64>();
        let r = (-2.0 * u1.ln()).sqrt();
        let t = std::f64::consts::TAU * u2;
        out.push(mean + stdev * r * t.cos());
        out.push(mean + stdev * r * t.sin());
    }
    out.truncate(n);
    out
}

/// Sample a tensor for `init` from `rng` (f64 host values, cast to `dtype`). Semantics
/// follow `candle_nn::Init::var` exactly, only the random source differs.
pub fn sample_init(
    rng: &mut ChaCha8Rng,
    shape: &Shape,
    init: Init,
    dtype: DType,
    dev: &Device,
) -> Result<Tensor> {
    let n = shape.elem_count();
    let vals = match init {
        Init::Const(c) => vec![c; n],
        Init::Uniform { lo, up } => uniform(rng, n, lo, up),
        Init::Randn { mean, stdev } => normal(rng, n, mean, stdev),
        Init::Kaiming {
            dist,
            fan,
            non_linearity,
        } => {
            let fan = fan.for_shape(shape).max(1);
            let std = non_linearity.gain() / (fan as f64).sqrt();
            match dist {
                NormalOrUniform::Uniform => {
                    let b = 3f64.sqrt() * std;
                    uniform(rng, n, -b, b)
                }
                NormalOrUniform::Normal => normal(rng, n, 0.0, std),
            }
        }
    };
    Tensor::from_vec(vals, shape.clone(), dev)?.to_dtype(dtype)
}

/// `VarBuilder` backend: looks a name up in the `VarMap`, creating it from the seeded
/// per-name stream when missing.
struct SeededBackend {
    seed: u64,
    varmap: VarMap,
}

impl candle_nn::var_builder::SimpleBackend for SeededBackend {
    fn get(&self, s: Shape, name: &str, h: Init, dtype: DType, dev: &Device) -> Result<Tensor> {
        let mut data = self.varmap.data().lock().unwrap();
        if let Some(v) = data.get(name) {
            if v.shape() != &s {
                candle_core::bail!("shape mismatch on {name}: {s:?} <> {:?}", v.shape())
            }
            return Ok(v.as_tensor().clone());
        }
        let mut rng = param_rng(self.seed, name);
        let var = Var::from_tensor(&sample_init(&mut rng, &s, h, dtype, dev)?)?;
        let t = var.as_tensor().clone();
        data.insert(name.to_string(), var);
        Ok(t)
    }

    fn get_unchecked(&self, name: &str, _dtype: DType, _dev: &Device) -> Result<Tensor> {
        candle_core::bail!("`get_unchecked` cannot create `{name}` without a shape; use `get`")
    }

    fn contains_tensor(&self, name: &str) -> bool {
        self.varmap.data().lock().unwrap().contains_key(name)
    }
}

/// f32 `VarBuilder` whose new variables are drawn from `seed` (see module doc) and
/// stored in the returned `VarMap`. Same seed and names ⇒ bit-identical weights.
pub fn seeded_var_builder(seed: u64, device: &Device) -> (VarMap, VarBuilder<'static>) {
    seeded_var_builder_with_dtype(seed, DType::F32, device)
}

/// As [`seeded_var_builder`] with an explicit dtype (tests use F64).
pub fn seeded_var_builder_with_dtype(
    seed: u64,
    dtype: DType,
    device: &Device,
) -> (VarMap, VarBuilder<'static>) {
    let varmap = VarMap::new();
    let backend = SeededBackend {
        seed,
        varmap: varmap.clone(),
    };
    let vb = VarBuilder::from_backend(Box::new(backend), dtype, device.clone());
    (varmap, vb)
}

/// Variables of a `VarMap` sorted by name. `VarMap::all_vars` iterates a `HashMap`,
/// whose order changes between runs; anything that reduces over parameters (grad-norm
/// sums) should use a stable order to stay bit-reproducible.
pub fn sorted_vars(varmap: &VarMap) -> Vec<(String, Var)> {
    let data = varmap.data().lock().unwrap();
    let mut v: Vec<(String, Var)> = data.iter().map(|(k, v)| (k.clone(), v.clone())).collect();
    v.sort_by(|a, b| a.0.cmp(&b.0));
    v
}

/// Every parameter's values, sorted by name: for comparing two models
/// (e.g. a resumed run against an uninterrupted one).
pub fn var_values(varmap: &VarMap) -> candle_core::Result<Vec<(String, Vec<f32>)>> {
    sorted_vars(varmap)
        .into_iter()
        .map(|(k, v)| {
            Ok((
                k,
                v.as_tensor()
                    .flatten_all()?
                    .to_dtype(candle_core::DType::F32)?
                    .to_vec1::<f32>()?,
            ))
        })
        .collect()
}

/// PyTorch's `nn.Linear` default: weight and bias ~ U(-1/√in, 1/√in)
/// (kaiming_uniform with a = √5 reduces to this bound).
pub fn pytorch_linear_init(in_dim: usize) -> Init {
    let b = 1.0 / (in_dim.max(1) as f64).sqrt();
    Init::Uniform { lo: -b, up: b }
}

/// Xavier/Glorot uniform (PyTorch's `in_proj_weight` init): U(±√(6/(fan_in+fan_out))).
pub fn xavier_uniform(fan_in: usize, fan_out: usize) -> Init {
    let b = (6.0 / (fan_in + fan_out) as f64).sqrt();
    Init::Uniform { lo: -b, up: b }
}

/// `candle_nn::linear`'s parameters (names, init) in this crate's faster [`Linear`].
pub fn linear(in_dim: usize, out_dim: usize, vb: VarBuilder) -> Result<Linear> {
    let l = candle_nn::linear(in_dim, out_dim, vb)?;
    Ok(Linear::from_tensors(l.weight().clone(), l.bias().cloned()))
}

/// `candle_nn::linear_no_bias`'s parameter in this crate's [`Linear`].
pub fn linear_no_bias(in_dim: usize, out_dim: usize, vb: VarBuilder) -> Result<Linear> {
    let l = candle_nn::linear_no_bias(in_dim, out_dim, vb)?;
    Ok(Linear::from_tensors(l.weight().clone(), None))
}

/// Affine layer `y = x Wᵀ + b`, weight `[out, in]` named `weight`, bias `bias`
/// (PyTorch names and init). Input `[..., in]` of any rank ≥ 1; the leading dims are
/// flattened into one 2-D matmul (cheaper forward and backward than candle_nn::Linear's
/// broadcast batched matmul on rank-3 inputs).
#[derive(Debug, Clone)]
pub struct Linear {
    weight: Tensor,
    bias: Option<Tensor>,
}

impl Linear {
    pub fn new(vb: VarBuilder, in_dim: usize, out_dim: usize) -> Result<Self> {
        let init = pytorch_linear_init(in_dim);
        let weight = vb.get_with_hints((out_dim, in_dim), "weight", init)?;
        let bias = vb.get_with_hints(out_dim, "bias", init)?;
        Ok(Self {
            weight,
            bias: Some(bias),
        })
    }

    pub fn new_no_bias(vb: VarBuilder, in_dim: usize, out_dim: usize) -> Result<Self> {
        let weight = vb.get_with_hints((out_dim, in_dim), "weight", pytorch_linear_init(in_dim))?;
        Ok(Self { weight, bias: None })
    }

    /// Wrap existing tensors (weight `[out, in]`, bias `[out]`).
    pub fn from_tensors(weight: Tensor, bias: Option<Tensor>) -> Self {
        Self { weight, bias }
    }

    pub fn weight(&self) -> &Tensor {
        &self.weight
    }

    pub fn bias(&self) -> Option<&Tensor> {
        self.bias.as_ref()
    }
}

impl Linear {
    /// `relu(self.forward(x))` with the bias add and relu fused
    /// (`nn::fused::add_bias_relu`: candle's relu backward is 4 full-size ops).
    pub fn forward_relu(&self, x: &Tensor) -> Result<Tensor> {
        let Some(b) = &self.bias else {
            return self.forward(x)?.relu();
        };
        let dims = x.dims().to_vec();
        let in_dim = *dims.last().expect("Linear input must have rank >= 1");
        let (out_dim, _) = self.weight.dims2()?;
        let lead: usize = dims[..dims.len() - 1].iter().product();
        let y = x.reshape((lead, in_dim))?.matmul(&self.weight.t()?)?;
        let y = super::ops::add_bias_relu(&y, b)?;
        let mut out_dims = dims;
        *out_dims.last_mut().unwrap() = out_dim;
        y.reshape(out_dims)
    }
}

impl Module for Linear {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let dims = x.dims().to_vec();
        let in_dim = *dims.last().expect("Linear input must have rank >= 1");
        let (out_dim, _) = self.weight.dims2()?;
        let lead: usize = dims[..dims.len() - 1].iter().product();
        let x2 = x.reshape((lead, in_dim))?;
        let mut y = x2.matmul(&self.weight.t()?)?;
        if let Some(b) = &self.bias {
            // Fused: broadcast_add's backward was a measured hot spot (nn::fused).
            y = super::ops::add_bias(&y, b)?;
        }
        let mut out_dims = dims;
        *out_dims.last_mut().unwrap() = out_dim;
        y.reshape(out_dims)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{Device, Module};

    fn flat(varmap: &VarMap) -> Vec<(String, Vec<f32>)> {
        var_values(varmap).unwrap()
    }

    fn build(seed: u64, reversed: bool) -> VarMap {
        let (vm, vb) = seeded_var_builder(seed, &Device::Cpu);
        if reversed {
            Linear::new(vb.pp("b"), 7, 3).unwrap();
            Linear::new(vb.pp("a"), 5, 4).unwrap();
        } else {
            Linear::new(vb.pp("a"), 5, 4).unwrap();
            Linear::new(vb.pp("b"), 7, 3).unwrap();
        }
        vm
    }

    #[test]
    fn same_seed_same_weights_different_seed_different() {
        let a = flat(&build(1, false));
        let b = flat(&build(1, false));
        let c = flat(&build(2, false));
        assert_eq!(a.len(), 4);
        assert_eq!(a, b);
        for ((_, x), (_, y)) in a.iter().zip(c.iter()) {
            assert_ne!(x, y);
        }
    }

    #[test]
    fn weights_do_not_depend_on_construction_order() {
        assert_eq!(flat(&build(3, false)), flat(&build(3, true)));
    }

    #[test]
    fn distinct_names_get_distinct_values_and_pytorch_bounds() {
        let vm = build(4, false);
        let w = flat(&vm);
        let (_, aw) = &w[1]; // a.weight, in = 5
        let bound = 1.0 / 5f32.sqrt();
        assert!(aw.iter().all(|v| v.abs() <= bound));
        assert!(aw.iter().any(|v| v.abs() > 0.5 * bound));
        assert_ne!(w[0].1[..3], w[2].1[..3]); // a.bias vs b.bias
    }

    #[test]
    fn normal_hint_has_right_moments() {
        let mut rng = param_rng(0, "x");
        let s = Shape::from(20_000);
        let init = Init::Randn {
            mean: 1.0,
            stdev: 2.0,
        };
        let t = sample_init(&mut rng, &s, init, DType::F64, &Device::Cpu).unwrap();
        let v = t.to_vec1::<f64>().unwrap();
        let m = v.iter().sum::<f64>() / v.len() as f64;
        let var = v.iter().map(|x| (x - m).powi(2)).sum::<f64>() / v.len() as f64;
        assert!((m - 1.0).abs() < 0.05, "mean {m}");
        assert!((var.sqrt() - 2.0).abs() < 0.05, "std {}", var.sqrt());
    }

    #[test]
    fn linear_matches_hand_computation_on_rank3() {
        let w = Tensor::new(&[[1f32, 2.], [3., 4.], [5., 6.]], &Device::Cpu).unwrap();
        let b = Tensor::new(&[0.5f32, -1., 2.], &Device::Cpu).unwrap();
        let lin = Linear::from_tensors(w, Some(b));
        let x = Tensor::new(&[[[1f32, 1.]], [[2., -1.]]], &Device::Cpu).unwrap(); // [2,1,2]
        let y = lin.forward(&x).unwrap();
        assert_eq!(y.dims(), &[2, 1, 3]);
        let y = y.flatten_all().unwrap().to_vec1::<f32>().unwrap();
        assert_eq!(y, vec![3.5, 6., 13., 0.5, 1., 6.]);
    }

    #[test]
    fn existing_var_is_reused_and_shape_checked() {
        let (vm, vb) = seeded_var_builder(0, &Device::Cpu);
        let a = vb.get_with_hints((2, 2), "p", Init::Const(0.)).unwrap();
        let b = vb.get_with_hints((2, 2), "p", Init::Const(1.)).unwrap();
        assert_eq!(a.to_vec2::<f32>().unwrap(), b.to_vec2::<f32>().unwrap());
        assert!(vb.get_with_hints((3, 2), "p", Init::Const(0.)).is_err());
        assert_eq!(vm.all_vars().len(), 1);
    }
}
