//! The patched backward pass of candle-core (vendor/candle-core/PATCH.md):
//! each op whose gradient now goes through `GradStore::accumulate` (the first
//! contribution stored as it is, later ones added) is checked against central
//! finite differences in f64. Every case uses its input twice, through two
//! separate nodes, so both branches of `accumulate` run: the first
//! contribution (nothing stored yet) and the sum.
//!
//! Not here: `scatter` and `scatter_add`, whose upstream backward passes give
//! each other's gradient to `init` (PATCH.md lists it for upstream; the
//! project uses neither). `max_pool2d` is checked at the scale upstream's
//! backward has (a quarter of the true gradient for 2×2 windows, also listed).

use candle_core::{DType, Device, Result, Tensor, Var, D};

/// Deterministic inputs away from the kinks of abs/relu/max and from zero.
fn input(n: usize, positive: bool) -> Vec<f64> {
    (0..n)
        .map(|i| {
            let v = 0.35 + 0.137 * ((i * 7 + 3) % 11) as f64 + 0.011 * i as f64;
            if positive || i % 3 != 1 {
                v
            } else {
                -v
            }
        })
        .collect()
}

/// loss(x) = Σ w ⊙ f(x) + ½ Σ f(x), with f run twice (two graph nodes).
fn loss(x: &Tensor, f: &dyn Fn(&Tensor) -> Result<Tensor>) -> Result<Tensor> {
    let a = f(x)?;
    let n = a.elem_count();
    let w: Vec<f64> = (0..n).map(|i| 0.5 + 0.25 * (i % 5) as f64).collect();
    let w = Tensor::from_vec(w, a.shape(), x.device())?;
    (a.mul(&w)?.sum_all()? + (f(x)?.sum_all()? * 0.5)?)?.to_dtype(DType::F64)
}

/// The backward pass against `scale` × central differences, element by element.
fn check(
    dims: &[usize],
    positive: bool,
    tol: f64,
    scale: f64,
    f: impl Fn(&Tensor) -> Result<Tensor>,
) {
    let n = dims.iter().product();
    let base = input(n, positive);
    let x = Var::from_vec(base.clone(), dims, &Device::Cpu).unwrap();
    let grads = loss(x.as_tensor(), &f).unwrap().backward().unwrap();
    let g = grads.get(x.as_tensor()).expect("no gradient");
    assert_eq!(g.dims(), dims, "gradient shape");
    let analytic = g.flatten_all().unwrap().to_vec1::<f64>().unwrap();
    // A coarse tolerance is for inputs rounded to f32: steps above the rounding.
    let eps = if tol > 1e-5 { 1e-3 } else { 1e-6 };
    let at = |p: Vec<f64>| {
        let t = Tensor::from_vec(p, dims, &Device::Cpu).unwrap();
        loss(&t, &f).unwrap().to_scalar::<f64>().unwrap()
    };
    for i in 0..n {
        let (mut p, mut m) = (base.clone(), base.clone());
        p[i] += eps;
        m[i] -= eps;
        let num = scale * (at(p) - at(m)) / (2.0 * eps);
        let err = (analytic[i] - num).abs() / (1.0 + num.abs());
        assert!(err < tol, "element {i}: backward {} vs {num}", analytic[i]);
    }
}

/// A flat input's first elements as shape `s1` and the next as `s2`: ops
/// with two differentiable inputs take both from the one variable.
fn split(x: &Tensor, s1: &[usize], s2: &[usize]) -> Result<(Tensor, Tensor)> {
    let (k, m) = (s1.iter().product(), s2.iter().product());
    let flat = x.flatten_all()?;
    Ok((
        flat.narrow(0, 0, k)?.reshape(s1)?,
        flat.narrow(0, k, m)?.reshape(s2)?,
    ))
}

macro_rules! cases {
    ($($name:ident: $dims:expr, $positive:expr, $f:expr;)*) => {$(
        #[test]
        fn $name() {
            check(&$dims, $positive, 1e-6, 1.0, $f);
        }
    )*};
}

cases! {
    add: [2, 3], false, |x| x + x.sin()?;
    add_to_itself: [2, 3], false, |x| x + x;
    sub: [2, 3], false, |x| x.sqr()? - x;
    mul: [2, 3], false, |x| x * x.cos()?;
    div: [2, 3], false, |x| x.sin()? / (x.sqr()? + 2.0)?;
    maximum: [2, 3], false, |x| x.maximum(&x.neg()?.affine(0.5, 0.1)?);
    minimum: [2, 3], false, |x| x.minimum(&x.neg()?.affine(0.5, 0.1)?);
    where_cond: [2, 3], false, |x| x.ge(0.0)?.where_cond(&x.sqr()?, &x.neg()?);
    conv1d: [12], false, |x| {
        let (a, k) = split(x, &[1, 2, 3], &[1, 2, 3])?;
        a.conv1d(&k, 1, 1, 1, 1)
    };
    conv2d: [26], false, |x| {
        let (a, k) = split(x, &[1, 2, 3, 3], &[1, 2, 2, 2])?;
        a.conv2d(&k, 0, 1, 1, 1)
    };
    conv_transpose2d: [13], false, |x| {
        let (a, k) = split(x, &[1, 1, 3, 3], &[1, 1, 2, 2])?;
        a.conv_transpose2d(&k, 0, 0, 1, 1)
    };
    avg_pool2d: [1, 1, 4, 4], false, |x| x.avg_pool2d(2);
    index_add: [9], false, |x| {
        let (init, src) = split(x, &[3, 2], &[3, 1])?;
        let ids = Tensor::new(&[1u32], x.device())?;
        init.index_add(&ids, &src, 1)
    };
    matmul: [3, 4], false, |x| x.matmul(&x.t()?);
    cat: [2, 3], false, |x| Tensor::cat(&[x, &x.sqr()?], 1);
    broadcast: [1, 3], false, |x| x.broadcast_as((2, 3))?.sqr();
    sum_keepdim: [2, 3], false, |x| x.sqr()?.sum_keepdim(1);
    max_keepdim: [2, 3], false, |x| x.max_keepdim(1);
    min_keepdim: [2, 3], false, |x| x.min_keepdim(0);
    copy: [2, 3], false, |x| x.copy()?.sqr();
    affine: [2, 3], false, |x| x.affine(1.5, -0.5);
    log: [2, 3], true, |x| x.log();
    sin: [2, 3], false, |x| x.sin();
    cos: [2, 3], false, |x| x.cos();
    tanh: [2, 3], false, |x| x.tanh();
    abs: [2, 3], false, |x| x.abs();
    exp: [2, 3], false, |x| x.exp();
    neg: [2, 3], false, |x| x.neg()?.sqr();
    recip: [2, 3], true, |x| x.recip();
    sqr: [2, 3], false, |x| x.sqr();
    sqrt: [2, 3], true, |x| x.sqrt();
    narrow: [2, 4], false, |x| x.narrow(1, 1, 2)?.sqr();
    reshape: [2, 3], false, |x| x.reshape((3, 2))?.sqr();
    gelu: [2, 3], false, |x| x.gelu();
    erf: [2, 3], false, |x| x.erf();
    gelu_erf: [2, 3], false, |x| x.gelu_erf();
    relu: [2, 3], false, |x| x.relu();
    silu: [2, 3], false, |x| x.silu();
    elu: [2, 3], false, |x| x.elu(0.7);
    powf: [2, 3], true, |x| x.powf(1.7);
    transpose: [2, 3], false, |x| x.t()?.sqr();
    permute: [2, 3, 2], false, |x| x.permute((2, 0, 1))?.sqr();
    // Views pass their gradient on as views: a chain of them, and an op under one.
    permute_of_permute: [2, 3, 2], false, |x| {
        x.sqr()?.permute((2, 0, 1))?.t()?.permute((1, 0, 2))?.sin()
    };
    custom_op_under_a_transpose: [9], false, |x| {
        let (a, b) = split(x, &[2, 3], &[3])?;
        train::nn::ops::add_bias(&a, &b)?.t()?.sqr()
    };
    custom_op1_sigmoid: [2, 3], false, candle_nn::ops::sigmoid;
    custom_op2_add_bias: [9], false, |x| {
        let (a, b) = split(x, &[2, 3], &[3])?;
        train::nn::ops::add_bias(&a, &b)
    };
    custom_op3_layer_norm: [14], false, |x| {
        let (a, wb) = split(x, &[2, 4], &[6])?;
        let (w, b) = (wb.narrow(0, 0, 3)?, wb.narrow(0, 3, 3)?);
        let a = a.narrow(1, 0, 3)?.contiguous()?;
        train::nn::ops::layer_norm(&a, &w, &b, 1e-5)?.sqr()
    };
}

/// The f32 round trip loses precision: coarser differences and tolerance.
#[test]
fn to_dtype() {
    check(&[2, 3], false, 1e-4, 1.0, |x| {
        x.to_dtype(DType::F32)?.sqr()?.to_dtype(DType::F64)
    });
}

/// Upstream's max-pool backward multiplies the upsampled gradient by the
/// share of maxima in the window instead of dividing by their count.
#[test]
fn max_pool2d_keeps_upstreams_scale() {
    check(&[1, 1, 4, 4], false, 1e-6, 0.25, |x| x.max_pool2d(2));
}

/// A gradient that arrives as a strided view (transpose, narrow, broadcast,
/// permute) is handed back contiguous, as the zeroed sum was: callers see the
/// layout they saw.
#[test]
fn first_contributions_are_stored_contiguous() -> Result<()> {
    let x = Var::from_vec(input(6, false), (2, 3), &Device::Cpu)?;
    for y in [
        x.as_tensor().t()?.sqr()?.sum_all()?,
        x.as_tensor().narrow(1, 0, 2)?.sum_all()?,
        x.as_tensor().sum_keepdim(D::Minus1)?.sum_all()?,
        x.as_tensor()
            .reshape((2, 3, 1))?
            .permute((2, 0, 1))?
            .sqr()?
            .sum_all()?,
    ] {
        let grads = y.backward()?;
        assert!(grads.get(x.as_tensor()).unwrap().is_contiguous());
    }
    Ok(())
}

/// The third patch: `utils::without_barrier_pool` runs this thread's
/// element-wise ops inline (as the pool's workers do), to the same values,
/// and restores the setting afterwards, also when its closure panics.
#[test]
fn without_barrier_pool_runs_inline_to_the_same_values_and_restores() -> Result<()> {
    use candle_core::utils::{barrier_pool_inline, without_barrier_pool};
    // Above candle's 64k-element threshold for splitting over the pool.
    let n = 200_000;
    let x = Tensor::from_vec(input(n, false), n, &Device::Cpu)?.to_dtype(DType::F32)?;
    let f = |x: &Tensor| -> Result<Vec<f32>> { ((x * 1.5)? + x.exp()?)?.to_vec1() };
    assert!(!barrier_pool_inline());
    let pooled = f(&x)?;
    let inline = without_barrier_pool(|| {
        assert!(barrier_pool_inline());
        f(&x)
    })?;
    assert!(!barrier_pool_inline());
    assert_eq!(pooled, inline);
    let nested = without_barrier_pool(|| without_barrier_pool(|| 1) + barrier_pool_inline() as i32);
    assert_eq!(nested, 2, "an inner call leaves the outer one inline");
    let caught = std::panic::catch_unwind(|| without_barrier_pool(|| panic!("in the closure")));
    assert!(caught.is_err());
    assert!(!barrier_pool_inline(), "restored after a panic");
    Ok(())
}

/// The tiled transposed copy (PATCH.md item 3): a view with its last two
/// dims swapped (a transposed weight's gradient) is copied in tiles; every
/// entry lands where the generic strided gather puts it, across tile edges,
/// with batch dims, size-1 dims and an offset into the storage; and so does
/// a `[N, C, H, W]` view of a channels-last buffer (the CNN's output).
#[test]
fn transposed_views_copy_to_the_same_entries() -> Result<()> {
    let dev = Device::Cpu;
    for dims in [
        vec![70, 33],
        vec![1, 40],
        vec![3, 5, 37],
        vec![2, 1, 33, 65],
    ] {
        let n: usize = dims.iter().product();
        let base = Tensor::arange(0u32, n as u32 + 7, &dev)?.narrow(0, 7, n)?;
        let k = dims.len();
        let t = base.reshape(dims.as_slice())?.transpose(k - 2, k - 1)?;
        let got = t.contiguous()?.flatten_all()?.to_vec1::<u32>()?;
        // The entry at (.., i, j) of the view is the base's (.., j, i).
        let (r, c) = (dims[k - 1], dims[k - 2]);
        let want: Vec<u32> = (0..n)
            .map(|e| {
                let (b, i, j) = (e / (r * c), e / c % r, e % c);
                (7 + b * r * c + j * r + i) as u32
            })
            .collect();
        assert_eq!(got, want, "{dims:?}");
        let f = t
            .to_dtype(DType::F32)?
            .contiguous()?
            .flatten_all()?
            .to_vec1::<f32>()?;
        assert_eq!(f, want.iter().map(|&v| v as f32).collect::<Vec<_>>());
    }
    let (n, h, w, c) = (2, 3, 5, 37);
    let nhwc = Tensor::arange(0u32, (n * h * w * c) as u32, &dev)?.reshape((n, h, w, c))?;
    let got = nhwc
        .permute((0, 3, 1, 2))?
        .flatten_from(1)?
        .flatten_all()?
        .to_vec1::<u32>()?;
    let want: Vec<u32> = (0..n * c * h * w)
        .map(|e| {
            let (ni, ci, hi, wi) = (e / (c * h * w), e / (h * w) % c, e / w % h, e % w);
            (((ni * h + hi) * w + wi) * c + ci) as u32
        })
        .collect();
    assert_eq!(got, want, "channels last");
    Ok(())
}
