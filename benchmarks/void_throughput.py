"""Void-model throughput on a silo of about a million lattice sites.

Prints void moves per second (one move = one particle dropping one site) for the Rust engine
alone, and for a whole `siloflow run` (engine + H5MD snapshots) on the same silo, so the cost
of the run loop is visible beside the engine's.

    .venv/bin/python benchmarks/void_throughput.py [--sites 1e6] [--seconds 5]
"""

from __future__ import annotations

import argparse
import math
import os
import platform
import shutil
import tempfile
import time

from siloflow import _engine
from siloflow.run.loop import run
from siloflow.scenario import load_scenario


def engine_rate(width: float, fill: float, seconds: float) -> tuple[int, float, float]:
    lat = _engine.VoidLattice(width=width, fill_height=fill, orifice_width=6.0, orifice_shape="slit",
                              reinsert=True, seed=1)
    batch, t0 = 100, time.perf_counter()
    while time.perf_counter() - t0 < seconds:
        lat.inject(batch)
    wall = time.perf_counter() - t0
    return lat.n_particles, lat.particle_moves / wall, lat.discharged / wall


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("--sites", type=float, default=1e6)
    p.add_argument("--seconds", type=float, default=5.0)
    args = p.parse_args()
    # A square silo: width w holds w sites per row; rows are h = sqrt(3)/2 apart.
    width = math.sqrt(args.sites * _engine.LATTICE_H)
    fill = width
    n, moves, voids = engine_rate(width, fill, args.seconds)
    print(f"machine: {platform.processor() or platform.machine()}, {os.cpu_count()} cores, python {platform.python_version()}")
    print(f"silo: width {width:.0f} d, fill {fill:.0f} d, {n} sites, reinsertion on")
    print(f"engine:        {moves / 1e6:8.1f} M void moves/s  ({voids:,.0f} voids/s)")

    scn = load_scenario("void-silo", [f"container.width={width:.3f}", f"container.fill_height={fill:.3f}",
                                      "run.reinsert=true", "void.injection_rate=2000", "run.duration=20",
                                      "run.snapshot_interval=2"])
    out = tempfile.mkdtemp(prefix="void-bench-")
    try:
        s = run(scn, os.path.join(out, "r"), progress=False)
        print(f"siloflow run:  {s['particle_steps_per_s'] / 1e6:8.1f} M void moves/s  "
              f"({s['frames']} H5MD frames of {n} particles, {s['wall_time_s']:.2f} s wall)")
    finally:
        shutil.rmtree(out)


if __name__ == "__main__":
    main()
