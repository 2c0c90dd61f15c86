//! Convolution + bias + relu as im2col and a matmul per chunk of images.

use super::bias::column_sums;
use super::contiguous;
use candle_core::{CpuStorage, CustomOp3, Layout, Result, Shape, Storage, Tensor, WithDType};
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
}

/// The geometry of one convolution: input `[N, C, H, W]` (`x` read through
/// its layout: any strides; `Hwc` needs the channel stride 1), square kernel
/// `k`, `stride`, no padding, the columns in `order`.
#[derive(Clone, Copy, Debug)]
struct Geometry {
    n: usize,
    c: usize,
    h: usize,
    w: usize,
    k: usize,
    stride: usize,
    order: Order,
    /// Column entries per chunk ([`CHUNK_ENTRIES`]; tests make it small).
    chunk_entries: usize,
}

impl Geometry {
    fn out_hw(&self) -> (usize, usize) {
        (
            (self.h - self.k) / self.stride + 1,
            (self.w - self.k) / self.stride + 1,
        )
    }

    /// Column rows per image.
    fn rows(&self) -> usize {
        let (oh, ow) = self.out_hw();
        oh * ow
    }

    /// Entries of a column row.
    fn cols(&self) -> usize {
        self.c * self.k * self.k
    }

    /// Images per chunk: at least one, at most `chunk_entries` column entries.
    fn images_per_chunk(&self) -> usize {
        (self.chunk_entries / (self.rows() * self.cols())).max(1)
    }

    /// The chunks of images, `(first, end)`, in order.
    fn chunks(&self) -> impl Iterator<Item = (usize, usize)> {
        let (n, per) = (self.n, self.images_per_chunk());
        (0..n).step_by(per).map(move |n0| (n0, (n0 + per).min(n)))
    }
}

/// About 128k column entries (512 KB of f32) a chunk, so a chunk's columns
/// stay in L2 between im2col and the matmul. Whole columns of a batch were up
/// to 88 MB (the 64×64 CNN's first layer over 512 frames), and writing,
/// faulting in and re-reading them was a fifth of a learned-CNN update
/// (measured, docs/BENCHMARKS.md).
const CHUNK_ENTRIES: usize = 128 * 1024;

/// Columns of images `n0..n1` into `out` (resized to fit): rows (n, oh, ow),
/// entries in `g.order`.
fn im2col_into<T: Float>(
    x: &[T],
    lx: &Layout,
    g: &Geometry,
    (n0, n1): (usize, usize),
    out: &mut Vec<T>,
) {
    let st = lx.stride();
    let o0 = lx.start_offset();
    let (oh, ow) = g.out_hw();
    let (c, k, s) = (g.c, g.k, g.stride);
    out.resize((n1 - n0) * g.rows() * g.cols(), T::zero());
    let mut j = 0;
    for ni in n0..n1 {
        for y in 0..oh {
            for xo in 0..ow {
                match g.order {
                    Order::Chw => {
                        for ci in 0..c {
                            let base = o0 + ni * st[0] + ci * st[1];
                            for kh in 0..k {
                                let b = base + (y * s + kh) * st[2] + xo * s * st[3];
                                let dst = &mut out[j..j + k];
                                if st[3] == 1 {
                                    copy_run(dst, &x[b..b + k]);
                                } else {
                                    for (kw, d) in dst.iter_mut().enumerate() {
                                        *d = x[b + kw * st[3]];
                                    }
                                }
                                j += k;
                            }
                        }
                    }
                    Order::Hwc => {
                        let base = o0 + ni * st[0] + xo * s * st[3];
                        for kh in 0..k {
                            let b = base + (y * s + kh) * st[2];
                            if st[3] == c {
                                copy_run(&mut out[j..j + k * c], &x[b..b + k * c]);
                                j += k * c;
                            } else {
                                for kw in 0..k {
                                    let p = b + kw * st[3];
                                    copy_run(&mut out[j..j + c], &x[p..p + c]);
                                    j += c;
                                }
                            }
                        }
                    }
                }
            }
        }
    }
}

/// `dst.copy_from_slice(src)`, the image's short kernel rows (8, 4 or 3
/// entries) copied inline: one `memmove` call per 32 bytes was 9% of a
/// learned-CNN update (measured). Channels-last rows of a multiple of 16
/// entries (the 64×64 CNN's 128 and 192) go in 16-entry blocks, also inline.
#[inline(always)]
fn copy_run<T: Copy>(dst: &mut [T], src: &[T]) {
    match src.len() {
        8 => dst[..8].copy_from_slice(&src[..8]),
        4 => dst[..4].copy_from_slice(&src[..4]),
        3 => dst[..3].copy_from_slice(&src[..3]),
        n if n % 16 == 0 && n <= 512 => {
            for (d, s) in dst[..n].chunks_exact_mut(16).zip(src.chunks_exact(16)) {
                let block: [T; 16] = s.try_into().expect("16 entries");
                d.copy_from_slice(&block);
            }
        }
        _ => dst.copy_from_slice(src),
    }
}

/// The adjoint of [`im2col_into`] for images `n0..`: column gradients `cols`
/// added into `dx`, the gradient of those images (contiguous: `[C, H, W]`
/// per image for `Chw`, `[H, W, C]` for `Hwc`), overlapping windows summed.
fn col2im_add<T: Float>(cols: &[T], g: &Geometry, dx: &mut [T]) {
    let (oh, ow) = g.out_hw();
    let (c, h, w, k, s) = (g.c, g.h, g.w, g.k, g.stride);
    let width = g.cols();
    for (r, row) in cols.chunks_exact(width).enumerate() {
        let (ni, y, xo) = (r / (oh * ow), r / ow % oh, r % ow);
        match g.order {
            Order::Chw => {
                let mut j = 0;
                for ci in 0..c {
                    let base = (ni * c + ci) * h * w;
                    for kh in 0..k {
                        let b = base + (y * s + kh) * w + xo * s;
                        for (o, &v) in dx[b..b + k].iter_mut().zip(&row[j..j + k]) {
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
                    for (o, &v) in dx[b..b + k * c].iter_mut().zip(src) {
                        *o = *o + v;
                    }
                }
            }
        }
    }
}

/// `y = relu(im2col(x) · wfᵀ + b)` `[N·OH·OW, O]`, chunk by chunk (`wf`
/// `[O, cols]`, columns in the geometry's order), the bias and relu applied
/// to each chunk while it is in cache rather than as a pass of their own
/// over the whole output (and its buffer). Backward ([`ConvBwd`]): the
/// relu's mask on dy, db its column sums, dwf = Σ dyᵀ · cols with the
/// columns formed again chunk by chunk instead of kept, and, only when
/// asked, dx = col2im(dy · wf). candle's conv backward (a naive
/// transposed convolution, computed for the image too) dominated the visual
/// update (docs/PROTOCOL.md §Library notes).
struct Conv {
    geometry: Geometry,
    input_grad: bool,
}

fn conv_fwd<T: WithDType + Float>(
    x: (&CpuStorage, &Layout),
    wf: (&CpuStorage, &Layout),
    b: (&CpuStorage, &Layout),
    g: &Geometry,
) -> Result<(CpuStorage, Shape)> {
    let (x, lx) = (x.0.as_slice::<T>()?, x.1);
    let wf = contiguous::<T>(wf.0, wf.1)?;
    let bias = contiguous::<T>(b.0, b.1)?;
    let (rows, cols) = (g.rows(), g.cols());
    let o = wf.len() / cols;
    // The weight as `[cols, O]`, which gemm reads in place (`super::transposed`).
    let wt = super::transposed(wf, o, cols);
    // The output grows a chunk at a time, each chunk zeroed just before its
    // matmul writes it, while it is in cache: zeroing the whole output up
    // front was a pass of its own over memory (`memset`, 2.4% of the
    // learned-CNN update, measured).
    let mut y = Vec::with_capacity(g.n * rows * o);
    let mut buf = Vec::with_capacity(g.images_per_chunk() * rows * cols);
    for (n0, n1) in g.chunks() {
        im2col_into(x, lx, g, (n0, n1), &mut buf);
        let m = (n1 - n0) * rows;
        y.resize(n1 * rows * o, T::zero());
        let out = &mut y[n0 * rows * o..];
        super::encoder_layer::matmul(out, (m, o, cols), &buf, false, &wt, false, false);
        for row in out.chunks_exact_mut(o) {
            for (v, &b) in row.iter_mut().zip(bias) {
                *v = Float::max(*v + b, T::zero());
            }
        }
    }
    Ok((T::to_cpu_storage_owned(y), Shape::from((g.n * rows, o))))
}

impl CustomOp3 for Conv {
    fn name(&self) -> &'static str {
        "fused-conv"
    }

    fn cpu_fwd(
        &self,
        x: &CpuStorage,
        lx: &Layout,
        wf: &CpuStorage,
        lw: &Layout,
        b: &CpuStorage,
        lb: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        by_dtype!(x, conv_fwd((x, lx), (wf, lw), (b, lb), &self.geometry))
    }

    fn bwd(
        &self,
        x: &Tensor,
        wf: &Tensor,
        b: &Tensor,
        y: &Tensor,
        dy: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let g = self.geometry;
        let op = ConvBwd {
            geometry: g,
            input_grad: self.input_grad,
            y: y.detach(),
        };
        let flat = x
            .detach()
            .apply_op3_no_bwd(&wf.detach(), &dy.contiguous()?, &op)?;
        let (nw, nb) = (wf.elem_count(), b.elem_count());
        let dwf = flat.narrow(0, 0, nw)?.reshape(wf.shape())?;
        let db = flat.narrow(0, nw, nb)?.reshape(b.shape())?;
        let dx = if self.input_grad {
            let dx = flat.narrow(0, nw + nb, flat.elem_count() - nw - nb)?;
            Some(match g.order {
                Order::Chw => dx.reshape((g.n, g.c, g.h, g.w))?,
                // The NHWC buffer as the `[N, C, H, W]` view it is the gradient of:
                // no strided copy on the way to the layer before.
                Order::Hwc => dx.reshape((g.n, g.h, g.w, g.c))?.permute((0, 3, 1, 2))?,
            })
        } else {
            None
        };
        Ok((dx, Some(dwf), Some(db)))
    }
}

/// [`Conv`]'s backward: `(x, wf, dy)` → `[dwf | db | dx]` flat (dx only when
/// asked), through the relu of the forward's output `y` (a fourth input,
/// which a candle op cannot take as an argument).
struct ConvBwd {
    geometry: Geometry,
    input_grad: bool,
    y: Tensor,
}

fn conv_bwd<T: WithDType + Float>(
    x: (&CpuStorage, &Layout),
    wf: (&CpuStorage, &Layout),
    dy: (&CpuStorage, &Layout),
    op: &ConvBwd,
) -> Result<(CpuStorage, Shape)> {
    let g = &op.geometry;
    let (xs, lx) = (x.0.as_slice::<T>()?, x.1);
    let wf = contiguous::<T>(wf.0, wf.1)?;
    let dy = contiguous::<T>(dy.0, dy.1)?;
    let (ys, ly) = op.y.storage_and_layout();
    let Storage::Cpu(ys) = &*ys else {
        candle_core::bail!("conv backward: the output is not on the CPU");
    };
    let y = contiguous::<T>(ys, ly)?;
    let (rows, cols) = (g.rows(), g.cols());
    let o = wf.len() / cols;
    if dy.len() != g.n * rows * o || y.len() != dy.len() {
        candle_core::bail!("conv backward: gradient has the wrong size");
    }
    let image = g.c * g.h * g.w;
    let nx = if op.input_grad { g.n * image } else { 0 };
    // dW and db first; dx after them grows a chunk of images at a time, as
    // the forward's output does.
    let head = o * cols + o;
    let mut out = Vec::with_capacity(head + nx);
    out.resize(head, T::zero());
    let per = g.images_per_chunk();
    let mut buf = Vec::with_capacity(per * rows * cols);
    let mut dcols = vec![T::zero(); if op.input_grad { per * rows * cols } else { 0 }];
    let mut dmask = vec![T::zero(); per * rows * o];
    for (n0, n1) in g.chunks() {
        let m = (n1 - n0) * rows;
        if op.input_grad {
            out.resize(head + n1 * image, T::zero());
        }
        let (dwf, dx) = out.split_at_mut(head);
        let (dwf, db) = dwf.split_at_mut(o * cols);
        // dy through the relu (0 where the output is 0, at the kink too).
        let dyc = &mut dmask[..m * o];
        let span = n0 * rows * o..n1 * rows * o;
        for ((d, &dv), &y) in dyc.iter_mut().zip(&dy[span.clone()]).zip(&y[span]) {
            *d = if y > T::zero() { dv } else { T::zero() };
        }
        column_sums(dyc, db);
        let dyc = &dmask[..m * o];
        im2col_into(xs, lx, g, (n0, n1), &mut buf);
        super::encoder_layer::matmul(dwf, (o, cols, m), dyc, true, &buf, false, true);
        if op.input_grad {
            let dc = &mut dcols[..m * cols];
            super::encoder_layer::matmul(dc, (m, cols, o), dyc, false, wf, false, false);
            col2im_add(dc, g, &mut dx[n0 * image..]);
        }
    }
    Ok((T::to_cpu_storage_owned(out), Shape::from(o * cols + o + nx)))
}

impl CustomOp3 for ConvBwd {
    fn name(&self) -> &'static str {
        "fused-conv-bwd"
    }

    fn cpu_fwd(
        &self,
        x: &CpuStorage,
        lx: &Layout,
        wf: &CpuStorage,
        lw: &Layout,
        dy: &CpuStorage,
        ld: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        by_dtype!(x, conv_bwd((x, lx), (wf, lw), (dy, ld), self))
    }
}

/// `relu(conv2d(x, w, stride) + b)` (no padding, square kernel `w` `[O, C, K, K]`)
/// as im2col + one matmul per chunk of images ([`Conv`]). Returns `[N, O, OH, OW]`
/// as a strided view of an NHWC buffer (the next call reads it without a copy).
/// `input_grad: false` skips dx (the image).
pub fn conv2d_relu(
    x: &Tensor,
    w: &Tensor,
    b: &Tensor,
    stride: usize,
    input_grad: bool,
) -> Result<Tensor> {
    conv2d_relu_in_chunks(x, w, b, stride, input_grad, CHUNK_ENTRIES)
}

fn conv2d_relu_in_chunks(
    x: &Tensor,
    w: &Tensor,
    b: &Tensor,
    stride: usize,
    input_grad: bool,
    chunk_entries: usize,
) -> Result<Tensor> {
    let (o, c, k, k2) = w.dims4()?;
    let (n, xc, h, wd) = x.dims4()?;
    if k != k2 || c != xc {
        candle_core::bail!("conv2d_relu: weight {:?} vs input {:?}", w.dims(), x.dims());
    }
    if h < k || wd < k {
        candle_core::bail!("conv2d_relu: input {h}x{wd} smaller than kernel {k}");
    }
    let order = Order::of(x)?;
    let geometry = Geometry {
        n,
        c,
        h,
        w: wd,
        k,
        stride,
        order,
        chunk_entries,
    };
    let (oh, ow) = geometry.out_hw();
    // The image needs no gradient: keep its graph out of the op.
    let x = if input_grad { x.clone() } else { x.detach() };
    let y = x.apply_op3(
        &order.flat_weight(w)?,
        &b.contiguous()?,
        Conv {
            geometry,
            input_grad,
        },
    )?;
    y.reshape((n, oh, ow, o))?.permute((0, 3, 1, 2))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::nn::fused::test_util::{max_diff, rand};
    use crate::nn::grad::max_fd_error;
    use candle_core::{DType, Var};

    #[test]
    fn conv_equals_candle_conv_values_and_gradients() -> Result<()> {
        let x = Var::from_tensor(&rand(21, &[3, 3, 11, 9], DType::F64)?)?;
        let w = Var::from_tensor(&rand(22, &[4, 3, 3, 3], DType::F64)?)?;
        let b = Var::from_tensor(&rand(23, &[4], DType::F64)?)?;
        let w2 = Var::from_tensor(&rand(24, &[5, 4, 2, 2], DType::F64)?)?;
        let b2 = Var::from_tensor(&rand(25, &[5], DType::F64)?)?;
        // Two layers: the second reads the first's strided NHWC view.
        let chained = |x: &Tensor, chunk: usize| -> Result<Tensor> {
            let y = conv2d_relu_in_chunks(x, &w, &b, 2, true, chunk)?;
            conv2d_relu_in_chunks(&y, &w2, &b2, 1, true, chunk)
        };
        let fused = |x: &Tensor| chained(x, CHUNK_ENTRIES);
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
        let gc = (&yc * &c)?.sum_all()?.backward()?;
        // One chunk for the batch, and one image a chunk (x has 3).
        for chunk in [CHUNK_ENTRIES, 1] {
            let yf = chained(&x, chunk)?;
            assert!(max_diff(&yf, &yc)? < 1e-12);
            let gf = (&yf * &c)?.sum_all()?.backward()?;
            for v in [&x, &w, &b, &w2, &b2] {
                let e = max_diff(gf.get(v).unwrap(), gc.get(v).unwrap())?;
                assert!(e < 1e-10, "chunk {chunk}: gradient differs by {e}");
            }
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
        // 9 x 9: candle's own conv backward pads the width as the height, so its
        // gradient of a 9 x 8 input is 9 x 7 (vendor/candle-core/PATCH.md); the
        // finite differences below check 9 x 8.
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
