"""Closed forms of docs/physics.md that the simulations are tested against.

Void model (§2): void density above an orifice, tracer mean and variance; spot model (§3):
velocity correlations. Lengths in d. All functions take and return numpy arrays.

    >>> from siloflow import theory
    >>> round(theory.lattice_b(), 4)
    0.1443
    >>> float(theory.tracer_variance(z=5.0, z0=10.0, b=1.0))
    5.0
"""

from __future__ import annotations

import math

import numpy as np

#: Touching unit disks on a triangular lattice (docs/physics.md §2).
LATTICE_DX = 0.5
LATTICE_H = math.sqrt(3.0) / 2.0


def particle_volume(dimension: int, diameter=1.0):
    """Volume (3D) or area (2D) of a particle of the given diameter (default 1 d).

    >>> round(particle_volume(3), 4), round(particle_volume(2), 4)
    (0.5236, 0.7854)
    """
    return (math.pi / 6.0 if dimension == 3 else math.pi / 4.0) * diameter ** dimension


def lattice_b(dx: float = LATTICE_DX, h: float = LATTICE_H) -> float:
    """Diffusion length of the void random walk, ``b = d_x² / (2 h)``."""
    return dx * dx / (2.0 * h)


def void_density(x, z, b: float, sources=(0.0,), walls: float | None = None):
    """Void density ``eta(x, z)`` per unit x: the normalised Gaussian of variance ``2 b z``
    (docs/physics.md §2), averaged over the orifice's source points, with reflecting side walls at
    ``±walls`` by the method of images."""
    x = np.asarray(x, dtype=np.float64)
    var = 2.0 * b * np.asarray(z, dtype=np.float64)
    src = np.asarray(sources, dtype=np.float64)
    if src.size == 0:                     # a closed orifice feeds no voids
        return np.zeros(np.broadcast(x, var).shape)
    if walls is None:
        centres = src
    else:
        period = 4.0 * walls
        images = int(np.ceil(6.0 * np.sqrt(var.max()) / period)) + 1  # enough to reach 6 sigma
        shifts = period * np.arange(-images, images + 1)
        # Each source s has mirror images s + 4kX and 2X - s + 4kX.
        centres = np.concatenate([(src[:, None] + shifts).ravel(),
                                  (2.0 * walls - src[:, None] + shifts).ravel()])
    g = np.exp(-(x[..., None] - centres) ** 2 / (2.0 * var[..., None])) / np.sqrt(2.0 * np.pi * var[..., None])
    return g.sum(axis=-1) / len(src)


def lattice_orifice_sites(orifice_width: float, dx: float = LATTICE_DX) -> np.ndarray:
    """x of the bottom-row sites (x = m d_x, m even) that lie over a slit ``|x| < width/2``."""
    m_max = int(np.floor(orifice_width / 2.0 / dx))
    m = np.arange(-m_max, m_max + 1)
    x = m[m % 2 == 0] * dx
    return x[np.abs(x) < orifice_width / 2.0]


def void_velocity(x, z, discharge: float, b: float = None, sources=(0.0,), walls=None,
                  h: float = LATTICE_H):
    """Mean downward particle velocity of the void model, ``Q h eta(x, z)`` in d/tau.

    A particle drops by h each time a void passes its site, and voids pass a site at height z
    and position x at rate Q eta(x, z) per unit-spaced site (sites in a row are 1 d apart).
    """
    b = lattice_b() if b is None else b
    return discharge * h * void_density(x, z, b, sources, walls)


def lattice_x_range(width: float, dx: float = LATTICE_DX) -> tuple[float, float]:
    """An x range over a void container ``width`` wide whose bins (of a multiple of ``d_x``)
    hold the sites of both row parities centred on the bin: its edges lie half a site off the
    sites (at whole and half d), where the box's own edges would put every other row's sites on
    the bins' edges and a measured profile a quarter of a site to the right.

    >>> lattice_x_range(30.0)
    (-15.25, 14.75)
    """
    return (-width / 2.0 - dx / 2.0, width / 2.0 - dx / 2.0)


def void_profile(discharge: float, orifice_width: float, width: float, slab: float | None = None,
                 h: float = LATTICE_H):
    """The void model's mean velocity profile in a silo, as a function ``v(x, z)`` (d/tau):
    :func:`void_velocity` for a slit ``orifice_width`` wide (its bottom-row sites,
    :func:`lattice_orifice_sites`) between the walls of a container ``width`` wide (the
    lattice's outermost sites are the last column at least 0.5 d in from each wall, and the
    mirror lies half a site beyond them), averaged over the lattice rows within ``slab / 2`` of z (a measured profile's
    slab holds whole rows, whose heights are not z). What ``siloflow run`` and ``siloflow
    analyze`` draw beside a void run's measured profiles.

    >>> v = void_profile(discharge=1.0, orifice_width=1.0, width=40.0)
    >>> bool(np.isclose(v(0.0, 10.0), void_velocity(0.0, 10.0, 1.0, walls=19.75)))
    True
    """
    sites = lattice_orifice_sites(orifice_width)
    # the outermost column, as the engine lays it out (src/void.rs), then half a site on
    walls = np.floor((width / 2.0 - 0.5) / LATTICE_DX + 1e-9) * LATTICE_DX + LATTICE_DX / 2.0

    def v(x, z):
        if slab is None:
            return void_velocity(x, z, discharge, sources=sites, walls=walls, h=h)
        rows = h * np.arange(np.ceil((z - slab / 2) / h), np.floor((z + slab / 2) / h) + 1)
        rows = rows[(np.abs(rows - z) < slab / 2) & (rows > 0)]
        if rows.size == 0:
            return void_velocity(x, z, discharge, sources=sites, walls=walls, h=h)
        return np.mean([void_velocity(x, r, discharge, sources=sites, walls=walls, h=h) for r in rows], axis=0)
    return v


def tracer_mean(x0, z0, z):
    """Mean lateral position at height z of a tracer that started at (x0, z0): ``x0 z / z0``."""
    return np.asarray(x0) * np.asarray(z) / np.asarray(z0)


def tracer_variance(z, z0, b: float):
    """Lateral variance at height z of a tracer from height z0 that leaves through a point
    orifice: ``2 b z (1 − z / z0)`` (a Brownian bridge; docs/physics.md's corrected form)."""
    z = np.asarray(z, dtype=np.float64)
    return 2.0 * b * z * (1.0 - z / z0)


def tracer_variance_lattice(z, z0, x0, dx: float = LATTICE_DX, h: float = LATTICE_H):
    """The same variance exactly on the lattice: the tracer's path is a ±d_x random walk bridge
    of n0 = z0/h steps ending m0 = x0/d_x away, whose position after n steps has variance
    ``d_x² n (n0 − n) / (n0 − 1) · (1 − (m0/n0)²)``. Tends to :func:`tracer_variance` as
    n0 → ∞ with m0/n0 → 0."""
    n = np.asarray(z, dtype=np.float64) / h
    n0 = z0 / h
    m0 = np.asarray(x0, dtype=np.float64) / dx
    return dx * dx * n * (n0 - n) / (n0 - 1.0) * (1.0 - (m0 / n0) ** 2)


def spot_correlation(r, radius: float, dimension: int):
    """Velocity correlation ``C(r)`` of two particles a distance r apart in a uniform spot flux
    (docs/physics.md §3): the overlap fraction of two spot-sized disks (2D) or spheres (3D)."""
    r = np.asarray(r, dtype=np.float64)
    u = np.clip(r / (2.0 * radius), 0.0, 1.0)
    if dimension == 2:
        c = 1.0 - (2.0 / np.pi) * np.arcsin(u) - r / (np.pi * radius) * np.sqrt(1.0 - u * u)
    elif dimension == 3:
        c = (1.0 + r / (4.0 * radius)) * (1.0 - r / (2.0 * radius)) ** 2
    else:
        raise ValueError(f"dimension must be 2 or 3, got {dimension}")
    return np.where(r < 2.0 * radius, c, 0.0)


#: Lateral offsets sampled per spot path in :func:`spot_kappa` and :func:`spot_correlation_mc`.
OFFSETS = 16


def _spot_paths(rng, n: int, n_steps: int, sigma: float, dh: int, rule: str):
    """``n`` spot paths of ``n_steps`` Gaussian lateral steps, each anchored (zero) at its
    middle step: the steps, and each step's selection point (its start, or its midpoint)."""
    steps = rng.normal(0.0, sigma, size=(n, n_steps, dh))
    walk = np.concatenate([np.zeros((n, 1, dh)), np.cumsum(steps, axis=1)[:, :-1]], axis=1)
    start = walk - walk[:, n_steps // 2:n_steps // 2 + 1]
    return steps, (start + 0.5 * steps if rule == "midpoint" else start)


def _offsets(rng, lo, hi):
    """OFFSETS lateral offsets per path, uniform over its box ``lo``-``hi`` (paths, dh), and each
    path's weight, the box's size: the uniform average over all offsets, without those outside
    the box (which never hit)."""
    u = lo[:, None, :] + (hi - lo)[:, None, :] * rng.uniform(size=(lo.shape[0], OFFSETS, lo.shape[1]))
    return u, np.prod(hi - lo, axis=1)


def spot_correlation_mc(r: float, radius: float, b_s: float, dz: float, dimension: int,
                        rule: str = "midpoint", region=None, n_spots: int = 200_000,
                        seed: int = 0) -> tuple[float, float]:
    """Two-tracer Monte Carlo of ``C(r)``, the correlation of two particles' horizontal (x)
    displacements by one passing spot, a distance ``r`` apart (docs/physics.md §3), for either
    rule: for the start rule the overlap fraction :func:`spot_correlation`, for the midpoint rule
    that plus the tail its correlated hits add. Pair directions are weighted as a rectangular
    test region of sides ``region`` (x, then y in 3D, then z; default 16 d each) holds them,
    ``prod(L_a − r|n_a|)``: what :class:`siloflow.analysis.VelocityCorrelation` averages over. Paths are sampled as in
    :func:`spot_kappa` (offsets over the box where a path can hit either tracer, weighted by its
    size). Returns ``(C, standard error)`` from 20 batches.
    """
    if rule not in ("midpoint", "start"):
        raise ValueError(f"rule must be 'midpoint' or 'start', got {rule!r}")
    rng = np.random.default_rng(seed)
    dh = dimension - 1
    sigma = np.sqrt(2.0 * b_s * dz)
    reach = radius + 1.0 + r
    n_steps = int(np.ceil(2.0 * reach / dz))
    mid = n_steps // 2
    z0 = dz * (np.arange(n_steps) - mid) + (0.5 * dz if rule == "midpoint" else 0.0)
    sides = np.asarray((16.0,) * dimension if region is None else region, dtype=np.float64)
    if sides.shape != (dimension,):
        raise ValueError(f"region must have {dimension} sides (x{', y' if dimension == 3 else ''}, z), got {region!r}")
    per_batch = max(1, n_spots // (20 * OFFSETS))
    batches = []
    for _ in range(20):
        steps, cx = _spot_paths(rng, per_batch, n_steps, sigma, dh, rule)
        u, weight = _offsets(rng, cx.min(axis=1) - radius - r, cx.max(axis=1) + radius + r)
        n = rng.normal(size=(per_batch, OFFSETS, dimension))
        n /= np.linalg.norm(n, axis=2, keepdims=True)  # uniform directions, (lateral..., z)
        weight = weight[:, None] * np.prod(np.clip(sides - r * np.abs(n), 0.0, None), axis=2)
        x = []
        for shift in (np.zeros_like(n), r * n):  # the first tracer, the second r away
            lat = u + shift[..., :dh]
            r2 = ((cx[:, None, :, :] - lat[:, :, None, :]) ** 2).sum(axis=3) + (z0 - shift[..., dh:]) ** 2
            x.append(np.einsum("pos,ps->po", r2 < radius * radius, steps[..., 0]))
        batches.append(((weight * x[0] * x[1]).sum(), (weight * 0.5 * (x[0] ** 2 + x[1] ** 2)).sum()))
    ratios = np.array([a / b for a, b in batches])
    return float(ratios.mean()), float(ratios.std(ddof=1) / np.sqrt(len(ratios)))


def spot_kappa(radius: float, b_s: float, dz: float, dimension: int, rule: str = "midpoint",
               n_spots: int = 200_000, seed: int = 0) -> tuple[float, float]:
    """Single-tracer Monte Carlo of the spot model's diffusion factor ``kappa = b_p / (w b_s)``
    (docs/physics.md §3), independent of the simulation: a tracer fixed at the origin, spots climbing
    past it from uniformly random lateral offsets, and the sum ``X`` of the horizontal steps of
    those whose selection point (midpoint or start of the step) lies within ``radius``.
    ``kappa = E|X|² / (2 d_h b_s dz E[hits])``; 1 for the start rule, below 1 for the midpoint
    rule. ``n_spots`` spot passages (path and offset) are sampled; returns ``(kappa, standard
    error)`` from 20 independent batches.

    >>> k, se = spot_kappa(2.5, 1.5, 0.2, 3, n_spots=100_000, seed=1)
    >>> abs(k - 0.71) < 0.01 + 4 * se
    True
    """
    if rule not in ("midpoint", "start"):
        raise ValueError(f"rule must be 'midpoint' or 'start', got {rule!r}")
    rng = np.random.default_rng(seed)
    dh = dimension - 1
    sigma = np.sqrt(2.0 * b_s * dz)
    n_steps = int(np.ceil((2.0 * radius + 2.0) / dz))
    mid = n_steps // 2
    # Each path is anchored where it passes the tracer's height; its offsets are drawn over the
    # box of every offset at which it can hit (its centres within `radius` of that height,
    # widened by `radius`).
    z0 = dz * (np.arange(n_steps) - mid) + (0.5 * dz if rule == "midpoint" else 0.0)
    near = np.abs(z0) < radius
    per_batch = max(1, n_spots // (20 * OFFSETS))
    batches = []
    for _ in range(20):
        steps, cx = _spot_paths(rng, per_batch, n_steps, sigma, dh, rule)
        u, weight = _offsets(rng, cx[:, near].min(axis=1) - radius, cx[:, near].max(axis=1) + radius)
        r2 = ((cx[:, None, :, :] - u[:, :, None, :]) ** 2).sum(axis=3) + z0 ** 2  # (paths, offsets, steps)
        hit = r2 < radius * radius
        X = np.einsum("pos,psd->pod", hit, steps)
        batches.append(((weight[:, None] * (X ** 2).sum(axis=2)).sum(), (weight[:, None] * hit.sum(axis=2)).sum()))
    ratios = np.array([x2 / (2.0 * dh * b_s * dz * k) for x2, k in batches])
    return float(ratios.mean()), float(ratios.std(ddof=1) / np.sqrt(len(ratios)))
