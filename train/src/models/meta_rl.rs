//! The Meta-RL baseline (paper Sec. 5 and Appendix C; Wortsman et al.
//! 2019): EmbCLIP plus an MLP after the belief that predicts the agent-state
//! change Δs. The forward loss is the meta-objective: every `meta_every`
//! steps of an episode, in training and at test time, an inner gradient step
//! on the forward loss of those steps adapts the policy to this episode's
//! action impacts.
//!
//! What the inner step adapts: the paper (after SAVN) steps every weight.
//! Here each environment adapts its own context vector φ (CAVIA, Zintgraf
//! et al. 2019) that the forward model and the actor-critic read beside the
//! belief: one `[B, c]` tensor instead of a copy of the network per
//! environment, which keeps 64 adapting environments affordable on a CPU.
//! The inner gradient ∂L/∂φ of the one-hidden-layer forward model is written
//! out as candle ops, so it is itself differentiable: the outer PPO and
//! forward losses reach the weights through the inner step (second-order
//! MAML), which `backward` alone could not give.
//!
//! Recurrent memory per env, `[1 + W, width]` (W = `meta_every`): row 0 is
//! `[φ, count]` (transitions seen this episode); rows 1..=W are a ring of
//! the last W transitions `[b_j, onehot(a_j), Δs_j, weight]`, where Δs_j is
//! the odometry reading after a_j and weight is 0 for `End`.

use super::aap::zero_state;
use super::config::ModelConfig;
use super::encoders::StateEncoder;
use super::heads::LinearActorCritic;
use super::impact::one_hot;
use crate::policy::{Obs, Policy, PolicyOutput, RecState, Sequence, SequenceOutput};
use candle_core::{DType, Device, Module, Result, Tensor};
use candle_nn::{Linear, VarBuilder};

pub struct MetaRl {
    cfg: ModelConfig,
    state: StateEncoder,
    /// Forward model: `Δs = W_o relu(W_b b + W_c φ + u_a) + c_o`.
    from_belief: Linear,
    from_context: Tensor,
    per_action: Tensor,
    to_delta: Linear,
    /// Actor-critic on `[b_t, φ]`.
    head: LinearActorCritic,
    device: Device,
}

/// What the adaptation of one step needs of the state before it.
struct Before<'a> {
    memory: &'a Tensor,
    belief: &'a Tensor,
    action: &'a Tensor,
    valid: &'a Tensor,
}

impl MetaRl {
    pub fn new(vb: VarBuilder, cfg: &ModelConfig) -> Result<Self> {
        cfg.validate().map_err(candle_core::Error::msg)?;
        let h = cfg.forward_hidden;
        let c = cfg.meta_context;
        let init = crate::nn::init::pytorch_linear_init(cfg.belief + c + cfg.num_actions);
        Ok(MetaRl {
            cfg: cfg.clone(),
            state: StateEncoder::new(vb.clone(), cfg)?,
            from_belief: candle_nn::linear(cfg.belief, h, vb.pp("meta.from_belief"))?,
            from_context: vb.get_with_hints((c, h), "meta.from_context", init)?,
            per_action: vb.get_with_hints((cfg.num_actions, h), "meta.per_action", init)?,
            to_delta: candle_nn::linear(h, cfg.forward_out, vb.pp("meta.to_delta"))?,
            head: LinearActorCritic::new(vb.pp("head"), cfg.belief + c, cfg.num_actions)?,
            device: vb.device().clone(),
        })
    }

    fn width(&self) -> usize {
        let c = &self.cfg;
        (c.meta_context + 1).max(c.belief + c.num_actions + c.forward_out + 1)
    }

    /// The forward model's pre-activation for beliefs `[.., belief]`, one-hot
    /// actions `[.., A]` and the context term `φ W_c` broadcast over rows.
    fn pre_activation(&self, belief: &Tensor, onehot: &Tensor, ctx: &Tensor) -> Result<Tensor> {
        self.from_belief
            .forward(belief)?
            .broadcast_add(&onehot.broadcast_matmul(&self.per_action)?)?
            .broadcast_add(ctx)
    }

    /// ∂L/∂φ of the forward loss over each env's window `buf` `[B, W, width]`
    /// (L = Σ_j w_j mean_k (Δŝ_j − Δs_j)² / Σ_j w_j, as `forward_loss`).
    pub fn inner_gradient(&self, phi: &Tensor, buf: &Tensor) -> Result<Tensor> {
        let (hb, a, k) = (self.cfg.belief, self.cfg.num_actions, self.cfg.forward_out);
        let bj = buf.narrow(2, 0, hb)?;
        let oh = buf.narrow(2, hb, a)?;
        let y = buf.narrow(2, hb + a, k)?;
        let w = buf.narrow(2, hb + a + k, 1)?; // [B, W, 1]
        let ctx = phi.matmul(&self.from_context)?.unsqueeze(1)?; // [B, 1, H]
        let z = self.pre_activation(&bj, &oh, &ctx)?; // [B, W, H]
        let pred = self.to_delta.forward(&z.relu()?)?; // [B, W, k]
        let n = w.sum_keepdim(1)?.maximum(1.0)?; // [B, 1, 1]
        let dpred = ((pred - y)?.broadcast_mul(&w)?.broadcast_div(&n)? * (2.0 / k as f64))?;
        let dh = dpred.broadcast_matmul(self.to_delta.weight())?; // [B, W, H]
        let dz = (dh * z.gt(0.0)?.to_dtype(DType::F32)?)?;
        dz.sum(1)?.matmul(&self.from_context.t()?) // [B, c]
    }

    /// ∂L/∂φ `[B, c]` for the envs with `fire[i] > 0`, zero for the others;
    /// `None` when none fires.
    ///
    /// Only the firing rows are computed: once episodes fall out of step
    /// (an early success resets one env), some env is at a multiple of W
    /// at nearly every step, and the gradient of all B rows there, then
    /// masked, made an ObjectPush update 1.5× slower by 4M steps
    /// (docs/BENCHMARKS.md). The rows are scattered back with a one-hot
    /// matmul (candle's scatter backward is wrong: docs/PROTOCOL.md §Library
    /// notes).
    fn inner_step(&self, phi: &Tensor, buf: &Tensor, fire: &[f32]) -> Result<Option<Tensor>> {
        let fired: Vec<u32> = (0..fire.len() as u32)
            .filter(|&i| fire[i as usize] > 0.0)
            .collect();
        if fired.is_empty() {
            return Ok(None);
        }
        if fired.len() == fire.len() {
            return self.inner_gradient(phi, buf).map(Some);
        }
        let (b, k) = (fire.len(), fired.len());
        let idx = Tensor::from_vec(fired.clone(), k, &self.device)?;
        let rows = self.inner_gradient(
            &phi.contiguous()?.index_select(&idx, 0)?,
            &buf.contiguous()?.index_select(&idx, 0)?,
        )?;
        let mut place = vec![0f32; b * k];
        for (j, &i) in fired.iter().enumerate() {
            place[i as usize * k + j] = 1.0;
        }
        Tensor::from_vec(place, (b, k), &self.device)?
            .matmul(&rows)
            .map(Some)
    }

    /// One step of the inner loop: stores the transition that ended at this
    /// observation and, where an env has seen a multiple of W of them,
    /// steps φ down the gradient. Returns (φ, memory after).
    fn adapt(&self, before: &Before, odometry: Option<&Tensor>) -> Result<(Tensor, Tensor)> {
        let (c, w_len, width) = (self.cfg.meta_context, self.cfg.meta_every, self.width());
        let (b, _, _) = before.memory.dims3()?;
        let row0 = before.memory.narrow(1, 0, 1)?.squeeze(1)?;
        let mut phi = row0.narrow(1, 0, c)?;
        let mut count: Vec<f32> = row0.narrow(1, c, 1)?.squeeze(1)?.to_vec1()?;
        let mut buf = before.memory.narrow(1, 1, w_len)?;
        let valid: Vec<f32> = before.valid.to_vec1()?;
        if let (Some(odo), true) = (odometry, valid.iter().any(|&v| v > 0.0)) {
            let onehot = one_hot(before.action, self.cfg.num_actions, DType::F32)?;
            let mut weight = before.valid.clone();
            if let Some(end) = self.cfg.end_action {
                weight = (weight * onehot.narrow(1, end, 1)?.squeeze(1)?.affine(-1.0, 1.0)?)?;
            }
            let used = self.cfg.belief + self.cfg.num_actions + self.cfg.forward_out + 1;
            let entry = Tensor::cat(
                &[
                    before.belief.clone(),
                    onehot,
                    odo.clone(),
                    weight.unsqueeze(1)?,
                    Tensor::zeros((b, width - used), DType::F32, &self.device)?,
                ],
                1,
            )?;
            let mut pos = vec![0f32; b * w_len];
            let mut fire = vec![0f32; b];
            for i in 0..b {
                if valid[i] > 0.0 {
                    pos[i * w_len + count[i] as usize % w_len] = 1.0;
                    count[i] += 1.0;
                    fire[i] = f32::from((count[i] as usize).is_multiple_of(w_len));
                }
            }
            let pos = Tensor::from_vec(pos, (b, w_len, 1), &self.device)?;
            buf = (buf.broadcast_mul(&pos.affine(-1.0, 1.0)?)?
                + pos.broadcast_mul(&entry.unsqueeze(1)?)?)?;
            if let Some(step) = self.inner_step(&phi, &buf, &fire)? {
                phi = (phi - (step * self.cfg.meta_lr)?)?;
            }
        }
        let row0 = Tensor::cat(
            &[
                phi.clone(),
                Tensor::from_vec(count, (b, 1), &self.device)?,
                Tensor::zeros((b, width - c - 1), DType::F32, &self.device)?,
            ],
            1,
        )?;
        Ok((phi, Tensor::cat(&[row0.unsqueeze(1)?, buf], 1)?))
    }

    /// Logits, value and every action's predicted Δs `[N, A, k]` from
    /// beliefs and contexts `[N, c]`.
    fn heads(&self, belief: &Tensor, phi: &Tensor) -> Result<(Tensor, Tensor, Tensor)> {
        let (logits, value) = self.head.forward(&Tensor::cat(&[belief, phi], 1)?)?;
        let a = self.cfg.num_actions;
        let eye = Tensor::eye(a, DType::F32, &self.device)?.unsqueeze(0)?; // [1, A, A]
        let ctx = phi.matmul(&self.from_context)?.unsqueeze(1)?; // [N, 1, H]
        let z = self.pre_activation(&belief.unsqueeze(1)?, &eye, &ctx)?; // [N, A, H]
        let delta = self.to_delta.forward(&z.relu()?)?;
        Ok((logits, value, delta))
    }
}

impl Policy for MetaRl {
    fn preprocess(&self, input: &Tensor) -> Result<Tensor> {
        self.state.visual.preprocess(input)
    }

    fn initial_state(&self, b: usize) -> Result<RecState> {
        let mut s = zero_state(&self.cfg, b, &self.device)?;
        s.memory = Tensor::zeros(
            (b, 1 + self.cfg.meta_every, self.width()),
            DType::F32,
            &self.device,
        )?;
        Ok(s)
    }

    fn step(&self, obs: &Obs, s: &RecState) -> Result<(PolicyOutput, RecState)> {
        let before = Before {
            memory: &s.memory,
            belief: &s.belief,
            action: &s.prev_action,
            valid: &s.valid,
        };
        let (phi, memory) = self.adapt(&before, obs.odometry)?;
        let (r, belief) = self.state.step(obs, s)?;
        let (logits, value, delta) = self.heads(&belief, &phi)?;
        let state = RecState {
            belief,
            memory,
            prev_feature: r,
            ..s.clone()
        };
        Ok((
            PolicyOutput {
                logits,
                value,
                embeddings: None,
                forward: Some(delta),
            },
            state,
        ))
    }

    /// The beliefs over all T·B steps at once (φ never feeds the GRU); only
    /// the inner loop steps through time.
    fn evaluate_sequence(&self, seq: &Sequence, init: &RecState) -> Result<SequenceOutput> {
        let (t_len, b) = (seq.t, seq.b);
        let beliefs = self.state.sequence(seq, init)?;
        let keep = seq.starts.affine(-1.0, 1.0)?;
        let mut memory = init.memory.clone();
        let mut phis = Vec::with_capacity(t_len);
        for t in 0..t_len {
            let k = keep.get(t)?;
            memory = memory.broadcast_mul(&k.reshape((b, 1, 1))?)?;
            let (belief, action, valid) = if t == 0 {
                (
                    init.belief.clone(),
                    init.prev_action.clone(),
                    init.valid.clone(),
                )
            } else {
                (
                    beliefs.narrow(0, (t - 1) * b, b)?,
                    seq.actions.get(t - 1)?,
                    Tensor::ones(b, DType::F32, &self.device)?,
                )
            };
            let before = Before {
                memory: &memory,
                belief: &belief.broadcast_mul(&k.unsqueeze(1)?)?,
                action: &action,
                valid: &(valid * &k)?,
            };
            let odo = seq
                .obs
                .odometry
                .map(|o| o.narrow(0, t * b, b))
                .transpose()?;
            let (phi, next) = self.adapt(&before, odo.as_ref())?;
            phis.push(phi);
            memory = next;
        }
        let (logits, value, delta) = self.heads(&beliefs, &Tensor::cat(&phis, 0)?)?;
        Ok(SequenceOutput {
            logits,
            value,
            forward: Some(delta),
            extra_loss: None,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::nn;
    use candle_core::D;

    /// A window `[b, W, width]` of made-up transitions; env 2 has only two
    /// weighted steps.
    fn window(m: &MetaRl, cfg: &ModelConfig, b: usize) -> Tensor {
        let (w, width) = (cfg.meta_every, m.width());
        let (hb, a, k) = (cfg.belief, cfg.num_actions, cfg.forward_out);
        let mut buf = vec![0f32; b * w * width];
        for i in 0..b {
            for j in 0..w {
                let row = &mut buf[(i * w + j) * width..(i * w + j + 1) * width];
                for (x, v) in row[..hb].iter_mut().enumerate() {
                    *v = ((x * 7 + j * 3 + i) as f32 * 0.37).sin();
                }
                row[hb + (i + 2 * j) % a] = 1.0;
                for q in 0..k {
                    row[hb + a + q] = ((q + j + i) as f32 * 0.9).cos();
                }
                row[hb + a + k] = if i == 2 && j > 1 { 0.0 } else { 1.0 };
            }
        }
        Tensor::from_vec(buf, (b, w, width), &Device::Cpu).unwrap()
    }

    /// A made-up per-env context φ `[b, c]`.
    fn context(b: usize, c: usize) -> Tensor {
        let v = (0..b * c).map(|i| (i as f32 * 0.21).sin()).collect();
        Tensor::from_vec(v, (b, c), &Device::Cpu).unwrap()
    }

    /// The inner step over only the firing envs equals the masked step over
    /// all of them, in value and in the gradient the outer loss sends
    /// through it to the forward model's weights.
    #[test]
    fn inner_step_of_the_firing_envs_equals_the_masked_full_step() {
        let cfg = ModelConfig {
            meta_every: 5,
            meta_context: 6,
            ..ModelConfig::particle(6)
        };
        let (_vm, vb) = nn::seeded_var_builder(4, &Device::Cpu);
        let m = MetaRl::new(vb, &cfg).unwrap();
        let b = 4;
        let buf = window(&m, &cfg, b);
        let phi = context(b, 6);
        let fire = [0.0, 1.0, 0.0, 1.0];
        let mask = Tensor::from_vec(fire.to_vec(), (b, 1), &Device::Cpu).unwrap();
        let full = m
            .inner_gradient(&phi, &buf)
            .unwrap()
            .broadcast_mul(&mask)
            .unwrap();
        let part = m.inner_step(&phi, &buf, &fire).unwrap().unwrap();
        let max = |t: &Tensor| {
            t.abs()
                .unwrap()
                .max_all()
                .unwrap()
                .to_scalar::<f32>()
                .unwrap()
        };
        assert!(max(&full) > 1e-3);
        assert!(max(&(&full - &part).unwrap()) < 1e-6, "{full} vs {part}");
        // The gradients of a loss on the stepped φ reach the weights alike.
        let grad_of = |step: &Tensor| {
            let loss = (&phi - step).unwrap().sqr().unwrap().sum_all().unwrap();
            let grads = loss.backward().unwrap();
            grads.get(&m.from_context).unwrap().clone()
        };
        let (gf, gp) = (grad_of(&full), grad_of(&part));
        assert!(max(&gf) > 1e-4);
        assert!(max(&(&gf - &gp).unwrap()) < 1e-5 * max(&gf).max(1.0));
        assert!(m.inner_step(&phi, &buf, &[0.0; 4]).unwrap().is_none());
    }

    /// The written-out inner gradient equals candle's autograd of the
    /// window's forward loss with respect to φ.
    #[test]
    fn inner_gradient_matches_autograd() {
        let cfg = ModelConfig {
            meta_every: 5,
            meta_context: 6,
            ..ModelConfig::particle(6)
        };
        let (_vm, vb) = nn::seeded_var_builder(4, &Device::Cpu);
        let m = MetaRl::new(vb, &cfg).unwrap();
        let b = 3;
        let buf = window(&m, &cfg, b);
        let (hb, a, k) = (cfg.belief, cfg.num_actions, cfg.forward_out);
        let phi = candle_core::Var::from_tensor(&context(b, 6)).unwrap();
        // The loss as `forward_loss` defines it, summed over envs.
        let bj = buf.narrow(2, 0, hb).unwrap();
        let oh = buf.narrow(2, hb, a).unwrap();
        let y = buf.narrow(2, hb + a, k).unwrap();
        let wt = buf.narrow(2, hb + a + k, 1).unwrap().squeeze(2).unwrap();
        let ctx = phi.matmul(&m.from_context).unwrap().unsqueeze(1).unwrap();
        let z = m.pre_activation(&bj, &oh, &ctx).unwrap();
        let pred = m.to_delta.forward(&z.relu().unwrap()).unwrap();
        let err = (pred - y).unwrap().sqr().unwrap().mean(D::Minus1).unwrap();
        let per_env = ((err * &wt).unwrap().sum(1).unwrap() / wt.sum(1).unwrap()).unwrap();
        let grads = per_env.sum_all().unwrap().backward().unwrap();
        let auto = grads.get(phi.as_tensor()).unwrap();
        let ours = m.inner_gradient(phi.as_tensor(), &buf).unwrap();
        let diff = (auto - &ours)
            .unwrap()
            .abs()
            .unwrap()
            .max_all()
            .unwrap()
            .to_scalar::<f32>()
            .unwrap();
        let size = ours
            .abs()
            .unwrap()
            .max_all()
            .unwrap()
            .to_scalar::<f32>()
            .unwrap();
        assert!(
            size > 1e-3 && diff < 1e-5 * size.max(1.0),
            "{diff} of {size}"
        );
    }

    /// φ moves only at the W-th transition of an episode, and only by the
    /// inner step; `End` transitions do not count in the loss.
    #[test]
    fn context_adapts_every_w_steps_of_an_episode() {
        let cfg = ModelConfig {
            meta_every: 3,
            ..ModelConfig::particle(6)
        };
        let (_vm, vb) = nn::seeded_var_builder(2, &Device::Cpu);
        let m = MetaRl::new(vb, &cfg).unwrap();
        let dev = Device::Cpu;
        let mut s = m.initial_state(2).unwrap();
        let mut phis = Vec::new();
        for t in 0..7 {
            let input = Tensor::from_vec(
                (0..12)
                    .map(|i| ((i + t) as f32 * 0.3).sin())
                    .collect::<Vec<_>>(),
                (2, 6),
                &dev,
            )
            .unwrap();
            let odo = Tensor::from_vec(
                (0..8)
                    .map(|i| ((i * t) as f32 * 0.5).cos())
                    .collect::<Vec<_>>(),
                (2, 4),
                &dev,
            )
            .unwrap();
            let obs = Obs {
                input: &input,
                goal: None,
                drift: None,
                odometry: Some(&odo),
            };
            let (_, next) = m.step(&obs, &s).unwrap();
            s = next;
            let phi: Vec<f32> = s.memory.get(0).unwrap().get(0).unwrap().to_vec1().unwrap();
            phis.push(phi[..cfg.meta_context].to_vec());
            m.record_actions(&mut s, &Tensor::new(&[t as u32 % 12, 3], &dev).unwrap())
                .unwrap();
        }
        // Transitions are stored from step 1 on; the 3rd arrives at step 3, the 6th at 6.
        let moved: Vec<bool> = (1..7).map(|t| phis[t] != phis[t - 1]).collect();
        assert_eq!(moved, [false, false, true, false, false, true]);
        assert!(phis[0].iter().all(|&v| v == 0.0));
        // A reset clears the context and the window.
        s.reset_env(0).unwrap();
        let z = s.memory.get(0).unwrap().abs().unwrap().sum_all().unwrap();
        assert_eq!(z.to_scalar::<f32>().unwrap(), 0.0);
    }
}
