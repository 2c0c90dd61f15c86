//! Coarse walkability grid used both while furnishing (to reject placements
//! that would cut a room off) and by the tests (to re-check a written GLB).
//!
//! Cells are `CELL` metres; a cell is blocked when its centre lies within
//! `AGENT_R` of the xz bounding box of any triangle whose vertical extent
//! meets the agent's body (`BODY_LO..BODY_HI`). Using per-triangle boxes
//! means doorways (lintels are above the body) and table tops stay exact
//! while thin walls are still caught.

use super::layout::Rect;

pub const CELL: f32 = 0.1;
pub const AGENT_R: f32 = 0.2;
pub const BODY_LO: f32 = 0.1;
pub const BODY_HI: f32 = 1.5;

#[derive(Clone, Debug)]
pub struct NavGrid {
    x0: f32,
    z0: f32,
    nx: usize,
    nz: usize,
    /// Room index + 1 of the cell centre, 0 outside the house.
    room: Vec<u8>,
    blocked: Vec<bool>,
    n_rooms: usize,
}

impl NavGrid {
    pub fn new(rooms: &[Rect]) -> Self {
        let x0 = rooms.iter().map(|r| r.x0).fold(f32::INFINITY, f32::min);
        let z0 = rooms.iter().map(|r| r.z0).fold(f32::INFINITY, f32::min);
        let x1 = rooms.iter().map(|r| r.x1).fold(f32::NEG_INFINITY, f32::max);
        let z1 = rooms.iter().map(|r| r.z1).fold(f32::NEG_INFINITY, f32::max);
        let nx = ((x1 - x0) / CELL).ceil() as usize;
        let nz = ((z1 - z0) / CELL).ceil() as usize;
        let mut room = vec![0u8; nx * nz];
        for j in 0..nz {
            for i in 0..nx {
                let (cx, cz) = (x0 + (i as f32 + 0.5) * CELL, z0 + (j as f32 + 0.5) * CELL);
                if let Some(r) = rooms.iter().position(|r| r.contains_point(cx, cz)) {
                    room[j * nx + i] = r as u8 + 1;
                }
            }
        }
        NavGrid {
            x0,
            z0,
            nx,
            nz,
            room,
            blocked: vec![false; nx * nz],
            n_rooms: rooms.len(),
        }
    }

    /// Blocks the cells whose centres fall in `r` grown by the agent radius.
    pub fn block_rect(&mut self, r: &Rect) {
        let r = r.expand(AGENT_R);
        let lo = |v: f32, o: f32| ((v - o) / CELL - 0.5).ceil().max(0.0) as usize;
        let hi = |v: f32, o: f32, n: usize| (((v - o) / CELL - 0.5).floor()).min(n as f32 - 1.0);
        let (i1, j1) = (hi(r.x1, self.x0, self.nx), hi(r.z1, self.z0, self.nz));
        if i1 < 0.0 || j1 < 0.0 {
            return;
        }
        for j in lo(r.z0, self.z0)..=j1 as usize {
            for i in lo(r.x0, self.x0)..=i1 as usize {
                self.blocked[j * self.nx + i] = true;
            }
        }
    }

    /// Blocks around every triangle of an indexed mesh that reaches body height.
    pub fn block_triangles(&mut self, positions: &[[f32; 3]], indices: &[u32]) {
        for t in indices.chunks(3) {
            let p = [0, 1, 2].map(|k| positions[t[k] as usize]);
            let (ylo, yhi) = (
                p[0][1].min(p[1][1]).min(p[2][1]),
                p[0][1].max(p[1][1]).max(p[2][1]),
            );
            if yhi < BODY_LO || ylo > BODY_HI {
                continue;
            }
            let r = Rect::new(
                p[0][0].min(p[1][0]).min(p[2][0]),
                p[0][2].min(p[1][2]).min(p[2][2]),
                p[0][0].max(p[1][0]).max(p[2][0]),
                p[0][2].max(p[1][2]).max(p[2][2]),
            );
            self.block_rect(&r);
        }
    }

    /// Free cells per room, and whether all free cells form one 4-connected component.
    pub fn analyse(&self) -> (Vec<usize>, bool) {
        let free = |k: usize| self.room[k] != 0 && !self.blocked[k];
        let mut per_room = vec![0usize; self.n_rooms];
        let mut total = 0;
        let mut start = None;
        for k in 0..self.room.len() {
            if free(k) {
                per_room[self.room[k] as usize - 1] += 1;
                total += 1;
                start.get_or_insert(k);
            }
        }
        let Some(start) = start else {
            return (per_room, false);
        };
        let mut seen = vec![false; self.room.len()];
        let mut stack = vec![start];
        seen[start] = true;
        let mut reached = 0;
        while let Some(k) = stack.pop() {
            reached += 1;
            let (i, j) = (k % self.nx, k / self.nx);
            let mut visit = |n: usize| {
                if !seen[n] && free(n) {
                    seen[n] = true;
                    stack.push(n);
                }
            };
            if i > 0 {
                visit(k - 1);
            }
            if i + 1 < self.nx {
                visit(k + 1);
            }
            if j > 0 {
                visit(k - self.nx);
            }
            if j + 1 < self.nz {
                visit(k + self.nx);
            }
        }
        (per_room, reached == total)
    }

    /// Cells whose centre lies in room `r`.
    pub fn room_cells(&self, r: usize) -> usize {
        self.room.iter().filter(|&&v| v as usize == r + 1).count()
    }

    /// True when the free space is one component and every room keeps at
    /// least `min_frac` of its cells free.
    pub fn ok(&self, min_frac: f32) -> bool {
        let (per_room, connected) = self.analyse();
        connected
            && per_room
                .iter()
                .enumerate()
                .all(|(r, &n)| n > 0 && n as f32 >= min_frac * self.room_cells(r) as f32)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_wall_without_a_gap_splits_the_house() {
        let rooms = [Rect::new(0.0, 0.0, 3.0, 3.0), Rect::new(3.0, 0.0, 6.0, 3.0)];
        let mut g = NavGrid::new(&rooms);
        assert!(g.ok(0.5));
        let mut wall = g.clone();
        wall.block_rect(&Rect::new(2.95, 0.0, 3.05, 3.0));
        assert!(!wall.analyse().1);
        // A 1 m doorway leaves 0.6 m after dilation: still connected.
        g.block_rect(&Rect::new(2.95, 0.0, 3.05, 1.0));
        g.block_rect(&Rect::new(2.95, 2.0, 3.05, 3.0));
        let (per_room, connected) = g.analyse();
        assert!(connected && per_room.iter().all(|&n| n > 0));
    }

    #[test]
    fn triangles_above_the_body_do_not_block() {
        let rooms = [Rect::new(0.0, 0.0, 2.0, 2.0)];
        let mut g = NavGrid::new(&rooms);
        let lintel = [[0.0, 2.1, 0.0], [2.0, 2.1, 0.0], [2.0, 2.7, 2.0]];
        g.block_triangles(&lintel, &[0, 1, 2]);
        assert_eq!(g.analyse().0, vec![400]);
    }
}
