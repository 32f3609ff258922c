//! Neighbour search: particles sorted in cell order, a half Verlet list with a skin, and the
//! contact history stored beside the list (one slot per listed pair, no hashing).
//!
//! A rebuild (when some particle has moved more than skin/2 since the last one) does three
//! things: (1) counting-sorts the particles by cell (`CellGrid`, cells at least one cut-off
//! wide), so that neighbours are close in memory; (2) lists, for each particle `i`, the
//! partners `j > i` whose centres are within `R_i + R_j + skin`, visiting only the cells that
//! come at or after `i`'s own in the grid order (a half stencil); (3) carries the tangential
//! history of every pair that was in contact over to its new slot, by matching the pair's two
//! particles in the new order (a particle has a handful of contacts, so a linear scan of its
//! old contacts finds the pair). History is antisymmetric (`s_ji = −s_ij`), so a pair whose
//! order flipped gets its history negated.
//!
//! The list also keeps its transpose — for each particle the pairs in which it is the second
//! member — so that forces can be reduced per particle in a fixed order, whatever the thread
//! count.

use rayon::prelude::*;

use crate::cells::CellGrid;

/// Rows of particles handed to one rayon task (fixed, so results never depend on threads).
pub const ROWS_PER_TASK: usize = 1024;

/// Half Verlet list in CSR form with one history slot per pair.
#[derive(Clone, Debug, Default)]
pub struct NeighbourList {
    /// Pairs of row `i` are `offsets[i]..offsets[i + 1]`.
    pub offsets: Vec<u32>,
    pub partner: Vec<u32>,
    /// Tangential history `s_t` of each pair (zero when not touching).
    pub shear: Vec<[f64; 3]>,
    /// Transpose: pairs in which particle `j` is the partner are `in_pairs[in_offsets[j]..in_offsets[j+1]]`.
    pub in_offsets: Vec<u32>,
    pub in_pairs: Vec<u32>,
    /// Positions at the last build, for the displacement check.
    pub x_built: Vec<[f64; 3]>,
    pub skin: f64,
    pub builds: u64,
}

impl NeighbourList {
    pub fn new(skin: f64) -> Self {
        NeighbourList { skin, ..Default::default() }
    }

    pub fn n_pairs(&self) -> usize {
        self.partner.len()
    }
}

/// Counting sort of items by key: CSR offsets per key and the item indices in key order
/// (stable: items of one key keep their order).
pub fn bucket(keys: &[u32], n_keys: usize) -> (Vec<u32>, Vec<u32>) {
    let mut offsets = vec![0u32; n_keys + 1];
    for &k in keys {
        offsets[k as usize + 1] += 1;
    }
    for k in 0..n_keys {
        offsets[k + 1] += offsets[k];
    }
    let mut fill = offsets.clone();
    let mut items = vec![0u32; keys.len()];
    for (item, &k) in keys.iter().enumerate() {
        items[fill[k as usize] as usize] = item as u32;
        fill[k as usize] += 1;
    }
    (offsets, items)
}

/// The permutation that sorts points by cell: `order[new] = old` and each cell's start.
pub fn cell_order(grid: &CellGrid, pos: &[[f64; 3]]) -> (Vec<u32>, Vec<u32>) {
    let cells: Vec<u32> = pos.par_iter().map(|p| grid.cell_of(p) as u32).collect();
    let (start, order) = bucket(&cells, grid.n_cells());
    (order, start)
}

/// Old contacts re-keyed by their new first member: `(partner, history)` lists in CSR form.
struct Carried {
    offsets: Vec<u32>,
    entries: Vec<(u32, [f64; 3])>,
}

impl Carried {
    /// `new_of_old[old] = new index` (u32::MAX for a particle that is gone).
    fn collect(old: &NeighbourList, new_of_old: &[u32], n_new: usize) -> Self {
        let mut flat: Vec<(u32, u32, [f64; 3])> = Vec::new();
        if !old.offsets.is_empty() {
            for i in 0..old.offsets.len() - 1 {
                for p in old.offsets[i] as usize..old.offsets[i + 1] as usize {
                    let s = old.shear[p];
                    if s == [0.0; 3] {
                        continue;
                    }
                    let (a, b) = (new_of_old[i], new_of_old[old.partner[p] as usize]);
                    if a == u32::MAX || b == u32::MAX {
                        continue;
                    }
                    if a < b {
                        flat.push((a, b, s));
                    } else {
                        flat.push((b, a, [-s[0], -s[1], -s[2]]));
                    }
                }
            }
        }
        let keys: Vec<u32> = flat.iter().map(|e| e.0).collect();
        let (offsets, items) = bucket(&keys, n_new);
        let entries = items.iter().map(|&k| (flat[k as usize].1, flat[k as usize].2)).collect();
        Carried { offsets, entries }
    }

    #[inline]
    fn find(&self, i: usize, j: u32) -> [f64; 3] {
        let row = &self.entries[self.offsets[i] as usize..self.offsets[i + 1] as usize];
        row.iter().find(|e| e.0 == j).map_or([0.0; 3], |e| e.1)
    }
}

/// Build the list for particles already in cell order (`start` from [`cell_order`]), carrying
/// the history of `old` through `new_of_old`. `old` is dropped once its history is taken, so
/// that the two lists are never held at once (the peak memory of a run is a rebuild's).
pub fn build(
    grid: &CellGrid,
    start: &[u32],
    pos: &[[f64; 3]],
    radius: &[f64],
    old: NeighbourList,
    new_of_old: &[u32],
) -> NeighbourList {
    let n = pos.len();
    let (skin, builds) = (old.skin, old.builds);
    let carried = Carried::collect(&old, new_of_old, n);
    drop(old);
    let cell_of: Vec<u32> = pos.par_iter().map(|p| grid.cell_of(p) as u32).collect();
    let [nx, ny, nz] = grid.n;
    // Each task lists its rows' partners into its own buffer; concatenating them in order gives
    // the same list whatever the number of threads. The history (6 times the partners' bytes)
    // is then written straight into the final array, so no copy of it is ever held twice.
    let rows: Vec<(Vec<u32>, Vec<u32>)> = (0..n.div_ceil(ROWS_PER_TASK))
        .into_par_iter()
        .map(|task| {
            let lo = task * ROWS_PER_TASK;
            let hi = (lo + ROWS_PER_TASK).min(n);
            let mut counts = Vec::with_capacity(hi - lo);
            let mut partners = Vec::with_capacity(8 * (hi - lo));
            for i in lo..hi {
                let before = partners.len();
                let c = cell_of[i] as usize;
                let (cx, cy, cz) = (c % nx, (c / nx) % ny, c / (nx * ny));
                let xi = pos[i];
                for dz in -1i64..=1 {
                    let z = cz as i64 + dz;
                    if z < 0 || z >= nz as i64 {
                        continue;
                    }
                    for dy in -1i64..=1 {
                        let y = cy as i64 + dy;
                        if y < 0 || y >= ny as i64 {
                            continue;
                        }
                        for dx in -1i64..=1 {
                            let x = cx as i64 + dx;
                            if x < 0 || x >= nx as i64 {
                                continue;
                            }
                            let cc = x as usize + nx * (y as usize + ny * z as usize);
                            if cc < c {
                                continue; // half stencil: the pair is listed from the other side
                            }
                            let first = if cc == c { i + 1 } else { start[cc] as usize };
                            for j in first..start[cc + 1] as usize {
                                let xj = pos[j];
                                let d = [xi[0] - xj[0], xi[1] - xj[1], xi[2] - xj[2]];
                                let rsq = d[0] * d[0] + d[1] * d[1] + d[2] * d[2];
                                let cut = radius[i] + radius[j] + skin;
                                if rsq < cut * cut {
                                    partners.push(j as u32);
                                }
                            }
                        }
                    }
                }
                // deterministic order within a row: by partner index
                partners[before..].sort_unstable();
                counts.push((partners.len() - before) as u32);
            }
            (counts, partners)
        })
        .collect();
    let total: usize = rows.iter().map(|r| r.1.len()).sum();
    let mut offsets = Vec::with_capacity(n + 1);
    let mut partner = Vec::with_capacity(total);
    offsets.push(0u32);
    for (counts, p) in rows {
        for c in counts {
            let last = *offsets.last().unwrap();
            offsets.push(last + c);
        }
        partner.extend_from_slice(&p);
    }
    let mut shear = vec![[0.0; 3]; total];
    let mut parts = Vec::with_capacity(n.div_ceil(ROWS_PER_TASK));
    let mut rest = &mut shear[..];
    for lo in (0..n).step_by(ROWS_PER_TASK) {
        let hi = (lo + ROWS_PER_TASK).min(n);
        let (part, tail) = rest.split_at_mut((offsets[hi] - offsets[lo]) as usize);
        parts.push((lo..hi, part));
        rest = tail;
    }
    parts.into_par_iter().for_each(|(rows, part)| {
        let base = offsets[rows.start] as usize;
        for i in rows {
            for p in offsets[i] as usize..offsets[i + 1] as usize {
                part[p - base] = carried.find(i, partner[p]);
            }
        }
    });
    // transpose (pairs listed in increasing pair index for each partner)
    let (in_offsets, in_pairs) = bucket(&partner, n);
    NeighbourList { offsets, partner, shear, in_offsets, in_pairs, x_built: pos.to_vec(), skin, builds: builds + 1 }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rng::Stream;

    fn scattered(n: usize, seed: u64) -> Vec<[f64; 3]> {
        let mut rng = Stream::new(seed);
        (0..n).map(|_| [8.0 * rng.uniform() - 4.0, 6.0 * rng.uniform() - 3.0, 10.0 * rng.uniform()]).collect()
    }

    #[test]
    fn half_list_has_every_close_pair_once() {
        let pos0 = scattered(3000, 1);
        let radius = vec![0.5; pos0.len()];
        let grid = CellGrid::new(&[-4.0, -3.0, 0.0], &[4.0, 3.0, 10.0], 1.2);
        let (order, start) = cell_order(&grid, &pos0);
        let pos: Vec<[f64; 3]> = order.iter().map(|&o| pos0[o as usize]).collect();
        let nl = build(&grid, &start, &pos, &radius, NeighbourList::new(0.2), &[]);
        let mut got = Vec::new();
        for i in 0..pos.len() {
            for p in nl.offsets[i]..nl.offsets[i + 1] {
                let j = nl.partner[p as usize];
                assert!(j as usize > i);
                got.push((order[i].min(order[j as usize]), order[i].max(order[j as usize])));
            }
        }
        got.sort();
        let mut want = Vec::new();
        for a in 0..pos0.len() {
            for b in a + 1..pos0.len() {
                let d: f64 = (0..3).map(|k| (pos0[a][k] - pos0[b][k]).powi(2)).sum();
                if d < 1.2 * 1.2 {
                    want.push((a as u32, b as u32));
                }
            }
        }
        assert_eq!(got, want);
        // transpose lists every pair once, under its partner
        let mut seen = vec![0u32; nl.n_pairs()];
        for j in 0..pos.len() {
            for q in nl.in_offsets[j]..nl.in_offsets[j + 1] {
                let p = nl.in_pairs[q as usize] as usize;
                assert_eq!(nl.partner[p] as usize, j);
                seen[p] += 1;
            }
        }
        assert!(seen.iter().all(|&s| s == 1));
    }

    #[test]
    fn history_follows_pairs_across_a_reordering() {
        let pos0 = scattered(2000, 2);
        let radius = vec![0.5; pos0.len()];
        let grid = CellGrid::new(&[-4.0, -3.0, 0.0], &[4.0, 3.0, 10.0], 1.2);
        let (order, start) = cell_order(&grid, &pos0);
        let pos: Vec<[f64; 3]> = order.iter().map(|&o| pos0[o as usize]).collect();
        let mut nl = build(&grid, &start, &pos, &radius, NeighbourList::new(0.2), &[]);
        let hist = |a: u32, b: u32| [a as f64, b as f64, 1.0];
        for i in 0..pos.len() {
            for p in nl.offsets[i]..nl.offsets[i + 1] {
                let j = nl.partner[p as usize] as usize;
                nl.shear[p as usize] = hist(order[i], order[j]);
            }
        }
        // reverse the order, as if particles had moved, and rebuild with a different sort
        let n = pos.len();
        let rev: Vec<[f64; 3]> = (0..n).map(|k| pos[n - 1 - k]).collect();
        let new_of_old: Vec<u32> = (0..n as u32).rev().collect();
        let grid2 = CellGrid::new(&[-4.0, -3.0, 0.0], &[4.0, 3.0, 10.0], 10.0); // one big cell
        let (order2, start2) = cell_order(&grid2, &rev);
        assert!(order2.iter().enumerate().all(|(a, &b)| a as u32 == b));
        let nl2 = build(&grid2, &start2, &rev, &radius, nl.clone(), &new_of_old);
        let id = |k: usize| order[n - 1 - k];
        let mut checked = 0;
        for i in 0..n {
            for p in nl2.offsets[i]..nl2.offsets[i + 1] {
                let j = nl2.partner[p as usize] as usize;
                let (a, b) = (id(i), id(j));
                // the old pair was stored (old i < old j); reversed order flips it
                let s = nl2.shear[p as usize];
                let want = hist(b, a);
                assert_eq!(s, [-want[0], -want[1], -want[2]]);
                checked += 1;
            }
        }
        assert_eq!(checked, nl.n_pairs());
    }
}
