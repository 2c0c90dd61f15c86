//! `aap bench sim` for the particle world: env steps per second on one
//! core with uniformly random actions, for a single env (through the
//! `Env` trait, observation built every step) and a 64-env vec env.
//! Numbers are measured by the run that prints them, never stored.

use super::{ParticleConfig, ParticleEnv, ParticleSpec, ParticleTask, ParticleVecEnv, NUM_ACTIONS};
use crate::envs::Env;
use anyhow::Result;
use serde::Serialize;
use std::hint::black_box;
use std::time::Instant;

/// Envs in the batched measurement.
pub const BENCH_VEC_ENVS: usize = 64;

#[derive(Clone, Debug, Serialize)]
pub struct ParticleBenchRow {
    pub task: ParticleTask,
    /// 1 for the single env, else the vec env's size.
    pub envs: usize,
    pub steps: u64,
    pub episodes: u64,
    pub seconds: f64,
    pub steps_per_second: f64,
}

#[derive(Clone, Debug, Serialize)]
pub struct ParticleBench {
    pub seconds_per_row: f64,
    pub threads: usize,
    pub rows: Vec<ParticleBenchRow>,
}

/// xorshift64*: the action sampler must cost far less than a step.
struct Actions(u64);

impl Actions {
    #[inline]
    fn next(&mut self) -> usize {
        let x = &mut self.0;
        *x ^= *x >> 12;
        *x ^= *x << 25;
        *x ^= *x >> 27;
        ((x.wrapping_mul(0x2545_F491_4F6C_DD1D) >> 32) as usize) % NUM_ACTIONS
    }
}

fn single(task: ParticleTask, seconds: f64) -> Result<ParticleBenchRow> {
    let mut env = ParticleEnv::new(ParticleConfig::default())?;
    let mut rng = Actions(0x9E37_79B9_7F4A_7C15);
    let mut seed = 0u64;
    env.reset(&ParticleSpec::train(task, seed))?;
    let (mut steps, mut episodes) = (0u64, 0u64);
    let t0 = Instant::now();
    loop {
        // Check the clock once per 4096 steps so timing stays off the hot path.
        for _ in 0..4096 {
            let s = env.step(rng.next())?;
            black_box(&s.obs);
            if s.done() {
                seed += 1;
                episodes += 1;
                env.reset(&ParticleSpec::train(task, seed))?;
            }
        }
        steps += 4096;
        if t0.elapsed().as_secs_f64() >= seconds {
            break;
        }
    }
    let secs = t0.elapsed().as_secs_f64();
    Ok(ParticleBenchRow {
        task,
        envs: 1,
        steps,
        episodes,
        seconds: secs,
        steps_per_second: steps as f64 / secs,
    })
}

fn batched(task: ParticleTask, n: usize, seconds: f64) -> Result<ParticleBenchRow> {
    let mut v =
        ParticleVecEnv::with_seeds(ParticleConfig::default(), task, n, 0, ParticleSpec::train)?;
    let mut rng = Actions(0xD1B5_4A32_D192_ED03);
    let mut actions = vec![0usize; n];
    let (mut steps, mut episodes) = (0u64, 0u64);
    let t0 = Instant::now();
    loop {
        for _ in 0..64 {
            for a in actions.iter_mut() {
                *a = rng.next();
            }
            v.step(&actions)?;
            black_box(v.obs());
            episodes += v.finished().len() as u64;
        }
        steps += 64 * n as u64;
        if t0.elapsed().as_secs_f64() >= seconds {
            break;
        }
    }
    let secs = t0.elapsed().as_secs_f64();
    Ok(ParticleBenchRow {
        task,
        envs: n,
        steps,
        episodes,
        seconds: secs,
        steps_per_second: steps as f64 / secs,
    })
}

/// Measures PointNav and ObjectPush, single env and 64-env vec env, on the
/// calling thread; `seconds` is the total, split evenly over the 4 rows.
pub fn bench_particle(seconds: f64) -> Result<ParticleBench> {
    let per = (seconds / 4.0).max(1e-3);
    let mut rows = Vec::with_capacity(4);
    for task in [ParticleTask::PointNav, ParticleTask::ObjectPush] {
        rows.push(single(task, per)?);
        rows.push(batched(task, BENCH_VEC_ENVS, per)?);
    }
    Ok(ParticleBench {
        seconds_per_row: per,
        threads: 1,
        rows,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn bench_runs_and_reports_every_row() {
        let b = bench_particle(0.04).unwrap();
        assert_eq!(b.rows.len(), 4);
        for r in &b.rows {
            assert!(r.steps > 0 && r.steps_per_second > 0.0, "{r:?}");
        }
        let json = serde_json::to_string(&b).unwrap();
        assert!(json.contains("object_push") && json.contains("steps_per_second"));
    }
}
