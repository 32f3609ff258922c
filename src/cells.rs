//! Uniform cell grids for neighbour search, shared by the spot model and DEM.
//!
//! `CellGrid` is the geometry: which cell a point is in and which cells a ball touches.
//! `CellMembers` keeps per-cell member lists that follow particles as they move one at a time
//! (the packing generator and DEM's pour). DEM builds its own cell-sorted arrays on top of
//! `CellGrid`, and the spot model its slots (`crate::spot::store`).

/// Square (2D) or cubic (3D) cells over an axis-aligned box. Points outside the box are
/// clamped into the boundary cells, so every point has a cell.
#[derive(Clone, Debug)]
pub struct CellGrid {
    pub dim: usize,
    pub lo: [f64; 3],
    pub size: f64,
    /// `1 / size`: a multiply where a division would cost a spot step's every move ~3 times
    inv: f64,
    pub n: [usize; 3],
}

impl CellGrid {
    /// Cells at least `min_size` wide covering `lo..hi` (one entry per axis).
    pub fn new(lo: &[f64], hi: &[f64], min_size: f64) -> Self {
        assert!(lo.len() == hi.len() && (2..=3).contains(&lo.len()) && min_size > 0.0);
        let dim = lo.len();
        let mut g = CellGrid { dim, lo: [0.0; 3], size: min_size, inv: 1.0 / min_size, n: [1; 3] };
        for a in 0..dim {
            g.lo[a] = lo[a];
            g.n[a] = (((hi[a] - lo[a]) / min_size).floor() as usize).max(1);
        }
        // One common side so that cells are cubes: the smallest allowed by every axis.
        g.size = (0..dim).map(|a| (hi[a] - lo[a]) / g.n[a] as f64).fold(min_size, f64::max);
        g.inv = 1.0 / g.size;
        g
    }

    pub fn n_cells(&self) -> usize {
        self.n[0] * self.n[1] * self.n[2]
    }

    #[inline]
    fn axis(&self, a: usize, x: f64) -> usize {
        // truncation is floor here (k > 0), without the libm call floor() costs
        let k = (x - self.lo[a]) * self.inv;
        if k <= 0.0 { 0 } else { (k as usize).min(self.n[a] - 1) }
    }

    /// [`CellGrid::cell_of`] with the dimension a constant (`D` = `self.dim`; the loop unrolls).
    #[inline(always)]
    pub fn cell_of_in<const D: usize>(&self, p: &[f64; 3]) -> usize {
        debug_assert_eq!(D, self.dim);
        let mut idx = 0;
        for a in (0..D).rev() {
            idx = idx * self.n[a] + self.axis(a, p[a]);
        }
        idx
    }

    /// Index of the cell holding point `p` (clamped into the grid).
    #[inline]
    pub fn cell_of(&self, p: &[f64]) -> usize {
        let mut idx = 0;
        for a in (0..self.dim).rev() {
            idx = idx * self.n[a] + self.axis(a, p[a]);
        }
        idx
    }

    /// The first and last cell index along each axis of the bounding box of the ball
    /// (p, radius) (0 on the axes beyond `dim`).
    #[inline]
    fn box_of(&self, p: &[f64], radius: f64) -> ([usize; 3], [usize; 3]) {
        let mut lo = [0usize; 3];
        let mut hi = [0usize; 3];
        for a in 0..self.dim {
            lo[a] = self.axis(a, p[a] - radius);
            hi[a] = self.axis(a, p[a] + radius);
        }
        (lo, hi)
    }

    /// Call `f` with every cell that intersects the bounding box of the ball (p, radius).
    #[inline]
    pub fn for_each_cell_near(&self, p: &[f64], radius: f64, mut f: impl FnMut(usize)) {
        let (lo, hi) = self.box_of(p, radius);
        for k in lo[2]..=hi[2] {
            for j in lo[1]..=hi[1] {
                for i in lo[0]..=hi[0] {
                    f(i + self.n[0] * (j + self.n[1] * k));
                }
            }
        }
    }

    /// Call `f` with every cell that intersects the ball (p, radius), in the order of
    /// [`CellGrid::for_each_cell_near`] (a ball's bounding box holds ~1.4 times the cells the
    /// ball meets). The boundary cells reach out to infinity: they hold the points clamped
    /// into them.
    #[inline]
    pub fn for_each_cell_in_ball(&self, p: &[f64], radius: f64, mut f: impl FnMut(usize)) {
        let (lo, hi) = self.box_of(p, radius);
        // squared distance from p to the slab of cell k along axis a
        let gap2 = |a: usize, k: usize| -> f64 {
            if a >= self.dim {
                return 0.0;
            }
            let below = if k == 0 { 0.0 } else { self.lo[a] + k as f64 * self.size - p[a] };
            let above = if k + 1 == self.n[a] { 0.0 } else { p[a] - (self.lo[a] + (k + 1) as f64 * self.size) };
            let g = below.max(above).max(0.0);
            g * g
        };
        let r2 = radius * radius;
        for k in lo[2]..=hi[2] {
            let gz = gap2(2, k);
            if gz > r2 {
                continue;
            }
            for j in lo[1]..=hi[1] {
                let gyz = gz + gap2(1, j);
                if gyz > r2 {
                    continue;
                }
                for i in lo[0]..=hi[0] {
                    if gyz + gap2(0, i) <= r2 {
                        f(i + self.n[0] * (j + self.n[1] * k));
                    }
                }
            }
        }
    }
}

/// Per-cell lists of particle indices, updated one particle at a time, with a copy of each
/// member's position beside it: a search reads the cells' positions contiguously instead of
/// gathering them from the particle array (the spot step's scan, 2x).
#[derive(Clone, Debug)]
pub struct CellMembers {
    pub grid: CellGrid,
    members: Vec<Vec<u32>>,
    /// `coords[c][i]`: the position of `members[c][i]` as last filed (zero-padded in 2D)
    coords: Vec<Vec<[f64; 3]>>,
    /// particle -> (cell, position in that cell's list); cell = u32::MAX when not stored
    slot: Vec<(u32, u32)>,
}

const NONE: u32 = u32::MAX;

impl CellMembers {
    pub fn new(grid: CellGrid, n_particles: usize) -> Self {
        CellMembers { members: vec![Vec::new(); grid.n_cells()], coords: vec![Vec::new(); grid.n_cells()], grid,
                      slot: vec![(NONE, 0); n_particles] }
    }

    /// `pos` (2 or 3 coordinates) as three. Element by element: a copy of the slice becomes a
    /// call to memcpy whose small stores stall the wide load after it (a third of a spot step).
    #[inline]
    fn padded(pos: &[f64]) -> [f64; 3] {
        [pos[0], pos[1], if pos.len() > 2 { pos[2] } else { 0.0 }]
    }

    pub fn insert(&mut self, p: u32, pos: &[f64]) {
        debug_assert_eq!(self.slot[p as usize].0, NONE);
        let c = self.grid.cell_of(pos);
        self.slot[p as usize] = (c as u32, self.members[c].len() as u32);
        self.members[c].push(p);
        self.coords[c].push(Self::padded(pos));
    }

    pub fn remove(&mut self, p: u32) {
        let (c, i) = self.slot[p as usize];
        if c == NONE {
            return;
        }
        self.coords[c as usize].swap_remove(i as usize);
        let list = &mut self.members[c as usize];
        list.swap_remove(i as usize);
        if let Some(&moved) = list.get(i as usize) {
            self.slot[moved as usize].1 = i;
        }
        self.slot[p as usize] = (NONE, 0);
    }

    /// Re-file particle `p` after it moved to `pos` (cheap when it stays in its cell). Every
    /// move must come through here, for the cells' copy of the positions.
    #[inline]
    pub fn update(&mut self, p: u32, pos: &[f64]) {
        let c = self.grid.cell_of(pos) as u32;
        let (old, i) = self.slot[p as usize];
        if old != c {
            self.remove(p);
            self.insert(p, pos);
        } else {
            self.coords[c as usize][i as usize] = Self::padded(pos);
        }
    }

    /// Every stored particle, cell by cell, each cell's list in its order: refilling an empty
    /// `CellMembers` in this order ([`CellMembers::insert`]) gives back the same lists.
    pub fn members_in_order(&self) -> Vec<u32> {
        self.members.concat()
    }

    pub fn contains(&self, p: u32) -> bool {
        self.slot[p as usize].0 != NONE
    }

    /// The members (and their filed positions) of cell `c`.
    #[inline]
    pub fn cell(&self, c: usize) -> (&[u32], &[[f64; 3]]) {
        (&self.members[c], &self.coords[c])
    }

    /// Members of every cell in the bounding box of the ball (p, radius), with their filed
    /// positions; the caller checks distances.
    #[inline]
    pub fn for_each_candidate(&self, p: &[f64], radius: f64, mut f: impl FnMut(u32, &[f64; 3])) {
        self.grid.for_each_cell_near(p, radius, |c| {
            for (&q, x) in self.members[c].iter().zip(&self.coords[c]) {
                f(q, x);
            }
        });
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn cells_cover_the_box_and_clamp() {
        let g = CellGrid::new(&[-5.0, 0.0, 0.0], &[5.0, 4.0, 20.0], 2.6);
        assert_eq!(g.n, [3, 1, 7]);
        assert!(g.size >= 2.6);
        assert_eq!(g.cell_of(&[-100.0, -1.0, -1.0]), 0);
        assert_eq!(g.cell_of(&[100.0, 10.0, 100.0]), g.n_cells() - 1);
    }

    #[test]
    fn candidates_include_every_particle_within_radius() {
        // Brute force against the cell query on scattered points, 2D and 3D.
        for dim in [2usize, 3] {
            let lo = vec![-10.0; dim];
            let hi = vec![10.0; dim];
            let mut cm = CellMembers::new(CellGrid::new(&lo, &hi, 2.5), 500);
            let mut rng = crate::rng::Stream::new(dim as u64);
            let mut pts = Vec::new();
            for p in 0..500u32 {
                let x: Vec<f64> = (0..dim).map(|_| -10.0 + 20.0 * rng.uniform()).collect();
                cm.insert(p, &x);
                pts.push(x);
            }
            // Move half of them, then query.
            for p in (0..500).step_by(2) {
                for a in 0..dim {
                    pts[p][a] = (pts[p][a] + 3.3).min(9.9);
                }
                cm.update(p as u32, &pts[p]);
            }
            cm.remove(7);
            let centre = vec![1.0; dim];
            let r = 2.5;
            let mut found = Vec::new();
            cm.for_each_candidate(&centre, r, |q, x| {
                let d2: f64 = (0..dim).map(|a| (pts[q as usize][a] - centre[a]).powi(2)).sum();
                assert!((0..dim).all(|a| x[a] == pts[q as usize][a]), "the cells' copy of {q} is stale");
                if d2 < r * r {
                    found.push(q);
                }
            });
            found.sort();
            let want: Vec<u32> = (0..500u32)
                .filter(|&q| q != 7 && (0..dim).map(|a| (pts[q as usize][a] - centre[a]).powi(2)).sum::<f64>() < r * r)
                .collect();
            assert_eq!(found, want);
            assert!(!cm.contains(7));
            // the ball's cells alone (what a spot's step reads) hold the same, also for points clamped
            // into the boundary cells from outside the grid, and visit no more cells than the bounding box's
            let outside: Vec<f64> = (0..dim).map(|a| if a == 0 { 11.0 } else { 0.5 }).collect();
            cm.insert(7, &outside);
            pts[7] = outside;
            for centre in [vec![1.0; dim], (0..dim).map(|a| if a == 0 { 9.0 } else { 0.0 }).collect()] {
                let within = |q: u32| (0..dim).map(|a| (pts[q as usize][a] - centre[a]).powi(2)).sum::<f64>() < r * r;
                let mut found = Vec::new();
                cm.grid.for_each_cell_in_ball(&centre, r, |c| found.extend(cm.cell(c).0.iter().filter(|&&q| within(q))));
                found.sort();
                assert_eq!(found, (0..500u32).filter(|&q| within(q)).collect::<Vec<_>>());
                assert_eq!(found.contains(&7), centre[0] == 9.0, "the clamped point, from {centre:?}");
                let (mut in_ball, mut in_box) = (0, 0);
                cm.grid.for_each_cell_in_ball(&centre, r, |_| in_ball += 1);
                cm.grid.for_each_cell_near(&centre, r, |_| in_box += 1);
                assert!(in_ball <= in_box);
            }
        }
    }
}
