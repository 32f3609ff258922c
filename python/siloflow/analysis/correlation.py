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
radius and amplitude of ``A C_spot(r; R_s)`` for r >= 1 d, with errors).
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
        mean_field: a computed :class:`MeanField` to subtract.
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
            self.mean_field = MeanField(cell=self.cell, start=self.start, stop=self.stop)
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
