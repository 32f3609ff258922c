"""Spot-model throughput on the chapter's correlation silo (docs/physics.md §4: 50 × 8 d, circular
orifice of radius 4, ~55,000 particles) and on the same packing cut to half its height, to show
that the work per spot step does not grow with the number of particles.

Prints spot steps/s, particle moves/s, moves per step, for the basic model and with the
elastic relaxation (``spot.relax``, docs/physics.md §7: relaxed particles per step beside), and the
wall time to drain 10,000 particles from the full silo (basic model).

    .venv/bin/python benchmarks/spot_throughput.py [--threads T]

With ``--threads T`` the spots of an epoch (16) climb at once on T threads, with the same result
(src/spot/mod.rs).
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from siloflow import _engine
from siloflow.scenario import load_scenario
from siloflow.models.spot import particles_per_spot, relax_intervals, spot_w

from machine import describe  # benchmarks/machine.py


def engine(scn, positions, relax=False, threads=1):
    c, o, s = scn.container, scn.orifice, scn.spot
    return _engine.SpotModel(positions=positions, width=c.width, depth=c.depth, orifice_width=o.width,
                             orifice_shape=o.shape, radius=s.radius, b_s=s.b_s, dz=s.dz,
                             w=spot_w(scn, 0.58), rule=s.rule, reinsert=True,
                             relax=(s.relax_strength, s.relax_reach) if relax else None,
                             **dict(zip(("relax_every", "relax_every_floor"), relax_intervals(scn, spot_w(scn, 0.58)))),
                             relax_tolerance=s.relax_tolerance,
                             ceiling=2 * c.fill_height + 10, seed=1, threads=threads)


def rate(model, seconds=4.0):
    steps0, moves0, relax0, t0 = model.spot_steps, model.particle_moves, model.relax_moves, time.perf_counter()
    while time.perf_counter() - t0 < seconds:
        model.inject(32, rain_back=False)  # whole epochs, as a run's calls
    wall = time.perf_counter() - t0
    steps, moves = model.spot_steps - steps0, model.particle_moves - moves0
    return steps / wall, moves / wall, moves / steps, (model.relax_moves - relax0) / steps


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--threads", type=int, default=1, help="threads the spots climb on (default 1)")
    threads = ap.parse_args().threads
    scn = load_scenario("spot-silo-3d")
    c = scn.container
    t0 = time.perf_counter()
    pos, (sweeps, overlap, phi) = _engine.random_packing(
        dimension=3, width=c.width, depth=c.depth, fill_height=c.fill_height,
        packing_fraction=scn.particles.packing_fraction, tolerance=0.01, max_sweeps=4000, seed=1,
        progress=None)
    print(f"machine: {describe()}, "
          f"{threads} thread(s)")
    print(f"packing: {len(pos)} particles, phi {phi:.3f}, max overlap {overlap:.4f}, "
          f"{sweeps} sweeps, {time.perf_counter() - t0:.1f} s")
    half = pos[pos[:, 2] < c.fill_height / 2]
    for label, p in (("full silo", pos), ("half height", half)):
        for relax in (False, True):
            steps, moves, per, relaxed = rate(engine(scn, np.ascontiguousarray(p), relax, threads))
            print(f"{label:>12}{' relax' if relax else '':6}: {len(p):6d} particles  {steps / 1e6:6.3f} M spot steps/s  "
                  f"{moves / 1e6:6.2f} M particle moves/s  {per:5.1f} moves/step  {relaxed:5.1f} relaxed/step")
    model = engine(scn, pos, threads=threads)
    n_s = particles_per_spot(phi, scn.spot.radius, 3)
    t0 = time.perf_counter()
    while model.discharged < 10_000:
        model.inject(64, rain_back=False)
    wall = time.perf_counter() - t0
    print(f"drain 10,000 particles: {wall:.2f} s wall, {model.spots} spots "
          f"(N_s w = {n_s * spot_w(scn, phi):.3f} particles per spot expected, "
          f"{model.discharged / model.spots:.3f} measured)")


if __name__ == "__main__":
    main()
