//! Where the grid lies: its origin, cell size and extent, and the cell ↔
//! world conversions that the grid, its rasteriser and its distance fields
//! all use (cell (i, j) spans x in [ox + i·cell, ox + (i+1)·cell), z
//! likewise with j; its flat index is `j * width + i`).

/// Grid placement, shared (copied) by the grid and its distance fields.
#[derive(Clone, Copy, Debug, PartialEq)]
pub(super) struct Geom {
    pub ox: f32,
    pub oz: f32,
    pub cell: f32,
    pub width: usize,
    pub height: usize,
}

impl Geom {
    /// (i, j) of the cell holding (x, z), if it is on the grid.
    #[inline]
    pub fn ij_of(&self, x: f32, z: f32) -> Option<(usize, usize)> {
        let fi = ((x - self.ox) / self.cell).floor();
        let fj = ((z - self.oz) / self.cell).floor();
        // NaN fails both comparisons, so it lands in None too.
        if fi >= 0.0 && fj >= 0.0 && fi < self.width as f32 && fj < self.height as f32 {
            Some((fi as usize, fj as usize))
        } else {
            None
        }
    }

    #[inline]
    pub fn cell_of(&self, x: f32, z: f32) -> Option<usize> {
        self.ij_of(x, z).map(|(i, j)| j * self.width + i)
    }

    #[inline]
    pub fn center_ij(&self, i: usize, j: usize) -> (f32, f32) {
        (
            self.ox + (i as f32 + 0.5) * self.cell,
            self.oz + (j as f32 + 0.5) * self.cell,
        )
    }

    #[inline]
    pub fn center(&self, idx: usize) -> (f32, f32) {
        self.center_ij(idx % self.width, idx / self.width)
    }

    pub fn len(&self) -> usize {
        self.width * self.height
    }
}
