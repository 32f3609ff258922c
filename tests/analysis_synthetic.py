"""Synthetic trajectories with known answers, for the analysis tests."""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from siloflow.io.trajectory import Frame


def box_of(dimension, width=40.0, depth=8.0, height=60.0):
    return np.array([[-width / 2, width / 2]] + ([[-depth / 2, depth / 2]] if dimension == 3 else [])
                    + [[0.0, height]])


def spot_field(positions, radius, density, rng, lo, hi):
    """Velocities ``u_i = sum_s xi_s [|x_i - c_s| < radius]`` for Poisson spots of the given
    density in the box ``lo..hi`` (enlarged by the radius) with independent unit normal xi_s:
    the covariance of u at distance r is then proportional to the overlap of two spot-sized
    balls, so C(r) is exactly the spot-model formula of docs/physics.md §3 in the positions' dimension."""
    lo = np.asarray(lo) - radius
    hi = np.asarray(hi) + radius
    n_spots = rng.poisson(density * np.prod(hi - lo))
    centres = rng.uniform(lo, hi, size=(n_spots, len(lo)))
    xi = rng.normal(size=n_spots)
    pairs = cKDTree(centres).query_ball_point(positions, radius)
    return np.array([xi[p].sum() for p in pairs])


def frame(k, time, positions, box, velocities=None, ids=None, species=None, radius=None):
    n = len(positions)
    return Frame(step=k, time=time, positions=positions,
                 ids=np.arange(n) if ids is None else ids,
                 species=np.zeros(n, dtype=np.int32) if species is None else species,
                 box=box, velocities=velocities, radius=radius)


def hex_lattice(width, height, spacing=1.0, x0=None):
    """Triangular lattice of touching unit disks (rows horizontal), as ``(x, z)`` rows."""
    h = spacing * np.sqrt(3) / 2
    rows = []
    for n in range(int(height / h) + 1):
        off = 0.5 * spacing * (n % 2)
        xs = np.arange(-width / 2 + off, width / 2 + 1e-9, spacing)
        rows.append(np.column_stack([xs, np.full(len(xs), n * h)]))
    return np.concatenate(rows)


def fcc_lattice(nx, ny, nz, spacing=1.0):
    """Face-centred cubic lattice with nearest-neighbour distance ``spacing``."""
    a = spacing * np.sqrt(2)
    base = np.array([[0, 0, 0], [0.5, 0.5, 0], [0.5, 0, 0.5], [0, 0.5, 0.5]]) * a
    cells = np.stack(np.meshgrid(np.arange(nx), np.arange(ny), np.arange(nz), indexing="ij"), -1).reshape(-1, 1, 3)
    return (cells * a + base).reshape(-1, 3)


def falling(dimension=2, n_frames=6, n=400, seed=0):
    """Particles falling at 1 d/tau with a random lateral jitter, in time order."""
    rng = np.random.default_rng(seed)
    box = box_of(dimension, width=20.0, depth=6.0, height=40.0)
    lo, hi = box[:, 0] + 0.5, box[:, 1] - 0.5
    pos = rng.uniform(lo, hi, size=(n, dimension))
    out = []
    for k in range(n_frames):
        out.append(frame(k, float(k), pos.copy(), box))
        pos = pos.copy()
        pos[:, -1] -= 1.0
        pos[:, 0] += rng.normal(0.0, 0.1, n)
    return out
