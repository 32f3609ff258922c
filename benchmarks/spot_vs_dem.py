"""The relaxed spot model against siloflow's DEM on the same silo and bed (issue 11 §1): wall
time per drained particle, at equal cores, and the spot packing's validity (issue 11 §2).

The correlation silo (walls x = ±25, y = ±4, circular orifice of radius 4, periodic
reinsertion), from the LAMMPS-settled reference bed beds/settled_20k.data.xz
(20,000 spheres, top ~45 d) and from a 55,000-sphere bed made of copies of it stacked on top of
each other (each copy lifted clear of the one below; DEM settles the seams in its first tau).
Every model runs through the ``siloflow run`` command line in its own process:

* DEM: ``dem-correlation-silo`` with ``particles.from`` the bed, ``--threads T``, for
  ``--dem-tau`` tau (snapshots every 0.25 tau, reinsertion 5 d above the bed).
* spot: ``spot-silo-3d`` (R_s = 2.5, b_s = 1.5, dz = 0.2, w = 0.01, discharge 73 per tau as
  DEM's) with ``spot.relax = true`` (and ``spot.relax_every = K`` for each ``--relax-every``),
  and the basic model (no relaxation) for reference, long enough to drain ``--spot-drain``.

The cost is the run's own wall clock (log.txt: wall seconds at each snapshot) over the drained
particles, counted after a transient (``--skip-tau`` of DEM, while the flow starts; the first
``--skip-drained`` particles of the spot model, while the first spots compact the bed): seconds
per drained particle, and the ratio DEM / spot within each repetition (DEM's run, then the spot
runs, each ``--spot-runs`` times and its median taken: a spot run is a few seconds, which a
burst of the VM's stolen time stretches by up to a third, where DEM's minutes average them).
Validity, from the last frame of trajectory.h5: the fraction of particles overlapping a
neighbour by more than 0.1 d, and the packing fraction (centres counted) of the column over the
orifice (|x| < 4, 3 d above the floor to 8 d below the bed top) and of a wider band (|x| < 15),
against DEM's last frame.

    .venv/bin/python benchmarks/spot_vs_dem.py                       # both beds, 1 thread
    .venv/bin/python benchmarks/spot_vs_dem.py --beds 20k --repeat 2 --relax-every 1,4,8
    .venv/bin/python benchmarks/spot_vs_dem.py --beds 20k --repeat 3 --threads 1,2   # both, interleaved
"""

from __future__ import annotations

import argparse
import json
import lzma
import os
import subprocess
import sys
import time
from pathlib import Path

import h5py
import numpy as np
from scipy.spatial import cKDTree

from machine import describe  # benchmarks/machine.py

ROOT = Path(__file__).resolve().parent.parent
BED = ROOT / "beds" / "settled_20k.data.xz"


def read_bed(path: Path) -> tuple[list[str], np.ndarray]:
    """The reference bed's header lines and its Atoms rows (id type diameter density x y z ...)."""
    text = lzma.open(path, "rt").read().splitlines()
    start = next(i for i, line in enumerate(text) if line.startswith("Atoms")) + 2
    stop = next((i for i, line in enumerate(text) if line.startswith("Velocities")), len(text))
    rows = np.array([line.split()[:7] for line in text[start:stop] if line.strip()], dtype=float)
    return text[:start - 2], rows


def write_bed(path: Path, header: list[str], rows: np.ndarray) -> float:
    """A LAMMPS data file (atom_style sphere) of `rows`, at rest; returns the bed top."""
    top = float(rows[:, 6].max()) + 0.5
    lines = []
    for line in header:
        if line.endswith(" atoms"):
            line = f"{len(rows)} atoms"
        elif line.endswith("zlo zhi"):
            line = f"-5 {max(176.0, 2 * top)} zlo zhi"
        lines.append(line)
    lines += ["Atoms # sphere", ""]
    lines += [f"{i + 1} 1 " + " ".join(repr(float(v)) for v in r[2:7]) + " 0 0 0" for i, r in enumerate(rows)]
    path.write_text("\n".join(lines) + "\n")
    return top


def make_beds(work: Path, names: list[str]) -> dict[str, tuple[Path, float, int]]:
    """{name: (data file, bed top, particles)}: the reference bed, and copies of it stacked."""
    header, rows = read_bed(BED)
    beds = {}
    for name in names:
        n = {"20k": 20_000, "55k": 55_000}[name]
        layers, z0 = [], 0.0
        while sum(len(l) for l in layers) < n:
            lift = rows.copy()
            lift[:, 6] += z0
            layers.append(lift)
            z0 = float(lift[:, 6].max()) + 0.5  # the next copy's floor layer sits at z0 + 0.5
        stack = np.concatenate(layers)
        stack = stack[np.argsort(stack[:, 6], kind="stable")][:n]
        path = work / f"bed-{name}.data"
        beds[name] = (path, write_bed(path, header, stack), n)
    return beds


def siloflow(exe: str, scenario: str, out: Path, sets: list[str], threads: int) -> subprocess.CompletedProcess:
    cmd = [exe, "run", scenario, "--out", str(out), "--force", "--threads", str(threads), "--no-figures", "--quiet"]
    for s in sets:
        cmd += ["--set", s]
    return subprocess.run(cmd, capture_output=True, text=True)


def log_rows(out: Path) -> np.ndarray:
    """(time, discharged, wall_s) at each snapshot, from the run's log.txt."""
    rows = [line.split() for line in (out / "log.txt").read_text().splitlines() if not line.startswith("#")]
    return np.array([[float(r[1]), float(r[3]), float(r[4])] for r in rows])


def cost(rows: np.ndarray, *, skip_tau: float = 0.0, skip_drained: int = 0) -> tuple[float, int, float]:
    """Wall seconds per drained particle after the transient: (s/particle, drained, wall)."""
    i = np.flatnonzero((rows[:, 0] >= skip_tau) & (rows[:, 1] >= skip_drained))[0]
    drained, wall = rows[-1, 1] - rows[i, 1], rows[-1, 2] - rows[i, 2]
    return (wall / drained if drained > 0 else float("inf")), int(drained), float(wall)


def validity(out: Path, top: float) -> dict:
    """Overlap fraction and packing fractions of the last frame."""
    with h5py.File(out / "trajectory.h5", "r") as f:
        pos = f["particles/all/position/value"][-1]
    pos = pos[np.isfinite(pos[:, 0])]
    tree = cKDTree(pos)
    d, _ = tree.query(pos, k=2)
    res = {"overlap_fraction": float(np.mean(d[:, 1] < 0.9)), "max_overlap": float(1.0 - d[:, 1].min())}
    z0, z1 = 3.0, top - 8.0
    for name, half in (("phi_column", 4.0), ("phi_band", 15.0)):
        sel = (np.abs(pos[:, 0]) < half) & (pos[:, 2] > z0) & (pos[:, 2] < z1)
        res[name] = float(sel.sum() * np.pi / 6 / (2 * half * 8.0 * (z1 - z0)))
    return res


def load_average() -> float:
    return os.getloadavg()[0]


def within(per_rep: dict, a, b) -> list[float]:
    """The ratios time(a) / time(b) of the repetitions that ran both."""
    return [per_rep[a][r] / t for r, t in per_rep.get(b, {}).items() if r in per_rep.get(a, {})]


def timed_run(args, work: Path, name: str, n: int, top: float, label: str, scenario: str, sets: list[str],
              window: dict, threads: int, rep: int) -> dict | None:
    """One model's figure in one repetition: DEM once, a spot model the median of ``--spot-runs``
    runs of the same bits (the last one's files kept); None where siloflow failed."""
    out = work / f"{name}-{label.replace(' ', '-').replace('=', '')}-t{threads}"
    load0 = load_average()
    t0 = time.perf_counter()
    timed = []
    for _ in range(1 if label == "dem" else max(1, args.spot_runs)):
        proc = siloflow(args.siloflow, scenario, out, sets, threads)
        if proc.returncode != 0:
            print(f"{name} {label} ({threads} threads): siloflow failed ({proc.returncode}): {proc.stderr.strip()}",
                  file=sys.stderr)
            return None
        timed.append(cost(log_rows(out), **window))
    per, drained, wall = sorted(timed)[len(timed) // 2]
    summary = json.loads((out / "summary.json").read_text())
    row = {"bed": name, "particles": n, "model": label, "threads": threads, "rep": rep, "s_per_drained": per,
           "drained": drained, "wall_s": wall, "process_s": time.perf_counter() - t0,
           "load": (load0 + load_average()) / 2,
           "s_per_drained_each": [t[0] for t in timed], **validity(out, top)}
    if scenario == "spot-silo-3d":
        figs = summary["model_figures"]
        row["steps_per_spot"] = figs["spot_steps"] / max(1, figs["spots"])
        row["drained_per_spot"] = summary["discharged"] / max(1, figs["spots"])
    spread = (f", of {len(timed)}: {min(t[0] for t in timed) * 1e3:.3f}-{max(t[0] for t in timed) * 1e3:.3f}"
              if len(timed) > 1 else "")
    print(f"{name} {label:>16} {threads}t rep {rep}: {per * 1e3:9.3f} ms/drained ({drained} drained in "
          f"{wall:.1f} s{spread}), overlapping > 0.1 d {100 * row['overlap_fraction']:.3f} %, phi column "
          f"{row['phi_column']:.4f}, band {row['phi_band']:.4f}, load {row['load']:.2f}", flush=True)
    return row


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--beds", default="20k,55k", help="20k and/or 55k (default both)")
    ap.add_argument("--threads", default="1", help="threads of each model, or a comma-separated list (e.g. 1,2): "
                    "every repetition then runs each count in turn, so that each model's gain from its "
                    "cores is measured within one moment of the VM (default 1)")
    ap.add_argument("--dem-tau", type=float, default=2.5, help="DEM run length in tau (default 2.5)")
    ap.add_argument("--skip-tau", type=float, default=1.0, help="DEM transient left out (tau, default 1)")
    ap.add_argument("--spot-drain", type=int, default=2000, help="particles the spot runs drain (default 2000)")
    ap.add_argument("--skip-drained", type=int, default=200, help="spot transient left out (particles, default 200)")
    ap.add_argument("--relax-every", default="", help="comma-separated spot.relax_every values to run "
                    "(default: the engine's default only, the key not set)")
    ap.add_argument("--repeat", type=int, default=1,
                    help="repetitions, each DEM then the spot runs at each thread count (default 1; "
                         "reported: the median of the ratios within repetitions, and the best times)")
    ap.add_argument("--spot-runs", type=int, default=3,
                    help="spot runs in each repetition, their median its figure (default 3: a spot run "
                         "takes 2-8 s, which the VM's bursts of stolen time can stretch by a third)")
    ap.add_argument("--work", default=None, help="folder for beds and runs (default: a temporary one)")
    ap.add_argument("--siloflow", default=str(ROOT / ".venv/bin/siloflow"), help="the siloflow command")
    args = ap.parse_args()

    import tempfile
    work = Path(args.work or tempfile.mkdtemp(prefix="spot-vs-dem-"))
    work.mkdir(parents=True, exist_ok=True)
    print(f"machine: {describe()}, "
          f"load {load_average():.2f} at start; work in {work}")
    beds = make_beds(work, args.beds.split(","))
    everies = [int(k) for k in args.relax_every.split(",") if k] or [None]
    thread_counts = [int(t) for t in args.threads.split(",") if t]
    results = []
    for name, (bed, top, n) in beds.items():
        base = [f"particles.from={bed}", f"container.fill_height={top!r}"]
        runs = [("dem", "dem-correlation-silo", base + [f"run.duration={args.dem_tau!r}", "run.snapshot_interval=0.25",
                                                        f"run.reinsert_height={top + 5.0!r}"], {"skip_tau": args.skip_tau})]
        spot_tau = (args.spot_drain + args.skip_drained) / 73.0 + 1.0
        spot = base + [f"run.duration={spot_tau:.3f}", f"run.snapshot_interval={spot_tau / 20:.4f}"]
        runs.append(("spot basic", "spot-silo-3d", spot + ["spot.relax=false"], {"skip_drained": args.skip_drained}))
        for k in everies:
            extra = ["spot.relax=true"] + ([f"spot.relax_every={k}"] if k is not None else [])
            label = "spot relaxed" + (f" k={k}" if k is not None else "")
            runs.append((label, "spot-silo-3d", spot + extra, {"skip_drained": args.skip_drained}))
        best, per_rep = {}, {}
        for rep in range(args.repeat):
            for threads in thread_counts:
                for label, scenario, sets, window in runs:
                    key = (label, threads)
                    row = timed_run(args, work, name, n, top, label, scenario, sets, window, threads, rep)
                    if row is None:
                        continue
                    results.append(row)
                    per_rep.setdefault(key, {})[rep] = row["s_per_drained"]
                    if key not in best or row["s_per_drained"] < best[key]["s_per_drained"]:
                        best[key] = row
        for threads in thread_counts:
            dem = best.get(("dem", threads))
            if dem is None:
                continue
            print(f"--- {name} ({n} particles, {threads} thread(s)), best of {args.repeat} "
                  f"(and DEM / this within each repetition, run side by side: the VM's clock wanders):")
            for (label, t), row in best.items():
                if t != threads:
                    continue
                ratio = dem["s_per_drained"] / row["s_per_drained"]
                dphi = (row["phi_column"] / dem["phi_column"] - 1.0) * 100
                pairs = within(per_rep, ("dem", threads), (label, threads))
                # the figure is the median of the ratios within repetitions (run side by side); the
                # ratio of the two bests pairs runs from different moments of the VM's clock
                ratios = (f"DEM/this {np.median(pairs):8.1f}x (median within repetitions, {min(pairs):.1f}-"
                          f"{max(pairs):.1f}x; of the bests {ratio:.1f}x)" if len(pairs) > 1 else f"DEM/this {ratio:8.1f}x")
                print(f"  {label:>16}: {row['s_per_drained'] * 1e3:9.3f} ms/drained (best), {ratios}, "
                      f"overlapping {100 * row['overlap_fraction']:.3f} %, phi column {row['phi_column']:.4f} "
                      f"({dphi:+.2f} % vs DEM), band {row['phi_band']:.4f}")
        if len(thread_counts) > 1:
            lo, hi = thread_counts[0], thread_counts[-1]
            print(f"--- {name}: each model's gain from {lo} to {hi} threads (time at {lo} / time at {hi}, "
                  f"within each repetition):")
            for label in dict.fromkeys(label for label, _, _, _ in runs):
                gains = within(per_rep, (label, lo), (label, hi))
                if gains:
                    print(f"  {label:>16}: {np.median(gains):.2f}x (median; {', '.join(f'{g:.2f}' for g in gains)})")
    (work / "results.json").write_text(json.dumps(results, indent=1) + "\n")
    print(f"results: {work / 'results.json'}; load {load_average():.2f} at the end")


if __name__ == "__main__":
    main()
