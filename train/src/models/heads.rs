//! The `OrderInvariantHead` (Sec. 4.3) and the `ForwardHead` (Sec. 4.4).

use super::config::ModelConfig;
use crate::nn::TransformerEncoder;
use crate::nn::{linear, linear_no_bias, Linear};
use candle_core::{Module, Result, Tensor, D};
use candle_nn::VarBuilder;

/// A transformer encoder with no positional encoding and no mask over the
/// action embeddings plus one belief token; one shared linear maps every
/// action token to its logit and the belief token to the value, so
/// permuting the actions permutes the logits and leaves the value alone.
pub struct OrderInvariantHead {
    belief_proj: Linear,
    /// Without positions the belief token could not be told from the action
    /// tokens; one learned type vector marks it (docs/PROTOCOL.md §Particle
    /// calibration).
    belief_type: Tensor,
    encoder: TransformerEncoder,
    logit: Linear,
    value: Linear,
}

impl OrderInvariantHead {
    pub fn new(vb: VarBuilder, cfg: &ModelConfig) -> Result<Self> {
        let d = cfg.impact;
        Ok(OrderInvariantHead {
            belief_proj: linear(cfg.belief, d, vb.pp("belief_proj"))?,
            belief_type: vb.get_with_hints(
                d,
                "belief_type",
                candle_nn::Init::Randn {
                    mean: 0.0,
                    stdev: 0.1,
                },
            )?,
            encoder: TransformerEncoder::new(
                vb.pp("encoder"),
                cfg.oi_layers,
                d,
                cfg.oi_heads,
                cfg.oi_ff,
            )?,
            // No bias: a bias shared by every logit cancels in the softmax
            // and would never receive a gradient.
            logit: linear_no_bias(d, 1, vb.pp("logit"))?,
            value: linear(d, 1, vb.pp("value"))?,
        })
    }

    /// `emb` `[B, A, d]`, `belief` `[B, belief]` → (logits `[B, A]`, value `[B]`).
    pub fn forward(&self, emb: &Tensor, belief: &Tensor) -> Result<(Tensor, Tensor)> {
        let a = emb.dim(1)?;
        let b_tok = self
            .belief_proj
            .forward(belief)?
            .broadcast_add(&self.belief_type)?
            .unsqueeze(1)?;
        let tokens = Tensor::cat(&[emb, &b_tok], 1)?;
        let out = self.encoder.forward(&tokens)?;
        // Both read-outs on every token, then the narrow: narrowing the
        // `[B, A+1, d]` output instead costs two full-size zero-padded copies
        // in the backward (candle's narrow gradient), a measured 5% of a
        // particle AAP update. The unused products are never read.
        let (b, n, d) = out.dims3()?;
        let w = Tensor::cat(&[self.logit.weight(), self.value.weight()], 0)?; // [2, d]
        let proj = out
            .reshape((b * n, d))?
            .matmul(&w.t()?)?
            .reshape((b, n, 2))?;
        let logits = proj
            .narrow(1, 0, a)?
            .narrow(2, 0, 1)?
            .squeeze(D::Minus1)?
            .contiguous()?;
        let value = proj.narrow(1, a, 1)?.narrow(2, 1, 1)?.flatten_all()?;
        let value = match self.value.bias() {
            Some(bias) => value.broadcast_add(bias)?,
            None => value,
        };
        Ok((logits, value))
    }
}

/// A shared MLP on each action embedding predicting the state change that
/// action causes; trained with MSE on the action taken (masked at `End`).
pub struct ForwardHead {
    hidden: Linear,
    out: Linear,
}

impl ForwardHead {
    pub fn new(vb: VarBuilder, cfg: &ModelConfig) -> Result<Self> {
        Ok(ForwardHead {
            hidden: linear(cfg.impact, cfg.forward_hidden, vb.pp("hidden"))?,
            out: linear(cfg.forward_hidden, cfg.forward_out, vb.pp("out"))?,
        })
    }

    /// `[B, A, d]` → predicted state change per action `[B, A, k]`.
    pub fn forward(&self, emb: &Tensor) -> Result<Tensor> {
        self.out.forward(&self.hidden.forward_relu(emb)?)
    }

    /// Mean squared error of the taken action's prediction against `target`
    /// (`[B, k]`), over rows where `mask` (`[B]`, 0 at `End`) is 1.
    pub fn loss(
        &self,
        pred: &Tensor,
        actions: &Tensor,
        target: &Tensor,
        mask: &Tensor,
    ) -> Result<Tensor> {
        forward_loss(pred, actions, target, mask)
    }
}

/// The forward loss (Sec. 4.4): MSE of the taken action's predicted state
/// change (`pred` `[B, A, k]`) against the true one (`target` `[B, k]`),
/// averaged over rows where `mask` (`[B]`, 0 at `End`) is 1.
pub fn forward_loss(
    pred: &Tensor,
    actions: &Tensor,
    target: &Tensor,
    mask: &Tensor,
) -> Result<Tensor> {
    let a = pred.dim(1)?;
    let pick = super::impact::one_hot(actions, a, pred.dtype())?.unsqueeze(2)?;
    let taken = pred.broadcast_mul(&pick)?.sum(1)?; // [B, k]
    let err = (taken - target)?.sqr()?.mean(D::Minus1)?; // [B]
    let n = mask.sum_all()?.maximum(1.0)?;
    (err * mask)?.sum_all()?.broadcast_div(&n)
}

/// A linear actor-critic: logits and value from one feature vector
/// (EmbCLIP's head on the belief; LAC's on the belief and the flattened
/// action embeddings — not order-invariant, which is the ablation's point).
pub struct LinearActorCritic {
    actor: Linear,
    critic: Linear,
}

impl LinearActorCritic {
    pub fn new(vb: VarBuilder, input: usize, actions: usize) -> Result<Self> {
        Ok(LinearActorCritic {
            actor: linear(input, actions, vb.pp("actor"))?,
            critic: linear(input, 1, vb.pp("critic"))?,
        })
    }

    /// `[B, input]` → (logits `[B, A]`, value `[B]`).
    pub fn forward(&self, x: &Tensor) -> Result<(Tensor, Tensor)> {
        Ok((
            self.actor.forward(x)?,
            self.critic.forward(x)?.squeeze(D::Minus1)?,
        ))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::nn::init::seeded_var_builder;
    use candle_core::Device;

    /// The read-out on all tokens then narrowed equals narrowing first.
    #[test]
    fn head_read_out_equals_narrow_first() -> Result<()> {
        let dev = Device::Cpu;
        let cfg = ModelConfig::particle(6);
        let (_vm, vb) = seeded_var_builder(3, &dev);
        let head = OrderInvariantHead::new(vb, &cfg)?;
        let a = cfg.num_actions;
        let det = |n: usize, k: f32| -> Vec<f32> { (0..n).map(|i| (i as f32 * k).sin()).collect() };
        let emb = Tensor::from_vec(det(5 * a * cfg.impact, 0.37), (5, a, cfg.impact), &dev)?;
        let belief = Tensor::from_vec(det(5 * cfg.belief, 0.71), (5, cfg.belief), &dev)?;
        let (logits, value) = head.forward(&emb, &belief)?;
        let b_tok = head
            .belief_proj
            .forward(&belief)?
            .broadcast_add(&head.belief_type)?
            .unsqueeze(1)?;
        let out = head.encoder.forward(&Tensor::cat(&[&emb, &b_tok], 1)?)?;
        let want_logits = head
            .logit
            .forward(&out.narrow(1, 0, a)?)?
            .squeeze(D::Minus1)?;
        let want_value = head
            .value
            .forward(&out.narrow(1, a, 1)?.squeeze(1)?)?
            .squeeze(D::Minus1)?;
        assert_eq!(logits.dims(), &[5, a]);
        assert_eq!(value.dims(), &[5]);
        let d1 = (logits - want_logits)?
            .abs()?
            .max_all()?
            .to_scalar::<f32>()?;
        let d2 = (value - want_value)?.abs()?.max_all()?.to_scalar::<f32>()?;
        assert!(d1 < 1e-5 && d2 < 1e-5, "{d1} {d2}");
        Ok(())
    }
}
