//! Elastic relaxation of a packing around a spot (docs/physics.md §7, after Rycroft, Bazant, Grest &
//! Landry 2006): after a spot step (or every `every`-th, around the middle of those steps'
//! path), the particles within `radius + reach` of the step's centre relax once. A wall or the
//! floor pushes a particle out by `strength` times its overlap with it, and every overlapping
//! pair pushes apart along its line of centres by `strength` times the overlap, shared between
//! the two (all of it on the one that relaxes when its neighbour lies outside the region and
//! stays put). The sweep is Gauss–Seidel, deterministic in the order below, and settles a pair
//! of relaxing particles from both sides (an isolated overlap keeps (1 − strength)² of itself);
//! a simultaneous (Jacobi) update overshoots where many contacts meet. Then the particles the
//! spot moved (since the last relaxation) get the pairs' net push on them taken back, so that
//! the block keeps the spot's mean motion and the particles around it give way. (Taking back
//! the net of the whole region instead compacts the packing wherever the region is lopsided:
//! at the free surface and the walls.)
//!
//! The sweep runs on a local copy: the region and the fixed particles around it (within one
//! diameter) are gathered once, sorted into a small grid of their own and read from there,
//! contiguous, instead of through the global cells (several times faster).

use crate::cells::CellMembers;
use crate::geometry::Container;

/// The relaxation's parameters (see the module's documentation).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Relax {
    /// Fraction of each overlap removed in one relaxation (Rycroft et al.: 0.8).
    pub strength: f64,
    /// How far beyond the spot's radius particles are relaxed (d).
    pub reach: f64,
    /// Relax after every `every`-th spot step, around all the steps since the last time
    /// (1: after each step).
    pub every: usize,
}

/// Extra reach of the neighbour search: particles move a little during the sweep while the
/// local grid stays as it was built.
const SLACK: f64 = 0.05;

#[derive(Clone, Copy, Debug, PartialEq)]
enum Role {
    /// Around the region: pushes, is not pushed.
    Fixed,
    Relaxes,
    /// Relaxes, and the spot moved it: keeps its mean motion.
    Block,
}

/// The relaxation of one spot model: its settings, and scratch space reused from one spot
/// step to the next.
#[derive(Clone, Debug)]
pub struct Relaxer {
    params: Relax,
    dim: usize,
    /// The spot's radius.
    radius: f64,
    container: Container,
    idx: Vec<u32>,
    x: Vec<[f64; 3]>,
    role: Vec<Role>,
    cell: Vec<u32>,
    shift: Vec<[f64; 3]>,
    start: Vec<u32>,
    order: Vec<u32>,
    relaxed: Vec<u32>,
    tmp_u32: Vec<u32>,
    tmp_role: Vec<Role>,
}

impl Relaxer {
    /// A relaxation for spots of `radius` in `dim` dimensions in `container`.
    pub fn new(params: Relax, dim: usize, radius: f64, container: Container) -> Self {
        Relaxer {
            params,
            dim,
            radius,
            container,
            idx: Vec::new(),
            x: Vec::new(),
            role: Vec::new(),
            cell: Vec::new(),
            shift: Vec::new(),
            start: Vec::new(),
            order: Vec::new(),
            relaxed: Vec::new(),
            tmp_u32: Vec::new(),
            tmp_role: Vec::new(),
        }
    }

    /// Relax around `centre` (`dim` coordinates), the particles within `radius + reach` of
    /// it, the block being those with `moved_in[p] == batch`: moves the relaxed
    /// particles in `pos` (flat, `dim` per particle) and returns their indices, for the caller
    /// to confine them and update its cells. `cells` must hold every particle present.
    pub fn relax(&mut self, pos: &mut [f64], cells: &CellMembers, centre: &[f64], moved_in: &[u32], batch: u32)
                 -> &[u32] {
        let (dim, relax) = (self.dim, self.params);
        let reach = self.radius + relax.reach;
        let halo = reach + 1.0 + SLACK;
        self.gather(pos, dim, cells, centre, reach, halo, moved_in, batch);
        let n_axis = ((2.0 * halo / (1.0 + SLACK)).floor() as usize).max(1);
        let size = 2.0 * halo / n_axis as f64;
        self.sort_into_cells(dim, centre, halo, n_axis, size);
        // the dimension as a constant: the coordinate loops unroll (a third of the time)
        if dim == 3 {
            self.sweep::<3>(n_axis, relax.strength);
        } else {
            self.sweep::<2>(n_axis, relax.strength);
        }
        self.keep_block_motion(dim);
        self.relaxed.clear();
        for (i, &q) in self.idx.iter().enumerate() {
            if self.role[i] != Role::Fixed {
                pos[q as usize * dim..(q as usize + 1) * dim].copy_from_slice(&self.x[i][..dim]);
                self.relaxed.push(q);
            }
        }
        &self.relaxed
    }

    #[allow(clippy::too_many_arguments)]
    fn gather(&mut self, pos: &[f64], dim: usize, cells: &CellMembers, centre: &[f64], reach: f64, halo: f64,
              moved_in: &[u32], batch: u32) {
        self.idx.clear();
        self.x.clear();
        self.role.clear();
        cells.for_each_candidate(centre, halo, |q| {
            let p = &pos[q as usize * dim..(q as usize + 1) * dim];
            let r2: f64 = (0..dim).map(|a| (p[a] - centre[a]).powi(2)).sum();
            if r2 < halo * halo {
                let mut x = [0.0; 3];
                x[..dim].copy_from_slice(p);
                self.idx.push(q);
                self.x.push(x);
                self.role.push(if r2 >= reach * reach {
                    Role::Fixed
                } else if moved_in[q as usize] == batch {
                    Role::Block
                } else {
                    Role::Relaxes
                });
            }
        });
    }

    /// Counting sort of the gathered particles into a local grid of `n_axis` cells a side.
    fn sort_into_cells(&mut self, dim: usize, centre: &[f64], halo: f64, n_axis: usize, size: f64) {
        let n_cells = n_axis.pow(dim as u32);
        self.cell.clear();
        for x in &self.x {
            let mut c = 0;
            for a in (0..dim).rev() {
                // gathered particles lie within the halo, so the offset is >= 0: truncation is floor
                let k = (((x[a] - (centre[a] - halo)) / size) as usize).min(n_axis - 1);
                c = c * n_axis + k;
            }
            self.cell.push(c as u32);
        }
        self.start.clear();
        self.start.resize(n_cells + 1, 0);
        for &c in &self.cell {
            self.start[c as usize + 1] += 1;
        }
        for c in 0..n_cells {
            self.start[c + 1] += self.start[c];
        }
        self.order.clear();
        self.order.resize(self.x.len(), 0);
        let mut fill = self.start.clone();
        for (i, &c) in self.cell.iter().enumerate() {
            self.order[fill[c as usize] as usize] = i as u32;
            fill[c as usize] += 1;
        }
        // permute everything into cell order, so that each cell's particles are contiguous
        fn permute<T: Copy>(v: &mut Vec<T>, order: &[u32], tmp: &mut Vec<T>) {
            tmp.clear();
            tmp.extend(order.iter().map(|&i| v[i as usize]));
            std::mem::swap(v, tmp);
        }
        permute(&mut self.idx, &self.order, &mut self.tmp_u32);
        permute(&mut self.cell, &self.order, &mut self.tmp_u32);
        permute(&mut self.x, &self.order, &mut self.shift);
        permute(&mut self.role, &self.order, &mut self.tmp_role);
    }

    fn sweep<const D: usize>(&mut self, n_axis: usize, k: f64) {
        let dim = D;
        let container = self.container.clone();
        let half = [container.half_width(), 0.5 * container.depth];
        self.shift.clear();
        self.shift.resize(self.x.len(), [0.0; 3]);
        for i in 0..self.x.len() {
            if self.role[i] == Role::Fixed {
                continue;
            }
            // walls and the floor (not over the orifice) first; the pairs settle around that
            let x = &mut self.x[i];
            for (a, &h) in half.iter().enumerate().take(dim - 1) {
                x[a] -= k * ((x[a] - (h - 0.5)).max(0.0) - (-(h - 0.5) - x[a]).max(0.0));
            }
            let y = if dim == 3 { x[1] } else { 0.0 };
            if x[dim - 1] < 0.5 && !container.over_orifice(x[0], y) {
                x[dim - 1] += k * (0.5 - x[dim - 1]);
            }
            let mut c = self.cell[i] as usize;
            let mut at = [0usize; 3];
            for v in at.iter_mut().take(dim) {
                *v = c % n_axis;
                c /= n_axis;
            }
            let span = |v: usize| v.saturating_sub(1)..=(v + 1).min(n_axis - 1);
            for kz in if dim == 3 { span(at[2]) } else { 0..=0 } {
                for ky in span(at[1]) {
                    let row = (kz * n_axis + ky) * n_axis;
                    let (lo, hi) = (row + at[0].saturating_sub(1), row + (at[0] + 1).min(n_axis - 1));
                    for j in self.start[lo] as usize..self.start[hi + 1] as usize {
                        if j != i {
                            self.settle_pair::<D>(i, j, k);
                        }
                    }
                }
            }
        }
    }

    #[inline]
    fn settle_pair<const D: usize>(&mut self, i: usize, j: usize, k: f64) {
        let dim = D;
        let mut sep = [0.0; 3];
        for a in 0..dim {
            sep[a] = self.x[i][a] - self.x[j][a];
        }
        let r2: f64 = sep[..dim].iter().map(|v| v * v).sum();
        if !(r2 < 1.0 && r2 > 0.0) {
            return;
        }
        let r = r2.sqrt();
        let both = self.role[j] != Role::Fixed;
        let f = k * (1.0 - r) / r * if both { 0.5 } else { 1.0 };
        for a in 0..dim {
            self.x[i][a] += f * sep[a];
            self.shift[i][a] += f * sep[a];
            if both {
                self.x[j][a] -= f * sep[a];
                self.shift[j][a] -= f * sep[a];
            }
        }
    }

    /// Take the pairs' net push on the block back from the block.
    fn keep_block_motion(&mut self, dim: usize) {
        let mut net = [0.0; 3];
        let mut n = 0usize;
        for (d, &role) in self.shift.iter().zip(&self.role) {
            if role == Role::Block {
                n += 1;
                for a in 0..dim {
                    net[a] += d[a];
                }
            }
        }
        if n == 0 {
            return;
        }
        for (x, &role) in self.x.iter_mut().zip(&self.role) {
            if role == Role::Block {
                for a in 0..dim {
                    x[a] -= net[a] / n as f64;
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::cells::CellGrid;
    use crate::geometry::{Container, OrificeShape};

    fn relax_once(pos: &mut [f64], centre: [f64; 3], radius: f64) -> Vec<u32> {
        let c = Container { width: 20.0, depth: 20.0, orifice_shape: OrificeShape::Circle, orifice_width: 2.0 };
        let mut cells = CellMembers::new(CellGrid::new(&[-10.0, -10.0, 0.0], &[10.0, 10.0, 20.0], 1.0), pos.len() / 3);
        for p in 0..pos.len() / 3 {
            cells.insert(p as u32, &pos[3 * p..3 * p + 3]);
        }
        // the block: what a spot step around `centre` would have moved
        let moved: Vec<u32> = pos.chunks(3)
            .map(|p| ((0..3).map(|a| (p[a] - centre[a]).powi(2)).sum::<f64>() < radius * radius) as u32)
            .collect();
        let mut r = Relaxer::new(Relax { strength: 0.8, reach: 1.0, every: 1 }, 3, radius, c);
        r.relax(pos, &cells, &centre, &moved, 1).to_vec()
    }

    #[test]
    fn a_pair_visited_from_both_sides_keeps_a_fifth_squared_of_its_overlap() {
        let mut pos = vec![-0.45, 0.0, 5.0, 0.45, 0.0, 5.0];
        let relaxed = relax_once(&mut pos, [0.0, 0.0, 5.0], 2.5);
        assert_eq!(relaxed.len(), 2);
        let gap = pos[3] - pos[0];
        assert!((gap - (1.0 - 0.1 * 0.2 * 0.2)).abs() < 1e-12, "{gap}");
        // symmetric, and the block (both) keeps its mean position
        assert!((pos[0] + pos[3]).abs() < 1e-12 && pos[2] == 5.0 && pos[5] == 5.0);
    }

    #[test]
    fn a_fixed_neighbour_and_the_floor_push_by_the_strength() {
        // particle 1 lies beyond radius + reach of the centre: it stays and pushes particle 0
        let mut pos = vec![0.0, 0.0, 5.0, 0.0, 0.0, 5.9, 5.0, 0.0, 0.3];
        let relaxed = relax_once(&mut pos, [0.0, 0.0, 2.0], 2.5);
        assert_eq!(relaxed, vec![0]);
        assert!((pos[2] - (5.0 - 0.8 * 0.1)).abs() < 1e-12 && pos[5] == 5.9);
        // over the solid floor (the orifice is at the centre): out by 0.8 of its overlap
        let mut low = vec![5.0, 0.0, 0.3];
        relax_once(&mut low, [5.0, 0.0, 1.0], 2.5);
        assert!((low[2] - (0.3 + 0.8 * 0.2)).abs() < 1e-12);
        // over the orifice the floor does not push
        let mut hole = vec![0.0, 0.0, 0.3];
        relax_once(&mut hole, [0.0, 0.0, 1.0], 2.5);
        assert_eq!(hole[2], 0.3);
    }
}
