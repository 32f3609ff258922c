//! The pair-force pass over one task's rows, in three instruction sets chosen at run time.
//!
//! The touching pairs of a task are staged in a small structure of arrays (one loop over the
//! task's pairs, each with its row, and no branch on whether a pair touches), the contact law
//! runs on whole vectors of them, and a last scalar pass (out of line, `flush_*`) adds each
//! contact to its row's sums and writes the partner's share. The
//! vector is one `f64` (`Scalar`, any CPU), 4 AVX2 lanes (`Avx2`) or 8 AVX-512 lanes (`Avx512`):
//! with lanes, the square roots and divisions of 4 or 8 contacts overlap instead of forming
//! one long dependent chain.
//!
//! Each lane performs the scalar law's operations in the same order (`contact::force_lanes`,
//! `lanes.rs`), and the sums per row are taken in the list's order on every path, so the
//! three paths give bit-identical results (tested in `tests.rs`). `SILOFLOW_DEM_ISA` =
//! `scalar`, `avx2` or `avx512` forces a path; the default is the widest one the CPU has.

use std::sync::Mutex;

use super::contact::{self, Contact, Law};
use super::lanes::Lanes;

/// Instruction set of the pair-force pass.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Isa {
    Scalar,
    Avx2,
    Avx512,
}

impl Isa {
    pub const ALL: [Isa; 3] = [Isa::Scalar, Isa::Avx2, Isa::Avx512];

    pub fn name(self) -> &'static str {
        match self {
            Isa::Scalar => "scalar",
            Isa::Avx2 => "avx2",
            Isa::Avx512 => "avx512",
        }
    }

    /// Whether this CPU can run the path.
    pub fn available(self) -> bool {
        match self {
            Isa::Scalar => true,
            #[cfg(target_arch = "x86_64")]
            Isa::Avx2 => is_x86_feature_detected!("avx2"),
            #[cfg(target_arch = "x86_64")]
            Isa::Avx512 => is_x86_feature_detected!("avx512f"),
            #[cfg(not(target_arch = "x86_64"))]
            _ => false,
        }
    }

    /// The widest available path.
    pub fn best() -> Isa {
        *Isa::ALL.iter().rev().find(|i| i.available()).unwrap()
    }

    /// The path named by `SILOFLOW_DEM_ISA`, or the best one when it is unset or empty.
    pub fn from_env() -> Result<Isa, String> {
        match std::env::var("SILOFLOW_DEM_ISA") {
            Ok(v) if !v.is_empty() => Isa::parse(&v),
            _ => Ok(Isa::best()),
        }
    }

    pub fn parse(name: &str) -> Result<Isa, String> {
        let isa = Isa::ALL.iter().copied().find(|i| i.name() == name).ok_or_else(|| {
            format!("SILOFLOW_DEM_ISA={name:?}: unknown instruction set (scalar, avx2 or avx512)")
        })?;
        if !isa.available() {
            return Err(format!("SILOFLOW_DEM_ISA={name}: this CPU does not support it (best here: {})",
                               Isa::best().name()));
        }
        Ok(isa)
    }
}

/// Raw views of the partner shares for the pair loop's scattered writes (see `Dem::slot`).
pub struct Shares {
    pub js: *mut [f64; 6],
    pub touch: *mut u8,
}
// SAFETY: the pair loop writes element `slot[pp]` for pair `pp` only, and `slot` is a
// permutation, so tasks on different threads never touch the same element.
unsafe impl Sync for Shares {}
unsafe impl Send for Shares {}

/// Everything the pair pass reads, shared by all tasks.
pub struct PairCtx<'a> {
    pub law: Law,
    pub dt: f64,
    pub update: bool,
    pub offsets: &'a [u32],
    pub partner: &'a [u32],
    pub slot: &'a [u32],
    /// each pair's first particle (`Dem::pair_row`)
    pub pair_row: &'a [u32],
    pub pos: &'a [[f64; 3]],
    pub vel: &'a [[f64; 3]],
    pub omega: &'a [[f64; 3]],
    pub radius: &'a [f64],
    pub mass: &'a [f64],
    pub out: Shares,
    /// One stage per pool thread (`Stages`), reused by its tasks.
    pub stages: &'a Stages,
}

/// A stage per pool thread: a task takes its thread's, so a task costs no 14 kB
/// initialisation (small tasks balance the threads, see `Dem::task_rows`).
pub struct Stages(Vec<Mutex<Box<Stage>>>);

impl Stages {
    pub fn new(threads: usize) -> Self {
        Stages((0..threads.max(1)).map(|_| Mutex::new(Box::new(Stage::new()))).collect())
    }
}

/// One task: rows `lo..hi`, their pairs' history `shear` (from `offsets[lo]`), their sums
/// `f` and `t` (from `lo`). Returns the largest overlap as a fraction of d.
pub struct Task<'a> {
    pub lo: usize,
    pub hi: usize,
    pub shear: &'a mut [[f64; 3]],
    pub f: &'a mut [[f64; 3]],
    pub t: &'a mut [[f64; 3]],
}

impl PairCtx<'_> {
    /// Write pair `pp`'s partner share.
    #[inline(always)]
    fn share(&self, pp: usize, s: [f64; 6]) {
        // SAFETY: as in `mark`
        unsafe { self.out.js.add(self.slot[pp] as usize).write(s) };
    }

    pub fn run(&self, isa: Isa, task: Task) -> f64 {
        let th = rayon::current_thread_index().unwrap_or(0) % self.stages.0.len();
        // uncontended: only this thread takes its stage (a poisoned one is still a valid stage)
        let mut guard = self.stages.0[th].lock().unwrap_or_else(|e| e.into_inner());
        let st: &mut Stage = &mut guard;
        st.n = 0;
        match isa {
            Isa::Scalar => self.staged(st, task, Self::flush_scalar),
            // SAFETY: `Isa::parse`/`best` only hand out paths the CPU has
            #[cfg(target_arch = "x86_64")]
            Isa::Avx2 => unsafe { self.avx2(st, task) },
            #[cfg(target_arch = "x86_64")]
            Isa::Avx512 => unsafe { self.avx512(st, task) },
            #[cfg(not(target_arch = "x86_64"))]
            _ => self.staged(st, task, Self::flush_scalar),
        }
    }

    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2")]
    unsafe fn avx2(&self, st: &mut Stage, task: Task) -> f64 {
        // SAFETY (the closure's call): this CPU has AVX2, as the caller checked
        self.staged(st, task, |c, st, lo, base, sh, f, t| unsafe { c.flush_avx2(st, lo, base, sh, f, t) })
    }

    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx512f")]
    unsafe fn avx512(&self, st: &mut Stage, task: Task) -> f64 {
        // SAFETY (the closure's call): this CPU has AVX-512F, as the caller checked
        self.staged(st, task, |c, st, lo, base, sh, f, t| unsafe { c.flush_avx512(st, lo, base, sh, f, t) })
    }

    // The flushes, one per path, out of line: inlined, the law's many vector registers made the
    // staging loop keep its indices on the stack (RESULTS.md, session 5).
    #[inline(never)]
    fn flush_scalar(&self, st: &mut Stage, lo: usize, base: usize, sh: &mut [[f64; 3]], f: &mut [[f64; 3]],
                    t: &mut [[f64; 3]]) -> f64 {
        self.flush::<f64>(st, lo, base, sh, f, t)
    }

    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2")]
    #[inline(never)]
    unsafe fn flush_avx2(&self, st: &mut Stage, lo: usize, base: usize, sh: &mut [[f64; 3]], f: &mut [[f64; 3]],
                         t: &mut [[f64; 3]]) -> f64 {
        self.flush::<super::lanes::F64x4>(st, lo, base, sh, f, t)
    }

    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx512f")]
    #[inline(never)]
    unsafe fn flush_avx512(&self, st: &mut Stage, lo: usize, base: usize, sh: &mut [[f64; 3]], f: &mut [[f64; 3]],
                           t: &mut [[f64; 3]]) -> f64 {
        self.flush::<super::lanes::F64x8>(st, lo, base, sh, f, t)
    }

    /// Stage the touching pairs, running `flush` (the law on full vectors and the write-back in
    /// order) whenever the stage is full and at the end.
    #[inline(always)]
    fn staged<F>(&self, st: &mut Stage, task: Task, flush: F) -> f64
    where
        F: Fn(&Self, &mut Stage, usize, usize, &mut [[f64; 3]], &mut [[f64; 3]], &mut [[f64; 3]]) -> f64,
    {
        let Task { lo, hi, shear, f, t } = task;
        let (pos, radius) = (self.pos, self.radius);
        let base = self.offsets[lo] as usize;
        let mut worst: f64 = 0.0;
        // the stage's fill level in a register (through `st.n` it made a chain of loads and stores)
        let mut n = st.n;
        for k in 0..hi - lo {
            f[k] = [0.0; 3];
            t[k] = [0.0; 3];
        }
        // the task's pairs as one sequence, each with its row (a loop per row mispredicted
        // its end at almost every row: rows hold 0 to 8 pairs)
        let (a, b) = (base, self.offsets[hi] as usize);
        for (((pp, &j), &slot), &i) in (a..b).zip(&self.partner[a..b]).zip(&self.slot[a..b]).zip(&self.pair_row[a..b]) {
            let (i, j) = (i as usize, j as usize);
            let (xi, ri) = (pos[i], radius[i]);
            let (xj, rj) = (pos[j], radius[j]);
            let del = [xi[0] - xj[0], xi[1] - xj[1], xi[2] - xj[2]];
            let rsq = del[0] * del[0] + del[1] * del[1] + del[2] * del[2];
            let radsum = ri + rj;
            // branch-free: every pair is written at the end of the stage, which only
            // grows for a touching one (whether a pair touches is a coin flip in a dense
            // bed, a branch on it was mispredicted half the time); every pair's history is
            // copied to the stage and reset, the flush writes a touching pair's new one back
            let touching = !(rsq >= radsum * radsum);
            let k = pp - base;
            let h = std::mem::replace(&mut shear[k], [0.0; 3]);
            // SAFETY: n < STAGE (the stage is flushed when it fills); `slot` is a
            // permutation of the pairs (checked by `inverse`), so every pair writes its own
            // element and no two tasks share one
            unsafe {
                *st.pp.get_unchecked_mut(n) = pp as u32;
                *st.row.get_unchecked_mut(n) = (i - lo) as u32;
                for c in 0..3 {
                    *st.sh[c].get_unchecked_mut(n) = h[c];
                }
                self.out.touch.add(slot as usize).write(touching as u8);
            }
            n += touching as usize;
            if n == STAGE {
                st.n = n;
                worst = worst.max(flush(self, st, lo, base, shear, f, t));
                n = 0;
            }
        }
        st.n = n;
        if n > 0 {
            worst = worst.max(flush(self, st, lo, base, shear, f, t));
        }
        worst
    }

    /// The law on the staged contacts, then their sums and shares in staging (= list) order.
    #[inline(always)]
    fn flush<V: Lanes>(&self, st: &mut Stage, lo: usize, base: usize, shear: &mut [[f64; 3]],
                       f: &mut [[f64; 3]], t: &mut [[f64; 3]]) -> f64 {
        let n = st.n;
        let (pos, vel, omega, radius, mass) = (self.pos, self.vel, self.omega, self.radius, self.mass);
        // gather the touching pairs' kinematics (the same operations as the scalar path)
        for k in 0..n {
            let pp = st.pp[k] as usize;
            let (i, j) = (lo + st.row[k] as usize, self.partner[pp] as usize);
            let (xi, xj) = (pos[i], pos[j]);
            let del = [xi[0] - xj[0], xi[1] - xj[1], xi[2] - xj[2]];
            st.rsq[k] = del[0] * del[0] + del[1] * del[1] + del[2] * del[2];
            let (vi, vj, wi, wj) = (vel[i], vel[j], omega[i], omega[j]);
            let (ri, rj) = (radius[i], radius[j]);
            for a in 0..3 {
                st.del[a][k] = del[a];
                st.vr[a][k] = vi[a] - vj[a];
                st.wr[a][k] = ri * wi[a] + rj * wj[a];
            }
            st.radsum[k] = ri + rj;
            st.ri[k] = ri;
            st.rj[k] = rj;
            st.mi[k] = mass[i];
            st.mj[k] = mass[j];
        }
        // the lanes past `n` hold earlier contacts (of this or an earlier task on this thread)
        // or the initial, harmless one: computed, unused
        let mut c = 0;
        while c < n {
            // SAFETY: c + LANES <= STAGE (STAGE is a multiple of every lane width)
            unsafe {
                let ld = |a: &[f64; STAGE]| V::load(a.as_ptr().add(c));
                let radsum = ld(&st.radsum);
                let (mi, mj) = (ld(&st.mi), ld(&st.mj));
                let k = Contact {
                    del: [ld(&st.del[0]), ld(&st.del[1]), ld(&st.del[2])],
                    rsq: ld(&st.rsq),
                    radsum,
                    vr: [ld(&st.vr[0]), ld(&st.vr[1]), ld(&st.vr[2])],
                    wr: [ld(&st.wr[0]), ld(&st.wr[1]), ld(&st.wr[2])],
                    meff: mi * mj / (mi + mj),
                    d: radsum,
                };
                let mut sh = [ld(&st.sh[0]), ld(&st.sh[1]), ld(&st.sh[2])];
                let cf = contact::force_lanes(&self.law, &k, &mut sh, self.dt, self.update);
                let (ri, rj) = (ld(&st.ri), ld(&st.rj));
                for a in 0..3 {
                    sh[a].store(st.sh[a].as_mut_ptr().add(c));
                    cf.f[a].store(st.f[a].as_mut_ptr().add(c));
                    (ri * cf.nxft[a]).store(st.ti[a].as_mut_ptr().add(c));
                    (rj * cf.nxft[a]).store(st.tj[a].as_mut_ptr().add(c));
                }
                (cf.overlap / radsum).store(st.ov.as_mut_ptr().add(c));
            }
            c += V::LANES;
        }
        let mut worst: f64 = 0.0;
        for k in 0..n {
            let pp = st.pp[k] as usize;
            let row = st.row[k] as usize;
            shear[pp - base] = [st.sh[0][k], st.sh[1][k], st.sh[2][k]];
            for a in 0..3 {
                f[row][a] += st.f[a][k];
                t[row][a] -= st.ti[a][k];
            }
            self.share(pp, [-st.f[0][k], -st.f[1][k], -st.f[2][k], -st.tj[0][k], -st.tj[1][k], -st.tj[2][k]]);
            worst = worst.max(st.ov[k]);
        }
        st.n = 0;
        worst
    }
}

/// Contacts staged per flush: a multiple of every lane width.
const STAGE: usize = 64;

/// Touching pairs waiting for the vector law, one array per quantity (and the results).
#[repr(C, align(64))]
pub struct Stage {
    n: usize,
    pp: [u32; STAGE],
    row: [u32; STAGE],
    del: [[f64; STAGE]; 3],
    vr: [[f64; STAGE]; 3],
    wr: [[f64; STAGE]; 3],
    sh: [[f64; STAGE]; 3],
    rsq: [f64; STAGE],
    radsum: [f64; STAGE],
    ri: [f64; STAGE],
    rj: [f64; STAGE],
    mi: [f64; STAGE],
    mj: [f64; STAGE],
    f: [[f64; STAGE]; 3],
    ti: [[f64; STAGE]; 3],
    tj: [[f64; STAGE]; 3],
    ov: [f64; STAGE],
}

impl Stage {
    fn new() -> Self {
        // a unit-overlap contact everywhere, so unused lanes compute finite numbers
        Stage {
            n: 0,
            pp: [0; STAGE],
            row: [0; STAGE],
            del: [[1.0; STAGE]; 3],
            vr: [[0.0; STAGE]; 3],
            wr: [[0.0; STAGE]; 3],
            sh: [[0.0; STAGE]; 3],
            rsq: [1.0; STAGE],
            radsum: [2.0; STAGE],
            ri: [1.0; STAGE],
            rj: [1.0; STAGE],
            mi: [1.0; STAGE],
            mj: [1.0; STAGE],
            f: [[0.0; STAGE]; 3],
            ti: [[0.0; STAGE]; 3],
            tj: [[0.0; STAGE]; 3],
            ov: [0.0; STAGE],
        }
    }
}
