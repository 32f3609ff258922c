//! Discrete element method (docs/physics.md §4): frictional soft spheres in the shared container.
//!
//! State is a structure of arrays in cell order (`Particles`), re-sorted at every neighbour
//! rebuild. One step, in LAMMPS's order (`run_verlet`):
//!
//! 1. half kick + drift (`fix nve/sphere` initial_integrate), displacement check;
//! 2. rebuild when some particle moved more than skin/2 (also after removal, reinsertion or
//!    insertion of particles), carrying the contact history;
//! 3. pair forces (`kernel.rs`, scalar, AVX2 or AVX-512 lanes chosen at run time, all giving the
//!    same bits): each pair once (half list), the first particle's share summed in list order,
//!    the partner's share written to the pair's own slot;
//! 4. per particle, in a fixed order: add the partner shares (a task's in one loop, each to its
//!    row), walls and gravity, half kick (within `run(n)`, the same pass goes on with the next
//!    step's step 1).
//!
//! Steps 3 and 4 run on a team of the pool's threads with a spinning barrier between them
//! (`team.rs`); 1 (when not fused), 2 and the rest on rayon. No floating-point atomics, and no
//! result depends on how the rows are split into tasks or who runs them: the result is
//! bit-identical for any number of threads (which is stronger than the contract, "for a given
//! thread count").

pub mod contact;
pub mod integrate;
pub mod kernel;
pub mod lanes;
pub mod neighbours;
pub mod pour;
pub mod profile;
pub mod team;


#[cfg(test)]
mod tests;

use rayon::prelude::*;

use crate::cells::CellGrid;
use crate::geometry::Container;
use contact::{Contact, ContactForce, Law, Model};
pub use kernel::Isa;
use neighbours::{NeighbourList, ROWS_PER_TASK};
use profile::{Pass, Profile};

/// Constants of a DEM run in units of m, d and g (docs/physics.md §4 defaults via [`DemParams::default`]).
#[derive(Clone, Debug)]
pub struct DemParams {
    pub model: Model,
    pub kn: f64,
    pub kt: f64,
    pub gamma_n: f64,
    pub gamma_t: f64,
    pub mu: f64,
    /// Friction with the x walls, the y walls and the floor (and the orifice's rim).
    pub mu_walls: [f64; 3],
    pub dt: f64,
    pub gravity: f64,
    /// Verlet skin (in d).
    pub skin: f64,
    /// Stop with an error when an overlap exceeds this fraction of d.
    pub max_overlap: f64,
}

impl Default for DemParams {
    fn default() -> Self {
        DemParams {
            model: Model::Hertz,
            kn: 2e5,
            kt: 2.0 / 7.0 * 2e5,
            gamma_n: 50.0,
            gamma_t: 50.0,
            mu: 0.5,
            mu_walls: [0.5; 3],
            dt: 1e-4,
            gravity: 1.0,
            skin: 0.1,
            max_overlap: 0.1,
        }
    }
}

impl DemParams {
    pub fn pair_law(&self) -> Law {
        Law { model: self.model, kn: self.kn, kt: self.kt, gamma_n: self.gamma_n, gamma_t: self.gamma_t, mu: self.mu }
    }
    /// The laws of the x walls, the y walls and the floor.
    pub fn wall_laws(&self) -> [Law; 3] {
        self.mu_walls.map(|mu| Law { mu, ..self.pair_law() })
    }

    /// Why a run blew up, and what to change. The damping as well as the springs limit the
    /// step: a wall contact's damping alone is unstable once `gamma_n dt` passes 2 (pairs: 4).
    pub fn blowup_advice(&self) -> String {
        let damping = self.gamma_n.max(self.gamma_t) * self.dt;
        if damping > 0.5 {
            let shown = if damping >= 10.0 { format!("{damping:.0}") } else { format!("{damping:.2}") };
            format!("the damping is too strong for the time step (dem.gamma_n dt = {shown}; explicit \
                     integration needs it well below 2): lower dem.gamma_n or dem.dt")
        } else {
            "the time step is too large or the springs too soft for these speeds; lower dem.dt or raise dem.kn"
                .to_string()
        }
    }
}

/// Which walls the container has. Side walls at x = ±width/2 and y = ±depth/2 and the floor at
/// z = 0 (with the container's orifice when open); any of them can be switched off for tests.
#[derive(Clone, Debug)]
pub struct Walls {
    pub x: bool,
    pub y: bool,
    pub floor: bool,
}

/// Per-particle arrays in the current (cell) order.
#[derive(Clone, Debug, Default)]
pub struct Particles {
    pub id: Vec<u32>,
    pub pos: Vec<[f64; 3]>,
    pub vel: Vec<[f64; 3]>,
    pub omega: Vec<[f64; 3]>,
    pub force: Vec<[f64; 3]>,
    pub torque: Vec<[f64; 3]>,
    pub radius: Vec<f64>,
    pub mass: Vec<f64>,
    /// Tangential history with the x walls, the y walls and the floor.
    pub wall_shear: Vec<[[f64; 3]; 3]>,
}

impl Particles {
    pub fn len(&self) -> usize {
        self.id.len()
    }
    pub fn is_empty(&self) -> bool {
        self.id.is_empty()
    }

    pub fn push(&mut self, id: u32, pos: [f64; 3], vel: [f64; 3], radius: f64, mass: f64) {
        self.id.push(id);
        self.pos.push(pos);
        self.vel.push(vel);
        self.omega.push([0.0; 3]);
        self.force.push([0.0; 3]);
        self.torque.push([0.0; 3]);
        self.radius.push(radius);
        self.mass.push(mass);
        self.wall_shear.push([[0.0; 3]; 3]);
    }

    /// Reorder so that new index `k` holds old index `order[k]`.
    fn permute(&mut self, order: &[u32]) {
        fn p<T: Copy + Send + Sync>(v: &mut Vec<T>, order: &[u32]) {
            *v = order.par_iter().map(|&o| v[o as usize]).collect();
        }
        p(&mut self.id, order);
        p(&mut self.pos, order);
        p(&mut self.vel, order);
        p(&mut self.omega, order);
        p(&mut self.force, order);
        p(&mut self.torque, order);
        p(&mut self.radius, order);
        p(&mut self.mass, order);
        p(&mut self.wall_shear, order);
    }

    pub fn kinetic_energy(&self) -> f64 {
        // fixed chunks, summed in order: deterministic
        let parts: Vec<f64> = (0..self.len().div_ceil(ROWS_PER_TASK))
            .into_par_iter()
            .map(|c| {
                let lo = c * ROWS_PER_TASK;
                let hi = (lo + ROWS_PER_TASK).min(self.len());
                (lo..hi)
                    .map(|i| {
                        let (v, w, m, r) = (self.vel[i], self.omega[i], self.mass[i], self.radius[i]);
                        0.5 * m * (v[0] * v[0] + v[1] * v[1] + v[2] * v[2])
                            + 0.5 * integrate::INERTIA * m * r * r * (w[0] * w[0] + w[1] * w[1] + w[2] * w[2])
                    })
                    .sum::<f64>()
            })
            .collect();
        parts.iter().sum()
    }
}

/// What stops a run: a numerical blow-up, with what to change.
#[derive(Clone, Debug, PartialEq)]
pub struct Blowup(pub String);

/// Counters of what has happened so far.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct Counters {
    /// Particles that left through the orifice (removed or reinserted).
    pub discharged: u64,
    /// Sum over steps of the particles integrated (the throughput unit).
    pub particle_steps: u64,
    pub rebuilds: u64,
}

/// The DEM engine.
pub struct Dem {
    pub params: DemParams,
    pub container: Container,
    pub walls: Walls,
    /// Whether the floor has its orifice (closed while pouring and settling).
    pub orifice_open: bool,
    pub p: Particles,
    pub nl: NeighbourList,
    /// Partner's share of each pair, force then torque, stored in the transposed list's order
    /// (pair `pp` at `slot[pp]`), so that the per-particle reduction reads it front to back;
    /// only meaningful where `touch` is set (a pair apart leaves its slot as it was).
    jside: Vec<[f64; 6]>,
    /// Whether each pair touched at the last force computation (transposed order, as `jside`).
    touch: Vec<u8>,
    /// Where pair `pp`'s share goes: the inverse of `nl.in_pairs` (a permutation of the pairs).
    slot: Vec<u32>,
    /// Each pair's first particle (its row of the list), for the pair pass's loop over a
    /// task's pairs as one sequence.
    pair_row: Vec<u32>,
    /// Each entry's particle in the transposed list (the partner of pair `in_pairs[q]`), for
    /// the per-particle pass's loop over a task's partner shares as one sequence.
    in_row: Vec<u32>,
    /// Steps done (the H5MD step).
    pub step: u64,
    /// Particles whose centre falls below this are removed or reinserted.
    pub z_remove: f64,
    /// Reinsert drained particles at this height (keeping x, y and velocity) instead of removing them.
    pub reinsert_height: Option<f64>,
    /// Ids run from 0 to `n_ids - 1` (positions of absent ones are NaN).
    pub n_ids: usize,
    pub counters: Counters,
    /// Force the next step to rebuild (particles added or removed).
    dirty: bool,
    pool: std::sync::Arc<rayon::ThreadPool>,
    threads: usize,
    /// Instruction set of the pair forces (all give the same bits).
    isa: Isa,
    /// Flags of a first half already done by the last step (`one_step`).
    pending: Option<Vec<Flags>>,
    /// Per-pass timer (`SILOFLOW_DEM_PROFILE`).
    prof: Option<Box<Profile>>,
    /// Rows per task of the step's passes ([`TASK_ROWS`]; changes no result).
    pub task_rows: usize,
    /// The pair pass's staging buffers, one per pool thread.
    stages: kernel::Stages,
    /// Each particle's half-kick factors (`integrate::kick_factors`), refreshed by `team`.
    kick: Vec<[f64; 2]>,
}

/// What the first half of a step found, per task.
#[derive(Clone, Copy, Debug, Default)]
struct Flags {
    below: bool,
    bad: bool,
    moved: bool,
    /// The deepest overlap with a wall or the floor, as a fraction of the diameter (the pairs'
    /// is the pair pass's): a bed too soft for its weight sinks through the floor, unnoticed.
    wall: f64,
}

/// The first half of a step for one particle: half kick, drift, and the checks.
struct FirstHalf {
    dt: f64,
    zr: f64,
    lim: f64,
    /// the list was built for other particles: rebuild whatever moved
    stale: bool,
}

impl FirstHalf {
    #[allow(clippy::too_many_arguments)]
    #[inline(always)]
    fn apply(&self, k: [f64; 2], f: &[f64; 3], t: &[f64; 3], v: &mut [f64; 3], w: &mut [f64; 3], x: &mut [f64; 3],
             built: Option<&[f64; 3]>, fl: &mut Flags) {
        integrate::kick(k, f, t, v, w);
        integrate::drift(self.dt, v, x);
        fl.below |= x[2] < self.zr;
        fl.bad |= !(x[0].is_finite() && x[1].is_finite() && x[2].is_finite());
        if let (false, Some(b)) = (self.stale, built) {
            let d = [x[0] - b[0], x[1] - b[1], x[2] - b[2]];
            fl.moved |= !(d[0] * d[0] + d[1] * d[1] + d[2] * d[2] <= self.lim);
        }
    }
}

/// Everything the per-particle pass reads, shared by its tasks (`team.rs`).
struct ReduceCtx<'a> {
    fh: &'a FirstHalf,
    wall_laws: [Law; 3],
    dt: f64,
    gravity: f64,
    container: &'a Container,
    walls: &'a Walls,
    floor_hole: bool,
    in_offsets: &'a [u32],
    in_row: &'a [u32],
    js: &'a [[f64; 6]],
    touch: &'a [u8],
    x_built: &'a [[f64; 3]],
    radius: &'a [f64],
    mass: &'a [f64],
    /// each particle's `integrate::kick_factors` for dt/2
    kick: &'a [[f64; 2]],
    /// the final half kick (not at setup)
    integrate: bool,
    /// and the next step's first half
    next: bool,
}

impl ReduceCtx<'_> {
    /// Rows `lo..lo + f.len()`: partner shares, gravity, walls; then the final half kick if
    /// `integrate` and the next step's first half if `next` (its flags returned).
    #[allow(clippy::too_many_arguments)]
    fn rows(&self, lo: usize, f: &mut [[f64; 3]], t: &mut [[f64; 3]], v: &mut [[f64; 3]], w: &mut [[f64; 3]],
            ws: &mut [[[f64; 3]; 3]], xs: &mut [[f64; 3]]) -> Flags {
        let ReduceCtx { fh, wall_laws, dt, gravity: g, container: c, walls, floor_hole, in_offsets, in_row, js, touch, x_built,
                        radius, mass, kick, integrate, next } = *self;
        let (hw, hd) = (0.5 * c.width, 0.5 * c.depth);
        let mut fl = Flags { moved: fh.stale, ..Flags::default() };
        // the partner shares first, the rows' in one sequence (a loop per row mispredicted its
        // end at almost every row), each added to its row's sum in list order
        let (qa, qb) = (in_offsets[lo] as usize, in_offsets[lo + f.len()] as usize);
        for ((s, &tq), &j) in js[qa..qb].iter().zip(&touch[qa..qb]).zip(&in_row[qa..qb]) {
            // a pair apart adds -0.0, which leaves every sum as it was (x + -0.0 = x, also for
            // x = ±0.0; +0.0 would turn a -0.0 sum into +0.0): its share is masked to -0.0 by
            // a bitwise select, neither a branch (which a dense bed mispredicts half the time)
            // nor a select on the sum (which lengthened the chain of dependent adds)
            let keep = (tq as u64).wrapping_neg();
            let share = |b: f64| f64::from_bits((b.to_bits() & keep) | ((-0.0f64).to_bits() & !keep));
            let k = j as usize - lo;
            for a in 0..3 {
                f[k][a] += share(s[a]);
                t[k][a] += share(s[3 + a]);
            }
        }
        for k in 0..f.len() {
            let i = lo + k;
            let (mut fi, mut ti) = (f[k], t[k]);
            // gravity, then the walls (LAMMPS: fix gravity before fix wall/gran)
            fi[2] -= mass[i] * g;
            let (x, r) = (xs[k], radius[i]);
            // one contact per wall pair (x walls, y walls, floor), as LAMMPS's one
            // fix wall/gran per pair of planes; `del` runs from the wall to the centre
            // the touching case, out of line: most particles touch no wall, and the
            // test below stays in registers (a call per wall cost a fifth of the step)
            let wall = |slot: usize, del: [f64; 3], rsq: f64, shear: &mut [f64; 3], v: &[f64; 3], w: &[f64; 3]| {
                let cc = Contact {
                    del,
                    rsq,
                    radsum: r,
                    vr: *v,
                    wr: [r * w[0], r * w[1], r * w[2]],
                    meff: mass[i],
                    d: 2.0 * r,
                };
                contact::force(&wall_laws[slot], &cc, shear, dt, integrate)
            };
            let add = |cf: ContactForce, fi: &mut [f64; 3], ti: &mut [f64; 3]| {
                for a in 0..3 {
                    fi[a] += cf.f[a];
                    ti[a] -= r * cf.nxft[a];
                }
            };
            // the nearer of two parallel planes (LAMMPS: del1 < del2 ? del1 : -del2)
            let plane = |lo_w: f64, hi_w: f64, xa: f64| {
                let (d1, d2) = (xa - lo_w, hi_w - xa);
                if d1 < d2 { d1 } else { -d2 }
            };
            let rr = r * r;
            let rsq_of = |d: &[f64; 3]| d[0] * d[0] + d[1] * d[1] + d[2] * d[2];
            let mut apart = [false; 3];
            let mut nearest = rr;
            if walls.x {
                let del = [plane(-hw, hw, x[0]), 0.0, 0.0];
                let rsq = rsq_of(&del);
                if rsq >= rr {
                    apart[0] = true;
                } else {
                    nearest = nearest.min(rsq);
                    add(wall(0, del, rsq, &mut ws[k][0], &v[k], &w[k]), &mut fi, &mut ti);
                }
            }
            if walls.y {
                let del = [0.0, plane(-hd, hd, x[1]), 0.0];
                let rsq = rsq_of(&del);
                if rsq >= rr {
                    apart[1] = true;
                } else {
                    nearest = nearest.min(rsq);
                    add(wall(1, del, rsq, &mut ws[k][1], &v[k], &w[k]), &mut fi, &mut ti);
                }
            }
            if walls.floor {
                let del = if floor_hole { c.from_floor(x) } else { [0.0, 0.0, x[2]] };
                let rsq = rsq_of(&del);
                if rsq >= rr {
                    apart[2] = true;
                } else {
                    nearest = nearest.min(rsq);
                    add(wall(2, del, rsq, &mut ws[k][2], &v[k], &w[k]), &mut fi, &mut ti);
                }
            }
            // a wall apart holds no history; stored only where some is left, so that the
            // histories of a particle off the walls (most) stay clean in the cache
            for (slot, &a) in apart.iter().enumerate() {
                if a && ws[k][slot].iter().any(|h| h.to_bits() != 0) {
                    ws[k][slot] = [0.0; 3];
                }
            }
            if nearest < rr {
                fl.wall = fl.wall.max((r - nearest.sqrt()) / (2.0 * r));
            }
            f[k] = fi;
            t[k] = ti;
            if integrate {
                integrate::kick(kick[i], &fi, &ti, &mut v[k], &mut w[k]);
            }
            if next {
                fh.apply(kick[i], &fi, &ti, &mut v[k], &mut w[k], &mut xs[k], x_built.get(i), &mut fl);
            }
        }
        fl
    }
}

/// Rows per task of a step's passes (`Dem::task_rows`; `SILOFLOW_DEM_TASK_ROWS` overrides it).
/// No result depends on it (each row's sums are taken in list order within its task, the flags
/// are ORs and the overlap a max), so the tasks can be small: with one task per rayon job
/// (`with_max_len(1)`), a thread that is done steals the next task from the other, which
/// balances the threads' shares (see RESULTS.md, issue 12).
pub const TASK_ROWS: usize = 256;

/// Heights below the floor at which a drained particle leaves (one diameter).
pub const Z_REMOVE: f64 = -1.0;

impl Dem {
    /// An engine with no particles (add them with [`Dem::add_particle`], then call
    /// [`Dem::setup`]). `threads = 0` means rayon's default (all cores).
    pub fn new(params: DemParams, container: Container, threads: usize) -> Result<Self, String> {
        if !(params.dt > 0.0 && params.kn > 0.0 && params.kt >= 0.0) {
            return Err("dem: dt and kn must be positive and kt non-negative".into());
        }
        crate::memory::return_large_buffers(); // else a rebuild's buffers stay resident
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .build()
            .map_err(|e| format!("cannot start {threads} threads: {e}"))?;
        let threads = pool.current_num_threads();
        let isa = Isa::from_env()?;
        Ok(Dem {
            nl: NeighbourList::new(params.skin),
            params,
            container,
            walls: Walls { x: true, y: true, floor: true },
            orifice_open: false,
            p: Particles::default(),
            jside: Vec::new(),
            touch: Vec::new(),
            slot: Vec::new(),
            pair_row: Vec::new(),
            in_row: Vec::new(),
            step: 0,
            z_remove: Z_REMOVE,
            reinsert_height: None,
            n_ids: 0,
            counters: Counters::default(),
            dirty: true,
            pool: std::sync::Arc::new(pool),
            threads,
            isa,
            pending: None,
            prof: Profile::from_env(),
            stages: kernel::Stages::new(threads),
            kick: Vec::new(),
            task_rows: match std::env::var("SILOFLOW_DEM_TASK_ROWS") {
                Ok(v) if !v.is_empty() => v.parse().ok().filter(|&r: &usize| r > 0).ok_or_else(|| {
                    format!("SILOFLOW_DEM_TASK_ROWS={v:?}: not a positive number of rows")
                })?,
                _ => TASK_ROWS,
            },
        })
    }

    pub fn threads(&self) -> usize {
        self.threads
    }

    pub fn isa(&self) -> Isa {
        self.isa
    }

    /// Choose the pair kernel's instruction set (an error if this CPU lacks it).
    pub fn set_isa(&mut self, isa: Isa) -> Result<(), String> {
        self.isa = Isa::parse(isa.name())?;
        Ok(())
    }

    /// Add a particle (unit density sphere of diameter 2 `radius` unless a mass is given).
    pub fn add_particle(&mut self, id: u32, pos: [f64; 3], vel: [f64; 3], omega: [f64; 3], radius: f64, mass: f64) {
        self.p.push(id, pos, vel, radius, mass);
        *self.p.omega.last_mut().unwrap() = omega;
        self.n_ids = self.n_ids.max(id as usize + 1);
        self.dirty = true;
    }

    /// Open the orifice: t = 0 of the drainage, so the step counter restarts (the trajectory's
    /// steps count from the opening).
    pub fn open_orifice(&mut self) {
        self.orifice_open = true;
        self.step = 0;
    }

    /// Build the list and compute the forces of the current state without touching the
    /// contact history (LAMMPS's `setup`); call once before the first step.
    pub fn setup(&mut self) {
        let pool = self.pool.clone();
        pool.install(|| {
            self.rebuild();
            self.team(1, false, None);
        });
    }

    /// Run `n` velocity-Verlet steps: per step, in LAMMPS's order, the first half (fused
    /// with the previous step's per-particle pass where there was one), drain, rebuild when
    /// needed (serial parts, here), then pair forces and the per-particle pass (`team.rs`, for
    /// as many steps in a row as need none of the serial parts).
    pub fn run(&mut self, n: u64) -> Result<(), Blowup> {
        let pool = self.pool.clone();
        let t0 = std::time::Instant::now();
        let prof = self.prof.take();
        let pr = prof.as_deref();
        let r = pool.install(|| {
            let mut done = 0;
            while done < n {
                let (below, moved) = match self.pending.take() {
                    Some(flags) => self.check_flags(&flags)?,
                    None => profile::pass(pr, Pass::First, || self.initial_integrate(pr))?,
                };
                if below {
                    profile::pass(pr, Pass::Drain, || self.drain());
                }
                if self.dirty || moved {
                    profile::pass(pr, Pass::Rebuild, || self.rebuild());
                }
                let out = self.team(n - done, true, pr);
                done += out.steps;
                self.step += out.steps;
                self.counters.particle_steps += out.steps * self.p.len() as u64;
                self.pending = out.flags.map(|f| vec![f]);
                if out.blowup {
                    return Err(Blowup(format!(
                        "an overlap reached {:.3} d (limit dem.max_overlap = {}) at step {}: {}",
                        out.worst, self.params.max_overlap, self.step, self.params.blowup_advice()
                    )));
                }
            }
            Ok(())
        });
        if let Some(p) = pr {
            p.report(self.threads, t0.elapsed().as_secs_f64());
        }
        self.prof = prof;
        r
    }

    /// What the first half of a step needs (`first_half`).
    fn drift_params(&self) -> FirstHalf {
        let stale = self.nl.x_built.len() != self.p.pos.len();
        FirstHalf { dt: self.params.dt, zr: self.z_remove, lim: 0.25 * self.nl.skin * self.nl.skin, stale }
    }

    /// Half kick and drift of every particle; whether one fell below `z_remove` and whether
    /// the list needs a rebuild because one moved more than skin/2 since the last build (or
    /// the particles changed), checked in the same pass.
    fn initial_integrate(&mut self, pr: Option<&Profile>) -> Result<(bool, bool), Blowup> {
        let fh = self.drift_params();
        let rows = self.task_rows;
        let p = &mut self.p;
        let x_built = &self.nl.x_built;
        let flags: Vec<Flags> = p
            .pos
            .par_chunks_mut(rows)
            .zip(p.vel.par_chunks_mut(rows))
            .zip(p.omega.par_chunks_mut(rows))
            .enumerate()
            .with_max_len(1)
            .map(|(c, ((x, v), w))| profile::task(pr, Pass::First, c, || {
                let lo = c * rows;
                let mut fl = Flags { moved: fh.stale, ..Flags::default() };
                for k in 0..x.len() {
                    let i = lo + k;
                    fh.apply(integrate::kick_factors(fh.dt * 0.5, p.mass[i], p.radius[i]), &p.force[i], &p.torque[i],
                             &mut v[k], &mut w[k], &mut x[k],
                             x_built.get(i), &mut fl);
                }
                fl
            }))
            .collect();
        self.check_flags(&flags)
    }

    /// The NaN check of the first half's flags; then (below, moved).
    fn check_flags(&self, flags: &[Flags]) -> Result<(bool, bool), Blowup> {
        if flags.iter().any(|f| f.bad) {
            return Err(Blowup(format!(
                "a particle position became NaN or infinite at step {}: {}",
                self.step + 1,
                self.params.blowup_advice()
            )));
        }
        Ok((flags.iter().any(|f| f.below), flags.iter().any(|f| f.moved)))
    }

    /// Remove, or reinsert at `reinsert_height`, every particle below `z_remove` (in index order).
    fn drain(&mut self) {
        let gone: Vec<usize> = (0..self.p.len()).filter(|&i| self.p.pos[i][2] < self.z_remove).collect();
        if gone.is_empty() {
            return;
        }
        self.counters.discharged += gone.len() as u64;
        self.dirty = true;
        match self.reinsert_height {
            Some(h) => {
                for &i in &gone {
                    let mut x = self.p.pos[i];
                    x[2] = h + (x[2] - self.z_remove);
                    // lift it clear of anything already there
                    loop {
                        let mut lift: f64 = 0.0;
                        for k in 0..self.p.len() {
                            let q = self.p.pos[k];
                            if k == i || (q[2] - x[2]).abs() >= 1.0 + 1e-9 {
                                continue;
                            }
                            let reach = self.p.radius[i] + self.p.radius[k];
                            let h2 = (q[0] - x[0]).powi(2) + (q[1] - x[1]).powi(2);
                            let d2 = h2 + (q[2] - x[2]).powi(2);
                            if d2 < reach * reach {
                                lift = lift.max(q[2] + (reach * reach - h2).max(0.0).sqrt() - x[2]);
                            }
                        }
                        if lift <= 0.0 {
                            break;
                        }
                        x[2] += lift + 1e-9;
                    }
                    self.p.pos[i] = x;
                    self.p.wall_shear[i] = [[0.0; 3]; 3];
                }
            }
            None => {
                let keep: Vec<u32> = (0..self.p.len() as u32).filter(|&i| self.p.pos[i as usize][2] >= self.z_remove).collect();
                self.compact(&keep);
            }
        }
    }

    /// Keep only the particles `keep` (old indices, increasing), carrying the history along.
    fn compact(&mut self, keep: &[u32]) {
        let mut new_of_old = vec![u32::MAX; self.p.len()];
        for (k, &o) in keep.iter().enumerate() {
            new_of_old[o as usize] = k as u32;
        }
        self.p.permute(keep);
        // remap the list's history onto the kept particles (the rebuild that follows uses it)
        self.nl = remap_list(&self.nl, &new_of_old, keep.len());
        self.dirty = true;
    }

    /// Sort particles by cell and rebuild the Verlet list, carrying the contact history.
    fn rebuild(&mut self) {
        let n = self.p.len();
        let rmax = self.p.radius.iter().cloned().fold(0.5, f64::max);
        let (zlo, zhi) = self.p.pos.iter().fold((0.0f64, 1.0f64), |(a, b), x| (a.min(x[2]), b.max(x[2])));
        let (hw, hd) = (0.5 * self.container.width, 0.5 * self.container.depth);
        let (xlo, xhi) = self.p.pos.iter().fold((-hw, hw), |(a, b), x| (a.min(x[0]), b.max(x[0])));
        let (ylo, yhi) = self.p.pos.iter().fold((-hd, hd), |(a, b), x| (a.min(x[1]), b.max(x[1])));
        let grid = CellGrid::new(&[xlo, ylo, zlo], &[xhi, yhi, zhi + 1e-9], 2.0 * rmax + self.params.skin);
        let (order, start) = neighbours::cell_order(&grid, &self.p.pos);
        let mut new_of_old = vec![0u32; n];
        for (k, &o) in order.iter().enumerate() {
            new_of_old[o as usize] = k as u32;
        }
        self.p.permute(&order);
        let old = std::mem::replace(&mut self.nl, NeighbourList::new(self.params.skin));
        // particles added since the last build sit at the end and are new to the old list,
        // whose indices are still the current ones: the same map serves it
        self.nl = neighbours::build(&grid, &start, &self.p.pos, &self.p.radius, old, &new_of_old);
        self.jside.resize(self.nl.n_pairs(), [0.0; 6]);
        self.touch.resize(self.nl.n_pairs(), 0);
        self.slot = inverse(&self.nl.in_pairs);
        self.pair_row = rows_of(&self.nl.offsets);
        self.in_row = rows_of(&self.nl.in_offsets);
        self.counters.rebuilds += 1;
        self.dirty = false;
    }

    /// Positions by id (`n_ids` rows), NaN for absent ids.
    pub fn positions_by_id(&self) -> Vec<[f64; 3]> {
        self.by_id(&self.p.pos)
    }
    pub fn velocities_by_id(&self) -> Vec<[f64; 3]> {
        self.by_id(&self.p.vel)
    }
    pub fn by_id(&self, v: &[[f64; 3]]) -> Vec<[f64; 3]> {
        let mut out = vec![[f64::NAN; 3]; self.n_ids];
        for (i, &id) in self.p.id.iter().enumerate() {
            out[id as usize] = v[i];
        }
        out
    }

    /// Mean kinetic energy (translation + rotation) per particle, in m g d.
    pub fn kinetic_energy_per_particle(&self) -> f64 {
        if self.p.is_empty() {
            0.0
        } else {
            self.pool.install(|| self.p.kinetic_energy()) / self.p.len() as f64
        }
    }

    /// Potential energy of gravity plus elastic energy of the normal springs (tangential
    /// springs included), in m g d: the conserved quantity when damping and friction are off.
    pub fn total_energy(&self) -> f64 {
        let law = self.params.pair_law();
        let mut e = self.p.kinetic_energy();
        let spring = |delta: f64, d: f64| match law.model {
            Model::Hooke => 0.5 * law.kn * delta * delta,
            Model::Hertz => 0.4 * law.kn * delta.powf(2.5) / d.sqrt(),
        };
        let (hw, hd) = (0.5 * self.container.width, 0.5 * self.container.depth);
        for i in 0..self.p.len() {
            let (x, r) = (self.p.pos[i], self.p.radius[i]);
            e += self.p.mass[i] * self.params.gravity * x[2];
            // wall springs (the tangential ones carry no energy without friction)
            let mut gaps = Vec::new();
            if self.walls.x {
                gaps.push((x[0] + hw).min(hw - x[0]));
            }
            if self.walls.y {
                gaps.push((x[1] + hd).min(hd - x[1]));
            }
            if self.walls.floor {
                let f = if self.orifice_open && self.container.orifice_width > 0.0 {
                    self.container.from_floor(x)
                } else {
                    [0.0, 0.0, x[2]]
                };
                gaps.push((f[0] * f[0] + f[1] * f[1] + f[2] * f[2]).sqrt());
            }
            for gap in gaps {
                if gap < r {
                    e += spring(r - gap, 2.0 * r);
                }
            }
            for pp in self.nl.offsets[i] as usize..self.nl.offsets[i + 1] as usize {
                let j = self.nl.partner[pp] as usize;
                let d: f64 = (0..3).map(|a| (self.p.pos[i][a] - self.p.pos[j][a]).powi(2)).sum::<f64>().sqrt();
                let radsum = self.p.radius[i] + self.p.radius[j];
                let delta = radsum - d;
                if delta > 0.0 {
                    e += spring(delta, radsum);
                    let s = self.nl.shear[pp];
                    let s2 = s[0] * s[0] + s[1] * s[1] + s[2] * s[2];
                    e += match law.model {
                        Model::Hooke => 0.5 * law.kt * s2,
                        Model::Hertz => 0.5 * law.kt * (delta / radsum).sqrt() * s2,
                    };
                }
            }
        }
        e
    }

    /// Largest overlap between two particles now, as a fraction of d.
    pub fn max_overlap(&self) -> f64 {
        let mut worst: f64 = 0.0;
        for i in 0..self.p.len() {
            for pp in self.nl.offsets[i] as usize..self.nl.offsets[i + 1] as usize {
                let j = self.nl.partner[pp] as usize;
                let d: f64 = (0..3).map(|a| (self.p.pos[i][a] - self.p.pos[j][a]).powi(2)).sum::<f64>().sqrt();
                let radsum = self.p.radius[i] + self.p.radius[j];
                worst = worst.max((radsum - d) / radsum);
            }
        }
        worst
    }

    /// Number of pairs in contact now.
    pub fn contacts(&self) -> usize {
        self.jside.iter().zip(&self.touch).filter(|(s, &t)| t != 0 && (s[0] != 0.0 || s[1] != 0.0 || s[2] != 0.0)).count()
    }
}

/// Each pair's row in a CSR list with `offsets`.
fn rows_of(offsets: &[u32]) -> Vec<u32> {
    let mut out = Vec::with_capacity(offsets.last().map_or(0, |&e| e as usize));
    for (i, w) in offsets.windows(2).enumerate() {
        out.extend(std::iter::repeat_n(i as u32, (w[1] - w[0]) as usize));
    }
    out
}

fn is_permutation(v: &[u32]) -> bool {
    let mut seen = vec![false; v.len()];
    v.iter().all(|&x| (x as usize) < v.len() && !std::mem::replace(&mut seen[x as usize], true))
}

/// `out[v[q]] = q` for a permutation `v` (panics otherwise: the pair loop relies on it).
fn inverse(v: &[u32]) -> Vec<u32> {
    assert!(is_permutation(v), "the transposed neighbour list is not a permutation of the pairs");
    let mut out = vec![0u32; v.len()];
    for (q, &p) in v.iter().enumerate() {
        out[p as usize] = q as u32;
    }
    out
}

/// The list re-indexed after particles were dropped (`new_of_old[old] = new` or u32::MAX).
fn remap_list(nl: &NeighbourList, new_of_old: &[u32], n_new: usize) -> NeighbourList {
    let mut out = NeighbourList::new(nl.skin);
    out.builds = nl.builds;
    if nl.offsets.is_empty() {
        return out;
    }
    let mut rows: Vec<Vec<(u32, [f64; 3])>> = vec![Vec::new(); n_new];
    for i in 0..nl.offsets.len() - 1 {
        let a = new_of_old[i];
        for p in nl.offsets[i] as usize..nl.offsets[i + 1] as usize {
            let b = new_of_old[nl.partner[p] as usize];
            if a != u32::MAX && b != u32::MAX {
                rows[a as usize].push((b, nl.shear[p]));
            }
        }
    }
    out.offsets.push(0);
    for r in rows {
        for (b, s) in r {
            out.partner.push(b);
            out.shear.push(s);
        }
        out.offsets.push(out.partner.len() as u32);
    }
    out
}

/// Everything that determines the next steps of a [`Dem`], in the engine's own (cell) order:
/// restoring it with [`Dem::set_state`] makes the following steps bit-identical to those of
/// the engine it was taken from (checkpoints, `siloflow run --resume`).
#[derive(Clone, Debug, Default)]
pub struct DemState {
    pub p: Particles,
    pub nl: NeighbourList,
    pub jside: Vec<[f64; 6]>,
    pub step: u64,
    pub counters: Counters,
    pub n_ids: usize,
    pub orifice_open: bool,
    pub dirty: bool,
}

impl Dem {
    /// A copy of the whole dynamic state (parameters and geometry excluded).
    pub fn state(&self) -> DemState {
        DemState {
            p: self.p.clone(),
            nl: self.nl.clone(),
            // zeros for the pairs apart, as a list that wrote every slot would hold
            jside: self
                .slot
                .iter()
                .map(|&q| if self.touch[q as usize] != 0 { self.jside[q as usize] } else { [0.0; 6] })
                .collect(),
            step: self.step,
            counters: self.counters,
            n_ids: self.n_ids,
            orifice_open: self.orifice_open,
            dirty: self.dirty,
        }
    }

    /// Restore a state taken with [`Dem::state`] (checked for consistent sizes).
    pub fn set_state(&mut self, s: DemState) -> Result<(), String> {
        let n = s.p.id.len();
        let p = &s.p;
        let same = [p.pos.len(), p.vel.len(), p.omega.len(), p.force.len(), p.torque.len(), p.radius.len(),
                    p.mass.len(), p.wall_shear.len()];
        if same.iter().any(|&k| k != n) {
            return Err("state: per-particle arrays differ in length".into());
        }
        let nl = &s.nl;
        if !nl.offsets.is_empty() {
            let np = nl.partner.len();
            if nl.shear.len() != np || s.jside.len() != np || *nl.offsets.last().unwrap() as usize != np
                || nl.in_pairs.len() != np || nl.in_offsets.len() != nl.offsets.len()
                || nl.partner.iter().any(|&j| j as usize >= nl.offsets.len() - 1)
                || nl.in_pairs.iter().any(|&q| q as usize >= np)
            {
                return Err("state: inconsistent neighbour list".into());
            }
        }
        // the pair loop scatters shares through the inverse of in_pairs
        if s.jside.len() != nl.in_pairs.len() || !is_permutation(&nl.in_pairs) {
            return Err("state: inconsistent neighbour list".into());
        }
        if p.id.iter().any(|&id| id as usize >= s.n_ids) {
            return Err("state: a particle id is not below n_ids".into());
        }
        self.p = s.p;
        self.nl = s.nl;
        self.nl.skin = self.params.skin;
        self.slot = inverse(&self.nl.in_pairs);
        self.pair_row = rows_of(&self.nl.offsets);
        self.in_row = rows_of(&self.nl.in_offsets);
        let mut js = vec![[0.0; 6]; s.jside.len()];
        let mut touch = vec![0u8; s.jside.len()];
        for (pp, v) in s.jside.iter().enumerate() {
            js[self.slot[pp] as usize] = *v;
            touch[self.slot[pp] as usize] = v.iter().any(|&x| x != 0.0) as u8;
        }
        self.jside = js;
        self.touch = touch;
        self.step = s.step;
        self.counters = s.counters;
        self.n_ids = s.n_ids;
        self.orifice_open = s.orifice_open;
        self.dirty = s.dirty;
        self.pending = None;
        Ok(())
    }
}
