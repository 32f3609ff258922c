//! The spot model's packing, filed by cell: each cell's particles in a fixed block of slots,
//! their positions one array per axis, so that a spot step and a relaxation read and move
//! them where they are. (Copying the cells around each batch into a patch and filing the
//! moved particles back cost a fifth of a relaxed run.)
//!
//! A batch of steps moves particles in their slots and files them anew only at its end
//! ([`Store::finish_batch`]): meanwhile a particle may lie up to the batch's travel outside
//! its cell, so searches reach that much further. Slots are marked while a batch runs (moved,
//! relaxed, gone); the marks are cleared when it ends.

use crate::cells::CellGrid;
use crate::geometry::Container;
use crate::spot::simd;

/// The spot moved the particle in this batch.
pub const MOVED: u8 = 1;
/// The relaxation moved it.
pub const RELAXED: u8 = 2;
/// It left through the orifice during the batch's steps (its coordinates are then `FAR`).
pub const GONE: u8 = 4;

/// Where a particle that left during a batch is parked until the batch ends: no step or
/// relaxation reaches it.
const FAR: f64 = 1e30;
/// Entries past the last slot, for the scans' wide loads (eight past a range's end with AVX-512).
const PAD: usize = 8;
const NONE: u32 = u32::MAX;
/// Free slots every cell keeps at the start of an epoch ([`Store::make_room`]): particles enter
/// a cell only by the moves of a few batches (a few, at most, each) until the next epoch.
const ROOM: usize = 16;

#[derive(Clone, Debug)]
pub struct Store {
    pub grid: CellGrid,
    /// Slots per cell (a power of two), and its logarithm.
    cap: usize,
    shift: u32,
    count: Vec<u32>,
    /// Each cell's first slot (`NONE` until its layer of cells is given slots: the cells
    /// above the packing, up to the ceiling, hold none), and each block of slots' cell.
    base: Vec<u32>,
    block_cell: Vec<u32>,
    /// Each slot's particle, and its position (zero-padded in 2D: `(x, z, 0)`).
    id: Vec<u32>,
    pub x: [Vec<f64>; 3],
    pub flags: Vec<u8>,
    /// Particle -> its slot (`NONE` when not filed).
    slot: Vec<u32>,
    pub(crate) avx2: bool,
    /// eight at a time (AVX-512 F and VL), where `avx2` too
    pub(crate) avx512: bool,
}

impl Store {
    /// An empty store for `n_particles` over `grid`.
    pub fn new(grid: CellGrid, n_particles: usize) -> Self {
        assert!(n_particles < 1 << 30, "at most 2^30 particles (finish_batch's marks share their ids' bits)");
        let n_cells = grid.n_cells();
        let mut s = Store { grid, cap: 2 * ROOM, shift: (2 * ROOM).trailing_zeros(), count: vec![0; n_cells],
                            base: vec![NONE; n_cells], block_cell: Vec::new(), id: Vec::new(),
                            x: std::array::from_fn(|_| vec![FAR; PAD]), flags: Vec::new(),
                            slot: vec![NONE; n_particles], avx2: simd::available(),
                            avx512: simd::available512() };
        s.resize(2 * ROOM);
        s
    }

    /// Cells in a horizontal layer (the vertical axis is the last).
    fn layer_cells(&self) -> usize {
        self.grid.n[..self.grid.dim - 1].iter().product()
    }

    /// Give every cell of layer `k` its block of slots.
    fn add_layer(&mut self, k: usize) {
        let lc = self.layer_cells();
        for c in k * lc..(k + 1) * lc {
            self.base[c] = (self.block_cell.len() * self.cap) as u32;
            self.block_cell.push(c as u32);
        }
        let len = self.block_cell.len() * self.cap;
        self.id.resize(len, NONE);
        self.flags.resize(len, 0);
        for v in self.x.iter_mut() {
            v.resize(len + PAD, FAR);
        }
    }

    /// Give every cell with slots `cap` of them (a power of two at least `cap`), keeping each
    /// cell's order.
    fn resize(&mut self, cap: usize) {
        let cap = cap.next_power_of_two();
        let slot = std::mem::take(&mut self.slot);
        let fresh = Store { grid: self.grid.clone(), cap, shift: cap.trailing_zeros(), count: vec![0; self.count.len()],
                            base: vec![NONE; self.count.len()], block_cell: Vec::new(), id: Vec::new(),
                            x: std::array::from_fn(|_| vec![FAR; PAD]), flags: Vec::new(), slot, avx2: self.avx2,
                            avx512: self.avx512 };
        let old = std::mem::replace(self, fresh);
        let lc = self.layer_cells();
        let mut layers: Vec<usize> = old.block_cell.iter().map(|&c| c as usize / lc).collect();
        layers.dedup();
        for k in layers {
            self.add_layer(k);
        }
        for (c, &k) in old.count.iter().enumerate() {
            for i in 0..k as usize {
                let (from, to) = (old.base[c] as usize + i, self.base[c] as usize + i);
                self.id[to] = old.id[from];
                for (a, v) in self.x.iter_mut().enumerate() {
                    v[to] = old.x[a][from];
                }
                self.slot[old.id[from] as usize] = to as u32;
            }
        }
        self.count = old.count;
    }

    /// Between epochs (nothing else may run): make sure every cell has [`ROOM`] free slots
    /// (growing to twice that over the fullest), and that the layers of cells up to two above
    /// the highest particle have slots, so that no move during the epoch needs more.
    pub fn make_room(&mut self) {
        let fullest = self.count.iter().copied().max().unwrap_or(0) as usize;
        if fullest + ROOM > self.cap {
            self.resize(fullest + 2 * ROOM);
        }
        let (lc, top) = (self.layer_cells(), self.top_layer());
        for k in 0..(top + 3).min(self.count.len() / lc) {
            if self.base[k * lc] == NONE {
                self.add_layer(k);
            }
        }
    }

    /// The highest layer of cells that holds a particle (0 when none does).
    pub fn top_layer(&self) -> usize {
        let lc = self.layer_cells();
        self.count.iter().rposition(|&k| k > 0).map_or(0, |c| c / lc)
    }

    /// The slots of cell `c` in use.
    #[inline]
    fn range(&self, c: usize) -> std::ops::Range<usize> {
        let k = self.count[c] as usize;
        if k == 0 {
            return 0..0;
        }
        let b = self.base[c] as usize;
        b..b + k
    }

    /// The cell of slot `s`.
    #[inline]
    fn cell_of_slot(&self, s: usize) -> usize {
        self.block_cell[s >> self.shift] as usize
    }

    /// File particle `p` at `pos` (`dim` coordinates). Gives its layer of cells slots, or
    /// grows every cell, if its own has none or is full: [`Store::make_room`] makes sure
    /// neither happens while several spots climb at once.
    pub fn insert(&mut self, p: u32, pos: &[f64]) {
        debug_assert_eq!(self.slot[p as usize], NONE);
        let c = self.grid.cell_of(pos);
        if self.base[c] == NONE {
            self.add_layer(c / self.layer_cells());
        }
        if self.count[c] as usize == self.cap {
            self.resize(2 * self.cap);
        }
        let s = self.base[c] as usize + self.count[c] as usize;
        self.count[c] += 1;
        self.id[s] = p;
        let x = padded(pos);
        for (a, v) in self.x.iter_mut().enumerate() {
            v[s] = x[a];
        }
        self.slot[p as usize] = s as u32;
    }

    /// Take particle `p` out (the last of its cell takes its slot).
    pub fn remove(&mut self, p: u32) {
        let s = self.slot[p as usize];
        if s == NONE {
            return;
        }
        let s = s as usize;
        let c = self.cell_of_slot(s);
        self.count[c] -= 1;
        let last = self.base[c] as usize + self.count[c] as usize;
        if last != s {
            let q = self.id[last];
            self.id[s] = q;
            for v in self.x.iter_mut() {
                v[s] = v[last];
            }
            self.flags[s] = self.flags[last];
            self.slot[q as usize] = s as u32;
        }
        self.id[last] = NONE;
        for v in self.x.iter_mut() {
            v[last] = FAR;
        }
        self.flags[last] = 0;
        self.slot[p as usize] = NONE;
    }

    /// Mark particle `p` (filed) with `flag`, appending its slot to `touched` if it had no mark.
    pub fn mark(&mut self, p: u32, flag: u8, touched: &mut Vec<u32>) {
        let s = self.slot[p as usize] as usize;
        if self.flags[s] == 0 {
            touched.push(s as u32);
        }
        self.flags[s] |= flag;
    }

    /// The marks on particle `p` (filed) in the current batch.
    pub fn marks(&self, p: u32) -> u8 {
        self.flags[self.slot[p as usize] as usize]
    }

    pub fn contains(&self, p: u32) -> bool {
        self.slot[p as usize] != NONE
    }

    /// Where particle `p` is (zero-padded in 2D); `p` must be filed.
    pub fn position(&self, p: u32) -> [f64; 3] {
        let s = self.slot[p as usize] as usize;
        [self.x[0][s], self.x[1][s], self.x[2][s]]
    }

    /// Every filed particle, cell by cell, each cell in its order: filing them into an empty
    /// store in this order ([`Store::insert`]) gives back the same cells.
    pub fn members_in_order(&self) -> Vec<u32> {
        (0..self.grid.n_cells()).flat_map(|c| self.id[self.range(c)].iter().copied()).collect()
    }

    /// Copy every filed particle's position into `pos` (`dim` per particle).
    pub fn copy_positions(&self, pos: &mut [f64]) {
        let dim = self.grid.dim;
        for c in 0..self.grid.n_cells() {
            for s in self.range(c) {
                let p = self.id[s] as usize;
                for a in 0..dim {
                    pos[p * dim + a] = self.x[a][s];
                }
            }
        }
    }

    /// The particles of every cell in the bounding box of the ball (p, radius), with their
    /// positions; the caller checks distances.
    pub fn for_each_candidate(&self, p: &[f64], radius: f64, mut f: impl FnMut(u32, [f64; 3])) {
        self.grid.for_each_cell_near(p, radius, |c| {
            for s in self.range(c) {
                f(self.id[s], [self.x[0][s], self.x[1][s], self.x[2][s]]);
            }
        });
    }

    /// The slots filed in the cells that meet the ball (`centre`, `radius`), cell by cell.
    #[inline]
    pub fn for_each_slot_range(&self, centre: &[f64], radius: f64, mut f: impl FnMut(usize, usize)) {
        self.grid.for_each_cell_in_ball(&centre[..self.grid.dim], radius, |c| {
            let r = self.range(c);
            if !r.is_empty() {
                f(r.start, r.end);
            }
        });
    }

    /// One spot step: move every particle strictly within `radius` of `centre` by `step`,
    /// confined by the walls and the floor; one that drops below the floor (over the orifice)
    /// leaves: it is parked far away, and its slot and position before the step are appended to
    /// `left`. Looks in the cells within `reach` (at least `radius` plus how far the batch may
    /// have moved a particle). The slots it marks first are appended to `touched`; `hits` is
    /// scratch space (each climb has its own: several may step at once). Returns how many
    /// particles it moved.
    #[allow(clippy::too_many_arguments)]
    pub fn displace(&mut self, container: &Container, centre: &[f64; 3], reach: f64, radius: f64, step: &[f64; 3],
                    hits: &mut Vec<u32>, touched: &mut Vec<u32>, left: &mut Vec<(u32, [f64; 3])>) -> usize {
        #[cfg(target_arch = "x86_64")]
        let n = if self.avx2 && self.avx512 {
            // SAFETY: the CPU has AVX-512 F and VL (checked when the store was made)
            unsafe { self.find_hits_avx512(centre, reach, radius, hits) }
        } else if self.avx2 {
            // SAFETY: the CPU has AVX2 and POPCNT (checked when the store was made)
            unsafe { self.find_hits_avx2(centre, reach, radius, hits) }
        } else {
            self.find_hits::<1>(centre, reach, radius, hits)
        };
        #[cfg(not(target_arch = "x86_64"))]
        let n = self.find_hits::<1>(centre, reach, radius, hits);
        if self.grid.dim == 3 {
            self.move_hits::<3>(container, step, &hits[..n], touched, left);
        } else {
            self.move_hits::<2>(container, step, &hits[..n], touched, left);
        }
        n
    }

    /// Move the particles in slots `hits` by `-step` (the dimension a constant: the loops
    /// unroll), confined as [`Container::confine`] does. Whether a slot is marked first (and
    /// so appended to `touched`) is a coin toss in a batch whose steps overlap: it is counted,
    /// not branched on.
    #[inline(always)]
    fn move_hits<const D: usize>(&mut self, container: &Container, step: &[f64; 3], hits: &[u32],
                                 touched: &mut Vec<u32>, left: &mut Vec<(u32, [f64; 3])>) {
        let walls = walls(container);
        let [x0, x1, x2] = &mut self.x;
        let flags = &mut self.flags[..];
        touched.reserve(hits.len());
        let mut t = touched.len();
        let out = touched.as_mut_ptr();
        for &s in hits {
            let s = s as usize;
            // SAFETY: hits are slots of the store (within its axes and flags); `touched` has
            // room for one more entry per hit
            unsafe {
                let before = [*x0.get_unchecked(s), *x1.get_unchecked(s), *x2.get_unchecked(s)];
                let mut x = before;
                for a in 0..D {
                    x[a] -= step[a];
                }
                confine::<D>(container, &walls, &mut x);
                let f = *flags.get_unchecked(s);
                *out.add(t) = s as u32;
                t += (f == 0) as usize;
                *flags.get_unchecked_mut(s) = f | MOVED;
                if x[D - 1] < 0.0 {
                    x = [FAR; 3];
                    *flags.get_unchecked_mut(s) |= GONE;
                    left.push((s as u32, before));
                }
                *x0.get_unchecked_mut(s) = x[0];
                *x1.get_unchecked_mut(s) = x[1];
                *x2.get_unchecked_mut(s) = x[2];
            }
        }
        // SAFETY: the first t entries are written, t <= the capacity reserved
        unsafe { touched.set_len(t) };
    }

    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2,popcnt")]
    unsafe fn find_hits_avx2(&self, centre: &[f64; 3], reach: f64, radius: f64, hits: &mut Vec<u32>) -> usize {
        self.find_hits::<4>(centre, reach, radius, hits)
    }

    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2,popcnt,avx512f,avx512vl")]
    unsafe fn find_hits_avx512(&self, centre: &[f64; 3], reach: f64, radius: f64, hits: &mut Vec<u32>) -> usize {
        self.find_hits::<8>(centre, reach, radius, hits)
    }

    /// The slots strictly within `radius` of `centre`, cell by cell, found branch-free (a
    /// step's ~430 candidates for ~60 hits made the test a mispredicted branch in every
    /// seventh), into the first entries of `hits` (which only grows: zeroing it for every cell
    /// cost a tenth of the scan); `W` at a time (1, 4 with AVX2 or 8 with AVX-512), the same
    /// ones. Returns how many.
    #[inline(always)]
    fn find_hits<const W: usize>(&self, centre: &[f64; 3], reach: f64, radius: f64, hits: &mut Vec<u32>) -> usize {
        let r2max = radius * radius;
        let mut n = 0;
        self.for_each_slot_range(centre, reach, |a, b| {
            if hits.len() < n + b - a + PAD {
                hits.resize(2 * (n + b - a + PAD), 0);
            }
            if W == 8 {
                #[cfg(target_arch = "x86_64")]
                for j in (a..b).step_by(8) {
                    // SAFETY: AVX-512 F and VL are enabled here (find_hits_avx512); the axes hold
                    // PAD entries past the last slot, and hits PAD past n
                    unsafe {
                        let bits = simd::within8d::<3>(&self.x, j, b, centre, r2max);
                        n += simd::compress8(j as u32, bits, hits.as_mut_ptr().add(n));
                    }
                }
            } else if W == 4 {
                #[cfg(target_arch = "x86_64")]
                for j in (a..b).step_by(4) {
                    // SAFETY: AVX2 and POPCNT are enabled here (find_hits_avx2); the axes hold
                    // PAD entries past the last slot, and hits PAD past n
                    unsafe {
                        // 2D pads with zeros on both sides: the same r² as two terms
                        let bits = simd::within4::<3>(&self.x, j, b, centre, -1.0, r2max);
                        n += simd::compress4(j as u32, bits, hits.as_mut_ptr().add(n));
                    }
                }
            } else {
                let [x0, x1, x2] = &self.x;
                for i in a..b {
                    let r2 = (x0[i] - centre[0]).powi(2) + (x1[i] - centre[1]).powi(2) + (x2[i] - centre[2]).powi(2);
                    hits[n] = i as u32;
                    n += (r2 < r2max) as usize;
                }
            }
        });
        n
    }

    /// Clear the marks of the slots in `touched`, confine the particles there (the relaxed
    /// ones need it; for those only the spot moved, confined at every step, it changes
    /// nothing, and it costs less than a branch on which is which), and overwrite the first
    /// entries of `touched` with the particles to take out or file anew (bit 31: gone).
    /// Returns how many.
    #[inline(always)]
    fn clear_marks<const D: usize>(&mut self, container: &Container, touched: &mut [u32]) -> usize {
        let walls = walls(container);
        let mut n = 0;
        for k in 0..touched.len() {
            // SAFETY: k < touched.len() and n <= k; the touched are slots of the store
            unsafe {
                let s = *touched.get_unchecked(k) as usize;
                let f = *self.flags.get_unchecked(s);
                *self.flags.get_unchecked_mut(s) = 0;
                let mut x = [*self.x[0].get_unchecked(s), *self.x[1].get_unchecked(s), *self.x[2].get_unchecked(s)];
                let gone = f & GONE != 0;
                if !gone {
                    confine::<D>(container, &walls, &mut x);
                    for a in 0..D {
                        *self.x[a].get_unchecked_mut(s) = x[a];
                    }
                }
                let refile = gone || x[D - 1] < 0.0 || self.grid.cell_of_in::<D>(&x) != self.cell_of_slot(s);
                *touched.get_unchecked_mut(n) = *self.id.get_unchecked(s) | (gone as u32) << 31;
                n += refile as usize;
            }
        }
        n
    }

    /// End a batch: the particles that left during its steps (`left`, in the order they left)
    /// and those the relaxation pushed below the floor are taken out and appended to
    /// `departed`, their last position above the floor written into `pos`; the relaxed ones
    /// are confined; every moved one is filed in the cell it is now in; the marks are cleared.
    pub fn finish_batch(&mut self, container: &Container, touched: &mut Vec<u32>, left: &mut Vec<(u32, [f64; 3])>,
                        pos: &mut [f64], departed: &mut Vec<u32>) {
        let dim = self.grid.dim;
        for &(s, before) in left.iter() {
            let p = self.id[s as usize];
            pos[p as usize * dim..(p as usize + 1) * dim].copy_from_slice(&before[..dim]);
            departed.push(p);
        }
        // First by slot: the relaxed are confined, and those that stay in their cell (most)
        // are done. The others (gone, departing or filed anew), by particle: taking one out
        // of its cell moves another into its slot. The order they are taken in is the
        // touched order either way.
        let n = if dim == 3 { self.clear_marks::<3>(container, touched) } else { self.clear_marks::<2>(container, touched) };
        for &t in &touched[..n] {
            let p = t & !(1 << 31);
            if t & (1 << 31) != 0 {
                self.remove(p); // (in `departed` already)
                continue;
            }
            let x = self.position(p);
            self.remove(p);
            if x[dim - 1] < 0.0 {
                pos[p as usize * dim..(p as usize + 1) * dim].copy_from_slice(&x[..dim]);
                departed.push(p);
            } else {
                self.insert(p, &x[..dim]);
            }
        }
        touched.clear();
        left.clear();
    }
}

/// The walls' limits for a centre (x, then y in 3D): half the width and depth less a radius.
#[inline(always)]
fn walls(container: &Container) -> [f64; 2] {
    [container.half_width() - 0.5, 0.5 * container.depth - 0.5]
}

/// [`Container::confine`] for a particle of diameter 1 (the same bits), the dimension a
/// constant.
#[inline(always)]
fn confine<const D: usize>(container: &Container, walls: &[f64; 2], x: &mut [f64; 3]) {
    for a in 0..D - 1 {
        x[a] = x[a].min(walls[a]).max(-walls[a]);
    }
    let y = if D == 3 { x[1] } else { 0.0 };
    if x[D - 1] < 0.5 && !container.over_orifice(x[0], y) {
        x[D - 1] = 0.5;
    }
}

/// `pos` (2 or 3 coordinates) as three.
#[inline]
fn padded(pos: &[f64]) -> [f64; 3] {
    [pos[0], pos[1], if pos.len() > 2 { pos[2] } else { 0.0 }]
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn filing_moving_and_taking_out_keep_every_particle_findable() {
        // scattered points, half moved across cells and a few removed, against brute force
        for dim in [2usize, 3] {
            let (lo, hi) = (vec![-10.0; dim], vec![10.0; dim]);
            let mut st = Store::new(CellGrid::new(&lo, &hi, 2.5), 600);
            let mut rng = crate::rng::Stream::new(dim as u64);
            let mut pts: Vec<Vec<f64>> = Vec::new();
            for p in 0..600u32 {
                let x: Vec<f64> = (0..dim).map(|_| -10.0 + 20.0 * rng.uniform()).collect();
                st.insert(p, &x);
                pts.push(x);
            }
            assert!(st.cap >= 2 * ROOM);
            for p in (0..600).step_by(2) {
                pts[p][0] = (pts[p][0] + 3.3).min(9.9);
                st.remove(p as u32);
                st.insert(p as u32, &pts[p]);
            }
            for p in [7u32, 8, 599] {
                st.remove(p);
            }
            st.make_room();
            let centre = vec![1.0; dim];
            let mut found = Vec::new();
            st.for_each_candidate(&centre, 2.5, |q, x| {
                assert!((0..dim).all(|a| x[a] == pts[q as usize][a]), "the store's copy of {q} is stale");
                if (0..dim).map(|a| (x[a] - centre[a]).powi(2)).sum::<f64>() < 6.25 {
                    found.push(q);
                }
            });
            found.sort();
            let want: Vec<u32> = (0..600u32).filter(|q| ![7, 8, 599].contains(q))
                .filter(|&q| (0..dim).map(|a| (pts[q as usize][a] - centre[a]).powi(2)).sum::<f64>() < 6.25).collect();
            assert_eq!(found, want);
            assert_eq!(st.members_in_order().len(), 597);
            // refilling in the listed order gives back the same cells
            let mut again = Store::new(st.grid.clone(), 600);
            for &q in &st.members_in_order() {
                again.insert(q, &pts[q as usize]);
            }
            assert_eq!(again.members_in_order(), st.members_in_order());
        }
    }
}
