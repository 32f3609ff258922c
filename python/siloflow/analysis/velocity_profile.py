"""Velocity profiles (docs/measurements.md §5.1): mean downward velocity against x in horizontal slabs.

Works on any model's trajectory. Where frames carry velocities (DEM) they are averaged
directly; otherwise (void, spot) a particle's velocity over a frame interval is its
displacement divided by the interval, binned at its position at the start of the interval.
Uncertainties come from splitting the frame intervals into consecutive blocks.

A void run's profiles widen as ``var = 2 b z + c`` with the lattice's b (docs/physics.md §2):

    >>> import numpy as np
    >>> from siloflow import theory
    >>> from siloflow.analysis import VelocityProfile
    >>> from siloflow.models import build_model
    >>> from siloflow.run import frames
    >>> from siloflow.scenario import load_scenario
    >>> traj = list(frames(build_model(load_scenario("void-quick")), np.arange(0.0, 21.0)))
    >>> vp = VelocityProfile(heights=[5.0, 20.0]).compute(traj)
    >>> growth = vp.variance[1] - vp.variance[0]            # 2 b (20 - 5) = 4.33 d² in theory
    >>> bool(abs(growth - 2 * theory.lattice_b() * 15) < 3 * np.hypot(*vp.variance_err))
    True
"""

from __future__ import annotations

from typing import Iterable

import numpy as np

from siloflow.analysis.base import FrameAnalysis
from siloflow.analysis.blocking import Blocks, block_error
from siloflow.analysis.checks import Params, show


class VelocityProfile(FrameAnalysis):
    """Downward velocity profile ``v(x)`` at chosen heights.

    Args:
        heights: slab centres z in d.
        thickness: slab thickness in d (particles with ``|z - height| < thickness/2``).
        bin_width: width of the x bins in d.
        x_range: ``(lo, hi)`` of the bins; default the trajectory's box.
        y_range: 3D only: keep particles with ``lo < y < hi`` (a slice); default all.
        blocks: number of consecutive blocks of intervals used for error bars.
        start, stop: only use frames with ``start <= time <= stop``.

    After :meth:`compute`: ``x`` (bin centres), ``v_down[height, bin]`` and ``v_down_err`` in
    d/tau, ``counts`` (samples per bin), and per height the profile's centre ``mean_x``, its
    ``variance`` (second moment of v about its centre) and ``variance_err``; NaN at heights where
    the flux through the slab is not clearly downward (``flowing`` False: within three block
    errors of zero, or a variance that is not positive).
    """

    label = "velocity profile"
    wants_samples = True

    def __init__(self, heights: Iterable[float], *, thickness: float = 1.0, bin_width: float = 1.0,
                 x_range: tuple[float, float] | None = None, y_range: tuple[float, float] | None = None,
                 blocks: int = 10, start: float = -np.inf, stop: float = np.inf):
        p = Params(type(self).__name__)
        if not isinstance(heights, (str, bytes)) and not hasattr(heights, "__len__") and hasattr(heights, "__iter__"):
            heights = list(heights)                     # a generator
        p.finite_numbers("heights", heights)
        p.positive("thickness", thickness)
        p.positive("bin_width", bin_width)
        p.span("x_range", x_range)
        p.span("y_range", y_range, open_ends=True)
        if x_range is not None and not p.problems:
            p.bins("bin_width", bin_width, x_range[1] - x_range[0], bin_width, f"over x_range {show(x_range)}")
        blocks = p.blocks(blocks)
        super().__init__(start=start, stop=stop, params=p)
        p.done()
        self.heights = np.atleast_1d(np.asarray(heights, dtype=np.float64))
        self.thickness, self.bin_width, self.x_range, self.y_range = thickness, bin_width, x_range, y_range
        # compute() sets bin_width to the width the box allows; the edges of a later compute()
        # (another trajectory) start again from the width asked for
        self._asked_bin_width = bin_width
        self.blocks = blocks

    def _edges(self, box: np.ndarray) -> np.ndarray:
        lo, hi = self.x_range if self.x_range is not None else (box[0, 0], box[0, 1])
        asked = self._asked_bin_width
        p = Params(type(self).__name__)
        if self.x_range is None:
            p.add("x_range", None if np.isfinite(lo) and np.isfinite(hi) else
                  f"must be given: the trajectory's box has no finite x extent (got {show((lo, hi))})")
            if not p.problems:
                p.bins("bin_width", asked, float(hi - lo), asked,
                       f"over the box's x extent {show((float(lo), float(hi)))}")
        p.done()
        n = max(1, int(round((hi - lo) / asked)))
        return np.linspace(lo, hi, n + 1)

    def _accumulate(self, pos: np.ndarray, v_down: np.ndarray):
        """Sums of v and counts per (height, bin) for one sample of particles."""
        nb = len(self.edges) - 1
        sums = np.zeros((len(self.heights), nb))
        counts = np.zeros((len(self.heights), nb))
        z = pos[:, -1]
        for k, h in enumerate(self.heights):
            sel = np.abs(z - h) < 0.5 * self.thickness
            if self.y_range is not None and pos.shape[1] == 3:
                sel &= (pos[:, 1] > self.y_range[0]) & (pos[:, 1] < self.y_range[1])
            ix = np.floor((pos[sel, 0] - self.edges[0]) / self.bin_width).astype(np.int64)
            inside = (ix >= 0) & (ix < nb)
            sums[k] = np.bincount(ix[inside], weights=v_down[sel][inside], minlength=nb)
            counts[k] = np.bincount(ix[inside], minlength=nb)
        return sums, counts

    def _reset(self):
        self._acc = Blocks(self.blocks)
        self._started = False

    def _samples(self, positions, velocities, snap):
        if not self._started:
            self.edges = self._edges(snap.box)
            self.bin_width = self.edges[1] - self.edges[0]
            self._started = True
        self._acc.add(*self._accumulate(positions, -velocities[:, -1]))

    def _finish(self):
        acc = self._acc
        if acc.n_samples == 0:
            raise ValueError("velocity profile: the trajectory has no frame interval in the time window")
        self.x = 0.5 * (self.edges[1:] + self.edges[:-1])
        self.n_samples = acc.n_samples
        sums, self.counts = acc.total()
        self.v_down = _ratio(sums, self.counts)
        block_sums, block_counts = acc.grouped()
        block_v = _ratio(block_sums, block_counts)
        self.mean_x, self.variance = self._moments(self.v_down)
        bm, bv = map(np.array, zip(*(self._moments(v) for v in block_v)))
        self.v_down_err = block_error(block_v)
        self.mean_x_err = block_error(bm)
        self.variance_err = block_error(bv)
        # A profile's moments need a downward flow: where the flux through the slab is not
        # clearly positive (a bed at rest), its noise gave centres anywhere and negative variances.
        flux = self.v_down.sum(axis=1)
        flux_err = np.asarray(block_error(np.sum(block_v, axis=2)), dtype=np.float64)
        still = ~(flux > 3.0 * np.where(np.isfinite(flux_err), flux_err, 0.0)) | ~(self.variance > 0)
        for name in ("mean_x", "mean_x_err", "variance", "variance_err"):
            getattr(self, name)[still] = np.nan
        # each block's variances (blocks x heights): a fit across heights per block gives an
        # error that knows the heights' fluctuations are correlated (one flow feeds them all)
        self.block_variance = np.where(still, np.nan, bv)
        self.flowing = ~still

    def _moments(self, v: np.ndarray):
        w = v.sum(axis=1)
        with np.errstate(invalid="ignore", divide="ignore"):
            mean = (v * self.x).sum(axis=1) / w
            var = (v * (self.x - mean[:, None]) ** 2).sum(axis=1) / w
        return mean, var


def _ratio(sums: np.ndarray, counts: np.ndarray) -> np.ndarray:
    """Mean per bin; 0 where a bin saw no particle."""
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(counts > 0, sums / np.maximum(counts, 1), 0.0)
