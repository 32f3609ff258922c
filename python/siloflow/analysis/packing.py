"""Packing validity (docs/measurements.md §5.6): the measure of the spot model's density problem.

Per frame: each particle's nearest-neighbour distance, and its largest overlap with a neighbour,
``R_i + R_j - r_ij`` (1 - r for unit diameters); the fraction of particles overlapping a
neighbour by more than ``threshold`` (10 % of d by default); the packing fraction of a bulk
region (the particle volume inside it over its volume, each particle by the part of its own
sphere in 3D, disk in 2D, that lies inside: :func:`box_fraction`, exact; counting centres
aliased against layered packings). Averaged over frames: the nearest-neighbour distance
distribution, the radial distribution function g(r) in the bulk region, and maps on a coarse
(x, z) grid of the overlap fraction and the local packing fraction (cells span the whole depth
in 3D; each particle split over the cells it reaches into: :func:`cell_volumes`), which show
where packings go wrong (near the orifice, where the shear is largest); and, per frame, the
overlap fraction in named regions of your choice (``regions={"orifice": [(-5, 5), (0, 10)]}``).

    >>> pk = Packing().compute(traj)                                  # doctest: +SKIP
    >>> pk.times, pk.overlap_fraction, pk.packing_fraction           # per frame   # doctest: +SKIP
    >>> pk.nn_edges, pk.nn_density, pk.r, pk.g, pk.g_err              # distributions  # doctest: +SKIP
    >>> pk.map_edges, pk.overlap_map, pk.packing_map                  # by region  # doctest: +SKIP

Public API: ``Packing(*, threshold=0.1, region=None, regions=None, nn_max=2.0, nn_bin=0.01,
r_max=3.0, g_bin=0.05, g_centres=2000, map_cell=4.0, every=1, blocks=10, seed=0, start=-inf,
stop=inf)``; after ``compute``, per frame used: ``times``, ``overlap_fraction``,
``overlap_fraction_err`` (binomial, sqrt(f (1 - f) / N): 0 when no particle overlaps),
``max_overlap``, ``mean_nn``, ``packing_fraction``, ``n_present``, ``region_overlap_fraction``
({name: per-frame fraction in that region}); over frames:
``mean_overlap_fraction`` (+ ``_err``), ``mean_packing_fraction`` (+ ``_err``), ``nn_edges``,
``nn_density`` (probability density, 1/d), ``nn_mean`` (+ ``_err``), ``r``, ``g``, ``g_err``,
``map_edges`` ((x edges, z edges)), ``overlap_map``, ``packing_map``, ``region`` (the bulk
region used, last frame), ``g_peaks()`` (first and second peak of g(r), positions and heights
with jackknife errors over the blocks). Geometry: ``box_fraction(positions, radii, box)`` (the
fraction of each particle inside an axis-aligned box) and ``cell_volumes(positions, radii,
x_edges, z_edges)`` (the particle volume in each cell of an (x, z) grid).
"""

from __future__ import annotations

import math
import warnings
from typing import NamedTuple

import numpy as np

from siloflow import theory

from siloflow.analysis.base import FrameAnalysis, bin_centres, centred_edges, ratio
from siloflow.analysis.blocking import Blocks, block_error
from siloflow.analysis.checks import Params, show
from siloflow.interrupt import deferred_interrupt


def particle_volume(radius, dimension: int):
    """Volume (3D) or area (2D) of a particle of the given radius."""
    return theory.particle_volume(dimension, 2.0 * np.asarray(radius, dtype=np.float64))


def shell_volume(edges: np.ndarray, dimension: int) -> np.ndarray:
    """Volume (3D) or area (2D) of each spherical shell between consecutive radii."""
    if dimension == 3:
        return 4.0 / 3.0 * math.pi * np.diff(edges ** 3)
    return math.pi * np.diff(edges ** 2)


def shell_fraction(y0: np.ndarray, r: np.ndarray, lo: float, hi: float) -> np.ndarray:
    """``(len(y0), len(r))``: the fraction of the sphere of radius r around each centre at height
    y0 (along one axis) that lies between the planes y = lo and y = hi: a zone's area is
    2 pi r h (Archimedes), so the fraction is its height over 2 r."""
    y0 = np.asarray(y0, dtype=np.float64)[:, None]
    r = np.maximum(np.asarray(r, dtype=np.float64)[None, :], 1e-12)
    h = np.minimum(hi, y0 + r) - np.maximum(lo, y0 - r)
    return np.clip(h / (2 * r), 0.0, 1.0)


# --- How much of a particle lies in a box (docs/measurements.md §5.6) --------------------------
# A packing fraction counts each particle by the part of its own disk or sphere inside the cell,
# exactly: counting centres in boxes aliased against layered packings (the void lattice's rows
# are sqrt(3)/2 d apart, so 4 d cells held 4 or 5 rows: stripes of 0.98 / 0.79, and a bulk
# region 0.911, above the densest disk packing). The functions below are the exact areas and
# volumes of a unit disk or sphere beyond planes: corners ``x >= a, z >= b`` (and ``y >= c``),
# which inclusion-exclusion turns into any axis-aligned box. Every angle is an arctan2 of two
# lengths (an arccos near 1 lost half the digits: 2e-8 of a sphere at a tangent plane).

def _segment(x):
    """``int_0^x sqrt(1 - t^2) dt`` for |x| <= 1."""
    q = np.sqrt(np.maximum(1.0 - x * x, 0.0))
    return 0.5 * (x * q + np.arctan2(x, q))


def _disk_cap(b):
    """Area of the unit disk with z >= b."""
    b = np.clip(b, -1.0, 1.0)
    return 2.0 * (_segment(1.0) - _segment(b))


def _disk_corner(a, b):
    """Area of the unit disk with x >= a and z >= b."""
    a, b = np.clip(a, -1.0, 1.0), np.clip(b, -1.0, 1.0)
    bp = np.abs(b)
    c = np.sqrt(np.maximum(1.0 - bp * bp, 0.0))
    lo = np.clip(a, -c, c)
    core = _segment(c) - _segment(lo) - bp * (c - lo)      # x >= a, z >= |b|
    return np.where(b >= 0, core, 2.0 * (_segment(1.0) - _segment(a)) - core)


def _sphere_cap(b):
    """Volume of the unit sphere with z >= b."""
    b = np.clip(b, -1.0, 1.0)
    return np.pi * (1.0 - b) ** 2 * (2.0 + b) / 3.0


def _acos_slice(x, b):
    """``int (1 - x^2) arccos(b / sqrt(1 - x^2)) dx`` (b >= 0, x^2 <= 1 - b^2): the antiderivative
    of the area of the unit sphere's slice at x beyond the plane z = b, less its chord term."""
    x2 = 1.0 - b * b
    q = np.sqrt(np.maximum(x2 - x * x, 0.0))
    # arccos(b / rho) = arctan2(q, b), but pi/2 at a pole on the plane (b = 0 = q, x = +-1)
    acos = np.where((q == 0) & (b == 0), 0.5 * np.pi, np.arctan2(q, b))
    return ((x - x ** 3 / 3.0) * acos + b / 6.0 * (x2 - 4.0) * np.arctan2(x, q)
            - b / 6.0 * x * q + 2.0 / 3.0 * np.arctan2(b * x, q))


def _chord_area(x, b):
    """``int sqrt(1 - b^2 - x^2) dx``."""
    x2 = 1.0 - b * b
    q = np.sqrt(np.maximum(x2 - x * x, 0.0))
    return 0.5 * (x * q + x2 * np.arctan2(x, q))


def _sphere_prism(a, b):
    """Volume of the unit sphere with x >= a and z >= b (y free)."""
    a, b = np.clip(a, -1.0, 1.0), np.clip(b, -1.0, 1.0)
    bp = np.abs(b)
    top = np.sqrt(np.maximum(1.0 - bp * bp, 0.0))
    lo = np.clip(a, -top, top)

    def k(x):
        return _acos_slice(x, bp) - bp * _chord_area(x, bp)
    core = k(top) - k(lo)                                   # x >= a, z >= |b|
    return np.where(b >= 0, core, _sphere_cap(a) - core)


def _sphere_octant(a, b, c):
    """Volume of the unit sphere with x >= a, y >= b and z >= c."""
    a, b, c = np.clip(a, -1.0, 1.0), np.clip(b, -1.0, 1.0), np.clip(c, -1.0, 1.0)
    bp, cp = np.abs(b), np.abs(c)
    top = np.sqrt(np.maximum(1.0 - bp * bp - cp * cp, 0.0))
    lo = np.clip(a, -top, top)

    def f(x):    # the slice at x beyond y = |b| and z = |c|, integrated over x
        return (0.5 * (_acos_slice(x, cp) + _acos_slice(x, bp) - 0.5 * np.pi * (x - x ** 3 / 3.0))
                - 0.5 * (bp * _chord_area(x, bp) + cp * _chord_area(x, cp)) + bp * cp * x)
    t = f(top) - f(lo)                                      # x >= a, y >= |b|, z >= |c|
    t = np.where(b < 0, _sphere_prism(a, cp) - t, t)        # mirror y: y >= b = all less y > |b|
    return np.where(c < 0, _sphere_prism(a, b) - t, t)      # mirror z


def box_fraction(positions: np.ndarray, radii, box) -> np.ndarray:
    """The fraction of each particle's disk (2D) or sphere (3D) inside the axis-aligned ``box``
    ``[(lo, hi), ...]`` (one row per axis; infinite ends are open), exact to round-off."""
    pos = np.asarray(positions, dtype=np.float64)
    box = np.asarray(box, dtype=np.float64)
    n, dim = pos.shape
    out = np.zeros(n)
    if n == 0:
        return out
    r = np.maximum(np.broadcast_to(np.asarray(radii, dtype=np.float64), (n,)), 1e-300)[:, None]
    lo, hi = (box[:, 0] - pos) / r, (box[:, 1] - pos) / r      # the box's faces, in radii from the centre
    reach = np.all((lo < 1.0) & (hi > -1.0), axis=1)           # some of the particle is inside
    cuts = (lo > -1.0) | (hi < 1.0)                            # a face passes through the particle
    ncut = np.where(reach, cuts.sum(axis=1), -1)
    out[ncut == 0] = 1.0
    lo, hi = np.clip(lo, -1.0, 1.0), np.clip(hi, -1.0, 1.0)
    cap, corner, full = (_disk_cap, _disk_corner, np.pi) if dim == 2 else (_sphere_cap, _sphere_prism, 4.0 / 3.0 * np.pi)
    # One face or two opposite ones: the slab between them (caps). Faces of two axes: the four
    # corners of the rectangle they make. Of three axes (3D): the box's eight corners.
    one = np.flatnonzero(ncut == 1)
    if len(one):
        k = np.argmax(cuts[one], axis=1)
        out[one] = (cap(lo[one, k]) - cap(hi[one, k])) / full
    two = np.flatnonzero(ncut == 2)
    if len(two):
        ax = np.argsort(~cuts[two], axis=1, kind="stable")[:, :2]     # the two cut axes, in order
        (x0, z0), (x1, z1) = np.take_along_axis(lo[two], ax, 1).T, np.take_along_axis(hi[two], ax, 1).T
        out[two] = (corner(x0, z0) - corner(x1, z0) - corner(x0, z1) + corner(x1, z1)) / full
    three = np.flatnonzero(ncut == 3)
    if len(three):
        vol = np.zeros(len(three))
        for ends in np.ndindex(2, 2, 2):            # inclusion-exclusion over the box's corners
            c = [(lo, hi)[e][three, k] for k, e in enumerate(ends)]
            vol += (-1) ** sum(ends) * _sphere_octant(*c)
        out[three] = vol / full
    return np.clip(out, 0.0, 1.0)


def cell_volumes(positions: np.ndarray, radii, x_edges: np.ndarray, z_edges: np.ndarray) -> np.ndarray:
    """``(len(x_edges) - 1, len(z_edges) - 1)``: the particle area (2D) or volume (3D, cells
    spanning the whole depth in y) inside each cell of the (x, z) grid, each particle split
    exactly over the cells it reaches into; what lies beyond the grid is left out."""
    pos = np.asarray(positions, dtype=np.float64)
    n, dim = pos.shape
    x_edges, z_edges = np.asarray(x_edges, dtype=np.float64), np.asarray(z_edges, dtype=np.float64)
    nx, nz = len(x_edges) - 1, len(z_edges) - 1
    total = np.zeros(nx * nz)
    if n == 0:
        return total.reshape(nx, nz)
    r = np.maximum(np.broadcast_to(np.asarray(radii, dtype=np.float64), (n,)), 1e-300)
    volume = (np.pi if dim == 2 else 4.0 / 3.0 * np.pi) * r ** dim
    x, z = pos[:, 0], pos[:, -1]
    fx = np.searchsorted(x_edges, x - r, side="right") - 1      # first and last cell reached, per axis
    lx = np.searchsorted(x_edges, x + r, side="left") - 1
    fz = np.searchsorted(z_edges, z - r, side="right") - 1
    lz = np.searchsorted(z_edges, z + r, side="left") - 1
    # Most particles lie in one cell: whole.
    whole = (fx == lx) & (fz == lz)
    ok = whole & (fx >= 0) & (fx < nx) & (fz >= 0) & (fz < nz)
    total += np.bincount(fx[ok] * nz + fz[ok], weights=volume[ok], minlength=nx * nz)
    rest = np.flatnonzero(~whole)
    if not len(rest):
        return total.reshape(nx, nz)
    r, volume, x, z = r[rest], volume[rest], x[rest], z[rest]
    fx, lx, fz, lz = fx[rest], lx[rest], fz[rest], lz[rest]
    m = len(rest)
    cap, corner, full = (_disk_cap, _disk_corner, np.pi) if dim == 2 else (_sphere_cap, _sphere_prism, 4.0 / 3.0 * np.pi)

    def planes(p, first, last, edges):
        """The cell boundaries through each particle along one axis, in radii from its centre:
        ``(m, k + 1)`` from -1 to +1 (k: the most cells one particle spans)."""
        k = int((last - first).max()) + 1
        cut = np.ones((len(p), k + 1))
        cut[:, 0] = -1.0
        for j in range(1, k):
            e = edges[np.clip(first + j, 0, len(edges) - 1)]
            cut[:, j] = np.where(j <= last - first, np.clip((e - p) / r, -1.0, 1.0), 1.0)
        return k, cut

    kx, cx = planes(x, fx, lx, x_edges)
    kz, cz = planes(z, fz, lz, z_edges)
    # g[i, j]: the part of the (unit) particle beyond its i-th plane in x and its j-th in z.
    g = np.zeros((kx + 1, kz + 1, m))
    g[0, 0] = full
    for i in range(1, kx):
        g[i, 0] = cap(cx[:, i])
    for j in range(1, kz):
        g[0, j] = cap(cz[:, j])
    for i in range(1, kx):
        for j in range(1, kz):
            both = np.flatnonzero((cx[:, i] < 1.0) & (cz[:, j] < 1.0))
            g[i, j, both] = corner(cx[both, i], cz[both, j])
    scale = volume / full
    for i in range(kx):
        for j in range(kz):
            ix, iz = fx + i, fz + j
            part = (g[i, j] - g[i + 1, j] - g[i, j + 1] + g[i + 1, j + 1]) * scale
            ok = (ix >= 0) & (ix < nx) & (iz >= 0) & (iz < nz) & (part > 0)
            total += np.bincount(ix[ok] * nz + iz[ok], weights=part[ok], minlength=nx * nz)
    return total.reshape(nx, nz)


def particle_overlaps(positions: np.ndarray, radii: np.ndarray, tree=None, *, reach: float = 2.0):
    """Each particle's nearest-neighbour distance and largest overlap with a neighbour,
    ``max_j (R_i + R_j - r_ij)`` (negative: a gap; -inf: no neighbour within ``reach``)."""
    from scipy.spatial import cKDTree

    n = len(positions)
    if n < 2:
        return np.full(n, np.inf), np.full(n, -np.inf)
    tree = tree if tree is not None else cKDTree(positions)
    mono = np.ptp(radii) == 0
    k = 2 if mono else min(n, 13)
    with deferred_interrupt():       # Ctrl-C amid the query's threads would crash the process
        d, j = tree.query(positions, k=k, distance_upper_bound=max(reach, 2 * float(radii.max())),
                          workers=-1)
    d, j = d[:, 1:], j[:, 1:]
    jj = np.minimum(j, n - 1)
    overlap = np.where(np.isfinite(d), radii[:, None] + radii[jj] - d, -np.inf).max(axis=1)
    return d[:, 0], overlap


#: Fewest g(r) centres, over all frames, whose peaks are given (each sees ~12 in its first shell).
MIN_G_CENTRES = 20


class Peak(NamedTuple):
    """One peak of g(r): position (d) and height, each with its standard error."""

    position: float
    position_err: float
    height: float
    height_err: float


#: How far a second peak must stand out: above the first minimum (in g), and above 1 (in
#: standard errors of g at it); below either it is noise, not a shell.
G_PEAK_PROMINENCE = 0.05
G_PEAK_SIGMAS = 4.0


def g_peak_estimates(r: np.ndarray, g: np.ndarray, g_noise: np.ndarray | None = None) -> np.ndarray:
    """``[r1, h1, r2, h2]``: the first peak of g(r) (its largest bin for 0.5 <= r <= 1.5 d: the
    contact shell) and the second: the largest bin of the second shell, the first run of bins
    above 1 beyond the first minimum, if it stands out from that minimum by
    :data:`G_PEAK_PROMINENCE` and from 1 by :data:`G_PEAK_SIGMAS` times ``g_noise`` (the standard
    error of g per bin). That is sqrt(2) d in fcc and sqrt(3) d in a triangular lattice, whose
    shells are apart; random sphere packings split their second shell between sqrt(3) d and 2 d,
    and the larger branch is the peak (the first local maximum would be whichever branch noise
    lets stand out, or a bump in the minimum). Positions are
    the vertex of the parabola through the peak bin and its neighbours (within the bin),
    heights the peak bin's value, so they depend on the bin width for peaks sharper than a bin.
    NaN where there is no such peak."""
    out = np.full(4, np.nan)
    g = np.where(np.isfinite(g), g, 0.0)
    zone = np.flatnonzero((r >= 0.5) & (r <= 1.5))
    if not len(zone) or g[zone].max() <= 0:
        return out
    i1 = int(zone[np.argmax(g[zone])])
    out[:2] = _vertex(r, g, i1), g[i1]
    # The first minimum: the lowest bin within 0.8 d beyond the first peak (the first of equals).
    after = np.flatnonzero((r > r[i1]) & (r <= r[i1] + 0.8))
    if not len(after):
        return out
    i_min = int(after[np.argmin(g[after])])
    above = np.flatnonzero(g[i_min:] > 1.0)
    if not len(above):
        return out
    start = i_min + int(above[0])
    below = np.flatnonzero(g[start:] <= 1.0)
    stop = start + (int(below[0]) if len(below) else len(g) - start)
    i2 = start + int(np.argmax(g[start:stop]))
    noise = 0.0 if g_noise is None else float(np.nan_to_num(g_noise[i2]))
    if g[i2] - g[i_min] > G_PEAK_PROMINENCE and g[i2] - 1.0 > G_PEAK_SIGMAS * noise:
        out[2:] = _vertex(r, g, i2), g[i2]
    return out


def _vertex(r, g, i) -> float:
    """Position of the parabola's vertex through bins i - 1, i, i + 1 (clipped to bin i)."""
    if i == 0 or i == len(g) - 1:
        return float(r[i])
    a, b, c = g[i - 1], g[i], g[i + 1]
    curv = a - 2 * b + c
    step = r[i + 1] - r[i]
    shift = 0.5 * (a - c) / curv if curv < 0 else 0.0
    return float(r[i] + step * np.clip(shift, -0.5, 0.5))


class Packing(FrameAnalysis):
    """Nearest-neighbour distances, overlaps, packing fraction and g(r), frame by frame.

    Args:
        threshold: a particle overlaps if ``R_i + R_j - r_ij > threshold`` (d) for a neighbour.
        regions: ``{name: [(lo, hi), ...] per axis}``: the overlap fraction of the particles
            inside each, per frame, in ``region_overlap_fraction[name]``.
        region: bulk region ``[(lo, hi), ...]`` per axis for the packing fraction and g(r);
            None takes, each frame, the container less 2 d at the side walls (1 d at the front
            and back walls in 3D) and 2 d at the floor, up to 60 % of the bed's height (its
            99th percentile of z), rounded down to a whole d.
        nn_max, nn_bin: range and bin width of the nearest-neighbour histogram, d (bins centred on
            multiples of nn_bin).
        r_max, g_bin: range and bin width of g(r), d (bins centred on multiples of g_bin).
        g_centres: at most this many centres (chosen at random) per frame for g(r).
        map_cell: side of the map cells in the (x, z) plane, d.
        every: use every ``every``-th frame of the time window.
        blocks: consecutive blocks of frames for error bars.
        seed: seed of the centre sampling.
        start, stop: only frames with ``start <= time <= stop``.
    """

    label = "packing"

    def __init__(self, *, threshold: float = 0.1, region=None, regions=None, nn_max: float = 2.0,
                 nn_bin: float = 0.01, r_max: float = 3.0, g_bin: float = 0.05,
                 g_centres: int = 2000, map_cell: float = 4.0, every: int = 1, blocks: int = 10,
                 seed: int = 0, start: float = -np.inf, stop: float = np.inf):
        p = Params(type(self).__name__)
        p.at_least_zero("threshold", threshold)
        for name, value in (("nn_max", nn_max), ("nn_bin", nn_bin), ("r_max", r_max), ("g_bin", g_bin),
                            ("map_cell", map_cell)):
            p.positive(name, value)
        p.bins("r_max", r_max, r_max, g_bin, about=f"of g_bin {show(g_bin)}")    # (once both are sound)
        p.bins("nn_max", nn_max, nn_max, nn_bin, about=f"of nn_bin {show(nn_bin)}")
        every, blocks, g_centres = p.count("every", every), p.blocks(blocks), p.count("g_centres", g_centres)
        # Boxes are checked here: a wrong shape broadcast against the positions, and lo > hi gave
        # a positive volume and a packing fraction of 0, without a word.
        if region is not None:
            p.add("region", _box_problem(region, open_ends=False))
        if regions is not None:
            if not isinstance(regions, dict):
                p.add("regions", f"must be a dict {{name: [(lo, hi), ...] per axis}} (got {show(regions)})")
            else:
                for name, box in regions.items():
                    p.add(f"regions[{name!r}]", _box_problem(box, open_ends=True))
        try:
            np.random.default_rng(seed)
        except (TypeError, ValueError):
            p.add("seed", f"must be an integer seed (got {show(seed)})")
        super().__init__(start=start, stop=stop, params=p)
        p.done()
        self.threshold, self.user_region = float(threshold), region
        self.regions = {k: np.asarray(v, dtype=np.float64) for k, v in (regions or {}).items()}
        # centred on multiples of nn_bin, as g(r)'s: a lattice's 1 d then lies mid-bin, not on an
        # edge where a rounding of 1e-11 (an export's digits) picks the bin
        self.nn_edges = centred_edges(nn_max + nn_bin, nn_bin)
        self.g_edges = centred_edges(r_max, g_bin)
        self.r = bin_centres(self.g_edges)
        self.g_centres, self.map_cell, self.every, self.blocks = int(g_centres), float(map_cell), int(every), blocks
        self.seed = seed

    def _reset(self):
        self._rng = np.random.default_rng(self.seed)
        self._seen = 0
        self.times, self.overlap_fraction, self.overlap_fraction_err = [], [], []
        self.max_overlap, self.mean_nn, self.packing_fraction, self.n_present = [], [], [], []
        self._nn = Blocks(self.blocks)
        self._g = Blocks(self.blocks)
        self._g_pairs = np.zeros(len(self.r))
        self._map_edges = None
        self.region = None
        self.region_overlap_fraction = {k: [] for k in self.regions}

    def bulk_region(self, snap) -> np.ndarray:
        """The region for the packing fraction and g(r) in this frame, ``(dim, 2)``."""
        if self.user_region is not None:
            return np.asarray(self.user_region, dtype=np.float64)
        box = snap.box.copy()
        dim = snap.dimension
        z = snap.positions[:, -1]
        top = float(np.percentile(z, 99)) if len(z) else box[-1, 1]
        margins = [2.0] + ([1.0] if dim == 3 else [])
        reg = np.empty((dim, 2))
        for k, m in enumerate(margins):
            reg[k] = (box[k, 0] + m, box[k, 1] - m)
        # A whole number of d, so that the region's edge does not follow the data (on a lattice
        # it would sit on a row, and rounding would decide which side the row falls).
        floor = box[-1, 0]
        reg[-1] = (floor + 2.0, floor + max(2.0, float(np.floor(0.6 * (top - floor)))))
        return reg

    def _check_dimension(self, dim: int) -> None:
        p = Params(type(self).__name__)
        if self.user_region is not None and len(self.user_region) != dim:
            p.add("region", f"has {len(self.user_region)} axes, the trajectory is {dim}D")
        for name, box in self.regions.items():
            if len(box) != dim:
                p.add(f"regions[{name!r}]", f"has {len(box)} axes, the trajectory is {dim}D")
        p.done()

    def _frame(self, snap):
        if self._seen == 0:
            self._check_dimension(snap.dimension)
        self._seen += 1
        if (self._seen - 1) % self.every:
            return
        pos = snap.positions
        dim = snap.dimension
        n = len(pos)
        radii = snap.radii
        if self._map_edges is None:
            self._setup_maps(snap.box)
        self.times.append(snap.time)
        self.n_present.append(n)
        if n < 2:
            for lst in (self.overlap_fraction, self.overlap_fraction_err, self.max_overlap,
                        self.mean_nn, self.packing_fraction):
                lst.append(np.nan)
            self._nn.add(np.zeros(len(self.nn_edges) + 2), np.zeros(1))
            self._g.add(np.zeros(len(self.r)), np.zeros(1))
            self._add_maps(pos, np.zeros(n, bool), radii, dim)
            self._add_regions(pos, np.zeros(n, bool))
            return
        tree = snap.tree
        nn, overlap = particle_overlaps(pos, radii, tree, reach=self.nn_edges[-1])
        over = overlap > self.threshold
        f = float(over.mean())
        self.overlap_fraction.append(f)
        self.overlap_fraction_err.append(math.sqrt(f * (1 - f) / n))
        self.max_overlap.append(float(overlap.max()))
        finite = np.isfinite(nn)
        self.mean_nn.append(float(nn[finite].mean()) if finite.any() else np.nan)
        hist = np.histogram(nn[finite], bins=self.nn_edges)[0].astype(np.float64)
        # Beside the histogram: the sum of the finite distances and how many are finite (for
        # their mean), and how many lie beyond the histogram (none within its range).
        beyond = (~finite).sum() + (nn[finite] >= self.nn_edges[-1]).sum()
        self._nn.add(np.concatenate([hist, [nn[finite].sum(), finite.sum(), beyond]]),
                     np.array([float(n)]))
        # Bulk region: packing fraction and g(r).
        reg = self.region = self.bulk_region(snap)
        vol = float(np.prod(reg[:, 1] - reg[:, 0]))
        # Each particle by the part of it inside the region, for φ and for g(r)'s density alike
        # (counting centres aliased: a lattice's rows fall in or out whole, 0.911 for the void
        # lattice, and g(r)'s heights moved with them).
        part = box_fraction(pos, radii, reg)
        held = float(np.dot(part, particle_volume(radii, dim)))
        self.packing_fraction.append(held / vol if vol > 0 else np.nan)
        self._g_frame(pos, tree, reg, float(part.sum()), dim, snap.box, float(np.mean(radii)))
        self._add_maps(pos, over, radii, dim)
        self._add_regions(pos, over)

    def _add_regions(self, pos, over):
        for name, box in self.regions.items():
            inside = np.all((pos >= box[:, 0]) & (pos < box[:, 1]), axis=1)
            self.region_overlap_fraction[name].append(float(over[inside].mean()) if inside.any() else np.nan)

    def _g_frame(self, pos, tree, reg, held, dim, box, radius):
        from scipy.spatial import cKDTree

        rmax = self.g_edges[-1]
        vol = float(np.prod(reg[:, 1] - reg[:, 0]))
        rho = held / vol if vol > 0 else 0.0      # held: how many particles the region holds
        lo, hi = reg[:, 0] + rmax, reg[:, 1] - rmax
        if dim == 3:
            # The depth of a quasi-2D silo is thinner than 2 r_max: take centres from the region's
            # whole depth and normalise each shell by the part of it where centres can be (the
            # container less a radius), by Archimedes' rule: a sphere's area between two planes
            # is 2 pi r h, so the fraction is h / (2 r).
            lo[1], hi[1] = reg[1]
        core = np.all((pos >= lo) & (pos < hi), axis=1)
        centres = np.flatnonzero(core)
        if len(centres) > self.g_centres:
            centres = self._rng.choice(centres, self.g_centres, replace=False)
        counts = np.zeros(len(self.r))
        pairs = counts
        if len(centres) and rho > 0:
            ctree = cKDTree(pos[centres])
            radii = np.concatenate([[1e-9], self.g_edges[1:]])
            pairs = ctree.count_neighbors(tree, radii, cumulative=False)[1:].astype(np.float64)
            seen = np.full(len(self.r), float(len(centres)))
            if dim == 3:
                seen = shell_fraction(pos[centres, 1], self.r, box[1, 0] + radius, box[1, 1] - radius).sum(axis=0)
            counts = ratio(pairs, seen * rho * shell_volume(self.g_edges, dim), empty=0.0)
        # Each frame's g(r) is one estimate; frames weigh by their number of centres. The raw pair
        # counts give g's Poisson error where there are too few blocks for a block error.
        self._g_pairs += pairs
        self._g.add(counts * len(centres), np.array([float(len(centres) if rho > 0 else 0)]))

    def _setup_maps(self, box):
        box = np.asarray(box, dtype=np.float64)
        ex = self._cells(box[0])
        ez = self._cells(box[-1])
        self._map_edges = (ex, ez)
        depth = float(box[1, 1] - box[1, 0]) if len(box) == 3 else 1.0
        self._cell_volume = np.outer(np.diff(ex), np.diff(ez)) * depth
        self._map_over = np.zeros((len(ex) - 1, len(ez) - 1))
        self._map_n = np.zeros_like(self._map_over)
        self._map_vol = np.zeros_like(self._map_over)
        self._map_frames = 0

    def _cells(self, rng):
        lo, hi = float(rng[0]), float(rng[1])
        n = max(1, int(np.ceil((hi - lo) / self.map_cell - 1e-9)))
        return np.minimum(lo + self.map_cell * np.arange(n + 1), hi)

    def _add_maps(self, pos, over, radii, dim):
        ex, ez = self._map_edges
        ix = np.clip(np.searchsorted(ex, pos[:, 0], side="right") - 1, 0, len(ex) - 2)
        iz = np.searchsorted(ez, pos[:, -1], side="right") - 1
        ok = (iz >= 0) & (iz < len(ez) - 1)
        shape = self._map_n.shape
        flat = np.ravel_multi_index((ix[ok], iz[ok]), shape)
        size = self._map_n.size
        self._map_n += np.bincount(flat, minlength=size).reshape(shape)
        self._map_over += np.bincount(flat, weights=over[ok].astype(np.float64), minlength=size).reshape(shape)
        # Each particle's area (volume) split over the cells it reaches into, exactly (centres in
        # 4 d cells took 4 or 5 of the void lattice's rows: stripes of 0.98 / 0.79).
        self._map_vol += cell_volumes(pos, radii, ex, ez)
        self._map_frames += 1

    def _finish(self):
        if not self.times:
            raise ValueError("packing: no frame in the time window")
        for name in ("times", "overlap_fraction", "overlap_fraction_err", "max_overlap", "mean_nn",
                     "packing_fraction", "n_present"):
            setattr(self, name, np.asarray(getattr(self, name), dtype=np.float64))
        self.region_overlap_fraction = {k: np.asarray(v) for k, v in self.region_overlap_fraction.items()}
        self.mean_overlap_fraction, self.mean_overlap_fraction_err = _series_mean(self.overlap_fraction, self.blocks)
        self.mean_packing_fraction, self.mean_packing_fraction_err = _series_mean(self.packing_fraction, self.blocks)
        sums, counts = self._nn.total()
        width = np.diff(self.nn_edges)
        total = counts[0]
        self.nn_density = ratio(sums[:-3], total * width, empty=0.0)
        self.nn_beyond = float(sums[-1] / total) if total else np.nan
        self.nn_mean = float(ratio(sums[-3], sums[-2]))
        bs, _ = self._nn.grouped()
        self.nn_mean_err = float(block_error(ratio(bs[:, -3], bs[:, -2])[:, None])[0])
        gs, gc = self._g.total()
        self.g = ratio(gs, gc[0])
        self.g_centres_per_frame = float(gc[0] / len(self.times))
        bgs, bgc = self._g.grouped()
        self.g_err = block_error(ratio(bgs, bgc[:, :1]))
        self._g_blocks = (bgs, bgc)
        self.map_edges = self._map_edges
        self.overlap_map = ratio(self._map_over, self._map_n)
        self.packing_map = self._map_vol / (self._cell_volume * max(self._map_frames, 1))

    def g_peaks(self) -> tuple[Peak, Peak]:
        """First and second peak of g(r) (:func:`g_peak_estimates`), with jackknife errors over
        the blocks of frames (NaN with a single block); NaN from fewer than ``MIN_G_CENTRES``
        centres over all frames (one centre's shells gave peaks, which a comparison read as
        agreement)."""
        if self.g_centres_per_frame * len(self.times) < MIN_G_CENTRES:
            nan = Peak(np.nan, np.nan, np.nan, np.nan)
            return nan, nan
        noise = np.where(np.isfinite(self.g_err), self.g_err, self.g / np.sqrt(np.maximum(self._g_pairs, 1.0)))
        est = g_peak_estimates(self.r, self.g, noise)
        bgs, bgc = self._g_blocks
        total_s, total_c = bgs.sum(axis=0), bgc.sum(axis=0)
        # Only blocks that sampled g jackknife: leaving out an empty block changes nothing, so
        # counting them shrank the error (to 0 for a g(r) from one centre in one frame).
        used = bgc[:, 0] > 0
        bgs, bgc = bgs[used], bgc[used]
        n = len(bgs)
        err = np.full(4, np.nan)
        if n >= 2:
            loo = np.array([g_peak_estimates(self.r, ratio(total_s - s, (total_c - c)[0]), noise)
                            for s, c in zip(bgs, bgc)])
            with warnings.catch_warnings():          # a peak no block finds: NaN, said below
                warnings.simplefilter("ignore", RuntimeWarning)
                err = np.sqrt((n - 1) / n * np.nansum((loo - np.nanmean(loo, axis=0)) ** 2, axis=0))
            err[~np.isfinite(est)] = np.nan
        return (Peak(float(est[0]), float(err[0]), float(est[1]), float(err[1])),
                Peak(float(est[2]), float(err[2]), float(est[3]), float(err[3])))


def _box_problem(box, *, open_ends: bool) -> str | None:
    """What is wrong with a box ``[(lo, hi), ...]``, one row per axis (2 or 3), lo < hi."""
    try:
        b = np.asarray(box, dtype=np.float64)
    except (TypeError, ValueError):
        b = None
    if b is None or b.ndim != 2 or b.shape[1] != 2 or b.shape[0] not in (2, 3) or np.isnan(b).any() \
            or not (b[:, 0] < b[:, 1]).all() or (not open_ends and not np.isfinite(b).all()):
        ends = "" if open_ends else " finite"
        return f"must be [(lo, hi), ...], one{ends} (lo, hi) with lo < hi per axis of a 2D or 3D box (got {show(box)})"
    return None


def _series_mean(values: np.ndarray, blocks: int) -> tuple[float, float]:
    """Mean of a per-frame series and its error from consecutive blocks (NaN frames skipped)."""
    v = values[np.isfinite(values)]
    if not len(v):
        return np.nan, np.nan
    groups = np.array_split(v, min(blocks, len(v)))
    est = np.array([g.mean() for g in groups])
    return float(v.mean()), float(block_error(est[:, None])[0])
