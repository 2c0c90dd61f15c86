//! Per-frame grid targets of the encoder's pretraining: what a frame holds,
//! cell by cell of a G×G grid over it.

/// Semantic classes besides "nothing": the ObjectNav categories.
pub const CATEGORIES: usize = render::tasks::OBJECTNAV_CATEGORIES.len();

/// Pixel bounds of grid cell `k` of `g` along an axis of `n` pixels (never empty).
fn span(k: usize, g: usize, n: usize) -> std::ops::Range<usize> {
    let (a, b) = (k * n / g, ((k + 1) * n / g).max(k * n / g + 1));
    a..b.min(n)
}

/// ln of the mean clamped depth of each cell of a G×G grid, per frame.
pub fn depth_grid(depth: &[f32], w: usize, h: usize, g: usize) -> Vec<f32> {
    let frames = depth.len() / (w * h);
    let mut out = Vec::with_capacity(frames * g * g);
    for f in 0..frames {
        let d = &depth[f * w * h..(f + 1) * w * h];
        for gy in 0..g {
            for gx in 0..g {
                let (mut sum, mut n) = (0f32, 0f32);
                for y in span(gy, g, h) {
                    for x in span(gx, g, w) {
                        let v = d[y * w + x];
                        // 0 is a ray that hit nothing: as far as the clamp goes.
                        let v = if v <= 0.0 { 10.0 } else { v.clamp(0.1, 10.0) };
                        sum += v;
                        n += 1.0;
                    }
                }
                out.push((sum / n.max(1.0)).ln());
            }
        }
    }
    out
}

/// The default G of the semantic target's G×G grid: presence in each
/// quarter of the frame. (An 8×8 grid of covered shares under a normalised
/// MSE once drove the whole CNN to the mean, docs/RESULTS.md; the target is
/// now presence under BCE, which finer grids do not break that way.)
pub const SEMANTIC_GRID: usize = 2;

/// Per frame, category-major: 1 where a category (semantic class 1 +
/// category; 0 is nothing) covers a pixel of a grid cell, else 0, and with
/// `near = (depth, metres)` one more cell per category after its grid's:
/// 1 where a pixel of it lies at a depth of at most `metres` (ObjectNav's
/// "visible and within reach": an `End` there wins), `frames × CATEGORIES
/// × (G² + 1)`; without, `frames × CATEGORIES × G²`.
pub fn semantic_grid(
    classes: &[u8],
    near: Option<(&[f32], f32)>,
    w: usize,
    h: usize,
    g: usize,
) -> Vec<f32> {
    let frames = classes.len() / (w * h);
    let cells = g * g + near.is_some() as usize;
    let mut out = vec![0f32; frames * CATEGORIES * cells];
    for f in 0..frames {
        let px = f * w * h..(f + 1) * w * h;
        let c = &classes[px.clone()];
        let o = &mut out[f * CATEGORIES * cells..(f + 1) * CATEGORIES * cells];
        for gy in 0..g {
            for gx in 0..g {
                for y in span(gy, g, h) {
                    for x in span(gx, g, w) {
                        if let Some(k) = (c[y * w + x] as usize).checked_sub(1) {
                            o[k.min(CATEGORIES - 1) * cells + gy * g + gx] = 1.0;
                        }
                    }
                }
            }
        }
        if let Some((depth, metres)) = near {
            for (&v, &d) in c.iter().zip(&depth[px]) {
                // Depth 0 is a ray that hit nothing: never near.
                if let (Some(k), true) = ((v as usize).checked_sub(1), d > 0.0 && d <= metres) {
                    o[k.min(CATEGORIES - 1) * cells + cells - 1] = 1.0;
                }
            }
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn semantic_presence_marks_each_category_in_its_cells() {
        // 4×4 frame, 2×2 grid: category 0 (class 1) in part of the top-left
        // cell, category 11 (class 12) all over the bottom-right, nothing else.
        let mut c = vec![0u8; 16];
        c[0] = 1;
        c[1] = 1;
        for (y, x) in [(2, 2), (2, 3), (3, 2), (3, 3)] {
            c[y * 4 + x] = 12;
        }
        let s = semantic_grid(&c, None, 4, 4, 2);
        assert_eq!(s.len(), CATEGORIES * 4);
        assert_eq!(s[0], 1.0);
        assert_eq!(s[11 * 4 + 3], 1.0);
        assert_eq!(s.iter().sum::<f32>(), 2.0);

        // With a near cell (the fifth of each category): category 0 at
        // 0.8 m is near, category 11 at 1.2 m and up is not, and a pixel
        // with no hit (depth 0) is never near.
        let mut d = vec![0f32; 16];
        d[0] = 0.8;
        d[1] = 3.0;
        for (y, x) in [(2, 2), (2, 3), (3, 2), (3, 3)] {
            d[y * 4 + x] = 1.2;
        }
        let n = semantic_grid(&c, Some((&d, 1.0)), 4, 4, 2);
        assert_eq!(n.len(), CATEGORIES * 5);
        assert_eq!((n[0], n[4]), (1.0, 1.0), "category 0: top-left, near");
        assert_eq!((n[11 * 5 + 3], n[11 * 5 + 4]), (1.0, 0.0));
        assert_eq!(n.iter().sum::<f32>(), 3.0);
        d[0] = 0.0;
        let n = semantic_grid(&c, Some((&d, 1.0)), 4, 4, 2);
        assert_eq!(n[4], 0.0, "no hit is not near");
    }

    #[test]
    fn depth_cells_average_clamped_depth_in_logs() {
        let d = [1.0f32, 1.0, 0.0, 100.0];
        let g = depth_grid(&d, 2, 2, 1);
        // 0 (no hit) and 100 m both read as 10 m: the mean of 1, 1, 10, 10.
        assert!((g[0] - (22.0f32 / 4.0).ln()).abs() < 1e-6);
    }
}
