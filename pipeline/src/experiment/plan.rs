//! The experiment as a list of jobs: what each one does, which phase it
//! belongs to, and which jobs must have finished before it starts.

use super::{resolve, ExperimentConfig, FAMILIES, VARIANTS};
use anyhow::{bail, Result};
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};
use train::run_dir::RunDir;

/// The phases in the order they run: a job depends only on jobs of
/// earlier phases, so a cluster can run each phase as one job array.
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Phase {
    /// The visual family's dataset and action-impact encoder pretraining.
    Pretrain,
    /// One training run (one model, seed and stage).
    Train,
    /// One model evaluated on every split, all its seeds together.
    Eval,
}

impl Phase {
    pub const ALL: [Phase; 3] = [Phase::Pretrain, Phase::Train, Phase::Eval];

    pub fn name(self) -> &'static str {
        match self {
            Phase::Pretrain => "pretrain",
            Phase::Train => "train",
            Phase::Eval => "eval",
        }
    }
}

impl std::str::FromStr for Phase {
    type Err = anyhow::Error;
    fn from_str(s: &str) -> Result<Phase> {
        match Phase::ALL.into_iter().find(|p| p.name() == s) {
            Some(p) => Ok(p),
            None => bail!("phase {s:?} is not one of pretrain, train, eval"),
        }
    }
}

#[derive(Clone, Debug, PartialEq)]
pub enum JobKind {
    /// Generate the visual family's pretraining data and pretrain the
    /// action-impact encoder into `family/pretrain`.
    Pretrain { family: String },
    /// Train `model` (a model name or a variant) with `seed` into
    /// `family/runs/<run>`; RMA's stage 2 starts from stage 1's weights.
    Train {
        family: String,
        model: String,
        seed: u64,
        run: String,
        steps: u64,
        init: Option<PathBuf>,
        stage: u8,
    },
    /// Evaluate `agent` (a model's seeds, or "oracle") into `family/eval/<agent>`.
    Eval { family: String, agent: String },
}

/// One unit of work, named as its record is (`visual/train/aap/s0`).
#[derive(Clone, Debug, PartialEq)]
pub struct Job {
    pub name: String,
    pub phase: Phase,
    /// Names of the jobs that must have finished first.
    pub deps: Vec<String>,
    pub kind: JobKind,
}

/// Every job of `cfg`, in the order one process runs them; refuses
/// unknown models and families. `out` is the experiment folder.
pub fn plan(cfg: &ExperimentConfig, out: &Path) -> Result<Vec<Job>> {
    for m in &cfg.models {
        if resolve(m).is_none() {
            let all: Vec<&str> = train::models::MODEL_NAMES
                .iter()
                .copied()
                .chain(VARIANTS.iter().map(|v| v.0))
                .collect();
            bail!("--models: {m:?} is not one of {}", all.join(", "));
        }
    }
    for f in &cfg.families {
        if !FAMILIES.contains(&f.as_str()) {
            bail!("--families: {f:?} is not one of {}", FAMILIES.join(", "));
        }
    }
    let mut jobs = Vec::new();
    for family in &cfg.families {
        let fam = out.join(family);
        let steps = if family == "visual" {
            cfg.visual_steps
        } else {
            cfg.particle_steps
        };
        // Visual AAP-family models start from the pretrained action-impact encoder.
        let pretrain = (family == "visual" && cfg.visual_pretrain).then(|| {
            let name = format!("{family}/pretrain");
            jobs.push(Job {
                name: name.clone(),
                phase: Phase::Pretrain,
                deps: Vec::new(),
                kind: JobKind::Pretrain {
                    family: family.clone(),
                },
            });
            (name, RunDir::new(fam.join("pretrain")).checkpoint())
        });
        let mut trained = Vec::new();
        for model in &cfg.models {
            let mut last_stage = Vec::new();
            for &seed in &cfg.seeds {
                if model == "rma" {
                    // RMA trains in two stages: the policy on the latent of the true
                    // drift, then (from those weights) only the adapter, for half the steps.
                    let stage1 = format!("{family}/train/rma/s{seed}");
                    let stage2 = format!("{family}/train/rma-stage2/s{seed}");
                    let s1 = fam.join("runs").join(format!("rma_stage1_s{seed}"));
                    jobs.push(train_job(
                        &stage1,
                        family,
                        model,
                        seed,
                        "rma_stage1",
                        steps,
                        None,
                        1,
                        vec![],
                    ));
                    jobs.push(train_job(
                        &stage2,
                        family,
                        model,
                        seed,
                        "rma",
                        steps.div_ceil(2),
                        Some(RunDir::new(s1).checkpoint()),
                        2,
                        vec![stage1],
                    ));
                    last_stage.push(stage2);
                } else {
                    let base = resolve(model).map_or(model.as_str(), |r| r.0);
                    let (init, deps) = match &pretrain {
                        Some((job, ckpt)) if base == "aap" || base == "lac" => {
                            (Some(ckpt.clone()), vec![job.clone()])
                        }
                        _ => (None, Vec::new()),
                    };
                    let name = format!("{family}/train/{model}/s{seed}");
                    jobs.push(train_job(
                        &name, family, model, seed, model, steps, init, 1, deps,
                    ));
                    last_stage.push(name);
                }
            }
            trained.push((model.clone(), last_stage));
        }
        for (agent, deps) in trained
            .into_iter()
            .chain([("oracle".to_string(), Vec::new())])
        {
            jobs.push(Job {
                name: format!("{family}/eval/{agent}"),
                phase: Phase::Eval,
                deps,
                kind: JobKind::Eval {
                    family: family.clone(),
                    agent,
                },
            });
        }
    }
    Ok(jobs)
}

#[allow(clippy::too_many_arguments)]
fn train_job(
    name: &str,
    family: &str,
    model: &str,
    seed: u64,
    run_prefix: &str,
    steps: u64,
    init: Option<PathBuf>,
    stage: u8,
    deps: Vec<String>,
) -> Job {
    Job {
        name: name.to_string(),
        phase: Phase::Train,
        deps,
        kind: JobKind::Train {
            family: family.to_string(),
            model: model.to_string(),
            seed,
            run: format!("{run_prefix}_s{seed}"),
            steps,
            init,
            stage,
        },
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::experiment::{Budget, Selection};

    fn cfg() -> ExperimentConfig {
        let mut c = ExperimentConfig::paper(Budget::Small);
        c.families = vec!["particle".into(), "visual".into()];
        c.models = vec!["aap".into(), "rma".into()];
        c.seeds = vec![0, 1];
        c
    }

    #[test]
    fn every_dependency_is_an_earlier_job_of_an_earlier_phase() {
        let jobs = plan(&cfg(), Path::new("out")).unwrap();
        for (i, j) in jobs.iter().enumerate() {
            for d in &j.deps {
                let k = jobs
                    .iter()
                    .position(|x| &x.name == d)
                    .expect("a planned job");
                assert!(k < i, "{} before {d}", j.name);
                // RMA's stage 2 waits on stage 1 within the train phase.
                assert!(jobs[k].phase <= j.phase, "{} on {d}", j.name);
            }
        }
        let visual_aap = jobs
            .iter()
            .find(|j| j.name == "visual/train/aap/s1")
            .unwrap();
        assert_eq!(visual_aap.deps, ["visual/pretrain"]);
        let eval = jobs.iter().find(|j| j.name == "visual/eval/rma").unwrap();
        assert_eq!(
            eval.deps,
            ["visual/train/rma-stage2/s0", "visual/train/rma-stage2/s1"]
        );
        assert!(jobs.iter().all(|j| j.name != "particle/pretrain"));
    }

    #[test]
    fn a_job_array_deals_each_job_of_a_phase_to_exactly_one_task() {
        let jobs = plan(&cfg(), Path::new("out")).unwrap();
        let train: Vec<&str> = jobs
            .iter()
            .filter(|j| j.phase == Phase::Train)
            .map(|j| j.name.as_str())
            .collect();
        let mut dealt: Vec<&str> = (0..3)
            .flat_map(|i| {
                Selection {
                    phase: Some(Phase::Train),
                    shard: Some((i, 3)),
                }
                .pick(&jobs)
                .unwrap()
                .into_iter()
                .map(|j| j.name.as_str())
            })
            .collect();
        dealt.sort();
        let mut want = train.clone();
        want.sort();
        assert_eq!(dealt, want);
        let bad = Selection {
            phase: None,
            shard: Some((3, 3)),
        };
        assert!(bad
            .pick(&jobs)
            .unwrap_err()
            .to_string()
            .contains("--job-index 3"));
        assert!("fit".parse::<Phase>().is_err());
    }
}
