//! The kernel boundary: every op that has a fused CPU kernel (`nn::fused`,
//! CPU-only `CustomOp`s with hand-written backward passes) is called through
//! here, and only here. On the CPU the fused kernel runs; on any other
//! device (CUDA, Metal), or on the CPU when composed kernels are asked for
//! ([`set_kernels`], `AAP_KERNELS=composed` in the CLI), the same op runs as
//! composed candle ops whose gradients come from candle's autograd.
//!
//! The composed path is the reference each fused kernel is tested against,
//! and it is what a GPU runs, so the tests below (and the model tests in
//! `models`) run it on the CPU and check values and gradients equal.

use candle_core::{Result, Tensor, Var, D};
use std::cell::Cell;
use std::sync::atomic::{AtomicU8, Ordering};

/// Which implementation of the boundary's ops runs on the CPU.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Kernels {
    /// The fused CPU kernels (the default; other devices always compose).
    Fused,
    /// Composed candle ops, as on a GPU.
    Composed,
}

impl std::str::FromStr for Kernels {
    type Err = String;
    fn from_str(s: &str) -> std::result::Result<Self, String> {
        match s {
            "fused" => Ok(Kernels::Fused),
            "composed" => Ok(Kernels::Composed),
            _ => Err(format!("kernels {s:?}: expected \"fused\" or \"composed\"")),
        }
    }
}

static PROCESS: AtomicU8 = AtomicU8::new(0);

thread_local! {
    static THREAD: Cell<Option<Kernels>> = const { Cell::new(None) };
}

/// Sets the process's kernels (the CLI does, from `AAP_KERNELS`).
pub fn set_kernels(k: Kernels) {
    PROCESS.store(k as u8 + 1, Ordering::Relaxed);
}

/// The kernels in force on this thread.
pub fn kernels() -> Kernels {
    THREAD
        .with(|t| t.get())
        .unwrap_or(match PROCESS.load(Ordering::Relaxed) {
            2 => Kernels::Composed,
            _ => Kernels::Fused,
        })
}

/// Runs `f` with kernels `k` on this thread only (tests compare both paths
/// side by side without touching other threads).
pub fn with_kernels<R>(k: Kernels, f: impl FnOnce() -> R) -> R {
    struct Restore(Option<Kernels>);
    impl Drop for Restore {
        fn drop(&mut self) {
            THREAD.with(|t| t.set(self.0));
        }
    }
    let _restore = Restore(THREAD.with(|t| t.replace(Some(k))));
    f()
}

/// Whether an op on `x` runs its fused kernel.
pub fn fused_for(x: &Tensor) -> bool {
    x.device().is_cpu() && kernels() == Kernels::Fused
}

/// `x + bias`, `bias` broadcast over the last dimension.
pub fn add_bias(x: &Tensor, bias: &Tensor) -> Result<Tensor> {
    if fused_for(x) {
        super::fused::add_bias(x, bias)
    } else {
        x.broadcast_add(bias)
    }
}

/// `relu(x + bias)`.
pub fn add_bias_relu(x: &Tensor, bias: &Tensor) -> Result<Tensor> {
    if fused_for(x) {
        super::fused::add_bias_relu(x, bias)
    } else {
        x.broadcast_add(bias)?.relu()
    }
}

/// Layer norm over the last dimension, with `weight` and `bias`.
pub fn layer_norm(x: &Tensor, weight: &Tensor, bias: &Tensor, eps: f64) -> Result<Tensor> {
    if fused_for(x) {
        return super::fused::layer_norm(x, weight, bias, eps);
    }
    let mean = x.mean_keepdim(D::Minus1)?;
    let xc = x.broadcast_sub(&mean)?;
    let var = xc.sqr()?.mean_keepdim(D::Minus1)?;
    xc.broadcast_div(&var.affine(1.0, eps)?.sqrt()?)?
        .broadcast_mul(weight)?
        .broadcast_add(bias)
}

/// Softmax over the last dimension.
pub fn softmax_last_dim(x: &Tensor) -> Result<Tensor> {
    if fused_for(x) {
        super::fused::softmax_last_dim(x)
    } else {
        candle_nn::ops::softmax(x, D::Minus1)
    }
}

/// Multi-head self-attention without projections: `qkv` `[b, n, 3d]` →
/// `[b, n, d]` (`softmax(q kᵀ/√dh) v` per head, no mask).
pub fn self_attention(qkv: &Tensor, heads: usize) -> Result<Tensor> {
    if fused_for(qkv) {
        return super::fused::self_attention(qkv, heads);
    }
    let (b, n, d3) = qkv.dims3()?;
    if heads == 0 || !(d3 / 3).is_multiple_of(heads) {
        candle_core::bail!("attention: {} is not a multiple of heads {heads}", d3 / 3);
    }
    let (d, dh) = (d3 / 3, d3 / 3 / heads);
    let qkv = qkv
        .reshape((b, n, 3, heads, dh))?
        .permute((2, 0, 3, 1, 4))?
        .contiguous()?;
    let q = qkv.get(0)?.affine(1.0 / (dh as f64).sqrt(), 0.0)?;
    let k_t = qkv.get(1)?.t()?.contiguous()?;
    let attn = candle_nn::ops::softmax(&q.matmul(&k_t)?, D::Minus1)?;
    attn.matmul(&qkv.get(2)?.contiguous()?)?
        .transpose(1, 2)?
        .contiguous()?
        .reshape((b, n, d))
}

/// `relu(conv2d(x, w, stride) + b)`, no padding, square kernel `w`
/// `[O, C, K, K]`; `input_grad: false` sends no gradient to `x` (the image).
pub fn conv2d_relu(
    x: &Tensor,
    w: &Tensor,
    b: &Tensor,
    stride: usize,
    input_grad: bool,
) -> Result<Tensor> {
    if fused_for(x) {
        return super::fused::conv2d_relu(x, w, b, stride, input_grad);
    }
    let x = if input_grad { x.clone() } else { x.detach() };
    let o = w.dim(0)?;
    x.conv2d(w, 0, stride, 1, 1)?
        .broadcast_add(&b.reshape((1, o, 1, 1))?)?
        .relu()
}

/// `nn.TransformerEncoderLayer` (post-norm, relu, no dropout) on `x`
/// `[b, n, d]`, its parameters flat in this order: in-projection weight
/// `[3d, d]` and bias, out-projection `[d, d]` and bias, linear1 `[f, d]`
/// and bias, linear2 `[d, f]` and bias, norm1 weight and bias, norm2 weight
/// and bias.
pub fn encoder_layer(
    x: &Tensor,
    params: &Tensor,
    heads: usize,
    ff: usize,
    eps: f64,
) -> Result<Tensor> {
    if fused_for(x) {
        return super::fused::encoder_layer(x, params, heads, ff, eps);
    }
    let (b, n, d) = x.dims3()?;
    let mut at = 0;
    let mut take = |shape: &[usize]| -> Result<Tensor> {
        let len: usize = shape.iter().product();
        let t = params.narrow(0, at, len)?.reshape(shape)?;
        at += len;
        Ok(t)
    };
    let (w_in, b_in) = (take(&[3 * d, d])?, take(&[3 * d])?);
    let (w_out, b_out) = (take(&[d, d])?, take(&[d])?);
    let (w1, b1) = (take(&[ff, d])?, take(&[ff])?);
    let (w2, b2) = (take(&[d, ff])?, take(&[d])?);
    let (g1, be1) = (take(&[d])?, take(&[d])?);
    let (g2, be2) = (take(&[d])?, take(&[d])?);
    let linear = |x: &Tensor, w: &Tensor, bias: &Tensor| -> Result<Tensor> {
        let rows = x.elem_count() / x.dim(D::Minus1)?;
        let y = x
            .reshape((rows, ()))?
            .matmul(&w.t()?)?
            .broadcast_add(bias)?;
        y.reshape((b, n, ()))
    };
    let ctx = self_attention(&linear(x, &w_in, &b_in)?, heads)?;
    let x = layer_norm(&(x + linear(&ctx, &w_out, &b_out)?)?, &g1, &be1, eps)?;
    let ff_out = linear(&linear(&x, &w1, &b1)?.relu()?, &w2, &b2)?;
    layer_norm(&(x + ff_out)?, &g2, &be2, eps)
}

/// `Σ g²` of one tensor, accumulated in f64.
pub fn sq_norm(g: &Tensor) -> Result<f64> {
    if fused_for(g) {
        return super::fused::sq_norm(&g.contiguous()?);
    }
    g.to_dtype(candle_core::DType::F64)?
        .sqr()?
        .sum_all()?
        .to_scalar::<f64>()
}

pub use super::fused::AdamStep;

/// One step of PyTorch's Adam (no weight decay) for parameter `p` with
/// gradient `g` (scaled by `k.grad_scale` first) and moments `m`, `v`, which
/// are replaced by the new ones. Fused: `p`, `m` and `v` are updated in
/// place (tensors that own their storage, as the optimiser's do).
pub fn adam_step(p: &Var, m: &mut Tensor, v: &mut Tensor, g: &Tensor, k: &AdamStep) -> Result<()> {
    if fused_for(p) && [p.as_tensor(), &*m, &*v].iter().all(|t| t.is_contiguous()) {
        return super::fused::adam_step(p, m, v, g, k);
    }
    // A gradient can still reference the forward graph (candle does not
    // detach the leaves' gradients); the moments must not, or every
    // update's graph stays alive through them.
    let g = match k.grad_scale {
        Some(s) => g.detach().affine(s, 0.0)?,
        None => g.detach(),
    };
    let m_new = ((&*m * k.beta1)? + (&g * (1.0 - k.beta1))?)?;
    let v_new = ((&*v * k.beta2)? + (g.sqr()? * (1.0 - k.beta2))?)?;
    let denom = ((&v_new / k.c2)?.sqrt()? + k.eps)?;
    let update = ((&m_new / k.c1)? / denom)?;
    p.set(&(p.as_tensor() - (update * k.lr)?)?)?;
    *m = m_new;
    *v = v_new;
    Ok(())
}

/// One GRU cell step (PyTorch's `GRUCell`, composed of candle ops and
/// `add_bias`) from a projected input `x_proj` `[B, 3h]`, hidden
/// state `h` `[B, h]` and hidden weights `w_hh` `[3h, h]`, `b_hh` `[3h]`.
pub fn gru_cell(x_proj: &Tensor, h: &Tensor, w_hh: &Tensor, b_hh: &Tensor) -> Result<Tensor> {
    let hs = h.dim(D::Minus1)?;
    let gh = add_bias(&h.matmul(&w_hh.t()?)?, b_hh)?;
    // r and z share one add + sigmoid over the first 2h columns.
    let rz = candle_nn::ops::sigmoid(
        &(x_proj.narrow(D::Minus1, 0, 2 * hs)? + gh.narrow(D::Minus1, 0, 2 * hs)?)?,
    )?;
    let r = rz.narrow(D::Minus1, 0, hs)?;
    let z = rz.narrow(D::Minus1, hs, hs)?;
    let n = (x_proj.narrow(D::Minus1, 2 * hs, hs)? + (r * gh.narrow(D::Minus1, 2 * hs, hs)?)?)?
        .tanh()?;
    // (1 - z) n + z h  ==  n + z (h - n): one op fewer.
    &n + (z * (h - &n)?)?
}

/// The memory after every step, `[T·B, A, H]`: from the projected GRU
/// input `x` `[T·B, 3H]`, the start memory `m0` `[B, A, H]`, the GRU's
/// hidden weights `w_hh` `[3H, H]` and `b_hh` `[3H]`, the learned start rows
/// `h0` `[A, H]` (`None`: the paper's equal start; the memory is kept
/// relative to them) and, per step `[T, B]`: the previous action (u32),
/// whether it exists (`valid`, 0/1) and whether the memory carries over
/// (`keep`, 0/1). Row `prev_action` takes one GRU step where valid.
#[allow(clippy::too_many_arguments)]
pub fn memory_scan(
    x: &Tensor,
    m0: &Tensor,
    w_hh: &Tensor,
    b_hh: &Tensor,
    h0: Option<&Tensor>,
    prev_action: &Tensor,
    valid: &Tensor,
    keep: &Tensor,
) -> Result<Tensor> {
    if fused_for(x) {
        return super::fused::memory_scan(x, m0, w_hh, b_hh, h0, prev_action, valid, keep);
    }
    let (t_len, b) = prev_action.dims2()?;
    let (_, a, _) = m0.dims3()?;
    let dtype = m0.dtype();
    let actions = Tensor::arange(0u32, a as u32, m0.device())?.unsqueeze(0)?;
    let per_row =
        |m: &Tensor, t: usize| -> Result<Tensor> { m.get(t)?.to_dtype(dtype)?.reshape((b, 1, 1)) };
    let mut memory = m0.clone();
    let mut out = Vec::with_capacity(t_len);
    for t in 0..t_len {
        let m = memory.broadcast_mul(&per_row(keep, t)?)?;
        let rows = match h0 {
            Some(h0) => m.broadcast_add(h0)?,
            None => m,
        };
        // Read and write through a one-hot blend: candle's scatter
        // backward is wrong (docs/PROTOCOL.md §Library notes).
        let pick = (prev_action.get(t)?.unsqueeze(1)?)
            .broadcast_eq(&actions)?
            .to_dtype(dtype)?
            .unsqueeze(2)?; // [B, A, 1]
        let row = rows.broadcast_mul(&pick)?.sum(1)?;
        let new_row = gru_cell(&x.narrow(0, t * b, b)?, &row, w_hh, b_hh)?;
        let write = pick.broadcast_mul(&per_row(valid, t)?)?;
        let rows = (rows.broadcast_mul(&write.affine(-1.0, 1.0)?)?
            + new_row.unsqueeze(1)?.broadcast_mul(&write)?)?;
        memory = match h0 {
            Some(h0) => rows.broadcast_sub(h0)?,
            None => rows,
        };
        out.push(memory.clone());
    }
    Tensor::cat(&out, 0)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::nn::fused::test_util::{max_diff, rand};
    use candle_core::{DType, Var};

    /// `f` on both paths: values and every input's gradient (of a random
    /// projection of the output) equal to `tol`.
    fn both_paths_agree(inputs: &[&Var], tol: f64, f: impl Fn() -> Result<Tensor>) -> Result<()> {
        let fused = with_kernels(Kernels::Fused, &f)?;
        let composed = with_kernels(Kernels::Composed, &f)?;
        assert_eq!(fused.dims(), composed.dims());
        let e = max_diff(&fused, &composed)?;
        assert!(e < tol, "values differ by {e}");
        let c = rand(99, fused.dims(), fused.dtype())?;
        let gf = (&fused * &c)?.sum_all()?.backward()?;
        let gc = (&composed * &c)?.sum_all()?.backward()?;
        for (i, v) in inputs.iter().enumerate() {
            match (gf.get(v), gc.get(v)) {
                (Some(a), Some(b)) => {
                    let e = max_diff(a, b)?;
                    assert!(e < tol, "input {i}: gradients differ by {e}");
                }
                (None, None) => {}
                (a, b) => panic!(
                    "input {i}: gradient on one path only ({} / {})",
                    a.is_some(),
                    b.is_some()
                ),
            }
        }
        Ok(())
    }

    fn var(seed: u64, shape: &[usize]) -> Result<Var> {
        Var::from_tensor(&rand(seed, shape, DType::F64)?)
    }

    #[test]
    fn the_composed_path_equals_every_fused_kernel() -> Result<()> {
        let x = var(1, &[4, 3, 8])?;
        let b = var(2, &[8])?;
        both_paths_agree(&[&x, &b], 1e-12, || add_bias(&x, &b))?;
        both_paths_agree(&[&x, &b], 1e-12, || add_bias_relu(&x, &b))?;
        let w = var(3, &[8])?;
        both_paths_agree(&[&x, &w, &b], 1e-10, || layer_norm(&x, &w, &b, 1e-5))?;
        both_paths_agree(&[&x], 1e-12, || softmax_last_dim(&x))?;
        let qkv = var(4, &[2, 5, 12])?;
        both_paths_agree(&[&qkv], 1e-12, || self_attention(&qkv, 2))?;
        let img = var(5, &[2, 3, 11, 9])?;
        let (cw, cb) = (var(6, &[4, 3, 3, 3])?, var(7, &[4])?);
        for input_grad in [true, false] {
            both_paths_agree(&[&img, &cw, &cb], 1e-10, || {
                conv2d_relu(&img, &cw, &cb, 2, input_grad)
            })?;
        }
        let (d, f) = (6, 10);
        let n_params = 3 * d * d + 3 * d + d * d + d + f * d + f + d * f + d + 4 * d;
        let params = var(8, &[n_params])?;
        let tokens = var(9, &[3, 4, d])?;
        both_paths_agree(&[&tokens, &params], 1e-10, || {
            encoder_layer(&tokens, &params, 2, f, 1e-5)
        })
    }

    #[test]
    fn the_composed_memory_scan_equals_the_fused_one() -> Result<()> {
        let (t, b, a, h) = (5, 3, 4, 6);
        let x = var(10, &[t * b, 3 * h])?;
        let m0 = var(11, &[b, a, h])?;
        let (w_hh, b_hh, h0) = (var(12, &[3 * h, h])?, var(13, &[3 * h])?, var(14, &[a, h])?);
        let dev = x.device();
        let prev = Tensor::from_vec(
            (0..t * b).map(|i| (i * 7 % a) as u32).collect::<Vec<_>>(),
            (t, b),
            dev,
        )?;
        let flags = |every: usize| -> Result<Tensor> {
            let v: Vec<f64> = (0..t * b)
                .map(|i| if i % every == 0 { 0.0 } else { 1.0 })
                .collect();
            Tensor::from_vec(v, (t, b), dev)
        };
        let (valid, keep) = (flags(4)?, flags(5)?);
        for start in [None, Some(h0.as_tensor())] {
            both_paths_agree(&[&x, &m0, &w_hh, &b_hh, &h0], 1e-10, || {
                memory_scan(&x, &m0, &w_hh, &b_hh, start, &prev, &valid, &keep)
            })?;
        }
        Ok(())
    }

    #[test]
    fn kernels_are_chosen_per_thread_and_restored() {
        assert_eq!(kernels(), Kernels::Fused);
        with_kernels(Kernels::Composed, || {
            assert_eq!(kernels(), Kernels::Composed);
            let other = std::thread::spawn(kernels).join().unwrap();
            assert_eq!(
                other,
                Kernels::Fused,
                "another thread keeps the process's kernels"
            );
        });
        assert_eq!(kernels(), Kernels::Fused);
        assert_eq!("composed".parse::<Kernels>(), Ok(Kernels::Composed));
        assert!("gpu"
            .parse::<Kernels>()
            .unwrap_err()
            .contains("\"fused\" or \"composed\""));
    }
}
