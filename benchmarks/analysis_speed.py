"""Speed of ``siloflow analyze`` on a trajectory the size of the chapter's correlation silo.

Writes a synthetic H5MD trajectory of 55,000 spheres in the correlation silo (50 d x 8 d, filled to
124 d) over 100 frames, then times the whole report (both passes, every analysis of docs/measurements.md §5),
each analysis alone, and the figures. The packing is a jittered face-centred cubic lattice at
packing fraction 0.58 (a random dense packing takes minutes to make; neighbour searches cost the
same); particles move down with a mean flow that is fastest over the orifice (volume-conserving,
so the density stays that of the packing) plus noise, and are reinserted at the top when they
reach the floor, as in the chapter's periodic runs. ``--no-velocities``
leaves velocities out, so that every sample is a displacement between frames (void, spot).

    .venv/bin/python benchmarks/analysis_speed.py [--particles 55000] [--frames 100] [--no-velocities]
"""

from __future__ import annotations

import argparse
import os
import platform
import shutil
import tempfile
import time
from pathlib import Path

import numpy as np

from siloflow.analysis import ALL, Options, measure
from siloflow.io import open_source
from siloflow.report.analyze import analyze
from siloflow.io.h5md import H5MDWriter

WIDTH, DEPTH, FILL = 50.0, 8.0, 124.0


def fcc_packing(n: int, rng) -> np.ndarray:
    a = (4 / (0.58 / (np.pi / 6))) ** (1 / 3)           # cubic cell holding 4 spheres at phi = 0.58
    base = np.array([[0, 0, 0], [0.5, 0.5, 0], [0.5, 0, 0.5], [0, 0.5, 0.5]]) * a
    axes = [np.arange(-WIDTH / 2 + 0.55, WIDTH / 2 - 0.55, a), np.arange(-DEPTH / 2 + 0.55, DEPTH / 2 - 0.55, a),
            np.arange(0.55, 3 * FILL, a)]
    cells = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 1, 3)
    p = (cells + base).reshape(-1, 3)
    p = p[(np.abs(p[:, 0]) < WIDTH / 2 - 0.5) & (np.abs(p[:, 1]) < DEPTH / 2 - 0.5)]
    p = p[np.argsort(p[:, 2], kind="stable")][:n]
    return p + rng.normal(0, 0.03, p.shape)


def write_trajectory(path: Path, n: int, frames: int, velocities: bool, seed: int = 1) -> float:
    rng = np.random.default_rng(seed)
    pos = fcc_packing(n, rng)
    top = float(pos[:, 2].max())
    box = [[-WIDTH / 2, WIDTH / 2], [-DEPTH / 2, DEPTH / 2], [0.0, 181.0]]
    params = {"d_m": 0.003, "density_kg_m3": 2500.0, "tau_s": float(np.sqrt(0.003 / 9.81))}
    dt = 2.0
    discharged = 0
    with H5MDWriter(path, ids=np.arange(len(pos)), species=(pos[:, 2] // (top / 8)).astype(np.int32),
                    box=box, parameters=params, velocities=velocities) as w:
        for k in range(frames):
            x = pos[:, 0]
            vel = np.zeros_like(pos)
            vel[:, 2] = -(0.2 + 0.3 * np.exp(-x * x / 50.0))
            vel += rng.normal(0, 0.02, vel.shape)
            w.write(step=k * 20_000, time=k * dt, positions=pos, velocities=vel if velocities else None,
                    discharge=discharged)
            pos = pos + vel * dt
            pos[:, :2] = np.clip(pos[:, :2], [-WIDTH / 2 + 0.5, -DEPTH / 2 + 0.5], [WIDTH / 2 - 0.5, DEPTH / 2 - 0.5])
            out = pos[:, 2] < 0
            pos[out, 2] += top             # periodic reinsertion at the top
            discharged += int(out.sum())
    return top


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("--particles", type=int, default=55_000)
    p.add_argument("--frames", type=int, default=100)
    p.add_argument("--no-velocities", action="store_true")
    p.add_argument("--keep", metavar="DIR", help="write the trajectory here and keep it")
    args = p.parse_args()
    work = Path(args.keep) if args.keep else Path(tempfile.mkdtemp(prefix="analysis-bench-"))
    work.mkdir(parents=True, exist_ok=True)
    path = work / "trajectory.h5"
    t0 = time.perf_counter()
    write_trajectory(path, args.particles, args.frames, not args.no_velocities)
    print(f"machine: {platform.processor() or platform.machine()}, {os.cpu_count()} cores, "
          f"python {platform.python_version()}, numpy {np.__version__}")
    print(f"trajectory: {args.particles} particles x {args.frames} frames "
          f"({'velocities stored' if not args.no_velocities else 'no velocities: displacements'}), "
          f"written in {time.perf_counter() - t0:.1f} s")

    src = open_source(path)
    opts = Options().resolved(src.geometry, len(src.trajectory))
    for name in ALL:
        t = time.perf_counter()
        measure(src, opts, only=(name,) if name != "correlation" else ("correlation",))
        extra = {"correlation": " (includes its mean field pass)",
                 "packing": f" (every {opts.packing_every} frames)"}.get(name, "")
        print(f"  {name:<12} {time.perf_counter() - t:6.2f} s{extra}")
    t = time.perf_counter()
    rep = analyze(path, out=work / "report", figures=False)
    whole = time.perf_counter() - t
    print(f"whole report (2 passes, no figures): {whole:.2f} s")
    t = time.perf_counter()
    analyze(path, out=work / "report", figures=True)
    print(f"whole report with figures:           {time.perf_counter() - t:.2f} s")
    print("\n".join(rep.summary))
    if not args.keep:
        shutil.rmtree(work)


if __name__ == "__main__":
    main()
