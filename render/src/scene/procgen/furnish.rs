//! Furnishing a floor plan: furniture against walls or free-standing, the
//! five floor-standing targets, and the seven small targets on table and
//! shelf tops.
//!
//! Every floor placement is checked three ways before it is kept: it lies
//! inside its room, clear of the zones in front of doorways and of other
//! objects, and the walkability grid (walls + everything placed so far +
//! this candidate) still has one connected free space with room to move in
//! every room. Small objects only need a free patch on their surface.

use super::grid::NavGrid;
use super::layout::{Layout, Rect, HALF_T};
use super::objects::{self, Mat, Proto};
use super::shapes::{rot_quarter, Mesh};
use anyhow::{bail, Result};
use glam::Vec3;
use rand::seq::SliceRandom;
use rand::Rng;
use rand_chacha::ChaCha8Rng;

/// An object in world space, ready to become one glTF node.
#[derive(Clone, Debug)]
pub struct Placed {
    pub category: &'static str,
    pub parts: Vec<(Mat, Mesh)>,
}

/// Fraction of each room's cells that must stay walkable while furnishing.
const MIN_FREE: f32 = 0.3;
/// Clear depth in front of a doorway (each side) and extra width beside it.
const DOOR_CLEAR: f32 = 0.85;
const DOOR_SIDE: f32 = 0.2;
/// Gap kept between floor objects, and from furniture to walls.
const GAP: f32 = 0.05;
const WALL_GAP: f32 = 0.02;

#[derive(Clone, Copy, Debug, PartialEq)]
enum Mode {
    /// Back against a random wall.
    Wall,
    /// Against a wall, pushed into a corner.
    Corner,
    /// Anywhere in the room, any quarter turn.
    Free,
    /// Facing a table in the room (falls back to `Free`).
    AtTable,
}

#[derive(Clone, Copy, Debug, PartialEq)]
enum Kind {
    Bed,
    Sofa,
    Shelf,
    Table,
    Chair,
}

impl Kind {
    fn build(self, rng: &mut ChaCha8Rng) -> Proto {
        match self {
            Kind::Bed => objects::bed(rng),
            Kind::Sofa => objects::sofa(rng),
            Kind::Shelf => objects::shelf(rng),
            Kind::Table => objects::table(rng),
            Kind::Chair => objects::chair(rng),
        }
    }
    fn mode(self, rng: &mut ChaCha8Rng) -> Mode {
        match self {
            Kind::Bed | Kind::Sofa | Kind::Shelf => Mode::Wall,
            Kind::Table if rng.random_bool(0.3) => Mode::Wall,
            Kind::Table => Mode::Free,
            Kind::Chair => Mode::AtTable,
        }
    }
}

/// A surface (table top, shelf board) in world space.
struct Slot {
    rect: Rect,
    y: f32,
    clearance: f32,
    k: u8,
    used: Vec<Rect>,
}

struct Furnisher<'a> {
    layout: &'a Layout,
    rng: &'a mut ChaCha8Rng,
    grid: NavGrid,
    /// Floor footprints with their room and category.
    items: Vec<(Rect, usize, &'static str)>,
    keepouts: Vec<Rect>,
    slots: Vec<Slot>,
    placed: Vec<Placed>,
    tris: usize,
    budget: usize,
}

fn uniform(rng: &mut ChaCha8Rng, lo: f32, hi: f32) -> Option<f32> {
    if hi < lo {
        None
    } else if hi - lo < 1e-4 {
        Some(lo)
    } else {
        Some(rng.random_range(lo..hi))
    }
}

fn footprint(p: &Proto, k: u8) -> (f32, f32) {
    if k & 1 == 0 {
        (p.size.x, p.size.z)
    } else {
        (p.size.z, p.size.x)
    }
}

impl Furnisher<'_> {
    /// A candidate (quarter turns, centre x, centre z) for `mode`, or None.
    fn candidate(&mut self, room: usize, p: &Proto, mode: Mode) -> Option<(u8, f32, f32)> {
        let inner = self.layout.rooms[room].expand(-(HALF_T + WALL_GAP));
        match mode {
            Mode::Wall | Mode::Corner => {
                // side 0: z0 wall (front +z), 1: z1 wall, 2: x0 wall, 3: x1 wall.
                let side = self.rng.random_range(0..4);
                let k = [0u8, 2, 1, 3][side];
                let (fw, fd) = footprint(p, k);
                let along = |rng: &mut ChaCha8Rng, lo: f32, hi: f32| {
                    if mode == Mode::Corner {
                        if hi < lo {
                            None
                        } else if rng.random_bool(0.5) {
                            Some(lo)
                        } else {
                            Some(hi)
                        }
                    } else {
                        uniform(rng, lo, hi)
                    }
                };
                match side {
                    0 | 1 => {
                        let cx = along(self.rng, inner.x0 + fw / 2.0, inner.x1 - fw / 2.0)?;
                        let cz = if side == 0 {
                            inner.z0 + fd / 2.0
                        } else {
                            inner.z1 - fd / 2.0
                        };
                        Some((k, cx, cz))
                    }
                    _ => {
                        let cz = along(self.rng, inner.z0 + fd / 2.0, inner.z1 - fd / 2.0)?;
                        let cx = if side == 2 {
                            inner.x0 + fw / 2.0
                        } else {
                            inner.x1 - fw / 2.0
                        };
                        Some((k, cx, cz))
                    }
                }
            }
            Mode::AtTable => {
                let tables: Vec<Rect> = self
                    .items
                    .iter()
                    .filter(|(_, r, c)| *r == room && *c == "Table")
                    .map(|(t, _, _)| *t)
                    .collect();
                if tables.is_empty() {
                    return self.candidate(room, p, Mode::Free);
                }
                let t = tables[self.rng.random_range(0..tables.len())];
                let side = self.rng.random_range(0..4);
                // The chair's front (+z local) faces the table.
                let k = [0u8, 2, 1, 3][side];
                let (fw, fd) = footprint(p, k);
                let g = GAP + 0.03;
                match side {
                    0 | 1 => {
                        let cx = uniform(self.rng, t.x0 + fw / 2.0, t.x1 - fw / 2.0)?;
                        let cz = if side == 0 {
                            t.z0 - g - fd / 2.0
                        } else {
                            t.z1 + g + fd / 2.0
                        };
                        Some((k, cx, cz))
                    }
                    _ => {
                        let cz = uniform(self.rng, t.z0 + fd / 2.0, t.z1 - fd / 2.0)?;
                        let cx = if side == 2 {
                            t.x0 - g - fw / 2.0
                        } else {
                            t.x1 + g + fw / 2.0
                        };
                        Some((k, cx, cz))
                    }
                }
            }
            Mode::Free => {
                let k = self.rng.random_range(0..4u8);
                let (fw, fd) = footprint(p, k);
                let cx = uniform(self.rng, inner.x0 + fw / 2.0, inner.x1 - fw / 2.0)?;
                let cz = uniform(self.rng, inner.z0 + fd / 2.0, inner.z1 - fd / 2.0)?;
                Some((k, cx, cz))
            }
        }
    }

    /// Tries up to `tries` candidates; keeps and returns true on the first that fits.
    fn place_floor(&mut self, room: usize, p: &Proto, mode: Mode, tries: usize) -> bool {
        let inner = self.layout.rooms[room].expand(-(HALF_T + WALL_GAP));
        for _ in 0..tries {
            let Some((k, cx, cz)) = self.candidate(room, p, mode) else {
                continue;
            };
            let (fw, fd) = footprint(p, k);
            let rect = Rect::new(cx - fw / 2.0, cz - fd / 2.0, cx + fw / 2.0, cz + fd / 2.0);
            if !inner.contains(&rect)
                || self.keepouts.iter().any(|o| o.overlaps(&rect))
                || self
                    .items
                    .iter()
                    .any(|(o, _, _)| o.expand(GAP).overlaps(&rect))
            {
                continue;
            }
            let t = Vec3::new(cx, 0.0, cz);
            let parts: Vec<(Mat, Mesh)> = p
                .parts
                .iter()
                .map(|(m, mesh)| (*m, mesh.placed(k, t)))
                .collect();
            let mut grid = self.grid.clone();
            for (_, mesh) in &parts {
                grid.block_triangles(&mesh.positions, &mesh.indices);
            }
            if !grid.ok(MIN_FREE) {
                continue;
            }
            self.grid = grid;
            for s in &p.surfaces {
                let a = rot_quarter(Vec3::new(s.x0, 0.0, s.z0), k) + t;
                let b = rot_quarter(Vec3::new(s.x1, 0.0, s.z1), k) + t;
                let rect = Rect::new(a.x.min(b.x), a.z.min(b.z), a.x.max(b.x), a.z.max(b.z));
                self.slots.push(Slot {
                    rect,
                    y: s.y,
                    clearance: s.clearance,
                    k,
                    used: Vec::new(),
                });
            }
            self.items.push((rect, room, p.category));
            self.tris += p.tri_count();
            self.placed.push(Placed {
                category: p.category,
                parts,
            });
            return true;
        }
        false
    }

    /// Puts `p` on a random table top or shelf board with room for it.
    fn place_on_surface(&mut self, p: &Proto) -> bool {
        let mut order: Vec<usize> = (0..self.slots.len()).collect();
        order.shuffle(self.rng);
        for s in order {
            if p.size.y > self.slots[s].clearance {
                continue;
            }
            let k = self.slots[s].k;
            let (fw, fd) = footprint(p, k);
            for _ in 0..12 {
                let slot = &self.slots[s];
                let r = slot.rect;
                let (Some(cx), Some(cz)) = (
                    uniform(self.rng, r.x0 + fw / 2.0, r.x1 - fw / 2.0),
                    uniform(self.rng, r.z0 + fd / 2.0, r.z1 - fd / 2.0),
                ) else {
                    break;
                };
                let rect = Rect::new(cx - fw / 2.0, cz - fd / 2.0, cx + fw / 2.0, cz + fd / 2.0);
                if slot.used.iter().any(|o| o.expand(0.02).overlaps(&rect)) {
                    continue;
                }
                let t = Vec3::new(cx, slot.y, cz);
                let parts = p
                    .parts
                    .iter()
                    .map(|(m, mesh)| (*m, mesh.placed(k, t)))
                    .collect();
                self.slots[s].used.push(rect);
                self.tris += p.tri_count();
                self.placed.push(Placed {
                    category: p.category,
                    parts,
                });
                return true;
            }
        }
        false
    }

    fn fits_budget(&self, p: &Proto) -> bool {
        self.tris + p.tri_count() <= self.budget
    }

    /// Rooms in a random rotation starting anywhere (for "try here, then elsewhere").
    fn room_order(&mut self) -> Vec<usize> {
        let n = self.layout.rooms.len();
        let s = self.rng.random_range(0..n);
        (0..n).map(|i| (s + i) % n).collect()
    }

    fn count(&self, category: &str) -> usize {
        self.items.iter().filter(|(_, _, c)| *c == category).count()
    }
}

/// Furnishes `layout`. `grid` must already hold the walls; `budget` is the
/// triangle allowance for everything placed here. Fails (so the caller can
/// retry with fresh randomness) when a required object does not fit.
pub fn furnish(
    layout: &Layout,
    rng: &mut ChaCha8Rng,
    grid: NavGrid,
    budget: usize,
) -> Result<Vec<Placed>> {
    let mut keepouts = Vec::new();
    for d in &layout.doors {
        let (a, b) = (
            d.c - d.width / 2.0 - DOOR_SIDE,
            d.c + d.width / 2.0 + DOOR_SIDE,
        );
        let (l0, l1) = (d.line - DOOR_CLEAR, d.line + DOOR_CLEAR);
        keepouts.push(if d.along_x {
            Rect::new(a, l0, b, l1)
        } else {
            Rect::new(l0, a, l1, b)
        });
    }
    let mut f = Furnisher {
        layout,
        rng,
        grid,
        items: Vec::new(),
        keepouts,
        slots: Vec::new(),
        placed: Vec::new(),
        tris: 0,
        budget,
    };
    let n = layout.rooms.len();

    // 1. Big furniture: one main piece per room, then a few more.
    let mut plans: Vec<Vec<Kind>> = Vec::new();
    for r in 0..n {
        let area = layout.rooms[r].area();
        let cap = if area < 14.0 {
            3
        } else if area < 22.0 {
            4
        } else {
            5
        };
        let count = f.rng.random_range(2..=5usize).min(cap);
        let mut plan = vec![[Kind::Bed, Kind::Sofa, Kind::Table][f.rng.random_range(0..3)]];
        while plan.len() < count {
            let k = [
                Kind::Shelf,
                Kind::Chair,
                Kind::Table,
                Kind::Chair,
                Kind::Sofa,
            ][f.rng.random_range(0..5)];
            if !(k == Kind::Sofa && plan.contains(&Kind::Sofa)) {
                plan.push(k);
            }
        }
        plans.push(plan);
    }
    let rank = |k: &Kind| {
        [Kind::Bed, Kind::Sofa, Kind::Shelf, Kind::Table, Kind::Chair]
            .iter()
            .position(|x| x == k)
    };
    for plan in &mut plans {
        plan.sort_by_key(rank);
    }
    for (r, plan) in plans.iter().enumerate() {
        for &k in plan.iter().filter(|&&k| k != Kind::Chair) {
            let p = k.build(f.rng);
            let mode = k.mode(f.rng);
            if f.fits_budget(&p) {
                f.place_floor(r, &p, mode, 40);
            }
        }
    }
    // Small targets need at least one table and one shelf somewhere.
    for (k, cat) in [(Kind::Table, "Table"), (Kind::Shelf, "Shelf")] {
        if f.count(cat) == 0 {
            let p = k.build(f.rng);
            let ok = f
                .room_order()
                .into_iter()
                .any(|r| f.place_floor(r, &p, Mode::Wall, 60));
            if !ok {
                bail!("no room for a {cat}");
            }
        }
    }

    // 2. Floor-standing targets, before chairs take the space.
    for cat in [
        "Television",
        "GarbageCan",
        "HousePlant",
        "BasketBall",
        "BaseballBat",
    ] {
        let p = objects::target(cat, f.rng);
        let mode = match cat {
            "Television" | "BaseballBat" => Mode::Wall,
            "BasketBall" => Mode::Free,
            _ => Mode::Corner,
        };
        let ok = f
            .room_order()
            .into_iter()
            .any(|r| f.place_floor(r, &p, mode, 40));
        if !ok {
            bail!("no room for a {cat}");
        }
    }

    // 3. Chairs from the plans, then top up rooms with fewer than 2 pieces.
    for (r, plan) in plans.iter().enumerate() {
        for _ in plan.iter().filter(|&&k| k == Kind::Chair) {
            let p = objects::chair(f.rng);
            if f.fits_budget(&p) {
                f.place_floor(r, &p, Mode::AtTable, 30);
            }
        }
    }
    const FURNITURE: [&str; 5] = ["Bed", "Sofa", "Shelf", "Table", "Chair"];
    for r in 0..n {
        for _ in 0..3 {
            let have = f
                .items
                .iter()
                .filter(|(_, ir, c)| *ir == r && FURNITURE.contains(c))
                .count();
            let p = objects::chair(f.rng);
            if have >= 2 || !f.fits_budget(&p) {
                break;
            }
            f.place_floor(r, &p, Mode::Free, 30);
        }
    }

    // 4. Small targets on surfaces; then a few extra instances if the budget allows.
    for cat in objects::TARGETS.iter().filter(|c| objects::is_small(c)) {
        let p = objects::target(cat, f.rng);
        if !f.place_on_surface(&p) {
            bail!("no surface for a {cat}");
        }
    }
    let small: Vec<&'static str> = objects::TARGETS
        .iter()
        .copied()
        .filter(|c| objects::is_small(c))
        .collect();
    for _ in 0..f.rng.random_range(2..=6) {
        let p = objects::target(small[f.rng.random_range(0..small.len())], f.rng);
        if f.fits_budget(&p) {
            f.place_on_surface(&p);
        }
    }
    for _ in 0..f.rng.random_range(0..=2) {
        let cat = ["HousePlant", "GarbageCan", "BasketBall"][f.rng.random_range(0..3)];
        let p = objects::target(cat, f.rng);
        let r = f.rng.random_range(0..n);
        if f.fits_budget(&p) {
            f.place_floor(r, &p, Mode::Corner, 20);
        }
    }
    if f.tris > f.budget {
        bail!("over the triangle budget ({} > {})", f.tris, f.budget);
    }
    Ok(f.placed)
}
