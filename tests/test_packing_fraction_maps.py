"""Packing fractions without lattice aliasing (docs/measurements.md §5.6): each particle counts
by the part of its own disk or sphere inside a cell or region, so maps, bulk regions and g(r)'s
density read a layered packing's true fraction.

Counting centres instead aliases against layered packings: the void lattice's rows are
sqrt(3)/2 d apart, so 4 d cells hold 4 or 5 rows (stripes of 0.785 / 0.982) and a comparison's
void run would read 0.911, above the densest disk packing. The tolerance on a perfect lattice is
not guessed: what area weighting leaves is the particle shape's smoothing of the lattice, whose
density's Fourier component at each reciprocal vector G is cut to K(G) (the disk's 2 J1(u)/u,
the sphere's 3 (sin u - u cos u)/u^3, u = |G| R) and averaged over the cell
(W(g) = sin(g L / 2) / (g L / 2) per axis), so a cell lies within sum_G |K(G) W(G_x) W(G_z)| of
the lattice's fraction (:func:`aliasing_bound`). The closed forms for a particle's part inside a
box are checked against quadrature.
"""

from __future__ import annotations

import types

import numpy as np
import pytest

from siloflow.analysis import Packing
from siloflow.analysis.packing import box_fraction, cell_volumes
from analysis_synthetic import fcc_lattice, frame, hex_lattice

HEX_PHI = np.pi / (2 * np.sqrt(3))      # touching disks on a triangular lattice, 0.9069
FCC_PHI = np.pi / (3 * np.sqrt(2))      # touching spheres, fcc, 0.7405
ROW = np.sqrt(3) / 2


# --- the geometry, against quadrature ----------------------------------------------------------

def _disk_rect_area(x, z, r, box):
    """Area of the disk (x, z, r) inside the rectangle, by integrating its chord (scipy)."""
    from scipy.integrate import quad

    (x0, x1), (z0, z1) = box
    lo, hi = max(x0, x - r), min(x1, x + r)
    if hi <= lo:
        return 0.0

    def chord(u):
        h = np.sqrt(max(r * r - (u - x) ** 2, 0.0))
        return max(0.0, min(z1, z + h) - max(z0, z - h))
    kinks = [x + s * np.sqrt(r * r - (e - z) ** 2) for e in (z0, z1) for s in (-1, 1) if abs(e - z) < r]
    return quad(chord, lo, hi, epsabs=1e-14, epsrel=1e-13, limit=400,
                points=[k for k in kinks if lo < k < hi] or None)[0]


def _sphere_box_volume(p, r, box):
    """Volume of the sphere (p, r) inside the box, by integrating over x the area of its slice
    (a disk of radius sqrt(r² - (x - p_x)²) in the (y, z) plane) inside the box's (y, z)
    rectangle (scipy, nested)."""
    from scipy.integrate import quad

    (x0, x1), yz = box[0], box[1:]
    lo, hi = max(x0, p[0] - r), min(x1, p[0] + r)
    if hi <= lo:
        return 0.0

    def slice_area(x):
        rho = np.sqrt(max(r * r - (x - p[0]) ** 2, 0.0))
        return _disk_rect_area(p[1], p[2], rho, yz) if rho > 0 else 0.0
    # kinks where the slice's circle first touches an edge or a corner of the rectangle
    edges = [abs(e - c) for e, c in ((yz[0][0], p[1]), (yz[0][1], p[1]), (yz[1][0], p[2]), (yz[1][1], p[2]))]
    corners = [np.hypot(a - p[1], b - p[2]) for a in yz[0] for b in yz[1]]
    kinks = [p[0] + s * np.sqrt(r * r - d * d) for d in edges + corners if d < r for s in (-1, 1)]
    return quad(slice_area, lo, hi, epsabs=1e-13, epsrel=1e-12, limit=400,
                points=[k for k in kinks if lo < k < hi] or None)[0]


def test_box_fraction_is_exact_in_2d_and_3d():
    """Random disks and spheres (radii 0.3–0.7) against random boxes that cut them in one, two
    or three axes: the closed forms agree with quadrature to 1e-10 of the particle."""
    rng = np.random.default_rng(20)
    for _ in range(60):
        r = rng.uniform(0.3, 0.7)
        p = rng.uniform(-0.5, 0.5, 2)
        lo = rng.uniform(-1.0, 0.3, 2)
        box = np.column_stack([lo, lo + rng.uniform(0.1, 1.5, 2)])
        want = _disk_rect_area(p[0], p[1], r, box) / (np.pi * r * r)
        assert box_fraction(p[None], r, box)[0] == pytest.approx(want, abs=1e-10)
    worst = 0.0
    for _ in range(14):
        r = rng.uniform(0.3, 0.7)
        p = rng.uniform(-0.5, 0.5, 3)
        lo = rng.uniform(-1.0, 0.3, 3)
        box = np.column_stack([lo, lo + rng.uniform(0.2, 1.5, 3)])
        want = _sphere_box_volume(p, r, box) / (4 / 3 * np.pi * r ** 3)
        got = box_fraction(p[None], r, box)[0]
        worst = max(worst, abs(got - want))
    assert worst < 1e-9, worst
    # Whole, outside, open ends, a half and a quarter.
    pos = np.array([[0.0, 0.0, 0.0]])
    assert box_fraction(pos, 0.5, [(-1, 1), (-1, 1), (-1, 1)])[0] == 1.0
    assert box_fraction(pos, 0.5, [(2, 3), (-1, 1), (-1, 1)])[0] == 0.0
    assert box_fraction(pos, 0.5, [(0, np.inf), (-np.inf, np.inf), (-1, 1)])[0] == pytest.approx(0.5, abs=1e-15)
    assert box_fraction(pos, 0.5, [(0, 5), (0, 5), (-5, 5)])[0] == pytest.approx(0.25, abs=1e-15)
    assert box_fraction(pos, 0.5, [(0, 5), (0, 5), (0, 5)])[0] == pytest.approx(0.125, abs=1e-15)


@pytest.mark.parametrize("dim", [2, 3])
def test_cell_volumes_split_each_particle_exactly(dim):
    """Each particle's area (volume) goes to the cells it reaches into: the cells of a grid
    covering everything sum to the particles' total, and one cell matches box_fraction over
    that cell (in 3D the cells span y). Also cells smaller than a particle."""
    rng = np.random.default_rng(21 + dim)
    n = 3000
    pos = rng.uniform([-9.0] + [-2.0] * (dim == 3) + [0.0], [9.0] + [2.0] * (dim == 3) + [30.0], size=(n, dim))
    radii = rng.uniform(0.3, 0.6, n)
    volume = (np.pi * radii ** 2) if dim == 2 else (4 / 3 * np.pi * radii ** 3)
    for cell in (4.0, 0.8):
        ex = np.arange(-10.0, 10.0 + 1e-9, cell)
        ez = np.arange(-1.0, 31.0 + 1e-9, cell)
        grid = cell_volumes(pos, radii, ex, ez)
        assert grid.sum() == pytest.approx(volume.sum(), rel=1e-12)
        i, j = len(ex) // 2, len(ez) // 3
        box = [(ex[i], ex[i + 1])] + [(-np.inf, np.inf)] * (dim == 3) + [(ez[j], ez[j + 1])]
        assert grid[i, j] == pytest.approx(np.dot(box_fraction(pos, radii, box), volume), rel=1e-12)
    # What lies beyond the grid is left out.
    part = cell_volumes(pos, radii, np.array([-10.0, 0.0]), np.array([-1.0, 31.0]))
    box = [(-10.0, 0.0)] + [(-np.inf, np.inf)] * (dim == 3) + [(-1.0, 31.0)]
    assert part[0, 0] == pytest.approx(np.dot(box_fraction(pos, radii, box), volume), rel=1e-12)


# --- lattices: no stripes -----------------------------------------------------------------------

def aliasing_bound(lattice, basis_weights, kernel, cell, n=120):
    """``sum_{G != 0} |S(G) K(|G| R)| prod_k |W(G_k L_k)|``: how far a cell's (or region's)
    average of a lattice's area-weighted density can stray from its mean, relative.
    ``lattice``: primitive (or conventional) vectors as rows, in (x, z) or (x, y, z);
    ``basis_weights``: [(offset, weight)] of the basis (S(G) its structure factor over the
    weights' sum); ``kernel(u)``: the particle's Fourier transform (1 at u = 0) at u = |G| R,
    R = 1/2; ``cell``: the cell's length along each axis."""
    a = np.asarray(lattice, dtype=float)
    dim = len(a)
    b = 2 * np.pi * np.linalg.inv(a).T                   # reciprocal vectors (rows)
    idx = np.stack(np.meshgrid(*[np.arange(-n, n + 1)] * dim, indexing="ij"), -1).reshape(-1, dim)
    idx = idx[np.any(idx != 0, axis=1)]
    g = idx @ b
    offsets = np.array([o for o, _ in basis_weights], dtype=float)
    w = np.array([wt for _, wt in basis_weights], dtype=float)
    s = np.abs(np.exp(1j * g @ offsets.T) @ w) / w.sum()
    u = 0.5 * np.linalg.norm(g, axis=1)

    def window(k, length):
        x = 0.5 * k * length
        return np.where(np.abs(x) < 1e-12, 1.0, np.sin(x) / np.where(np.abs(x) < 1e-12, 1.0, x))
    term = s * np.abs(kernel(u))
    for k in range(dim):
        term = term * np.abs(window(g[:, k], cell[k]))
    return float(np.sum(term))


def disk_kernel(u):
    from scipy.special import j1
    return 2 * j1(u) / u


def sphere_kernel(u):
    return 3 * (np.sin(u) - u * np.cos(u)) / u ** 3


def hex_frame(width=40.0, height=60.0, box_top=70.0):
    """The void lattice: touching disks, rows from z = 0.5 on the floor, sqrt(3)/2 apart."""
    pos = hex_lattice(width, height) + [0.0, 0.5]
    box = np.array([[-width / 2 - 0.5, width / 2 + 0.5], [0.0, box_top]])
    return frame(0, 0.0, pos, box)


def test_triangular_lattice_map_has_no_stripes():
    """A perfect void lattice in 4 d cells: every cell that sees the lattice whole (not along
    the walls, the floor or the top) reads 0.9069 within the bound of the disk's smoothing,
    0.92 % (counting centres: 0.785 / 0.982 in alternate rows of cells, 11 times the bound)."""
    f = hex_frame()
    pk = Packing().compute([f])
    ex, ez = pk.map_edges
    bound = aliasing_bound([(1.0, 0.0), (0.5, ROW)], [((0.0, 0.0), 1.0)], disk_kernel, (4.0, 4.0))
    assert 0.005 < bound < 0.01, bound
    top = f.positions[:, 1].max()
    cols = (ex[:-1] >= ex[0] + 1.0) & (ex[1:] <= ex[-1] - 1.0)
    rows = (ez[:-1] >= 1.0) & (ez[1:] <= top - 0.5)
    inner = pk.packing_map[np.ix_(cols, rows)]
    assert inner.size >= 8 * 13
    assert np.all(np.abs(inner / HEX_PHI - 1.0) <= bound + 1e-9), (inner.min(), inner.max(), bound)
    # No stripes: the rows of cells agree with each other within the bound too, and the
    # centre count (each disk whole in the cell of its centre) would not.
    by_row = inner.mean(axis=0)
    assert np.ptp(by_row) / HEX_PHI <= 2 * bound
    ix = np.searchsorted(ex, f.positions[:, 0], side="right") - 1
    iz = np.searchsorted(ez, f.positions[:, 1], side="right") - 1
    counted = np.zeros_like(pk.packing_map)
    np.add.at(counted, (ix, iz), np.pi / 4 / 16.0)
    old = counted[np.ix_(cols, rows)]
    assert np.ptp(old.mean(axis=0)) / HEX_PHI > 10 * bound
    # The floor's row of cells holds the bottom row's lower halves and the gaps between them:
    # a real layering, less dense than the bulk, and so is the column against each wall.
    assert pk.packing_map[cols, 0].mean() < HEX_PHI * (1 - bound)


def test_fcc_layered_map_has_no_stripes():
    """An fcc crystal (cubic axes: layers 0.707 d apart in z and columns 0.707 d apart in x, so
    4 d cells alias in both) with cells spanning a depth of whole unit cells: every inner cell
    reads pi / (3 sqrt 2) within the sphere's smoothing bound (counting centres: 0.643 / 0.772)."""
    a = np.sqrt(2)
    nx, ny, nz = 28, 6, 60
    pos = fcc_lattice(nx, ny, nz) + 0.5
    box = np.array([[0.0, nx * a], [0.0, ny * a], [0.0, nz * a + 4.0]])
    pk = Packing(region=[(3.0, 30.0), (1.0, ny * a - 1.0), (3.0, 60.0)], r_max=1.5).compute([frame(0, 0.0, pos, box)])
    ex, ez = pk.map_edges
    # projected on (x, z): a square lattice a/2 apart, every point one sphere per a of depth
    bound = aliasing_bound([(a / 2, 0.0), (0.0, a / 2)], [((0.0, 0.0), 1.0)], sphere_kernel, (4.0, 4.0))
    assert bound < 0.01, bound
    lo, hi = pos.min(axis=0), pos.max(axis=0)
    cols = (ex[:-1] >= lo[0] + 0.5) & (ex[1:] <= hi[0] - 0.5)
    rows = (ez[:-1] >= lo[2] + 0.5) & (ez[1:] <= hi[2] - 0.5)
    inner = pk.packing_map[np.ix_(cols, rows)]
    assert inner.size >= 8 * 18
    assert np.all(np.abs(inner / FCC_PHI - 1.0) <= bound + 1e-9), (inner.min(), inner.max(), bound)
    # The bulk region (its faces cut the layers anywhere, in y too): the crystal's fraction, to
    # the bound of the 3D lattice (cubic cell a, four spheres a cell).
    reg = np.diff(np.array(pk.region), axis=1).ravel()
    fcc_basis = [((0.0, 0.0, 0.0), 1.0), ((a / 2, a / 2, 0.0), 1.0), ((a / 2, 0.0, a / 2), 1.0), ((0.0, a / 2, a / 2), 1.0)]
    bound3 = aliasing_bound(a * np.eye(3), fcc_basis, sphere_kernel, tuple(reg), n=40)
    assert bound3 < 0.01, bound3
    assert abs(pk.mean_packing_fraction / FCC_PHI - 1.0) <= bound3 + 1e-9, (pk.mean_packing_fraction, bound3)


@pytest.mark.parametrize("height", [6.3, 7.0, 9.5, 12.0, 15.2, 20.0])
def test_bulk_packing_fraction_of_a_lattice_does_not_alias(height):
    """The bulk region's fraction on the void lattice, for regions that hold no whole number of
    rows: within the disk's bound for that region (the centre count: a row more or less)."""
    f = hex_frame()
    region = [(-13.0, 13.0), (3.1, 3.1 + height)]
    pk = Packing(region=region).compute([f])
    bound = aliasing_bound([(1.0, 0.0), (0.5, ROW)], [((0.0, 0.0), 1.0)], disk_kernel, (26.0, height))
    assert abs(pk.mean_packing_fraction / HEX_PHI - 1.0) <= bound + 1e-9, (pk.mean_packing_fraction, bound)
    assert pk.mean_packing_fraction <= 0.9069 + bound


@pytest.mark.parametrize("height", [9.5, 12.0, 15.2, 20.0])
def test_g_of_a_lattice_does_not_alias_with_its_region(height):
    """g(r)'s density is the region's count of particles by the part of each inside, as for φ:
    its contact shell, which holds exactly the lattice's six neighbours, then reads
    6 / (rho shell) for the lattice's own density rho = 2 / sqrt(3), within the disk's bound for
    that region (counting centres would put it off by up to a row in the region)."""
    from siloflow.analysis.packing import shell_volume

    pk = Packing(region=[(-13.0, 13.0), (3.1, 3.1 + height)]).compute([hex_frame()])
    k = int(np.argmin(abs(pk.r - 1.0)))
    expected = 6.0 / (2.0 / np.sqrt(3.0) * shell_volume(pk.g_edges, 2)[k])
    bound = aliasing_bound([(1.0, 0.0), (0.5, ROW)], [((0.0, 0.0), 1.0)], disk_kernel, (26.0, height))
    assert abs(pk.g[k] / expected - 1.0) <= bound + 1e-9, (pk.g[k], expected, bound)


def _void_start(width=None, fill=None):
    from siloflow.models.void import VoidModel
    from siloflow.scenario import load_scenario

    sets = [f"container.width={width}"] * (width is not None) + [f"container.fill_height={fill}"] * (fill is not None)
    model = VoidModel(load_scenario("void-quick", sets))
    return frame(0, 0.0, np.asarray(model.engine.positions(), dtype=float), np.asarray(model.box, dtype=float))


@pytest.mark.parametrize("width, fill", [(None, None), (26.0, 30.0), (25.3, 31.7), (66.667, 60.0)])
def test_compare_void_phi_is_at_most_the_densest_packing(width, fill):
    """The void φ that `siloflow compare` reports (report.compare.packing_fraction: the bulk
    region's mean) on a void model's start lattice, for void-quick, the demo's geometry and
    widths that are no whole number of d: at most 0.9069 + the region's bound (counting
    centres: 0.911 in a comparison's run, 0.898 on void-quick's)."""
    from siloflow.report.compare import bed_height, packing_fraction

    f = _void_start(width, fill)
    pk = Packing().compute([f])
    phi = packing_fraction(types.SimpleNamespace(packing=pk), f, 2, np.asarray(f.box), bed_height(f))
    reg = np.diff(pk.region, axis=1).ravel()
    bound = aliasing_bound([(1.0, 0.0), (0.5, ROW)], [((0.0, 0.0), 1.0)], disk_kernel, tuple(reg))
    assert phi <= HEX_PHI * (1 + bound) + 1e-9 and phi <= 0.907 + 0.002, (phi, bound)
    assert abs(phi / HEX_PHI - 1) <= bound + 1e-9, (phi, bound)
