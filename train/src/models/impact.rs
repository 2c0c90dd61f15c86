//! The paper's core module (Sec. 4.2): the `ActionImpactEncoder` turns the
//! observed state change into an embedding *per action*. One GRU is shared
//! by all actions but each action has its own memory row, and after taking
//! a_{t-1} = a^i only row i is updated — so an action's embedding describes
//! what that action did, not which action it is. At t = 0 every row is the
//! same (zero); `End` gets a learned constant instead (the action-order
//! encoder's embedding). With `InitialEmbeddings::Learned` (not the paper's)
//! each row starts from a learned vector h0_i instead; the recurrent state
//! then holds `row - h0` so that a reset (zeroing) still means "start".
//!
//! Sec. 4.2 is followed where the reference code (KuoHaoZeng/AAP) differs:
//! there the shared GRU steps every row each step, feeding the untaken
//! rows a "nothing changed" input ([r_t, r_t]), and resets rows to one
//! trainable vector shared by all actions. Either way the move rows are
//! equal at t = 0, which is what `InitialEmbeddings::Learned` changes.

use super::config::{GoalKind, InitialEmbeddings, ModelConfig};
use super::encoders::GoalEmbedder;
use crate::nn::GruCell;
use crate::nn::{linear, Linear};
use candle_core::{DType, Result, Tensor, D};
use candle_nn::VarBuilder;

pub struct ActionImpactEncoder {
    /// f_t's first part: Linear([r_t, r_{t-1}]) → l.
    state_change: Linear,
    /// PointNav: the reference code's MLP over the agent's own readings
    /// [(ρ, cos φ, sin φ)_t, (ρ, cos φ, sin φ)_{t-1}] — the change of the
    /// GPS+compass shows an action's impact directly.
    agent_state: Option<(Linear, Linear)>,
    gru: GruCell,
    end_embedding: Option<Tensor>,
    /// h0 `[1, A, H]` (`InitialEmbeddings::Learned`).
    initial: Option<Tensor>,
    end_action: Option<usize>,
    num_actions: usize,
}

impl ActionImpactEncoder {
    pub fn new(vb: VarBuilder, cfg: &ModelConfig) -> Result<Self> {
        let agent_state = match cfg.goal {
            GoalKind::PointNav => Some((
                linear(6, AGENT_STATE, vb.pp("agent_state0"))?,
                linear(AGENT_STATE, AGENT_STATE, vb.pp("agent_state1"))?,
            )),
            _ => None,
        };
        let extra = if agent_state.is_some() {
            AGENT_STATE
        } else {
            0
        };
        let f_dim = cfg.state_change + GoalEmbedder::dim(cfg) + extra;
        let small_init = candle_nn::Init::Randn {
            mean: 0.0,
            stdev: 0.1,
        };
        Ok(ActionImpactEncoder {
            state_change: linear(
                2 * cfg.visual_features,
                cfg.state_change,
                vb.pp("state_change"),
            )?,
            agent_state,
            gru: GruCell::new(vb.pp("gru"), f_dim, cfg.impact)?,
            end_embedding: match cfg.end_action {
                Some(_) => Some(vb.get_with_hints(cfg.impact, "end_embedding", small_init)?),
                None => None,
            },
            initial: match cfg.initial_embeddings {
                InitialEmbeddings::Equal => None,
                InitialEmbeddings::Learned => Some(vb.get_with_hints(
                    (1, cfg.num_actions, cfg.impact),
                    "initial_embeddings",
                    small_init,
                )?),
            },
            end_action: cfg.end_action,
            num_actions: cfg.num_actions,
        })
    }

    /// The memory rows themselves: the state plus h0 where rows start learned.
    fn rows(&self, mem: &Tensor) -> Result<Tensor> {
        match &self.initial {
            Some(h0) => mem.broadcast_add(h0),
            None => Ok(mem.clone()),
        }
    }

    /// f_t = [Linear([r_t, r_{t-1}]), g_t, MLP(readings_t, readings_{t-1})],
    /// `[N, l + goal + 64]`; `gps` is the raw (ρ, φ) now and before (PointNav).
    pub fn state_change_feature(
        &self,
        r_t: &Tensor,
        r_prev: &Tensor,
        goal: Option<&Tensor>,
        gps: Option<(&Tensor, &Tensor)>,
    ) -> Result<Tensor> {
        let mut parts = vec![self
            .state_change
            .forward_relu(&Tensor::cat(&[r_t, r_prev], D::Minus1)?)?];
        if let Some(g) = goal {
            parts.push(g.clone());
        }
        if let (Some((l0, l1)), Some((now, before))) = (&self.agent_state, gps) {
            let x = Tensor::cat(&[readings(now)?, readings(before)?], D::Minus1)?;
            parts.push(l1.forward_relu(&l0.forward_relu(&x)?)?);
        }
        Tensor::cat(&parts, D::Minus1)
    }

    /// Updates memory row `prev_action[b]` of `mem` (`[B, A, H]`) with the
    /// shared GRU on `f` (`[B, F]`); rows where `valid[b]` is 0 (the first
    /// step of an episode) are left alone. Read and write go through a
    /// one-hot blend: candle's scatter backward is wrong (docs/PROTOCOL.md
    /// §Library notes).
    pub fn update(
        &self,
        mem: &Tensor,
        f: &Tensor,
        prev_action: &Tensor,
        valid: &Tensor,
    ) -> Result<Tensor> {
        self.update_projected(mem, &self.project(f)?, prev_action, valid)
    }

    /// The GRU's input projection of f (`[N, F]` → `[N, 3H]`), one matmul
    /// for all the steps of a sequence.
    pub fn project(&self, f: &Tensor) -> Result<Tensor> {
        self.gru.project_input(f)
    }

    /// `update` from an already projected f.
    pub fn update_projected(
        &self,
        mem: &Tensor,
        f_proj: &Tensor,
        prev_action: &Tensor,
        valid: &Tensor,
    ) -> Result<Tensor> {
        let onehot = one_hot(prev_action, self.num_actions, mem.dtype())?; // [B, A]
        let pick = onehot.unsqueeze(2)?; // [B, A, 1]
        let rows = self.rows(mem)?;
        let row = rows.broadcast_mul(&pick)?.sum(1)?; // [B, H]
        let new_row = self.gru.step(f_proj, &row)?;
        let write = pick.broadcast_mul(&valid.unsqueeze(1)?.unsqueeze(2)?)?; // [B, A, 1]
        let keep = write.affine(-1.0, 1.0)?;
        let rows = (rows.broadcast_mul(&keep)? + new_row.unsqueeze(1)?.broadcast_mul(&write)?)?;
        match &self.initial {
            Some(h0) => rows.broadcast_sub(h0),
            None => Ok(rows),
        }
    }

    /// The memory after every step of a `[T, B]` rollout (`[T·B, A, H]`),
    /// from the projected f (`[T·B, 3H]`), the start memory and, per step,
    /// the previous action, `valid` (a step before exists) and `keep` (no
    /// episode start): `update_projected` stepped T times, as one fused op
    /// (`nn::fused::memory_scan`; the step loop was ~20 graph nodes a step).
    pub fn memory_sequence(
        &self,
        f_proj: &Tensor,
        init: &Tensor,
        prev_actions: &Tensor,
        valid: &Tensor,
        keep: &Tensor,
    ) -> Result<Tensor> {
        let h0 = match &self.initial {
            Some(h0) => Some(h0.squeeze(0)?),
            None => None,
        };
        crate::nn::ops::memory_scan(
            f_proj,
            init,
            self.gru.weight_hh(),
            self.gru.bias_hh(),
            h0.as_ref(),
            prev_actions,
            valid,
            keep,
        )
    }

    /// `memory_sequence` as the step loop over `update_projected` (the
    /// reference the fused op is tested against).
    #[cfg(test)]
    pub(crate) fn memory_sequence_composed(
        &self,
        f_proj: &Tensor,
        init: &Tensor,
        prev_actions: &Tensor,
        valid: &Tensor,
        keep: &Tensor,
    ) -> Result<Tensor> {
        let (t_len, b) = keep.dims2()?;
        let mut memory = init.clone();
        let mut out = Vec::with_capacity(t_len);
        for t in 0..t_len {
            let k = keep.get(t)?.unsqueeze(1)?.unsqueeze(2)?;
            memory = self.update_projected(
                &memory.broadcast_mul(&k)?,
                &f_proj.narrow(0, t * b, b)?,
                &prev_actions.get(t)?,
                &valid.get(t)?,
            )?;
            out.push(memory.clone());
        }
        Tensor::cat(&out, 0)
    }

    /// The action embeddings the head sees: the memory, with `End`'s row
    /// replaced by its learned constant.
    pub fn embeddings(&self, mem: &Tensor) -> Result<Tensor> {
        let mem = &self.rows(mem)?;
        let (Some(end), Some(e)) = (&self.end_embedding, self.end_action) else {
            return Ok(mem.clone());
        };
        let (b, a, h) = mem.dims3()?;
        let mut mask = vec![1f32; a];
        mask[e] = 0.0;
        let keep = Tensor::from_vec(mask, (1, a, 1), mem.device())?.to_dtype(mem.dtype())?;
        let end_rows = keep
            .affine(-1.0, 1.0)?
            .broadcast_mul(&end.reshape((1, 1, h))?)?;
        mem.broadcast_mul(&keep)?
            .broadcast_add(&end_rows)?
            .contiguous()?
            .reshape((b, a, h))
    }
}

/// Width of the agent-state MLP (the reference code's 64).
const AGENT_STATE: usize = 64;

/// (ρ, φ) → (ρ, cos φ, sin φ): continuous across φ = ±π.
fn readings(gps: &Tensor) -> Result<Tensor> {
    let rho = gps.narrow(D::Minus1, 0, 1)?;
    let phi = gps.narrow(D::Minus1, 1, 1)?;
    Tensor::cat(&[rho, phi.cos()?, phi.sin()?], D::Minus1)
}

/// `[B]` u32 indices → `[B, n]` one-hot in `dtype` (no gradient needed).
pub fn one_hot(idx: &Tensor, n: usize, dtype: DType) -> Result<Tensor> {
    let range = Tensor::arange(0u32, n as u32, idx.device())?.unsqueeze(0)?;
    idx.unsqueeze(1)?.broadcast_eq(&range)?.to_dtype(dtype)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::nn::init::{seeded_var_builder_with_dtype, sorted_vars};
    use candle_core::{Device, Var};

    fn max_diff(a: &Tensor, b: &Tensor) -> f64 {
        (a - b)
            .unwrap()
            .abs()
            .unwrap()
            .max_all()
            .unwrap()
            .to_scalar::<f64>()
            .unwrap()
    }

    /// The fused scan against the step loop: values and the gradients of
    /// f, the start memory and every parameter, for both starts, with
    /// episode starts and first steps inside the rollout.
    #[test]
    fn fused_memory_sequence_equals_the_step_loop() -> Result<()> {
        let dev = Device::Cpu;
        for initial in [InitialEmbeddings::Equal, InitialEmbeddings::Learned] {
            let cfg = ModelConfig {
                num_actions: 4,
                impact: 6,
                initial_embeddings: initial,
                ..ModelConfig::particle(6)
            };
            let (vm, vb) = seeded_var_builder_with_dtype(5, DType::F64, &dev);
            let enc = ActionImpactEncoder::new(vb, &cfg)?;
            let (t, b, a, h) = (7, 3, 4, 6);
            let seq = |n: usize, k: f64| -> Result<Tensor> {
                let v: Vec<f64> = (0..n).map(|i| (i as f64 * k).sin()).collect();
                Tensor::from_vec(v, n, &dev)
            };
            let fp = Var::from_tensor(&seq(t * b * 3 * h, 0.37)?.reshape((t * b, 3 * h))?)?;
            let m0 = Var::from_tensor(&seq(b * a * h, 0.91)?.reshape((b, a, h))?)?;
            let acts: Vec<u32> = (0..t * b).map(|i| ((i * 5 + i / 3) % a) as u32).collect();
            let prev = Tensor::from_vec(acts, (t, b), &dev)?;
            // keep 0: an episode starts (then valid 0 too); valid 0 alone: no step before.
            let keep: Vec<f64> = (0..t * b)
                .map(|i| if i % 8 == 5 { 0.0 } else { 1.0 })
                .collect();
            let valid: Vec<f64> = (0..t * b)
                .map(|i| if keep[i] == 0.0 || i == 1 { 0.0 } else { 1.0 })
                .collect();
            let keep = Tensor::from_vec(keep, (t, b), &dev)?;
            let valid = Tensor::from_vec(valid, (t, b), &dev)?;
            let c = seq(t * b * a * h, 1.7)?.reshape((t * b, a, h))?;
            let fused =
                enc.memory_sequence(fp.as_tensor(), m0.as_tensor(), &prev, &valid, &keep)?;
            let composed =
                enc.memory_sequence_composed(fp.as_tensor(), m0.as_tensor(), &prev, &valid, &keep)?;
            assert_eq!(fused.dims(), &[t * b, a, h]);
            assert!(max_diff(&fused, &composed) < 1e-12, "{initial:?} values");
            // The second backward (cache spent) must agree too.
            let lf = (&fused * &c)?.sum_all()?;
            let (gf, gf2) = (lf.backward()?, lf.backward()?);
            let gc = (&composed * &c)?.sum_all()?.backward()?;
            let mut vars = vec![
                ("f".to_string(), fp.clone()),
                ("m0".to_string(), m0.clone()),
            ];
            vars.extend(sorted_vars(&vm));
            let mut checked = 0;
            for (name, v) in vars {
                let Some(want) = gc.get(v.as_tensor()) else {
                    continue; // parameters outside the scan (the input projection)
                };
                let got = gf.get(v.as_tensor()).expect(&name);
                assert!(max_diff(got, want) < 1e-12, "{initial:?} {name}");
                assert_eq!(max_diff(got, gf2.get(v.as_tensor()).unwrap()), 0.0);
                checked += 1;
            }
            // f, m0, weight_hh, bias_hh (+ the learned start).
            let want = if initial == InitialEmbeddings::Learned {
                5
            } else {
                4
            };
            assert_eq!(checked, want, "{initial:?}");
        }
        Ok(())
    }
}
