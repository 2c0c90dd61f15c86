//! The embedding probe: action embeddings collected at one step of eval
//! episodes, projected to 2-D by PCA (power iteration with deflation), and
//! labelled with each action's true effect under its episode's drift —
//! effective rotation `θ + d_r`, effective movement `d + d_m`, or (particle)
//! the direction of the drifted acceleration. If the AAP embeds action
//! impact, points of equal effect cluster whatever the nominal action;
//! [`crate::decode`] puts a number on it for the actions already taken.

use crate::decode::{self, Decodability, Sample};
use render::envs::particle::{drift_accel, drift_cos_sin, ACTIONS};
use render::sim::{Action, END, MOVE_DISTANCES};
use serde::{Deserialize, Serialize};

/// One episode's embeddings at the probe step.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct ProbeSample {
    pub split: String,
    pub episode: u64,
    pub drift_m: f32,
    pub drift_r: f32,
    /// `actions × dim` row-major.
    pub embeddings: Vec<f32>,
    pub actions: usize,
    pub dim: usize,
    /// Per action: used before the probe step. An untaken action's row is
    /// still its starting value, so it cannot know the drift.
    pub taken: Vec<bool>,
    /// Per action (navigation): what it did the last time it was used —
    /// metres forward for a move, degrees clockwise for a rotation — which
    /// a collision or the noise can make differ from the drift's effect.
    /// Empty where not recorded (particle).
    pub realized: Vec<Option<f32>>,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ProbePoint {
    pub split: String,
    pub episode: u64,
    pub action: usize,
    /// The action's true effect (see `ProbeGroup::quantity`).
    pub effective: f32,
    pub x: f32,
    pub y: f32,
    /// Used before the probe step (absent in files from before it was kept).
    #[serde(default)]
    pub taken: bool,
    /// See [`ProbeSample::realized`].
    #[serde(default)]
    pub realized: Option<f32>,
}

/// Actions of one kind, projected together.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ProbeGroup {
    /// "rotate", "move" or "accelerate".
    pub name: String,
    /// What `effective` measures, with its unit.
    pub quantity: String,
    /// Share of the variance the two components explain.
    pub explained: [f64; 2],
    pub points: Vec<ProbePoint>,
    /// How well the taken actions' effects decode from their embeddings.
    #[serde(default)]
    pub decodability: Option<Decodability>,
    /// The same for the realized effect of the action's last use.
    #[serde(default)]
    pub decodability_realized: Option<Decodability>,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Probe {
    /// The step (0-based, before acting) embeddings were taken at.
    pub step: u32,
    pub checkpoint: String,
    pub groups: Vec<ProbeGroup>,
}

impl Probe {
    /// The decodability table of `results.md`.
    pub fn markdown(&self) -> String {
        let mut s = format!(
            "## Embedding probe (step {})\n\nCross-validated R² ({} folds over episodes, ridge λ = {}) of each \
             taken action's effect, from its embedding and from the nominal action alone: the effect the \
             episode's drift gives it, and (navigation) what it realized the last time it was used \
             (collisions and noise included). The embedding carries the drift where it beats the action.\n\n\
             | actions | effect | taken points | episodes | R² from embedding | R² from action |\n\
             |---|---|---|---|---|---|\n",
            self.step,
            decode::FOLDS,
            decode::LAMBDA
        );
        let cells = |d: &Option<Decodability>| match d {
            Some(d) => format!(
                "{} | {} | {:.2} | {:.2}",
                d.points, d.episodes, d.r2_embedding, d.r2_action
            ),
            None => "– | – | – | –".into(),
        };
        for g in &self.groups {
            s.push_str(&format!(
                "| {} | {} | {} |\n",
                g.name,
                g.quantity,
                cells(&g.decodability)
            ));
            if g.points.iter().any(|p| p.realized.is_some()) {
                let unit = if g.name == "move" {
                    "metres forward"
                } else {
                    "degrees clockwise"
                };
                s.push_str(&format!(
                    "| {} | realized at its last use ({unit}) | {} |\n",
                    g.name,
                    cells(&g.decodability_realized)
                ));
            }
        }
        s
    }
}

/// Wraps degrees into (-180, 180].
fn signed_degrees(a: f32) -> f32 {
    let w = a.rem_euclid(360.0);
    if w > 180.0 {
        w - 360.0
    } else {
        w
    }
}

/// Navigation: (group, effective effect) of action `a` under the drift.
fn nav_effect(a: usize, drift_m: f32, drift_r: f32) -> Option<(&'static str, f32)> {
    match Action::from_index(a)? {
        Action::Move(d) => Some(("move", d + drift_m)),
        Action::Rotate(t) => Some(("rotate", signed_degrees(t + drift_r))),
        Action::End => None,
    }
}

/// Particle: direction of the drifted acceleration, degrees (x right, y up).
fn particle_effect(a: usize, drift_r: f32) -> Option<(&'static str, f32)> {
    let (c, s) = drift_cos_sin(drift_r);
    let e = drift_accel(*ACTIONS.get(a)?, c, s);
    Some(("accelerate", e[1].atan2(e[0]).to_degrees()))
}

/// Projects the samples' action embeddings, one PCA per action group.
/// `particle`: the samples come from the particle environment.
pub fn build(samples: &[ProbeSample], step: u32, checkpoint: &str, particle: bool) -> Probe {
    let mut groups: Vec<(String, Vec<ProbePoint>, Vec<Vec<f32>>)> = Vec::new();
    for s in samples {
        for a in 0..s.actions {
            let effect = if particle {
                particle_effect(a, s.drift_r)
            } else if a == END {
                None
            } else {
                nav_effect(a, s.drift_m, s.drift_r)
            };
            let Some((group, effective)) = effect else {
                continue;
            };
            let k = match groups.iter().position(|g| g.0 == group) {
                Some(k) => k,
                None => {
                    groups.push((group.to_string(), Vec::new(), Vec::new()));
                    groups.len() - 1
                }
            };
            groups[k].1.push(ProbePoint {
                split: s.split.clone(),
                episode: s.episode,
                action: a,
                effective,
                x: 0.0,
                y: 0.0,
                taken: s.taken.get(a).copied().unwrap_or(false),
                realized: s.realized.get(a).copied().flatten(),
            });
            groups[k]
                .2
                .push(s.embeddings[a * s.dim..(a + 1) * s.dim].to_vec());
        }
    }
    let groups = groups
        .into_iter()
        .map(|(name, mut points, rows)| {
            let decodability = decodable(&name, &points, &rows, |p| p.taken.then_some(p.effective));
            let decodability_realized = decodable(&name, &points, &rows, |p| p.realized);
            let (coords, explained) = pca2(&rows);
            for (p, c) in points.iter_mut().zip(coords) {
                p.x = c[0];
                p.y = c[1];
            }
            let quantity = match name.as_str() {
                "move" => {
                    format!("effective movement d + d_m (m; nominal d in {MOVE_DISTANCES:?})")
                }
                "rotate" => "effective rotation θ + d_r (degrees, clockwise)".into(),
                _ => "direction of the drifted acceleration (degrees)".into(),
            };
            ProbeGroup {
                name,
                quantity,
                explained,
                points,
                decodability,
                decodability_realized,
            }
        })
        .collect();
    Probe {
        step,
        checkpoint: checkpoint.to_string(),
        groups,
    }
}

/// Decodability of the points' `label`s (None: left out): movement in
/// metres, angles as (cos, sin) so that -180° and 180° are the same target.
fn decodable(
    group: &str,
    points: &[ProbePoint],
    rows: &[Vec<f32>],
    label: impl Fn(&ProbePoint) -> Option<f32>,
) -> Option<Decodability> {
    let mut episodes: Vec<(&str, u64)> = points
        .iter()
        .map(|p| (p.split.as_str(), p.episode))
        .collect();
    episodes.sort_unstable();
    episodes.dedup();
    let samples: Vec<Sample> = points
        .iter()
        .zip(rows)
        .filter_map(|(p, r)| Some((p, r, label(p)? as f64)))
        .map(|(p, r, e)| Sample {
            episode: episodes
                .binary_search(&(p.split.as_str(), p.episode))
                .expect("listed"),
            action: p.action,
            features: r,
            target: if group == "move" {
                vec![e]
            } else {
                let t = e.to_radians();
                vec![t.cos(), t.sin()]
            },
        })
        .collect();
    decode::decodability(&samples)
}

/// The rows' coordinates on their first two principal components and the
/// share of variance each explains. Power iteration on the covariance,
/// deflating after the first component; deterministic.
pub fn pca2(rows: &[Vec<f32>]) -> (Vec<[f32; 2]>, [f64; 2]) {
    let n = rows.len();
    let Some(d) = rows.first().map(Vec::len) else {
        return (Vec::new(), [0.0; 2]);
    };
    let mut mean = vec![0f64; d];
    for r in rows {
        for (m, &x) in mean.iter_mut().zip(r) {
            *m += x as f64 / n as f64;
        }
    }
    let centred: Vec<Vec<f64>> = rows
        .iter()
        .map(|r| r.iter().zip(&mean).map(|(&x, m)| x as f64 - m).collect())
        .collect();
    let mut cov = vec![0f64; d * d];
    for r in &centred {
        for i in 0..d {
            if r[i] == 0.0 {
                continue;
            }
            for j in 0..d {
                cov[i * d + j] += r[i] * r[j];
            }
        }
    }
    let total: f64 = (0..d).map(|i| cov[i * d + i]).sum();
    let mut comps: Vec<Vec<f64>> = Vec::new();
    let mut explained = [0.0; 2];
    for (k, e) in explained.iter_mut().enumerate() {
        // A fixed, non-symmetric start so no component is orthogonal to it by accident.
        let mut v: Vec<f64> = (0..d)
            .map(|i| 1.0 + ((i * 7 + k * 3) % 11) as f64 * 0.1)
            .collect();
        let mut lambda = 0.0;
        for _ in 0..500 {
            let mut w = vec![0f64; d];
            for i in 0..d {
                w[i] = (0..d).map(|j| cov[i * d + j] * v[j]).sum();
            }
            for c in &comps {
                let dot: f64 = w.iter().zip(c).map(|(a, b)| a * b).sum();
                for (wi, ci) in w.iter_mut().zip(c) {
                    *wi -= dot * ci;
                }
            }
            let norm = w.iter().map(|x| x * x).sum::<f64>().sqrt();
            if norm < 1e-12 {
                lambda = 0.0;
                break;
            }
            let next: Vec<f64> = w.iter().map(|x| x / norm).collect();
            let change: f64 = next.iter().zip(&v).map(|(a, b)| (a - b).abs()).sum();
            v = next;
            lambda = norm;
            if change < 1e-10 {
                break;
            }
        }
        // Sign convention: the largest-magnitude entry is positive.
        let big = v
            .iter()
            .copied()
            .fold(0.0f64, |a, x| if x.abs() > a.abs() { x } else { a });
        if big < 0.0 {
            v.iter_mut().for_each(|x| *x = -*x);
        }
        *e = if total > 0.0 { lambda / total } else { 0.0 };
        comps.push(v);
    }
    let coords = centred
        .iter()
        .map(|r| {
            let p = |c: &Vec<f64>| r.iter().zip(c).map(|(a, b)| a * b).sum::<f64>() as f32;
            [p(&comps[0]), p(&comps[1])]
        })
        .collect();
    (coords, explained)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn pca_finds_the_planted_directions() {
        // Points on a 2-D plane spanned by e0 (spread 3) and e2 (spread 1) in 4-D.
        let mut rows = Vec::new();
        for i in 0..20 {
            // Uncorrelated by construction: each a appears with b = +1 and -1.
            let a = (i / 2) as f32 - 4.5;
            let b = if i % 2 == 0 { 1.0 } else { -1.0 };
            rows.push(vec![3.0 * a + 1.0, 0.0, b, 2.0]);
        }
        let (coords, explained) = pca2(&rows);
        assert!(
            (explained[0] + explained[1] - 1.0).abs() < 1e-6,
            "{explained:?}"
        );
        assert!(explained[0] > explained[1]);
        // The first coordinate is the centred e0 coordinate.
        for (r, c) in rows.iter().zip(&coords) {
            assert!(
                ((r[0] - 1.0) - c[0]).abs() < 1e-3 && (r[2].abs() - c[1].abs()).abs() < 1e-3,
                "{r:?} {c:?}"
            );
        }
    }

    #[test]
    fn effects_follow_the_drift() {
        assert_eq!(nav_effect(0, 0.1, 0.0), Some(("move", 0.05 + 0.1)));
        // Rotate(30) under d_r = 180 turns -150.
        assert_eq!(nav_effect(4, 0.0, 180.0), Some(("rotate", -150.0)));
        assert_eq!(nav_effect(END, 0.0, 0.0), None);
        // +x acceleration under a 90° drift points down (-y): -90°.
        let (_, a) = particle_effect(0, 90.0).unwrap();
        assert!((a + 90.0).abs() < 1e-4);
        let s = ProbeSample {
            split: "s".into(),
            episode: 0,
            drift_m: 0.0,
            drift_r: 0.0,
            embeddings: (0..16 * 3).map(|i| (i % 5) as f32).collect(),
            actions: 16,
            dim: 3,
            taken: vec![true; 16],
            realized: Vec::new(),
        };
        let p = build(&[s], 10, "ck", false);
        let names: Vec<&str> = p.groups.iter().map(|g| g.name.as_str()).collect();
        assert_eq!(names, ["move", "rotate"]);
        assert_eq!(p.groups[1].points.len(), 12);
        // One episode is too few to cross-validate.
        assert!(p.groups[1].decodability.is_none());
        assert!(p.markdown().contains("| rotate | effective rotation"));
    }

    #[test]
    fn decodability_reads_the_drifted_rotation_and_skips_untaken_rows() {
        // 3 drifts × 5 episodes; a rotation's embedding is its true effect on
        // the circle, a move's is a constant; only rotations were taken.
        let mut samples = Vec::new();
        for (k, drift_r) in [0.0f32, 90.0, 180.0].into_iter().enumerate() {
            for episode in 0..5 {
                let mut embeddings = Vec::new();
                let mut taken = Vec::new();
                for a in 0..16 {
                    let (x, y) = match nav_effect(a, 0.0, drift_r) {
                        Some(("rotate", e)) => (e.to_radians().cos(), e.to_radians().sin()),
                        _ => (0.5, 0.5),
                    };
                    embeddings.extend([x, y, 0.0]);
                    taken.push(matches!(nav_effect(a, 0.0, drift_r), Some(("rotate", _))));
                }
                samples.push(ProbeSample {
                    split: format!("dr{k}"),
                    episode,
                    drift_m: 0.0,
                    drift_r,
                    embeddings,
                    actions: 16,
                    dim: 3,
                    taken,
                    // Realized: what the drift gave, but every other episode
                    // turned 90° more (a label the embedding does not carry).
                    realized: (0..16)
                        .map(|a| match nav_effect(a, 0.0, drift_r) {
                            Some(("rotate", e)) => Some(e + 90.0 * (episode % 2) as f32),
                            _ => None,
                        })
                        .collect(),
                });
            }
        }
        let p = build(&samples, 10, "ck", false);
        let rotate = p.groups.iter().find(|g| g.name == "rotate").unwrap();
        let d = rotate.decodability.as_ref().unwrap();
        assert_eq!((d.points, d.episodes), (15 * 12, 15));
        assert!(d.r2_embedding > 0.95, "{d:?}");
        assert!(d.r2_action < 0.5, "{d:?}");
        let r = rotate.decodability_realized.as_ref().unwrap();
        assert_eq!(r.points, 15 * 12);
        assert!(r.r2_embedding < 0.8, "{r:?}");
        assert!(p
            .markdown()
            .contains("| rotate | realized at its last use (degrees clockwise) |"));
        let moves = p.groups.iter().find(|g| g.name == "move").unwrap();
        assert!(moves.decodability.is_none() && moves.points.iter().all(|p| !p.taken));
    }
}
