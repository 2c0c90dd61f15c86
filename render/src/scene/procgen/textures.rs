//! Procedural, seamlessly tiling textures for floors, walls and ceilings,
//! encoded as PNG for embedding in the GLB.
//!
//! One image covers 1 m x 1 m of surface (UVs are in metres). The patterns
//! have clear structure (planks, tiles, stripes) so an agent sees its own
//! motion, but little per-pixel noise: noise is what makes PNGs big, and
//! the whole house must stay under ~400 KB.

use image::{ImageEncoder, Rgb, RgbImage};
use rand::Rng;
use rand_chacha::ChaCha8Rng;

/// Texture edge in pixels (a power of two so every pattern period divides it).
pub const SIZE: u32 = 128;

/// Number of distinct floor / wall pattern kinds.
pub const FLOOR_KINDS: usize = 3;
pub const WALL_KINDS: usize = 3;

type Rgbf = [f32; 3];

fn jitter(rng: &mut ChaCha8Rng, c: [u8; 3], amount: f32) -> Rgbf {
    let k = 1.0 + rng.random_range(-amount..amount);
    c.map(|v| (v as f32 * k).clamp(0.0, 255.0))
}

fn pick(rng: &mut ChaCha8Rng, palette: &[[u8; 3]]) -> [u8; 3] {
    palette[rng.random_range(0..palette.len())]
}

fn mix(a: Rgbf, b: Rgbf, t: f32) -> Rgbf {
    [0, 1, 2].map(|i| a[i] + (b[i] - a[i]) * t)
}

fn scale(c: Rgbf, k: f32) -> Rgbf {
    c.map(|v| v * k)
}

/// Tileable value noise in [0, 1]: a `cells` x `cells` random lattice,
/// wrapped at the edges and smoothly interpolated.
struct Noise {
    cells: usize,
    lattice: Vec<f32>,
}

impl Noise {
    fn new(rng: &mut ChaCha8Rng, cells: usize) -> Self {
        Noise {
            cells,
            lattice: (0..cells * cells).map(|_| rng.random::<f32>()).collect(),
        }
    }

    fn at(&self, x: u32, y: u32) -> f32 {
        let f = self.cells as f32 / SIZE as f32;
        let (fx, fy) = (x as f32 * f, y as f32 * f);
        let (ix, iy) = (fx as usize, fy as usize);
        let s = |t: f32| t * t * (3.0 - 2.0 * t);
        let (tx, ty) = (s(fx - ix as f32), s(fy - iy as f32));
        let g = |i: usize, j: usize| self.lattice[(j % self.cells) * self.cells + i % self.cells];
        let top = g(ix, iy) + (g(ix + 1, iy) - g(ix, iy)) * tx;
        let bot = g(ix, iy + 1) + (g(ix + 1, iy + 1) - g(ix, iy + 1)) * tx;
        top + (bot - top) * ty
    }
}

/// Fills an image from a per-pixel colour function, quantising each channel
/// to steps of 4 (invisible after lighting, and it shrinks the PNG).
fn render(f: impl Fn(u32, u32) -> Rgbf) -> RgbImage {
    RgbImage::from_fn(SIZE, SIZE, |x, y| {
        let c = f(x, y);
        Rgb(c.map(|v| ((v.clamp(0.0, 255.0) as u32 / 4) * 4 + 2).min(255) as u8))
    })
}

pub fn encode_png(img: &RgbImage) -> Vec<u8> {
    let mut out = Vec::new();
    let enc = image::codecs::png::PngEncoder::new_with_quality(
        &mut out,
        image::codecs::png::CompressionType::Best,
        image::codecs::png::FilterType::Adaptive,
    );
    enc.write_image(
        img.as_raw(),
        img.width(),
        img.height(),
        image::ExtendedColorType::Rgb8,
    )
    .expect("PNG encoding into memory cannot fail");
    out
}

const WOODS: [[u8; 3]; 5] = [
    [150, 105, 65],
    [185, 140, 90],
    [120, 80, 50],
    [200, 165, 120],
    [95, 65, 45],
];
const STONES: [[u8; 3]; 5] = [
    [200, 200, 195],
    [170, 175, 180],
    [215, 205, 185],
    [120, 125, 130],
    [190, 160, 140],
];
const CARPETS: [[u8; 3]; 5] = [
    [120, 60, 60],
    [70, 90, 120],
    [95, 110, 80],
    [140, 130, 110],
    [90, 80, 110],
];
const PAINTS: [[u8; 3]; 6] = [
    [235, 230, 215],
    [210, 225, 230],
    [230, 215, 200],
    [215, 230, 210],
    [240, 225, 225],
    [225, 225, 235],
];

/// Floor pattern `kind` (0 planks, 1 tiles, 2 carpet/stone) with seeded colours.
pub fn floor(kind: usize, rng: &mut ChaCha8Rng) -> RgbImage {
    match kind % FLOOR_KINDS {
        0 => {
            // 4 planks of 0.25 m per tile, each row cut once or twice at a random place.
            let base = pick(rng, &WOODS);
            let rows: Vec<(Vec<u32>, Vec<f32>)> = (0..4)
                .map(|_| {
                    let cuts = if rng.random_bool(0.5) {
                        vec![rng.random_range(0..SIZE)]
                    } else {
                        let a = rng.random_range(0..SIZE / 2);
                        vec![a, a + SIZE / 2]
                    };
                    let tones = (0..cuts.len())
                        .map(|_| 1.0 + rng.random_range(-0.15f32..0.15))
                        .collect();
                    (cuts, tones)
                })
                .collect();
            let grain = Noise::new(rng, 16);
            let base = jitter(rng, base, 0.08);
            render(|x, y| {
                let row = (y / 32) as usize;
                let (cuts, tones) = &rows[row];
                let seg = cuts.iter().filter(|&&c| x >= c).count() % cuts.len();
                let seam = y % 32 == 0 || cuts.contains(&x);
                let g = ((y as f32 * 0.9 + grain.at(x, y) * 9.0).sin() * 0.5 + 0.5) * 0.12;
                let c = scale(base, tones[seg] * (0.94 + g));
                if seam {
                    scale(c, 0.55)
                } else {
                    c
                }
            })
        }
        1 => {
            // 4 x 4 tiles of 0.25 m, optional checkerboard, light grout lines.
            let a = {
                let c = pick(rng, &STONES);
                jitter(rng, c, 0.06)
            };
            let b = if rng.random_bool(0.5) {
                scale(a, 0.75)
            } else {
                a
            };
            let grout = mix(a, [235.0, 235.0, 230.0], 0.5);
            let tones: Vec<f32> = (0..16)
                .map(|_| 1.0 + rng.random_range(-0.05f32..0.05))
                .collect();
            let noise = Noise::new(rng, 8);
            render(|x, y| {
                let (tx, ty) = (x / 32, y / 32);
                if x % 32 < 2 || y % 32 < 2 {
                    return scale(grout, 0.8);
                }
                let c = if (tx + ty) % 2 == 0 { a } else { b };
                scale(
                    c,
                    tones[(ty * 4 + tx) as usize] * (0.95 + 0.1 * noise.at(x, y)),
                )
            })
        }
        _ => {
            // Soft mottled carpet: two octaves of noise between two tones.
            let a = {
                let c = pick(rng, &CARPETS);
                jitter(rng, c, 0.1)
            };
            let b = scale(a, 1.35);
            let n1 = Noise::new(rng, 8);
            let n2 = Noise::new(rng, 32);
            render(|x, y| mix(a, b, 0.65 * n1.at(x, y) + 0.35 * n2.at(x, y)))
        }
    }
}

/// Wall pattern `kind` (0 plaster, 1 stripes, 2 diamond wallpaper).
pub fn wall(kind: usize, rng: &mut ChaCha8Rng) -> RgbImage {
    let paint = {
        let c = pick(rng, &PAINTS);
        jitter(rng, c, 0.05)
    };
    match kind % WALL_KINDS {
        0 => {
            let n1 = Noise::new(rng, 4);
            let n2 = Noise::new(rng, 16);
            render(|x, y| scale(paint, 0.8 + 0.16 * n1.at(x, y) + 0.08 * n2.at(x, y)))
        }
        1 => {
            // Vertical stripes (u runs along the wall), 8 per metre, two tones.
            let dark = scale(paint, 0.82);
            let noise = Noise::new(rng, 8);
            render(|x, y| {
                let c = if (x / 8) % 2 == 0 { paint } else { dark };
                scale(c, 0.96 + 0.06 * noise.at(x, y))
            })
        }
        _ => {
            // Diamond lattice, 4 per metre, darker motif on the paint.
            let ink = scale(paint, 0.7);
            render(|x, y| {
                let (dx, dy) = ((x % 32) as i32 - 16, (y % 32) as i32 - 16);
                let r = dx.abs() + dy.abs();
                if (9..=11).contains(&r) || r <= 2 {
                    ink
                } else {
                    paint
                }
            })
        }
    }
}

/// Nearly white ceiling with faint blotches.
pub fn ceiling(rng: &mut ChaCha8Rng) -> RgbImage {
    let n = Noise::new(rng, 4);
    render(|x, y| scale([238.0, 236.0, 230.0], 0.9 + 0.1 * n.at(x, y)))
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    #[test]
    fn textures_tile_encode_small_and_are_deterministic() {
        let mut total = 0;
        for kind in 0..3 {
            for gen in [floor as fn(usize, &mut ChaCha8Rng) -> RgbImage, wall] {
                let a = encode_png(&gen(kind, &mut ChaCha8Rng::seed_from_u64(7)));
                let b = encode_png(&gen(kind, &mut ChaCha8Rng::seed_from_u64(7)));
                assert_eq!(a, b);
                let img = image::load_from_memory(&a).unwrap().to_rgb8();
                assert_eq!(img.dimensions(), (SIZE, SIZE));
                total += a.len();
            }
        }
        total += encode_png(&ceiling(&mut ChaCha8Rng::seed_from_u64(1))).len();
        // 7 images is the most a house uses.
        assert!(total < 200_000, "textures too big: {total} bytes");
    }

    #[test]
    fn noise_wraps_around() {
        let n = Noise::new(&mut ChaCha8Rng::seed_from_u64(3), 8);
        // Pixel 0 and the (virtual) pixel SIZE must coincide for seamless tiling.
        assert!((n.at(0, 5) - n.at(SIZE, 5)).abs() < 1e-6);
    }
}
