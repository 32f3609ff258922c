"""Memory per particle of each engine, measured, against the estimate that refuses silos too
big for the machine (siloflow.scenario.limits.BYTES_PER_PARTICLE; the estimate must not be
below the measurement).

Each engine is built in a fresh process and advanced a little; the growth of the resident set
(VmRSS) over the particle count (void: lattice sites) is its memory per particle.

    .venv/bin/python benchmarks/memory_per_particle.py
"""

import subprocess
import sys

CASES = {
    "void": """
e = _engine.VoidLattice(width=2000.0, fill_height=1000.0, orifice_width=3.0, orifice_shape="slit",
                        reinsert=False, seed=1)
e.inject(1000)
n = e.n_particles
""",
    "spot": """
pos, _ = _engine.random_packing(dimension=3, width=30.0, depth=10.0, fill_height=50.0,
                                packing_fraction=0.58, tolerance=0.01, max_sweeps=4000, seed=1, progress=None)
e = _engine.SpotModel(positions=pos, width=30.0, depth=10.0, orifice_width=4.0, orifice_shape="slit",
                      radius=2.5, b_s=1.5, dz=0.2, w=0.01, rule="midpoint", reinsert=False, relax=(0.8, 1.0), relax_every=4, relax_every_floor=4,
                      relax_tolerance=Spot().relax_tolerance,
                      ceiling=120.0, seed=1, threads=1)
e.inject(20)
n = len(pos)
""",
    "dem": """
g = np.stack(np.meshgrid(np.arange(40), np.arange(20), np.arange(125), indexing="ij"), -1).reshape(-1, 3)
g = g * 1.0 + np.array([-19.5, -9.5, 0.5])
e = _engine.DemEngine(width=41.0, depth=21.0, orifice_width=0.0, orifice_shape="slit", contact="hertz",
                      kn=2e5, kt=2e5 * 2 / 7, gamma_n=50.0, gamma_t=50.0, mu=0.5, mu_walls=(0.5, 0.5, 0.5), dt=1e-4,
                      gravity=1.0, skin=0.1, max_overlap=0.1, reinsert_height=None, threads=1, seed=1)
e.add_particles(np.ascontiguousarray(g), velocities=None, ids=np.arange(len(g), dtype=np.int64))
e.setup(); e.open_orifice(); e.run(20)
n = len(g)
""",
}

PRELUDE = """
import numpy as np
from siloflow import _engine
from siloflow.scenario.schema import Spot  # (before r0: its own memory is not the engine's)
def rss():
    for line in open("/proc/self/status"):
        if line.startswith("VmRSS"):
            return int(line.split()[1]) * 1024
r0 = rss()
"""


def main(argv=None):
    import argparse

    argparse.ArgumentParser(description=__doc__.split("\n\n")[0]).parse_args(argv)   # (--help; no options)
    from siloflow.scenario.limits import BYTES_PER_PARTICLE

    print(f"{'model':<6} {'particles':>10} {'measured B':>11} {'estimate B':>11}")
    for model, code in CASES.items():
        out = subprocess.run([sys.executable, "-c", PRELUDE + code + "print(n, (rss() - r0) / n)"],
                             capture_output=True, text=True, check=True).stdout.split()
        n, per = int(out[0]), float(out[1])
        print(f"{model:<6} {n:>10,} {per:>11.0f} {BYTES_PER_PARTICLE[model]:>11}")
        assert per <= BYTES_PER_PARTICLE[model], f"{model}: the estimate is below the measurement"


if __name__ == "__main__":
    main()
