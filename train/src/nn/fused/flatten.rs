//! The CNN's channels-last output flattened in channel-first order, and its
//! gradient back, as per-image tiled transposes. Why (measured, `aap bench
//! train`, docs/BENCHMARKS.md): the convolutions hand on `[N, C, H, W]` views
//! of NHWC buffers, and the `fc` layer reads them flattened as (c, h, w), so
//! candle's flatten copied the view entry by entry through its strided
//! index, and its gradient back the same way (with the transposed weights'
//! gradients, 2.9% of the learned-CNN EmbCLIP update; this op took 0.4% of
//! it off, vendor/candle-core/PATCH.md item 3 the rest).

use super::transposed;
use candle_core::{CpuStorage, CustomOp1, Layout, Result, Shape, Tensor, WithDType};

/// Whether `x` `[N, C, H, W]` is a view of a dense NHWC buffer.
pub(super) fn is_channels_last(x: &Tensor) -> bool {
    let Ok((_, c, h, w)) = x.dims4() else {
        return false;
    };
    x.stride() == [h * w * c, 1, w * c, c]
}

/// Per image, `[rows, cols]` → `[cols, rows]`, from `src` at `offset`.
fn transpose_images<T: WithDType>(
    src: &[T],
    offset: usize,
    n: usize,
    rows: usize,
    cols: usize,
) -> Vec<T> {
    let per = rows * cols;
    let mut out = Vec::with_capacity(n * per);
    for i in 0..n {
        let at = offset + i * per;
        out.extend(transposed(&src[at..at + per], rows, cols));
    }
    out
}

/// `[N, C, H, W]` (channels last) → `[N, C·H·W]`; its backward is [`Unflatten`].
struct Flatten;

/// `[N, C·H·W]` → the `[N, H, W, C]` buffer under a `[N, C, H, W]` view.
struct Unflatten {
    c: usize,
    hw: usize,
}

impl CustomOp1 for Flatten {
    fn name(&self) -> &'static str {
        "flatten-channels-first"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        let (n, c, h, w) = l.shape().dims4()?;
        let o = l.start_offset();
        let out = match s {
            CpuStorage::F32(v) => CpuStorage::F32(transpose_images(v, o, n, h * w, c)),
            CpuStorage::F64(v) => CpuStorage::F64(transpose_images(v, o, n, h * w, c)),
            _ => candle_core::bail!("flatten: only f32 and f64 are supported"),
        };
        Ok((out, Shape::from((n, c * h * w))))
    }

    fn bwd(&self, x: &Tensor, _res: &Tensor, grad: &Tensor) -> Result<Option<Tensor>> {
        let (n, c, h, w) = x.dims4()?;
        let buf = grad
            .contiguous()?
            .apply_op1_no_bwd(&Unflatten { c, hw: h * w })?;
        Ok(Some(buf.reshape((n, h, w, c))?.permute((0, 3, 1, 2))?))
    }
}

impl CustomOp1 for Unflatten {
    fn name(&self) -> &'static str {
        "unflatten-channels-last"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        let (n, _) = l.shape().dims2()?;
        let o = l.start_offset();
        let out = match s {
            CpuStorage::F32(v) => CpuStorage::F32(transpose_images(v, o, n, self.c, self.hw)),
            CpuStorage::F64(v) => CpuStorage::F64(transpose_images(v, o, n, self.c, self.hw)),
            _ => candle_core::bail!("flatten: only f32 and f64 are supported"),
        };
        Ok((out, Shape::from((n, self.hw * self.c))))
    }
}

/// `x.flatten_from(1)` for a channels-last view `x` ([`is_channels_last`]):
/// `[N, C·H·W]` in (c, h, w) order, the gradient handed back as a view of an
/// NHWC buffer (what the convolution before it reads without a copy).
pub fn flatten_channels_first(x: &Tensor) -> Result<Tensor> {
    if !is_channels_last(x) {
        return x.flatten_from(1);
    }
    x.apply_op1(Flatten)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::nn::fused::test_util::{max_diff, rand};
    use candle_core::{DType, Var};

    #[test]
    fn flatten_equals_candles_values_and_gradients() -> Result<()> {
        // A channels-last view, as the convolution hands on, with an offset.
        let buf = Var::from_tensor(&rand(1, &[3, 5, 4, 6], DType::F64)?)?; // [N, H, W, C + 1]
        let x = buf.narrow(3, 1, 5)?.contiguous()?.permute((0, 3, 1, 2))?; // [3, 5, 5, 4]
        assert!(is_channels_last(&x));
        let c = rand(2, &[3, 100], DType::F64)?;
        let want = x.flatten_from(1)?;
        let gw = (&want * &c)?.sum_all()?.backward()?;
        let got = flatten_channels_first(&x)?;
        assert_eq!(max_diff(&got, &want)?, 0.0);
        let g = (&got * &c)?.sum_all()?.backward()?;
        assert_eq!(max_diff(g.get(&buf).unwrap(), gw.get(&buf).unwrap())?, 0.0);
        // Any other layout is candle's flatten.
        let y = rand(3, &[2, 3, 4, 5], DType::F32)?;
        assert!(!is_channels_last(&y));
        assert_eq!(
            flatten_channels_first(&y)?.to_vec2::<f32>()?,
            y.flatten_from(1)?.to_vec2::<f32>()?
        );
        Ok(())
    }
}
