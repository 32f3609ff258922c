"""Reinsertion in the spot model (docs/physics.md §3.8): a drained particle rained back onto
the packing rolls into a stable pocket, so a bed drained and rebuilt from the top keeps a dense
top (fixed seeds; a few seconds).

Reference values, 8 seeds each (seeds 1-8 of `_top_packing_fraction`, the engine of session
20): 3D 0.580, sd 0.009 a run; 2D 0.780, sd 0.007 (random sequential deposition alone packs at
0.58 and 0.82: the spots then move the deposited particles). The particle left where it first
touched (ballistic deposition, before session 20) gave 0.397 and 0.626.
"""

import numpy as np
import pytest

from siloflow import _engine


def _top_packing_fraction(dim, seed):
    """phi from the particle centres between 1.5 and 6.5 d below the top (the mean of the
    highest centres), 1.5 d or more from the walls, after a relaxed spot run that drains more
    than the bed (w = 0.02) with reinsertion."""
    width, depth, height, spots = (12.0, 6.0, 20.0, 1500) if dim == 3 else (40.0, 1.0, 24.0, 3500)
    pos, _ = _engine.random_packing(dimension=dim, width=width, depth=depth, fill_height=height,
                                    packing_fraction=0.58 if dim == 3 else 0.80, tolerance=0.05,
                                    max_sweeps=300, seed=seed)
    model = _engine.SpotModel(positions=np.array(pos), width=width, depth=depth, orifice_width=4.0,
                              orifice_shape="circle" if dim == 3 else "slit", radius=2.5, b_s=1.5, dz=0.2,
                              w=0.02, rule="midpoint", reinsert=True, relax=(0.8, 1.0), relax_every=10,
                              relax_every_floor=2, relax_tolerance=0.015, ceiling=2 * height + 10,
                              seed=seed, threads=1)
    model.inject(spots)
    assert model.discharged > len(pos), "less than a bed drained"
    p = model.positions()
    assert np.isfinite(p).all() and model.n_inside == len(pos)
    z = p[:, -1]
    top = np.sort(z)[-20 if dim == 3 else -5:].mean()
    box = (z > top - 6.5) & (z < top - 1.5) & (np.abs(p[:, 0]) < width / 2 - 1.5)
    area = width - 3.0
    if dim == 3:
        box &= np.abs(p[:, 1]) < depth / 2 - 1.5
        area *= depth - 3.0
    return box.sum() * (np.pi / 6 if dim == 3 else np.pi / 4) / (area * 5.0)


@pytest.mark.parametrize("dim, want, sd", [(3, 0.580, 0.009), (2, 0.780, 0.007)])
def test_a_bed_rebuilt_by_reinsertion_keeps_a_dense_top(dim, want, sd):
    phi = _top_packing_fraction(dim, seed=1)
    assert abs(phi - want) < 4 * sd, (dim, phi)
