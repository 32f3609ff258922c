//! Per-pass timer of the step, on when `SILOFLOW_DEM_PROFILE` is set (to anything but `0`):
//! at the end of each `Dem::run` it prints to stderr, per pass, the wall time of the pass and,
//! per pool thread, the time spent inside its tasks (wall and the thread's own CPU clock). A
//! pass's wall time times the thread count minus its busy time is what the threads spent waiting
//! (imbalance, wake-up, join); wall time outside the passes is the step's serial part.
//! Off, it costs one branch per task.

use std::sync::atomic::{AtomicU64, Ordering::Relaxed};
use std::time::Instant;

/// The timed parts of a step.
#[derive(Clone, Copy, Debug)]
pub enum Pass {
    /// Half kick + drift + checks when not fused with the previous step's reduction.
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

#[derive(Default)]
struct Counts {
    calls: AtomicU64,
    wall_ns: AtomicU64,
    busy_ns: [AtomicU64; MAX_THREADS],
    cpu_ns: [AtomicU64; MAX_THREADS],
    tasks: AtomicU64,
    /// Per thread, summed over calls: from the pass's start to the thread's first task, and
    /// from its last task's end to the pass's end (a thread with no task counts the whole pass).
    late_ns: [AtomicU64; MAX_THREADS],
    early_ns: [AtomicU64; MAX_THREADS],
    /// This call's first task start and last task end per thread (ns since `epoch`).
    first: [AtomicU64; MAX_THREADS],
    last: [AtomicU64; MAX_THREADS],
    /// Busy time by task index (the first `MAX_TASKS`), to see how the work is spread.
    by_task: Vec<AtomicU64>,
}

const MAX_TASKS: usize = 256;

#[derive(Default)]
pub struct Profile {
    epoch: Option<Instant>,
    passes: [Counts; 5],
    steps: AtomicU64,
    run_ns: AtomicU64,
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

impl Profile {
    pub fn from_env() -> Option<Box<Profile>> {
        match std::env::var("SILOFLOW_DEM_PROFILE") {
            Ok(v) if !v.is_empty() && v != "0" => {
                let mut p = Profile { epoch: Some(Instant::now()), ..Default::default() };
                for c in &mut p.passes {
                    c.by_task = (0..MAX_TASKS).map(|_| AtomicU64::new(0)).collect();
                }
                Some(Box::new(p))
            }
            _ => None,
        }
    }

    fn now(&self) -> u64 {
        self.epoch.map_or(0, |e| e.elapsed().as_nanos() as u64)
    }

    /// Time one task of a parallel pass (on the thread that runs it).
    #[inline]
    pub fn task<R>(&self, pass: Pass, idx: usize, f: impl FnOnce() -> R) -> R {
        let (t0, c0) = (self.now(), thread_cpu_ns());
        let r = f();
        let t1 = self.now();
        let th = rayon::current_thread_index().unwrap_or(0).min(MAX_THREADS - 1);
        let c = &self.passes[pass as usize];
        c.busy_ns[th].fetch_add(t1 - t0, Relaxed);
        c.first[th].fetch_min(t0, Relaxed);
        if let Some(b) = c.by_task.get(idx) {
            b.fetch_add(t1 - t0, Relaxed);
        }
        c.last[th].fetch_max(t1, Relaxed);
        c.cpu_ns[th].fetch_add(thread_cpu_ns().saturating_sub(c0), Relaxed);
        c.tasks.fetch_add(1, Relaxed);
        r
    }

    /// Time a whole pass (wall, on the calling thread).
    #[inline]
    pub fn pass<R>(&self, pass: Pass, f: impl FnOnce() -> R) -> R {
        let c = &self.passes[pass as usize];
        for th in 0..MAX_THREADS {
            c.first[th].store(u64::MAX, Relaxed);
            c.last[th].store(0, Relaxed);
        }
        let t0 = self.now();
        let r = f();
        let t1 = self.now();
        c.wall_ns.fetch_add(t1 - t0, Relaxed);
        c.calls.fetch_add(1, Relaxed);
        for th in 0..MAX_THREADS {
            let (a, b) = (c.first[th].load(Relaxed), c.last[th].load(Relaxed));
            let (late, early) = if a == u64::MAX { (t1 - t0, 0) } else { (a.saturating_sub(t0), t1.saturating_sub(b)) };
            c.late_ns[th].fetch_add(late, Relaxed);
            c.early_ns[th].fetch_add(early, Relaxed);
        }
        r
    }

    pub fn step(&self) {
        self.steps.fetch_add(1, Relaxed);
    }

    /// Print what was gathered since the last report (over `wall` seconds of `run`) and reset.
    pub fn report(&self, threads: usize, wall: f64) {
        let ms = |a: &AtomicU64| a.swap(0, Relaxed) as f64 * 1e-6;
        self.run_ns.fetch_add((wall * 1e9) as u64, Relaxed);
        let steps = self.steps.swap(0, Relaxed);
        let total = ms(&self.run_ns);
        let mut inside = 0.0;
        let mut out = format!("dem profile: {steps} steps, {threads} threads, run {total:.1} ms\n");
        for (k, name) in PASSES.iter().enumerate() {
            let c = &self.passes[k];
            let (calls, tasks) = (c.calls.swap(0, Relaxed), c.tasks.swap(0, Relaxed));
            let wall = ms(&c.wall_ns);
            let busy: Vec<f64> = (0..threads.min(MAX_THREADS)).map(|t| ms(&c.busy_ns[t])).collect();
            let cpu: Vec<f64> = (0..threads.min(MAX_THREADS)).map(|t| ms(&c.cpu_ns[t])).collect();
            let late: Vec<f64> = (0..threads.min(MAX_THREADS)).map(|t| ms(&c.late_ns[t])).collect();
            let early: Vec<f64> = (0..threads.min(MAX_THREADS)).map(|t| ms(&c.early_ns[t])).collect();
            for t in threads.min(MAX_THREADS)..MAX_THREADS {
                c.late_ns[t].store(0, Relaxed);
                c.early_ns[t].store(0, Relaxed);
            }
            inside += wall;
            if calls == 0 {
                continue;
            }
            let fmt = |v: &[f64]| v.iter().map(|x| format!("{x:.1}")).collect::<Vec<_>>().join(" ");
            let by: Vec<f64> = c.by_task.iter().map(ms).collect();
            let nt = by.iter().rposition(|&x| x > 0.0).map_or(0, |k| k + 1);
            let spread = if nt > 1 {
                let (a, b) = (by[..nt / 2].iter().sum::<f64>(), by[nt / 2..nt].iter().sum::<f64>());
                format!("; tasks: {nt}, first half / second half {a:.1} / {b:.1} ms, largest {:.2} ms",
                        by[..nt].iter().cloned().fold(0.0, f64::max))
            } else {
                String::new()
            };
            let idle = if tasks > 0 { threads as f64 * wall - busy.iter().sum::<f64>() } else { f64::NAN };
            out += &format!(
                "  {name:>8}: {calls:>6} calls {tasks:>7} tasks  wall {wall:>8.1} ms ({:>4.1} %)  busy/thread [{}] ms  \
                 cpu/thread [{}] ms  waiting {idle:.1} ms (before first task [{}], after last [{}]){spread}\n",
                100.0 * wall / total, fmt(&busy), fmt(&cpu), fmt(&late), fmt(&early));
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
