//! Convolution + bias + relu as im2col and one matmul.

use super::bias::add_bias_relu;
use super::contiguous;
use candle_core::{CpuStorage, CustomOp1, CustomOp3, Layout, Result, Shape, Tensor, WithDType};
use num_traits::Float;

// ---- convolution as im2col + matmul ---------------------------------------

/// The order of a column row's entries. `Chw` (c, kh, kw: a `[O, C, K, K]`
/// weight's own order) for inputs whose W axis is innermost, like the image;
/// `Hwc` (kh, kw, c) for channels-last inputs, like the previous layer's NHWC
/// view. Either way the copies run over contiguous memory: reading the NHWC
/// view in `Chw` order was a gather with the channel count as stride
/// (measured: im2col and col2im 16% of the learned-CNN EmbCLIP update).
#[derive(Clone, Copy, PartialEq, Debug)]
enum Order {
    Chw,
    Hwc,
}

impl Order {
    /// `Hwc` where the channels of a pixel are contiguous (and there are several).
    fn of(x: &Tensor) -> Result<Order> {
        let (_, c, _, _) = x.dims4()?;
        Ok(if c > 1 && x.stride()[1] == 1 {
            Order::Hwc
        } else {
            Order::Chw
        })
    }

    /// The weight `[O, C, K, K]` as the matmul's `[O, cols]`, columns in this order.
    fn flat_weight(self, w: &Tensor) -> Result<Tensor> {
        let o = w.dim(0)?;
        match self {
            Order::Chw => w.reshape((o, ())),
            Order::Hwc => w.permute((0, 2, 3, 1))?.contiguous()?.reshape((o, ())),
        }
    }

    /// A `[O, cols]` gradient, columns in this order, as the weight's `[O, C, K, K]`.
    fn weight_grad(self, dw: &Tensor, w: &Tensor) -> Result<Tensor> {
        match self {
            Order::Chw => dw.reshape(w.shape()),
            Order::Hwc => {
                let (o, c, k, _) = w.dims4()?;
                dw.reshape((o, k, k, c))?.permute((0, 3, 1, 2))
            }
        }
    }
}

/// `[N, C, H, W]` (any strides; `Hwc` needs the channel stride 1) → columns
/// `[N·OH·OW, C·K·K]` (rows n, oh, ow; columns in `order`), no padding.
struct Im2Col {
    k: usize,
    stride: usize,
    order: Order,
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
    // Every entry is written once, in order: no zero fill first.
    let mut out: Vec<T> = Vec::with_capacity(n * oh * ow * cols);
    for ni in 0..n {
        for y in 0..oh {
            for xo in 0..ow {
                match op.order {
                    Order::Chw => {
                        for ci in 0..c {
                            let base = o0 + ni * st[0] + ci * st[1];
                            for kh in 0..k {
                                let b = base + (y * s + kh) * st[2] + xo * s * st[3];
                                if st[3] == 1 {
                                    out.extend_from_slice(&x[b..b + k]);
                                } else {
                                    out.extend((0..k).map(|kw| x[b + kw * st[3]]));
                                }
                            }
                        }
                    }
                    Order::Hwc => {
                        let base = o0 + ni * st[0] + xo * s * st[3];
                        for kh in 0..k {
                            let b = base + (y * s + kh) * st[2];
                            if st[3] == c {
                                out.extend_from_slice(&x[b..b + k * c]);
                            } else {
                                for kw in 0..k {
                                    let p = b + kw * st[3];
                                    out.extend_from_slice(&x[p..p + c]);
                                }
                            }
                        }
                    }
                }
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
        if self.order == Order::Hwc && lx.stride()[1] != 1 {
            candle_core::bail!("im2col: channels-last order needs the channel stride 1");
        }
        by_dtype!(x, im2col(x, lx, self))
    }
}

/// The adjoint of [`Im2Col`]: columns `[N·OH·OW, C·K·K]` → the input's
/// gradient, overlapping windows summed: `[N, C, H, W]` contiguous for `Chw`,
/// `[N, H, W, C]` contiguous for `Hwc` (returned to the graph as an
/// `[N, C, H, W]` view, so it matches the NHWC view it is the gradient of
/// without a strided copy).
struct Col2Im {
    k: usize,
    stride: usize,
    order: Order,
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
                match op.order {
                    Order::Chw => {
                        let mut j = 0;
                        for ci in 0..c {
                            let base = (ni * c + ci) * h * w;
                            for kh in 0..k {
                                let b = base + (y * s + kh) * w + xo * s;
                                for (o, &v) in out[b..b + k].iter_mut().zip(&row[j..j + k]) {
                                    *o = *o + v;
                                }
                                j += k;
                            }
                        }
                    }
                    Order::Hwc => {
                        // k·c contiguous entries per kernel row, in both.
                        for kh in 0..k {
                            let b = ((ni * h + y * s + kh) * w + xo * s) * c;
                            let src = &row[kh * k * c..(kh + 1) * k * c];
                            for (o, &v) in out[b..b + k * c].iter_mut().zip(src) {
                                *o = *o + v;
                            }
                        }
                    }
                }
                r += 1;
            }
        }
    }
    let shape = match op.order {
        Order::Chw => Shape::from((op.n, c, h, w)),
        Order::Hwc => Shape::from((op.n, h, w, c)),
    };
    Ok((T::to_cpu_storage_owned(out), shape))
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
    /// The weight as `[O, cols]` in `order` (what the forward multiplied by).
    wf: Tensor,
    order: Order,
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
        let g = grad.contiguous()?;
        let dw = self.order.weight_grad(&g.t()?.matmul(&self.cols)?, w)?;
        let dx = if self.input_grad {
            let (n, c, h, wd) = x.dims4()?;
            let op = Col2Im {
                k: self.k,
                stride: self.stride,
                order: self.order,
                n,
                c,
                h,
                w: wd,
            };
            let dx = g.matmul(&self.wf)?.apply_op1_no_bwd(&op)?;
            Some(match self.order {
                Order::Chw => dx,
                Order::Hwc => dx.permute((0, 3, 1, 2))?,
            })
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
    let order = Order::of(x)?;
    let im = Im2Col { k, stride, order };
    let (oh, ow) = im.out_hw(h, wd);
    let cols = x.detach().apply_op1_no_bwd(&im)?;
    let wf = order.flat_weight(&w.detach())?;
    let y = cols.matmul(&wf.t()?)?;
    let y = y.apply_op3(
        x,
        w,
        ConvGrad {
            cols,
            wf,
            order,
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

    #[test]
    fn every_input_layout_gives_candles_values_and_gradients() -> Result<()> {
        let w = Var::from_tensor(&rand(31, &[4, 3, 3, 3], DType::F64)?)?;
        let b = Var::from_tensor(&rand(32, &[4], DType::F64)?)?;
        // 9 x 9: candle's own conv backward gets the input's shape wrong where
        // the stride does not divide (H - K); the finite differences below check 9 x 8.
        let x = Var::from_tensor(&rand(33, &[2, 3, 9, 9], DType::F64)?)?;
        // The same input (and graph back to it) as NCHW contiguous, W not
        // innermost (a transposed view), channels last with dense pixels,
        // channels last with padded pixels.
        let layout_of = |x: &Var, i: usize| -> Result<Tensor> {
            let nhwc = x.permute((0, 2, 3, 1))?.contiguous()?;
            let (n, h, wd, _) = nhwc.dims4()?;
            let pad = Tensor::zeros((n, h, wd, 2), DType::F64, x.device())?;
            match i {
                0 => Ok(x.as_tensor().clone()),
                1 => x.transpose(2, 3)?.contiguous()?.transpose(2, 3),
                2 => nhwc.permute((0, 3, 1, 2)),
                _ => Tensor::cat(&[&nhwc, &pad], 3)?
                    .narrow(3, 0, 3)?
                    .permute((0, 3, 1, 2)),
            }
        };
        let layout = |i| layout_of(&x, i);
        let want_orders = [Order::Chw, Order::Chw, Order::Hwc, Order::Hwc];
        let c = rand(35, &[2, 4, 4, 4], DType::F64)?;
        let reference = x
            .conv2d(&w, 0, 2, 1, 1)?
            .broadcast_add(&b.reshape((1, 4, 1, 1))?)?
            .relu()?;
        let gr = (&reference * &c)?.sum_all()?.backward()?;
        for (i, want) in want_orders.into_iter().enumerate() {
            assert_eq!(Order::of(&layout(i)?)?, want);
            if i > 0 {
                assert_ne!(
                    layout(i)?.stride(),
                    x.stride(),
                    "layout {i} is not another layout"
                );
            }
            let y = conv2d_relu(&layout(i)?, &w, &b, 2, true)?;
            assert!(max_diff(&y, &reference)? < 1e-12, "{want:?} values");
            let g = (&y * &c)?.sum_all()?.backward()?;
            for (name, v) in [("x", &x), ("w", &w), ("b", &b)] {
                let e = max_diff(g.get(v).unwrap(), gr.get(v).unwrap())?;
                assert!(e < 1e-10, "layout {i} {name}: gradient differs by {e}");
            }
        }
        let x = Var::from_tensor(&rand(36, &[2, 3, 9, 8], DType::F64)?)?;
        let c = rand(37, &[2, 4, 4, 3], DType::F64)?;
        let loss = || (conv2d_relu(&layout_of(&x, 2)?, &w, &b, 2, true)? * &c)?.sum_all();
        for (name, v) in [("x", &x), ("w", &w)] {
            let e = max_fd_error(v, &loss, 1e-6)?;
            assert!(e < 1e-6, "{name}: {e}");
        }
        Ok(())
    }
}
