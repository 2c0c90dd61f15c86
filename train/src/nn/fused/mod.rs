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
//! finite differences (gradients) in the tests next to it. Inputs are made contiguous
//! first (a no-op when they already are); f32 and f64 are supported.

use candle_core::{CpuStorage, Layout, Result, WithDType};
use num_traits::Float;

fn contiguous<'a, T: WithDType>(s: &'a CpuStorage, l: &Layout) -> Result<&'a [T]> {
    match l.contiguous_offsets() {
        Some((a, b)) => Ok(&s.as_slice::<T>()?[a..b]),
        None => candle_core::bail!("fused op: input is not contiguous"),
    }
}

/// `a` `[r, c]` row-major as `[c, r]` row-major, in tiles so that reads and
/// writes both stay in cache. Why: a weight handed to gemm as the transpose
/// of its `[out, in]` storage is repacked by gemm on every call, and for the
/// few rows of a recurrent step that packing costs more than the product
/// (measured: `[16, 256] · W_hhᵀ`, W_hh `[768, 256]`, ~120 µs against ~40
/// µs with W_hhᵀ stored; docs/BENCHMARKS.md). Transposing once per op and
/// passing the `[in, out]` copy lets gemm read it in place.
fn transposed<T: Copy>(a: &[T], r: usize, c: usize) -> Vec<T> {
    const TILE: usize = 32;
    debug_assert_eq!(a.len(), r * c);
    let mut out = a.to_vec(); // every entry is overwritten below
    for i0 in (0..r).step_by(TILE) {
        for j0 in (0..c).step_by(TILE) {
            for i in i0..(i0 + TILE).min(r) {
                for j in j0..(j0 + TILE).min(c) {
                    out[j * r + i] = a[i * c + j];
                }
            }
        }
    }
    out
}

/// e^x as plain arithmetic that the compiler vectorises, for the memory
/// scan's gates: glibc's `expf` is a call per element. f32: the Cephes
/// `expf` polynomial after reducing by ln 2, rounding with the 1.5·2²³
/// trick so that no `floor` or float-to-int call is left; within 2 ulp of
/// `f32::exp` (tested). Inputs are clamped to [-87.3, 88], where results
/// are normal floats. f64: `f64::exp`.
pub(crate) trait Exp: Float + 'static {
    fn fast_exp(self) -> Self;
}

impl Exp for f32 {
    #[inline(always)]
    fn fast_exp(self) -> f32 {
        const MAGIC: f32 = 12_582_912.0; // 1.5 · 2²³
        let x = self.clamp(-87.336_55, 88.0); // a NaN stays NaN
        let t = x * std::f32::consts::LOG2_E + MAGIC;
        let n = t - MAGIC; // round(x / ln 2)
        let r = x - n * 0.693_359_4 - n * -2.121_944_4e-4;
        let p = 1.987_569_1e-4_f32;
        let p = p * r + 1.398_199_9e-3;
        let p = p * r + 8.333_452e-3;
        let p = p * r + 4.166_579_6e-2;
        let p = p * r + 1.666_666_5e-1;
        let p = p * r + 0.5;
        let y = p * r * r + r + 1.0;
        // t's low mantissa bits hold n: 2ⁿ built from its exponent field.
        let n = t.to_bits().wrapping_sub(MAGIC.to_bits());
        y * f32::from_bits(n.wrapping_add(127) << 23)
    }
}

impl Exp for f64 {
    #[inline(always)]
    fn fast_exp(self) -> f64 {
        self.exp()
    }
}

/// Defines `$name`, which runs `$kernel(args)` compiled for the widest SIMD
/// this CPU has: AVX-512, else AVX2, else the build's baseline (SSE2 on
/// x86-64, which the build targets so the binary runs on any x86-64). The
/// kernels it wraps (the attention's head lanes, the memory scan's gates)
/// are plain element-wise loops that the compiler vectorises at whatever
/// width it is given; with no fused multiply-add contraction in Rust, every
/// path does the same float operations in the same order, so the results
/// are bit-identical whichever runs (tested).
macro_rules! widest_simd {
    ($vis:vis $name:ident<T: $bound:path> => $kernel:ident ($($arg:ident : $ty:ty),*) $(-> $ret:ty)?) => {
        $vis fn $name<T: $bound>($($arg: $ty),*) $(-> $ret)? {
            #[cfg(target_arch = "x86_64")]
            {
                #[target_feature(enable = "avx512f")]
                unsafe fn avx512<T: $bound>($($arg: $ty),*) $(-> $ret)? {
                    $kernel($($arg),*)
                }
                #[target_feature(enable = "avx2")]
                unsafe fn avx2<T: $bound>($($arg: $ty),*) $(-> $ret)? {
                    $kernel($($arg),*)
                }
                if std::is_x86_feature_detected!("avx512f") {
                    // SAFETY: the CPU has the features the function is compiled for.
                    return unsafe { avx512($($arg),*) };
                }
                if std::is_x86_feature_detected!("avx2") {
                    // SAFETY: as above.
                    return unsafe { avx2($($arg),*) };
                }
            }
            $kernel($($arg),*)
        }
    };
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

/// What a fused op's forward keeps for its backward. Taken once: a second
/// backward over the same graph finds it empty and recomputes.
#[derive(Default)]
struct Stash(std::sync::Mutex<Option<Box<dyn std::any::Any + Send + Sync>>>);

impl Stash {
    fn put<C: std::any::Any + Send + Sync>(&self, c: C) {
        *self.0.lock().unwrap() = Some(Box::new(c));
    }

    /// The kept value, if there is one of type `C`.
    fn take<C: std::any::Any>(&self) -> Option<C> {
        let kept = self.0.lock().unwrap().take()?;
        kept.downcast::<C>().ok().map(|c| *c)
    }
}

fn last_dim(l: &Layout) -> Result<usize> {
    match l.dims().last() {
        Some(&d) if d > 0 => Ok(d),
        _ => candle_core::bail!("fused op: needs a non-empty last dimension"),
    }
}

mod adam;
mod attention;
mod bias;
mod conv;
mod encoder_layer;
mod lanes;
mod memory_scan;
mod norm;

pub use adam::{adam_step, sq_norm, AdamStep};
pub use attention::self_attention;
pub use bias::{add_bias, add_bias_relu};
pub use conv::conv2d_relu;
pub use encoder_layer::encoder_layer;
pub use memory_scan::memory_scan;
pub use norm::{layer_norm, softmax_last_dim};

#[cfg(test)]
pub(crate) mod test_util {
    use candle_core::{DType, Device, Result, Tensor};

    pub(crate) fn rand(seed: u64, shape: &[usize], dtype: DType) -> Result<Tensor> {
        use rand::{Rng, SeedableRng};
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        let n: usize = shape.iter().product();
        let v: Vec<f64> = (0..n).map(|_| rng.random::<f64>() * 4.0 - 2.0).collect();
        Tensor::from_vec(v, shape, &Device::Cpu)?.to_dtype(dtype)
    }

    pub(crate) fn max_diff(a: &Tensor, b: &Tensor) -> Result<f64> {
        (a - b)?
            .abs()?
            .flatten_all()?
            .max(0)?
            .to_dtype(DType::F64)?
            .to_scalar::<f64>()
    }

    /// `f` on the boundary's composed path (`nn::ops`): the candle-op
    /// reference every fused kernel is checked against.
    pub(crate) fn composed<R>(f: impl FnOnce() -> R) -> R {
        crate::nn::ops::with_kernels(crate::nn::ops::Kernels::Composed, f)
    }
}

#[cfg(test)]
mod tests {
    use super::test_util::{composed, max_diff, rand};
    use super::*;
    use candle_core::{DType, D};

    #[test]
    fn non_contiguous_inputs_are_accepted() -> Result<()> {
        let x = rand(14, &[4, 6], DType::F32)?.t()?; // [6, 4], strided
        let w = rand(15, &[4], DType::F32)?;
        let b = rand(16, &[4], DType::F32)?;
        let want = composed(|| crate::nn::ops::layer_norm(&x, &w, &b, 1e-5))?;
        assert!(max_diff(&layer_norm(&x, &w, &b, 1e-5)?, &want)? < 1e-5);
        let sm = candle_nn::ops::softmax(&x, D::Minus1)?;
        assert!(max_diff(&softmax_last_dim(&x)?, &sm)? < 1e-6);
        assert_eq!(max_diff(&add_bias(&x, &b)?, &x.broadcast_add(&b)?)?, 0.0);
        Ok(())
    }

    #[test]
    fn fast_exp_is_within_two_ulp_of_exp() {
        let mut worst = 0f64;
        let mut x = -87.0f32;
        while x < 88.0 {
            let (got, want) = (x.fast_exp(), x.exp());
            let ulp = f64::from(f32::from_bits(want.to_bits() + 1) - want);
            worst = worst.max(f64::from((got - want).abs()) / ulp);
            x += 0.000_731;
        }
        assert!(worst <= 2.0, "{worst} ulp");
        assert_eq!(0f32.fast_exp(), 1.0);
        assert_eq!(f32::INFINITY.fast_exp(), 88f32.fast_exp());
        assert!(f32::NEG_INFINITY.fast_exp() > 0.0);
        assert!(f32::NAN.fast_exp().is_nan());
        assert_eq!(1.5f64.fast_exp(), 1.5f64.exp());
    }

    #[test]
    fn transposed_swaps_rows_and_columns() {
        // Sizes across the tile edge, and a single row and column.
        for (r, c) in [(1, 1), (1, 40), (40, 1), (33, 70), (64, 32)] {
            let a: Vec<u32> = (0..(r * c) as u32).collect();
            let t = transposed(&a, r, c);
            for i in 0..r {
                for j in 0..c {
                    assert_eq!(t[j * r + i], a[i * c + j], "{r}x{c} at ({i}, {j})");
                }
            }
        }
    }
}
