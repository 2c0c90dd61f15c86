//! What an imitator of the drift-aware oracle is asked to learn, on the
//! training houses under the training drift: how spread the oracle's actions
//! are (the cross-entropy of a policy that ignores the state), how often the
//! straight-line goal direction names its action (by a turn-then-move rule,
//! and as the entropy left once the GPS+compass reading is known), and how
//! many actions come within a few centimetres of its plan (ties a learner
//! cannot be blamed for). Measured on the oracle's own paths and on the
//! states of a walker that is 80% random, as an early policy is.
//!
//!   cargo run --release -p render --example oracle_targets

use rand::{Rng, SeedableRng};
use render::sim::END;
use render::tasks::oracle::{oracle_action, oracle_action_set};
use render::tasks::sampler::{sample_pointnav, DriftDist, SamplerConfig};
use render::tasks::{NavSim, SceneAssets, TaskConfig};
use std::sync::Arc;

const TOLERANCES: [f32; 3] = [0.02, 0.05, 0.10];

/// The GPS+compass reading binned: 24 bearings of 15°, 4 distances.
fn compass_bin(sim: &NavSim) -> usize {
    let [rho, phi] = sim.gps_compass();
    let bearing = ((phi.to_degrees() + 180.0) / 15.0).floor().clamp(0.0, 23.0) as usize;
    let range = [0.5, 1.5, 3.0].iter().filter(|&&r| rho >= r).count();
    bearing * 4 + range
}

/// Entropy in nats of the counts `c` out of `n`.
fn entropy(c: &[usize], n: usize) -> f64 {
    c.iter()
        .filter(|&&c| c > 0)
        .map(|&c| {
            let p = c as f64 / n as f64;
            -p * p.ln()
        })
        .sum()
}

/// The turn that faces the goal in a straight line, the longest move once
/// within 15° of it, `End` within reach.
fn compass_rule(sim: &NavSim) -> usize {
    let [rho, phi] = sim.gps_compass();
    let deg = phi.to_degrees();
    if rho <= 0.9 * sim.config().pointnav_success_distance {
        END
    } else if deg.abs() < 15.0 {
        2
    } else {
        3 + ((deg / 30.0).round() as i32).rem_euclid(12) as usize
    }
}

fn main() -> anyhow::Result<()> {
    let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../assets/scenes/train");
    let cfg = Arc::new(TaskConfig::default());
    let drift = DriftDist::PAPER_TRAIN;
    let mut scenes: Vec<_> = std::fs::read_dir(&root)?
        .map(|e| e.map(|e| e.path()))
        .collect::<Result<_, _>>()?;
    scenes.sort();
    println!("| walker | states | H(a*), nats | H(a* given compass), nats | turn-then-move rule = a* | most frequent a* | mean actions within 2 / 5 / 10 cm |");
    println!("|---|---|---|---|---|---|---|");
    for (walker, random) in [("oracle", 0.0), ("80% random", 0.8)] {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(9);
        let mut counts = [0usize; 16];
        let mut by_bin = vec![[0usize; 16]; 24 * 4];
        let (mut n, mut agree) = (0usize, 0usize);
        let mut sets = [0usize; TOLERANCES.len()];
        for scene in &scenes {
            let assets = Arc::new(SceneAssets::load(scene, &cfg)?);
            let name = scene.display().to_string();
            let specs =
                sample_pointnav(&assets, &name, 6, 5, &SamplerConfig::default(), &drift, 0)?;
            for spec in specs {
                let mut sim = NavSim::new(assets.clone(), spec, cfg.clone())?;
                while !sim.is_done() {
                    let act = oracle_action(&sim);
                    counts[act] += 1;
                    by_bin[compass_bin(&sim)][act] += 1;
                    agree += (compass_rule(&sim) == act) as usize;
                    for (s, t) in sets.iter_mut().zip(TOLERANCES) {
                        *s += oracle_action_set(&sim, t).count_ones() as usize;
                    }
                    n += 1;
                    let step = if rng.random_bool(random) {
                        rng.random_range(0..END)
                    } else {
                        act
                    };
                    sim.step(step);
                }
            }
        }
        // In-sample, so slightly below the true conditional entropy.
        let conditional: f64 = by_bin
            .iter()
            .map(|c| {
                let m: usize = c.iter().sum();
                m as f64 / n as f64 * entropy(c, m)
            })
            .sum();
        let mean = |s: usize| s as f64 / n as f64;
        println!(
            "| {walker} | {n} | {:.2} (uniform: {:.2}) | {conditional:.2} | {:.1}% | {:.1}% | {:.2} / {:.2} / {:.2} |",
            entropy(&counts, n),
            (16f64).ln(),
            100.0 * agree as f64 / n as f64,
            100.0 * *counts.iter().max().unwrap() as f64 / n as f64,
            mean(sets[0]),
            mean(sets[1]),
            mean(sets[2])
        );
    }
    Ok(())
}
