//! A pretrained frame encoder: the policy's CNN trained offline on rendered
//! shards (`aap pretrain-encoder`, `pretrain/`), saved as safetensors
//! with a JSON card and a model card, and loaded into any model's `visual.`
//! CNN, frozen by default (`FrameEncoder::Pretrained`). The paper freezes a
//! CLIP ResNet-50; no such weights can be fetched here, so the project
//! pretrains its own on targets the renderer gives for free.

mod grids;
mod model_card;
pub mod pretrain;
mod semantic;

use crate::models::{FrameEncoder, InputKind, ModelConfig, DEFAULT_CONV_GEOMETRY};
use anyhow::{bail, Context, Result};
use candle_core::Device;
use candle_nn::VarMap;
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};

pub const FORMAT_VERSION: u32 = 1;
/// The CNN's weights, named as inside `VisualEncoder` (`conv0.weight`, ..., `fc.bias`).
pub const WEIGHTS: &str = "encoder.safetensors";
/// The `EncoderCard`.
pub const CARD: &str = "encoder.json";
/// The human-readable model card.
pub const MODEL_CARD: &str = "MODEL_CARD.md";
/// Where `encoder.safetensors` keeps the semantic head, if trained.
pub const DETECTOR: &str = "detector.";

/// What rebuilds the CNN and what it was trained on (`encoder.json`).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct EncoderCard {
    pub format_version: u32,
    pub width: usize,
    pub height: usize,
    pub conv_channels: [usize; 3],
    /// Kernel and stride of each conv layer (cards written before it
    /// existed used `DEFAULT_CONV_GEOMETRY`).
    #[serde(default = "default_conv_geometry")]
    pub conv_geometry: [[usize; 2]; 3],
    /// Output size of the CNN (after its last layer and ReLU).
    pub features: usize,
    /// The pretext targets it was trained on.
    pub targets: Vec<pretrain::Target>,
    pub steps: usize,
    pub seed: u64,
    /// The training and validation datasets.
    pub data: PathBuf,
    pub val: PathBuf,
    /// Validation scores at the last step.
    pub val_scores: Vec<pretrain::Score>,
    /// Cells of the semantic head saved with the CNN as `detector.*`
    /// (G² of its grid; 0: none). A policy built from the card feeds it to
    /// ObjectNav's goal (`models::encoders::GoalEmbedder`).
    #[serde(default)]
    pub detector_cells: usize,
    /// The detector's last cell per category is "within this depth" (the
    /// `semantic_near` of its pretraining); None: grid cells only.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub semantic_near: Option<f32>,
    /// The camera of its training frames (their dataset's `[camera]`);
    /// a policy's camera must look as it did (`check_camera`). None: a
    /// card written before it was recorded, taken on trust.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub camera: Option<render::camera::Camera>,
    /// A refit (`aap pretrain-encoder --refit`): the card of the encoder
    /// whose CNN this is, unchanged; only the detector was trained on `data`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub refit_of: Option<Box<EncoderCard>>,
}

fn default_conv_geometry() -> [[usize; 2]; 3] {
    DEFAULT_CONV_GEOMETRY
}

impl EncoderCard {
    /// Refuses a camera that sees other frames than the encoder was
    /// trained on: another pitch, field of view or eye height (a CNN
    /// trained looking down reads a level frame as nonsense, and back).
    /// `whose` names that camera in the error ("env.camera").
    pub fn check_camera(
        &self,
        dir: &Path,
        camera: &render::camera::Camera,
        whose: &str,
    ) -> Result<()> {
        let Some(c) = &self.camera else {
            return Ok(());
        };
        if let Some((field, card, other)) = c.view_mismatch(camera) {
            bail!(
                "encoder {}: trained on frames with camera.{field} = {card}, but {whose} has \
                 {field} = {other}; use the camera of its frames or pretrain an encoder on \
                 this camera's",
                dir.display()
            );
        }
        Ok(())
    }

    /// A model config with this CNN: the size and channels of the card,
    /// `FrameEncoder::Pretrained` (frozen unless `fine_tune`).
    pub fn apply(&self, cfg: &mut ModelConfig, fine_tune: bool) {
        cfg.input = InputKind::Visual {
            width: self.width,
            height: self.height,
        };
        cfg.conv_channels = self.conv_channels;
        cfg.conv_geometry = self.conv_geometry;
        cfg.frame_encoder = FrameEncoder::Pretrained {
            features: self.features,
            frozen: !fine_tune,
            detector_cells: self.detector_cells,
            near_cell: self.semantic_near.is_some(),
        };
    }

    /// The config of the bare CNN (what `pretrain` trains).
    pub fn cnn_config(&self) -> ModelConfig {
        ModelConfig {
            input: InputKind::Visual {
                width: self.width,
                height: self.height,
            },
            conv_channels: self.conv_channels,
            conv_geometry: self.conv_geometry,
            visual_features: self.features,
            frame_encoder: FrameEncoder::Learned,
            ..ModelConfig::default()
        }
    }
}

/// Reads `dir/encoder.json`, refusing another format.
pub fn read_card(dir: &Path) -> Result<EncoderCard> {
    let path = dir.join(CARD);
    let bytes = std::fs::read(&path).with_context(|| {
        format!(
            "reading {} (a folder written by `aap pretrain-encoder`)",
            path.display()
        )
    })?;
    let card: EncoderCard = serde_json::from_slice(&bytes)
        .with_context(|| format!("{}: not an encoder card", path.display()))?;
    if card.format_version != FORMAT_VERSION {
        bail!(
            "{}: format_version {} but this build reads {FORMAT_VERSION}",
            path.display(),
            card.format_version
        );
    }
    if card.features == 0 || card.conv_channels.contains(&0) {
        bail!(
            "{}: features and conv_channels must be at least 1",
            path.display()
        );
    }
    if let Err(e) = card.cnn_config().validate() {
        bail!("{}: {e}", path.display());
    }
    Ok(card)
}

/// Loads `dir`'s CNN into the `visual.` variables of a model built with
/// `EncoderCard::apply`; every tensor of the file must find its variable
/// with the same shape, but the detector's (`detector.*`) are skipped by a
/// model without one (a probe, which trains its own head). Returns how
/// many were loaded.
pub fn load_into(dir: &Path, varmap: &VarMap, dev: &Device) -> Result<usize> {
    let (path, saved) = load_weights(dir, dev)?;
    let data = varmap.data().lock().unwrap();
    let mut names: Vec<&String> = saved.keys().collect();
    names.sort();
    for name in &names {
        let full = format!("visual.{name}");
        if name.starts_with(DETECTOR) && !data.contains_key(&full) {
            continue;
        }
        set_var(&path, &data, name, &full, &saved[*name])?;
    }
    if names.is_empty() {
        bail!("{}: holds no tensor", path.display());
    }
    Ok(names.len())
}

/// Loads `dir`'s detector (`detector.*`) into the variables `prefix` + the
/// rest of each name (a refit's semantic head), every one with its shape.
pub fn load_detector_into(
    dir: &Path,
    varmap: &VarMap,
    dev: &Device,
    prefix: &str,
) -> Result<usize> {
    let (path, saved) = load_weights(dir, dev)?;
    let data = varmap.data().lock().unwrap();
    let mut n = 0;
    for (name, t) in &saved {
        if let Some(rest) = name.strip_prefix(DETECTOR) {
            set_var(&path, &data, name, &format!("{prefix}{rest}"), t)?;
            n += 1;
        }
    }
    if n == 0 {
        bail!("{}: holds no detector tensor", path.display());
    }
    Ok(n)
}

/// `dir/encoder.safetensors`: its path and tensors.
fn load_weights(
    dir: &Path,
    dev: &Device,
) -> Result<(
    PathBuf,
    std::collections::HashMap<String, candle_core::Tensor>,
)> {
    let path = dir.join(WEIGHTS);
    let saved = candle_core::safetensors::load(&path, dev)
        .with_context(|| format!("loading {}", path.display()))?;
    Ok((path, saved))
}

/// Sets the variable `full` to the file's tensor `name`, which must have its shape.
fn set_var(
    path: &Path,
    data: &std::collections::HashMap<String, candle_core::Var>,
    name: &str,
    full: &str,
    t: &candle_core::Tensor,
) -> Result<()> {
    let Some(var) = data.get(full) else {
        bail!(
            "{}: tensor {name:?} has no variable {full:?} in this model",
            path.display()
        );
    };
    if t.dims() != var.dims() {
        bail!(
            "{}: tensor {name:?} is {:?} but the model's {full:?} is {:?}",
            path.display(),
            t.dims(),
            var.dims()
        );
    }
    Ok(var.set(t)?)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_policy_camera_must_look_as_the_encoders_frames_did() {
        let shipped = Path::new(env!("CARGO_MANIFEST_DIR")).join("../assets/encoders/frame64");
        let mut card = read_card(&shipped).unwrap();
        let level = card.camera.expect("the shipped card records its camera");
        assert_eq!(level.pitch, 0.0);
        card.check_camera(&shipped, &level, "env.camera").unwrap();
        let down = render::camera::Camera {
            pitch: 30.0,
            ..level
        };
        let e = card
            .check_camera(&shipped, &down, "env.camera")
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("frame64") && e.contains("camera.pitch = 0") && e.contains("pitch = 30"),
            "{e}"
        );
        let wide = render::camera::Camera {
            hfov: 90.0,
            ..level
        };
        assert!(format!(
            "{:#}",
            card.check_camera(&shipped, &wide, "env.camera")
                .unwrap_err()
        )
        .contains("hfov"));
        // Resolution is the card's width and height, checked elsewhere.
        let small = render::camera::Camera { width: 32, ..level };
        card.check_camera(&shipped, &small, "env.camera").unwrap();
        card.camera = None;
        card.check_camera(&shipped, &down, "env.camera").unwrap();
    }

    #[test]
    fn a_card_without_conv_geometry_reads_as_the_default_and_a_bad_one_is_refused() {
        let shipped = Path::new(env!("CARGO_MANIFEST_DIR")).join("../assets/encoders/frame64");
        let card = read_card(&shipped).unwrap();
        assert_eq!(card.conv_geometry, DEFAULT_CONV_GEOMETRY);
        let mut cfg = ModelConfig::default();
        card.apply(&mut cfg, false);
        assert_eq!(cfg.conv_geometry, DEFAULT_CONV_GEOMETRY);

        let dir = tempfile::tempdir().unwrap();
        let bad = EncoderCard {
            conv_geometry: [[8, 4], [4, 2], [9, 1]],
            ..card
        };
        std::fs::write(dir.path().join(CARD), serde_json::to_vec(&bad).unwrap()).unwrap();
        let err = format!("{:#}", read_card(dir.path()).unwrap_err());
        assert!(err.contains(CARD) && err.contains("conv_geometry"), "{err}");
    }
}
