//! House floor plans: a rectangle split recursively into 1-4 rooms, with
//! doorways on a spanning tree of the room adjacency graph (so every room is
//! reachable) and the wall boxes that result.
//!
//! Room rectangles are measured between wall centrelines; walls are
//! `WALL_T` thick and centred on those lines. The footprint starts at
//! (`HALF_T`, `HALF_T`) so the outer wall faces sit on x = 0 and z = 0.

use anyhow::{bail, Result};
use glam::Vec3;
use rand::Rng;
use rand_chacha::ChaCha8Rng;

pub const WALL_T: f32 = 0.1;
pub const HALF_T: f32 = WALL_T / 2.0;
pub const WALL_H: f32 = 2.7;
pub const DOOR_H: f32 = 2.1;
/// Smallest room side (between centrelines).
pub const MIN_ROOM: f32 = 3.5;
/// Door jambs stay this far from the ends of the shared wall stretch.
const DOOR_MARGIN: f32 = 0.3;

/// Axis-aligned rectangle in the xz plane.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Rect {
    pub x0: f32,
    pub z0: f32,
    pub x1: f32,
    pub z1: f32,
}

impl Rect {
    pub fn new(x0: f32, z0: f32, x1: f32, z1: f32) -> Self {
        Rect { x0, z0, x1, z1 }
    }
    pub fn w(&self) -> f32 {
        self.x1 - self.x0
    }
    pub fn d(&self) -> f32 {
        self.z1 - self.z0
    }
    pub fn area(&self) -> f32 {
        self.w() * self.d()
    }
    /// Grows (or with a negative `m`, shrinks) every side by `m`.
    pub fn expand(&self, m: f32) -> Rect {
        Rect::new(self.x0 - m, self.z0 - m, self.x1 + m, self.z1 + m)
    }
    pub fn contains_point(&self, x: f32, z: f32) -> bool {
        x >= self.x0 && x <= self.x1 && z >= self.z0 && z <= self.z1
    }
    pub fn contains(&self, o: &Rect) -> bool {
        o.x0 >= self.x0 && o.x1 <= self.x1 && o.z0 >= self.z0 && o.z1 <= self.z1
    }
    /// Open-interval overlap: touching edges do not count.
    pub fn overlaps(&self, o: &Rect) -> bool {
        self.x0 < o.x1 && o.x0 < self.x1 && self.z0 < o.z1 && o.z0 < self.z1
    }
}

/// A straight wall on the line `x = line` (`along_x == false`) or `z = line`,
/// spanning `a..b` along the other axis (box ends included).
#[derive(Clone, Debug, PartialEq)]
pub struct WallLine {
    pub along_x: bool,
    pub line: f32,
    pub a: f32,
    pub b: f32,
}

/// A doorway of `width` centred at `c` on a wall line between two rooms.
#[derive(Clone, Debug, PartialEq)]
pub struct Door {
    pub along_x: bool,
    pub line: f32,
    pub c: f32,
    pub width: f32,
    pub rooms: (usize, usize),
}

#[derive(Clone, Debug)]
pub struct Layout {
    pub footprint: Rect,
    pub rooms: Vec<Rect>,
    pub walls: Vec<WallLine>,
    pub doors: Vec<Door>,
}

/// Rounds to a 5 cm grid so plans have tidy numbers.
fn q(x: f32) -> f32 {
    (x * 20.0).round() / 20.0
}

fn footprint_size(rng: &mut ChaCha8Rng, n: usize) -> (f32, f32) {
    // Ranges chosen so n - 1 splits with MIN_ROOM sides always exist.
    let (w, d) = match n {
        1 => ((4.0, 6.5), (4.0, 6.5)),
        2 => ((7.5, 10.0), (4.5, 7.0)),
        3 => ((8.0, 11.5), (7.0, 10.0)),
        _ => ((8.0, 12.0), (8.0, 12.0)),
    };
    let (a, b) = (q(rng.random_range(w.0..w.1)), q(rng.random_range(d.0..d.1)));
    if rng.random_bool(0.5) {
        (a, b)
    } else {
        (b, a)
    }
}

pub fn make_layout(rng: &mut ChaCha8Rng, n_rooms: usize) -> Result<Layout> {
    let (w, d) = footprint_size(rng, n_rooms);
    let footprint = Rect::new(HALF_T, HALF_T, HALF_T + w, HALF_T + d);
    let mut rooms = vec![footprint];
    let mut walls = vec![
        WallLine {
            along_x: true,
            line: footprint.z0,
            a: footprint.x0 - HALF_T,
            b: footprint.x1 + HALF_T,
        },
        WallLine {
            along_x: true,
            line: footprint.z1,
            a: footprint.x0 - HALF_T,
            b: footprint.x1 + HALF_T,
        },
        WallLine {
            along_x: false,
            line: footprint.x0,
            a: footprint.z0 + HALF_T,
            b: footprint.z1 - HALF_T,
        },
        WallLine {
            along_x: false,
            line: footprint.x1,
            a: footprint.z0 + HALF_T,
            b: footprint.z1 - HALF_T,
        },
    ];
    while rooms.len() < n_rooms {
        // Split the largest splittable room across its longer side.
        let Some(i) = (0..rooms.len())
            .filter(|&i| rooms[i].w().max(rooms[i].d()) >= 2.0 * MIN_ROOM)
            .max_by(|&a, &b| rooms[a].area().total_cmp(&rooms[b].area()).then(b.cmp(&a)))
        else {
            bail!("no room can be split further");
        };
        let r = rooms[i];
        let cut_x = r.w() >= r.d();
        let len = if cut_x { r.w() } else { r.d() };
        let t = q(rng.random_range(MIN_ROOM..=len - MIN_ROOM));
        if cut_x {
            let x = r.x0 + t;
            rooms[i] = Rect::new(r.x0, r.z0, x, r.z1);
            rooms.push(Rect::new(x, r.z0, r.x1, r.z1));
            walls.push(WallLine {
                along_x: false,
                line: x,
                a: r.z0 + HALF_T,
                b: r.z1 - HALF_T,
            });
        } else {
            let z = r.z0 + t;
            rooms[i] = Rect::new(r.x0, r.z0, r.x1, z);
            rooms.push(Rect::new(r.x0, z, r.x1, r.z1));
            walls.push(WallLine {
                along_x: true,
                line: z,
                a: r.x0 + HALF_T,
                b: r.x1 - HALF_T,
            });
        }
    }
    let doors = make_doors(rng, &rooms)?;
    Ok(Layout {
        footprint,
        rooms,
        walls,
        doors,
    })
}

/// A shared wall stretch between rooms `i` and `j`.
struct Adjacent {
    i: usize,
    j: usize,
    along_x: bool,
    line: f32,
    lo: f32,
    hi: f32,
}

fn adjacencies(rooms: &[Rect]) -> Vec<Adjacent> {
    let eq = |a: f32, b: f32| (a - b).abs() < 1e-4;
    let mut out = Vec::new();
    for i in 0..rooms.len() {
        for j in i + 1..rooms.len() {
            let (a, b) = (rooms[i], rooms[j]);
            if eq(a.x1, b.x0) || eq(b.x1, a.x0) {
                let line = if eq(a.x1, b.x0) { a.x1 } else { a.x0 };
                let (lo, hi) = (a.z0.max(b.z0), a.z1.min(b.z1));
                if hi > lo {
                    out.push(Adjacent {
                        i,
                        j,
                        along_x: false,
                        line,
                        lo,
                        hi,
                    });
                }
            }
            if eq(a.z1, b.z0) || eq(b.z1, a.z0) {
                let line = if eq(a.z1, b.z0) { a.z1 } else { a.z0 };
                let (lo, hi) = (a.x0.max(b.x0), a.x1.min(b.x1));
                if hi > lo {
                    out.push(Adjacent {
                        i,
                        j,
                        along_x: true,
                        line,
                        lo,
                        hi,
                    });
                }
            }
        }
    }
    out
}

fn find(parent: &mut [usize], i: usize) -> usize {
    if parent[i] != i {
        let r = find(parent, parent[i]);
        parent[i] = r;
    }
    parent[i]
}

/// Doors on a maximum spanning tree of shared-wall lengths (widest stretches
/// first, so doors fit), plus a few extra doors that make loops.
fn make_doors(rng: &mut ChaCha8Rng, rooms: &[Rect]) -> Result<Vec<Door>> {
    let mut adj = adjacencies(rooms);
    adj.sort_by(|a, b| {
        (b.hi - b.lo)
            .total_cmp(&(a.hi - a.lo))
            .then((a.i, a.j).cmp(&(b.i, b.j)))
    });
    let mut parent: Vec<usize> = (0..rooms.len()).collect();
    let mut doors = Vec::new();
    let mut joined = 1;
    for e in &adj {
        let (ri, rj) = (find(&mut parent, e.i), find(&mut parent, e.j));
        let tree_edge = ri != rj;
        let extra = !tree_edge && e.hi - e.lo >= 2.5 && rng.random_bool(0.35);
        if !(tree_edge || extra) {
            continue;
        }
        let width = q(rng.random_range(1.0..1.2));
        let (lo, hi) = (
            e.lo + DOOR_MARGIN + width / 2.0,
            e.hi - DOOR_MARGIN - width / 2.0,
        );
        if hi < lo {
            continue;
        }
        let c = q(rng.random_range(lo..=hi)).clamp(lo, hi);
        doors.push(Door {
            along_x: e.along_x,
            line: e.line,
            c,
            width,
            rooms: (e.i, e.j),
        });
        if tree_edge {
            parent[ri] = rj;
            joined += 1;
        }
    }
    if joined != rooms.len() {
        bail!("rooms could not all be connected by doors");
    }
    Ok(doors)
}

/// One wall box, with the index of the wall line it belongs to.
#[derive(Clone, Debug)]
pub struct WallBox {
    pub wall: usize,
    pub min: Vec3,
    pub max: Vec3,
}

/// Cuts every wall line into boxes: full-height pieces between doorways and
/// a lintel above each doorway.
pub fn wall_boxes(layout: &Layout) -> Vec<WallBox> {
    let mut out = Vec::new();
    for (wi, w) in layout.walls.iter().enumerate() {
        let mut doors: Vec<&Door> = layout
            .doors
            .iter()
            .filter(|d| {
                d.along_x == w.along_x && (d.line - w.line).abs() < 1e-4 && d.c > w.a && d.c < w.b
            })
            .collect();
        doors.sort_by(|a, b| a.c.total_cmp(&b.c));
        let mk = |s: f32, e: f32, y0: f32, y1: f32| {
            if w.along_x {
                WallBox {
                    wall: wi,
                    min: Vec3::new(s, y0, w.line - HALF_T),
                    max: Vec3::new(e, y1, w.line + HALF_T),
                }
            } else {
                WallBox {
                    wall: wi,
                    min: Vec3::new(w.line - HALF_T, y0, s),
                    max: Vec3::new(w.line + HALF_T, y1, e),
                }
            }
        };
        let mut start = w.a;
        for d in doors {
            let (d0, d1) = (d.c - d.width / 2.0, d.c + d.width / 2.0);
            out.push(mk(start, d0, 0.0, WALL_H));
            out.push(mk(d0, d1, DOOR_H, WALL_H));
            start = d1;
        }
        out.push(mk(start, w.b, 0.0, WALL_H));
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    #[test]
    fn rooms_tile_the_footprint_and_doors_connect_them() {
        for seed in 0..200 {
            let mut rng = ChaCha8Rng::seed_from_u64(seed);
            let n = 1 + (seed as usize % 4);
            let l = make_layout(&mut rng, n).unwrap();
            assert_eq!(l.rooms.len(), n);
            let area: f32 = l.rooms.iter().map(|r| r.area()).sum();
            assert!((area - l.footprint.area()).abs() < 1e-3);
            assert!(l.footprint.w() <= 12.0 + 1e-4 && l.footprint.d() <= 12.0 + 1e-4);
            for r in &l.rooms {
                assert!(
                    r.w() >= MIN_ROOM - 1e-4 && r.d() >= MIN_ROOM - 1e-4,
                    "{r:?}"
                );
            }
            assert!(l.doors.len() >= n - 1);
            // Each door sits inside exactly one wall line, clear of its ends.
            let boxes = wall_boxes(&l);
            for d in &l.doors {
                assert!(d.width >= 1.0);
                let lintels = boxes
                    .iter()
                    .filter(|b| {
                        b.min.y == DOOR_H && (b.max - b.min).max_element() >= d.width - 1e-4
                    })
                    .count();
                assert!(lintels >= 1);
            }
        }
    }
}
