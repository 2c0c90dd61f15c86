//! `train.toml`: every hyperparameter of a PPO run in one place. Defaults
//! are the paper's AllenAct settings (docs/PROTOCOL.md §PPO).

use crate::models::{GoalKind, InputKind, ModelConfig};
use anyhow::{bail, Context, Result};
use render::camera::Camera;
use render::envs::particle::{ParticleConfig, ParticleTask};
use render::sim::TaskKind;
use render::tasks::oracle::Teacher;
use render::tasks::sampler::{DriftDist, SamplerConfig};
use render::tasks::TaskConfig;
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct PpoConfig {
    /// Environments stepped together.
    pub num_envs: usize,
    /// Steps per environment in one rollout (T).
    pub rollout: usize,
    /// Passes over each rollout (paper: 4).
    pub epochs: usize,
    /// Minibatches per epoch; each holds whole environment sequences (BPTT).
    pub minibatches: usize,
    /// Adam's initial learning rate (paper: 3e-4 visual, 1e-3 particle).
    pub lr: f64,
    /// Decay the learning rate linearly to 0 over `total_steps`.
    pub anneal_lr: bool,
    /// Reward discount γ (paper: 0.99).
    pub gamma: f32,
    /// λ of generalised advantage estimation (paper: 0.95).
    pub gae_lambda: f32,
    /// ε of the clipped surrogate.
    pub clip: f32,
    /// c_v, the value loss's weight (clipped at ±`clip` around the rollout's value).
    pub value_coef: f32,
    /// c_e, the entropy bonus's weight.
    pub entropy_coef: f32,
    /// Gradients are rescaled to at most this global L2 norm.
    pub max_grad_norm: f64,
    /// α of `L = L_PPO + α L_forward` (models without a forward head ignore it).
    pub forward_coef: f32,
    /// Standardise the advantages of each minibatch (CleanRL's `norm_adv`).
    pub normalize_advantages: bool,
    /// β of an auxiliary imitation term `β · CE(π(·|s), a*)` against the
    /// drift-aware expert's action a* in the states the policy visits
    /// (on-policy distillation, "kickstarting": Schmitt et al. 2018; AllenAct's
    /// expert-action imitation). Not the paper's protocol, which is 0 (off).
    pub imitation_coef: f32,
    /// β decays linearly to 0 over this many env steps (0: constant β).
    pub imitation_steps: u64,
    /// Navigation: whose action a* is, `"oracle"` (privileged, the default),
    /// `"explorer"` (ObjectNav: acts only on what has been in view),
    /// `"wanderer"` (ObjectNav: searches by the free space around it) or
    /// `"scout"` (ObjectNav: the same search with every turn one the frame
    /// explains).
    pub teacher: Teacher,
    /// Each minibatch's envs are split into this many shards, each replayed
    /// and differentiated on its own rayon task (`ppo::shards`), the loss
    /// computed once over all of them: the same gradient up to the order of
    /// float sums, about that many cores busy instead of one op at a time.
    /// A setting rather than the thread count, so a seed gives the same run
    /// on any machine; 1 (the default, and what a config without it means)
    /// is the unsharded update.
    pub shards: usize,
    /// The rollout's envs are cut into this many groups, and one group's
    /// env step (physics, resets, rendering) runs on a second thread while
    /// the policy acts for the next group (`ppo::rollout::collect`). The
    /// policy then steps smaller batches, so the run depends on it (not on
    /// the thread count); 1 (the default) is the ungrouped rollout, 2 keeps
    /// two cores busy through a visual rollout.
    pub env_groups: usize,
}

impl PpoConfig {
    /// β of the imitation term after `env_steps` steps of training.
    pub fn imitation_at(&self, env_steps: u64) -> f32 {
        if self.imitation_steps == 0 {
            return self.imitation_coef;
        }
        let left = 1.0 - env_steps as f64 / self.imitation_steps as f64;
        self.imitation_coef * left.max(0.0) as f32
    }
}

impl Default for PpoConfig {
    fn default() -> Self {
        PpoConfig {
            num_envs: 16,
            rollout: 128,
            epochs: 4,
            minibatches: 1,
            lr: 3e-4,
            anneal_lr: true,
            gamma: 0.99,
            gae_lambda: 0.95,
            clip: 0.1,
            value_coef: 0.5,
            entropy_coef: 0.01,
            max_grad_norm: 0.5,
            forward_coef: 1.0,
            normalize_advantages: true,
            imitation_coef: 0.0,
            imitation_steps: 0,
            teacher: Teacher::Oracle,
            shards: 1,
            env_groups: 1,
        }
    }
}

/// Which environments the run trains in.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(tag = "family", rename_all = "snake_case", deny_unknown_fields)]
pub enum EnvSection {
    Particle {
        /// `point_nav` or `object_push`.
        task: ParticleTask,
        /// Arena, dynamics and reward settings.
        #[serde(default)]
        config: ParticleConfig,
        /// Rotation drift per episode ~ U(lo, hi) degrees (paper: ±90).
        #[serde(default = "particle_train_drift")]
        drift_deg: (f32, f32),
    },
    Nav {
        /// A folder of .glb training houses.
        scenes: PathBuf,
        /// `pointnav` or `objectnav`.
        task: TaskKind,
        /// Success radius, step limit and reward shaping.
        #[serde(default)]
        rules: TaskConfig,
        /// The agent's camera (64² by default).
        #[serde(default = "nav_camera")]
        camera: Camera,
        /// Drift per episode (paper: d_m ~ U(±0.05) m, d_r ~ U(±15°)).
        #[serde(default = "nav_train_drift")]
        drift: DriftDist,
        /// How start/goal pairs are drawn in each house.
        #[serde(default)]
        sampler: SamplerConfig,
        /// PointNav: the radius `End` must fall within to succeed in the
        /// training episodes only (default: `rules.pointnav_success_distance`).
        /// Below the eval's radius it trains a stopping margin (measured in
        /// docs/RESULTS.md, "a stopping margin": `End` moves inwards, SR
        /// stays level). `env.json` keeps `rules`, so evaluation still uses
        /// their radius.
        #[serde(default)]
        train_success_distance: Option<f32>,
    },
}

fn particle_train_drift() -> (f32, f32) {
    render::envs::particle::TRAIN_DRIFT_DEG
}

fn nav_camera() -> Camera {
    Camera {
        width: 64,
        height: 64,
        ..Camera::default()
    }
}

fn nav_train_drift() -> DriftDist {
    DriftDist::PAPER_TRAIN
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TrainConfig {
    /// "aap", "embclip", ... (`models::MODEL_NAMES`).
    pub model: String,
    /// Seeds the weights, the environments' episodes and action sampling.
    #[serde(default)]
    pub seed: u64,
    /// Environment steps to train for (all envs together).
    pub total_steps: u64,
    /// Write a checkpoint every this many updates (and at the end).
    #[serde(default = "default_checkpoint_every")]
    pub checkpoint_every: u64,
    /// Also keep a copy of the checkpoint each time the run passes a
    /// multiple of this many env steps, in `checkpoints/step_NNNNNNNNNN/`
    /// (the paper evaluates every 1M steps); `checkpoint/` stays the latest.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub keep_checkpoint_every_steps: Option<u64>,
    /// Which environments the run trains in (`[env]`).
    pub env: EnvSection,
    /// The PPO hyperparameters (`[ppo]`).
    #[serde(default)]
    pub ppo: PpoConfig,
    /// Model sizes. Fields left out come from the environment's default
    /// (`ModelConfig::particle` for particles, the 64² CPU AAP for visual).
    #[serde(default)]
    pub model_config: Option<toml::Table>,
    /// A pretrained CNN for visual models (`aap pretrain-encoder`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub encoder: Option<EncoderSection>,
}

/// `[encoder]`: the policy's CNN comes from a pretrained frame encoder,
/// loaded when the run starts (a resume takes it from the checkpoint).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct EncoderSection {
    /// The folder `aap pretrain-encoder --out` wrote.
    pub path: PathBuf,
    /// Train the CNN with the policy; false (the default, as the paper
    /// does with CLIP) keeps it frozen and rollouts keep its features.
    #[serde(default)]
    pub fine_tune: bool,
}

fn default_checkpoint_every() -> u64 {
    10
}

impl TrainConfig {
    pub fn load(path: &Path) -> Result<TrainConfig> {
        Self::load_with(path, &[])
    }

    /// `load` with command-line overrides `KEY=VALUE`, the key a dotted path
    /// (`ppo.lr=3e-5`, `env.drift.drift_m=[-0.05, 0.2]`) and the value TOML
    /// (a bare word is taken as a string); the result is checked like a file.
    pub fn load_with(path: &Path, sets: &[String]) -> Result<TrainConfig> {
        let (text, what) = dataset::config::read_toml_with_sets(path, sets)?;
        Self::from_toml(&text, &what)
    }

    /// Parses and checks TOML text; `what` names its source in errors.
    pub fn from_toml(text: &str, what: &str) -> Result<TrainConfig> {
        let cfg: TrainConfig =
            toml::from_str(text).with_context(|| format!("{what}: invalid training config"))?;
        cfg.validate()
            .with_context(|| format!("{what}: invalid training config"))?;
        Ok(cfg)
    }

    /// Checks every field a user sets; the message names the field.
    pub fn validate(&self) -> Result<()> {
        if !crate::models::MODEL_NAMES.contains(&self.model.as_str()) {
            bail!(
                "model {:?} is not one of {}",
                self.model,
                crate::models::MODEL_NAMES.join(", ")
            );
        }
        let p = &self.ppo;
        for (name, v) in [
            ("ppo.num_envs", p.num_envs),
            ("ppo.rollout", p.rollout),
            ("ppo.epochs", p.epochs),
            ("ppo.minibatches", p.minibatches),
            ("ppo.shards", p.shards),
            ("ppo.env_groups", p.env_groups),
        ] {
            if v == 0 {
                bail!("{name} must be at least 1");
            }
        }
        if !p.num_envs.is_multiple_of(p.minibatches) {
            bail!(
                "ppo.minibatches ({}) must divide ppo.num_envs ({}): minibatches hold whole env sequences",
                p.minibatches,
                p.num_envs
            );
        }
        if p.env_groups > p.num_envs {
            bail!(
                "ppo.env_groups ({}) must be at most ppo.num_envs ({})",
                p.env_groups,
                p.num_envs
            );
        }
        if p.rollout < 2 {
            bail!("ppo.rollout must be at least 2");
        }
        if !(p.lr.is_finite() && p.lr > 0.0) {
            bail!("ppo.lr must be finite and > 0, got {}", p.lr);
        }
        for (name, v) in [("ppo.gamma", p.gamma), ("ppo.gae_lambda", p.gae_lambda)] {
            if !(0.0..=1.0).contains(&v) {
                bail!("{name} must be in [0, 1], got {v}");
            }
        }
        if !(p.clip > 0.0 && p.clip.is_finite()) {
            bail!("ppo.clip must be > 0, got {}", p.clip);
        }
        for (name, v) in [
            ("ppo.value_coef", p.value_coef),
            ("ppo.entropy_coef", p.entropy_coef),
            ("ppo.forward_coef", p.forward_coef),
            ("ppo.imitation_coef", p.imitation_coef),
        ] {
            if !(v.is_finite() && v >= 0.0) {
                bail!("{name} must be finite and >= 0, got {v}");
            }
        }
        if p.max_grad_norm.is_nan() || p.max_grad_norm <= 0.0 {
            bail!("ppo.max_grad_norm must be > 0");
        }
        if self.total_steps == 0 {
            bail!("total_steps must be at least 1");
        }
        if self.checkpoint_every == 0 {
            bail!("checkpoint_every must be at least 1");
        }
        if self.keep_checkpoint_every_steps == Some(0) {
            bail!("keep_checkpoint_every_steps must be at least 1 (or left out)");
        }
        match &self.env {
            EnvSection::Particle {
                config,
                drift_deg,
                task,
            } => {
                config.validate()?;
                if let (true, Some(why)) = (p.imitation_coef > 0.0, no_particle_expert(*task)) {
                    bail!(why);
                }
                if !(drift_deg.0.is_finite()
                    && drift_deg.1.is_finite()
                    && drift_deg.0 <= drift_deg.1)
                {
                    bail!("env.drift_deg must be finite with lo <= hi, got {drift_deg:?}");
                }
            }
            EnvSection::Nav {
                rules,
                camera,
                drift,
                train_success_distance,
                ..
            } => {
                rules
                    .validate()
                    .map_err(|e| anyhow::anyhow!("env.rules: {e}"))?;
                if let Some(r) = train_success_distance {
                    if !(r.is_finite() && *r > 0.0) {
                        bail!("env.train_success_distance must be finite and > 0, got {r}");
                    }
                }
                camera
                    .validate()
                    .map_err(|e| anyhow::anyhow!("env.camera: {e}"))?;
                drift
                    .validate()
                    .map_err(|e| anyhow::anyhow!("env.drift.{e}"))?;
            }
        }
        self.model_config().map(|_| ())
    }

    /// The model's sizes: the environment's default with `model_config`'s
    /// fields on top.
    pub fn model_config(&self) -> Result<ModelConfig> {
        let base = match &self.env {
            EnvSection::Particle { task, .. } => ModelConfig::particle(task.obs_dim()),
            EnvSection::Nav { task, camera, .. } => ModelConfig {
                input: InputKind::Visual {
                    width: camera.width as usize,
                    height: camera.height as usize,
                },
                goal: match task {
                    TaskKind::PointNav => GoalKind::PointNav,
                    TaskKind::ObjectNav => GoalKind::ObjectNav {
                        categories: render::tasks::OBJECTNAV_CATEGORIES.len(),
                    },
                },
                ..ModelConfig::default()
            },
        };
        let mut base = base;
        if let Some(e) = &self.encoder {
            let EnvSection::Nav { camera, .. } = &self.env else {
                bail!("[encoder]: a pretrained frame encoder needs a visual (nav) environment");
            };
            let card = crate::encoder::read_card(&e.path)?;
            if (card.width, card.height) != (camera.width as usize, camera.height as usize) {
                bail!(
                    "[encoder] {}: the encoder takes {}x{} frames but env.camera is {}x{}",
                    e.path.display(),
                    card.width,
                    card.height,
                    camera.width,
                    camera.height
                );
            }
            card.check_camera(&e.path, camera, "env.camera")
                .context("[encoder]")?;
            card.apply(&mut base, e.fine_tune);
        }
        let Some(over) = &self.model_config else {
            return Ok(base);
        };
        // Through JSON, which keeps `null` (TOML drops `None` fields).
        let mut table = serde_json::to_value(&base)?;
        let fields = table.as_object_mut().expect("a struct");
        for (k, v) in over {
            if !fields.contains_key(k) {
                bail!("model_config.{k} is not a model field");
            }
            fields.insert(k.clone(), serde_json::to_value(v)?);
        }
        let cfg: ModelConfig =
            serde_json::from_value(table).context("model_config: a field has the wrong type")?;
        cfg.validate().map_err(|e| anyhow::anyhow!(e))?;
        match (&self.env, cfg.input) {
            (EnvSection::Nav { camera, .. }, InputKind::Visual { width, height })
                if (width, height) == (camera.width as usize, camera.height as usize) => {}
            (EnvSection::Particle { task, .. }, InputKind::State { dim })
                if dim == task.obs_dim() => {}
            _ => bail!("model_config.input does not match the environment's observations"),
        }
        Ok(cfg)
    }

    /// What the checkpoint records for evaluation.
    pub fn env_config(&self) -> crate::envcfg::EnvConfig {
        match &self.env {
            EnvSection::Particle { task, config, .. } => crate::envcfg::EnvConfig::Particle {
                task: *task,
                config: config.clone(),
            },
            EnvSection::Nav { rules, camera, .. } => crate::envcfg::EnvConfig::Nav {
                task: rules.clone(),
                camera: *camera,
            },
        }
    }
}

/// Why particle `task` has no expert to imitate, if it has none: the
/// scripted pusher keeps a hysteresis bit per episode that a resumed run
/// could not restore; only PointNav's expert is memoryless.
pub fn no_particle_expert(task: ParticleTask) -> Option<String> {
    (task != ParticleTask::PointNav).then(|| {
        format!(
            "ppo.imitation_coef: particle {} has no memoryless expert to imitate; only pointnav does",
            task.name()
        )
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_shipped_training_config_is_valid() {
        let dir = Path::new(concat!(env!("CARGO_MANIFEST_DIR"), "/../assets/configs"));
        let mut n = 0;
        for e in std::fs::read_dir(dir).unwrap() {
            let p = e.unwrap().path();
            let name = p.file_name().unwrap().to_string_lossy().into_owned();
            if name.starts_with("train_") && name.ends_with(".toml") {
                // Paths in the configs are relative to the repository root,
                // and unit tests run in `train/`.
                let root = concat!(env!("CARGO_MANIFEST_DIR"), "/..");
                let text = std::fs::read_to_string(&p).unwrap();
                let sets: Vec<String> = text
                    .lines()
                    .find_map(|l| l.trim().strip_prefix("path = \"assets/"))
                    .map(|rest| {
                        let rel = rest.trim_end_matches('"');
                        vec![format!("encoder.path={root}/assets/{rel}")]
                    })
                    .unwrap_or_default();
                let cfg =
                    TrainConfig::load_with(&p, &sets).unwrap_or_else(|e| panic!("{name}: {e:#}"));
                let m = cfg.model_config().unwrap();
                if let EnvSection::Nav { task, camera, .. } = &cfg.env {
                    if *task == TaskKind::ObjectNav {
                        assert!(
                            camera.pitch > 0.0,
                            "{name}: ObjectNav needs a camera looking down"
                        );
                        assert!(matches!(m.goal, GoalKind::ObjectNav { categories: 12 }));
                    }
                }
                n += 1;
            }
        }
        assert!(n >= 5, "only {n} training configs found");
    }

    #[test]
    fn an_encoder_is_refused_on_a_camera_it_was_not_trained_on() {
        let root = concat!(env!("CARGO_MANIFEST_DIR"), "/..");
        let p = Path::new(root).join("assets/configs/train_pointnav_frozen.toml");
        let enc = format!("encoder.path={root}/assets/encoders/frame64");
        let cfg = TrainConfig::load_with(&p, std::slice::from_ref(&enc)).unwrap();
        cfg.model_config().unwrap();
        let down = TrainConfig::load_with(&p, &[enc, "env.camera.pitch=30.0".into()]);
        let e = format!("{:#}", down.unwrap_err());
        assert!(
            e.contains("frame64") && e.contains("env.camera.pitch"),
            "{e}"
        );
    }

    #[test]
    fn set_overrides_any_field_and_names_a_bad_one() {
        let p = Path::new(concat!(
            env!("CARGO_MANIFEST_DIR"),
            "/../assets/configs/train_pointnav.toml"
        ));
        let sets = |s: &[&str]| s.iter().map(|x| x.to_string()).collect::<Vec<_>>();
        let cfg = TrainConfig::load_with(
            p,
            &sets(&[
                "ppo.lr=3e-5",
                "env.drift.drift_m = [-0.05, 0.2]",
                "model_config.initial_embeddings=learned",
            ]),
        )
        .unwrap();
        assert_eq!(cfg.ppo.lr, 3e-5);
        let EnvSection::Nav { drift, .. } = &cfg.env else {
            panic!("a nav config")
        };
        assert_eq!(drift.drift_m, (-0.05, 0.2));
        assert_eq!(
            cfg.model_config.as_ref().unwrap()["initial_embeddings"].as_str(),
            Some("learned")
        );
        let plain = TrainConfig::load(p).unwrap();
        assert_eq!(cfg.ppo.epochs, plain.ppo.epochs, "the rest is the file's");
        // A training-only radius leaves the rules evaluation rebuilds alone.
        let margin =
            TrainConfig::load_with(p, &sets(&["env.train_success_distance=0.15"])).unwrap();
        assert_eq!(margin.env_config(), plain.env_config());

        for (set, says) in [
            ("ppo.lrr=1", "lrr"),
            ("ppo.lr=fast", "fast"),
            ("ppo.lr", "KEY=VALUE"),
            ("seed.x=1", "seed is not a table"),
            ("ppo..lr=1", "dotted"),
            ("ppo.lr=-1", "ppo.lr"),
            ("env.drift.random_disabled=1.5", "env.drift.random_disabled"),
            (
                "env.train_success_distance=-0.1",
                "env.train_success_distance",
            ),
        ] {
            let err = format!(
                "{:#}",
                TrainConfig::load_with(p, &sets(&[set])).unwrap_err()
            );
            assert!(err.contains(says), "{set}: {err}");
        }
    }

    #[test]
    fn imitation_weight_decays_linearly_to_zero_or_stays() {
        let p = PpoConfig {
            imitation_coef: 2.0,
            imitation_steps: 100,
            ..Default::default()
        };
        let at: Vec<f32> = [0, 25, 100, 150].map(|s| p.imitation_at(s)).into();
        assert_eq!(at, [2.0, 1.5, 0.0, 0.0]);
        let constant = PpoConfig {
            imitation_steps: 0,
            ..p
        };
        assert_eq!(constant.imitation_at(1_000_000), 2.0);
        assert_eq!(PpoConfig::default().imitation_at(0), 0.0, "off by default");
    }

    #[test]
    fn model_config_overrides_keep_the_environments_defaults() {
        let cfg: TrainConfig = toml::from_str(
            "model = \"aap\"\ntotal_steps = 1\n[env]\nfamily = \"particle\"\ntask = \"object_push\"\n[model_config]\nbelief = 32\n",
        )
        .unwrap();
        let m = cfg.model_config().unwrap();
        assert_eq!(m.belief, 32);
        assert_eq!(m.input, InputKind::State { dim: 10 });
        assert_eq!(m.end_action, None, "particles have no End action");
        assert_eq!(m.num_actions, 12);
    }
}
