"""DEM bulk physics (issue 3 §6): a poured bed's packing fraction, steady discharge that follows
Beverloo's law, and an orifice narrower than about 3 d jamming.

One bed is poured once for the module (2,000 spheres in a 12 x 12 d box, ~1 min on 2 cores) and
every drainage run starts from it (``particles.from``), with docs/physics.md §4's default contact
constants and time step. Slow: ``make test-slow`` (CI runs it).
"""

import json
import math

import h5py
import numpy as np
import pytest
from scipy.spatial import cKDTree

from siloflow.cli import main

pytestmark = pytest.mark.slow

BOX = ["--set", "container.width=12.0", "--set", "container.depth=12.0", "--set", "container.fill_height=14.0",
       "--set", "dem.dt=1e-4"]
RUN = ["--quiet", "--no-figures", "--threads", "2"]
#: Discharge before this (tau) is the start-up transient: the first particles fall through.
TRANSIENT = 2.0


def siloflow_run(out, *sets):
    args = ["run", "dem-quick", "--out", str(out), *RUN, *BOX]
    for s in sets:
        args += ["--set", s]
    assert main(args) == 0
    return out


@pytest.fixture(scope="module")
def bed(tmp_path_factory):
    """Poured with the floor closed and settled: one batch (pour_fraction 0.25 of a 30 d tall
    region), so that the pour takes ~10 tau instead of the default's ~40 at 10 % batches."""
    return siloflow_run(tmp_path_factory.mktemp("flow") / "bed", "particles.count=2000", "orifice.width=0.0",
                        "dem.pour_low=18.0", "dem.pour_high=48.0", "dem.pour_fraction=0.25",
                        "run.duration=0.25", "run.snapshot_interval=0.25")


def drain(bed, out, shape, width, duration, reinsert):
    return siloflow_run(out, f"particles.from={str(bed)!r}", f"orifice.shape={shape!r}",
                        f"orifice.width={width}", f"run.duration={duration}", "run.snapshot_interval=0.25",
                        f"run.reinsert={'true' if reinsert else 'false'}")


def last_frame(run):
    with h5py.File(run / "trajectory.h5") as f:
        return f["particles/all/position/value"][-1], f["particles/all/velocity/value"][-1]


def covered_fraction(pos, lo, hi, spacing=0.05):
    """Volume fraction of the box [lo, hi] inside some sphere (d = 1), sampled on a fine grid:
    unlike counting centres, it does not depend on where the box's faces cut the layers."""
    axes = [np.arange(a + spacing / 2, b, spacing) for a, b in zip(lo, hi)]
    grid = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
    dist, _ = cKDTree(pos).query(grid, distance_upper_bound=0.5)
    return float(np.isfinite(dist).mean())


def bulk_fraction(pos):
    """Packing fraction 2 d from the walls and the floor and 3 d below the surface."""
    top = float(np.percentile(pos[:, 2], 99)) + 0.5
    return covered_fraction(pos, (-4.0, -4.0, 2.0), (4.0, 4.0, top - 3.0))


def discharge_blocks(run):
    """Particles out per tau, in 1 tau blocks past the transient."""
    with h5py.File(run / "trajectory.h5") as f:
        t = f["observables/discharge/time"][:]
        n = f["observables/discharge/value"][:]
    edges = np.arange(TRANSIENT, t[-1] + 1e-9, 1.0)
    counts = np.interp(edges, t, n)
    return np.diff(counts)


def test_poured_bed_packs_like_random_spheres(bed):
    """Frictional spheres (mu = 0.5) poured and settled pack between random loose and random
    close packing; the grid estimate's own error (spacing 0.05 d over ~500 d^3) is ~1e-3."""
    pos, vel = last_frame(bed)
    summary = json.loads((bed / "summary.json").read_text())
    assert summary["model_figures"]["fill"]["settled"]
    phi = bulk_fraction(pos)
    assert 0.57 <= phi <= 0.64, phi
    assert np.all(pos[:, 2] > 0.5 - 0.01) and np.all(np.abs(pos[:, :2]) < 6.0 - 0.5 + 0.01)


@pytest.fixture(scope="module")
def flows(bed, tmp_path_factory):
    """Two circular orifices, D = 5 and 7 d, 12 tau each, reinsertion keeping the head."""
    tmp = tmp_path_factory.mktemp("drain")
    return {w: discharge_blocks(drain(bed, tmp / f"circle{w}", "circle", w, 12.0, reinsert=True)) for w in (5.0, 7.0)}


def test_discharge_is_steady_once_the_orifice_opens(flows):
    """Past the transient the rate in the first and second half agree: within 4 sigma, sigma
    from Poisson counting, an upper bound for discharge (sub-Poisson: particles leave in step)."""
    for width, blocks in flows.items():
        assert len(blocks) == 10 and np.all(blocks > 0), (width, blocks)
        a, b = blocks[:5], blocks[5:]
        sigma = math.sqrt(a.sum() / len(a) ** 2 + b.sum() / len(b) ** 2)
        assert abs(a.mean() - b.mean()) < 4 * sigma, (width, blocks.tolist())
        # sub-Poisson, as flowing granular matter is (a leak or a bursty jam would not be)
        assert blocks.var(ddof=1) < 1.5 * blocks.mean(), (width, blocks.tolist())


def test_discharge_follows_beverloo(flows, bed):
    """Beverloo: Q = C n sqrt(g) (D - k d)^(5/2), n the number density. The two rates fix k and
    C. Experiments on spheres give C = 0.55-0.65 and k = 1.3-1.6 (Nedderman 1992); we allow
    k in [1, 2.5] and C in [0.45, 0.75] for the small orifices and narrow box here (k's own
    statistical error is ~0.2). A fluid (Torricelli, Q ~ D^2 sqrt(h)) or a rate independent of
    D would land far outside."""
    q5, q7 = flows[5.0].mean(), flows[7.0].mean()
    rho = (q7 / q5) ** 0.4
    k = (7.0 - 5.0 * rho) / (1.0 - rho)
    n = bulk_fraction(last_frame(bed)[0]) * 6.0 / math.pi
    c = q5 / (n * (5.0 - k) ** 2.5)
    assert 1.0 <= k <= 2.5 and 0.45 <= c <= 0.75, (q5, q7, k, c)


def test_orifice_narrower_than_three_diameters_jams(bed, tmp_path):
    """A 2.5 d circle: a few spheres fall out, then an arch holds the whole bed: nothing leaves
    in the last 2 tau and the bed comes to rest (a 5 d orifice, above, never stops)."""
    run = drain(bed, tmp_path / "circle2.5", "circle", 2.5, 5.0, reinsert=False)
    summary = json.loads((run / "summary.json").read_text())
    with h5py.File(run / "trajectory.h5") as f:
        t = f["observables/discharge/time"][:]
        n = f["observables/discharge/value"][:]
    assert 0 < n[-1] < 20, n.tolist()
    assert n[-1] == n[t >= t[-1] - 2.0][0], n.tolist()
    _, vel = last_frame(run)
    ok = ~np.isnan(vel[:, 0])
    assert 0.5 * np.mean(np.sum(vel[ok] ** 2, axis=1)) < 1e-3, summary["model_figures"]["kinetic_energy_per_particle"]
