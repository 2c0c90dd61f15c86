//! Gradient utilities candle lacks: the global norm over a `GradStore` and its
//! clipping coefficient, and the "every parameter got a gradient" check that
//! catches candle ops which silently drop gradients (candle_nn::LayerNorm,
//! ops::layer_norm/rms_norm/softmax_last_dim/sdpa).

use candle_core::backprop::GradStore;
use candle_core::{DType, Result, Var};
use candle_nn::VarMap;

/// The global L2 norm of the gradients of `vars` (vars without one are
/// skipped), as PyTorch's `clip_grad_norm_` measures it. The per-tensor sums
/// are added smallest first, so the total does not depend on the order of
/// `vars` (e.g. a HashMap's `all_vars`) and clipped runs are bit-reproducible.
pub fn grad_norm(grads: &GradStore, vars: &[Var]) -> Result<f64> {
    let mut parts = Vec::with_capacity(vars.len());
    for v in vars {
        if let Some(g) = grads.get(v.as_tensor()) {
            parts.push(super::ops::sq_norm(g)?);
        }
    }
    parts.sort_by(f64::total_cmp);
    Ok(parts.iter().sum::<f64>().sqrt())
}

/// PyTorch's `clip_grad_norm_` as a coefficient: every gradient is to be
/// scaled by `max_norm / (total + 1e-6)` when the global norm `total`
/// exceeds `max_norm` (`Adam::step_clipped` does it inside its pass), else
/// `None`. A non-finite total scales nothing (the caller should skip the
/// step); PyTorch would instead poison every gradient with NaN.
pub fn clip_coef(total: f64, max_norm: f64) -> Option<f64> {
    (total.is_finite() && total > max_norm).then(|| max_norm / (total + 1e-6))
}

/// Names (sorted) of the parameters in `varmap` whose gradient is missing from `grads`
/// or exactly zero everywhere. Empty ⇒ every parameter receives a gradient.
///
/// Note: some parameters are zero-gradient by mathematics, not by bug — e.g. the key
/// part of an attention in-projection bias (softmax is shift-invariant). Such slices are
/// fine as long as the whole tensor is not zero, which is what this checks.
pub fn grads_all_nonzero(grads: &GradStore, varmap: &VarMap) -> Vec<String> {
    let data = varmap.data().lock().unwrap();
    let mut bad: Vec<String> = data
        .iter()
        .filter(|(_, v)| match grads.get(v.as_tensor()) {
            None => true,
            Some(g) => g
                .to_dtype(DType::F64)
                .and_then(|g| g.abs()?.max_all()?.to_scalar::<f64>())
                .map(|m| m == 0.0 || !m.is_finite())
                .unwrap_or(true),
        })
        .map(|(k, _)| k.clone())
        .collect();
    bad.sort();
    bad
}

/// Test helper: compare the analytic gradient of a scalar `loss` w.r.t. `var` against
/// central finite differences (f64 vars). Returns the worst `|a-n| / (1 + |n|)`.
/// Optimiser steps whose loss or gradient norm is not finite are skipped
/// (and logged) instead of poisoning Adam's moments; `MAX_IN_A_ROW` in a
/// row stop the run, naming the step. One guard per run, shared by every
/// training stage.
#[derive(Clone, Debug, Default)]
pub struct SkipNonFinite {
    /// Steps skipped so far.
    pub skipped: usize,
    in_a_row: usize,
}

impl SkipNonFinite {
    pub const MAX_IN_A_ROW: usize = 10;

    /// A guard that has skipped `skipped` steps already (a resumed run).
    pub fn resumed(skipped: usize) -> SkipNonFinite {
        SkipNonFinite {
            skipped,
            in_a_row: 0,
        }
    }

    /// Whether the step `at` ("update 12", "step 40") may be taken, given
    /// its named values (losses, the gradient norm). An error after
    /// `MAX_IN_A_ROW` non-finite steps in a row; `last_good` says where the
    /// last good checkpoint is.
    pub fn check(
        &mut self,
        at: &str,
        values: &[(&str, f64)],
        last_good: impl FnOnce() -> String,
    ) -> anyhow::Result<bool> {
        let Some((name, v)) = values.iter().find(|(_, v)| !v.is_finite()) else {
            self.in_a_row = 0;
            return Ok(true);
        };
        self.skipped += 1;
        self.in_a_row += 1;
        log::warn!("{at}: the {name} is {v}; step skipped");
        if self.in_a_row >= Self::MAX_IN_A_ROW {
            anyhow::bail!(
                "{} non-finite steps in a row, the last at {at} (the {name} is {v}); {}",
                self.in_a_row,
                last_good()
            );
        }
        Ok(false)
    }
}

#[cfg(test)]
pub(crate) fn max_fd_error(
    var: &Var,
    loss: &dyn Fn() -> Result<candle_core::Tensor>,
    eps: f64,
) -> Result<f64> {
    let analytic = loss()?.backward()?;
    let analytic = match analytic.get(var.as_tensor()) {
        Some(g) => g.flatten_all()?.to_vec1::<f64>()?,
        None => candle_core::bail!("no gradient for var"),
    };
    let shape = var.shape().clone();
    let base = var.as_tensor().flatten_all()?.to_vec1::<f64>()?;
    let mut worst = 0f64;
    for i in 0..base.len() {
        let mut p = base.clone();
        p[i] += eps;
        var.set(&candle_core::Tensor::from_vec(
            p.clone(),
            shape.clone(),
            var.device(),
        )?)?;
        let lp = loss()?.to_scalar::<f64>()?;
        p[i] -= 2.0 * eps;
        var.set(&candle_core::Tensor::from_vec(
            p,
            shape.clone(),
            var.device(),
        )?)?;
        let lm = loss()?.to_scalar::<f64>()?;
        let num = (lp - lm) / (2.0 * eps);
        worst = worst.max((analytic[i] - num).abs() / (1.0 + num.abs()));
    }
    var.set(&candle_core::Tensor::from_vec(base, shape, var.device())?)?;
    Ok(worst)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::nn::seeded_var_builder;
    use candle_core::{Device, Tensor};
    use candle_nn::Init;

    #[test]
    fn grad_norm_and_clip_coef_follow_pytorch() -> Result<()> {
        let a = Var::from_tensor(&Tensor::new(&[1f32, 2.], &Device::Cpu)?)?;
        let b = Var::from_tensor(&Tensor::new(&[[3f32], [4.]], &Device::Cpu)?)?;
        let unused = Var::from_tensor(&Tensor::new(&[5f32], &Device::Cpu)?)?;
        // loss = 3·Σa + 4·Σb: gradients [3, 3] and [[4], [4]], norm sqrt(18 + 32).
        let loss = ((a.as_tensor().sum_all()? * 3.0)? + (b.as_tensor().sum_all()? * 4.0)?)?;
        let g = loss.backward()?;
        let vars = vec![a.clone(), unused, b.clone()];
        let total = grad_norm(&g, &vars)?;
        assert!((total - 50f64.sqrt()).abs() < 1e-12);
        // The order of the vars does not change a bit of it.
        assert_eq!(grad_norm(&g, &[b, a])?.to_bits(), total.to_bits());
        let coef = clip_coef(total, 0.5).unwrap();
        assert!(
            (coef * total - 0.5).abs() < 1e-6,
            "norm after clip {}",
            coef * total
        );
        assert_eq!(clip_coef(total, 10.0), None);
        assert_eq!(clip_coef(f64::NAN, 0.5), None);
        assert_eq!(clip_coef(f64::INFINITY, 0.5), None);
        Ok(())
    }

    #[test]
    fn reports_unused_and_zero_grad_params() -> Result<()> {
        let (vm, vb) = seeded_var_builder(0, &Device::Cpu);
        let used = vb.get_with_hints(3, "used", Init::Const(1.0))?;
        let zero = vb.get_with_hints(3, "zero", Init::Const(1.0))?;
        let _unused = vb.get_with_hints(3, "unused", Init::Const(1.0))?;
        let loss = (used.sum_all()? + (zero * 0.0)?.sum_all()?)?;
        let g = loss.backward()?;
        assert_eq!(
            grads_all_nonzero(&g, &vm),
            vec!["unused".to_string(), "zero".to_string()]
        );
        Ok(())
    }

    #[test]
    fn detects_candle_layer_norm_dropping_gradients() -> Result<()> {
        // The library note this module exists for (docs/PROTOCOL.md §Library notes):
        // candle_nn::LayerNorm::forward (contiguous input, with bias) has no backward.
        // If candle fixes it, this test tells us.
        let (vm, vb) = seeded_var_builder(0, &Device::Cpu);
        let ln = candle_nn::layer_norm(4, 1e-5, vb.pp("ln"))?;
        let x = Tensor::new(&[[1f32, 2., 3., 5.], [0., -1., 2., 1.]], &Device::Cpu)?;
        let c = Tensor::new(&[[1f32, -2., 3., 0.5], [0.3, 1., -1., 2.]], &Device::Cpu)?;
        let y = candle_core::Module::forward(&ln, &x)?;
        let g = (y * c)?.sum_all()?.backward()?;
        let bad = grads_all_nonzero(&g, &vm);
        assert!(
            !bad.is_empty(),
            "candle's LayerNorm now has gradients: {bad:?}"
        );
        Ok(())
    }

    #[test]
    fn non_finite_steps_are_skipped_and_ten_in_a_row_stop_naming_the_last() {
        let mut g = SkipNonFinite::default();
        let ok = |n: f64| [("loss", 1.0), ("gradient norm", n)];
        assert!(g.check("step 1", &ok(2.0), String::new).unwrap());
        assert!(!g.check("step 2", &ok(f64::NAN), String::new).unwrap());
        // A good step resets the run of bad ones.
        assert!(g.check("step 3", &ok(2.0), String::new).unwrap());
        for i in 0..SkipNonFinite::MAX_IN_A_ROW - 1 {
            let at = format!("step {}", 4 + i);
            assert!(!g
                .check(&at, &[("loss", f64::INFINITY)], String::new)
                .unwrap());
        }
        let e = g
            .check("step 99", &ok(f64::NAN), || {
                "the last good one is c/".into()
            })
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("10 non-finite steps in a row") && e.contains("step 99"),
            "{e}"
        );
        assert!(e.contains("gradient norm") && e.contains("c/"), "{e}");
        assert_eq!(g.skipped, 11);
    }
}
