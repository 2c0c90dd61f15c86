//! Who acts in an evaluation: a trained policy (any model, through the
//! `Policy` trait), the drift-aware scripted oracle, or a uniform-random
//! agent. All run through the same evaluator, so the oracle and random rows
//! check the evaluator itself and serve as reference rows.

use anyhow::{bail, Context, Result};
use candle_core::{Device, Tensor};
use rand::Rng;
use rand_chacha::ChaCha8Rng;
use render::envs::nav::NavObs;
use render::envs::particle::{scripted, ParticleConfig, ParticleTask};
use render::tasks::oracle::Teacher;
use render::tasks::NavSim;
use train::models::ModelConfig;
use train::policy::{Policy, RecState};

/// What the agents see of the running environments this step; one entry
/// per environment slot, `None`/inactive where no episode runs.
pub enum View<'a> {
    Nav {
        obs: &'a [Option<NavObs>],
        sims: &'a [Option<&'a NavSim>],
    },
    Particle {
        /// `slots × dim` row-major (rows of inactive slots are ignored).
        states: &'a [f32],
        dim: usize,
        /// Each slot's rotation drift, degrees (what the oracle knows).
        drifts: &'a [f32],
        /// `slots × 4` raw (Δpos, Δvel) of each slot's last action (zeros
        /// at an episode's start): the odometry Meta-RL adapts from.
        odometry: &'a [f32],
        config: &'a ParticleConfig,
        task: ParticleTask,
    },
}

impl View<'_> {
    pub fn slots(&self) -> usize {
        match self {
            View::Nav { obs, .. } => obs.len(),
            View::Particle { drifts, .. } => drifts.len(),
        }
    }
}

/// The action embeddings of a step, `[slots, actions, dim]` row-major.
#[derive(Clone, Debug)]
pub struct Embeddings {
    pub data: Vec<f32>,
    pub actions: usize,
    pub dim: usize,
}

impl Embeddings {
    /// Slot `i`'s `actions × dim` block.
    pub fn slot(&self, i: usize) -> &[f32] {
        let n = self.actions * self.dim;
        &self.data[i * n..(i + 1) * n]
    }
}

/// One step's choices: an action per slot (0 for inactive slots, which
/// the environment ignores) and, for models that have them, the action
/// embeddings the choice was made from.
pub struct Decision {
    pub actions: Vec<usize>,
    pub embeddings: Option<Embeddings>,
}

pub trait Agent {
    /// Model name of a policy ("aap", ...) or "oracle" / "random".
    fn name(&self) -> &str;
    /// A replay over `slots` environments starts (recurrent state is sized here).
    fn begin_split(&mut self, _slots: usize) -> Result<()> {
        Ok(())
    }
    /// Environment `env` starts a new episode.
    fn begin_episode(&mut self, env: usize) -> Result<()>;
    /// Chooses the actions of the active slots. `rngs[i]` is the
    /// per-episode generator of slot `i` (None where inactive): drawing only
    /// from it keeps results independent of batching.
    fn act(&mut self, view: &View, rngs: &mut [Option<ChaCha8Rng>]) -> Result<Decision>;
    /// Navigation observations must carry depth and semantic frames (an
    /// agent that reads the ground truth, such as `--oracle-detector`).
    fn needs_ground_truth(&self) -> bool {
        false
    }
}

/// Samples an index from `softmax(logits)` with one uniform draw.
pub fn sample_softmax(logits: &[f32], rng: &mut ChaCha8Rng) -> Result<usize> {
    let max = logits.iter().copied().fold(f32::NEG_INFINITY, f32::max);
    if !max.is_finite() || logits.iter().any(|l| l.is_nan()) {
        bail!("policy logits are not finite: {logits:?}");
    }
    let w: Vec<f64> = logits.iter().map(|&l| ((l - max) as f64).exp()).collect();
    let total: f64 = w.iter().sum();
    let mut u = rng.random::<f64>() * total;
    for (i, &x) in w.iter().enumerate() {
        if u < x {
            return Ok(i);
        }
        u -= x;
    }
    Ok(w.len() - 1)
}

/// The first index of the largest logit (a NaN is an error, as in sampling).
pub fn argmax(logits: &[f32]) -> Result<usize> {
    if logits.is_empty() || logits.iter().any(|l| l.is_nan()) {
        bail!("policy logits are not finite: {logits:?}");
    }
    Ok(logits
        .iter()
        .enumerate()
        .fold(0, |best, (i, &l)| if l > logits[best] { i } else { best }))
}

/// A trained (or untrained) model acting by sampling from its logits
/// (divided by a `temperature`), or, `greedy`, taking the most likely action.
pub struct PolicyAgent {
    name: String,
    policy: Box<dyn Policy>,
    config: ModelConfig,
    state: RecState,
    device: Device,
    greedy: bool,
    temperature: f32,
    oracle_detector: Option<OracleDetector>,
    oracle_stop: bool,
}

/// The logit the oracle detector gives a cell that holds its category
/// (minus it where none): p ≈ 0.9975, as sure as the trained head gets.
pub const ORACLE_DETECTOR_LOGIT: f32 = 6.0;

/// `--oracle-detector`: the frozen encoder's detector logits replaced by
/// the ground truth of the frame (the renderer's semantic and depth
/// frames through the pretraining target, `semantic_grid`), so an
/// evaluation measures what a perfect detector would give the same policy.
#[derive(Clone, Copy, Debug)]
struct OracleDetector {
    grid: usize,
    near_metres: f32,
}

impl PolicyAgent {
    /// A policy over `slots` environments, recurrent state zeroed.
    pub fn new(
        name: &str,
        policy: Box<dyn Policy>,
        config: ModelConfig,
        slots: usize,
    ) -> Result<PolicyAgent> {
        let state = policy.initial_state(slots)?;
        Ok(PolicyAgent {
            name: name.to_string(),
            policy,
            config,
            state,
            device: train::device::current(),
            greedy: false,
            temperature: 1.0,
            oracle_detector: None,
            oracle_stop: false,
        })
    }

    /// An oracle stop (a diagnostic): `End` is taken exactly when it would
    /// succeed and never otherwise (the policy's `End` logit is masked out),
    /// so SR measures the policy's search alone. Refused for a model
    /// without an `End` action.
    pub fn oracle_stop(mut self, on: bool) -> Result<PolicyAgent> {
        if on && self.config.end_action.is_none() {
            bail!(
                "--oracle-stop: the {} checkpoint has no End action",
                self.name
            );
        }
        self.oracle_stop = on;
        Ok(self)
    }

    /// Read the ground truth instead of the frozen detector's logits
    /// (`OracleDetector`), its near cell at `near_metres` of depth; refused
    /// for a model without a frozen detector that has a near cell.
    pub fn oracle_detector(mut self, near_metres: Option<f32>) -> Result<PolicyAgent> {
        let Some(m) = near_metres else {
            return Ok(self);
        };
        if !(m.is_finite() && m > 0.0) {
            bail!("--oracle-detector must be finite and > 0 metres, got {m}");
        }
        let train::models::FrameEncoder::Pretrained {
            detector_cells,
            frozen: true,
            near_cell: true,
            ..
        } = self.config.frame_encoder
        else {
            bail!(
                "--oracle-detector: this {} checkpoint has no frozen encoder whose detector has a near cell (`aap pretrain-encoder --semantic-near`)",
                self.name
            );
        };
        if !matches!(self.config.goal, train::models::GoalKind::ObjectNav { .. }) {
            bail!(
                "--oracle-detector: the {} checkpoint is not an ObjectNav policy",
                self.name
            );
        }
        let grid = ((detector_cells - 1) as f64).sqrt().round() as usize;
        if grid * grid + 1 != detector_cells {
            bail!("--oracle-detector: {detector_cells} detector cells are not a square grid and a near cell");
        }
        self.oracle_detector = Some(OracleDetector {
            grid,
            near_metres: m,
        });
        Ok(self)
    }

    /// `preprocess`'s output with its detector logits (its last columns)
    /// replaced by the ground truth of each slot's frame (0 where inactive).
    fn ground_truth_logits(
        &self,
        input: &Tensor,
        od: OracleDetector,
        obs: &[Option<NavObs>],
    ) -> Result<Tensor> {
        use train::encoder::pretrain::{semantic_grid, CATEGORIES};
        let (w, h) = match self.config.input {
            train::models::InputKind::Visual { width, height } => (width, height),
            train::models::InputKind::State { .. } => bail!("--oracle-detector needs frames"),
        };
        let cols = CATEGORIES * (od.grid * od.grid + 1);
        let (n, d) = input.dims2()?;
        let mut gt = vec![0f32; n * cols];
        for (i, o) in obs.iter().enumerate() {
            let Some(o) = o else { continue };
            let (Some(classes), Some(depth)) = (&o.semantic, &o.depth) else {
                bail!("--oracle-detector: slot {i}'s observation has no semantic or depth frame");
            };
            let cells = semantic_grid(classes, Some((depth, od.near_metres)), w, h, od.grid);
            for (g, c) in gt[i * cols..(i + 1) * cols].iter_mut().zip(cells) {
                *g = if c > 0.5 {
                    ORACLE_DETECTOR_LOGIT
                } else {
                    -ORACLE_DETECTOR_LOGIT
                };
            }
        }
        let gt = Tensor::from_vec(gt, (n, cols), input.device())?;
        Ok(Tensor::cat(&[&input.narrow(1, 0, d - cols)?, &gt], 1)?)
    }

    /// Act by the argmax of the logits instead of sampling from them.
    pub fn greedy(mut self, greedy: bool) -> PolicyAgent {
        self.greedy = greedy;
        self
    }

    /// Sample from `softmax(logits / t)`: below 1 the policy keeps to
    /// what it ranks first more often (0 would be `greedy`), above 1 it
    /// spreads out. Refused unless finite and > 0.
    pub fn temperature(mut self, t: f32) -> Result<PolicyAgent> {
        if !(t.is_finite() && t > 0.0) {
            bail!("--temperature must be finite and > 0, got {t}");
        }
        self.temperature = t;
        Ok(self)
    }

    pub fn config(&self) -> &ModelConfig {
        &self.config
    }
}

impl Agent for PolicyAgent {
    fn name(&self) -> &str {
        &self.name
    }

    fn begin_split(&mut self, slots: usize) -> Result<()> {
        self.state = self.policy.initial_state(slots)?;
        Ok(())
    }

    fn begin_episode(&mut self, env: usize) -> Result<()> {
        Ok(self.state.reset_env(env)?)
    }

    fn act(&mut self, view: &View, rngs: &mut [Option<ChaCha8Rng>]) -> Result<Decision> {
        let mut tensors = match view {
            View::Nav { obs, .. } => {
                let slots: Vec<Option<&NavObs>> = obs.iter().map(Option::as_ref).collect();
                train::obs::nav_slot_tensors(&slots, &self.config, &self.device)?
            }
            View::Particle {
                states, odometry, ..
            } => {
                let mut t = train::obs::state_obs_tensors(states, &self.config, &self.device)?;
                t.odometry = Some(train::obs::particle_odometry_tensor(
                    odometry,
                    &self.device,
                )?);
                t
            }
        };
        tensors.input = self.policy.preprocess(&tensors.input)?;
        if let (Some(od), View::Nav { obs, .. }) = (self.oracle_detector, view) {
            tensors.input = self.ground_truth_logits(&tensors.input, od, obs)?;
        }
        let (out, next) = self.policy.step(&tensors.as_obs(), &self.state)?;
        // Detached, as the trainer's rollout does: the weights are `Var`s, so
        // an attached state kept every step's graph alive until the split
        // ended (2.9 GB for 8 visual AAP episodes, and twice the time).
        self.state = next.detach();
        let mut logits = out.logits.to_vec2::<f32>()?;
        if self.temperature != 1.0 {
            let t = self.temperature;
            logits.iter_mut().flatten().for_each(|l| *l /= t);
        }
        let stop = match (self.oracle_stop, self.config.end_action, view) {
            (true, Some(end), View::Nav { sims, .. }) => {
                for l in &mut logits {
                    l[end] = f32::NEG_INFINITY;
                }
                Some((end, *sims))
            }
            _ => None,
        };
        let mut actions = vec![0usize; logits.len()];
        for (i, rng) in rngs.iter_mut().enumerate() {
            if let Some(rng) = rng {
                actions[i] = if self.greedy {
                    argmax(&logits[i])
                } else {
                    sample_softmax(&logits[i], rng)
                }
                .with_context(|| format!("{} in environment slot {i}", self.name))?;
                if let Some((end, sims)) = stop {
                    if sims[i].is_some_and(|s| s.succeeded_at_end()) {
                        actions[i] = end;
                    }
                }
            }
        }
        let a: Vec<u32> = actions.iter().map(|&a| a as u32).collect();
        let a = Tensor::from_vec(a, actions.len(), &self.device)?;
        self.policy.record_actions(&mut self.state, &a)?;
        let embeddings = match out.embeddings {
            Some(e) => {
                let (_, n, d) = e.dims3()?;
                Some(Embeddings {
                    data: e.flatten_all()?.to_vec1::<f32>()?,
                    actions: n,
                    dim: d,
                })
            }
            None => None,
        };
        Ok(Decision {
            actions,
            embeddings,
        })
    }

    fn needs_ground_truth(&self) -> bool {
        self.oracle_detector.is_some()
    }
}

/// The drift-aware scripted oracle (navigation: `oracle_action`, or the
/// exploring teacher; particle: the scripted PointNav / ObjectPush controllers).
#[derive(Default)]
pub struct OracleAgent {
    teacher: Teacher,
    pushers: Vec<scripted::ScriptedPusher>,
}

impl OracleAgent {
    /// The scripted agent that acts as `teacher` in navigation.
    pub fn new(teacher: Teacher) -> OracleAgent {
        OracleAgent {
            teacher,
            pushers: Vec::new(),
        }
    }
}

impl Agent for OracleAgent {
    fn name(&self) -> &str {
        self.teacher.name()
    }

    fn begin_episode(&mut self, env: usize) -> Result<()> {
        if self.pushers.len() <= env {
            self.pushers.resize_with(env + 1, Default::default);
        }
        self.pushers[env].reset();
        Ok(())
    }

    fn act(&mut self, view: &View, rngs: &mut [Option<ChaCha8Rng>]) -> Result<Decision> {
        let mut actions = vec![0; view.slots()];
        for (i, a) in actions.iter_mut().enumerate() {
            if rngs[i].is_none() {
                continue;
            }
            *a = match view {
                View::Nav { sims, .. } => match sims[i] {
                    Some(sim) => self.teacher.action(sim),
                    None => 0,
                },
                View::Particle {
                    states,
                    dim,
                    drifts,
                    config,
                    task,
                    ..
                } => {
                    let obs = &states[i * dim..(i + 1) * dim];
                    match task {
                        ParticleTask::PointNav => scripted::pointnav_action(obs, drifts[i], config),
                        ParticleTask::ObjectPush => {
                            if self.pushers.len() <= i {
                                self.pushers.resize_with(i + 1, Default::default);
                            }
                            self.pushers[i].act(obs, drifts[i], config)
                        }
                    }
                }
            };
        }
        Ok(Decision {
            actions,
            embeddings: None,
        })
    }
}

/// Uniformly random actions (`End` included in navigation).
pub struct RandomAgent {
    pub num_actions: usize,
}

impl Agent for RandomAgent {
    fn name(&self) -> &str {
        "random"
    }

    fn begin_episode(&mut self, _env: usize) -> Result<()> {
        Ok(())
    }

    fn act(&mut self, view: &View, rngs: &mut [Option<ChaCha8Rng>]) -> Result<Decision> {
        let mut actions = vec![0; view.slots()];
        for (a, rng) in actions.iter_mut().zip(rngs.iter_mut()) {
            if let Some(rng) = rng {
                *a = rng.random_range(0..self.num_actions);
            }
        }
        Ok(Decision {
            actions,
            embeddings: None,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    #[test]
    fn softmax_sampling_follows_the_probabilities() {
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        let logits = [0.0f32, (3.0f32).ln(), f32::NEG_INFINITY];
        let mut counts = [0usize; 3];
        for _ in 0..4000 {
            counts[sample_softmax(&logits, &mut rng).unwrap()] += 1;
        }
        assert_eq!(counts[2], 0);
        let p1 = counts[1] as f64 / 4000.0;
        assert!((p1 - 0.75).abs() < 0.03, "{counts:?}");
        assert!(sample_softmax(&[f32::NAN, 0.0], &mut rng).is_err());
        assert_eq!(argmax(&logits).unwrap(), 1);
        assert_eq!(argmax(&[2.0, 5.0, 5.0]).unwrap(), 1, "first of ties");
        assert!(argmax(&[0.0, f32::NAN]).is_err());
    }

    /// The recurrent state the agent carries holds no autograd graph: an
    /// attached one kept every step of a split alive (GBs per split).
    #[test]
    fn the_carried_state_is_detached_from_the_weights() {
        let cfg = ModelConfig::particle(6);
        let (_vm, vb) = train::nn::seeded_var_builder(0, &Device::Cpu);
        let policy = train::models::build("aap", vb, &cfg).unwrap();
        let mut agent = PolicyAgent::new("aap", policy, cfg, 1).unwrap();
        agent.begin_split(1).unwrap();
        agent.begin_episode(0).unwrap();
        let mut rngs = vec![Some(ChaCha8Rng::seed_from_u64(3))];
        for step in 0..3 {
            let states: Vec<f32> = (0..6).map(|i| (i + step) as f32 * 0.1).collect();
            let view = View::Particle {
                states: &states,
                dim: 6,
                drifts: &[90.0],
                odometry: &[0.02, -0.01, 0.2, -0.1],
                config: &ParticleConfig::default(),
                task: ParticleTask::PointNav,
            };
            agent.act(&view, &mut rngs).unwrap();
            let s = &agent.state;
            for (name, t) in [
                ("belief", &s.belief),
                ("memory", &s.memory),
                ("prev_feature", &s.prev_feature),
            ] {
                assert!(!t.track_op(), "step {step}: {name} tracks the graph");
            }
        }
    }

    /// The evaluator feeds Meta-RL the odometry its test-time inner step
    /// needs: after `meta_every` steps of an episode its context has moved.
    #[test]
    fn meta_rl_adapts_at_evaluation_from_the_views_odometry() {
        let cfg = ModelConfig {
            meta_every: 4,
            ..ModelConfig::particle(6)
        };
        let (_vm, vb) = train::nn::seeded_var_builder(0, &Device::Cpu);
        let policy = train::models::build("meta-rl", vb, &cfg).unwrap();
        let mut agent = PolicyAgent::new("meta-rl", policy, cfg.clone(), 1).unwrap();
        agent.begin_split(1).unwrap();
        agent.begin_episode(0).unwrap();
        let pc = ParticleConfig::default();
        let mut rngs = vec![Some(ChaCha8Rng::seed_from_u64(3))];
        let context = |a: &PolicyAgent| -> Vec<f32> {
            let row: Vec<f32> = a
                .state
                .memory
                .get(0)
                .unwrap()
                .get(0)
                .unwrap()
                .to_vec1()
                .unwrap();
            row[..cfg.meta_context].to_vec()
        };
        for step in 0..=cfg.meta_every {
            assert!(
                context(&agent).iter().all(|&v| v == 0.0),
                "moved before step {step}"
            );
            let states: Vec<f32> = (0..6).map(|i| (i + step) as f32 * 0.1).collect();
            let odometry = [0.02, -0.01, 0.2, -0.1];
            agent
                .act(
                    &View::Particle {
                        states: &states,
                        dim: 6,
                        drifts: &[90.0],
                        odometry: &odometry,
                        config: &pc,
                        task: ParticleTask::PointNav,
                    },
                    &mut rngs,
                )
                .unwrap();
        }
        assert!(context(&agent).iter().any(|&v| v != 0.0));
    }
}
