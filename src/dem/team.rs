//! The step's two parallel passes — pair forces, then the per-particle pass (partner shares,
//! walls, gravity, final kick and the next step's first half) — run by a team: every pool thread
//! runs the same loop over steps inside one rayon broadcast, for as many steps as need no serial
//! work (no drain, rebuild, error or end of `run`), takes each pass's tasks from a shared counter,
//! and meets the others at a spinning barrier after each pass.
//!
//! Why not a rayon parallel iterator per pass: between two of them a worker that found no work
//! could go to sleep on a futex, and the next pass started without it until it was woken, and
//! rayon's split of a pass into halves left the per-particle pass ~4 % imbalanced (RESULTS.md,
//! issue 12: 1.85x at 2 threads on a quiet machine before, 1.98x with the team).
//! Here a thread waiting for the others spins, as an MPI rank polls, for `SPIN` (longer than a
//! pass's tail on an idle machine), then yields its core for up to `YIELD` (on a loaded machine
//! the thread it waits for may be off a core for milliseconds; sleeping at once made that case
//! slower still: each wake-up waited for a core too) and only then sleeps.
//!
//! No result depends on the team: a task computes the same rows whichever thread takes it,
//! rows' sums run in list order within a task, the overlap is a max and the flags are ORs, so
//! the state is bit-identical for any thread count.

use std::sync::atomic::{AtomicBool, AtomicU64, AtomicUsize, Ordering::*};
use std::sync::Mutex;
use std::thread::Thread;
use std::time::{Duration, Instant};

use rayon::prelude::*;

use super::integrate::kick_factors;
use super::kernel::{PairCtx, Shares, Task};
use super::profile::{self, Pass, Profile};
use super::{Dem, Flags, ReduceCtx};

/// How long a waiting thread spins, then spins yielding its core, before it sleeps.
const SPIN: Duration = Duration::from_micros(100);
const YIELD: Duration = Duration::from_millis(2);

/// A reusable barrier for `n` threads that spins, then sleeps; the last thread to arrive runs
/// `leader` before releasing the others, who then see everything written before and by it.
pub struct SpinBarrier {
    n: usize,
    count: AtomicUsize,
    generation: AtomicUsize,
    /// threads that may be asleep (a stale entry only costs a spurious wake-up: every sleep
    /// re-checks the generation)
    sleepers: AtomicUsize,
    asleep: Mutex<Vec<Thread>>,
    /// set when a member panicked: the others must not wait for it forever
    poisoned: AtomicBool,
}

impl SpinBarrier {
    pub fn new(n: usize) -> Self {
        SpinBarrier { n, count: AtomicUsize::new(0), generation: AtomicUsize::new(0), sleepers: AtomicUsize::new(0),
                      asleep: Mutex::new(Vec::new()), poisoned: AtomicBool::new(false) }
    }

    /// A member panicked: every thread waiting (or yet to wait) panics too instead of waiting
    /// for it, so that the panic reaches the caller instead of hanging the team.
    pub fn poison(&self) {
        self.poisoned.store(true, SeqCst);
        for t in self.asleep.lock().unwrap_or_else(|e| e.into_inner()).drain(..) {
            t.unpark();
        }
    }

    fn check(&self) {
        if self.poisoned.load(SeqCst) {
            panic!("another thread of the DEM team panicked");
        }
    }

    pub fn wait(&self, leader: impl FnOnce()) {
        let g = self.generation.load(Acquire);
        // AcqRel: the last arrival acquires every earlier arrival's writes (one RMW chain)
        if self.count.fetch_add(1, AcqRel) + 1 == self.n {
            leader();
            self.count.store(0, Relaxed);
            self.generation.store(g.wrapping_add(1), SeqCst);
            // SeqCst with the sleeper's announce-then-check: either it sees the new generation
            // or this sees it announced
            if self.sleepers.load(SeqCst) > 0 {
                let mut v = self.asleep.lock().unwrap_or_else(|e| e.into_inner());
                self.sleepers.store(0, SeqCst);
                for t in v.drain(..) {
                    t.unpark();
                }
            }
            return;
        }
        let t0 = Instant::now();
        let (mut spins, mut yielding) = (0u32, false);
        while self.generation.load(Acquire) == g {
            self.check();
            if !yielding {
                std::hint::spin_loop();
                spins += 1;
                yielding = spins % 64 == 0 && t0.elapsed() > SPIN;
            } else if t0.elapsed() < YIELD {
                std::thread::yield_now();
            } else {
                self.asleep.lock().unwrap_or_else(|e| e.into_inner()).push(std::thread::current());
                self.sleepers.fetch_add(1, SeqCst);
                while self.generation.load(SeqCst) == g {
                    self.check();
                    std::thread::park();
                }
                break;
            }
        }
        // (the load that saw the new generation, Acquire or SeqCst, acquired the leader's writes)
    }
}

/// What a team run did.
pub(super) struct TeamOut {
    pub(super) steps: u64,
    /// Largest overlap (fraction of d) of the last step, and whether it passed the limit.
    pub(super) worst: f64,
    pub(super) blowup: bool,
    /// The next step's first half, when the last step did it.
    pub(super) flags: Option<Flags>,
}

/// Base pointers of the arrays the passes write, shared by the team. Each pass makes, per
/// task, the slices of its rows only (or shared views of arrays no one writes in that pass).
struct Raw {
    pos: *mut [f64; 3],
    vel: *mut [f64; 3],
    omega: *mut [f64; 3],
    force: *mut [f64; 3],
    torque: *mut [f64; 3],
    wall_shear: *mut [[f64; 3]; 3],
    shear: *mut [f64; 3],
    js: *mut [f64; 6],
    touch: *mut u8,
}
// SAFETY: tasks of one pass write disjoint rows (and pairs), passes are separated by barriers
unsafe impl Sync for Raw {}
unsafe impl Send for Raw {}

/// Which thread runs which task: each has a contiguous share of the tasks, the same in both
/// passes and every step (so the rows a thread's pair tasks wrote are mostly the rows its
/// per-particle tasks read, in its own cache); one that is done takes the others' remaining
/// tasks from the end. A task is taken by stamping it with the pass's number (`epoch`).
struct Claims {
    stamps: Vec<AtomicU64>,
    size: usize,
}

impl Claims {
    fn new(tasks: usize, size: usize) -> Self {
        Claims { stamps: (0..tasks).map(|_| AtomicU64::new(0)).collect(), size }
    }

    fn share(&self, t: usize) -> std::ops::Range<usize> {
        let n = self.stamps.len();
        t * n / self.size..(t + 1) * n / self.size
    }

    /// Run `f` on every task that thread `me` takes in pass `epoch` (unique, non-zero).
    fn each(&self, me: usize, epoch: u64, mut f: impl FnMut(usize)) {
        // exactly one thread swaps in a new epoch; a taken task ends a walk (past it, the
        // owner or a thief has taken the rest of that share)
        let take = |k: usize| self.stamps[k].swap(epoch, Relaxed) != epoch;
        for k in self.share(me) {
            if !take(k) {
                break;
            }
            f(k);
        }
        for o in 1..self.size {
            for k in self.share((me + o) % self.size).rev() {
                if !take(k) {
                    break;
                }
                f(k);
            }
        }
    }
}

/// Decisions shared by the team within one step.
#[derive(Default)]
struct Shared {
    /// bits of the largest overlap (non-negative, so the bit order is the numeric order)
    worst: AtomicU64,
    below: AtomicBool,
    bad: AtomicBool,
    moved: AtomicBool,
    /// set by the leaders: this step does the next first half; the team goes on
    next: AtomicBool,
    go_on: AtomicBool,
    blowup: AtomicBool,
    steps: AtomicU64,
    last_worst: AtomicU64,
}

impl Dem {
    /// Up to `max` steps' pair and per-particle passes (`update`: a real step; otherwise the
    /// forces of `setup`, one pass each, no integration). The first half of the first step is
    /// done, and the list is current.
    pub(super) fn team(&mut self, max: u64, update: bool, pr: Option<&Profile>) -> TeamOut {
        let n = self.p.len();
        let rows = self.task_rows;
        let tasks = n.div_ceil(rows);
        debug_assert!(self.jside.len() == self.nl.partner.len() && self.touch.len() == self.nl.partner.len());
        debug_assert!([self.slot.len(), self.pair_row.len(), self.in_row.len()].iter().all(|&l| l == self.nl.partner.len()));
        let np = self.nl.partner.len();
        // once per call (as many steps as it runs): mass, radius or dt may have changed since
        let dtf = 0.5 * self.params.dt;
        self.kick.clear();
        self.kick.par_extend(self.p.mass.par_iter().zip(&self.p.radius).map(|(&m, &r)| kick_factors(dtf, m, r)));
        let p = &mut self.p;
        let raw = Raw {
            pos: p.pos.as_mut_ptr(),
            vel: p.vel.as_mut_ptr(),
            omega: p.omega.as_mut_ptr(),
            force: p.force.as_mut_ptr(),
            torque: p.torque.as_mut_ptr(),
            wall_shear: p.wall_shear.as_mut_ptr(),
            shear: self.nl.shear.as_mut_ptr(),
            js: self.jside.as_mut_ptr(),
            touch: self.touch.as_mut_ptr(),
        };
        // from here on only reads through `this`; the writes go through `raw`
        let this = &*self;
        let (offsets, radius, mass) = (&this.nl.offsets[..], &this.p.radius[..], &this.p.mass[..]);
        let law = this.params.pair_law();
        let limit = this.params.max_overlap;
        let isa = this.isa;
        let fh = this.drift_params();
        let sh = Shared::default();
        // no more threads than tasks: a thread without work would still meet the barriers
        let size = this.threads.min(tasks).max(1);
        let barrier = SpinBarrier::new(size);
        let claims = Claims::new(tasks, size);
        let row_range = |k: usize| (k * rows, ((k + 1) * rows).min(n));
        let raw = &raw; // the whole struct (a closure would capture its fields, which are not Sync)
        let member = |me: usize| {
            let lead = me == 0;
            for step in 0..max {
                let t0 = std::time::Instant::now();
                {
                    // SAFETY: no one writes positions, velocities or spins in this pass
                    let (pos, vel, omega) = unsafe {
                        (std::slice::from_raw_parts(raw.pos, n), std::slice::from_raw_parts(raw.vel, n),
                         std::slice::from_raw_parts(raw.omega, n))
                    };
                    let pc = PairCtx {
                        law,
                        dt: this.params.dt,
                        update,
                        offsets,
                        partner: &this.nl.partner,
                        slot: &this.slot,
                        pair_row: &this.pair_row,
                        pos,
                        vel,
                        omega,
                        radius,
                        mass,
                        out: Shares { js: raw.js, touch: raw.touch },
                        stages: &this.stages,
                    };
                    claims.each(me, 2 * step + 1, |k| {
                        let (lo, hi) = row_range(k);
                        let (a, b) = (offsets[lo] as usize, offsets[hi] as usize);
                        // SAFETY: task k alone owns rows lo..hi and their pairs a..b in this pass
                        let task = unsafe {
                            Task {
                                lo,
                                hi,
                                shear: std::slice::from_raw_parts_mut(raw.shear.add(a), b - a),
                                f: std::slice::from_raw_parts_mut(raw.force.add(lo), hi - lo),
                                t: std::slice::from_raw_parts_mut(raw.torque.add(lo), hi - lo),
                            }
                        };
                        let w = profile::task(pr, Pass::Pair, k, || pc.run(isa, task));
                        sh.worst.fetch_max(w.to_bits(), Relaxed);
                    });
                }
                let t1 = std::time::Instant::now();
                barrier.wait(|| {
                    let worst = f64::from_bits(sh.worst.load(Relaxed));
                    let blowup = worst > limit;
                    // not past a blow-up: the state it reports is the end of this step
                    sh.next.store(update && step + 1 < max && !blowup, Relaxed);
                    sh.blowup.store(blowup, Relaxed);
                    sh.last_worst.store(worst.to_bits(), Relaxed);
                    sh.worst.store(0, Relaxed);
                    for f in [&sh.below, &sh.bad, &sh.moved] {
                        f.store(false, Relaxed);
                    }
                });
                let t2 = std::time::Instant::now();
                {
                    let next = sh.next.load(Relaxed);
                    // SAFETY: the pair pass that wrote the shares is over (barrier)
                    let (js, touch) = unsafe { (std::slice::from_raw_parts(raw.js, np), std::slice::from_raw_parts(raw.touch, np)) };
                    let rc = ReduceCtx {
                        fh: &fh,
                        wall_laws: this.params.wall_laws(),
                        dt: this.params.dt,
                        gravity: this.params.gravity,
                        container: &this.container,
                        walls: &this.walls,
                        floor_hole: this.orifice_open && this.container.orifice_width > 0.0,
                        in_offsets: &this.nl.in_offsets,
                        in_row: &this.in_row,
                        js,
                        touch,
                        x_built: &this.nl.x_built,
                        radius,
                        mass,
                        kick: &this.kick,
                        integrate: update,
                        next,
                    };
                    let mut fl = Flags { moved: fh.stale, ..Flags::default() };
                    claims.each(me, 2 * step + 2, |k| {
                        let (lo, hi) = row_range(k);
                        let m = hi - lo;
                        // SAFETY: task k alone owns rows lo..hi in this pass
                        let f = profile::task(pr, Pass::Reduce, k, || unsafe {
                            rc.rows(lo, std::slice::from_raw_parts_mut(raw.force.add(lo), m),
                                    std::slice::from_raw_parts_mut(raw.torque.add(lo), m),
                                    std::slice::from_raw_parts_mut(raw.vel.add(lo), m),
                                    std::slice::from_raw_parts_mut(raw.omega.add(lo), m),
                                    std::slice::from_raw_parts_mut(raw.wall_shear.add(lo), m),
                                    std::slice::from_raw_parts_mut(raw.pos.add(lo), m))
                        });
                        fl.below |= f.below;
                        fl.bad |= f.bad;
                        fl.moved |= f.moved;
                        fl.wall = fl.wall.max(f.wall);
                    });
                    for (a, v) in [(&sh.below, fl.below), (&sh.bad, fl.bad), (&sh.moved, fl.moved)] {
                        if v {
                            a.store(true, Relaxed);
                        }
                    }
                    // judged with the next step's pairs (the worst is taken after their pass)
                    sh.worst.fetch_max(fl.wall.to_bits(), Relaxed);
                }
                let t3 = std::time::Instant::now();
                barrier.wait(|| {
                    let next = sh.next.load(Relaxed);
                    let clear = !(sh.below.load(Relaxed) || sh.bad.load(Relaxed) || sh.moved.load(Relaxed));
                    sh.go_on.store(next && clear, Relaxed);
                    sh.steps.store(step + 1, Relaxed);
                });
                if let Some(p) = pr {
                    let t4 = std::time::Instant::now();
                    if lead {
                        p.add_wall(Pass::Pair, t2 - t0);
                        p.add_wall(Pass::Reduce, t4 - t2);
                        p.step();
                    }
                    p.add_wait(Pass::Pair, me, t2 - t1);
                    p.add_wait(Pass::Reduce, me, t4 - t3);
                }
                if !sh.go_on.load(Relaxed) {
                    break;
                }
            }
        };
        if size == 1 {
            member(0);
        } else {
            rayon::broadcast(|ctx| {
                if ctx.index() < size {
                    if let Err(e) = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| member(ctx.index()))) {
                        barrier.poison();
                        std::panic::resume_unwind(e);
                    }
                }
            });
        }
        let next = sh.next.load(Relaxed);
        TeamOut {
            steps: sh.steps.load(Relaxed),
            worst: f64::from_bits(sh.last_worst.load(Relaxed)),
            blowup: sh.blowup.load(Relaxed),
            flags: next.then(|| Flags { below: sh.below.load(Relaxed), bad: sh.bad.load(Relaxed), moved: sh.moved.load(Relaxed), wall: 0.0 }),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_member_that_panics_does_not_leave_the_others_waiting() {
        for sleep_first in [false, true] {
            let b = SpinBarrier::new(2);
            let waited = std::thread::scope(|s| {
                let h = s.spawn(|| std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| b.wait(|| {}))));
                if sleep_first {
                    std::thread::sleep(YIELD * 3); // the waiting thread is parked by now
                }
                b.poison(); // the other member panicked instead of arriving
                h.join().unwrap()
            });
            assert!(waited.is_err(), "the waiting member returned as if the barrier had passed");
        }
        // and a barrier nobody poisons still passes
        let b = SpinBarrier::new(2);
        std::thread::scope(|s| {
            s.spawn(|| b.wait(|| {}));
            b.wait(|| {});
        });
    }
}
