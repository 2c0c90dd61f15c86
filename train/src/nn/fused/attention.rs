//! The multi-head self-attention core (softmax(QKᵀ/√d)·V per head) as one op.

use super::contiguous;
use super::lanes::{attention_rows_bwd_serial, attention_rows_serial};
use candle_core::{CpuStorage, CustomOp1, CustomOp2, Layout, Result, Shape, Tensor, WithDType};
use num_traits::Float;
use rayon::prelude::*;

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

/// One sample's shape: `n` tokens of width `d` in `h` heads of `dh`.
#[derive(Clone, Copy)]
pub(super) struct AttnDims {
    pub(super) n: usize,
    pub(super) d: usize,
    pub(super) h: usize,
    pub(super) dh: usize,
}

impl AttnDims {
    pub(super) fn new(n: usize, d: usize, heads: usize) -> Self {
        AttnDims {
            n,
            d,
            h: heads,
            dh: d / heads,
        }
    }

    /// Samples in `rows`, `[b, n, 3d]` flat.
    fn samples<T>(&self, rows: &[T]) -> usize {
        rows.len() / (self.n * 3 * self.d).max(1)
    }
}

/// (samples, shape) of a `[b, n, 3d]` input.
fn attn_dims(l: &Layout, heads: usize) -> Result<(usize, AttnDims)> {
    let (b, n, d3) = l.shape().dims3()?;
    if heads == 0 || !d3.is_multiple_of(3 * heads) {
        candle_core::bail!("attention: last dim {d3} is not 3 · heads({heads}) · dh");
    }
    Ok((b, AttnDims::new(n, d3 / 3, heads)))
}

fn attn_fwd<T: WithDType + Float>(
    x: &CpuStorage,
    lx: &Layout,
    heads: usize,
) -> Result<(CpuStorage, Shape)> {
    let (b, a) = attn_dims(lx, heads)?;
    let x = contiguous::<T>(x, lx)?;
    let mut out = vec![T::zero(); b * a.n * a.d];
    attention_rows(x, &a, &mut out);
    Ok((T::to_cpu_storage_owned(out), Shape::from((b, a.n, a.d))))
}

/// The attention core on plain rows: `x` holds samples of `n` tokens of
/// `[q | k | v]` (`3d` wide), `out` (zeroed, `d` wide) gets the context.
pub(super) fn attention_rows<T: Float + Send + Sync>(x: &[T], a: &AttnDims, out: &mut [T]) {
    attention_rows_chunked(x, a, out, samples_per_thread(a.samples(x)))
}

/// [`attention_rows`] in rayon tasks of `per` samples.
fn attention_rows_chunked<T: Float + Send + Sync>(
    x: &[T],
    a: &AttnDims,
    out: &mut [T],
    per: usize,
) {
    if per >= a.samples(x) {
        return attention_rows_serial(x, a, out);
    }
    x.par_chunks(per * a.n * 3 * a.d)
        .zip(out.par_chunks_mut(per * a.n * a.d))
        .for_each(|(xs, os)| attention_rows_serial(xs, a, os));
}

/// Samples per rayon task: the samples split evenly over the thread count
/// candle's matmul uses (`RAYON_NUM_THREADS`, else the physical cores), so
/// one thread runs them all in one task.
/// Every sample is computed the same way whatever the split: the results
/// do not depend on the thread count.
fn samples_per_thread(samples: usize) -> usize {
    samples
        .div_ceil(candle_core::utils::get_num_threads().max(1))
        .max(1)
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
    let (_, a) = attn_dims(lx, heads)?;
    let (x, g) = (contiguous::<T>(x, lx)?, contiguous::<T>(g, lg)?);
    let mut out = vec![T::zero(); x.len()];
    attention_rows_bwd(x, g, &a, &mut out);
    Ok((T::to_cpu_storage_owned(out), lx.shape().clone()))
}

/// [`attention_rows`]' backward: d qkv (`out`, fully overwritten) from the
/// rows `x` and the context's gradient `g`.
pub(super) fn attention_rows_bwd<T: Float + Send + Sync>(
    x: &[T],
    g: &[T],
    a: &AttnDims,
    out: &mut [T],
) {
    attention_rows_bwd_chunked(x, g, a, out, samples_per_thread(a.samples(x)))
}

/// [`attention_rows_bwd`] in rayon tasks of `per` samples.
fn attention_rows_bwd_chunked<T: Float + Send + Sync>(
    x: &[T],
    g: &[T],
    a: &AttnDims,
    out: &mut [T],
    per: usize,
) {
    if per >= a.samples(x) {
        return attention_rows_bwd_serial(x, g, a, out);
    }
    let (n, d) = (a.n, a.d);
    x.par_chunks(per * n * 3 * d)
        .zip(g.par_chunks(per * n * d))
        .zip(out.par_chunks_mut(per * n * 3 * d))
        .for_each(|((xs, gs), os)| attention_rows_bwd_serial(xs, gs, a, os));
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
    use crate::nn::fused::lanes::{attention_rows_bwd_lanes, attention_rows_lanes};
    use crate::nn::fused::test_util::{composed, max_diff, rand};
    use crate::nn::grad::max_fd_error;
    use candle_core::{DType, Var};

    fn composed_attention(qkv: &Tensor, h: usize) -> Result<Tensor> {
        composed(|| crate::nn::ops::self_attention(qkv, h))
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

    /// dh = 16 and 12 at 2 heads, and the visual AAP's 8 heads of 16.
    #[test]
    fn attention_equals_composed_at_wide_heads() -> Result<()> {
        for (seed, d3, h) in [(21, 96, 2), (23, 72, 2), (27, 384, 8)] {
            let x = Var::from_tensor(&rand(seed, &[2, 13, d3], DType::F64)?)?;
            let c = rand(seed + 1, &[2, 13, d3 / 3], DType::F64)?;
            let fused = self_attention(&x, h)?;
            let composed = composed_attention(&x, h)?;
            assert!(max_diff(&fused, &composed)? < 1e-12);
            let gf = (&fused * &c)?.sum_all()?.backward()?;
            let gc = (&composed * &c)?.sum_all()?.backward()?;
            assert!(max_diff(gf.get(&x).unwrap(), gc.get(&x).unwrap())? < 1e-12);
        }
        Ok(())
    }

    /// Split over threads, the kernels give bit-identical results.
    #[test]
    fn attention_results_do_not_depend_on_the_split() -> Result<()> {
        let (b, n, d) = (7, 5, 16);
        let a = AttnDims::new(n, d, 2);
        let x = rand(25, &[b * n * 3 * d], DType::F32)?.to_vec1::<f32>()?;
        let g = rand(26, &[b * n * d], DType::F32)?.to_vec1::<f32>()?;
        let mut want = vec![0f32; b * n * d];
        attention_rows_serial(&x, &a, &mut want);
        let mut want_bwd = vec![0f32; b * n * 3 * d];
        attention_rows_bwd_serial(&x, &g, &a, &mut want_bwd);
        for per in [1, 2, 3, 7] {
            let mut got = vec![0f32; b * n * d];
            attention_rows_chunked(&x, &a, &mut got, per);
            assert_eq!(got, want, "forward, {per} per task");
            let mut got = vec![0f32; b * n * 3 * d];
            attention_rows_bwd_chunked(&x, &g, &a, &mut got, per);
            assert_eq!(got, want_bwd, "backward, {per} per task");
        }
        Ok(())
    }

    /// The dispatched kernels (AVX-512 or AVX2 where the CPU has them) give
    /// the bits of the same kernels built for the baseline.
    #[test]
    fn attention_is_bit_identical_on_every_simd_path() -> Result<()> {
        for (b, n, d, heads) in [
            (3, 17, 128, 8),
            (2, 5, 48, 3),
            (2, 9, 64, 4),
            (2, 6, 64, 16),
        ] {
            let a = AttnDims::new(n, d, heads);
            let x = rand(41, &[b * n * 3 * d], DType::F32)?.to_vec1::<f32>()?;
            let g = rand(42, &[b * n * d], DType::F32)?.to_vec1::<f32>()?;
            let (mut fast, mut base) = (vec![0f32; b * n * d], vec![0f32; b * n * d]);
            attention_rows_serial(&x, &a, &mut fast);
            attention_rows_lanes(&x, &a, &mut base);
            assert_eq!(fast, base, "forward, {heads} heads");
            let (mut fast, mut base) = (vec![0f32; x.len()], vec![0f32; x.len()]);
            attention_rows_bwd_serial(&x, &g, &a, &mut fast);
            attention_rows_bwd_lanes(&x, &g, &a, &mut base);
            assert_eq!(fast, base, "backward, {heads} heads");
        }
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
