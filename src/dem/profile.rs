//! Per-pass timer of the step, on when `SILOFLOW_DEM_PROFILE` is set (to anything but `0`):
//! at the end of each `Dem::run` it prints to stderr, per pass, its wall time and, per pool
//! thread, the time spent inside its tasks (wall and the thread's own CPU clock) and waiting at
//! the barrier that ends the pass (`team.rs`), and how the work spread over the tasks. Wall time
//! outside the passes is the serial part of the steps. Off, it costs one branch per task.

use std::sync::atomic::{AtomicU64, Ordering::Relaxed};
use std::time::{Duration, Instant};

/// The timed parts of a step.
#[derive(Clone, Copy, Debug)]
pub enum Pass {
    /// Half kick + drift + checks when not fused with the previous step's per-particle pass.
    First,
    /// Removal or reinsertion of drained particles.
    Drain,
    Rebuild,
    Pair,
    /// Partner shares, walls, gravity, final kick and the fused next first half.
    Reduce,
}

const PASSES: [&str; 5] = ["first", "drain", "rebuild", "pair", "reduce"];
const MAX_THREADS: usize = 8;
const MAX_TASKS: usize = 4096;

#[derive(Default)]
struct Counts {
    calls: AtomicU64,
    wall_ns: AtomicU64,
    tasks: AtomicU64,
    busy_ns: [AtomicU64; MAX_THREADS],
    cpu_ns: [AtomicU64; MAX_THREADS],
    wait_ns: [AtomicU64; MAX_THREADS],
    /// busy time by task index (the first `MAX_TASKS`)
    by_task: Vec<AtomicU64>,
}

#[derive(Default)]
pub struct Profile {
    passes: [Counts; 5],
    steps: AtomicU64,
}

/// The calling thread's CPU time in ns (0 where unsupported).
fn thread_cpu_ns() -> u64 {
    #[cfg(target_os = "linux")]
    {
        #[repr(C)]
        struct Timespec {
            sec: i64,
            nsec: i64,
        }
        extern "C" {
            fn clock_gettime(clk: i32, tp: *mut Timespec) -> i32;
        }
        const CLOCK_THREAD_CPUTIME_ID: i32 = 3;
        let mut ts = Timespec { sec: 0, nsec: 0 };
        // SAFETY: a valid out-pointer to a struct of the C layout
        if unsafe { clock_gettime(CLOCK_THREAD_CPUTIME_ID, &mut ts) } == 0 {
            return ts.sec as u64 * 1_000_000_000 + ts.nsec as u64;
        }
    }
    0
}

fn thread() -> usize {
    rayon::current_thread_index().unwrap_or(0).min(MAX_THREADS - 1)
}

impl Profile {
    pub fn from_env() -> Option<Box<Profile>> {
        match std::env::var("SILOFLOW_DEM_PROFILE") {
            Ok(v) if !v.is_empty() && v != "0" => {
                let mut p = Profile::default();
                for c in &mut p.passes {
                    c.by_task = (0..MAX_TASKS).map(|_| AtomicU64::new(0)).collect();
                }
                Some(Box::new(p))
            }
            _ => None,
        }
    }

    /// Time task `idx` of a parallel pass (on the thread that runs it).
    #[inline]
    pub fn task<R>(&self, pass: Pass, idx: usize, f: impl FnOnce() -> R) -> R {
        let (t0, c0) = (Instant::now(), thread_cpu_ns());
        let r = f();
        let ns = t0.elapsed().as_nanos() as u64;
        let (c, th) = (&self.passes[pass as usize], thread());
        c.busy_ns[th].fetch_add(ns, Relaxed);
        c.cpu_ns[th].fetch_add(thread_cpu_ns().saturating_sub(c0), Relaxed);
        c.tasks.fetch_add(1, Relaxed);
        if let Some(b) = c.by_task.get(idx) {
            b.fetch_add(ns, Relaxed);
        }
        r
    }

    /// Time a whole pass run by the calling thread (it may fork rayon tasks).
    pub fn pass<R>(&self, pass: Pass, f: impl FnOnce() -> R) -> R {
        let t0 = Instant::now();
        let r = f();
        self.add_wall(pass, t0.elapsed());
        r
    }

    pub fn add_wall(&self, pass: Pass, d: Duration) {
        let c = &self.passes[pass as usize];
        c.wall_ns.fetch_add(d.as_nanos() as u64, Relaxed);
        c.calls.fetch_add(1, Relaxed);
    }

    /// Time `thread` spent at the barrier that ends `pass`.
    pub fn add_wait(&self, pass: Pass, thread: usize, d: Duration) {
        self.passes[pass as usize].wait_ns[thread.min(MAX_THREADS - 1)].fetch_add(d.as_nanos() as u64, Relaxed);
    }

    pub fn step(&self) {
        self.steps.fetch_add(1, Relaxed);
    }

    /// Print what was gathered since the last report (over `wall` seconds of `run`) and reset.
    pub fn report(&self, threads: usize, wall: f64) {
        let ms = |a: &AtomicU64| a.swap(0, Relaxed) as f64 * 1e-6;
        let list = |v: &[AtomicU64]| v[..threads.min(MAX_THREADS)].iter().map(|a| format!("{:.1}", ms(a))).collect::<Vec<_>>().join(" ");
        let total = wall * 1e3;
        let mut inside = 0.0;
        let mut out = format!("dem profile: {} steps, {threads} threads, run {total:.1} ms\n", self.steps.swap(0, Relaxed));
        for (k, name) in PASSES.iter().enumerate() {
            let c = &self.passes[k];
            let (calls, tasks, wall) = (c.calls.swap(0, Relaxed), c.tasks.swap(0, Relaxed), ms(&c.wall_ns));
            inside += wall;
            if calls == 0 {
                continue;
            }
            let by: Vec<f64> = c.by_task.iter().map(ms).collect();
            let nt = by.iter().rposition(|&x| x > 0.0).map_or(0, |k| k + 1);
            let spread = if nt > 1 {
                let (a, b) = (by[..nt / 2].iter().sum::<f64>(), by[nt / 2..nt].iter().sum::<f64>());
                format!("; {nt} tasks: first half / second half {a:.1} / {b:.1} ms, largest {:.3} ms",
                        by[..nt].iter().cloned().fold(0.0, f64::max))
            } else {
                String::new()
            };
            out += &format!(
                "  {name:>8}: {calls:>6} calls {tasks:>7} tasks  wall {wall:>8.1} ms ({:>4.1} %)  in tasks/thread [{}] ms  \
                 cpu [{}] ms  at the barrier [{}] ms{spread}\n",
                100.0 * wall / total, list(&c.busy_ns), list(&c.cpu_ns), list(&c.wait_ns));
        }
        out += &format!("  {:>8}: wall {:.1} ms ({:.1} %)\n", "serial", total - inside, 100.0 * (total - inside) / total);
        eprint!("{out}");
    }
}

/// [`Profile::task`] when profiling, else just `f()`.
#[inline(always)]
pub fn task<R>(p: Option<&Profile>, pass: Pass, idx: usize, f: impl FnOnce() -> R) -> R {
    match p {
        Some(p) => p.task(pass, idx, f),
        None => f(),
    }
}

/// [`Profile::pass`] when profiling, else just `f()`.
#[inline(always)]
pub fn pass<R>(p: Option<&Profile>, which: Pass, f: impl FnOnce() -> R) -> R {
    match p {
        Some(p) => p.pass(which, f),
        None => f(),
    }
}
