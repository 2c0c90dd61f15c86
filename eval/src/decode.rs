//! Linear decodability of an action's true effect from its embedding: the
//! number behind the probe's scatter. The paper's claim (Sec. 4.2) is that
//! the action-impact encoder embeds what an action *does* under the current
//! drift, not which action it is. So we fit a ridge regression from the
//! embedding to the effect, cross-validated over episodes, and compare it
//! with the best prediction from the nominal action alone (its mean effect
//! over the training folds). An embedding that carries the drift beats the
//! nominal action; one that only names the action cannot.
//!
//! Ridge is solved by hand (a Cholesky of a `dim × dim` system, dim ≤ a
//! few hundred): the workspace has no linear-algebra crate, and one
//! symmetric solve does not justify adding one.

use serde::{Deserialize, Serialize};

/// Folds of the cross-validation (episodes are assigned round-robin).
pub const FOLDS: usize = 5;
/// Ridge penalty on standardised features.
pub const LAMBDA: f64 = 10.0;

/// Cross-validated R² of the effect, from the embedding and from the action.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Decodability {
    /// Embeddings fitted: actions already taken by the probe step.
    pub points: usize,
    pub episodes: usize,
    /// 1 − SSE / SST over held-out folds, outputs pooled.
    pub r2_embedding: f64,
    /// The same with each point predicted by its action's mean effect.
    pub r2_action: f64,
}

/// One embedding to decode: its episode (the fold unit), nominal action,
/// features and target (one or more outputs, e.g. cos and sin of an angle).
pub struct Sample<'a> {
    pub episode: usize,
    pub action: usize,
    pub features: &'a [f32],
    pub target: Vec<f64>,
}

/// `None` when there are fewer than two episodes a fold or no variance.
pub fn decodability(samples: &[Sample]) -> Option<Decodability> {
    let first = samples.first()?;
    let (d, k) = (first.features.len(), first.target.len());
    let mut episodes: Vec<usize> = samples.iter().map(|s| s.episode).collect();
    episodes.sort_unstable();
    episodes.dedup();
    if episodes.len() < 2 * FOLDS {
        return None;
    }
    let fold_of = |s: &Sample| episodes.binary_search(&s.episode).expect("listed") % FOLDS;
    let mean_all = column_mean(samples.iter().map(|s| s.target.as_slice()), k);
    let sst: f64 = samples.iter().map(|s| sq_dist(&s.target, &mean_all)).sum();
    if sst <= 1e-12 {
        return None;
    }
    let (mut sse_emb, mut sse_act) = (0.0, 0.0);
    for f in 0..FOLDS {
        let train: Vec<&Sample> = samples.iter().filter(|s| fold_of(s) != f).collect();
        let test: Vec<&Sample> = samples.iter().filter(|s| fold_of(s) == f).collect();
        let model = Ridge::fit(&train, d, k);
        // Each action's mean effect over the training folds, once per fold.
        let mut actions: Vec<usize> = train.iter().map(|s| s.action).collect();
        actions.sort_unstable();
        actions.dedup();
        let per_action: Vec<(usize, Vec<f64>)> = actions
            .into_iter()
            .map(|a| {
                let rows = train.iter().filter(|t| t.action == a);
                (a, column_mean(rows.map(|t| t.target.as_slice()), k))
            })
            .collect();
        for s in &test {
            sse_emb += sq_dist(&s.target, &model.predict(s.features));
            let guess = per_action
                .iter()
                .find(|(a, _)| *a == s.action)
                .map_or(&model.y_mean, |(_, m)| m);
            sse_act += sq_dist(&s.target, guess);
        }
    }
    Some(Decodability {
        points: samples.len(),
        episodes: episodes.len(),
        r2_embedding: 1.0 - sse_emb / sst,
        r2_action: 1.0 - sse_act / sst,
    })
}

fn column_mean<'a>(rows: impl Iterator<Item = &'a [f64]>, k: usize) -> Vec<f64> {
    let mut m = vec![0.0; k];
    let mut n = 0usize;
    for r in rows {
        m.iter_mut().zip(r).for_each(|(a, b)| *a += b);
        n += 1;
    }
    m.iter_mut().for_each(|a| *a /= n.max(1) as f64);
    m
}

fn sq_dist(a: &[f64], b: &[f64]) -> f64 {
    a.iter().zip(b).map(|(x, y)| (x - y) * (x - y)).sum()
}

/// Ridge regression on standardised features with an unpenalised intercept.
struct Ridge {
    mean: Vec<f64>,
    scale: Vec<f64>,
    y_mean: Vec<f64>,
    /// `d × k` row-major.
    w: Vec<f64>,
    k: usize,
}

impl Ridge {
    fn fit(train: &[&Sample], d: usize, k: usize) -> Ridge {
        let n = train.len().max(1) as f64;
        let mut mean = vec![0.0; d];
        for s in train {
            mean.iter_mut()
                .zip(s.features)
                .for_each(|(m, &x)| *m += x as f64 / n);
        }
        let mut scale = vec![0.0; d];
        for s in train {
            scale
                .iter_mut()
                .zip(s.features.iter().zip(&mean))
                .for_each(|(v, (&x, m))| *v += (x as f64 - m).powi(2) / n);
        }
        // Constant features (e.g. an unused dimension) stay at zero weight.
        let scale: Vec<f64> = scale
            .iter()
            .map(|v| if *v > 1e-12 { v.sqrt() } else { 0.0 })
            .collect();
        let y_mean = column_mean(train.iter().map(|s| s.target.as_slice()), k);
        let z = |s: &Sample| -> Vec<f64> {
            s.features
                .iter()
                .zip(mean.iter().zip(&scale))
                .map(|(&x, (m, c))| if *c > 0.0 { (x as f64 - m) / c } else { 0.0 })
                .collect()
        };
        let mut a = vec![0.0; d * d];
        let mut b = vec![0.0; d * k];
        for s in train {
            let x = z(s);
            for i in 0..d {
                if x[i] == 0.0 {
                    continue;
                }
                for j in 0..d {
                    a[i * d + j] += x[i] * x[j];
                }
                for (c, (t, ym)) in s.target.iter().zip(&y_mean).enumerate() {
                    b[i * k + c] += x[i] * (t - ym);
                }
            }
        }
        for i in 0..d {
            a[i * d + i] += LAMBDA;
        }
        let w = cholesky_solve(&mut a, &b, d, k);
        Ridge {
            mean,
            scale,
            y_mean,
            w,
            k,
        }
    }

    fn predict(&self, features: &[f32]) -> Vec<f64> {
        let mut y = self.y_mean.clone();
        for (i, &x) in features.iter().enumerate() {
            if self.scale[i] == 0.0 {
                continue;
            }
            let z = (x as f64 - self.mean[i]) / self.scale[i];
            for (c, yc) in y.iter_mut().enumerate() {
                *yc += z * self.w[i * self.k + c];
            }
        }
        y
    }
}

/// Solves `A X = B` for symmetric positive definite `A` (`d × d`, overwritten
/// by its Cholesky factor) and `B` (`d × k`).
fn cholesky_solve(a: &mut [f64], b: &[f64], d: usize, k: usize) -> Vec<f64> {
    for j in 0..d {
        let s: f64 = (0..j).map(|p| a[j * d + p] * a[j * d + p]).sum();
        let diag = (a[j * d + j] - s).max(1e-12).sqrt();
        a[j * d + j] = diag;
        for i in j + 1..d {
            let s: f64 = (0..j).map(|p| a[i * d + p] * a[j * d + p]).sum();
            a[i * d + j] = (a[i * d + j] - s) / diag;
        }
    }
    let mut x = b.to_vec();
    for c in 0..k {
        // L y = b, then Lᵀ x = y.
        for i in 0..d {
            let s: f64 = (0..i).map(|p| a[i * d + p] * x[p * k + c]).sum();
            x[i * k + c] = (x[i * k + c] - s) / a[i * d + i];
        }
        for i in (0..d).rev() {
            let s: f64 = (i + 1..d).map(|p| a[p * d + i] * x[p * k + c]).sum();
            x[i * k + c] = (x[i * k + c] - s) / a[i * d + i];
        }
    }
    x
}

#[cfg(test)]
mod tests {
    use super::*;

    /// (episode, action, effect) of one planted point.
    type Meta = (usize, usize, f64);

    /// 40 episodes × 3 actions; the effect is the action's nominal value plus
    /// the episode's drift.
    fn planted(encode_drift: bool) -> (Vec<Vec<f32>>, Vec<Meta>) {
        let mut feats = Vec::new();
        let mut meta = Vec::new();
        for e in 0..40usize {
            let drift = ((e * 37) % 17) as f64 / 17.0 - 0.5;
            for a in 0..3usize {
                let effect = a as f64 + 2.0 * drift;
                let mut f = vec![0f32; 6];
                f[a] = 1.0;
                if encode_drift {
                    f[3] = drift as f32;
                }
                // A nuisance feature unrelated to the effect.
                f[4] = ((e * 13 + a * 7) % 5) as f32;
                feats.push(f);
                meta.push((e, a, effect));
            }
        }
        (feats, meta)
    }

    fn samples<'a>(feats: &'a [Vec<f32>], meta: &[Meta]) -> Vec<Sample<'a>> {
        feats
            .iter()
            .zip(meta)
            .map(|(f, &(episode, action, t))| Sample {
                episode,
                action,
                features: f,
                target: vec![t],
            })
            .collect()
    }

    #[test]
    fn an_embedding_that_carries_the_drift_beats_the_action() {
        let (feats, meta) = planted(true);
        let d = decodability(&samples(&feats, &meta)).unwrap();
        assert_eq!((d.points, d.episodes), (120, 40));
        assert!(d.r2_embedding > 0.98, "{d:?}");
        // The action explains var(a) / (var(a) + 4 var(drift)) of the variance.
        assert!(d.r2_action > 0.5 && d.r2_action < 0.85, "{d:?}");
    }

    #[test]
    fn an_embedding_that_only_names_the_action_does_not() {
        let (feats, meta) = planted(false);
        let d = decodability(&samples(&feats, &meta)).unwrap();
        assert!((d.r2_embedding - d.r2_action).abs() < 0.02, "{d:?}");
    }

    #[test]
    fn too_few_episodes_give_none() {
        let (feats, meta) = planted(true);
        assert!(decodability(&samples(&feats[..27], &meta[..27])).is_none());
    }

    #[test]
    fn cholesky_solves_a_small_system() {
        let mut a = vec![4.0, 2.0, 2.0, 3.0];
        let x = cholesky_solve(&mut a, &[2.0, 1.0], 2, 1);
        // 4x + 2y = 2, 2x + 3y = 1 → x = 0.5, y = 0.
        assert!((x[0] - 0.5).abs() < 1e-12 && x[1].abs() < 1e-12, "{x:?}");
    }
}
