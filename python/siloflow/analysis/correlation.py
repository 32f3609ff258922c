"""Velocity correlations (docs/measurements.md §5.3) in a square test region of the (x, z) plane.

For the particles of each velocity sample inside the region (and, in 3D, inside a slice in y),
subtract the mean velocity field interpolated at each particle, take the horizontal component
``u`` (x by default), and bin every pair of particles by their distance r:

    C(r) = <u(0) u(r)> / sqrt(<u(0)^2> <u(r)^2>)

(averages over the pairs in a bin; the pair set is symmetric, so the denominator is the mean of
``(u_i^2 + u_j^2) / 2``). Velocity samples are stored velocities (DEM) or displacements over one
frame interval divided by its length (void, spot), so for the spot model C(r) is the correlation
of displacements over a short interval. Pairs and their binned sums come from the engine's
double loop (``_engine.pair_sums``) for a test region's thousand-odd particles, from a k-d tree
and ``numpy.bincount`` beyond. Error bars:
consecutive blocks of samples; the fitted spot radius has a jackknife error.

    >>> vc = VelocityCorrelation((0.0, 88.0), y_range=(-2, 2)).compute(traj)   # doctest: +SKIP
    >>> vc.r, vc.C, vc.C_err                                                     # doctest: +SKIP
    >>> vc.fit_spot_radius()        # R_s and amplitude A of A C_spot(r; R_s) over r >= 1 d  # doctest: +SKIP

Public API: ``VelocityCorrelation(centre, *, side=16.0, y_range=None, r_max=8.0,
bin_width=0.25, component=0, subtract="field", mean_field=None, cell=1.0, blocks=10,
velocity="stored", start=-inf, stop=inf)``; after ``compute``: ``r`` (bin centres, d), ``edges``, ``C``,
``C_err``, ``pairs`` (pair count per bin), ``r_mean`` (mean pair distance per bin, d: evaluate
theory there where pairs pile up, near contact), ``variance`` and ``variance_err`` (<u^2> in the
region, (d/tau)^2), ``n_particles`` (per sample), ``n_samples``, ``mean_field`` (the :class:`MeanField` subtracted), ``fit_spot_radius()`` (a :class:`SpotFit`:
radius and amplitude of ``A C_spot(r; R_s)`` for r >= 1 d, with errors). For several regions:
``fit_test_squares(centres, side, x_range, z_range)`` (squares fitted to a silo, no two sharing
particles: a :class:`TestSquares`) and ``combined_spot_fit(correlations, dimension)`` (one fit
for them all, with the regions left out and why: a :class:`CombinedFit`).
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from siloflow.analysis.base import FrameAnalysis, bin_centres, centred_edges, compute_all, ratio
from siloflow.analysis.blocking import Blocks, block_error
from siloflow.analysis.checks import ParameterError, Params, horizontal, show
from siloflow.analysis.mean_field import MeanField

#: Up to this many particles, all pairs are formed directly (the engine's pair_sums); beyond, a k-d tree.
_DENSE_LIMIT = 3000


def pair_sums(p: np.ndarray, u: np.ndarray, edges: np.ndarray):
    """Per distance bin (``edges`` from :func:`~siloflow.analysis.base.centred_edges`):
    ``sums[0] = sum u_i u_j``, ``sums[1] = sum (u_i^2 + u_j^2) / 2`` and ``sums[2] = sum r_ij``
    over unordered pairs, and ``counts`` of pairs."""
    nb = len(edges) - 1
    width = edges[2] - edges[1] if len(edges) > 2 else 2 * edges[1]
    sums, counts = np.zeros((3, nb)), np.zeros(nb)
    n = len(p)
    if n < 2:
        return sums, counts
    if n <= _DENSE_LIMIT:
        from siloflow import _engine   # every pair, in the engine's double loop

        return _engine.pair_sums(np.ascontiguousarray(p, dtype=np.float64), np.ascontiguousarray(u, dtype=np.float64),
                                 inv_width=1.0 / width, nbins=nb)
    # Larger sets: most pairs are farther apart than r_max, so find the near ones with a k-d tree.
    from scipy.spatial import cKDTree
    ij = cKDTree(p).query_pairs(edges[-1], output_type="ndarray")
    i, j = ij[:, 0], ij[:, 1]
    d = np.linalg.norm(p[i] - p[j], axis=1)
    b = np.minimum(d * (1.0 / width) + 0.5, nb).astype(np.intp)   # bin k: [(k - 1/2) w, (k + 1/2) w)
    ui, uj = u[i], u[j]
    w, diff = ui * uj, (ui - uj) ** 2
    # Bin nb holds the pairs beyond the last edge; the slicing drops it.
    counts[:] = np.bincount(b, minlength=nb)[:nb]
    sums[0] = np.bincount(b, weights=w, minlength=nb)[:nb]
    # (u_i^2 + u_j^2) / 2 = (u_i - u_j)^2 / 2 + u_i u_j
    sums[1] = 0.5 * np.bincount(b, weights=diff, minlength=nb)[:nb] + sums[0]
    sums[2] = np.bincount(b, weights=d, minlength=nb)[:nb]
    return sums, counts


class VelocityCorrelation(FrameAnalysis):
    """C(r) of the horizontal velocity fluctuation in one test region.

    Args:
        centre: ``(x, z)`` of the square's centre, d.
        side: the square's side, d (the chapter's 16 d).
        y_range: 3D: keep particles with ``lo < y < hi`` (the front-wall slice is
            ``(3.2, inf)``, the bulk slice ``(-2, 2)``); None keeps all. Ignored in 2D.
        r_max, bin_width: distance bins of this width centred on its multiples, up to about
            ``r_max``, d (the first bin is ``[0, bin_width/2)``).
        component: which velocity component is ``u`` (0 = x; 1 = y in 3D).
        subtract: ``"field"`` subtracts the interpolated mean field (``mean_field``, or one
            computed from the same frames first when None: the trajectory is read twice);
            ``"region"`` subtracts each sample's mean over the region; ``"none"`` nothing.
        mean_field: a computed :class:`MeanField` to subtract, of the same ``velocity`` kind
            (None: computed in a pass of its own).
        velocity: ``"stored"`` takes a frame's stored velocities where it has them (DEM: the
            instantaneous velocity, rattling included); ``"displacement"`` always takes the
            displacement between consecutive frames over the interval's length, the velocity
            averaged over one snapshot interval (what void and spot trajectories give anyway).
        cell: cell side of the mean field computed when ``mean_field`` is None.
        blocks: consecutive blocks of samples for the error bars.
        start, stop: only frames with ``start <= time <= stop``.
    """

    label = "velocity correlation"
    wants_samples = True

    def __init__(self, centre, *, side: float = 16.0, y_range=None, r_max: float = 8.0,
                 bin_width: float = 0.25, component: int = 0, subtract: str = "field",
                 mean_field: MeanField | None = None, cell: float = 1.0, blocks: int = 10,
                 velocity: str = "stored", start: float = -np.inf, stop: float = np.inf):
        p = Params(type(self).__name__)
        p.point("centre", centre)
        p.positive("side", side)
        p.span("y_range", y_range, open_ends=True)
        p.positive("r_max", r_max)
        p.positive("bin_width", bin_width)
        p.bins("r_max", r_max, r_max, bin_width, f"of bin_width {show(bin_width)}")
        component = p.lateral_axis("component", component)
        p.choice("subtract", subtract, ("field", "region", "none"))
        if subtract == "field" and mean_field is None:
            p.positive("cell", cell)
        if mean_field is not None and not isinstance(mean_field, MeanField):
            p.add("mean_field", f"must be a MeanField (got {type(mean_field).__name__})")
        blocks = p.blocks(blocks)
        p.choice("velocity", velocity, ("stored", "displacement"))
        super().__init__(start=start, stop=stop, params=p)
        p.done()
        self.velocity = velocity
        # Displacements between frames even where velocities are stored (base.compute_all).
        self.from_displacements = velocity == "displacement"
        self.centre = (float(centre[0]), float(centre[1]))
        self.side, self.y_range, self.component = float(side), y_range, int(component)
        self.subtract, self.mean_field, self.cell, self.blocks = subtract, mean_field, cell, blocks
        self.edges = centred_edges(r_max, bin_width)
        self.r = bin_centres(self.edges)

    def compute(self, trajectory, progress: bool = False):
        if self.subtract == "field" and self.mean_field is None:
            if iter(trajectory) is trajectory:
                # The mean field's pass would use up a one-shot iterator, and C(r) would then
                # see no frame and report "no velocity sample".
                raise ParameterError(f"{type(self).__name__}: subtract='field' without a mean_field reads "
                                     "the trajectory twice: pass a sequence of frames (a list, "
                                     "open_trajectory(...)) or a computed mean_field, not a one-shot iterator")
            self.mean_field = MeanField(cell=self.cell, velocity=self.velocity, start=self.start, stop=self.stop)
            compute_all([self.mean_field], trajectory, progress=progress, desc="mean field")
        compute_all([self], trajectory, progress=progress, desc=self.label)
        return self

    def _reset(self):
        if self.subtract == "field" and self.mean_field is None:
            raise ValueError("velocity correlation: subtract='field' needs a computed mean_field "
                             "when run with compute_all")
        if self.subtract == "field" and not hasattr(self.mean_field, "velocity"):
            # (an uncomputed one has no cells to interpolate: AttributeError on the first sample)
            raise ParameterError(f"{type(self).__name__}: mean_field has not been computed: "
                                 "call its compute(trajectory) first")
        self._acc = Blocks(self.blocks)
        self._var = Blocks(self.blocks)
        self.n_samples = 0

    def region_mask(self, positions: np.ndarray) -> np.ndarray:
        h = 0.5 * self.side
        m = (np.abs(positions[:, 0] - self.centre[0]) < h) & (np.abs(positions[:, -1] - self.centre[1]) < h)
        if self.y_range is not None and positions.shape[1] == 3:
            m &= (positions[:, 1] > self.y_range[0]) & (positions[:, 1] < self.y_range[1])
        return m

    def _samples(self, positions, velocities, snap):
        if self.n_samples == 0:
            self._check_dimension(positions.shape[1])
        self._dimension = positions.shape[1]
        sel = self.region_mask(positions)
        p, u = positions[sel], velocities[sel, self.component]
        if self.subtract == "field" and len(p):
            u = u - self.mean_field.at(p)[:, self.component]
        ok = ~np.isnan(u)
        p, u = p[ok], u[ok]
        if self.subtract == "region" and len(u):
            u = u - u.mean()
        sums, counts = pair_sums(p, u, self.edges)
        self._var.add(np.array([np.sum(u * u)]), np.array([float(len(u))]))
        self._acc.add(sums, counts)
        self.n_samples += 1

    def _check_dimension(self, dim: int) -> None:
        """What the constructor cannot know: a 2D trajectory has no y, so ``component=1`` would
        take the vertical velocity; a mean field of another dimension would be read at the
        wrong coordinates."""
        p = Params(type(self).__name__)
        p.add("component", horizontal(self.component, dim))
        mf = self.mean_field
        if self.subtract == "field" and mf is not None and len(mf.shape) != dim:
            p.add("mean_field", f"is {len(mf.shape)}D, the trajectory {dim}D")
        p.done()

    def _finish(self):
        if self.n_samples == 0:
            raise ValueError("velocity correlation: no velocity sample in the time window "
                             "(needs stored velocities or two frames)")
        sums, counts = self._acc.total()
        self.pairs = counts
        self.r_mean = ratio(sums[2], counts)
        self.C = ratio(sums[0], sums[1])
        bs, _ = self._acc.grouped()
        self._block_sums = bs
        self.C_err = block_error(ratio(bs[:, 0], bs[:, 1]))
        vs, vn = self._var.total()
        self.variance = float(ratio(vs, vn)[0])
        bvs, bvn = self._var.grouped()
        self.variance_err = float(block_error(ratio(bvs, bvn))[0])
        self.n_particles = float(vn[0]) / self.n_samples

    def fit_spot_radius(self, dimension: int | None = None, r_min: float = 1.0,
                        amplitude: bool = True) -> "SpotFit":
        """The spot model's C(r) of docs/physics.md §3.6 fitted to the measurement, by weighted least
        squares over the bins with ``r >= r_min`` and a finite error: ``C(r) = A C_spot(r; R_s)``.

        The amplitude is free by default: DEM's instantaneous correlation is ~0.3 at contact (the
        particles' uncorrelated rattling adds to <u²>, not to <u(0) u(r)>) and decays over 5–7 d,
        so forcing ``C(0) = 1`` (``amplitude=False``, then ``A = 1``) makes the fitted radius an
        artefact of the contact value. Returns a :class:`SpotFit` ``(radius, radius_err,
        amplitude, amplitude_err)`` with jackknife errors over the blocks (each fit leaves one
        block out; the bins are correlated, so the fit's own covariance would understate the
        errors); NaNs when there is too little data or the fit sits at a bound."""
        if dimension not in (None, 2, 3):
            raise ParameterError(f"fit_spot_radius: dimension must be 2 or 3 (got {dimension!r})")
        dim = dimension or getattr(self, "_dimension", 3)
        cache = self.__dict__.setdefault("_fits", {})
        key = (dim, r_min, amplitude)
        if key in cache:
            return cache[key]
        ok = np.isfinite(self.C) & np.isfinite(self.C_err) & (self.C_err > 0) & (self.r >= r_min)
        nan = SpotFit(np.nan, np.nan, np.nan, np.nan)
        if ok.sum() < 3:
            return nan
        best = _fit_spot(self.r[ok], self.C[ok], self.C_err[ok], dim, amplitude)
        total = self._block_sums.sum(axis=0)
        loo = np.array([_fit_spot(self.r[ok], ratio((total - b)[0], (total - b)[1])[ok], self.C_err[ok], dim, amplitude)
                        for b in self._block_sums if b[1].any()]).reshape(-1, 2)  # (an empty block leaves nothing out)
        loo = loo[np.all(np.isfinite(loo), axis=1)]
        n = len(loo)
        err = np.sqrt((n - 1) / n * np.sum((loo - loo.mean(axis=0)) ** 2, axis=0)) if n >= 2 else np.full(2, np.nan)
        if not np.all(np.isfinite(best)):
            return cache.setdefault(key, nan)
        fit = SpotFit(float(best[0]), float(err[0]), float(best[1]), float(err[1]) if amplitude else 0.0)
        cache[key] = fit
        return fit


class SpotFit(NamedTuple):
    """``C(r) = amplitude * C_spot(r; radius)`` fitted to a measured C(r), with standard errors."""

    radius: float
    radius_err: float
    amplitude: float
    amplitude_err: float


#: Bounds of the fitted spot radius (d) and amplitude: a fit at a bound means "no spot-like
#: correlation" (e.g. uncorrelated motion) and gives NaN.
RADIUS_BOUNDS = (0.05, 100.0)
AMPLITUDE_BOUNDS = (1e-3, 10.0)


def _fit_spot(r, c, sigma, dim, amplitude: bool) -> np.ndarray:
    """``[R, A]`` of the least-squares fit (``A = 1`` held fixed unless ``amplitude``)."""
    from scipy.optimize import curve_fit

    from siloflow.theory import spot_correlation

    good = np.isfinite(c)
    nan = np.full(2, np.nan)
    if good.sum() < 3:
        return nan
    (rlo, rhi), (alo, ahi) = RADIUS_BOUNDS, AMPLITUDE_BOUNDS
    r, c, sigma = r[good], c[good], sigma[good]
    try:
        if amplitude:
            # Start A from the first bin at the trial radius, so the search begins near the data.
            a0 = float(np.clip(c[0] / max(float(spot_correlation(r[0], 2.5, dim)), 1e-3), 2 * alo, 0.5 * ahi))
            popt, _ = curve_fit(lambda x, R, A: A * spot_correlation(x, R, dim), r, c, p0=[2.5, a0],
                                sigma=sigma, bounds=([rlo, alo], [rhi, ahi]))
            R, A = float(popt[0]), float(popt[1])
        else:
            popt, _ = curve_fit(lambda x, R: spot_correlation(x, R, dim), r, c, p0=[2.5],
                                sigma=sigma, bounds=(rlo, rhi))
            R, A = float(popt[0]), 1.0
    except (RuntimeError, ValueError):
        return nan
    inside = 1.01 * rlo < R < 0.99 * rhi and (not amplitude or 1.01 * alo < A < 0.99 * ahi)
    return np.array([R, A]) if inside else nan


# --- Test squares that fit the silo, and one fit for several of them (Fig. 2-7, 2-8) ----------

#: The smallest test square worth a C(r): 4 d holds a few dozen particles a sample, pairs out to
#: 5.7 d (the contact shell and the decay over the first few d).
MIN_SIDE = 4.0


class TestSquares(NamedTuple):
    """Test squares fitted to a container: their centres ``[(x, z), ...]``, common ``side`` (d),
    the indices of the centres asked for that they stand for (``kept``, in order), and ``notes``
    (what was changed, and why; empty when nothing was)."""

    centres: list
    side: float
    kept: tuple
    notes: list
    __test__ = False       # (not a pytest class)


def _place(centres, side, x_range, z_range):
    """The squares of side ``side`` at ``centres``, each moved inside the container and, where it
    overlaps one placed before it, moved off along the axis on which they are farther apart;
    None when one still overlaps (or the container is smaller than the square)."""
    (x0, x1), (z0, z1) = x_range, z_range
    h = 0.5 * side
    if x1 - x0 < side - 1e-9 or z1 - z0 < side - 1e-9:
        return None
    placed = []
    for cx, cz in centres:
        cx, cz = float(np.clip(cx, x0 + h, x1 - h)), float(np.clip(cz, z0 + h, z1 - h))
        for px, pz in placed:
            dx, dz = cx - px, cz - pz
            if max(abs(dx), abs(dz)) >= side - 1e-9:
                continue
            if abs(dx) >= abs(dz):
                # away from the other square; a tie (one above the other's centre) towards the roomier side
                sign = np.sign(dx) if dx != 0 else (1.0 if x1 - px >= px - x0 else -1.0)
                cx = float(np.clip(px + sign * side, x0 + h, x1 - h))
            else:
                sign = np.sign(dz) if dz != 0 else (1.0 if z1 - pz >= pz - z0 else -1.0)
                cz = float(np.clip(pz + sign * side, z0 + h, z1 - h))
        if any(max(abs(cx - px), abs(cz - pz)) < side - 1e-9 for px, pz in placed):
            return None
        placed.append((round(cx, 3), round(cz, 3)))
    return placed


def overlap_share(a, side_a: float, b, side_b: float, within=None) -> float:
    """The share of the smaller of two test squares (centres ``a``, ``b`` in (x, z)) that the
    other covers too; with ``within`` (``(x_range, z_range)``: the container), of what each covers
    of it, which is what a correlation sees of a square that sticks out. 0 for a square that
    covers nothing."""
    def square(c, side):
        h = 0.5 * side
        sq = [(c[0] - h, c[0] + h), (c[1] - h, c[1] + h)]
        return sq if within is None else [(max(lo, w[0]), min(hi, w[1])) for (lo, hi), w in zip(sq, within)]

    def area(sq):
        return max(0.0, sq[0][1] - sq[0][0]) * max(0.0, sq[1][1] - sq[1][0])

    sa, sb = square(a, side_a), square(b, side_b)
    smaller = min(area(sa), area(sb))
    both = [(max(p[0], q[0]), min(p[1], q[1])) for p, q in zip(sa, sb)]
    return area(both) / smaller if smaller > 0 else 0.0


def shared_squares(centres, side: float, x_range, z_range) -> list[tuple[int, int, float]]:
    """Pairs of test squares ``(i, j, fraction)`` that share more than half of what the smaller
    covers of the container ``x_range`` x ``z_range``: their C(r) repeat one another."""
    out = []
    for i, a in enumerate(centres):
        for j in range(i + 1, len(centres)):
            f = overlap_share(a, side, centres[j], side, within=(x_range, z_range))
            if f > 0.5:
                out.append((i, j, f))
    return out


def fit_test_squares(centres, side: float, x_range, z_range, *, min_side: float = MIN_SIDE,
                     step: float = 0.5) -> TestSquares:
    """Test squares for C(r) that fit the silo: inside the container ``x_range`` x ``z_range``
    (the width and the fill), one common side, and no two overlapping, so that distinct
    regions hold distinct particles (the chapter's 16 d squares in a narrow silo each covered
    most of it, and the "three regions" repeated one C(r)).

    The side is the largest multiple of ``step`` up to ``side`` at which every square fits, each
    moved inside the walls and the fill where it sticks out and off a square it overlaps
    (:func:`_place`). If no side of at least ``min_side`` fits them all, the fewest squares are
    left out (those asked for last first) for the largest side that then fits. A container
    narrower or shallower than ``min_side`` holds no such square: one square as large as the
    container at the first centre, with a note saying so."""
    asked = [(float(c[0]), float(c[1])) for c in centres]
    side = float(side)
    notes = []
    if not asked:
        return TestSquares([], side, (), notes)
    (x0, x1), (z0, z1) = (tuple(map(float, x_range)), tuple(map(float, z_range)))
    room = min(x1 - x0, z1 - z0)
    if room < min_side:
        s = max(min(side, room), 0.0)
        c = _place([asked[0]], s, (x0, x1), (z0, z1)) or [asked[0]]
        notes.append(f"the silo ({x1 - x0:.3g} d wide, filled to {z1 - z0:.3g} d) is too small for even one test "
                     f"square of {min_side:g} d: one square of {s:.3g} d at ({c[0][0]:g}, {c[0][1]:g}) instead of "
                     f"{len(asked)}; its C(r) reaches only ~{s:.2g} d")
        return TestSquares(c, s, (0,), notes)
    sides = [side] + list(np.arange(np.floor(side / step) * step, min_side - 1e-9, -step))
    sides = [s for s in dict.fromkeys(round(float(s), 9) for s in sides) if s >= min_side - 1e-9] or [min_side]
    from itertools import combinations
    best = None
    for k in range(len(asked), 0, -1):
        for keep in combinations(range(len(asked)), k):     # earlier squares first
            for s in sides:
                if best is not None and s <= best[1]:
                    break
                placed = _place([asked[i] for i in keep], s, (x0, x1), (z0, z1))
                if placed is not None:
                    best = (keep, s, placed)
                    break
        if best is not None:
            break
    if best is None:     # (min_side fits the container, so one square always fits)
        best = ((0,), min_side, _place([asked[0]], min_side, (x0, x1), (z0, z1)))
    keep, s, placed = best
    if s < side:
        notes.append(f"test squares of {s:g} d, not {side:g} d: {side:g} d squares do not fit "
                     f"{'side by side ' if len(keep) > 1 else ''}in this silo ({x1 - x0:.3g} d wide, "
                     f"filled to {z1 - z0:.3g} d) without sharing particles")
    left = [i for i in range(len(asked)) if i not in keep]
    if left:
        what = ", ".join(f"({asked[i][0]:g}, {asked[i][1]:g})" for i in left)
        notes.append(f"left out the test square{'s' * (len(left) > 1)} at {what}: no {min_side:g} d square fits there "
                     f"beside the others without sharing their particles")
    for i, c in zip(keep, placed):
        if max(abs(c[0] - asked[i][0]), abs(c[1] - asked[i][1])) > 1e-6:
            notes.append(f"the test square at ({asked[i][0]:g}, {asked[i][1]:g}) moved to ({c[0]:g}, {c[1]:g}): "
                         f"inside the container and clear of the others")
    return TestSquares(placed, s, tuple(keep), notes)


def shared_fraction(a: "VelocityCorrelation", b: "VelocityCorrelation") -> float:
    """The share of the smaller of two test squares that the other covers too, in (x, z); 0 when
    their y slices (3D) do not meet."""
    ya, yb = a.y_range, b.y_range
    if ya is not None and yb is not None and not max(ya[0], yb[0]) < min(ya[1], yb[1]):
        return 0.0
    return overlap_share(a.centre, a.side, b.centre, b.side)


def squares_overlap(a: "VelocityCorrelation", b: "VelocityCorrelation") -> bool:
    """Whether two test regions can share particles (their squares and y slices overlap)."""
    return shared_fraction(a, b) > 1e-9


#: Squares sharing more than this share of the smaller one repeat one C(r): one of them is left
#: out of a combined fit (as ``siloflow analyze`` notes them: report.analyze.shared_squares).
SHARED_LIMIT = 0.5


#: A region's fit this many standard errors from the others' combined fit is an outlier.
OUTLIER_SIGMAS = 4.0


class CombinedFit(NamedTuple):
    """One fit of ``A C_spot(r; R_s)`` for several test regions (:func:`combined_spot_fit`):
    the fit and its errors, the combined C(r) it was fitted to (``r``, ``C``, ``C_err``), the
    indices of the regions ``used``, and ``left_out``: {index: why}."""

    radius: float
    radius_err: float
    amplitude: float
    amplitude_err: float
    r: np.ndarray
    C: np.ndarray
    C_err: np.ndarray
    used: tuple
    left_out: dict


def _weighted_c(cs, errs):
    """Per bin, the inverse-variance weighted mean of the regions' C(r) and its error (NaN where
    no region has a finite value with a positive error)."""
    cs, errs = np.asarray(cs, dtype=np.float64), np.asarray(errs, dtype=np.float64)
    ok = np.isfinite(cs) & np.isfinite(errs) & (errs > 0)
    w = np.where(ok, 1.0 / np.where(ok, errs, 1.0) ** 2, 0.0)
    total = w.sum(axis=0)
    with np.errstate(invalid="ignore", divide="ignore"):
        c = np.where(total > 0, (w * np.where(ok, cs, 0.0)).sum(axis=0) / np.where(total > 0, total, 1.0), np.nan)
        err = np.where(total > 0, 1.0 / np.sqrt(np.where(total > 0, total, 1.0)), np.nan)
    return c, err, w


def combined_spot_fit(correlations, dimension: int | None = None, r_min: float = 1.0,
                      amplitude: bool = True, outlier_sigmas: float = OUTLIER_SIGMAS) -> CombinedFit:
    """One ``A C_spot(r; R_s)`` for several test regions' :class:`VelocityCorrelation`: a single
    weighted least-squares fit to their C(r) averaged bin by bin with inverse-variance weights
    (the plain mean of the regions' fitted R_s and A, drawn before, followed one bad fit
    wherever it went). Left out, and said so in ``left_out``: a region whose own fit failed (no
    spot-like correlation, or too few bins); one whose square shares more than half of its
    area (:data:`SHARED_LIMIT`) with a region kept before it (its C(r) is no independent
    measurement; ``siloflow analyze`` keeps its squares as asked); and, among three or more,
    a region whose own R_s or A lies more than ``outlier_sigmas`` standard errors from the fit
    of the others (the farthest first, one at a time while three remain). Errors: a jackknife over
    the blocks of samples, left out of every region at once (the regions see the same frames);
    where the regions' blocks differ, the inverse-variance combination of their fits' errors."""
    vcs = list(correlations)
    dim = dimension or getattr(vcs[0], "_dimension", 3) if vcs else (dimension or 3)
    nan = float("nan")
    left: dict = {}
    fits = {}
    for k, vc in enumerate(vcs):
        fit = vc.fit_spot_radius(dim, r_min=r_min, amplitude=amplitude)
        if not (np.isfinite(fit.radius) and np.isfinite(fit.amplitude)):
            left[k] = "its own fit failed (no spot-like correlation, or too few bins)"
            continue
        clash = next((j for j in fits if shared_fraction(vcs[j], vc) > SHARED_LIMIT), None)
        if clash is not None:
            c = vcs[clash].centre
            left[k] = (f"its square shares {100 * shared_fraction(vcs[clash], vc):.0f} % of its particles "
                       f"with the one at ({c[0]:g}, {c[1]:g})")
            continue
        fits[k] = fit
    same_bins = all(np.array_equal(vc.r, vcs[0].r) for vc in vcs)

    def fit_of(keys):
        if not keys:
            return np.full(2, nan), None
        if not same_bins:
            return _mean_of_fits([fits[k] for k in keys]), None
        c, err, _ = _weighted_c([vcs[k].C for k in keys], [vcs[k].C_err for k in keys])
        ok = np.isfinite(c) & np.isfinite(err) & (err > 0) & (vcs[0].r >= r_min)
        if ok.sum() < 3:
            return np.full(2, nan), (c, err)
        return _fit_spot(vcs[0].r[ok], c[ok], err[ok], dim, amplitude), (c, err)

    # Outliers: the region farthest from the fit of the others, while three or more remain.
    used = list(fits)
    while len(used) >= 3:
        worst, worst_z = None, outlier_sigmas
        for k in used:
            others = [j for j in used if j != k]
            best, _ = fit_of(others)
            err_others = _error_of(vcs, others, fits, dim, r_min, amplitude, same_bins)
            mine = np.array([fits[k].radius, fits[k].amplitude])
            mine_err = np.array([fits[k].radius_err, fits[k].amplitude_err if amplitude else 0.0])
            with np.errstate(invalid="ignore", divide="ignore"):
                z = np.abs(mine - best) / np.sqrt(mine_err ** 2 + err_others ** 2)
            z = z[np.isfinite(z)]
            if len(z) and z.max() > worst_z:
                worst, worst_z = k, float(z.max())
        if worst is None:
            break
        used.remove(worst)
        f = fits[worst]
        left[worst] = (f"an outlier: its own fit (R_s = {f.radius:.3g} d, A = {f.amplitude:.3g}) lies "
                       f"{worst_z:.1f} standard errors from the others'")
    best, data = fit_of(used)
    err = _error_of(vcs, used, fits, dim, r_min, amplitude, same_bins)
    r = vcs[0].r if vcs else np.zeros(0)
    c, c_err = data if data is not None else (np.full(len(r), nan), np.full(len(r), nan))
    if not np.all(np.isfinite(best)):
        best, err = np.full(2, nan), np.full(2, nan)
    return CombinedFit(float(best[0]), float(err[0]), float(best[1]), float(err[1]) if amplitude else 0.0,
                       r, c, c_err, tuple(used), {k: left[k] for k in sorted(left)})


def _mean_of_fits(fits) -> np.ndarray:
    """Inverse-variance weighted mean of fits' ``[R, A]`` (a plain mean where errors are unknown)."""
    vals = np.array([[f.radius, f.amplitude] for f in fits])
    errs = np.array([[f.radius_err, f.amplitude_err] for f in fits])
    ok = np.isfinite(errs) & (errs > 0)
    out = np.empty(2)
    for j in range(2):
        if ok[:, j].all():
            w = 1.0 / errs[:, j] ** 2
            out[j] = np.sum(w * vals[:, j]) / w.sum()
        else:
            out[j] = np.mean(vals[:, j])
    return out


def _error_of(vcs, keys, fits, dim, r_min, amplitude, same_bins) -> np.ndarray:
    """Standard errors of the combined fit of the regions ``keys``: a jackknife over the blocks
    of samples (left out of every region at once), else the fits' inverse-variance combination."""
    nan = np.full(2, np.nan)
    if not keys:
        return nan
    blocks = [getattr(vcs[k], "_block_sums", None) for k in keys]
    if same_bins and all(b is not None for b in blocks) and len({len(b) for b in blocks}) == 1 and len(blocks[0]) >= 2:
        totals = [b.sum(axis=0) for b in blocks]
        errs = [vcs[k].C_err for k in keys]
        r = vcs[keys[0]].r
        loo = []
        for i in range(len(blocks[0])):
            if not any(b[i][1].any() for b in blocks):
                continue            # an empty block leaves nothing out
            cs = [ratio((t - b[i])[0], (t - b[i])[1]) for t, b in zip(totals, blocks)]
            c, err, _ = _weighted_c(cs, errs)
            ok = np.isfinite(c) & np.isfinite(err) & (err > 0) & (r >= r_min)
            if ok.sum() >= 3:
                loo.append(_fit_spot(r[ok], c[ok], err[ok], dim, amplitude))
        loo = np.array(loo).reshape(-1, 2)
        loo = loo[np.all(np.isfinite(loo), axis=1)]
        n = len(loo)
        if n >= 2:
            return np.sqrt((n - 1) / n * np.sum((loo - loo.mean(axis=0)) ** 2, axis=0))
        return nan
    e = np.array([[fits[k].radius_err, fits[k].amplitude_err] for k in keys])
    with np.errstate(divide="ignore"):
        return 1.0 / np.sqrt(np.sum(1.0 / e ** 2, axis=0))
