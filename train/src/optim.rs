//! Adam whose state can be saved and restored, so a resumed run continues
//! exactly where it stopped. Hand-written because candle's `AdamW` keeps
//! its moments private (nothing to checkpoint); the update is PyTorch's
//! Adam without weight decay.

use crate::nn::ops::{adam_step, AdamStep};
use anyhow::{Context, Result};
use candle_core::backprop::GradStore;
use candle_core::{Tensor, Var};
use candle_nn::VarMap;
use std::collections::HashMap;
use std::path::Path;

pub struct Adam {
    /// Parameters sorted by name: a fixed order makes runs repeatable.
    vars: Vec<(String, Var)>,
    m: Vec<Tensor>,
    v: Vec<Tensor>,
    pub step: u64,
    pub lr: f64,
    pub beta1: f64,
    pub beta2: f64,
    pub eps: f64,
}

impl Adam {
    pub fn new(varmap: &VarMap, lr: f64) -> Result<Adam> {
        Self::new_filtered(varmap, lr, |_| true)
    }

    /// Adam over the parameters whose name passes `train` (the others stay frozen).
    pub fn new_filtered(varmap: &VarMap, lr: f64, train: impl Fn(&str) -> bool) -> Result<Adam> {
        let mut vars: Vec<(String, Var)> = varmap
            .data()
            .lock()
            .unwrap()
            .iter()
            .filter(|(k, _)| train(k))
            .map(|(k, v)| (k.clone(), v.clone()))
            .collect();
        vars.sort_by(|a, b| a.0.cmp(&b.0));
        let zeros = |(_, v): &(String, Var)| v.as_tensor().zeros_like();
        Ok(Adam {
            m: vars.iter().map(zeros).collect::<candle_core::Result<_>>()?,
            v: vars.iter().map(zeros).collect::<candle_core::Result<_>>()?,
            vars,
            step: 0,
            lr,
            beta1: 0.9,
            beta2: 0.999,
            eps: 1e-8,
        })
    }

    /// The parameters, in the optimiser's order.
    pub fn vars(&self) -> Vec<Var> {
        self.vars.iter().map(|(_, v)| v.clone()).collect()
    }

    /// One update from `grads`; parameters without a gradient are left alone.
    pub fn step(&mut self, grads: &GradStore) -> Result<()> {
        self.step_scaled(grads, None)
    }

    /// One update from `grads` clipped to the global norm `max_norm`
    /// (PyTorch's `clip_grad_norm_` then `step`), `norm` being their norm
    /// (`nn::grad_norm`). The scaling happens inside the update's pass.
    pub fn step_clipped(&mut self, grads: &GradStore, norm: f64, max_norm: f64) -> Result<()> {
        self.step_scaled(grads, crate::nn::clip_coef(norm, max_norm))
    }

    fn step_scaled(&mut self, grads: &GradStore, grad_scale: Option<f64>) -> Result<()> {
        self.step += 1;
        let t = self.step as i32;
        let k = AdamStep {
            beta1: self.beta1,
            beta2: self.beta2,
            c1: 1.0 - self.beta1.powi(t),
            c2: 1.0 - self.beta2.powi(t),
            eps: self.eps,
            lr: self.lr,
            grad_scale,
        };
        for (i, (_, var)) in self.vars.iter().enumerate() {
            let Some(g) = grads.get(var.as_tensor()) else {
                continue;
            };
            adam_step(var, &mut self.m[i], &mut self.v[i], g, &k)?;
        }
        Ok(())
    }

    /// Moments as safetensors (`m.NAME`, `v.NAME`) plus the step count.
    pub fn save(&self, path: &Path) -> Result<()> {
        let mut map: HashMap<String, Tensor> = HashMap::new();
        for (i, (name, _)) in self.vars.iter().enumerate() {
            map.insert(format!("m.{name}"), self.m[i].clone());
            map.insert(format!("v.{name}"), self.v[i].clone());
        }
        map.insert(
            "step".into(),
            Tensor::new(&[self.step as f32], &candle_core::Device::Cpu)?,
        );
        render::atomic::write_atomic_with(path, |tmp| {
            candle_core::safetensors::save(&map, tmp)
                .with_context(|| format!("writing {}", tmp.display()))
        })
    }

    /// Moments and step count from `save`'s file: this run's own (a resume)
    /// or another's (a fine-tune that keeps Adam's state, where fresh moments
    /// would move every parameter by about `lr` in the first steps, whatever
    /// its gradient). Every parameter must find its moments with its shape:
    /// fresh moments under a restored step count would get the wrong bias
    /// correction.
    pub fn load(&mut self, path: &Path) -> Result<()> {
        let map = candle_core::safetensors::load(path, &candle_core::Device::Cpu)
            .with_context(|| format!("loading {}", path.display()))?;
        for (i, (name, var)) in self.vars.iter().enumerate() {
            let get = |k: String| {
                let t = map
                    .get(&k)
                    .with_context(|| format!("{}: no tensor {k}", path.display()))?;
                if t.dims() != var.dims() {
                    anyhow::bail!(
                        "{}: {k} has shape {:?}, parameter {name} has {:?}",
                        path.display(),
                        t.dims(),
                        var.dims()
                    );
                }
                // Moments live where their parameter does (any device).
                Ok(t.to_device(var.device())?)
            };
            self.m[i] = get(format!("m.{name}"))?;
            self.v[i] = get(format!("v.{name}"))?;
        }
        let step = map
            .get("step")
            .with_context(|| format!("{}: no step", path.display()))?;
        self.step = step.to_vec1::<f32>()?[0] as u64;
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{DType, Device};
    use candle_nn::Optimizer;

    fn problem(seed: u64) -> (VarMap, ()) {
        let (vm, vb) = crate::nn::seeded_var_builder(seed, &Device::Cpu);
        vb.get_with_hints((3, 2), "w", candle_nn::Init::Const(0.5))
            .unwrap();
        (vm, ())
    }

    fn loss(vm: &VarMap) -> Tensor {
        let w = vm
            .get(
                (3, 2),
                "w",
                candle_nn::Init::Const(0.0),
                DType::F32,
                &Device::Cpu,
            )
            .unwrap();
        let x = Tensor::new(&[[1f32, 2.0, -1.0], [0.5, -0.3, 2.0]], &Device::Cpu).unwrap();
        (x.matmul(&w).unwrap() - 1.0)
            .unwrap()
            .sqr()
            .unwrap()
            .mean_all()
            .unwrap()
    }

    /// A leaf's gradient can reference the forward graph (here: d(w·w)/dw =
    /// 2w through the tracked `w`); the moments kept across updates must
    /// not, or each update's graph would stay alive (a leak of ~130 MB per
    /// Meta-RL update before this).
    #[test]
    fn moments_hold_no_graph() {
        let (vm, _) = problem(0);
        let mut opt = Adam::new(&vm, 0.05).unwrap();
        let w = vm.all_vars().pop().unwrap();
        let grads = w
            .as_tensor()
            .sqr()
            .unwrap()
            .sum_all()
            .unwrap()
            .backward()
            .unwrap();
        assert!(grads.get(w.as_tensor()).unwrap().track_op(), "the premise");
        opt.step(&grads).unwrap();
        assert!(!opt.m[0].track_op() && !opt.v[0].track_op());
    }

    /// `step_clipped` is `clip_grad_norm_` then `step`: the same bits as
    /// a step on gradients scaled beforehand, and a plain step below the limit.
    #[test]
    fn step_clipped_is_a_step_on_clipped_gradients() {
        for max_norm in [0.01, 1e6] {
            let (vm_a, _) = problem(0);
            let (vm_b, _) = problem(0);
            let mut a = Adam::new(&vm_a, 0.05).unwrap();
            let mut b = Adam::new(&vm_b, 0.05).unwrap();
            for _ in 0..3 {
                let ga = loss(&vm_a).backward().unwrap();
                let norm = crate::nn::grad_norm(&ga, &a.vars()).unwrap();
                a.step_clipped(&ga, norm, max_norm).unwrap();
                let mut gb = loss(&vm_b).backward().unwrap();
                if let Some(coef) = crate::nn::clip_coef(norm, max_norm) {
                    for v in b.vars() {
                        let g = gb.get(v.as_tensor()).unwrap().affine(coef, 0.0).unwrap();
                        gb.insert(v.as_tensor(), g);
                    }
                }
                b.step(&gb).unwrap();
            }
            let w = |vm: &VarMap| {
                vm.all_vars()[0]
                    .flatten_all()
                    .unwrap()
                    .to_vec1::<f32>()
                    .unwrap()
            };
            assert_eq!(w(&vm_a), w(&vm_b), "max norm {max_norm}");
        }
    }

    #[test]
    fn matches_candles_adam_and_resumes_exactly() {
        let (vm_a, _) = problem(0);
        let (vm_b, _) = problem(0);
        let mut ours = Adam::new(&vm_a, 0.05).unwrap();
        let mut theirs = candle_nn::AdamW::new(
            vm_b.all_vars(),
            candle_nn::ParamsAdamW {
                lr: 0.05,
                weight_decay: 0.0,
                ..Default::default()
            },
        )
        .unwrap();
        for _ in 0..5 {
            ours.step(&loss(&vm_a).backward().unwrap()).unwrap();
            theirs.step(&loss(&vm_b).backward().unwrap()).unwrap();
        }
        let (a, b) = (
            loss(&vm_a).to_scalar::<f32>().unwrap(),
            loss(&vm_b).to_scalar::<f32>().unwrap(),
        );
        assert!((a - b).abs() < 1e-6, "{a} vs {b}");

        // 3 steps, save, restore into a fresh optimiser, 3 more == 6 straight.
        let dir = tempfile::tempdir().unwrap();
        let (vm_c, _) = problem(0);
        let mut c = Adam::new(&vm_c, 0.05).unwrap();
        for _ in 0..3 {
            c.step(&loss(&vm_c).backward().unwrap()).unwrap();
        }
        c.save(&dir.path().join("opt.safetensors")).unwrap();
        let mut c2 = Adam::new(&vm_c, 0.05).unwrap();
        c2.load(&dir.path().join("opt.safetensors")).unwrap();
        assert_eq!(c2.step, 3);
        for _ in 0..3 {
            c2.step(&loss(&vm_c).backward().unwrap()).unwrap();
        }
        let (vm_d, _) = problem(0);
        let mut d = Adam::new(&vm_d, 0.05).unwrap();
        for _ in 0..6 {
            d.step(&loss(&vm_d).backward().unwrap()).unwrap();
        }
        assert_eq!(
            loss(&vm_c).to_scalar::<f32>().unwrap(),
            loss(&vm_d).to_scalar::<f32>().unwrap()
        );
    }

    #[test]
    fn loads_another_runs_moments_or_names_what_is_missing() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("opt.safetensors");
        let (vm, _) = problem(0);
        let mut a = Adam::new(&vm, 0.05).unwrap();
        for _ in 0..4 {
            a.step(&loss(&vm).backward().unwrap()).unwrap();
        }
        a.save(&path).unwrap();

        let (vm_b, _) = problem(1);
        let mut b = Adam::new(&vm_b, 0.05).unwrap();
        b.load(&path).unwrap();
        assert_eq!(b.step, 4);
        let flat = |t: &Tensor| t.flatten_all().unwrap().to_vec1::<f32>().unwrap();
        assert_eq!(flat(&b.m[0]), flat(&a.m[0]));
        assert_eq!(flat(&b.v[0]), flat(&a.v[0]));
        assert!(flat(&b.v[0]).iter().any(|&x| x > 0.0), "the premise");

        // A parameter the file does not know, and one whose shape differs,
        // are refused naming the file.
        for (vars, says) in [
            (&[("w", &[3usize, 2][..]), ("extra", &[2][..])][..], "extra"),
            (&[("w", &[2, 2][..])][..], "shape"),
        ] {
            let (vm, _) = crate::nn::seeded_var_builder(2, &Device::Cpu);
            for (name, shape) in vars {
                vm.get(
                    *shape,
                    name,
                    candle_nn::Init::Const(0.0),
                    DType::F32,
                    &Device::Cpu,
                )
                .unwrap();
            }
            let mut opt = Adam::new(&vm, 0.05).unwrap();
            let err = format!("{:#}", opt.load(&path).unwrap_err());
            assert!(
                err.contains(says) && err.contains("opt.safetensors"),
                "{err}"
            );
        }
    }
}
