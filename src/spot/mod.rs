//! The spot model (docs/physics.md §3): off-lattice particles moved collectively by spots of free
//! volume that random-walk up from the orifice, in 2D (disks, `(x, z)`) and 3D (`(x, y, z)`).
//!
//! A spot enters at a uniform random point of the orifice on the floor and climbs in steps:
//! up by `dz`, sideways by a Gaussian of variance `2 b_s dz` per horizontal component
//! (mirrored at the side walls). Every particle within `radius` of the step's midpoint (or of
//! its start, with [`Rule::Start`]) moves by `−w` times the spot's displacement. The spot
//! leaves when a step finds no particle: it has reached the free surface. Spots do not
//! interact; each one climbs the whole packing, in injection order (like the voids of the void
//! model), drawing from a random stream of its own; the clock lives in Python.
//!
//! Particles are confined by the side walls and the floor (spots would otherwise push them
//! through); one whose centre drops below z = 0 over the orifice leaves, or with reinsertion
//! is dropped back onto the top of the packing at a random lateral position and rolls into a
//! stable pocket ([`deposit`]): the particles that left during an epoch (of [`EPOCH`] spots,
//! or fewer where the caller ends it: at a snapshot) rain back when its last spot has left, in
//! the order they left, from the model's own stream.
//!
//! A spot's steps are drawn one by one and applied in batches: the particles move in their
//! cells' slots ([`store`]) and are filed anew once a batch. With `relax` a batch is the
//! `relax.every` steps (`relax.floor_every` near the floor, and a spot's last) between two
//! elastic relaxations, each around the batch's path ([`crate::spot::relax`], docs/physics.md
//! §7), which keep the packing valid; without, [`BASIC_BATCH`] steps.
//!
//! With several threads the spots of an epoch climb at once, each one far enough below the one
//! before it ([`SpotModel::lag_steps`]) that neither moves a particle or changes a cell that the
//! other reads or changes: the result is the one of the spots climbing one after another, bit
//! for bit, for any number of threads. Each thread climbs the spots through its own band of
//! heights, so that the cells there stay in its core's cache.

pub mod deposit;
pub mod packing;
pub mod relax;
pub mod simd;
pub mod store;

use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering::*};

use crate::cells::CellGrid;
use crate::geometry::Container;
use crate::rng::Stream;
use deposit::Deposit;
use relax::{Relax, Relaxer};
use store::Store;

/// Which point of a spot's step selects the particles it moves.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Rule {
    /// The midpoint: the mean flow converges towards the orifice and conserves volume.
    Midpoint,
    /// The start point: particle increments are independent, `b_p = w b_s` exactly, but the
    /// lateral spot flux carries no particles.
    Start,
}

#[derive(Clone, Debug)]
pub struct SpotConfig {
    pub container: Container,
    pub dim: usize,
    pub radius: f64,
    pub b_s: f64,
    pub dz: f64,
    pub w: f64,
    pub rule: Rule,
    pub reinsert: bool,
    pub relax: Option<Relax>,
    /// Top of the neighbour grid, and a height no spot climbs past (a safety net): set it
    /// well above the packing, which may rise as reinserted particles settle.
    pub ceiling: f64,
    pub seed: u64,
}

#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct SpotCounters {
    pub spots: u64,
    pub spot_steps: u64,
    pub particle_moves: u64,
    pub discharged: u64,
    /// Particles moved by relaxation steps.
    pub relax_moves: u64,
}

impl SpotCounters {
    fn add(&mut self, o: &SpotCounters) {
        self.spots += o.spots;
        self.spot_steps += o.spot_steps;
        self.particle_moves += o.particle_moves;
        self.discharged += o.discharged;
        self.relax_moves += o.relax_moves;
    }
}

const GONE: f64 = f64::NAN;

/// Spots in an epoch: those that may climb at once; what they drain rains back after them
/// (~0.7 particles a spot in the correlation silo: the surface waits for ~11).
pub const EPOCH: u64 = 16;

/// Steps a spot climbs between two looks at the spot above it (with several threads): 4 was
/// 0.96-0.97 of 8's time at two threads on the 20k bed, 2 and 16 no better (RESULTS.md).
const CHUNK: usize = 4;

/// Steps of a batch without relaxation: the particles they move are filed anew together.
const BASIC_BATCH: usize = 16;

/// A batch also ends once its particles may have moved this far (d), `w` times the spot's
/// path: a step reads the cells within the spot's radius plus that of its centre.
const MAX_TRAVEL: f64 = 0.5;

/// How far the floor may lift a particle that a step moves from over the orifice (below
/// z = 0.5) to over the floor: the steps read that much further near the floor.
const FLOOR_LIFT: f64 = 0.5;

#[derive(Clone, Debug)]
pub struct SpotModel {
    cfg: SpotConfig,
    /// Centres, `dim` per particle; NaN once a particle has left for good.
    pos: Vec<f64>,
    /// The packing: the particles filed by cell, with their positions (`pos` is brought up to
    /// date from them at the end of each call).
    cells: Store,
    /// The stream of reinsertion (each spot draws from its own: [`spot_stream`]).
    rng: Stream,
    /// Particles that left during this epoch, to rain back in this order.
    departed: Vec<u32>,
    /// Climbs' scratch space, kept from one epoch to the next.
    spare: Vec<Climb>,
    /// The relaxation's scratch space, one per thread: a spot may climb on another thread
    /// than its last chunk's, the scratch stays in its core's cache.
    relaxers: Vec<Relaxer>,
    threads: usize,
    /// Chunks climbed while a spot above was still climbing (with several threads): how much
    /// the spots overlapped in time.
    pub overlapped_chunks: u64,
    /// Tests: climb the spots together even on one thread, the youngest first (the most
    /// interleaved of the orders that give the same result).
    interleave: bool,
    /// Tests: the scans one candidate at a time even where AVX2 runs them four at a time.
    scalar: bool,
    pub counters: SpotCounters,
}

/// The packing, as one climb reads and changes it.
struct Silo<'a> {
    cfg: &'a SpotConfig,
    pos: &'a mut [f64],
    cells: &'a mut Store,
    /// The climbing thread's relaxation (with `relax`).
    relaxer: Option<&'a mut Relaxer>,
}

/// One spot's climb: where it is, its random stream, its current batch, and scratch space.
#[derive(Clone, Debug)]
struct Climb {
    rng: Stream,
    s: [f64; 3],
    /// Steps drawn (the batch's included).
    steps: usize,
    done: bool,
    /// The current batch: the steps drawn since the last one was applied, each step's centre
    /// and the particles' move (`−w` times the spot's displacement).
    batch: Vec<[[f64; 3]; 2]>,
    /// How far the batch may have moved a particle: the sum of its steps' move lengths.
    travel: f64,
    /// The batch's marked slots, in the order they were first marked, and the slots (and
    /// positions before) of the particles that left during its steps.
    touched: Vec<u32>,
    left: Vec<(u32, [f64; 3])>,
    /// Scratch: a step's hits.
    hits: Vec<u32>,
    /// Particles that left, in order (with `reinsert`, to rain back).
    departed: Vec<u32>,
    counters: SpotCounters,
}

/// The random stream of spot number `n` of a model seeded with `seed`.
fn spot_stream(seed: u64, n: u64) -> Stream {
    // SplitMix64's finaliser: neighbouring numbers give unrelated seeds, none of them `seed`'s
    let mut z = seed ^ n.wrapping_add(1).wrapping_mul(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    Stream::new(z ^ (z >> 31))
}

impl SpotModel {
    pub fn new(cfg: SpotConfig, positions: Vec<f64>) -> Result<Self, String> {
        let dim = cfg.dim;
        if !(dim == 2 || dim == 3) || positions.len() % dim != 0 {
            return Err(format!("positions must hold {dim} numbers per particle"));
        }
        let n = positions.len() / dim;
        let (lo, hi) = cfg.container.bounds(dim, cfg.ceiling);
        // cells of one spot radius: the spot's search and the relaxation's gathering (which
        // then sorts what it gathered into a fine grid of its own) visit few of them
        let mut cells = Store::new(CellGrid::new(&lo, &hi, cfg.radius.max(1.0)), n);
        for p in 0..n {
            let x = &positions[p * dim..(p + 1) * dim];
            if x.iter().all(|v| v.is_finite()) {
                cells.insert(p as u32, x);
            }
        }
        let rng = Stream::new(cfg.seed);
        Ok(SpotModel {
            cfg,
            pos: positions,
            cells,
            rng,
            departed: Vec::new(),
            spare: Vec::new(),
            relaxers: Vec::new(),
            threads: 1,
            overlapped_chunks: 0,
            interleave: false,
            scalar: false,
            counters: SpotCounters::default(),
        })
    }

    /// Threads the spots of an epoch climb on (0: one per core, as DEM's pool); the results do
    /// not depend on it.
    pub fn set_threads(&mut self, threads: usize) {
        self.threads = if threads == 0 { std::thread::available_parallelism().map_or(1, |n| n.get()) } else { threads };
    }

    pub fn threads(&self) -> usize {
        self.threads
    }

    pub fn n_particles(&self) -> usize {
        self.pos.len() / self.cfg.dim
    }

    pub fn n_inside(&self) -> usize {
        (0..self.n_particles()).filter(|&p| self.cells.contains(p as u32)).count()
    }

    pub fn positions(&self) -> &[f64] {
        &self.pos
    }

    /// Inject `n` spots one after another; returns how many entered (0 with a closed floor).
    /// An epoch ends at every multiple of [`EPOCH`] spots, and at the end of a call with
    /// `rain_back`: so calls without it change nothing (until then, particles that left wait
    /// below the orifice, in the state).
    pub fn inject(&mut self, n: u64, rain_back: bool) -> u64 {
        if self.cfg.container.orifice_width <= 0.0 {
            return 0;
        }
        let mut left = n;
        while left > 0 {
            let e = left.min(EPOCH - self.counters.spots % EPOCH) as usize;
            // (the cells may grow only here, while no spot climbs)
            self.cells.make_room();
            if self.scalar {
                self.cells.avx2 = false;
            }
            if let Some(r) = self.cfg.relax {
                while self.relaxers.len() < self.threads.max(1) {
                    self.relaxers.push(Relaxer::new(r, self.cfg.dim, self.cfg.radius, self.cfg.container.clone()));
                }
            }
            if self.scalar {
                self.relaxers.iter_mut().for_each(|r| r.avx2 = false);
            }
            let mut climbs: Vec<Climb> = (0..e as u64).map(|k| {
                let mut c = self.spare.pop().unwrap_or_else(Climb::new);
                c.start(&self.cfg, self.counters.spots + k);
                c
            }).collect();
            let mut relaxers = std::mem::take(&mut self.relaxers);
            if (self.threads > 1 || self.interleave) && e > 1 {
                self.climb_together(&mut climbs, &mut relaxers);
            } else {
                let mut silo = self.silo(relaxers.first_mut());
                for c in climbs.iter_mut() {
                    c.advance(&mut silo, usize::MAX);
                }
            }
            self.relaxers = relaxers;
            for c in climbs.iter_mut() {
                self.counters.add(&c.counters);
                self.departed.append(&mut c.departed);
            }
            self.spare.append(&mut climbs);
            left -= e as u64;
            if self.counters.spots % EPOCH == 0 || (rain_back && left == 0) {
                self.rain_back();
            }
        }
        // the climbs moved the particles in the cells only (a write to the particle array per
        // move cost 3 % of the run, the array being larger than the cache)
        self.cells.copy_positions(&mut self.pos);
        n
    }

    /// End the epoch: the particles that left in it rain back, in the order they left.
    fn rain_back(&mut self) {
        let departed = std::mem::take(&mut self.departed);
        for &p in &departed {
            self.reinsert(p as usize);
        }
        self.departed = departed;
        self.departed.clear();
    }

    fn silo<'a>(&'a mut self, relaxer: Option<&'a mut Relaxer>) -> Silo<'a> {
        Silo { cfg: &self.cfg, pos: &mut self.pos, cells: &mut self.cells, relaxer }
    }

    /// How many steps a spot keeps below the first step that the one before it has not yet
    /// applied (its batch's first): then, climbing at the same pace, the two never read or
    /// write the same particles or cells, even `CHUNK` steps apart. A spot that has applied
    /// its steps up to height h touches nothing below h less its `reach` from then on; one
    /// that climbs a chunk from step p applies steps up to (p + `CHUNK`) `dz` (its own `dz`
    /// included). What each reads and what it writes around its steps: the steps' balls and
    /// the relaxation's halo are read; the particles of the steps' balls and of the relaxed
    /// ball are moved and filed anew; each widened by how far the batch may have moved a
    /// particle out of its cell. Reads may overlap; a read and a write, or two writes, may not,
    /// down to the cells (their rows are `size` tall).
    pub fn lag_steps(&self) -> usize {
        let cfg = &self.cfg;
        let (read, write) = match cfg.relax {
            Some(r) => (relax::halo(cfg.radius, r.reach), cfg.radius + r.reach),
            None => (cfg.radius, cfg.radius),
        };
        // a batch's particles move up to MAX_TRAVEL, and one step further (no longer than the
        // container's diagonal, mirrored at the walls): the steps and the relaxation look that
        // much beyond their balls. Near the floor (the spot below, whose lag keeps the one
        // above far from it) they may lift a particle FLOOR_LIFT too.
        let step = (cfg.dz.powi(2) + cfg.container.width.powi(2) + cfg.container.depth.powi(2)).sqrt();
        let drift = MAX_TRAVEL + cfg.w * step;
        let (read_above, write_above) = (read + drift, write + drift);
        let (read_below, write_below) = (read_above + FLOOR_LIFT, write_above + FLOOR_LIFT);
        // + 0.5 d: the particles' own moves meanwhile (w dz a step, and the relaxation's pushes)
        let apart = (read_below + write_above).max(write_below + read_above) + self.cells.grid.size + 0.5;
        // and the spot above clear of the floor's lift (its steps at least `lag` dz up)
        let apart = apart.max(cfg.radius + drift + FLOOR_LIFT + cfg.dz);
        // saturating: a huge w or reach (an infinite apart) is no lag at all, not a short one
        ((apart / cfg.dz).ceil() as usize).saturating_add(CHUNK)
    }

    /// Climb the spots at once on `self.threads` threads: each takes the oldest spot in its band
    /// of heights that may move on (the one above it, if still climbing, has applied its steps
    /// [`SpotModel::lag_steps`] beyond those this one will have drawn), for `CHUNK` steps.
    fn climb_together(&mut self, climbs: &mut [Climb], relaxers: &mut [Relaxer]) {
        const DONE: usize = usize::MAX;
        let (e, lag) = (climbs.len(), self.lag_steps());
        // steps drawn, and the first of them not yet applied (the batch's), by spot
        let progress: Vec<AtomicUsize> = (0..e).map(|_| AtomicUsize::new(0)).collect();
        let front: Vec<AtomicUsize> = (0..e).map(|_| AtomicUsize::new(0)).collect();
        let busy: Vec<AtomicBool> = (0..e).map(|_| AtomicBool::new(false)).collect();
        let first_live = AtomicUsize::new(0);
        let failed = AtomicBool::new(false);
        let overlapped = std::sync::atomic::AtomicU64::new(0);
        let youngest_first = self.interleave;
        let shared = &Shared { model: self as *mut SpotModel, climbs: climbs.as_mut_ptr() };
        // no more threads than spots can climb at once: one per lag in the packing's height (at
        // most half the ceiling), the others would only spin
        let room = 1 + (0.5 * self.cfg.ceiling / (lag as f64 * self.cfg.dz)).ceil() as usize;
        let n_threads = self.threads.min(e).min(room);
        // Each thread climbs the spots while they are in its band of heights, `lag` steps a
        // band from the floor (the last band up to the top): every spot passes the same column,
        // and a band's cells then stay in one core's cache instead of moving to the other
        // core's with every spot. A thread idle for a while takes whatever may move on.
        const PATIENCE: u32 = 64;
        let band = |p: usize| (p / lag.max(1)).min(n_threads - 1);
        let work = |me: usize, mut relaxer: Option<&mut Relaxer>| {
            let _guard = FailGuard(&failed);
            let mut idle = 0u32;
            loop {
                let first = first_live.load(Acquire);
                if first >= e || failed.load(Relaxed) {
                    return;
                }
                // the oldest spot in this thread's band that may move on, else (when idle long
                // enough) the oldest of any; the youngest, to test the interleaving
                let (mut mine, mut any) = (None, None);
                // the first step that the nearest older spot still climbing has not applied
                let mut above = None;
                for k in first..e {
                    let p = progress[k].load(Acquire);
                    if p == DONE {
                        continue;
                    }
                    let free = above.is_none_or(|f: usize| f >= p.saturating_add(lag));
                    if free && !busy[k].load(Relaxed) {
                        let pick = Some((k, p, above.is_some()));
                        if youngest_first {
                            any = pick;
                        } else {
                            any = any.or(pick);
                            if band(p) == me {
                                mine = pick;
                                break;
                            }
                        }
                    }
                    above = Some(front[k].load(Acquire));
                }
                let pick = if youngest_first || idle >= PATIENCE { mine.or(any) } else { mine };
                let mut moved = false;
                if let Some((k, p, below_another)) = pick {
                    if !busy[k].swap(true, Acquire) {
                        if progress[k].load(Acquire) == p {
                            // SAFETY: `busy[k]` gives this thread spot k alone; every spot still
                            // climbing above it has applied its steps at least `lag` beyond p,
                            // and climbs only on, so the particles, cells and marks this chunk
                            // writes are ones no other thread reads or writes meanwhile, and
                            // those it reads no other thread writes (`lag_steps`). The progress
                            // and front stores (Release) and loads (Acquire) order each chunk
                            // after the chunks it follows.
                            let (model, c) = unsafe { shared.get(k) };
                            c.advance(&mut model.silo(relaxer.as_deref_mut()), p + CHUNK);
                            if below_another {
                                overlapped.fetch_add(1, Relaxed);
                            }
                            front[k].store(c.steps - c.batch.len(), Release);
                            progress[k].store(if c.done { DONE } else { c.steps }, Release);
                            if c.done {
                                let mut f = first;
                                while f < e && progress[f].load(Acquire) == DONE {
                                    f += 1;
                                }
                                first_live.fetch_max(f, AcqRel);
                            }
                            moved = true;
                        }
                        busy[k].store(false, Release);
                    }
                }
                if moved {
                    idle = 0;
                } else {
                    idle = idle.saturating_add(1);
                    if idle < PATIENCE {
                        std::hint::spin_loop();
                    } else {
                        std::thread::yield_now();
                    }
                }
            }
        };
        let mut relaxers = relaxers.iter_mut();
        let first = relaxers.next();
        std::thread::scope(|scope| {
            for me in 1..n_threads {
                let relaxer = relaxers.next();
                scope.spawn(move || work(me, relaxer));
            }
            work(0, first);
        });
        self.overlapped_chunks += overlapped.into_inner();
    }

    /// Rain particle `p` (which has left) back onto the packing: dropped straight down at a
    /// random lateral position, it rolls over the particles it touches (which stay put) into a
    /// stable pocket ([`deposit`]: on three supports, two in 2D, a wall or the floor among them
    /// where it meets one). Of a few tries the lowest pocket wins (the surface then stays as
    /// level as a poured one; dropping it where it left would stack a tower over the orifice).
    fn reinsert(&mut self, p: usize) {
        let dim = self.cfg.dim;
        let c = &self.cfg.container;
        let deposit = Deposit::new(&self.cells, c, dim);
        let (mut best, mut drop) = ([0.0, 0.0, f64::INFINITY], [0.0; 3]);
        for _ in 0..REINSERT_TRIES {
            let x = (c.half_width() - 0.5) * (2.0 * self.rng.uniform() - 1.0);
            let y = if dim == 3 { (0.5 * c.depth - 0.5) * (2.0 * self.rng.uniform() - 1.0) } else { 0.0 };
            let (first, rest) = deposit.settle(x, y);
            if rest[2] < best[2] {
                (best, drop) = (rest, first);
            }
        }
        // (the roll's contacts are exact to rounding; should one ever end in an overlap, the
        // first contact of the drop, which overlaps nothing, is taken instead)
        if !deposit.clear(best, 1e-6) {
            best = drop;
        }
        let slot = &mut self.pos[p * dim..(p + 1) * dim];
        slot[0] = best[0];
        if dim == 3 {
            slot[1] = best[1];
        }
        slot[dim - 1] = best[2];
        self.cells.insert(p as u32, &self.pos[p * dim..(p + 1) * dim]);
    }
}

/// The model and the climbs, shared by the threads of [`SpotModel::climb_together`].
struct Shared {
    model: *mut SpotModel,
    climbs: *mut Climb,
}
// SAFETY: the threads touch disjoint parts through these (see `climb_together`).
unsafe impl Sync for Shared {}
unsafe impl Send for Shared {}

impl Shared {
    /// The model and climb `k`.
    ///
    /// # Safety
    /// The caller must hold climb `k` alone and touch only what no other thread touches.
    #[allow(clippy::mut_from_ref)]
    unsafe fn get(&self, k: usize) -> (&mut SpotModel, &mut Climb) {
        (&mut *self.model, &mut *self.climbs.add(k))
    }
}

/// Tells the other threads to stop if this one panics (they would wait for its spot forever).
struct FailGuard<'a>(&'a AtomicBool);

impl Drop for FailGuard<'_> {
    fn drop(&mut self) {
        if std::thread::panicking() {
            self.0.store(true, Relaxed);
        }
    }
}

impl Climb {
    fn new() -> Self {
        Climb {
            rng: Stream::new(0),
            s: [0.0; 3],
            steps: 0,
            done: false,
            batch: Vec::new(),
            travel: 0.0,
            touched: Vec::new(),
            left: Vec::new(),
            hits: Vec::new(),
            departed: Vec::new(),
            counters: SpotCounters::default(),
        }
    }

    /// Spot number `n`, at its entry point.
    fn start(&mut self, cfg: &SpotConfig, n: u64) {
        self.rng = spot_stream(cfg.seed, n);
        self.s = entry_point(cfg, &mut self.rng);
        self.steps = 0;
        self.done = false;
        self.batch.clear();
        self.travel = 0.0;
        self.departed.clear();
        self.counters = SpotCounters { spots: 1, ..SpotCounters::default() };
    }

    /// Steps in a batch that ends at `end`: `relax.every` (`relax.floor_every` near the
    /// floor), or [`BASIC_BATCH`] without relaxation.
    fn batch_len(cfg: &SpotConfig, end: &[f64; 3]) -> usize {
        match cfg.relax {
            Some(r) if relax::near_floor(&cfg.container, cfg.dim, cfg.radius, r.reach, end) => {
                r.floor_every.clamp(1, r.every.max(1))
            }
            Some(r) => r.every.max(1),
            None => BASIC_BATCH,
        }
    }

    /// Climb on until the spot has drawn `until` steps in all, or has left. The steps are drawn
    /// one by one and applied a batch at a time.
    fn advance(&mut self, silo: &mut Silo, until: usize) {
        let cfg = silo.cfg;
        let dim = cfg.dim;
        while !self.done && self.steps < until {
            let s = self.s;
            if s[dim - 1] >= cfg.ceiling {
                self.apply_batch(silo);
                self.done = true;
                break;
            }
            let end = step_end(cfg, &mut self.rng, s);
            let mut centre = [0.0; 3];
            let mut shift = [0.0; 3];
            for a in 0..dim {
                shift[a] = cfg.w * (end[a] - s[a]);
                centre[a] = if cfg.rule == Rule::Midpoint { 0.5 * (s[a] + end[a]) } else { s[a] };
            }
            self.steps += 1;
            self.batch.push([centre, shift]);
            self.s = end;
            self.travel += shift.iter().map(|v| v * v).sum::<f64>().sqrt();
            if self.batch.len() >= Self::batch_len(cfg, &end) || self.travel >= MAX_TRAVEL {
                self.apply_batch(silo);
            }
        }
    }

    /// Apply the batch: each step moves every particle within `radius` of its centre; the
    /// first that finds none has reached the free surface, and the spot leaves. Then (with
    /// `relax`) one elastic relaxation around the middle of the batch's path as drawn (in a
    /// spot's last batch, steps after the one that found none included), the block the
    /// particles the batch moved. (A ball that holds every step's spot relaxes far more
    /// particles and compacts the packing more: benchmarks/RESULTS.md.) The particles move in
    /// their cells' slots and are filed anew once, at the end.
    fn apply_batch(&mut self, silo: &mut Silo) {
        if self.batch.is_empty() {
            return;
        }
        let cfg = silo.cfg;
        let dim = cfg.dim;
        let travel = self.travel;
        let lowest = self.batch.iter().map(|[c, _]| c[dim - 1]).fold(f64::INFINITY, f64::min);
        let lift = if lowest < cfg.radius + travel + FLOOR_LIFT { FLOOR_LIFT } else { 0.0 };
        let reach = cfg.radius + travel + lift + 1e-9;
        let mut moved = false;
        for [c, shift] in &self.batch {
            self.counters.spot_steps += 1;
            let hits = silo.cells.displace(&cfg.container, c, reach, cfg.radius, shift, &mut self.hits, &mut self.touched, &mut self.left);
            self.counters.particle_moves += hits as u64;
            if hits == 0 {
                self.done = true; // nothing left above: the spot has reached the free surface
                break;
            }
            moved = true;
        }
        if moved {
            if let Some(relaxer) = silo.relaxer.as_deref_mut() {
                let (first, last) = (self.batch[0][0], self.batch[self.batch.len() - 1][0]);
                let mut mid = [0.0; 3];
                for a in 0..dim {
                    mid[a] = 0.5 * (first[a] + last[a]);
                }
                self.counters.relax_moves += relaxer.relax(silo.cells, &mid, travel + lift, &mut self.touched) as u64;
            }
        }
        let before = self.departed.len();
        silo.cells.finish_batch(&cfg.container, &mut self.touched, &mut self.left, silo.pos, &mut self.departed);
        self.counters.discharged += (self.departed.len() - before) as u64;
        if !cfg.reinsert {
            for q in self.departed.drain(before..) {
                silo.pos[q as usize * dim..(q as usize + 1) * dim].iter_mut().for_each(|v| *v = GONE);
            }
        }
        self.batch.clear();
        self.travel = 0.0;
    }
}

/// Where a spot at `s` steps to: up by `dz`, sideways by a Gaussian of variance `2 b_s dz` per
/// horizontal component, mirrored at the walls.
fn step_end(cfg: &SpotConfig, rng: &mut Stream, s: [f64; 3]) -> [f64; 3] {
    let (dim, walls) = (cfg.dim, [cfg.container.half_width(), 0.5 * cfg.container.depth]);
    let sigma = (2.0 * cfg.b_s * cfg.dz).sqrt();
    let mut end = s;
    let (g0, g1) = rng.normal_pair();
    for (a, g) in [g0, g1].into_iter().enumerate().take(dim - 1) {
        end[a] = mirror(s[a] + sigma * g, walls[a]);
    }
    end[dim - 1] = s[dim - 1] + cfg.dz;
    end
}

/// A uniform random point of the orifice, on the floor.
fn entry_point(cfg: &SpotConfig, rng: &mut Stream) -> [f64; 3] {
    let c = &cfg.container;
    let r = 0.5 * c.orifice_width;
    let mut s = [0.0; 3];
    match (cfg.dim, c.orifice_shape) {
        (2, _) => s[0] = r * (2.0 * rng.uniform() - 1.0),
        (_, crate::geometry::OrificeShape::Slit) => {
            s[0] = r * (2.0 * rng.uniform() - 1.0);
            s[1] = 0.5 * c.depth * (2.0 * rng.uniform() - 1.0);
        }
        (_, crate::geometry::OrificeShape::Circle) => loop {
            let (x, y) = (2.0 * rng.uniform() - 1.0, 2.0 * rng.uniform() - 1.0);
            if x * x + y * y < 1.0 {
                s[0] = r * x;
                s[1] = r * y;
                break;
            }
        },
    }
    s
}

/// Lateral positions tried when a particle is reinserted; the lowest resting place wins.
const REINSERT_TRIES: usize = 8;

/// Reflect a coordinate into `[-wall, wall]`.
#[inline]
fn mirror(mut x: f64, wall: f64) -> f64 {
    loop {
        if x > wall {
            x = 2.0 * wall - x;
        } else if x < -wall {
            x = -2.0 * wall - x;
        } else {
            return x;
        }
    }
}

/// Everything a [`SpotModel`] changes as it runs: positions, the order of the particles in
/// their cells (it sets the order of moves), the particles waiting to rain back, counters and
/// the reinsertion's random stream (a spot's own follows from its number).
/// [`SpotModel::set_state`] of it continues bit for bit (checkpoints).
#[derive(Clone, Debug, PartialEq)]
pub struct SpotState {
    pub pos: Vec<f64>,
    pub cell_order: Vec<u32>,
    /// Particles that left in the current epoch, to rain back at its end.
    pub departed: Vec<u32>,
    pub counters: SpotCounters,
    pub rng: crate::rng::StreamState,
}

impl SpotModel {
    pub fn state(&self) -> SpotState {
        SpotState {
            pos: self.pos.clone(),
            cell_order: self.cells.members_in_order(),
            departed: self.departed.clone(),
            counters: self.counters,
            rng: self.rng.state(),
        }
    }

    /// Restore a state of a model built from the same configuration.
    pub fn set_state(&mut self, s: SpotState) -> Result<(), String> {
        let dim = self.cfg.dim;
        let n = self.n_particles();
        if s.pos.len() != self.pos.len() {
            return Err(format!("state: {} coordinates, the model has {}", s.pos.len(), self.pos.len()));
        }
        let mut cells = Store::new(self.cells.grid.clone(), n);
        for &q in &s.cell_order {
            let p = q as usize;
            if p >= n || cells.contains(q) {
                return Err(format!("state: particle {q} is out of range or listed twice"));
            }
            cells.insert(q, &s.pos[p * dim..(p + 1) * dim]);
        }
        let mut waiting = vec![false; n];
        for &q in &s.departed {
            let p = q as usize;
            if p >= n || cells.contains(q) || waiting[p] || !self.cfg.reinsert {
                return Err(format!("state: departed particle {q} is out of range, in the packing or listed twice"));
            }
            waiting[p] = true;
        }
        self.cells = cells;
        self.departed = s.departed;
        self.pos = s.pos;
        self.counters = s.counters;
        self.rng = Stream::from_state(s.rng);
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::OrificeShape;
    use crate::spot::packing::random_packing;

    fn model(dim: usize, rule: Rule, reinsert: bool, orifice: f64, seed: u64) -> SpotModel {
        let container = Container { width: 20.0, depth: 8.0, orifice_shape: OrificeShape::Slit, orifice_width: orifice };
        let phi = if dim == 3 { 0.58 } else { 0.78 };
        let packing = random_packing(&container, dim, 14.0, phi, 0.02, 1200, seed);
        let cfg = SpotConfig { container, dim, radius: 2.5, b_s: 1.0, dz: 0.2, w: 0.05, rule, reinsert,
                               relax: None, ceiling: 40.0, seed };
        SpotModel::new(cfg, packing.positions).unwrap()
    }

    #[test]
    fn mirror_reflects_into_the_box() {
        assert_eq!(mirror(1.0, 2.0), 1.0);
        assert_eq!(mirror(2.5, 2.0), 1.5);
        assert_eq!(mirror(-2.5, 2.0), -1.5);
        assert_eq!(mirror(9.0, 2.0), 1.0);
    }

    #[test]
    fn particles_are_conserved_and_stay_inside() {
        for dim in [2, 3] {
            for reinsert in [false, true] {
                let mut m = model(dim, Rule::Midpoint, reinsert, 6.0, 1);
                let n = m.n_particles();
                m.inject(300, true);
                let inside = (m.n_inside() + m.departed.len()) as u64; // some wait to rain back
                assert_eq!(inside + if reinsert { 0 } else { m.counters.discharged }, n as u64);
                assert!(m.counters.discharged > 0, "dim {dim}: nothing drained");
                for p in 0..n {
                    let x = &m.pos[p * dim..(p + 1) * dim];
                    if x[0].is_nan() || m.departed.contains(&(p as u32)) {
                        continue; // gone, or below the orifice until the epoch ends
                    }
                    assert!(x[0].abs() <= 9.5 + 1e-12 && x[dim - 1] >= -1e-12);
                }
            }
        }
    }

    #[test]
    fn same_seed_same_state_and_closed_floor_does_nothing() {
        let (mut a, mut b) = (model(3, Rule::Midpoint, true, 6.0, 4), model(3, Rule::Midpoint, true, 6.0, 4));
        a.inject(50, true);
        b.inject(50, true);
        assert!(a.pos.iter().zip(&b.pos).all(|(x, y)| x.to_bits() == y.to_bits()));
        let mut c = model(2, Rule::Midpoint, false, 0.0, 1);
        let before = c.pos.clone();
        assert_eq!(c.inject(10, true), 0);
        assert_eq!(before, c.pos);
    }

    /// The spot model as docs/physics.md §3 states it, one spot after another, with none of
    /// the engine's machinery (cells, slots, batches, four-wide scans): every step (the
    /// engine's own draw) moves every particle strictly within the radius of its centre,
    /// confined; below the floor it leaves. Returns (particle moves, steps applied).
    fn naive_spots(cfg: &SpotConfig, pos: &mut [f64], spots: u64) -> (u64, u64) {
        let dim = cfg.dim;
        let (mut moves, mut steps) = (0, 0);
        for n in 0..spots {
            let mut rng = spot_stream(cfg.seed, n);
            let mut s = entry_point(cfg, &mut rng);
            while s[dim - 1] < cfg.ceiling {
                let end = step_end(cfg, &mut rng, s);
                let pick = |a: usize| if cfg.rule == Rule::Midpoint { 0.5 * (s[a] + end[a]) } else { s[a] };
                let mut hits = 0;
                for x in pos.chunks_exact_mut(dim).filter(|x| x[0].is_finite()) {
                    if (0..dim).map(|a| (x[a] - pick(a)).powi(2)).sum::<f64>() < cfg.radius * cfg.radius {
                        for a in 0..dim {
                            x[a] -= cfg.w * (end[a] - s[a]);
                        }
                        cfg.container.confine(x, 0.5);
                        if x[dim - 1] < 0.0 {
                            x.iter_mut().for_each(|v| *v = GONE);
                        }
                        hits += 1;
                    }
                }
                steps += 1;
                moves += hits;
                s = end;
                if hits == 0 {
                    break;
                }
            }
        }
        (moves, steps)
    }

    #[test]
    fn the_engine_moves_exactly_the_particles_the_model_says() {
        // Bit for bit against the naive model, both rules, 2D and 3D: each step's hits come from
        // the cells' slots, four at a time, and batches file the particles anew once; none of that may change
        // which particles move or where to.
        for (dim, rule) in [(2, Rule::Midpoint), (3, Rule::Midpoint), (3, Rule::Start)] {
            let mut m = model(dim, rule, false, 6.0, 2);
            let mut want = m.pos.clone();
            let (moves, steps) = naive_spots(&m.cfg, &mut want, 40);
            m.inject(40, true);
            assert!(moves > 10_000 && m.counters.discharged > 0, "dim {dim}: {moves} moves");
            assert_eq!((m.counters.particle_moves, m.counters.spot_steps), (moves, steps), "dim {dim} {rule:?}");
            assert!(m.pos.iter().zip(&want).all(|(a, b)| a.to_bits() == b.to_bits()), "dim {dim} {rule:?}");
        }
    }

    #[test]
    fn relaxing_every_kth_step_keeps_the_packing_valid_and_resumes_bit_for_bit() {
        // w as in the correlation silo's scenarios (the helper's 0.05 overlaps 5 times as fast)
        let relaxed = |every: Option<usize>, seed| {
            let mut m = model(3, Rule::Midpoint, true, 6.0, seed);
            m.cfg.w = 0.01;
            m.cfg.relax = every.map(|every| Relax { strength: 0.8, reach: 1.0, tolerance: 0.0, every, floor_every: every });
            m
        };
        // fraction of the particles overlapping a neighbour by more than 0.1 d
        let overlapping = |m: &SpotModel| {
            let (p, n) = (m.positions(), m.n_particles());
            let bad = (0..n).filter(|&i| (0..n).any(|j| {
                j != i && (0..3).map(|a| (p[3 * i + a] - p[3 * j + a]).powi(2)).sum::<f64>() < 0.81
            })).count();
            bad as f64 / n as f64
        };
        let (mut basic, mut every4) = (relaxed(None, 5), relaxed(Some(4), 5));
        basic.inject(400, true);
        every4.inject(400, true);
        assert!(every4.counters.discharged > 0 && every4.counters.relax_moves > 0);
        // the basic model's blocks overlap their surroundings; relaxing every 4th step undoes it
        let (b, r) = (overlapping(&basic), overlapping(&every4));
        assert!(b > 0.2 && r < 0.01, "{b} {r}");
        let mut b = relaxed(Some(4), 5);
        b.inject(170, false); // an epoch not over: its departed particles are in the state
        let mut c = relaxed(Some(4), 5);
        c.set_state(b.state()).unwrap();
        c.inject(230, true);
        assert_eq!(every4.state(), c.state());
    }

    #[test]
    fn threads_and_calls_change_nothing() {
        // tall enough (50 d) for spots to climb at once: each waits for the one above it to
        // have applied its steps `lag_steps` ahead (~13 d bare, ~15 d relaxed)
        for (dim, relax) in [(2, None), (3, Some(4))] {
            let run = |threads: usize, interleave: bool, calls: &[u64]| {
                let container = Container { width: 14.0, depth: 6.0, orifice_shape: OrificeShape::Circle, orifice_width: 5.0 };
                let phi = if dim == 3 { 0.58 } else { 0.78 };
                let packing = random_packing(&container, dim, 50.0, phi, 0.02, 1200, 9);
                let cfg = SpotConfig { container, dim, radius: 2.5, b_s: 1.0, dz: 0.2, w: if relax.is_some() { 0.02 } else { 0.05 }, rule: Rule::Midpoint,
                                       reinsert: true, ceiling: 110.0, seed: 9,
                                       relax: relax.map(|every| Relax { strength: 0.8, reach: 1.0, tolerance: 0.0, every, floor_every: 2 }) };
                let mut m = SpotModel::new(cfg, packing.positions).unwrap();
                m.set_threads(threads);
                m.interleave = interleave;
                for (i, &n) in calls.iter().enumerate() {
                    m.inject(n, i + 1 == calls.len());
                }
                m
            };
            let one = run(1, false, &[40]);
            assert!(one.counters.discharged > 5 && (one.counters.relax_moves > 0 || relax.is_none()), "{:?}", one.counters);
            // one thread, the youngest spot first whenever it may move: spots far apart in
            // the order, at once, as much as the lag allows
            let mixed = run(1, true, &[40]);
            assert!(mixed.overlapped_chunks > 100, "dim {dim}: overlapped {} chunks", mixed.overlapped_chunks);
            assert_eq!(one.state(), mixed.state(), "dim {dim}, interleaved");
            for (threads, calls) in [(2, &[40][..]), (3, &[7, 20, 13][..])] {
                assert_eq!(one.state(), run(threads, false, calls).state(), "dim {dim}, {threads} threads, calls {calls:?}");
            }
        }
        // a w so large that spots could never climb at once: no lag, not a wrapped short one
        let mut m = model(3, Rule::Midpoint, true, 6.0, 1);
        m.cfg.w = 1e308;
        assert_eq!(m.lag_steps(), usize::MAX);
    }

    #[test]
    fn the_wide_scans_change_nothing() {
        // the step's hits, the relaxation's gather and its pairs found eight at a time
        // (AVX-512, where the CPU has it), four (AVX2) or one by one
        for dim in [2, 3] {
            let run = |scalar: bool, eight: bool| {
                let mut m = model(dim, Rule::Midpoint, true, 6.0, 6);
                m.cfg.w = 0.02;
                m.cfg.relax = Some(Relax { strength: 0.8, reach: 1.0, tolerance: 0.0, every: 6, floor_every: 2 });
                m.scalar = scalar;
                m.cells.avx512 &= eight;
                m.inject(150, true);
                m
            };
            let (widest, four, slow) = (run(false, true), run(false, false), run(true, false));
            assert!(widest.counters.discharged > 0 && widest.counters.relax_moves > 0);
            assert_eq!(widest.state(), slow.state(), "dim {dim}");
            assert_eq!(four.state(), slow.state(), "dim {dim}");
        }
    }

    /// A model of the particles `pos` (a bed that the tests only rain onto), with room for
    /// `extra` more, out of the packing, to rain back.
    fn bed(dim: usize, width: f64, depth: f64, mut pos: Vec<f64>, extra: usize) -> SpotModel {
        let container = Container { width, depth, orifice_shape: OrificeShape::Slit, orifice_width: 2.0 };
        pos.extend(std::iter::repeat_n(f64::NAN, extra * dim));
        let cfg = SpotConfig { container, dim, radius: 2.5, b_s: 1.0, dz: 0.2, w: 0.05, rule: Rule::Midpoint, reinsert: true,
                               relax: None, ceiling: 60.0, seed: 3 };
        SpotModel::new(cfg, pos).unwrap()
    }

    /// Whether a particle at `x` (`(x, y, z)`, y = 0 in 2D) rests in `m`'s packing, found
    /// without the roll's machinery: it overlaps nothing by more than 1e-7, and the up
    /// direction lies in the cone of its contacts' normals (the spheres, walls and floor within
    /// 1e-7 of it; some `dim` of them, by Carathéodory). Returns that and the spheres it touches.
    fn rests(m: &SpotModel, x: [f64; 3]) -> (bool, usize) {
        let (dim, c) = (m.cfg.dim, &m.cfg.container);
        let mut normals: Vec<[f64; 3]> = Vec::new();
        let mut overlap = false;
        for q in 0..m.n_particles() {
            if !m.cells.contains(q as u32) {
                continue;
            }
            let y = m.cells.position(q as u32);
            let y = if dim == 3 { y } else { [y[0], 0.0, y[1]] };
            let w = [x[0] - y[0], x[1] - y[1], x[2] - y[2]];
            let r = (w[0] * w[0] + w[1] * w[1] + w[2] * w[2]).sqrt();
            if r == 0.0 {
                continue; // itself
            }
            overlap |= r < 1.0 - 1e-7;
            if r < 1.0 + 1e-7 {
                normals.push([w[0] / r, w[1] / r, w[2] / r]);
            }
        }
        let balls = normals.len();
        let (wx, wy) = (c.half_width() - 0.5, 0.5 * c.depth - 0.5);
        for (gap, n) in [(wx - x[0], [-1.0, 0.0, 0.0]), (wx + x[0], [1.0, 0.0, 0.0]), (x[2] - 0.5, [0.0, 0.0, 1.0])]
            .into_iter().chain((dim == 3).then_some([(wy - x[1], [0.0, -1.0, 0.0]), (wy + x[1], [0.0, 1.0, 0.0])]).into_iter().flatten())
        {
            overlap |= gap < -1e-7;
            if gap < 1e-7 {
                normals.push(n);
            }
        }
        // up = sum of lambda_i n_i, lambda >= 0, over the subsets of `dim` contacts (in 2D the
        // (x, z) components)
        let det2 = |a: [f64; 3], b: [f64; 3]| a[0] * b[2] - a[2] * b[0];
        let det3 = |a: [f64; 3], b: [f64; 3], c: [f64; 3]| {
            a[0] * (b[1] * c[2] - b[2] * c[1]) - a[1] * (b[0] * c[2] - b[2] * c[0]) + a[2] * (b[0] * c[1] - b[1] * c[0])
        };
        let up = [0.0, 0.0, 1.0];
        let k = normals.len();
        let mut held = normals.iter().any(|n| n[2] > 1.0 - 1e-12); // the floor, or a sphere right below
        for i in 0..k {
            for j in i + 1..k {
                if dim == 2 {
                    let d = det2(normals[i], normals[j]);
                    if d.abs() > 1e-9 {
                        let (li, lj) = (det2(up, normals[j]) / d, det2(normals[i], up) / d);
                        held |= li >= -1e-9 && lj >= -1e-9;
                    }
                    continue;
                }
                for l in j + 1..k {
                    let (a, b, cc) = (normals[i], normals[j], normals[l]);
                    let d = det3(a, b, cc);
                    if d.abs() > 1e-9 {
                        let lam = [det3(up, b, cc) / d, det3(a, up, cc) / d, det3(a, b, up) / d];
                        held |= lam.iter().all(|&v| v >= -1e-9);
                    }
                }
            }
        }
        (held && !overlap, balls)
    }

    #[test]
    fn a_particle_rained_back_rolls_into_a_pocket() {
        // 3D: onto a triangular layer of spheres (spacing 1.05, not touching) on the floor, it
        // rests in a hollow on three of them, 0.5 + sqrt(1 - a^2/3) high; from any drop point
        // (near the walls: on spheres and a wall, or the floor); never overlapping
        let a = 1.05f64;
        let (width, depth) = (16.0, 8.0);
        let mut layer = Vec::new();
        for row in 0..8 {
            let y = -3.5 + row as f64 * a * 3f64.sqrt() / 2.0;
            let mut x = -7.5 + if row % 2 == 1 { 0.5 * a } else { 0.0 };
            while x <= 7.5 {
                layer.extend([x, y, 0.5]);
                x += a;
            }
        }
        let m = bed(3, width, depth, layer, 0);
        let deposit = Deposit::new(&m.cells, &m.cfg.container, 3);
        let pocket = 0.5 + (1.0 - a * a / 3.0).sqrt();
        let mut rng = Stream::new(1);
        let (mut inner, mut pieces_seen) = (0, 0);
        for _ in 0..400 {
            let (x, y) = (7.5 * (2.0 * rng.uniform() - 1.0), 3.5 * (2.0 * rng.uniform() - 1.0));
            let (drop, rest) = deposit.settle(x, y);
            let (held, balls) = rests(&m, rest);
            assert!(held, "dropped at ({x}, {y}): not at rest at {rest:?}");
            assert!(rest[2] <= drop[2] + 1e-12);
            pieces_seen += (rest != drop) as usize;
            if rest[0].abs() < 6.0 && rest[1].abs() < 1.5 {
                assert!((rest[2] - pocket).abs() < 1e-9 && balls == 3, "{rest:?} on {balls}, pocket {pocket}");
                inner += 1;
            }
        }
        assert!(inner > 100 && pieces_seen > 390, "{inner} {pieces_seen}");
        // 2D: onto a row of disks 1.2 apart, between two of them, 1.3 high
        let row: Vec<f64> = (0..14).flat_map(|i| [-7.8 + 1.2 * i as f64, 0.5]).collect();
        let m = bed(2, 17.0, 1.0, row, 0);
        let deposit = Deposit::new(&m.cells, &m.cfg.container, 2);
        for i in 0..300 {
            let x = -8.0 + 16.0 * (i as f64 + 0.5) / 300.0;
            let (_, rest) = deposit.settle(x, 0.0);
            let (held, balls) = rests(&m, rest);
            assert!(held, "dropped at {x}: not at rest at {rest:?}");
            if rest[0].abs() < 7.0 {
                assert!((rest[2] - 1.3).abs() < 1e-9 && balls == 2, "{rest:?} on {balls}");
            }
        }
        // a lone sphere (disk) on the floor: over it, down its side to the floor beside it
        for dim in [2, 3] {
            let m = bed(dim, 10.0, 8.0, if dim == 3 { vec![0.0, 0.0, 0.5] } else { vec![0.0, 0.5] }, 0);
            let deposit = Deposit::new(&m.cells, &m.cfg.container, dim);
            let (x, y) = if dim == 3 { (0.3, -0.2) } else { (0.3, 0.0) };
            let (drop, rest) = deposit.settle(x, y);
            let h = (rest[0] * rest[0] + rest[1] * rest[1]).sqrt();
            assert!(drop[2] > 1.4 && (rest[2] - 0.5).abs() < 1e-12 && (h - 1.0).abs() < 1e-9, "dim {dim}: {rest:?}");
            assert!((rest[1] * x - rest[0] * y).abs() < 1e-9 && rest[0] > 0.0, "dim {dim}: off the vertical plane, {rest:?}");
        }
    }

    #[test]
    fn rained_back_particles_rest_on_the_packing_overlapping_none() {
        // 150 particles rained one after another onto a random packing (each tried at
        // REINSERT_TRIES places, the lowest kept): every one rests on the particles below it,
        // or a wall, overlapping none of them
        for dim in [2, 3] {
            let container = Container { width: 12.0, depth: 6.0, orifice_shape: OrificeShape::Slit, orifice_width: 2.0 };
            let phi = if dim == 3 { 0.58 } else { 0.78 };
            let packing = random_packing(&container, dim, 8.0, phi, 0.02, 1200, 7);
            let n = packing.positions.len() / dim;
            let mut m = bed(dim, 12.0, 6.0, packing.positions, 150);
            for p in n..n + 150 {
                m.reinsert(p);
            }
            for p in n..n + 150 {
                let x = m.cells.position(p as u32);
                let x = if dim == 3 { x } else { [x[0], 0.0, x[1]] };
                let (held, balls) = rests(&m, x);
                assert!(held && balls >= 1, "dim {dim}: particle {p} at {x:?} does not rest ({balls} spheres)");
            }
        }
    }

    #[test]
    fn dropped_one_by_one_onto_the_floor_they_pack_as_visscher_bolsterli() {
        // each dropped at a uniform random point and rolled to rest on those before it: random
        // sequential deposition, phi 0.582 in 3D (Visscher & Bolsterli 1972; 0.5822 measured
        // here over 8 streams, sd 0.010 a pile), 0.822 in 2D (sd 0.006), away from the walls
        // and the floor and 4 d below the top; within 4 sd
        for (dim, width, depth, n, want, sd) in [(2, 40.0, 1.0, 1500, 0.822, 0.006), (3, 16.0, 16.0, 3000, 0.582, 0.010)] {
            let mut m = bed(dim, width, depth, vec![], n);
            m.rng = Stream::new(100);
            let c = m.cfg.container.clone();
            for p in 0..n {
                let x = (c.half_width() - 0.5) * (2.0 * m.rng.uniform() - 1.0);
                let y = if dim == 3 { (0.5 * c.depth - 0.5) * (2.0 * m.rng.uniform() - 1.0) } else { 0.0 };
                let (_, r) = Deposit::new(&m.cells, &c, dim).settle(x, y);
                m.cells.insert(p as u32, &if dim == 3 { r.to_vec() } else { vec![r[0], r[2]] });
            }
            let at: Vec<[f64; 3]> = (0..n).map(|p| m.cells.position(p as u32)).collect();
            let top = at.iter().map(|x| x[dim - 1]).fold(0.0, f64::max);
            let inner = |x: &&[f64; 3]| x[0].abs() < 0.5 * width - 3.0 && (dim == 2 || x[1].abs() < 0.5 * depth - 3.0)
                && x[dim - 1] > 3.0 && x[dim - 1] < top - 4.0;
            let (area, v) = if dim == 3 { ((width - 6.0) * (depth - 6.0), std::f64::consts::PI / 6.0) } else { (width - 6.0, std::f64::consts::PI / 4.0) };
            let phi = at.iter().filter(inner).count() as f64 * v / (area * (top - 7.0));
            assert!((phi - want).abs() < 4.0 * sd, "dim {dim}: phi {phi}, Visscher-Bolsterli {want}");
        }
    }

    #[test]
    fn restored_state_continues_bit_for_bit() {
        let mut a = model(2, Rule::Midpoint, true, 4.0, 3);
        a.inject(200, true);
        let mut b = model(2, Rule::Midpoint, true, 4.0, 3);
        b.inject(100, false);
        let mut c = model(2, Rule::Midpoint, true, 4.0, 3);
        c.set_state(b.state()).unwrap();
        c.inject(100, true);
        assert!(a.counters.discharged > 0);
        assert_eq!(a.state(), c.state());
    }
}

