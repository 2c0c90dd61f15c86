//! `aap eval` as a job array, one job per split: a task replays the
//! `index`-th of every `num` splits into `OUT/jobs/<split>.json` (each
//! part written atomically, with a key naming exactly what it evaluated),
//! and [`collect`] assembles the result files from the parts, the same
//! bytes one process writes. A rerun skips parts already written; a part
//! written with other weights, episodes or settings is refused, not mixed.

use crate::evaluate::{assemble, prepare, progress_bar, EvalConfig, Prepared};
use crate::replay::SplitRun;
use crate::results::EvalResults;
use anyhow::{bail, Context, Result};
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};
use std::time::Instant;

const JOBS_DIR: &str = "jobs";

/// What a part holds: everything its numbers depend on.
#[derive(Debug, PartialEq, Serialize, Deserialize)]
struct PartKey {
    model: String,
    /// SHA-256 of each checkpoint's weights, in order.
    weights: Vec<String>,
    split: String,
    /// SHA-256 of the split's episode specs (after `--episodes`).
    specs_sha256: String,
    seed: u64,
    greedy: bool,
    /// Parts written before the setting existed sampled at 1.
    #[serde(default = "unit_temperature")]
    temperature: f32,
    #[serde(default)]
    oracle_detector: Option<f32>,
    #[serde(default)]
    oracle_stop: bool,
    trajectories: usize,
    probe_step: u32,
    probe_episodes: usize,
}

fn unit_temperature() -> f32 {
    1.0
}

#[derive(Serialize, Deserialize)]
struct Part {
    key: PartKey,
    /// One run per agent (checkpoint), in order.
    runs: Vec<SplitRun>,
}

/// One split of the evaluation as a job.
#[derive(Clone, Debug, PartialEq)]
pub struct SplitJob {
    pub index: usize,
    pub split: String,
    pub done: bool,
}

/// Every split's key, in split order (the weights hashed once).
fn keys(cfg: &EvalConfig, p: &Prepared) -> Result<Vec<PartKey>> {
    let weights = p
        .checkpoints
        .iter()
        .map(|d| dataset::manifest::sha256_file(&train::checkpoint::paths(d).0))
        .collect::<Result<Vec<_>>>()?;
    Ok(p.split_names()
        .iter()
        .enumerate()
        .map(|(j, name)| PartKey {
            model: p.model().to_string(),
            weights: weights.clone(),
            split: name.to_string(),
            specs_sha256: p.specs_sha256(j),
            seed: cfg.replay.seed,
            greedy: cfg.greedy,
            temperature: cfg.temperature,
            oracle_detector: cfg.oracle_detector,
            oracle_stop: cfg.oracle_stop,
            trajectories: cfg.replay.trajectories,
            probe_step: cfg.replay.probe_step,
            probe_episodes: cfg.replay.probe_episodes,
        })
        .collect())
}

/// Split names are checked plain file names (spec file stems or particle
/// split names), so the part's path stays inside `out/jobs`.
fn part_path(out: &Path, split: &str) -> Result<PathBuf> {
    let name = dataset::manifest::plain_file_name(split)
        .with_context(|| format!("split name {split:?}"))?;
    Ok(out.join(JOBS_DIR).join(format!("{name}.json")))
}

/// The runs of split `j` if its part is written with this key; an error
/// if a part of other settings is there.
fn read_part(out: &Path, want: &PartKey) -> Result<Option<Vec<SplitRun>>> {
    let path = part_path(out, &want.split)?;
    let bytes = match std::fs::read(&path) {
        Ok(b) => b,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(None),
        Err(e) => return Err(e).with_context(|| format!("reading {}", path.display())),
    };
    let part: Part = serde_json::from_slice(&bytes)
        .with_context(|| format!("{}: not an evaluation part", path.display()))?;
    if &part.key != want {
        bail!(
            "{}: split {} was evaluated with other settings ({:?}, not {:?}); use another --out \
             or remove it",
            path.display(),
            want.split,
            part.key,
            want
        );
    }
    Ok(Some(part.runs))
}

/// Every split as a job, with whether its part is written.
pub fn list_jobs(cfg: &EvalConfig, out: &Path) -> Result<Vec<SplitJob>> {
    let p = prepare(cfg)?;
    keys(cfg, &p)?
        .into_iter()
        .enumerate()
        .map(|(index, k)| {
            Ok(SplitJob {
                index,
                done: read_part(out, &k)?.is_some(),
                split: k.split,
            })
        })
        .collect()
}

/// Replays the `index`-th of every `num` splits not yet written, each
/// into its part; returns the names of the splits replayed by this call.
pub fn evaluate_shard(
    cfg: &EvalConfig,
    out: &Path,
    index: usize,
    num: usize,
) -> Result<Vec<String>> {
    if num == 0 {
        bail!("--num-jobs must be at least 1");
    }
    if index >= num {
        bail!("--job-index {index} is not below --num-jobs {num} (indices start at 0)");
    }
    let mut p = prepare(cfg)?;
    let mut todo = Vec::new();
    for (j, k) in keys(cfg, &p)?
        .into_iter()
        .enumerate()
        .skip(index)
        .step_by(num)
    {
        if read_part(out, &k)?.is_none() {
            todo.push((j, k));
        }
    }
    let dir = out.join(JOBS_DIR);
    std::fs::create_dir_all(&dir).with_context(|| format!("creating {}", dir.display()))?;
    let bar = progress_bar(cfg, todo.iter().map(|(j, _)| p.episodes(Some(*j))).sum());
    let mut done = Vec::new();
    for (j, k) in todo {
        let runs = p.replay_split(j, cfg, &bar)?;
        let path = part_path(out, &k.split)?;
        done.push(k.split.clone());
        render::atomic::write_json_atomic(&path, &Part { key: k, runs })?;
    }
    bar.finish_and_clear();
    Ok(done)
}

/// The result files of the whole evaluation from its parts; every split
/// must be there (the error names those that are not).
pub fn collect(cfg: &EvalConfig, out: &Path) -> Result<EvalResults> {
    let t0 = Instant::now();
    let p = prepare(cfg)?;
    let keys = keys(cfg, &p)?;
    let mut parts = Vec::new();
    let mut missing = Vec::new();
    for (j, k) in keys.iter().enumerate() {
        match read_part(out, k)? {
            Some(runs) if runs.len() == p.agents_len() => parts.push(runs),
            Some(_) => bail!(
                "{}: holds {} runs, not one per agent",
                part_path(out, &k.split)?.display(),
                p.agents_len()
            ),
            None => missing.push(format!("{j}: {}", k.split)),
        }
    }
    if !missing.is_empty() {
        bail!(
            "{}: {} of {} splits have no part yet (split index: name): {}",
            out.join(JOBS_DIR).display(),
            missing.len(),
            keys.len(),
            missing.join(", ")
        );
    }
    assemble(cfg, &p, parts, t0, out)
}
