//! `aap eval`: replay held-out splits with checkpoints (or a scripted agent).

use anyhow::{bail, Context, Result};
use clap::{Args, ValueEnum};
use eval::{AgentSpec, EvalConfig, SplitSource};
use render::envs::particle::ParticleTask;
use render::tasks::oracle::Teacher;
use std::path::PathBuf;

#[derive(Clone, Copy, ValueEnum)]
pub enum ScriptedAgent {
    /// The drift-aware scripted oracle.
    Oracle,
    /// ObjectNav's exploring teacher: searches what it has not seen yet,
    /// then goes to the target it saw (PointNav: the oracle).
    Explorer,
    /// ObjectNav's reactive teacher: searches by the free space around it,
    /// with no map, then goes to the target it saw (PointNav: the oracle).
    Wanderer,
    /// ObjectNav's scout: the reactive search whose every turn the frame
    /// and its own last turn explain (no coin; PointNav: the oracle).
    Scout,
    /// Uniformly random actions.
    Random,
}

#[derive(Args)]
pub struct EvalArgs {
    #[command(flatten)]
    pub compute: crate::compute::ComputeArgs,
    /// A checkpoint folder (model.json + model.safetensors); repeat for
    /// several seeds of one model (mean ± std across them).
    #[arg(long, required_unless_present = "agent")]
    pub checkpoint: Vec<PathBuf>,
    /// Evaluate a scripted agent instead of checkpoints (reference rows).
    #[arg(long, conflicts_with = "checkpoint")]
    pub agent: Option<ScriptedAgent>,
    /// Folder of split files from `aap dataset splits`.
    #[arg(long, conflicts_with = "particle_drifts")]
    pub splits: Option<PathBuf>,
    /// Split names (file stems); default: every test_* split.
    #[arg(long, requires = "splits")]
    pub split: Vec<String>,
    /// Particle env: comma-separated rotation drifts in degrees (default for
    /// particle checkpoints: the paper's ±120, ±135, ±150, 180).
    #[arg(value_parser = crate::finite_f32, long, value_delimiter = ',', allow_hyphen_values = true)]
    pub particle_drifts: Vec<f32>,
    /// First N episodes of each split (default: all; particle: 100).
    #[arg(long)]
    pub episodes: Option<usize>,
    #[arg(long, default_value_t = 8)]
    pub envs: usize,
    /// Seeds the per-episode action sampling (and particle starts).
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Checkpoints act by the argmax of their logits instead of sampling
    /// (the paper samples; this shows what the policy ranks first).
    #[arg(long, conflicts_with = "agent")]
    pub greedy: bool,
    /// Checkpoints sample from softmax(logits / T): below 1 they keep to
    /// what they rank first more often, without `--greedy`'s fixed loops.
    /// Recorded as `temperature` in results.json.
    #[arg(value_parser = crate::finite_f32, long, default_value_t = 1.0, allow_hyphen_values = true, conflicts_with_all = ["agent", "greedy"])]
    pub temperature: f32,
    /// A diagnostic for ObjectNav checkpoints on a frozen encoder with a
    /// near cell: the detector's logits replaced by the ground truth of each
    /// frame (the renderer's semantic and depth frames), its near cell at
    /// this depth in metres (the encoder's `semantic_near`, e.g. 1.5), so
    /// the same policy is scored as if its detector were perfect. Recorded
    /// as `oracle_detector` in results.json.
    #[arg(value_parser = crate::finite_f32, long, conflicts_with = "agent")]
    pub oracle_detector: Option<f32>,
    /// A diagnostic for navigation checkpoints: an oracle stop, `End`
    /// taken exactly when it would succeed and never otherwise (the
    /// policy's `End` masked), so SR scores the policy's search alone.
    /// Recorded as `oracle_stop` in results.json.
    #[arg(long, conflicts_with = "agent")]
    pub oracle_stop: bool,
    /// Paths kept per split for the report's maps.
    #[arg(long, default_value_t = 4)]
    pub trajectories: usize,
    /// Step at which action embeddings are probed.
    #[arg(long, default_value_t = 10)]
    pub probe_step: u32,
    /// Episodes per split whose embeddings are probed.
    #[arg(long, default_value_t = 16)]
    pub probe_episodes: usize,
    /// Scripted agents: camera size in navigation.
    #[arg(long, default_value_t = 64)]
    pub width: u32,
    #[arg(long, default_value_t = 64)]
    pub height: u32,
    /// Scripted agents: degrees the camera looks down (default: the splits'
    /// task's, ObjectNav 30, PointNav 0).
    #[arg(long)]
    pub pitch: Option<f32>,
    /// Scripted agents: particle task.
    #[arg(long, default_value = "point-nav")]
    pub particle_task: ParticleTaskArg,
    #[arg(long)]
    pub out: PathBuf,
    /// Also append each split's SR, SPL and soft-SPL to this training
    /// run's TensorBoard events (one checkpoint), at the checkpoint's env
    /// steps (from its `train_state.json`, else `--tensorboard-step`).
    #[arg(long, requires = "checkpoint")]
    pub tensorboard: Option<PathBuf>,
    #[arg(long, requires = "tensorboard")]
    pub tensorboard_step: Option<u64>,
    /// Print the splits as jobs (index, status, split) and exit.
    #[arg(long)]
    pub list_jobs: bool,
    /// Replay only the I-th of every N splits into OUT/jobs/ (a job array's
    /// task, e.g. $SLURM_ARRAY_TASK_ID); then `--collect` with the same arguments.
    #[arg(long, requires = "num_jobs", conflicts_with_all = ["collect", "list_jobs"])]
    pub job_index: Option<usize>,
    #[arg(long, requires = "job_index")]
    pub num_jobs: Option<usize>,
    /// Write the result files from the parts the job array wrote to OUT/jobs/.
    #[arg(long, conflicts_with = "list_jobs")]
    pub collect: bool,
}

/// Spelled as in the configs (`point_nav`), or kebab-case.
#[derive(Clone, Copy, ValueEnum)]
pub enum ParticleTaskArg {
    #[value(alias = "point_nav")]
    PointNav,
    #[value(alias = "object_push")]
    ObjectPush,
}

/// The env steps a checkpoint was saved at (its `train_state.json`).
fn checkpoint_env_steps(ckpt: &std::path::Path) -> Result<u64> {
    let p = ckpt.join("train_state.json");
    let bytes = std::fs::read(&p).with_context(|| {
        format!(
            "--tensorboard: reading {} for the step (or give --tensorboard-step)",
            p.display()
        )
    })?;
    let v: serde_json::Value =
        serde_json::from_slice(&bytes).with_context(|| format!("{}: not JSON", p.display()))?;
    v.get("env_steps")
        .and_then(|s| s.as_u64())
        .with_context(|| format!("{}: field `env_steps` is missing", p.display()))
}

pub fn run(args: EvalArgs) -> Result<()> {
    args.compute.apply()?;
    let tensorboard = match &args.tensorboard {
        None => None,
        Some(run) => {
            if args.checkpoint.len() != 1 {
                bail!(
                    "--tensorboard: one --checkpoint (the run's), not {}",
                    args.checkpoint.len()
                );
            }
            let step = match args.tensorboard_step {
                Some(s) => s,
                None => checkpoint_env_steps(&args.checkpoint[0])?,
            };
            Some((run.clone(), step))
        }
    };
    let agent = match args.agent {
        Some(ScriptedAgent::Oracle) => AgentSpec::Teacher(Teacher::Oracle),
        Some(ScriptedAgent::Explorer) => AgentSpec::Teacher(Teacher::Explorer),
        Some(ScriptedAgent::Wanderer) => AgentSpec::Teacher(Teacher::Wanderer),
        Some(ScriptedAgent::Scout) => AgentSpec::Teacher(Teacher::Scout),
        Some(ScriptedAgent::Random) => AgentSpec::Random,
        None => AgentSpec::Checkpoints(args.checkpoint),
    };
    let splits = match (args.splits, args.particle_drifts.is_empty()) {
        (Some(dir), _) => SplitSource::Nav {
            dir,
            names: args.split,
        },
        (None, false) => SplitSource::Particle {
            drifts: args.particle_drifts,
        },
        (None, true) => SplitSource::Default,
    };
    let cfg = EvalConfig {
        agent,
        splits,
        episodes: args.episodes,
        replay: eval::replay::ReplayOptions {
            envs: args.envs,
            seed: args.seed,
            trajectories: args.trajectories,
            probe_step: args.probe_step,
            probe_episodes: args.probe_episodes,
        },
        scripted_camera: render::Camera::with_size(args.width, args.height),
        scripted_pitch: args.pitch,
        scripted_particle_task: match args.particle_task {
            ParticleTaskArg::PointNav => ParticleTask::PointNav,
            ParticleTaskArg::ObjectPush => ParticleTask::ObjectPush,
        },
        greedy: args.greedy,
        temperature: args.temperature,
        oracle_detector: args.oracle_detector,
        oracle_stop: args.oracle_stop,
        progress: true,
    };
    if args.list_jobs {
        println!("index\tstatus\tsplit");
        for j in eval::split_jobs::list_jobs(&cfg, &args.out)? {
            let status = if j.done { "done" } else { "pending" };
            println!("{}\t{status}\t{}", j.index, j.split);
        }
        return Ok(());
    }
    if let (Some(i), Some(n)) = (args.job_index, args.num_jobs) {
        let done = eval::split_jobs::evaluate_shard(&cfg, &args.out, i, n)?;
        eprintln!(
            "eval: task {i} of {n} replayed {} split(s){}; when every task is done, rerun with --collect",
            done.len(),
            if done.is_empty() { " (its parts were already written)" } else { "" }
        );
        return Ok(());
    }
    let results = if args.collect {
        eval::split_jobs::collect(&cfg, &args.out)?
    } else {
        eval::evaluate(&cfg, &args.out)?
    };
    if let Some((run, step)) = tensorboard {
        results.append_tensorboard(&run, step)?;
    }
    println!(
        "{}",
        serde_json::to_string_pretty(&results.summary(&args.out))?
    );
    Ok(())
}
