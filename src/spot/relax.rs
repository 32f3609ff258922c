//! Elastic relaxation of a packing around a spot (docs/physics.md §7, after Rycroft, Bazant, Grest &
//! Landry 2006): after a spot step (or every `every`-th, around the middle of those steps'
//! path), the particles within `radius + reach` of the step's centre relax once. A wall or the
//! floor pushes a particle out by `strength` times its overlap with it, and every pair
//! overlapping by more than `tolerance` pushes apart along its line of centres by `strength`
//! times the overlap, shared between the two (all of it on the one that relaxes when its
//! neighbour lies outside the region and stays put). The sweep is Gauss–Seidel, deterministic in
//! the order below, and settles a pair of relaxing particles from both sides (an isolated
//! overlap keeps (1 − strength)² of itself, or 1 − strength where that is within the
//! tolerance); a simultaneous (Jacobi) update overshoots where many contacts meet. Then the
//! particles the spot moved (since the last relaxation) get the pairs' net push on them taken
//! back, so that the block keeps the spot's mean motion and the particles around it give way.
//! (Taking back the net of the whole region instead compacts the packing wherever the region
//! is lopsided: at the free surface and the walls.)
//!
//! The sweep runs on a local copy: the region and the fixed particles around it (within one
//! diameter) are taken from the packing's cells ([`crate::spot::store`]), sorted into a small
//! grid of their own and read from there, contiguous, instead of through the cells (several
//! times faster), and written back into their slots after it.

use crate::geometry::Container;
use crate::spot::store::{Store, MOVED, RELAXED};
use crate::spot::simd;

/// The relaxation's parameters (see the module's documentation).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Relax {
    /// Fraction of each overlap removed in one relaxation (Rycroft et al.: 0.8).
    pub strength: f64,
    /// How far beyond the spot's radius particles are relaxed (d).
    pub reach: f64,
    /// Overlaps up to this (d) are left as they are. A relaxed packing keeps a network of
    /// small overlaps (about 3 contacts a particle at ~0.01 d) that every sweep would settle
    /// again, only to pass them on to the next contact: most of a sweep's settles. 0: every
    /// overlap settles.
    pub tolerance: f64,
    /// Relax after every `every`-th spot step, around all the steps since the last time
    /// (1: after each step).
    pub every: usize,
    /// The same while the relaxed ball reaches the solid floor ([`near_floor`]): there the
    /// floor stops the block, so what it pushes down piles up (beside the orifice) unless
    /// relaxed more often. At most `every`.
    pub floor_every: usize,
}

/// Whether a spot step ending at `p` (zero-padded in 2D) counts as near the floor: the relaxed
/// ball, `radius + reach` around it, reaches the solid floor (z = 0 beside the orifice). Over
/// the orifice nothing stops the block: what it pushes down leaves.
pub fn near_floor(container: &Container, dim: usize, radius: f64, reach: f64, p: &[f64; 3]) -> bool {
    let q = if dim == 3 { *p } else { [p[0], 0.0, p[1]] };
    let v = container.from_floor(q); // (from the rim over the orifice, straight down beside it)
    v[0] * v[0] + v[1] * v[1] + v[2] * v[2] < (radius + reach).powi(2)
}

/// How far from its centre a relaxation reads particles: the relaxed ball (`radius + reach`)
/// and the fixed particles that push on it.
pub fn halo(radius: f64, reach: f64) -> f64 {
    radius + reach + 1.0 + SLACK
}

/// Extra reach of the neighbour search: particles move a little during the sweep while the
/// local grid stays as it was built.
const SLACK: f64 = 0.05;

/// Padding of the sweep's coordinate arrays, and the coordinate there (far from everything);
/// the same for their single-precision copies (eight-wide loads; squared, still finite).
const PAD: usize = 4;
const FAR: f64 = 1e30;
const NEAR_PAD: usize = 8;
const NEAR_FAR: f32 = 1e18;
/// The single-precision sieve's bound over the pairs' double-precision one (relative): well
/// above its rounding (~1e-6 of r² a few diameters from the centre), well below any overlap.
const SIEVE_MARGIN: f64 = 1e-4;

/// Squared distance of `x` from `c` (2D pads both with zeros: the same as two terms).
#[inline(always)]
fn dist2(x: &[f64; 3], c: &[f64; 3]) -> f64 {
    (x[0] - c[0]).powi(2) + (x[1] - c[1]).powi(2) + (x[2] - c[2]).powi(2)
}

/// A gathered particle's role: whether it lies within the relaxed ball, and whether the spot
/// moved it.
#[inline(always)]
fn role_of(inside: bool, flags: u8) -> Role {
    ROLES[inside as usize * (1 + (flags & MOVED != 0) as usize)]
}

const ROLES: [Role; 4] = [Role::Fixed, Role::Relaxes, Role::Block, Role::Fixed];

#[derive(Clone, Copy, Debug, PartialEq)]
#[repr(u8)]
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
    /// The particles gathered, in the order found: slots, local cells with roles
    /// (`cell << 2 | role`), positions.
    found_idx: Vec<u32>,
    found_code: Vec<u32>,
    found_x: [Vec<f64>; 3],
    /// The same in cell order, where the sweep works: slots, roles, coordinates one array per
    /// axis (padded by `PAD` far-away entries so that a vector load past a row's end stays in
    /// bounds), and what the pairs pushed each.
    idx: Vec<u32>,
    role: Vec<Role>,
    soa: [Vec<f64>; 3],
    /// `soa` less `origin` (the relaxation's centre) in single precision, kept beside it: the
    /// AVX2 scan sieves eight candidates at a time there (twice four, and one chunk a row where
    /// it took one or two), then checks each one found in `soa`.
    near: [Vec<f32>; 3],
    origin: [f64; 3],
    near2: f32,
    shift: Vec<[f64; 3]>,
    start: Vec<u32>,
    fill: Vec<u32>,
    /// Per local cell: whether a particle in it relaxes (the others, half the cells, are
    /// only read).
    relaxing: Vec<bool>,
    /// Whether the sweep scans on AVX2 lanes.
    pub(crate) avx2: bool,
    /// A pair settles when its r² is below this: `(1 - tolerance)²`.
    contact2: f64,
}

impl Relaxer {
    /// A relaxation for spots of `radius` in `dim` dimensions in `container`.
    pub fn new(params: Relax, dim: usize, radius: f64, container: Container) -> Self {
        Relaxer {
            params,
            dim,
            radius,
            container,
            found_idx: Vec::new(),
            found_code: Vec::new(),
            found_x: [Vec::new(), Vec::new(), Vec::new()],
            idx: Vec::new(),
            role: Vec::new(),
            soa: [Vec::new(), Vec::new(), Vec::new()],
            near: [Vec::new(), Vec::new(), Vec::new()],
            origin: [0.0; 3],
            near2: ((1.0 - params.tolerance).powi(2) * (1.0 + SIEVE_MARGIN)) as f32,
            shift: Vec::new(),
            start: Vec::new(),
            fill: Vec::new(),
            relaxing: Vec::new(),
            avx2: simd::available(),
            contact2: (1.0 - params.tolerance).powi(2),
        }
    }

    /// Relax the particles of `store` within `radius + reach` of `centre` (zero-padded in 2D),
    /// the block being those marked [`MOVED`]: moves them in their slots, marks them
    /// [`RELAXED`] (appending to `touched` the slots marked first), and returns how many.
    /// `drift`: how far a particle may lie outside its cell (the batch's travel).
    pub fn relax(&mut self, store: &mut Store, centre: &[f64; 3], drift: f64, touched: &mut Vec<u32>) -> usize {
        let (dim, relax) = (self.dim, self.params);
        let reach = self.radius + relax.reach;
        let halo = halo(self.radius, relax.reach);
        self.gather(store, centre, halo, drift);
        let n_axis = ((2.0 * halo / (1.0 + SLACK)).floor() as usize).max(1);
        let size = 2.0 * halo / n_axis as f64;
        // the dimension as a constant: the coordinate loops unroll (a third of the time)
        if dim == 3 {
            self.sort_into_cells::<3>(store, centre, reach * reach, halo, n_axis, size);
            self.sweep::<3>(n_axis, relax.strength);
        } else {
            self.sort_into_cells::<2>(store, centre, reach * reach, halo, n_axis, size);
            self.sweep::<2>(n_axis, relax.strength);
        }
        let back = self.block_take_back(dim);
        self.write_back(store, &back, touched)
    }

    /// Write the relaxed particles back into their slots (the block's less `back`) and mark
    /// them [`RELAXED`], appending to `touched` the slots marked first; returns how many.
    fn write_back(&self, store: &mut Store, back: &[f64; 3], touched: &mut Vec<u32>) -> usize {
        let n = self.idx.len();
        touched.reserve(n);
        let (mut t, out) = (touched.len(), touched.as_mut_ptr());
        let mut relaxed = 0;
        for i in 0..n {
            // SAFETY: i < n, the length of idx, role and (less the padding) soa; the slots are
            // the store's; touched has room for n more
            unsafe {
                let role = *self.role.get_unchecked(i);
                if role == Role::Fixed {
                    continue;
                }
                let s = *self.idx.get_unchecked(i) as usize;
                let block = (role == Role::Block) as u8 as f64;
                for a in 0..3 {
                    *store.x[a].get_unchecked_mut(s) = *self.soa[a].get_unchecked(i) - block * back[a];
                }
                let f = store.flags.get_unchecked_mut(s);
                *out.add(t) = s as u32;
                t += (*f == 0) as usize;
                *f |= RELAXED;
                relaxed += 1;
            }
        }
        // SAFETY: the first t entries are written, within the capacity reserved
        unsafe { touched.set_len(t) };
        relaxed
    }

    /// The slots of the particles within the halo, in the cells' order (branch-free: most are
    /// kept).
    fn gather(&mut self, store: &Store, c: &[f64; 3], halo: f64, drift: f64) {
        #[cfg(target_arch = "x86_64")]
        if self.avx2 && store.avx2 {
            if store.avx512 {
                // SAFETY: the CPU has AVX-512 F and VL (checked when the store was made)
                return unsafe { self.gather_avx512(store, c, halo, drift) };
            }
            // SAFETY: the CPU has AVX2 and POPCNT (checked when the relaxer and store were made)
            return unsafe { self.gather_avx2(store, c, halo, drift) };
        }
        let halo2 = halo * halo;
        let idx = &mut self.found_idx;
        idx.clear();
        let [p0, p1, p2] = &store.x;
        store.for_each_slot_range(c, halo + drift, |a, b| {
            let mut n = idx.len();
            idx.resize(n + b - a, 0);
            for s in a..b {
                let r2 = dist2(&[p0[s], p1[s], p2[s]], c); // (those that left are far away)
                idx[n] = s as u32;
                n += (r2 < halo2) as usize;
            }
            idx.truncate(n);
        });
    }

    /// The same, four at a time (a third of those scanned are kept): the same slots in the
    /// same order.
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2,popcnt")]
    unsafe fn gather_avx2(&mut self, store: &Store, c: &[f64; 3], halo: f64, drift: f64) {
        self.gather_wide::<4>(store, c, halo, drift)
    }

    /// The same, eight at a time.
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2,popcnt,avx512f,avx512vl")]
    unsafe fn gather_avx512(&mut self, store: &Store, c: &[f64; 3], halo: f64, drift: f64) {
        self.gather_wide::<8>(store, c, halo, drift)
    }

    /// `W` (4 or 8) at a time, inlined into the callers above, which enable the instructions.
    #[cfg(target_arch = "x86_64")]
    #[inline(always)]
    unsafe fn gather_wide<const W: usize>(&mut self, store: &Store, c: &[f64; 3], halo: f64, drift: f64) {
        let halo2 = halo * halo;
        let idx = &mut self.found_idx;
        idx.clear();
        store.for_each_slot_range(c, halo + drift, |a, b| {
            let mut n = idx.len();
            idx.resize(n + b - a + W, 0);
            for j in (a..b).step_by(W) {
                // SAFETY: the callers enable the width's instructions; the store's axes hold 8
                // entries past the last slot, idx W past n
                n += if W == 8 {
                    simd::compress8(j as u32, simd::within8d::<3>(&store.x, j, b, c, halo2), idx.as_mut_ptr().add(n))
                } else {
                    simd::compress4(j as u32, simd::within4::<3>(&store.x, j, b, c, -1.0, halo2), idx.as_mut_ptr().add(n))
                };
            }
            idx.truncate(n);
        });
    }

    /// Counting sort of the gathered particles into a local grid of `n_axis` cells a side, with
    /// their roles (within `reach2` of `centre`, moved or not): each cell's particles
    /// contiguous, their coordinates scattered straight into the sweep's arrays. Each gathered
    /// slot is read once (its position kept in `found_x`), and the loops index unchecked: the
    /// bounds checks and reloads were half of this sort's time.
    fn sort_into_cells<const D: usize>(&mut self, store: &Store, centre: &[f64; 3], reach2: f64, halo: f64, n_axis: usize,
                                      size: f64) {
        let n_cells = n_axis.pow(D as u32);
        self.origin = *centre;
        let Relaxer { found_idx, found_code, found_x, idx, role, soa, near, start, fill, relaxing, .. } = self;
        let n = found_idx.len();
        let per_size = 1.0 / size; // (a rounding off by one cell is within the search's slack)
        let top = (n_axis - 1) as f64;
        let corner = [centre[0] - halo, centre[1] - halo, centre[2] - halo];
        let [p0, p1, p2] = &store.x;
        let flags = &store.flags[..];
        found_code.resize(n, 0);
        for v in found_x.iter_mut() {
            v.resize(n, 0.0);
        }
        start.clear();
        start.resize(n_cells + 1, 0);
        // each gathered particle's position, role and local cell
        for k in 0..n {
            // SAFETY: k < n, the length of found_idx, found_code and found_x; the gathered
            // slots are the store's, within its axes and flags; c < n_cells (below)
            unsafe {
                let s = *found_idx.get_unchecked(k) as usize;
                let x = [*p0.get_unchecked(s), *p1.get_unchecked(s), *p2.get_unchecked(s)];
                let r = role_of(dist2(&x, centre) < reach2, *flags.get_unchecked(s));
                let mut c = 0;
                for a in (0..D).rev() {
                    // within [0, n_axis - 1] (gathered particles lie within the halo: the clamps
                    // only catch roundings), so the cast needs no checks
                    let q = ((x[a] - corner[a]) * per_size).max(0.0).min(top);
                    c = c * n_axis + q.to_int_unchecked::<u32>() as usize;
                }
                for a in 0..3 {
                    *found_x[a].get_unchecked_mut(k) = x[a];
                }
                *found_code.get_unchecked_mut(k) = (c as u32) << 2 | r as u32;
                *start.get_unchecked_mut(c + 1) += 1;
            }
        }
        for c in 0..n_cells {
            start[c + 1] += start[c];
        }
        fill.clear();
        fill.extend_from_slice(&start[..n_cells]);
        idx.resize(n, 0);
        role.resize(n, Role::Fixed);
        // every entry below n is written below: only the padding needs its far-away value
        for c in soa.iter_mut() {
            if c.len() < n + PAD {
                c.resize(n + PAD, FAR);
            }
            c[n..n + PAD].fill(FAR);
        }
        for c in near.iter_mut() {
            if c.len() < n + NEAR_PAD {
                c.resize(n + NEAR_PAD, NEAR_FAR);
            }
            c[n..n + NEAR_PAD].fill(NEAR_FAR);
        }
        relaxing.clear();
        relaxing.resize(n_cells, false);
        let [s0, s1, s2] = soa;
        for k in 0..n {
            // SAFETY: k < n; a code's cell is < n_cells, and fill[c] < start[c + 1] <= n
            unsafe {
                let code = *found_code.get_unchecked(k);
                let (c, r) = ((code >> 2) as usize, ROLES[(code & 3) as usize]);
                *relaxing.get_unchecked_mut(c) |= r != Role::Fixed;
                let d = *fill.get_unchecked(c) as usize;
                *fill.get_unchecked_mut(c) += 1;
                *idx.get_unchecked_mut(d) = *found_idx.get_unchecked(k);
                *role.get_unchecked_mut(d) = r;
                *s0.get_unchecked_mut(d) = *found_x[0].get_unchecked(k);
                *s1.get_unchecked_mut(d) = *found_x[1].get_unchecked(k);
                *s2.get_unchecked_mut(d) = *found_x[2].get_unchecked(k);
                for a in 0..3 {
                    *near[a].get_unchecked_mut(d) = (*found_x[a].get_unchecked(k) - centre[a]) as f32;
                }
            }
        }
    }

    fn sweep<const D: usize>(&mut self, n_axis: usize, k: f64) {
        #[cfg(target_arch = "x86_64")]
        if self.avx2 {
            // SAFETY: the CPU has AVX2 (checked when the relaxer was made).
            unsafe { self.sweep_avx2::<D>(n_axis, k) };
        } else {
            self.sweep_with::<D, false>(n_axis, k);
        }
        #[cfg(not(target_arch = "x86_64"))]
        self.sweep_with::<D, false>(n_axis, k);
    }

    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2")]
    unsafe fn sweep_avx2<const D: usize>(&mut self, n_axis: usize, k: f64) {
        self.sweep_with::<D, true>(n_axis, k);
    }

    /// One Gauss–Seidel sweep on `soa`, in the particles' (cell) order. Each relaxing particle
    /// settles against its candidates in increasing index order; with `AVX2` it sieves eight
    /// candidates at a time in `near` (single precision, a bound a little wide), checks the
    /// first one found in double precision as the one-by-one scan does, settles it if it
    /// touches and sieves on from the next. The sieve misses none that the check would accept,
    /// so this settles exactly the pairs the one-by-one scan settles, with the same arithmetic:
    /// the two give the same bits.
    #[inline(always)]
    fn sweep_with<const D: usize, const AVX2: bool>(&mut self, n_axis: usize, k: f64) {
        let container = self.container.clone();
        let half = [container.half_width(), 0.5 * container.depth];
        self.shift.clear();
        self.shift.resize(self.idx.len(), [0.0; 3]);
        let span = |v: usize| v.saturating_sub(1)..=(v + 1).min(n_axis - 1);
        // cell by cell (the particles are sorted by cell): a cell's candidate rows are found
        // once for all its particles
        for cz in 0..if D == 3 { n_axis } else { 1 } {
            for cy in 0..n_axis {
                for cx in 0..n_axis {
                    let c = (cz * n_axis + cy) * n_axis + cx;
                    let (first, last) = (self.start[c] as usize, self.start[c + 1] as usize);
                    if !self.relaxing[c] {
                        continue;
                    }
                    let mut rows = [(0usize, 0usize); 9];
                    let mut n_rows = 0;
                    for kz in if D == 3 { span(cz) } else { 0..=0 } {
                        for ky in span(cy) {
                            let row = (kz * n_axis + ky) * n_axis;
                            rows[n_rows] = (self.start[row + cx.saturating_sub(1)] as usize,
                                            self.start[row + (cx + 1).min(n_axis - 1) + 1] as usize);
                            n_rows += 1;
                        }
                    }
                    for i in first..last {
                        if self.role[i] != Role::Fixed {
                            self.relax_one::<D, AVX2>(i, &rows[..n_rows], k, half, &container);
                        }
                    }
                }
            }
        }
    }

    /// Relax particle `i`: walls and the floor (not over the orifice) first, then its pairs.
    /// Its position is held in registers (and stored after every push: the scan meets `i`
    /// itself at distance 0, which is no pair).
    #[inline(always)]
    fn relax_one<const D: usize, const AVX2: bool>(&mut self, i: usize, rows: &[(usize, usize)], k: f64,
                                                   half: [f64; 2], container: &Container) {
        let mut x = [self.soa[0][i], self.soa[1][i], self.soa[2][i]];
        for (a, &h) in half.iter().enumerate().take(D - 1) {
            x[a] -= k * ((x[a] - (h - 0.5)).max(0.0) - (-(h - 0.5) - x[a]).max(0.0));
        }
        let y = if D == 3 { x[1] } else { 0.0 };
        if x[D - 1] < 0.5 && !container.over_orifice(x[0], y) {
            x[D - 1] += k * (0.5 - x[D - 1]);
        }
        self.put::<D, AVX2>(i, &x);
        // (`x` in single precision, for the sieve: brought up to date after each push)
        #[cfg(target_arch = "x86_64")]
        let (mut x32, near2) = (self.near_of(&x), self.near2);
        for &(start, end) in rows {
            if AVX2 {
                #[cfg(target_arch = "x86_64")]
                {
                    let mut j = start;
                    while j < end {
                        // SAFETY: AVX2 is enabled here (sweep_avx2), and near holds NEAR_PAD
                        // entries past every row's end
                        let bits = unsafe { simd::within8::<D>(&self.near, j, end, &x32, near2) };
                        if bits == 0 {
                            j += 8;
                        } else {
                            j += bits.trailing_zeros() as usize;
                            if self.settle_pair::<D, true>(i, &mut x, j, k) {
                                x32 = self.near_of(&x);
                            }
                            j += 1;
                        }
                    }
                }
            } else {
                for j in start..end {
                    if j != i {
                        self.settle_pair::<D, false>(i, &mut x, j, k);
                    }
                }
            }
        }
    }

    /// `x` as an entry of `near`.
    #[inline(always)]
    fn near_of(&self, x: &[f64; 3]) -> [f32; 3] {
        [(x[0] - self.origin[0]) as f32, (x[1] - self.origin[1]) as f32, (x[2] - self.origin[2]) as f32]
    }

    /// Store particle `i` at `x` (and in `near`, which the AVX2 scan reads).
    #[inline(always)]
    fn put<const D: usize, const AVX2: bool>(&mut self, i: usize, x: &[f64; 3]) {
        for a in 0..D {
            self.soa[a][i] = x[a];
            if AVX2 {
                self.near[a][i] = (x[a] - self.origin[a]) as f32;
            }
        }
    }

    /// Push `i` (at `x`) and `j` apart if they overlap by more than the tolerance; whether they
    /// did.
    #[inline(always)]
    fn settle_pair<const D: usize, const AVX2: bool>(&mut self, i: usize, x: &mut [f64; 3], j: usize, k: f64) -> bool {
        let mut sep = [0.0; 3];
        for (a, c) in self.soa.iter().enumerate().take(D) {
            sep[a] = x[a] - c[j];
        }
        let r2: f64 = sep[..D].iter().map(|v| v * v).sum();
        if !(r2 < self.contact2 && r2 > 0.0) {
            return false;
        }
        let r = r2.sqrt();
        let both = self.role[j] != Role::Fixed;
        let f = k * (1.0 - r) / r * if both { 0.5 } else { 1.0 };
        for a in 0..D {
            x[a] += f * sep[a];
            self.shift[i][a] += f * sep[a];
        }
        self.put::<D, AVX2>(i, x);
        if both {
            let mut y = [self.soa[0][j], self.soa[1][j], self.soa[2][j]];
            for a in 0..D {
                y[a] -= f * sep[a];
                self.shift[j][a] -= f * sep[a];
            }
            self.put::<D, AVX2>(j, &y);
        }
        true
    }

    /// What each particle of the block gives back so that the block keeps its mean motion:
    /// the mean of the pairs' pushes on it.
    fn block_take_back(&self, dim: usize) -> [f64; 3] {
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
        if n > 0 {
            net.iter_mut().for_each(|v| *v /= n as f64);
        }
        net
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::cells::CellGrid;
    use crate::geometry::OrificeShape;

    /// Relax around `centre` (`dim` coordinates) as a spot's batch would, the block those with
    /// `moved(q)`, on the packing `pos` filed in cells of `cell` d: writes the relaxed positions
    /// back into `pos` (unconfined) and returns the relaxed particles.
    fn relax_in_store(r: &mut Relaxer, pos: &mut [f64], lo: &[f64], hi: &[f64], cell: f64, centre: &[f64],
                      moved: impl Fn(u32) -> bool) -> Vec<u32> {
        let dim = centre.len();
        let n = pos.len() / dim;
        let mut store = Store::new(CellGrid::new(lo, hi, cell), n);
        for p in 0..n {
            store.insert(p as u32, &pos[p * dim..(p + 1) * dim]);
        }
        let mut touched = Vec::new();
        for p in (0..n as u32).filter(|&p| moved(p)) {
            store.mark(p, MOVED, &mut touched);
        }
        let c = [centre[0], centre[1], if dim == 3 { centre[2] } else { 0.0 }];
        let k = r.relax(&mut store, &c, 0.0, &mut touched);
        let relaxed: Vec<u32> = (0..n as u32).filter(|&p| store.marks(p) & RELAXED != 0).collect();
        assert_eq!(relaxed.len(), k);
        for &p in &relaxed {
            let x = store.position(p);
            pos[p as usize * dim..(p as usize + 1) * dim].copy_from_slice(&x[..dim]);
        }
        relaxed
    }

    fn relax_once(pos: &mut [f64], centre: [f64; 3], radius: f64) -> Vec<u32> {
        relax_once_within(pos, centre, radius, 0.0)
    }

    fn relax_once_within(pos: &mut [f64], centre: [f64; 3], radius: f64, tolerance: f64) -> Vec<u32> {
        let c = Container { width: 20.0, depth: 20.0, orifice_shape: OrificeShape::Circle, orifice_width: 2.0 };
        // the block: what a spot step around `centre` would have moved
        let start = pos.to_vec();
        let moved = |q: u32| (0..3).map(|a| (start[3 * q as usize + a] - centre[a]).powi(2)).sum::<f64>() < radius * radius;
        let mut r = Relaxer::new(Relax { strength: 0.8, reach: 1.0, tolerance, every: 1, floor_every: 1 }, 3, radius, c);
        relax_in_store(&mut r, pos, &[-10.0, -10.0, 0.0], &[10.0, 10.0, 20.0], 1.0, &centre, moved)
    }

    /// Relax a jittered random packing around a few centres with the AVX2 scan and with the
    /// one-by-one scan: the same bits (the scan only finds the pairs; both settle the same ones
    /// in the same order with the same arithmetic).
    #[test]
    fn the_avx2_scan_gives_the_same_bits_as_the_scalar_scan() {
        use crate::rng::Stream;
        use crate::spot::packing::random_packing;
        if !simd::available() {
            return;
        }
        for dim in [2, 3] {
            let c = Container { width: 16.0, depth: 6.0, orifice_shape: OrificeShape::Circle, orifice_width: 4.0 };
            let phi = if dim == 3 { 0.58 } else { 0.8 };
            let mut pos = random_packing(&c, dim, 14.0, phi, 0.02, 500, 7).positions;
            let mut rng = Stream::new(3);
            pos.iter_mut().for_each(|v| *v += 0.06 * (rng.uniform() - 0.5)); // overlaps to settle
            let (lo, hi) = c.bounds(dim, 20.0);
            let n = pos.len() / dim;
            for tolerance in [0.0, 0.015] {
                let mut out = Vec::new();
                for avx2 in [true, false] {
                    let mut x = pos.clone();
                    let mut r = Relaxer::new(Relax { strength: 0.8, reach: 1.0, tolerance, every: 1, floor_every: 1 }, dim, 2.5, c.clone());
                    r.avx2 = avx2;
                    for centre in [[0.0, 0.0, 3.0], [-5.5, 2.0, 7.0], [6.0, -2.5, 1.0]] {
                        let centre = if dim == 3 { centre.to_vec() } else { vec![centre[0], centre[2]] };
                        let k = relax_in_store(&mut r, &mut x, &lo, &hi, 2.5, &centre, |q| q % 3 == 0).len();
                        assert!(k > 10, "dim {dim} centre {centre:?}: {k} relaxed of {n}");
                    }
                    out.push(x);
                }
                assert!(out[0] != pos, "nothing relaxed");
                assert!(out[0].iter().zip(&out[1]).all(|(a, b)| a.to_bits() == b.to_bits()), "dim {dim} tolerance {tolerance}");
            }
        }
    }

    /// The single-precision sieve finds a pair just inside the settling bound, a few
    /// diameters from the ball's centre where its roundings are largest, and the pair just
    /// outside stays: as the double-precision scan decides.
    #[test]
    fn the_sieve_finds_pairs_at_the_settling_bound() {
        if !simd::available() {
            return;
        }
        let c = Container { width: 20.0, depth: 20.0, orifice_shape: OrificeShape::Circle, orifice_width: 2.0 };
        let bound = 1.0 - 0.015;
        for (gap, settles) in [(bound * (1.0 - 1e-12), true), (bound * (1.0 + 1e-12), false)] {
            // a relaxing particle 2.7 d from the centre with a fixed one beyond it on a
            // diagonal, and two relaxing ones 2.6 and 3.4 d out along x
            let e = gap / 3f64.sqrt();
            let pos = vec![1.5, 1.2, 6.9, 1.5 + e, 1.2 + e, 6.9 + e, -2.0, -1.2, 3.9, -2.0 - gap, -1.2, 3.9];
            let mut out = Vec::new();
            for avx2 in [true, false] {
                let mut x = pos.clone();
                let mut r = Relaxer::new(Relax { strength: 0.8, reach: 1.0, tolerance: 0.015, every: 1, floor_every: 1 }, 3, 2.5, c.clone());
                r.avx2 = avx2;
                relax_in_store(&mut r, &mut x, &[-10.0, -10.0, 0.0], &[10.0, 10.0, 20.0], 1.0, &[0.0, 0.0, 5.0], |_| false);
                out.push(x);
            }
            assert!(out[0].iter().zip(&out[1]).all(|(a, b)| a.to_bits() == b.to_bits()), "gap {gap}");
            assert_eq!(out[0] != pos, settles, "gap {gap}: {:?}", out[0]);
        }
    }

    #[test]
    fn overlaps_within_the_tolerance_stay_and_larger_ones_settle() {
        // each visit settles 0.8 of what overlap is left, while more than the tolerance is
        for (gap, left) in [(0.99, 0.01), (0.986, 0.014), (0.984, 0.2 * 0.016), (0.9, 0.2 * 0.2 * 0.1)] {
            let mut pos = vec![-0.5 * gap, 0.0, 5.0, 0.5 * gap, 0.0, 5.0];
            relax_once_within(&mut pos, [0.0, 0.0, 5.0], 2.5, 0.015);
            let after = pos[3] - pos[0];
            let want = 1.0 - left;
            assert!((after - want).abs() < 1e-12, "gap {gap}: {after}");
        }
    }

    #[test]
    fn near_the_floor_is_where_the_relaxed_ball_reaches_the_solid_floor() {
        // a circular orifice of radius 4, a ball of 2.5 + 1: over the orifice only the steps
        // within 3.5 d of its rim count, over the solid floor everything up to 3.5 d
        let c = Container { width: 50.0, depth: 8.0, orifice_shape: OrificeShape::Circle, orifice_width: 8.0 };
        let near = |p: [f64; 3]| near_floor(&c, 3, 2.5, 1.0, &p);
        assert!(!near([0.0, 0.0, 0.0]) && !near([0.0, 0.4, 0.2]), "the rim is 4 d from the axis");
        assert!(near([1.0, 0.0, 1.7]) && !near([0.0, 1.0, 1.9]), "3 d from the rim: sqrt(12.25 - 9) = 1.80");
        assert!(near([3.0, 0.0, 3.3]) && !near([3.0, 0.0, 3.4]), "1 d from the rim: sqrt(12.25 - 1) = 3.354");
        assert!(near([5.0, 2.0, 3.49]) && !near([5.0, 2.0, 3.5]), "over the solid floor");
        // a slit of half-width 2 (3D, and 2D with (x, z))
        let s = Container { orifice_shape: OrificeShape::Slit, orifice_width: 4.0, ..c };
        assert!(near_floor(&s, 3, 2.5, 1.0, &[0.0, 3.0, 2.85]) && !near_floor(&s, 3, 2.5, 1.0, &[0.0, 3.0, 2.9]));
        assert!(near_floor(&s, 2, 2.5, 1.0, &[1.0, 3.3, 0.0]) && !near_floor(&s, 2, 2.5, 1.0, &[1.0, 3.4, 0.0]));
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
