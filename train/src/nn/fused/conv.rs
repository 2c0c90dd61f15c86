//! Convolution + bias + relu as im2col and one matmul.

use super::bias::add_bias_relu;
use super::contiguous;
use candle_core::{CpuStorage, CustomOp1, CustomOp3, Layout, Result, Shape, Tensor, WithDType};
use num_traits::Float;

// ---- convolution as im2col + matmul ---------------------------------------

/// `[N, C, H, W]` (any strides) → columns `[N·OH·OW, C·K·K]` (rows n, oh, ow;
/// columns c, kh, kw: the order of a `[O, C, K, K]` weight), no padding.
struct Im2Col {
    k: usize,
    stride: usize,
}

impl Im2Col {
    fn out_hw(&self, h: usize, w: usize) -> (usize, usize) {
        (
            (h - self.k) / self.stride + 1,
            (w - self.k) / self.stride + 1,
        )
    }
}

fn im2col<T: WithDType + Float>(
    x: &CpuStorage,
    lx: &Layout,
    op: &Im2Col,
) -> Result<(CpuStorage, Shape)> {
    let (n, c, h, w) = lx.shape().dims4()?;
    if h < op.k || w < op.k {
        candle_core::bail!("conv: input {h}x{w} smaller than kernel {}", op.k);
    }
    let (oh, ow) = op.out_hw(h, w);
    let x = x.as_slice::<T>()?;
    let st = lx.stride();
    let o0 = lx.start_offset();
    let (k, s) = (op.k, op.stride);
    let cols = c * k * k;
    let mut out = vec![T::zero(); n * oh * ow * cols];
    let mut r = 0;
    for ni in 0..n {
        for y in 0..oh {
            for xo in 0..ow {
                let row = &mut out[r * cols..(r + 1) * cols];
                let mut j = 0;
                for ci in 0..c {
                    let base = o0 + ni * st[0] + ci * st[1];
                    for kh in 0..k {
                        let b = base + (y * s + kh) * st[2] + xo * s * st[3];
                        for kw in 0..k {
                            row[j] = x[b + kw * st[3]];
                            j += 1;
                        }
                    }
                }
                r += 1;
            }
        }
    }
    Ok((
        T::to_cpu_storage_owned(out),
        Shape::from((n * oh * ow, cols)),
    ))
}

impl CustomOp1 for Im2Col {
    fn name(&self) -> &'static str {
        "fused-im2col"
    }

    fn cpu_fwd(&self, x: &CpuStorage, lx: &Layout) -> Result<(CpuStorage, Shape)> {
        by_dtype!(x, im2col(x, lx, self))
    }
}

/// The adjoint of [`Im2Col`]: columns `[N·OH·OW, C·K·K]` → `[N, C, H, W]`
/// (contiguous), overlapping windows summed.
struct Col2Im {
    k: usize,
    stride: usize,
    n: usize,
    c: usize,
    h: usize,
    w: usize,
}

fn col2im<T: WithDType + Float>(
    g: &CpuStorage,
    lg: &Layout,
    op: &Col2Im,
) -> Result<(CpuStorage, Shape)> {
    let g = contiguous::<T>(g, lg)?;
    let (k, s, c, h, w) = (op.k, op.stride, op.c, op.h, op.w);
    let (oh, ow) = ((h - k) / s + 1, (w - k) / s + 1);
    let cols = c * k * k;
    if g.len() != op.n * oh * ow * cols {
        candle_core::bail!("col2im: gradient has the wrong size");
    }
    let mut out = vec![T::zero(); op.n * c * h * w];
    let mut r = 0;
    for ni in 0..op.n {
        for y in 0..oh {
            for xo in 0..ow {
                let row = &g[r * cols..(r + 1) * cols];
                let mut j = 0;
                for ci in 0..c {
                    let base = (ni * c + ci) * h * w;
                    for kh in 0..k {
                        let b = base + (y * s + kh) * w + xo * s;
                        for kw in 0..k {
                            out[b + kw] += row[j];
                            j += 1;
                        }
                    }
                }
                r += 1;
            }
        }
    }
    Ok((T::to_cpu_storage_owned(out), Shape::from((op.n, c, h, w))))
}

impl CustomOp1 for Col2Im {
    fn name(&self) -> &'static str {
        "fused-col2im"
    }

    fn cpu_fwd(&self, g: &CpuStorage, lg: &Layout) -> Result<(CpuStorage, Shape)> {
        by_dtype!(g, col2im(g, lg, self))
    }
}

/// Attaches the convolution's backward to `y = cols · Wᵀ` computed without a graph:
/// forward copies `y`; backward gives dW = dyᵀ · cols and, only when asked,
/// dx = col2im(dy · W). candle's matmul backward would always form the (large,
/// useless for the image) column gradient.
struct ConvGrad {
    cols: Tensor,
    input_grad: bool,
    k: usize,
    stride: usize,
}

fn copy_out<T: WithDType>(y: &CpuStorage, ly: &Layout) -> Result<(CpuStorage, Shape)> {
    Ok((
        T::to_cpu_storage_owned(contiguous::<T>(y, ly)?.to_vec()),
        ly.shape().clone(),
    ))
}

impl CustomOp3 for ConvGrad {
    fn name(&self) -> &'static str {
        "fused-conv-grad"
    }

    fn cpu_fwd(
        &self,
        y: &CpuStorage,
        ly: &Layout,
        _x: &CpuStorage,
        _lx: &Layout,
        _w: &CpuStorage,
        _lw: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        match y {
            CpuStorage::F32(_) => copy_out::<f32>(y, ly),
            CpuStorage::F64(_) => copy_out::<f64>(y, ly),
            _ => candle_core::bail!("fused op: only f32 and f64 are supported"),
        }
    }

    fn bwd(
        &self,
        _y: &Tensor,
        x: &Tensor,
        w: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let o = w.dim(0)?;
        let wf = w.reshape((o, ()))?;
        let g = grad.contiguous()?;
        let dw = g.t()?.matmul(&self.cols)?.reshape(w.shape())?;
        let dx = if self.input_grad {
            let (n, c, h, wd) = x.dims4()?;
            let op = Col2Im {
                k: self.k,
                stride: self.stride,
                n,
                c,
                h,
                w: wd,
            };
            Some(g.matmul(&wf)?.apply_op1_no_bwd(&op)?)
        } else {
            None
        };
        Ok((None, dx, Some(dw)))
    }
}

/// `relu(conv2d(x, w, stride) + b)` (no padding, square kernel `w` `[O, C, K, K]`)
/// as im2col + one matmul. Returns `[N, O, OH, OW]` as a strided view of an NHWC
/// buffer (the next call reads it without a copy). `input_grad: false` skips dx
/// (the image). Measured: candle's conv backward (a naive transposed convolution,
/// computed for the image too) dominated the visual update (docs/PROTOCOL.md
/// §Library notes).
pub fn conv2d_relu(
    x: &Tensor,
    w: &Tensor,
    b: &Tensor,
    stride: usize,
    input_grad: bool,
) -> Result<Tensor> {
    let (o, c, k, k2) = w.dims4()?;
    let (n, xc, h, wd) = x.dims4()?;
    if k != k2 || c != xc {
        candle_core::bail!("conv2d_relu: weight {:?} vs input {:?}", w.dims(), x.dims());
    }
    let im = Im2Col { k, stride };
    let (oh, ow) = im.out_hw(h, wd);
    let cols = x.detach().apply_op1_no_bwd(&im)?;
    let wf = w.detach().reshape((o, ()))?;
    let y = cols.matmul(&wf.t()?)?;
    let y = y.apply_op3(
        x,
        w,
        ConvGrad {
            cols,
            input_grad,
            k,
            stride,
        },
    )?;
    add_bias_relu(&y, b)?
        .reshape((n, oh, ow, o))?
        .permute((0, 3, 1, 2))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::nn::fused::test_util::{max_diff, rand};
    use crate::nn::grad::max_fd_error;
    use candle_core::{DType, Var};

    #[test]
    fn conv_equals_candle_conv_values_and_gradients() -> Result<()> {
        let x = Var::from_tensor(&rand(21, &[2, 3, 11, 9], DType::F64)?)?;
        let w = Var::from_tensor(&rand(22, &[4, 3, 3, 3], DType::F64)?)?;
        let b = Var::from_tensor(&rand(23, &[4], DType::F64)?)?;
        let w2 = Var::from_tensor(&rand(24, &[5, 4, 2, 2], DType::F64)?)?;
        let b2 = Var::from_tensor(&rand(25, &[5], DType::F64)?)?;
        // Two layers: the second reads the first's strided NHWC view.
        let fused = |x: &Tensor| -> Result<Tensor> {
            let y = conv2d_relu(x, &w, &b, 2, true)?;
            conv2d_relu(&y, &w2, &b2, 1, true)
        };
        let composed = |x: &Tensor| -> Result<Tensor> {
            let y = x
                .conv2d(&w, 0, 2, 1, 1)?
                .broadcast_add(&b.reshape((1, 4, 1, 1))?)?;
            y.relu()?
                .conv2d(&w2, 0, 1, 1, 1)?
                .broadcast_add(&b2.reshape((1, 5, 1, 1))?)?
                .relu()
        };
        let yf = fused(&x)?;
        let yc = composed(&x)?;
        assert_eq!(yf.dims(), yc.dims());
        assert!(max_diff(&yf, &yc)? < 1e-12);
        let c = rand(26, yc.dims(), DType::F64)?;
        let gf = (&yf * &c)?.sum_all()?.backward()?;
        let gc = (&yc * &c)?.sum_all()?.backward()?;
        for v in [&x, &w, &b, &w2, &b2] {
            let e = max_diff(gf.get(v).unwrap(), gc.get(v).unwrap())?;
            assert!(e < 1e-10, "gradient differs by {e}");
        }
        let loss = || (fused(&x)? * &c)?.sum_all();
        for (name, v) in [("x", &x), ("w", &w), ("w2", &w2), ("b2", &b2)] {
            let e = max_fd_error(v, &loss, 1e-6)?;
            assert!(e < 1e-6, "{name}: {e}");
        }
        // Without the input gradient, no gradient for x (and the rest unchanged).
        let g = (conv2d_relu(&x, &w, &b, 2, false)?.sum_all()?).backward()?;
        assert!(g.get(&x).is_none());
        assert!(g.get(&w).is_some());
        Ok(())
    }
}
