//! The one config struct that fully rebuilds a model (saved next to every
//! checkpoint as JSON). Sizes default to a CPU-friendly AAP; the paper's
//! sizes (Appendix C; docs/PROTOCOL.md §Model) are noted where they differ.

use serde::{Deserialize, Serialize};

/// What the agent observes besides the goal.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum InputKind {
    /// RGB frames, `[3, height, width]`, values in [0, 1].
    Visual { width: usize, height: usize },
    /// A state vector (the particle environments).
    State { dim: usize },
}

/// How the goal is given.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum GoalKind {
    /// GPS+compass (ρ, φ).
    PointNav,
    /// A category index.
    ObjectNav { categories: usize },
    /// The goal is part of the state vector.
    None,
}

/// The action-impact encoder's memory rows at an episode's start (AAP, LAC).
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum InitialEmbeddings {
    /// The paper's: every row the same (zero) until its action is taken, so
    /// the order-invariant head cannot tell the actions apart at t = 0.
    #[default]
    Equal,
    /// One learned starting row per action, which the GRU then updates from
    /// the action's observed impact. Not in the paper: a way out of the early
    /// `End` collapse at small visual budgets (docs/RESULTS.md).
    Learned,
}

/// Kernel and stride of the CNN's three conv layers: Nature-DQN's
/// geometry, which maps 64×64 frames to 4×4.
pub const DEFAULT_CONV_GEOMETRY: [[usize; 2]; 3] = [[8, 4], [4, 2], [3, 1]];

/// The CNN's output grid `(width, height)` for `width`×`height` frames
/// (no padding), or None when a layer's kernel does not fit its input.
pub fn conv_output(
    geometry: &[[usize; 2]; 3],
    width: usize,
    height: usize,
) -> Option<(usize, usize)> {
    let (mut w, mut h) = (width, height);
    for &[k, s] in geometry {
        if k > w || k > h || s == 0 {
            return None;
        }
        w = (w - k) / s + 1;
        h = (h - k) / s + 1;
    }
    Some((w, h))
}

/// Where the policy's CNN comes from (visual inputs only).
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase", deny_unknown_fields)]
pub enum FrameEncoder {
    /// Learned from scratch with the policy: `conv_channels`, then a layer
    /// to `visual_features`.
    #[default]
    Learned,
    /// A CNN pretrained by `aap pretrain-encoder` (`conv_channels`, then a
    /// layer to `features`), followed by a trained layer to
    /// `visual_features`. `frozen`: the CNN is never trained, and
    /// `Policy::preprocess` turns frames into its features once, so a
    /// rollout keeps features and the update never runs the CNN (the paper
    /// freezes its CLIP ResNet-50 the same way). Not frozen: fine-tuned.
    /// `detector_cells` > 0: the encoder's semantic head came with it (a
    /// G×G grid, G² cells), and ObjectNav's g_t carries where it sees the
    /// target category (`GoalEmbedder`). `near_cell`: the last of each
    /// category's cells is "a pixel of it within `semantic_near` metres of
    /// depth" (`aap pretrain-encoder --semantic-near`), which `end_gate` reads.
    Pretrained {
        features: usize,
        frozen: bool,
        #[serde(default)]
        detector_cells: usize,
        #[serde(default)]
        near_cell: bool,
    },
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ModelConfig {
    /// What the agent observes besides the goal (default: 64×64 RGB frames).
    pub input: InputKind,
    /// How the goal is given (default: PointNav GPS+compass).
    pub goal: GoalKind,
    /// Number of discrete actions (default 16, the navigation set; 12 for particles).
    pub num_actions: usize,
    /// The `End` action, whose embedding is a learned constant (None: no such action).
    pub end_action: Option<usize>,
    /// Visual feature size r_t (paper: CLIP ResNet-50, 1024 after pooling).
    pub visual_features: usize,
    /// Conv channels of the CPU-sized visual encoder.
    pub conv_channels: [usize; 3],
    /// Kernel and stride of its three conv layers, `[[k, s]; 3]` (no
    /// padding; default `DEFAULT_CONV_GEOMETRY`).
    pub conv_geometry: [[usize; 2]; 3],
    /// Whether the CNN is learned with the policy or pretrained (and frozen).
    pub frame_encoder: FrameEncoder,
    /// State-encoder MLP width for state inputs (paper: 64).
    pub state_hidden: usize,
    /// Goal embedding size (paper: 8 for PointNav).
    pub goal_dim: usize,
    /// Policy GRU hidden size: the belief b_t (paper: 512).
    pub belief: usize,
    /// State-change feature size l (paper: 512 for PointNav).
    pub state_change: usize,
    /// Action-impact GRU hidden size = action embedding size (paper: 128).
    pub impact: usize,
    /// The action-impact memory at an episode's start (paper: equal).
    pub initial_embeddings: InitialEmbeddings,
    /// Order-invariant head: layers, heads, feed-forward width (paper: 6, 16, 512; d = impact).
    pub oi_layers: usize,
    /// Attention heads of the order-invariant head (default 8; paper: 16).
    pub oi_heads: usize,
    /// Feed-forward width of the order-invariant head (default 256; paper: 512).
    pub oi_ff: usize,
    /// Size of the state change the forward head predicts (Δs: 3 for navigation, 4 for particles).
    pub forward_out: usize,
    /// Hidden width of the forward head and of the Model-Based and Meta-RL Δs predictors
    /// (default 128).
    pub forward_hidden: usize,
    /// RMA only: 1 trains the policy on the latent of the true drift, 2
    /// trains the adapter to predict that latent from recent states.
    pub rma_stage: u8,
    /// Meta-RL only: the context φ the inner step adapts, its size.
    pub meta_context: usize,
    /// Meta-RL only: an inner step every this many steps of an episode, over
    /// those steps (paper: 20).
    pub meta_every: usize,
    /// Meta-RL only: the inner step's learning rate. The paper's 1e-4 is
    /// SAVN's rate for a step on every weight; a step on a small context
    /// needs a larger one (CAVIA uses 1 to 10), so 1.0 is the default.
    pub meta_lr: f64,
    /// ObjectNav with a frozen detector that has a near cell: `End`'s logit
    /// is offset by log p(a target pixel within `semantic_near` m), the
    /// detector's near cell for the target (`models::end_gate`), so `End`
    /// is unlikely wherever the detector sees no target close by. Every
    /// model gets it alike; it adds no parameters (default false: the
    /// paper's policies, whose `End` is a logit like any other).
    pub end_gate: bool,
}

impl Default for ModelConfig {
    fn default() -> Self {
        ModelConfig {
            input: InputKind::Visual {
                width: 64,
                height: 64,
            },
            goal: GoalKind::PointNav,
            num_actions: 16,
            end_action: Some(15),
            visual_features: 256,
            conv_channels: [32, 64, 64],
            conv_geometry: DEFAULT_CONV_GEOMETRY,
            frame_encoder: FrameEncoder::Learned,
            state_hidden: 64,
            goal_dim: 8,
            belief: 256,
            state_change: 256,
            impact: 128,
            initial_embeddings: InitialEmbeddings::Equal,
            oi_layers: 2,
            oi_heads: 8,
            oi_ff: 256,
            forward_out: 3,
            forward_hidden: 128,
            rma_stage: 1,
            meta_context: 32,
            meta_every: 20,
            meta_lr: 1.0,
            end_gate: false,
        }
    }
}

impl ModelConfig {
    /// The particle sizes (paper Appendix F; docs/PROTOCOL.md §Particle tasks):
    /// MLP state encoder of 64, GRUs of 64.
    pub fn particle(state_dim: usize) -> ModelConfig {
        ModelConfig {
            input: InputKind::State { dim: state_dim },
            goal: GoalKind::None,
            num_actions: 12,
            end_action: None,
            visual_features: 64,
            state_hidden: 64,
            belief: 64,
            state_change: 64,
            impact: 64,
            oi_layers: 2,
            oi_heads: 4,
            oi_ff: 128,
            forward_out: 4,
            forward_hidden: 64,
            ..ModelConfig::default()
        }
    }

    /// A model of a few thousand parameters for tests and smoke runs.
    pub fn tiny(width: usize, height: usize) -> ModelConfig {
        ModelConfig {
            input: InputKind::Visual { width, height },
            conv_channels: [8, 8, 8],
            visual_features: 32,
            belief: 32,
            state_change: 32,
            impact: 16,
            oi_layers: 1,
            oi_heads: 2,
            oi_ff: 32,
            forward_hidden: 16,
            ..ModelConfig::default()
        }
    }

    pub fn validate(&self) -> Result<(), String> {
        if !(1..=2).contains(&self.rma_stage) {
            return Err(format!(
                "model.rma_stage must be 1 or 2, got {}",
                self.rma_stage
            ));
        }
        if self.meta_every == 0 || self.meta_context == 0 {
            return Err("model.meta_every and model.meta_context must be at least 1".into());
        }
        if !self.meta_lr.is_finite() || self.meta_lr < 0.0 {
            return Err(format!(
                "model.meta_lr must be a finite number ≥ 0, got {}",
                self.meta_lr
            ));
        }
        if self.num_actions == 0 {
            return Err("model.num_actions must be at least 1".into());
        }
        if let Some(e) = self.end_action {
            if e >= self.num_actions {
                return Err(format!(
                    "model.end_action {e} must be below num_actions {}",
                    self.num_actions
                ));
            }
        }
        if self.oi_heads == 0 || !self.impact.is_multiple_of(self.oi_heads) {
            return Err(format!(
                "model.impact ({}) must be a multiple of model.oi_heads ({})",
                self.impact, self.oi_heads
            ));
        }
        for (name, v) in [
            ("visual_features", self.visual_features),
            ("belief", self.belief),
            ("state_change", self.state_change),
            ("impact", self.impact),
            ("forward_out", self.forward_out),
        ] {
            if v == 0 {
                return Err(format!("model.{name} must be at least 1"));
            }
        }
        if self.conv_geometry.iter().flatten().any(|&v| v == 0) {
            return Err("model.conv_geometry: kernels and strides must be at least 1".into());
        }
        if let InputKind::Visual { width, height } = self.input {
            if conv_output(&self.conv_geometry, width, height).is_none() {
                return Err(format!(
                    "model.input {width}x{height}: too small for the CNN's conv_geometry {:?}",
                    self.conv_geometry
                ));
            }
        }
        if let FrameEncoder::Pretrained { features, .. } = self.frame_encoder {
            if features == 0 {
                return Err("model.frame_encoder.pretrained.features must be at least 1".into());
            }
            if !matches!(self.input, InputKind::Visual { .. }) {
                return Err("model.frame_encoder: a pretrained CNN needs visual input".into());
            }
        }
        if self.conv_channels.contains(&0) {
            return Err("model.conv_channels must all be at least 1".into());
        }
        if self.end_gate {
            let frozen_near = matches!(
                self.frame_encoder,
                FrameEncoder::Pretrained {
                    frozen: true,
                    near_cell: true,
                    detector_cells: 1..,
                    ..
                }
            );
            if !matches!(self.goal, GoalKind::ObjectNav { .. })
                || self.end_action.is_none()
                || !frozen_near
            {
                return Err(
                    "model.end_gate needs ObjectNav, an End action and a frozen \
                     encoder whose detector has a near cell (`aap pretrain-encoder \
                     --semantic-near M`, then [encoder] without fine_tune)"
                        .into(),
                );
            }
        }
        Ok(())
    }

    /// Cells of the pretrained encoder's target detector (0: none).
    pub fn detector_cells(&self) -> usize {
        match self.frame_encoder {
            FrameEncoder::Pretrained { detector_cells, .. } => detector_cells,
            FrameEncoder::Learned => 0,
        }
    }

    /// Whether the parameter `name` belongs to a frozen pretrained CNN (the
    /// optimiser leaves it out). Every model keeps its CNN under `visual.`;
    /// the layer after it (`visual.adapter.`) always trains.
    pub fn is_frozen_parameter(&self, name: &str) -> bool {
        matches!(
            self.frame_encoder,
            FrameEncoder::Pretrained { frozen: true, .. }
        ) && name.starts_with("visual.")
            && !name.starts_with("visual.adapter.")
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn conv_geometry_sizes_the_grid_and_refuses_what_does_not_fit() {
        assert_eq!(conv_output(&DEFAULT_CONV_GEOMETRY, 64, 64), Some((4, 4)));
        assert_eq!(conv_output(&DEFAULT_CONV_GEOMETRY, 36, 44), Some((1, 2)));
        assert_eq!(conv_output(&DEFAULT_CONV_GEOMETRY, 35, 64), None);
        assert_eq!(
            conv_output(&[[4, 2], [4, 2], [3, 1]], 64, 64),
            Some((12, 12))
        );
        let mut cfg = ModelConfig::default();
        assert!(cfg.validate().is_ok());
        cfg.conv_geometry = [[4, 2], [4, 2], [30, 1]];
        assert!(cfg.validate().unwrap_err().contains("conv_geometry"));
        cfg.conv_geometry = [[4, 0], [4, 2], [3, 1]];
        assert!(cfg.validate().unwrap_err().contains("conv_geometry"));
    }
}
