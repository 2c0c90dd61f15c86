//! The `semantic` pretext target's loss and score: which ObjectNav
//! categories show in each cell of a G×G grid, as binary cross-entropy on
//! logits (a rare category is a rare positive, not a tiny variance, so a
//! fine grid cannot drown the other targets as the MSE did), and how well
//! the head tells a category is in view at all (ROC AUC per category), and
//! in view as large as a target one could stop at is (`LARGE_PIXELS`).

use super::grids::CATEGORIES;
use candle_core::{Result, Tensor};

/// Mean binary cross-entropy (nats) of logits `x` against 0/1 targets `y`:
/// max(x, 0) − x·y + ln(1 + e^(−|x|)), stable for any x.
pub fn bce_with_logits(x: &Tensor, y: &Tensor) -> Result<Tensor> {
    let soft = ((x.abs()?.neg()?.exp()? + 1.0)?).log()?;
    ((x.relu()? - (x * y)?)? + soft)?.mean_all()
}

/// A probability kept off 0 and 1, where its logarithms would blow up.
fn clamp(p: f32) -> f64 {
    (p as f64).clamp(1e-6, 1.0 - 1e-6)
}

/// The BCE of predicting each cell's probability `p` for targets `y`
/// (rows of `p.len()`), averaged as `bce_with_logits` averages.
pub fn bce_of_prior(y: &[f32], p: &[f32]) -> f64 {
    let mut sum = 0f64;
    for (i, &t) in y.iter().enumerate() {
        let q = clamp(p[i % p.len()]);
        sum -= if t > 0.5 { q.ln() } else { (1.0 - q).ln() };
    }
    sum / y.len().max(1) as f64
}

/// The mean binary entropy (nats) of the cells' probabilities `p`: the BCE
/// of predicting them on the data they were counted on.
pub fn mean_entropy(p: &[f32]) -> f64 {
    let h = |q: f64| -(q * q.ln() + (1.0 - q) * (1.0 - q).ln());
    p.iter().map(|&v| h(clamp(v))).sum::<f64>() / p.len().max(1) as f64
}

/// Pixels a category must cover for `PresenceScores::mean_auc_large`:
/// ObjectNav's winning `End`s (the explorer's, 64² frames) show their
/// target over 32 pixels at the median and 16 or more three times in four.
pub const LARGE_PIXELS: usize = 16;

/// Per frame, category-major: whether each category covers at least
/// `LARGE_PIXELS` pixels of the frame, `frames × CATEGORIES`.
pub fn large_in_frame(classes: &[u8], w: usize, h: usize) -> Vec<bool> {
    classes
        .chunks_exact(w * h)
        .flat_map(|c| {
            let mut n = [0usize; CATEGORIES];
            for &v in c {
                if let Some(k) = (v as usize).checked_sub(1) {
                    n[k.min(CATEGORIES - 1)] += 1;
                }
            }
            n.map(|n| n >= LARGE_PIXELS)
        })
        .collect()
}

/// Frame-level presence, per category: any cell of the frame, with the
/// frame's score the highest of its cells' logits. Collected over
/// validation batches for `mean_auc`.
#[derive(Default)]
pub struct PresenceScores {
    /// Per category: (score, present, large) of every frame.
    frames: Vec<Vec<(f32, bool, bool)>>,
    /// Per category, with a near cell: (its logit, near) of every frame.
    near: Vec<Vec<(f32, bool)>>,
}

impl PresenceScores {
    /// `logits` and `targets` are `frames × CATEGORIES × cells`,
    /// category-major; `near`: each category's last cell is the near cell
    /// (`super::grids::semantic_grid`), the others its grid; `large` is
    /// `large_in_frame`'s.
    pub fn add(
        &mut self,
        logits: &[f32],
        targets: &[f32],
        large: &[bool],
        cells: usize,
        near: bool,
    ) {
        if self.frames.is_empty() {
            self.frames = vec![Vec::new(); CATEGORIES];
            self.near = vec![Vec::new(); CATEGORIES];
        }
        let per_frame = CATEGORIES * cells;
        let grid = cells - near as usize;
        for (f, (l, t)) in logits
            .chunks_exact(per_frame)
            .zip(targets.chunks_exact(per_frame))
            .enumerate()
        {
            for k in 0..CATEGORIES {
                let cell = k * cells..k * cells + grid;
                let score = l[cell.clone()]
                    .iter()
                    .fold(f32::NEG_INFINITY, |m, &v| m.max(v));
                let present = t[cell].iter().any(|&v| v > 0.5);
                self.frames[k].push((score, present, large[f * CATEGORIES + k]));
                if near {
                    let i = (k + 1) * cells - 1;
                    self.near[k].push((l[i], t[i] > 0.5));
                }
            }
        }
    }

    /// The mean over categories of the ROC AUC of the near cell for "a
    /// pixel of the category lies within the near depth" (None without a
    /// near cell, or if no category was seen both near and not).
    pub fn mean_auc_near(&self) -> Option<f64> {
        let aucs: Vec<f64> = self.near.iter().filter_map(|f| auc(f)).collect();
        (!aucs.is_empty()).then(|| aucs.iter().sum::<f64>() / aucs.len() as f64)
    }

    /// The mean over categories of the ROC AUC (0.5: the features cannot
    /// tell frames that show it from frames that do not; 1: always can),
    /// over the categories seen both present and absent; None if none is.
    pub fn mean_auc(&self) -> Option<f64> {
        self.mean_over(|_| true)
    }

    /// As `mean_auc`, with only the frames that show the category large
    /// (`LARGE_PIXELS`) against those that do not show it.
    pub fn mean_auc_large(&self) -> Option<f64> {
        self.mean_over(|f| f.2 || !f.1)
    }

    fn mean_over(&self, keep: impl Fn(&(f32, bool, bool)) -> bool) -> Option<f64> {
        let aucs: Vec<f64> = self
            .frames
            .iter()
            .filter_map(|f| {
                let kept: Vec<(f32, bool)> =
                    f.iter().filter(|v| keep(v)).map(|v| (v.0, v.1)).collect();
                auc(&kept)
            })
            .collect();
        (!aucs.is_empty()).then(|| aucs.iter().sum::<f64>() / aucs.len() as f64)
    }
}

/// ROC AUC by the rank-sum (Mann–Whitney U), ties counted half.
pub(super) fn auc(frames: &[(f32, bool)]) -> Option<f64> {
    let mut v: Vec<(f32, bool)> = frames.to_vec();
    v.sort_by(|a, b| a.0.total_cmp(&b.0));
    let pos = v.iter().filter(|f| f.1).count();
    let neg = v.len() - pos;
    if pos == 0 || neg == 0 {
        return None;
    }
    let mut rank_sum = 0f64;
    let mut i = 0;
    while i < v.len() {
        let mut j = i;
        while j < v.len() && v[j].0 == v[i].0 {
            j += 1;
        }
        // Ranks i+1 ..= j share their mean.
        let mean_rank = (i + 1 + j) as f64 / 2.0;
        rank_sum += mean_rank * v[i..j].iter().filter(|f| f.1).count() as f64;
        i = j;
    }
    let u = rank_sum - (pos * (pos + 1)) as f64 / 2.0;
    Some(u / (pos * neg) as f64)
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;

    #[test]
    fn bce_matches_the_formula_and_the_prior_baseline() -> Result<()> {
        let dev = Device::Cpu;
        let x = Tensor::new(&[-30f32, -1.0, 0.0, 2.0, 40.0], &dev)?;
        let y = Tensor::new(&[0f32, 1.0, 1.0, 0.0, 1.0], &dev)?;
        let got = bce_with_logits(&x, &y)?.to_scalar::<f32>()? as f64;
        let s = |v: f64| 1.0 / (1.0 + (-v).exp());
        let want = [
            (-30.0, 0.0),
            (-1.0, 1.0),
            (0.0, 1.0),
            (2.0, 0.0),
            (40.0, 1.0),
        ]
        .iter()
        .map(|&(v, t): &(f64, f64)| {
            -(t * s(v).max(1e-300).ln() + (1.0 - t) * (1.0 - s(v)).max(1e-300).ln())
        })
        .sum::<f64>()
            / 5.0;
        assert!((got - want).abs() < 1e-5, "{got} vs {want}");
        // A logit of ln(p/(1−p)) everywhere is the prior's BCE.
        let p = 0.25f32;
        let yv = [1f32, 0.0, 0.0, 0.0];
        let xl = Tensor::full((p / (1.0 - p)).ln(), 4, &dev)?;
        let bl = bce_with_logits(&xl, &Tensor::new(&yv, &dev)?)?.to_scalar::<f32>()? as f64;
        assert!((bl - bce_of_prior(&yv, &[p])).abs() < 1e-6);
        // On targets whose shares are the prior, that BCE is its entropy.
        assert!((bce_of_prior(&yv, &[p]) - mean_entropy(&[p])).abs() < 1e-6);
        Ok(())
    }

    #[test]
    fn auc_is_one_for_perfect_scores_half_for_ties_and_skips_one_class() {
        assert_eq!(auc(&[(0.1, false), (0.2, false), (0.9, true)]), Some(1.0));
        assert_eq!(auc(&[(0.9, false), (0.1, true)]), Some(0.0));
        assert_eq!(auc(&[(0.5, false), (0.5, true)]), Some(0.5));
        assert_eq!(auc(&[(0.5, true), (0.7, true)]), None);
        // 3 positives, 2 negatives: pairs ordered right 5 of 6.
        let f = [
            (0.1, false),
            (0.4, true),
            (0.5, false),
            (0.8, true),
            (0.9, true),
        ];
        assert!((auc(&f).unwrap() - 5.0 / 6.0).abs() < 1e-12);
    }

    #[test]
    fn presence_takes_the_best_cell_of_each_category() {
        let cells = 4;
        let mut logits = vec![-5f32; CATEGORIES * cells];
        let mut targets = vec![0f32; CATEGORIES * cells];
        // Frame A: category 3 in its last cell, scored high there only.
        logits[3 * cells + 3] = 2.0;
        targets[3 * cells + 3] = 1.0;
        // Frame B: nothing, category 3 scored middling in one cell.
        let mut lb = vec![-5f32; CATEGORIES * cells];
        lb[3 * cells] = 0.0;
        logits.extend(lb);
        targets.extend(vec![0f32; CATEGORIES * cells]);
        // Frame C: category 3 small (not large), scored below frame B.
        let mut lc = vec![-5f32; CATEGORIES * cells];
        lc[3 * cells] = -1.0;
        logits.extend(lc);
        let mut tc = vec![0f32; CATEGORIES * cells];
        tc[3 * cells] = 1.0;
        targets.extend(tc);
        let mut large = vec![false; 3 * CATEGORIES];
        large[3] = true;
        let mut p = PresenceScores::default();
        p.add(&logits, &targets, &large, cells, false);
        // Category 3: A (2.0, present) and C (−1.0, present) against B (0.0).
        assert_eq!(p.mean_auc(), Some(0.5), "only category 3 has both classes");
        assert_eq!(p.mean_auc_large(), Some(1.0), "C is not large: A against B");
        assert_eq!(p.mean_auc_near(), None, "no near cell");

        // The same frames with cell 3 read as the near cell: presence is
        // then scored on cells 0..3 only, and near on cell 3.
        let mut q = PresenceScores::default();
        q.add(&logits, &targets, &large, cells, true);
        // Presence of category 3: only C's cell 0 is present, scored −1.0
        // against A's −5 and B's 0.0 (1 of 2 pairs right).
        assert_eq!(q.mean_auc(), Some(0.5));
        // Near: A's near cell (2.0, near) against B's and C's (−5, not).
        assert_eq!(q.mean_auc_near(), Some(1.0));
    }

    #[test]
    fn large_counts_pixels_per_category() {
        let mut c = vec![0u8; 64];
        c[..LARGE_PIXELS].fill(4);
        c[LARGE_PIXELS..LARGE_PIXELS + 3].fill(7);
        let l = large_in_frame(&c, 8, 8);
        assert_eq!(l.len(), CATEGORIES);
        assert!(l[3] && !l[6]);
        assert_eq!(l.iter().filter(|&&v| v).count(), 1);
    }
}
