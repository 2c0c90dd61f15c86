//! Adam's update and the gradient norm as passes over the parameters in
//! place. Why (measured, `aap bench train`, docs/BENCHMARKS.md): composed of
//! candle ops, one Adam step is 13 ops per parameter tensor, each a fresh
//! buffer, and the gradient norm three more (an f64 copy, its square, the
//! sum); together a tenth of the learned-CNN EmbCLIP update. Here the
//! moments and the parameter are updated where they are, one pass each.
//!
//! Each pass does the composed path's float operations in its order (candle's
//! `tensor * f64` is `affine(f64, 0)`: `x·a + 0` in the tensor's dtype), so
//! the parameters come out bit-identical to it (tested).

use super::contiguous;
use candle_core::{CpuStorage, InplaceOp2, InplaceOp3, Layout, Result, Tensor, WithDType};
use num_traits::Float;

/// One Adam step's constants, as [`crate::optim::Adam`] computes them.
#[derive(Clone, Copy, Debug)]
pub struct AdamStep {
    pub beta1: f64,
    pub beta2: f64,
    /// Bias corrections `1 - β₁ᵗ`, `1 - β₂ᵗ`.
    pub c1: f64,
    pub c2: f64,
    pub eps: f64,
    pub lr: f64,
    /// The gradient's scale (a clipped norm's coefficient), `None`: as it is.
    pub grad_scale: Option<f64>,
}

/// `g·s + 0`, candle's `affine(s, 0)` of the gradient.
#[inline(always)]
fn scaled<T: Float>(g: T, s: Option<T>) -> T {
    match s {
        Some(s) => g * s + T::zero(),
        None => g,
    }
}

/// A float dtype whose entries of a CPU storage can be written (candle has
/// only the read-only `as_slice`).
trait Writable: WithDType + Float {
    fn entries(s: &mut CpuStorage) -> Option<&mut [Self]>;
}

macro_rules! writable {
    ($t:ty, $variant:ident) => {
        impl Writable for $t {
            fn entries(s: &mut CpuStorage) -> Option<&mut [$t]> {
                match s {
                    CpuStorage::$variant(v) => Some(v),
                    _ => None,
                }
            }
        }
    };
}
writable!(f32, F32);
writable!(f64, F64);

fn dst_slice<'a, T: Writable>(s: &'a mut CpuStorage, l: &Layout) -> Result<&'a mut [T]> {
    let Some((a, b)) = l.contiguous_offsets() else {
        candle_core::bail!("adam: the state is not contiguous");
    };
    match T::entries(s) {
        Some(v) => Ok(&mut v[a..b]),
        None => candle_core::bail!("adam: the state and the gradient differ in dtype"),
    }
}

/// A moment `m ← m·β + 0 + ((g or g²)·(1-β) + 0)` in place.
struct Moment {
    beta: f64,
    /// The second moment (of g²).
    square: bool,
    grad_scale: Option<f64>,
}

fn moment_kernel<T: Float>(m: &mut [T], g: &[T], beta: T, one_minus: T, s: Option<T>, sq: bool) {
    let zero = T::zero();
    if sq {
        for (m, &g) in m.iter_mut().zip(g) {
            let g = scaled(g, s);
            *m = (*m * beta + zero) + ((g * g) * one_minus + zero);
        }
    } else {
        for (m, &g) in m.iter_mut().zip(g) {
            *m = (*m * beta + zero) + (scaled(g, s) * one_minus + zero);
        }
    }
}

widest_simd!(moment_pass<T: Float> => moment_kernel(m: &mut [T], g: &[T], beta: T, one_minus: T, s: Option<T>, sq: bool));

impl InplaceOp2 for Moment {
    fn name(&self) -> &'static str {
        "adam-moment"
    }

    fn cpu_fwd(
        &self,
        dst: &mut CpuStorage,
        dst_l: &Layout,
        g: &CpuStorage,
        gl: &Layout,
    ) -> Result<()> {
        fn run<T: Writable>(
            op: &Moment,
            dst: &mut CpuStorage,
            dst_l: &Layout,
            g: &CpuStorage,
            gl: &Layout,
        ) -> Result<()> {
            let g = contiguous::<T>(g, gl)?;
            let m = dst_slice::<T>(dst, dst_l)?;
            if m.len() != g.len() {
                candle_core::bail!("adam: moment of {} for a gradient of {}", m.len(), g.len());
            }
            let beta = T::from_f64(op.beta);
            let one_minus = T::from_f64(1.0 - op.beta);
            let s = op.grad_scale.map(T::from_f64);
            moment_pass(m, g, beta, one_minus, s, op.square);
            Ok(())
        }
        by_dtype!(dst, run(self, dst, dst_l, g, gl))
    }
}

/// The parameter `p ← p - ((m·(1/c1) + 0) / (sqrt(v·(1/c2) + 0)·1 + ε)·lr + 0)` in place.
struct Update(AdamStep);

#[allow(clippy::too_many_arguments)]
fn update_kernel<T: Float>(p: &mut [T], m: &[T], v: &[T], inv_c1: T, inv_c2: T, eps: T, lr: T) {
    let (zero, one) = (T::zero(), T::one());
    for ((p, &m), &v) in p.iter_mut().zip(m).zip(v) {
        let denom = (v * inv_c2 + zero).sqrt() * one + eps;
        let update = (m * inv_c1 + zero) / denom;
        *p = *p - (update * lr + zero);
    }
}

widest_simd!(update_pass<T: Float> => update_kernel(p: &mut [T], m: &[T], v: &[T], inv_c1: T, inv_c2: T, eps: T, lr: T));

impl InplaceOp3 for Update {
    fn name(&self) -> &'static str {
        "adam-update"
    }

    fn cpu_fwd(
        &self,
        dst: &mut CpuStorage,
        dst_l: &Layout,
        m: &CpuStorage,
        ml: &Layout,
        v: &CpuStorage,
        vl: &Layout,
    ) -> Result<()> {
        fn run<T: Writable>(
            k: &AdamStep,
            dst: &mut CpuStorage,
            dst_l: &Layout,
            (m, ml): (&CpuStorage, &Layout),
            (v, vl): (&CpuStorage, &Layout),
        ) -> Result<()> {
            let (m, v) = (contiguous::<T>(m, ml)?, contiguous::<T>(v, vl)?);
            let p = dst_slice::<T>(dst, dst_l)?;
            if p.len() != m.len() || p.len() != v.len() {
                candle_core::bail!("adam: moments do not match the parameter's size");
            }
            let f = T::from_f64;
            update_pass(p, m, v, f(1.0 / k.c1), f(1.0 / k.c2), f(k.eps), f(k.lr));
            Ok(())
        }
        by_dtype!(dst, run(&self.0, dst, dst_l, (m, ml), (v, vl)))
    }
}

/// One Adam step of parameter `p` with gradient `g` and moments `m`, `v`,
/// all updated in place (CPU tensors of one float dtype, `p`, `m`, `v`
/// contiguous and owning their storage).
pub fn adam_step(p: &Tensor, m: &Tensor, v: &Tensor, g: &Tensor, k: &AdamStep) -> Result<()> {
    let moment = |beta, square| Moment {
        beta,
        square,
        grad_scale: k.grad_scale,
    };
    m.inplace_op2(g, &moment(k.beta1, false))?;
    v.inplace_op2(g, &moment(k.beta2, true))?;
    p.inplace_op3(m, v, &Update(*k))
}

/// Σ g², in f64: eight running sums over the entries in order, then added
/// in order, so the result is one fixed sum whatever SIMD width runs it.
fn sq_sum_kernel<T: Float>(g: &[T]) -> f64 {
    let mut lanes = [0f64; 8];
    let mut chunks = g.chunks_exact(8);
    for c in &mut chunks {
        for (l, &x) in lanes.iter_mut().zip(c) {
            let x = x.to_f64().unwrap_or(f64::NAN);
            *l += x * x;
        }
    }
    let tail: f64 = chunks.remainder().iter().fold(0.0, |s, &x| {
        let x = x.to_f64().unwrap_or(f64::NAN);
        s + x * x
    });
    lanes.iter().fold(0.0, |s, &l| s + l) + tail
}

widest_simd!(sq_sum<T: Float> => sq_sum_kernel(g: &[T]) -> f64);

/// `Σ g²` of a CPU tensor of f32 or f64, as f64.
pub fn sq_norm(g: &Tensor) -> Result<f64> {
    let (s, l) = g.storage_and_layout();
    let candle_core::Storage::Cpu(s) = &*s else {
        candle_core::bail!("sq_norm: the tensor is not on the CPU");
    };
    fn run<T: WithDType + Float>(s: &CpuStorage, l: &Layout) -> Result<f64> {
        Ok(sq_sum(contiguous::<T>(s, l)?))
    }
    by_dtype!(s, run(s, l))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::nn::fused::test_util::{composed, rand};
    use crate::nn::ops;
    use candle_core::{DType, Var};

    #[test]
    fn adam_step_gives_the_composed_bits() -> Result<()> {
        // 37 entries: SIMD blocks and a remainder.
        let p0 = rand(1, &[37], DType::F32)?;
        let (fp, rp) = (Var::from_tensor(&p0)?, Var::from_tensor(&p0)?);
        let (mut fm, mut fv) = (p0.zeros_like()?, p0.zeros_like()?);
        let (mut rm, mut rv) = (p0.zeros_like()?, p0.zeros_like()?);
        for t in 1..=4 {
            // Some zero gradients, and every other step a clipped one.
            let g = rand(10 + t, &[37], DType::F32)?;
            let g = g.broadcast_mul(&g.ge(-1.0)?.to_dtype(DType::F32)?)?;
            let k = AdamStep {
                beta1: 0.9,
                beta2: 0.999,
                c1: 1.0 - 0.9f64.powi(t as i32),
                c2: 1.0 - 0.999f64.powi(t as i32),
                eps: 1e-8,
                lr: 3e-4,
                grad_scale: (t % 2 == 0).then_some(0.37),
            };
            let alias = fm.clone(); // shares fm's storage
            ops::adam_step(&fp, &mut fm, &mut fv, &g, &k)?;
            assert_eq!(alias.to_vec1::<f32>()?, fm.to_vec1::<f32>()?, "in place");
            composed(|| ops::adam_step(&rp, &mut rm, &mut rv, &g, &k))?;
            for (a, b) in [(fp.as_tensor(), rp.as_tensor()), (&fm, &rm), (&fv, &rv)] {
                assert_eq!(a.to_vec1::<f32>()?, b.to_vec1::<f32>()?, "step {t}");
            }
        }
        Ok(())
    }

    #[test]
    fn sq_norm_is_the_sum_of_squares() -> Result<()> {
        for n in [1, 7, 8, 9, 100] {
            for dtype in [DType::F32, DType::F64] {
                let g = rand(n as u64, &[3, n], dtype)?;
                let want = composed(|| ops::sq_norm(&g))?;
                let got = sq_norm(&g)?;
                assert!((got - want).abs() <= 1e-12 * want, "{n}: {got} vs {want}");
                // A strided view, through the boundary, is read as what it shows.
                let got = ops::sq_norm(&g.t()?)?;
                assert!((got - want).abs() <= 1e-12 * want, "{n}: {got} vs {want}");
            }
        }
        Ok(())
    }
}
