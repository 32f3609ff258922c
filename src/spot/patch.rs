//! A local copy of the packing around one batch of a spot's steps (the steps between two
//! relaxations): gathered from the cells once, moved step by step and relaxed there, then
//! written back and re-filed once. Moving the particles in the global cells instead re-filed
//! every particle at every step (~60 a step), and gathered the relaxation's region anew.
//!
//! The patch holds whole cells: every cell that meets the ball of `reach` around any of the
//! batch's steps (`reach` = the spot's radius plus how far a particle may move during the
//! batch), and the ball the relaxation reads. A step moves the patch's particles strictly
//! within the spot's radius of its centre, looking only at the cells of its own ball, so
//! each step sees exactly the particles it would see in the global cells.

use crate::cells::{CellGrid, CellMembers};
use crate::geometry::Container;

/// The spot moved the particle in this batch.
pub const MOVED: u8 = 1;
/// The relaxation moved it.
pub const RELAXED: u8 = 2;
/// It left through the orifice during the batch's steps (its coordinates are then `FAR`).
pub const GONE: u8 = 4;

/// Where a particle that has left is parked: no step or relaxation reaches it.
const FAR: f64 = 1e30;

#[derive(Clone, Debug, Default)]
pub struct Patch {
    /// The particles, cell by cell, in the order the cells were added, and each cell's order.
    pub idx: Vec<u32>,
    /// Their positions (zero-padded in 2D).
    pub x: Vec<[f64; 3]>,
    pub flags: Vec<u8>,
    /// Local indices of the particles that left during the steps, in the order they left.
    pub left: Vec<u32>,
    /// Global cell -> its local range, valid where `added[cell] == stamp`.
    added: Vec<u32>,
    range: Vec<(u32, u32)>,
    stamp: u32,
    /// Scratch: a step's hits.
    hits: Vec<u32>,
}

impl Patch {
    /// Empty the patch for a grid of `n_cells` cells.
    pub fn begin(&mut self, n_cells: usize) {
        self.idx.clear();
        self.x.clear();
        self.flags.clear();
        self.left.clear();
        if self.added.len() != n_cells || self.stamp == u32::MAX {
            self.added.clear();
            self.added.resize(n_cells, 0);
            self.range.resize(n_cells, (0, 0));
            self.stamp = 0;
        }
        self.stamp += 1;
    }

    /// Add every cell meeting the ball (`centre`, `radius`) that is not in yet, whole.
    pub fn add_ball(&mut self, cells: &CellMembers, centre: &[f64], radius: f64) {
        cells.grid.for_each_cell_in_ball(centre, radius, |c| {
            if self.added[c] != self.stamp {
                self.added[c] = self.stamp;
                let (ids, xs) = cells.cell(c);
                let start = self.idx.len() as u32;
                self.idx.extend_from_slice(ids);
                self.x.extend_from_slice(xs);
                self.range[c] = (start, start + ids.len() as u32);
            }
        });
        self.flags.resize(self.idx.len(), 0);
    }

    /// One spot step: move every particle strictly within `radius` of `centre` by `step`,
    /// confined by the walls and the floor; one that drops below the floor (over the orifice)
    /// leaves. Looks in the cells of the ball (`centre`, `reach`), which must have been added
    /// (`reach` at least `radius` plus how far any particle has moved in the patch).
    /// Returns how many particles it moved.
    pub fn displace(&mut self, grid: &CellGrid, container: &Container, centre: &[f64; 3], reach: f64, radius: f64,
                    step: &[f64; 3]) -> usize {
        let dim = grid.dim;
        let r2max = radius * radius;
        // find the hits branch-free first (a spot step's ~430 candidates for ~60 hits made the
        // test a mispredicted branch in every seventh), then move them
        let mut hits = std::mem::take(&mut self.hits);
        hits.clear();
        grid.for_each_cell_in_ball(&centre[..dim], reach, |c| {
            debug_assert_eq!(self.added[c], self.stamp, "a step's cell is not in the patch");
            let (a, b) = self.range[c];
            let mut n = hits.len();
            hits.resize(n + (b - a) as usize, 0);
            for (i, x) in (a..b).zip(&self.x[a as usize..b as usize]) {
                // 2D pads with zeros on both sides: the same r² as two terms
                let r2 = (x[0] - centre[0]).powi(2) + (x[1] - centre[1]).powi(2) + (x[2] - centre[2]).powi(2);
                hits[n] = i;
                n += (r2 < r2max) as usize;
            }
            hits.truncate(n);
        });
        for &i in &hits {
            let x = &mut self.x[i as usize];
            for a in 0..dim {
                x[a] -= step[a];
            }
            container.confine(&mut x[..dim], 0.5);
            self.flags[i as usize] |= MOVED;
            if x[dim - 1] < 0.0 {
                *x = [FAR; 3];
                self.flags[i as usize] |= GONE;
                self.left.push(i);
            }
        }
        let n = hits.len();
        self.hits = hits;
        n
    }

    /// Write the particles that moved back into `pos` (`dim` per particle) and re-file them;
    /// the relaxed ones are confined first, and leave if the relaxation pushed them below the
    /// floor. Those that left are taken out of the cells and appended to `departed`, in the
    /// order they left (during the steps, then during the relaxation).
    pub fn write_back(&mut self, pos: &mut [f64], cells: &mut CellMembers, container: &Container,
                      departed: &mut Vec<u32>) {
        let dim = cells.grid.dim;
        for &i in &self.left {
            let q = self.idx[i as usize];
            cells.remove(q);
            departed.push(q);
        }
        for (i, (&q, x)) in self.idx.iter().zip(&mut self.x).enumerate() {
            let f = self.flags[i];
            if f & (MOVED | RELAXED) == 0 || f & GONE != 0 {
                continue;
            }
            if f & RELAXED != 0 {
                container.confine(&mut x[..dim], 0.5);
            }
            let p = q as usize;
            pos[p * dim..(p + 1) * dim].copy_from_slice(&x[..dim]);
            if x[dim - 1] < 0.0 {
                cells.remove(q);
                departed.push(q);
            } else {
                cells.update(q, &x[..dim]);
            }
        }
    }
}
