//! Neural-network building blocks on candle 0.11 that every model in `train` shares,
//! on any device, written so that gradients actually flow (see docs/PROTOCOL.md
//! §Library notes, "candle 0.11 on the CPU").
//!
//! - [`LayerNorm`]: composed from differentiable ops (candle's fused one has no backward).
//! - [`MultiHeadSelfAttention`], [`TransformerEncoderLayer`], [`TransformerEncoder`]:
//!   PyTorch layout and names, post-norm, no mask, no positional encoding.
//! - [`GruCell`]: PyTorch `GRUCell` layout, with the input projection split out.
//! - [`ops`]: the kernel boundary. Layer norm, softmax, bias adds, attention, the
//!   encoder layer, the convolution and the memory scan run as
//!   fused CPU kernels with hand-written backward passes, Adam's step and the
//!   gradient norm as in-place passes (`fused`, private: the per-op overhead,
//!   measured), on the CPU, and as composed candle ops on any other device or when asked.
//! - [`Linear`]: PyTorch default init, rank-N input via one 2-D matmul.
//! - [`seeded_var_builder`] / [`seed_varmap`]: reproducible initial weights from our own
//!   ChaCha RNG (candle's init uses its own, unseedable one).
//! - [`grad_norm`], [`clip_coef`], [`grads_all_nonzero`]: gradient utilities candle lacks;
//!   [`SkipNonFinite`]: every stage's rule for a step whose loss or norm is not finite.
//!
//! Conventions: `new(vb, ...)` then `forward`; f32 unless a builder with another dtype
//! is used; all shapes are batch-first.

pub mod attention;
mod fused;
pub mod grad;
pub mod gru;
pub mod init;
pub mod norm;
pub mod ops;
pub mod reseed;

pub use attention::{MultiHeadSelfAttention, TransformerEncoder, TransformerEncoderLayer};
pub use grad::{clip_coef, grad_norm, grads_all_nonzero, SkipNonFinite};
pub use gru::GruCell;
pub use init::{
    linear, linear_no_bias, pytorch_linear_init, seeded_var_builder, seeded_var_builder_with_dtype,
    sorted_vars, var_values, xavier_uniform, Linear,
};
pub use norm::{LayerNorm, LAYER_NORM_EPS};
pub use reseed::seed_varmap;
