//! Reproducible re-initialisation of a `VarMap` filled by a plain
//! `VarBuilder::from_varmap` (candle's unseeded RNG). Kept apart from `init.rs`
//! because it must guess each variable's role from its name and shape.

use candle_core::{DType, Result};
use candle_nn::VarMap;

use super::init::{param_rng, pytorch_linear_init, sample_init, sorted_vars, xavier_uniform};

/// Re-draw, in place and reproducibly, the variables of a `VarMap` that was filled by a
/// plain `VarBuilder::from_varmap` (i.e. from candle's unseeded RNG). Prefer
/// [`super::seeded_var_builder`], which honours each layer's own init hint exactly; this is for
/// models already built. The init hints are gone by now, so the rule is by name/shape:
///
/// - constant tensors (all elements equal: LayerNorm 1/0, zero biases; a single element
///   only if exactly 0 or 1) are kept;
/// - `*in_proj_weight` → Xavier-uniform; GRU `weight_ih|weight_hh|bias_ih|bias_hh`
///   (optionally `_l0`…) → U(±1/√h), h = rows/3 (PyTorch);
/// - other rank ≥ 2 (Linear, Conv, Embedding) → U(±1/√fan_in), fan_in = dims[1]·∏dims[2..];
/// - rank 1 with a sibling `<prefix>.weight` of rank ≥ 2 → U(±1/√fan_in(sibling));
/// - anything else (free learned vectors) → U(±1/√n).
///
/// Values depend only on `(seed, name, shape)`: same seed ⇒ bit-identical weights.
pub fn seed_varmap(varmap: &VarMap, seed: u64) -> Result<()> {
    let vars = sorted_vars(varmap);
    let shapes: std::collections::HashMap<&str, Vec<usize>> = vars
        .iter()
        .map(|(k, v)| (k.as_str(), v.dims().to_vec()))
        .collect();
    let fan_in = |d: &[usize]| (d[1] * d[2..].iter().product::<usize>()).max(1);
    for (name, var) in &vars {
        let t = var.as_tensor();
        let flat = t.flatten_all()?.to_dtype(DType::F64)?;
        let (lo, hi) = (
            flat.min(0)?.to_scalar::<f64>()?,
            flat.max(0)?.to_scalar::<f64>()?,
        );
        // A single element is "equal" to itself: treat it as a constant only when it is
        // exactly 0 or 1 (Const hints), so e.g. a value head's random [1] bias is re-drawn.
        let constant = match t.elem_count() {
            0 => true,
            1 => lo == 0.0 || lo == 1.0,
            _ => lo == hi,
        };
        if constant {
            continue;
        }
        let dims = t.dims();
        let leaf = name.rsplit('.').next().unwrap_or(name);
        let gru = ["weight_ih", "weight_hh", "bias_ih", "bias_hh"]
            .iter()
            .any(|g| leaf == *g || leaf.starts_with(&format!("{g}_l")));
        let init = if leaf == "in_proj_weight" && dims.len() == 2 {
            xavier_uniform(dims[1], dims[0])
        } else if gru {
            pytorch_linear_init(dims[0] / 3)
        } else if dims.len() >= 2 {
            pytorch_linear_init(fan_in(dims))
        } else {
            let sibling = match name.rsplit_once('.') {
                Some((prefix, _)) => format!("{prefix}.weight"),
                None => "weight".to_string(),
            };
            match shapes.get(sibling.as_str()) {
                Some(d) if d.len() >= 2 => pytorch_linear_init(fan_in(d)),
                _ => pytorch_linear_init(t.elem_count()),
            }
        };
        let mut rng = param_rng(seed, name);
        var.set(&sample_init(
            &mut rng,
            t.shape(),
            init,
            t.dtype(),
            t.device(),
        )?)?;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;
    use candle_nn::{Init, VarBuilder};

    fn flat(varmap: &VarMap) -> Vec<(String, Vec<f32>)> {
        crate::nn::var_values(varmap).unwrap()
    }

    #[test]
    fn seed_varmap_is_reproducible_and_keeps_constants() {
        let make = |seed: u64| {
            let vm = VarMap::new();
            let vb = VarBuilder::from_varmap(&vm, DType::F32, &Device::Cpu);
            candle_nn::linear(6, 4, vb.pp("fc")).unwrap();
            candle_nn::linear(4, 1, vb.pp("value")).unwrap(); // random [1] bias
            vb.get_with_hints(3, "ln.weight", Init::Const(1.0)).unwrap();
            vb.get_with_hints(
                5,
                "tok",
                Init::Randn {
                    mean: 0.0,
                    stdev: 1.0,
                },
            )
            .unwrap();
            seed_varmap(&vm, seed).unwrap();
            flat(&vm)
        };
        let (a, b, c) = (make(7), make(7), make(8));
        assert_eq!(a, b); // candle's own random init is fully overwritten
        assert_eq!(a.len(), 6);
        assert_ne!(a[0].1, c[0].1);
        let get =
            |v: &Vec<(String, Vec<f32>)>, k: &str| v.iter().find(|x| x.0 == k).unwrap().1.clone();
        assert_eq!(get(&a, "ln.weight"), vec![1.0; 3]);
        let bound = 1.0 / 6f32.sqrt(); // fc.bias uses fc.weight's fan_in
        assert!(get(&a, "fc.weight")
            .iter()
            .chain(get(&a, "fc.bias").iter())
            .all(|v| v.abs() <= bound));
    }
}
