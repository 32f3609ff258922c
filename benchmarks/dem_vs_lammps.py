"""siloflow's DEM against LAMMPS on the LAMMPS-settled bed (issue 12; target: at least 2x
LAMMPS's throughput at equal core count).

The bed is beds/settled_20k.data.xz (20,000 spheres settled by LAMMPS in the
correlation silo's 50 x 8 d cross-section, top near 45 d); Hertz with history and walls with the
``dem-correlation-silo`` constants (mapped to LAMMPS by ``siloflow.lammps``), dt = 1e-4, from the
bed's own velocities. Two settings, each code in its own process, alternated:

* ``settled``: closed floor (``lammps.input_deck`` as exported, without the dump).
* ``draining``: circular orifice of radius 4 at x = y = 0, periodic reinsertion at z = 60
  (``--reinsert``). siloflow: ``orifice_shape="circle"``, ``reinsert_height``. LAMMPS has no exact
  equivalent (which is why ``siloflow lammps export`` refuses circles): here the floor is
  ``fix wall/gran/region`` on the union of the half-space z >= 0 and the hole's cylinder below it
  (a tube wall under the rim instead of siloflow's rim edge), and reinsertion is a periodic z
  boundary from z = -1 to the reinsertion height, which maps z -> z + (h + 1) exactly as siloflow's
  ``h + (z - z_remove)`` with z_remove = -1. Same work, not the same trajectory: the discharge of
  both is printed.

Timed: siloflow, the wall time of ``DemEngine.run(steps)`` after ``add_particles`` + ``setup()``;
LAMMPS, ``mpirun --allow-run-as-root -np 1|2 lmp`` with OMP_NUM_THREADS=1, its "Loop time of".
``SILOFLOW_DEM_ISA`` (scalar, avx2, avx512) picks siloflow's pair kernel; ``--isa`` runs each named.
``--baseline DIR`` also times another build of siloflow (a folder holding a ``siloflow`` package with
its ``_engine``, e.g. a copy of ``python/siloflow`` made before a change) in the same alternation:
baseline, this build, LAMMPS, per repeat. Memory: siloflow's peak resident memory is its child's
own VmHWM (exact; the parent does not sample it, which at 2 threads on 2 cores would take time
from the run), LAMMPS's the peak of its process tree sampled every 20 ms.

``--scale N1,N2,...`` instead times the closed-floor bed tiled side by side (k x m copies in a
k·50 x m·8 d container) at each size for ``--scale-steps`` steps: cost per particle-step, peak RSS
per particle, LAMMPS beside it up to ``--lammps-max`` particles; ``--plot FILE`` draws the curve.

    .venv/bin/python benchmarks/dem_vs_lammps.py [--steps 2000] [--threads 1,2] [--settings settled,draining]
    .venv/bin/python benchmarks/dem_vs_lammps.py --scale 20000,100000,200000,500000,1000000 --plot scale.png
"""

from __future__ import annotations

import argparse
import json
import lzma
import os
import re
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from siloflow import _engine
from siloflow.bridges import lammps
from siloflow.scenario import load_scenario

from machine import describe  # benchmarks/machine.py

# The reference bed, in the repository (beds/README.md).
BED = str(Path(__file__).resolve().parents[1] / "beds" / "settled_20k.data.xz")
WIDTH, DEPTH = 50.0, 8.0
ORIFICE_RADIUS = 4.0


def scenario(width: float, depth: float, top: float, dt: float):
    return load_scenario("dem-correlation-silo", [
        "orifice.width=0", "run.reinsert=false", f"container.width={width!r}", f"container.depth={depth!r}",
        f"container.fill_height={top!r}", f"dem.dt={dt!r}", "particles.count=1"])


def read_bed(path: str) -> tuple[np.ndarray, np.ndarray]:
    """Positions and velocities of a LAMMPS data file (xz or plain), in id order."""
    raw = lzma.open(path, "rt") if path.endswith(".xz") else open(path)
    with raw as fh:
        text = fh.read()
    def section(name: str, cols: int) -> np.ndarray:
        body = text.split(name, 1)[1].split("\n\n", 2)[1]
        rows = np.array([line.split()[:cols] for line in body.strip().splitlines()], dtype=np.float64)
        return rows[np.argsort(rows[:, 0])]  # id order

    pos = section("Atoms", 7)[:, 4:7]
    vel = section("Velocities", 4)[:, 1:4] if "Velocities" in text else np.zeros_like(pos)
    return pos, vel


def tiled(pos: np.ndarray, vel: np.ndarray, kx: int, ky: int):
    """kx x ky copies of the bed side by side: a (kx·50) x (ky·8) d container."""
    shift = [np.array([WIDTH * (a - 0.5 * (kx - 1)), DEPTH * (b - 0.5 * (ky - 1)), 0.0])
             for a in range(kx) for b in range(ky)]
    return np.concatenate([pos + s for s in shift]), np.concatenate([vel] * len(shift))


def deck(scn, steps: int, draining: bool, reinsert: float) -> str:
    text = lammps.input_deck(scn, data="data.silo", steps=steps, thermo_every=steps)
    lines = [line for line in text.splitlines() if not line.startswith(("dump ", "dump_modify"))]
    if draining:
        style, _, (_, _, wall) = lammps.mapped_coefficients(scn)
        floor = [
            "region          above block -1e4 1e4 -1e4 1e4 0.0 1e4 units box",
            f"region          hole cylinder z 0.0 0.0 {ORIFICE_RADIUS!r} -1e4 0.0 units box",
            "region          open union 2 above hole",
            f"fix             floor all wall/gran/region {style} {wall.args()} region open",
        ]
        out = []
        for line in lines:
            if line.startswith("boundary"):
                line = "boundary        f f p"
            if line.startswith("fix             floor"):
                out += floor
                continue
            out.append(line)
        lines = out
    return "\n".join(lines) + "\n"


def data_file(scn, pos, vel, draining: bool, reinsert: float) -> str:
    text = lammps.data_file(scn, lammps.BedState(pos, vel, np.zeros_like(pos), "settled_20k"))
    if draining:  # the periodic z box from z_remove to the reinsertion height
        text = re.sub(r"^\S+ \S+ zlo zhi$", f"{lammps.Z_REMOVE!r} {reinsert!r} zlo zhi", text, count=1, flags=re.M)
    return text


def child_siloflow(args) -> None:
    """Runs in its own process: reads the bed, sets up (untimed), times run(steps)."""
    z = np.load(args.data)
    scn = scenario(args.width, args.depth, 50.0, args.dt)
    d = scn.dem
    draining = args.setting == "draining"
    eng = _engine.DemEngine(
        width=args.width, depth=args.depth, orifice_width=2 * ORIFICE_RADIUS if draining else 0.0,
        orifice_shape="circle", contact=d.contact, kn=d.kn, kt=d.kt, gamma_n=d.gamma_n, gamma_t=d.gamma_t,
        mu=d.mu, mu_walls=d.mu_walls, dt=d.dt, gravity=d.gravity, skin=d.skin, max_overlap=d.max_overlap,
        reinsert_height=args.reinsert if draining else None, threads=args.threads, seed=1)
    eng.add_particles(z["pos"], velocities=z["vel"], ids=np.arange(len(z["pos"]), dtype=np.int64))
    if draining:
        eng.open_orifice()
    eng.setup()
    ps0 = eng.particle_steps
    s0, t0, c0 = cpu_ticks(), time.perf_counter(), time.process_time()
    eng.run(args.steps)
    s1, wall, cpu = cpu_ticks(), time.perf_counter() - t0, time.process_time() - c0
    # the share of the CPUs other processes used meanwhile (a 2-thread run that shares a core is
    # contention, not scaling)
    hz = os.sysconf("SC_CLK_TCK")
    others = max(0.0, (s1[1] - s0[1]) / hz - cpu) / max((s1[0] - s0[0]) / hz, 1e-9)
    # the peak resident memory of this process since its exec (VmHWM: exact, rebuilds included)
    hwm = next(int(line.split()[1]) for line in open("/proc/self/status") if line.startswith("VmHWM"))
    print(json.dumps({"wall": wall, "cpu": cpu, "others": others, "hwm_kb": hwm, "particle_steps": eng.particle_steps - ps0, "n": eng.n_inside,
                      "threads": eng.threads, "rebuilds": eng.rebuilds, "contacts": eng.contacts,
                      "discharged": eng.discharged, "ke": eng.kinetic_energy}))


def cpu_ticks() -> tuple[int, int]:
    """All CPUs' (total, busy) time in clock ticks since boot, from /proc/stat."""
    v = [int(x) for x in open("/proc/stat").readline().split()[1:9]]
    return sum(v), sum(v) - v[3] - v[4]


def tree_rss_kb(root: int) -> int:
    """Resident memory (kB) of a process and all its descendants, from /proc."""
    kids: dict[int, list[int]] = {}
    for d in os.listdir("/proc"):
        if d.isdigit():
            try:
                ppid = int(open(f"/proc/{d}/stat").read().rsplit(")", 1)[1].split()[1])
            except (OSError, IndexError, ValueError):
                continue
            kids.setdefault(ppid, []).append(int(d))
    total, todo = 0, [root]
    while todo:
        pid = todo.pop()
        todo += kids.get(pid, [])
        try:
            total += int(open(f"/proc/{pid}/statm").read().split()[1]) * os.sysconf("SC_PAGE_SIZE") // 1024
        except (OSError, IndexError, ValueError):
            pass
    return total


def waited(cmd, cwd, env=None, sample: bool = True) -> tuple[str, int]:
    """Run cmd, return (stdout+stderr, peak resident memory in kB of the process tree, sampled every
    20 ms: wait4's ru_maxrss would include this big parent's image, inherited across fork + exec).
    ``sample=False``: just wait (0 for the memory), for a child that reports its own peak: the
    sampling walks /proc and takes ~3 % of a CPU, which a 2-thread run on 2 cores feels."""
    with tempfile.TemporaryFile(mode="w+") as out:
        proc = subprocess.Popen(cmd, cwd=cwd, env=env, stdout=out, stderr=subprocess.STDOUT)
        peak = 0
        while sample and proc.poll() is None:
            peak = max(peak, tree_rss_kb(proc.pid))
            time.sleep(0.02)
        proc.wait()
        out.seek(0)
        text = out.read()
    if proc.returncode != 0:
        sys.exit(f"{' '.join(map(str, cmd))} failed ({proc.returncode}):\n{text[-3000:]}")
    return text, peak


def run_siloflow(work: Path, args, setting: str, threads: int, steps: int, isa: str | None,
                 build: str | None = None) -> dict:
    """One timed child run; ``build``: a folder put first on its PYTHONPATH (``--baseline``)."""
    cmd = [sys.executable, __file__, "--child", "--data", str(work / "bed.npz"), "--steps", str(steps),
           "--threads", str(threads), "--width", repr(args.width_), "--depth", repr(args.depth_),
           "--dt", repr(args.dt), "--setting", setting, "--reinsert", repr(args.reinsert)]
    env = dict(os.environ, OPENBLAS_NUM_THREADS="1")
    if build:
        env["PYTHONPATH"] = os.pathsep.join([build] + [p for p in [env.get("PYTHONPATH")] if p])
    if isa:
        env["SILOFLOW_DEM_ISA"] = isa
    text, _ = waited(cmd, work, env, sample=False)
    r = json.loads(text.strip().splitlines()[-1])
    r["rate"] = r["particle_steps"] / r["wall"]
    r["rss_kb"] = r["hwm_kb"]
    return r


def run_lammps(work: Path, lmp: str, n: int, ranks: int) -> dict:
    env = dict(os.environ, OMP_NUM_THREADS="1")
    text, rss = waited(["mpirun", "--allow-run-as-root", "-np", str(ranks), lmp, "-in", "in.silo", "-log", "none"],
                       work, env)
    m = re.search(r"Loop time of ([0-9.eE+-]+) on (\d+) procs for (\d+) steps with (\d+) atoms", text)
    if not m:
        sys.exit(f"no 'Loop time of' line in LAMMPS's output:\n{text[-3000:]}")
    loop, steps, atoms = float(m.group(1)), int(m.group(3)), int(m.group(4))
    mem = re.search(r"Per MPI rank memory allocation \(min/avg/max\) = ([0-9.]+) \| ([0-9.]+) \| ([0-9.]+) Mbytes", text)
    nb = re.search(r"Neighbor list builds = (\d+)", text)
    th = re.search(rf"^\s*{steps}\s+{atoms}\s+(\S+)\s+(\S+)\s*$", text, re.M)
    return {"wall": loop, "rate": n * steps / loop, "atoms": atoms, "rss_kb": rss,
            "own_kb": float(mem.group(3)) * ranks * 1024 if mem else float("nan"),
            "rebuilds": int(nb.group(1)) if nb else -1,
            "ke": float(th.group(1)) + float(th.group(2)) if th else float("nan")}


def prepare(base: Path, name: str, pos, vel, args, setting: str, steps: int, with_lammps: bool) -> Path:
    work = base / name
    work.mkdir(parents=True, exist_ok=True)
    np.savez(work / "bed.npz", pos=pos, vel=vel)
    if with_lammps:
        scn = scenario(args.width_, args.depth_, float(pos[:, 2].max()) + 0.5, args.dt)
        draining = setting == "draining"
        (work / "data.silo").write_text(data_file(scn, pos, vel, draining, args.reinsert), encoding="ascii")
        (work / "in.silo").write_text(deck(scn, steps, draining, args.reinsert), encoding="ascii")
    return work


def compare(args, base: Path, lmp: str, pos, vel) -> None:
    n = len(pos)
    isas = args.isa.split(",") if args.isa else [None]
    print(f"{'setting':>9} {'thr':>3} {'isa':>7} | {'siloflow Mps/s':>14} {'LAMMPS Mps/s':>12} {'ratio':>6} | "
          f"{'RSS B/particle silo / lmp':>26} | discharged s/l | rebuilds s/l | all runs (M/s)")
    for setting in args.settings.split(","):
        work = prepare(base, setting, pos, vel, args, setting, args.steps, True)
        for t in [int(x) for x in args.threads.split(",")]:
            for isa in isas:
                # alternate the codes, keep each one's fastest of --repeat runs (the machine is shared)
                runs, base_runs = [], []
                for _ in range(args.repeat):
                    if args.baseline:
                        base_runs.append(run_siloflow(work, args, setting, t, args.steps, isa, args.baseline))
                    runs.append((run_siloflow(work, args, setting, t, args.steps, isa), run_lammps(work, lmp, n, t)))
                s = max((r[0] for r in runs), key=lambda r: r["rate"])
                lm = max((r[1] for r in runs), key=lambda r: r["rate"])
                all_s = " ".join(f"{r[0]['rate'] / 1e6:.2f} (others {100 * r[0]['others']:.0f} %)" for r in runs)
                all_l = " ".join(f"{r[1]['rate'] / 1e6:.2f}" for r in runs)
                print(f"{setting:>9} {t:>3} {isa or 'best':>7} | {s['rate'] / 1e6:>14.2f} {lm['rate'] / 1e6:>12.2f} "
                      f"{s['rate'] / lm['rate']:>6.2f} | {s['rss_kb'] * 1024 / n:>12.0f} / {lm['rss_kb'] * 1024 / n:<11.0f} | "
                      f"{s['discharged']:>6} / {n - lm['atoms'] if setting == 'settled' else '-':<5} | "
                      f"{s['rebuilds']}/{lm['rebuilds']} | silo {all_s}; lmp {all_l}  (load {os.getloadavg()[0]:.1f}, "
                      f"KE silo {s['ke']:.4e} lmp {lm['ke']:.4e})", flush=True)
                if base_runs:
                    b = max(base_runs, key=lambda r: r["rate"])
                    all_b = " ".join(f"{r['rate'] / 1e6:.2f} (others {100 * r['others']:.0f} %)" for r in base_runs)
                    print(f"{'':>9} {'':>3} {'':>7}   baseline {b['rate'] / 1e6:.2f} M/s, ratio to LAMMPS "
                          f"{b['rate'] / lm['rate']:.2f}; this build / baseline {s['rate'] / b['rate']:.2f}; "
                          f"baseline runs {all_b}; KE {b['ke']:.4e}; RSS {b['rss_kb'] * 1024 / n:.0f} B/particle", flush=True)


def scale(args, base: Path, lmp: str, pos0, vel0) -> None:
    t = int(args.threads.split(",")[0])
    rows = []
    print(f"{'particles':>9} {'tiles':>6} | {'silo ns/p-step':>14} {'lmp ns/p-step':>13} {'ratio':>6} | "
          f"{'RSS B/particle silo / lmp':>26} | all runs (M/s)")
    for n in [int(float(x)) for x in args.scale.split(",")]:
        tiles = max(1, round(n / len(pos0)))
        # a roughly square floor: ky copies along y (8 d each), kx along x (50 d each)
        ky = max(k for k in range(1, tiles + 1) if tiles % k == 0 and k * k <= tiles * WIDTH / DEPTH)
        kx = tiles // ky
        pos, vel = tiled(pos0, vel0, kx, ky)
        args.width_, args.depth_ = WIDTH * kx, DEPTH * ky
        with_l = len(pos) <= args.lammps_max
        work = prepare(base, f"scale{len(pos)}", pos, vel, args, "settled", args.scale_steps, with_l)
        runs = []
        for _ in range(args.repeat):
            s = run_siloflow(work, args, "settled", t, args.scale_steps, None)
            lm = run_lammps(work, lmp, len(pos), t) if with_l else None
            runs.append((s, lm))
        s = max((r[0] for r in runs), key=lambda r: r["rate"])
        lm = max((r[1] for r in runs), key=lambda r: r["rate"]) if with_l else None
        row = {"n": len(pos), "silo_ns": 1e9 / s["rate"], "silo_rss": s["rss_kb"] * 1024 / len(pos),
               "lmp_ns": 1e9 / lm["rate"] if lm else None, "lmp_rss": lm["rss_kb"] * 1024 / len(pos) if lm else None}
        rows.append(row)
        print(f"{len(pos):>9} {kx}x{ky:<4} | {row['silo_ns']:>14.1f} {row['lmp_ns'] or float('nan'):>13.1f} "
              f"{(row['lmp_ns'] or float('nan')) / row['silo_ns']:>6.2f} | {row['silo_rss']:>12.0f} / "
              f"{row['lmp_rss'] or float('nan'):<11.0f} | silo "
              + " ".join(f"{r[0]['rate'] / 1e6:.2f}" for r in runs)
              + ("; lmp " + " ".join(f"{r[1]['rate'] / 1e6:.2f}" for r in runs) if with_l else "")
              + f"  (load {os.getloadavg()[0]:.1f})", flush=True)
    (base / "scale.json").write_text(json.dumps(rows, indent=1))
    if args.plot:
        import matplotlib
        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
        fig, ax = plt.subplots(figsize=(6, 4))
        ax.plot([r["n"] for r in rows], [r["silo_ns"] for r in rows], "o-", label=f"siloflow, {t} thread(s)")
        lr = [r for r in rows if r["lmp_ns"]]
        ax.plot([r["n"] for r in lr], [r["lmp_ns"] for r in lr], "s--", label=f"LAMMPS, {t} rank(s)")
        ax.set_xscale("log")
        ax.set_ylim(0, None)
        ax.set_xlabel("particles")
        ax.set_ylabel("ns per particle-step")
        ax.set_title("settled bed tiled, closed floor, Hertz with history")
        ax.legend()
        fig.tight_layout()
        fig.savefig(args.plot, dpi=120)
        print(f"plot: {args.plot}")


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("--bed", default=BED)
    p.add_argument("--steps", type=int, default=2000)
    p.add_argument("--settings", default="settled,draining")
    p.add_argument("--threads", default="1,2", help="siloflow threads = LAMMPS MPI ranks")
    p.add_argument("--isa", help="comma-separated SILOFLOW_DEM_ISA values to time (default: the engine's choice)")
    p.add_argument("--dt", type=float, default=1e-4)
    p.add_argument("--reinsert", type=float, default=60.0, help="reinsertion height of the draining setting")
    p.add_argument("--repeat", type=int, default=1, help="runs of each code per row; the fastest is shown")
    p.add_argument("--scale", help="particle counts for the cost-per-particle-step curve (tiled bed)")
    p.add_argument("--scale-steps", type=int, default=200)
    p.add_argument("--lammps-max", type=int, default=1_000_000, help="largest bed LAMMPS runs in --scale")
    p.add_argument("--plot", help="--scale: write the curve here (PNG)")
    p.add_argument("--keep", help="write the beds and decks here (default: a temporary folder)")
    p.add_argument("--baseline", help="folder holding another build's siloflow package, timed beside this one")
    # the timed child process
    p.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    p.add_argument("--data", help=argparse.SUPPRESS)
    p.add_argument("--width", type=float, help=argparse.SUPPRESS)
    p.add_argument("--depth", type=float, help=argparse.SUPPRESS)
    p.add_argument("--setting", help=argparse.SUPPRESS)
    args = p.parse_args()
    if args.baseline and not (Path(args.baseline) / "siloflow" / "__init__.py").is_file():
        print(f"--baseline {args.baseline}: no siloflow package in that folder", file=sys.stderr)
        sys.exit(2)
    if args.child:
        args.threads = int(args.threads)
        return child_siloflow(args)
    lmp = lammps.find_lmp()
    if lmp is None:
        sys.exit("no LAMMPS binary (apt-get install --no-install-recommends lammps, or SILOFLOW_LMP)")
    ver = subprocess.run([lmp, "-h"], capture_output=True, text=True).stdout
    ver = re.search(r"Large-scale Atomic/Molecular Massively Parallel Simulator - (.+?)\n", ver)
    flags = open("/proc/cpuinfo").read() if os.path.exists("/proc/cpuinfo") else ""
    best = "avx512" if " avx512f" in flags else "avx2" if " avx2" in flags else "scalar"
    print(f"machine: {describe()}, "
          f"load {os.getloadavg()[0]:.2f}; LAMMPS {lmp} ({ver.group(1).strip() if ver else '?'}); "
          f"siloflow kernel: {os.environ.get('SILOFLOW_DEM_ISA') or best}")
    pos, vel = read_bed(args.bed)
    print(f"bed: {args.bed}: {len(pos)} spheres, top {pos[:, 2].max():.2f} d; dt {args.dt:g}; times exclude setup")
    base = Path(args.keep) if args.keep else Path(tempfile.mkdtemp(prefix="dem-vs-lammps-"))
    args.width_, args.depth_ = WIDTH, DEPTH
    if args.scale:
        scale(args, base, lmp, pos, vel)
    else:
        print(f"{args.steps} steps; draining: circular orifice radius {ORIFICE_RADIUS:g}, reinsertion at "
              f"{args.reinsert:g}")
        compare(args, base, lmp, pos, vel)
    print(f"beds and decks in {base}")


if __name__ == "__main__":
    main()
