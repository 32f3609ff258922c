"""The mean velocity field (docs/measurements.md §5.2) on a grid of cubic cells, folded by the container's
mirror symmetries, and evaluated anywhere by trilinear (2D: bilinear) interpolation.

Velocity samples are stored velocities (DEM) or displacements over a frame interval divided by
its length, at the start of the interval (void, spot): see :mod:`siloflow.analysis.base`.
Folding: the container is symmetric under x -> -x (and y -> -y in 3D) about its centre line, so
each sample also counts, mirrored, in the mirror cell with the matching velocity component
negated: four times the data in 3D, twice in 2D.

    >>> import numpy as np
    >>> from siloflow.models import build_model
    >>> from siloflow.run import frames
    >>> from siloflow.scenario import load_scenario
    >>> traj = list(frames(build_model(load_scenario("void-quick")), np.arange(0.0, 21.0)))
    >>> mf = MeanField(cell=1.0).compute(traj)
    >>> mf.velocity.shape                                  # (nx, nz, dim) cells of the 30 x 40 d silo
    (30, 40, 2)
    >>> vx, vz = mf.at(np.array([[0.0, 5.0]]))[0]           # d/tau, interpolated: down, on the axis
    >>> bool(vz < 0 and abs(vx) < 1e-12)
    True

Public API: ``MeanField(cell=1.0, mirror=True, box=None, start=-inf, stop=inf)``; after
``compute(trajectory)``: ``edges`` (per axis), ``centres`` (per axis), ``velocity``
``(*shape, dim)``, ``velocity_err`` (standard error per cell, treating samples as independent),
``counts`` (samples per cell, after folding), ``n_samples``, and ``at(positions)``.
"""

from __future__ import annotations

import numpy as np

from siloflow.analysis.base import FrameAnalysis, ratio
from siloflow.analysis.checks import ParameterError, Params, show, too_large, whole


class MeanField(FrameAnalysis):
    """Mean velocity per cell of side ``cell`` (d).

    Args:
        cell: cell side in d.
        mirror: fold by the mirror symmetries: True for every horizontal axis, False for none,
            or a tuple of axis indices (0 = x, 1 = y in 3D). Mirror planes pass through the
            centre of the box (x = 0 for siloflow containers).
        box: ``(dim, 2)`` bounds to grid; default the first frame's box.
        velocity: ``"stored"`` averages a frame's stored velocities where it has them (DEM's
            instantaneous ones); ``"displacement"`` the displacements between consecutive frames
            over the interval (the mean that :class:`VelocityCorrelation` with
            ``velocity="displacement"`` must subtract: in a converging flow the two differ).
            Void and spot frames carry no velocities: both are their displacements.
        start, stop: only frames with ``start <= time <= stop``.
    """

    label = "mean field"
    wants_samples = True

    def __init__(self, *, cell: float = 1.0, mirror=True, box=None, velocity: str = "stored",
                 start: float = -np.inf, stop: float = np.inf):
        p = Params(type(self).__name__)
        p.positive("cell", cell)
        p.choice("velocity", velocity, ("stored", "displacement"))
        if not (mirror is None or isinstance(mirror, (bool, np.bool_))):
            try:
                axes = list(mirror)
            except TypeError:
                axes = None
            if axes is None or any(whole(a, 0) or a > 1 for a in axes):
                p.add("mirror", "must be True, False or a tuple of horizontal axes (0 = x, 1 = y) "
                      f"(got {show(mirror)})")
        if box is not None:
            try:
                b = np.asarray(box, dtype=np.float64)
            except (TypeError, ValueError):
                b = None
            if b is None or b.ndim != 2 or b.shape[1] != 2 or b.shape[0] not in (2, 3) \
                    or not (np.isfinite(b).all() and (b[:, 0] < b[:, 1]).all()):
                p.add("box", f"must be (dim, 2) finite bounds [[lo, hi], ...] with lo < hi (got {show(box)})")
            elif not p.problems:
                p.add("cell", _grid_problem(float(cell), b))
        super().__init__(start=start, stop=stop, params=p)
        p.done()
        self.cell, self.mirror, self.box = float(cell), mirror, None if box is None else np.asarray(box, float)
        self.velocity_kind = velocity   # (its result, the field, is `velocity`)
        self.from_displacements = velocity == "displacement"

    def _mirror_axes(self, dim: int) -> tuple[int, ...]:
        if self.mirror is True:
            return tuple(range(dim - 1))
        if not self.mirror:
            return ()
        return tuple(int(a) for a in self.mirror)

    def _reset(self):
        self.edges = None
        self.n_samples = 0

    def _setup(self, box: np.ndarray, dim: int):
        box = np.asarray(box, float) if self.box is None else self.box
        problem = _grid_problem(self.cell, box)
        if problem:
            raise ParameterError(f"{type(self).__name__}: cell {problem}")
        if box.shape != (dim, 2):
            raise ParameterError(f"{type(self).__name__}: box must give [lo, hi] for each of the trajectory's "
                                 f"{dim} axes (got {box.tolist()})")
        self.axes = self._mirror_axes(dim)
        if any(a >= dim - 1 for a in self.axes):   # the last axis is the vertical: no mirror there
            raise ParameterError(f"{type(self).__name__}: mirror axis {max(self.axes)} is not a horizontal axis of a "
                                 f"{dim}D trajectory (horizontal: {', '.join(map(str, range(dim - 1)))})")
        edges = []
        for k in range(dim):
            lo, hi = box[k]
            if k in self.axes:  # symmetric about the centre, so mirror cell = n - 1 - i
                c, half = 0.5 * (lo + hi), 0.5 * (hi - lo)
                n = max(1, int(np.ceil(2 * half / self.cell - 1e-9)))
                edges.append(c + self.cell * (np.arange(n + 1) - 0.5 * n))
            else:
                n = max(1, int(np.ceil((hi - lo) / self.cell - 1e-9)))
                edges.append(lo + self.cell * np.arange(n + 1))
        self.edges = edges
        self.shape = tuple(len(e) - 1 for e in edges)
        size = int(np.prod(self.shape))
        self._sum = np.zeros((dim, size))
        self._sq = np.zeros((dim, size))
        self._count = np.zeros(size)

    def _samples(self, positions, velocities, snap):
        if self.edges is None:
            self._setup(snap.box, positions.shape[1])
        idx = np.empty((positions.shape[1], len(positions)), dtype=np.int64)
        ok = np.ones(len(positions), dtype=bool)
        for k, e in enumerate(self.edges):
            i = np.floor((positions[:, k] - e[0]) / self.cell).astype(np.int64)
            ok &= (i >= 0) & (i < len(e) - 1)
            idx[k] = i
        ok &= ~np.isnan(velocities).any(axis=1)
        flat = np.ravel_multi_index(tuple(idx[:, ok]), self.shape)
        size = self._count.size
        self._count += np.bincount(flat, minlength=size)
        for c in range(positions.shape[1]):
            v = velocities[ok, c]
            self._sum[c] += np.bincount(flat, weights=v, minlength=size)
            self._sq[c] += np.bincount(flat, weights=v * v, minlength=size)
        self.n_samples += 1

    def _finish(self):
        if self.edges is None:
            raise ValueError("mean field: no velocity sample in the time window "
                             "(needs stored velocities or two frames)")
        dim = len(self.shape)
        s = self._sum.reshape((dim,) + self.shape).copy()
        q = self._sq.reshape((dim,) + self.shape).copy()
        n = self._count.reshape(self.shape).copy()
        for ax in self.axes:
            # Mirror image: flip the cells along ax; the ax component changes sign.
            sign = np.ones(dim)[:, None]
            sign[ax] = -1.0
            s = s + np.flip(s, axis=ax + 1) * sign.reshape((dim,) + (1,) * dim)
            q = q + np.flip(q, axis=ax + 1)
            n = n + np.flip(n, axis=ax)
        self.counts = n
        mean = ratio(s, n[None])
        var = ratio(q, n[None]) - mean ** 2
        with np.errstate(invalid="ignore"):
            err = np.sqrt(np.maximum(var, 0.0) / np.maximum(n[None] - 1, 1))
        err[:, n < 2] = np.nan
        self.velocity = np.moveaxis(mean, 0, -1)
        self.velocity_err = np.moveaxis(err, 0, -1)
        self.centres = [0.5 * (e[1:] + e[:-1]) for e in self.edges]
        self._filled = np.moveaxis(np.where(n[None] > 0, mean, 0.0), 0, -1)
        self._has = (n > 0).astype(np.float64)
        del self._sum, self._sq, self._count

    def at(self, positions: np.ndarray) -> np.ndarray:
        """Mean velocity at arbitrary points by trilinear (bilinear) interpolation between the
        centres of the 2^dim neighbouring cells; cells without samples are left out of the
        weights, points beyond the outer centres take the edge values, and a point with no
        sampled cell among its neighbours gets NaN."""
        positions = np.asarray(positions, dtype=np.float64)
        dim = len(self.shape)
        if positions.ndim != 2 or positions.shape[1] != dim:
            # (a 3-column array on a 2D field would be read as (x, y), not (x, z))
            raise ParameterError(f"MeanField.at: positions must be an (n, {dim}) array of points of this "
                                 f"{dim}D field (got shape {positions.shape})")
        base = np.empty((len(positions), dim), dtype=np.int64)
        frac = np.empty((len(positions), dim))
        for k, c in enumerate(self.centres):
            f = (positions[:, k] - c[0]) / self.cell
            f = np.clip(f, 0.0, len(c) - 1)
            i = np.minimum(np.floor(np.nan_to_num(f)).astype(np.int64), max(len(c) - 2, 0))
            base[:, k], frac[:, k] = i, f - i
        num = np.zeros((len(positions), dim))
        den = np.zeros(len(positions))
        for corner in range(2 ** dim):
            w = np.ones(len(positions))
            idx = []
            for k in range(dim):
                up = (corner >> k) & 1
                idx.append(np.minimum(base[:, k] + up, self.shape[k] - 1))
                w *= frac[:, k] if up else 1.0 - frac[:, k]
            idx = tuple(idx)
            w = w * self._has[idx]
            num += w[:, None] * self._filled[idx]
            den += w
        with np.errstate(invalid="ignore", divide="ignore"):
            out = num / den[:, None]
        out[den <= 1e-12] = np.nan
        out[np.isnan(positions).any(axis=1)] = np.nan
        return out


def _grid_problem(cell: float, box: np.ndarray) -> str | None:
    """What is wrong with a grid of ``cell`` over ``box`` (None: nothing): its sums must fit
    :data:`~siloflow.analysis.checks.MAX_SUMS_BYTES`."""
    extent = np.asarray(box, float)[:, 1] - np.asarray(box, float)[:, 0]
    cells = float(np.prod(np.maximum(1.0, np.ceil(extent / cell))))
    dim = len(extent)
    problem = too_large(cells * (2 * dim + 1) * 8.0,
                        about=f"{show(cell)} over the box {show([float(e) for e in extent])} d ({cells:.3g} cells)")
    return problem
