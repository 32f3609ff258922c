"""Neighbour persistence across an observation window (docs/measurements.md §5.5).

When a particle enters the window its *initial neighbours* are the particles whose centres lie
within ``cutoff`` (1.2 d by default) of its own. While it drops through (its track, as in
:class:`~siloflow.analysis.window.Tracks`), every frame measures the
fraction of them still within the cut-off (a neighbour that left the container counts as lost),
binned by the distance the particle has dropped since entry. ``kept`` is that fraction for the
particles that cross the window: measured at the last frame a particle was inside before it
dropped out through the floor, over the tracks that dropped at least ``min_drop`` (default 80 %
of the window's height). Choi's experiment found about 90 % over an 87 d tall window.

    >>> nb = NeighbourPersistence(window=(110.0, 190.0), x_range=(-8.5, 8.5)).compute(traj)  # doctest: +SKIP
    >>> nb.kept, nb.kept_err, nb.crossings                                                    # doctest: +SKIP
    >>> nb.dh, nb.fraction, nb.fraction_err         # the curve against distance dropped     # doctest: +SKIP

Public API: ``NeighbourPersistence(window=(z_lo, z_hi) | Window, *, x_range=None,
y_range=None, cutoff=1.2, bins=20, min_drop=None, max_neighbours=32, blocks=10, start=-inf,
stop=inf)``; after ``compute``: ``dh`` (d), ``fraction``, ``fraction_err``, ``samples``,
``kept``, ``kept_err`` (blocks of tracks by entry time), ``crossings``, ``initial_neighbours`` (mean count at entry),
``tracks``.
"""

from __future__ import annotations

import numpy as np

from siloflow.analysis.base import FrameAnalysis, ratio
from siloflow.analysis.blocking import KeyedBlocks, add_keyed, block_error
from siloflow.analysis.checks import Params
from siloflow.analysis.diffusion import as_window
from siloflow.analysis.window import Tracks, grow

#: The most neighbours a particle may keep: a 3 d shell around a sphere holds ~200.
MAX_NEIGHBOURS = 256


class NeighbourPersistence(FrameAnalysis):
    """Fraction of a particle's initial neighbours kept while it drops through a window.

    Args:
        window: ``(z_lo, z_hi)`` in d, or a :class:`~siloflow.analysis.window.Window`.
        x_range, y_range: horizontal extent (with a ``(z_lo, z_hi)`` window); None: all.
        cutoff: neighbour distance between centres, d.
        bins: bins of distance dropped over the window's height.
        min_drop: a track counts as a crossing in ``kept`` if it dropped at least this (d);
            default 0.8 of the window's height.
        max_neighbours: neighbours remembered per particle (the closest).
        blocks: consecutive blocks of frames for error bars.
        start, stop: only frames with ``start <= time <= stop``.
    """

    label = "neighbour persistence"

    def __init__(self, window, *, x_range=None, y_range=None, cutoff: float = 1.2, bins: int = 20,
                 min_drop: float | None = None, max_neighbours: int = 32, blocks: int = 10,
                 start: float = -np.inf, stop: float = np.inf):
        p = Params(type(self).__name__)
        self.window = as_window(window, x_range, y_range, p)
        p.positive("cutoff", cutoff)
        bins = p.count("bins", bins)
        if min_drop is not None:
            p.at_least_zero("min_drop", min_drop)
        max_neighbours = p.count("max_neighbours", max_neighbours)
        # each particle's k closest are kept for every frame: a million would exhaust the memory,
        # and a shell of a few diameters holds far fewer (MAX_NEIGHBOURS)
        if isinstance(max_neighbours, int) and max_neighbours > MAX_NEIGHBOURS:
            p.add("max_neighbours", f"must be at most {MAX_NEIGHBOURS} (got {max_neighbours}): a shell "
                                    f"within a few diameters holds far fewer")
        blocks = p.blocks(blocks)
        if not p.problems:
            p.sums(KeyedBlocks.nbytes(blocks, bins + 1, 1), f"bins = {bins} and blocks = {blocks}")
        super().__init__(start=start, stop=stop, params=p)
        p.done()
        self.cutoff, self.n_bins, self.k, self.blocks = float(cutoff), int(bins), int(max_neighbours), blocks
        self.min_drop = 0.8 * self.window.height if min_drop is None else float(min_drop)
        self.edges = np.linspace(0.0, self.window.height, self.n_bins + 1)

    def _reset(self):
        self._tracks = Tracks(self.window)
        self._nbr = np.full((0, self.k), -1, dtype=np.int64)   # neighbour slots per slot
        self._n0 = np.zeros(0)                                  # initial neighbour count
        self._last_frac = np.zeros(0)
        self._last_drop = np.zeros(0)
        self._curve = KeyedBlocks(self.blocks)   # kept fraction per drop bin, by track
        self._cross = KeyedBlocks(self.blocks)   # kept fraction at the end of each crossing
        self._init_sum = 0.0
        self.tracks = 0
        self.n_samples = 0

    def _frame(self, snap):
        pos, ids = snap.positions, snap.ids
        tr = self._tracks
        step = tr.update(ids, pos, snap.time)
        n = tr.ids.n
        self._nbr = grow(self._nbr, n, -1)
        self._n0 = grow(self._n0, n, 0.0)
        self._last_frac = grow(self._last_frac, n, np.nan)
        self._last_drop = grow(self._last_drop, n, np.nan)
        slots = tr.ids.slots(ids)
        self.n_samples += 1
        dim = pos.shape[1]

        # Position of every slot this frame (NaN where absent).
        where = np.full((len(tr.inside), dim), np.nan)
        where[slots] = pos

        # Crossings: tracks that dropped out through the floor this frame.
        done = step.left_below
        done = done[(self._last_drop[done] >= self.min_drop) & np.isfinite(self._last_frac[done])]
        add_keyed(self._cross, tr.key[done], np.zeros(len(done), np.int64), 1, self._last_frac[done])

        if len(step.entered):
            self._enter(step.entered, where, pos, slots)
            self.tracks += len(step.entered)
        s = step.stayed
        frac, b, ok = np.zeros(0), np.zeros(0, np.int64), np.zeros(0, bool)
        if len(s):
            nbr = self._nbr[s]
            valid = nbr >= 0
            d = np.linalg.norm(where[np.where(valid, nbr, 0)] - where[s][:, None, :], axis=-1)
            kept = (valid & (d < self.cutoff)).sum(axis=1)
            with np.errstate(invalid="ignore", divide="ignore"):
                frac = kept / self._n0[s]
            z0 = tr.ref[s, dim - 1]
            dh = z0 - where[s, -1]
            self._last_frac[s] = frac
            self._last_drop[s] = dh
            b = np.floor(dh / self.window.height * self.n_bins).astype(np.int64)
            ok = (dh >= 0) & (b < self.n_bins) & np.isfinite(frac)
        add_keyed(self._curve, tr.key[s][ok], b[ok], self.n_bins, frac[ok])

    def _enter(self, entered: np.ndarray, where: np.ndarray, pos: np.ndarray, slots: np.ndarray):
        """Remember the neighbours of the particles that just entered."""
        from scipy.spatial import cKDTree

        w = self.window
        lo = np.array([(w.x[0] if w.x else -np.inf), (w.y[0] if w.y else -np.inf), w.z[0]])
        hi = np.array([(w.x[1] if w.x else np.inf), (w.y[1] if w.y else np.inf), w.z[1]])
        if pos.shape[1] == 2:
            lo, hi = lo[[0, 2]], hi[[0, 2]]
        near = np.all((pos > lo - self.cutoff) & (pos < hi + self.cutoff), axis=1)
        local = np.flatnonzero(near)
        tree = cKDTree(pos[local])
        d, j = tree.query(where[entered], k=self.k + 1, distance_upper_bound=self.cutoff)
        j_slots = np.where(np.isfinite(d), slots[local[np.minimum(j, len(local) - 1)]], -1)
        j_slots[j_slots == entered[:, None]] = -1          # not its own neighbour
        # Keep the k closest others.
        order = np.argsort(j_slots < 0, axis=1, kind="stable")
        j_slots = np.take_along_axis(j_slots, order, axis=1)[:, :self.k]
        self._nbr[entered] = j_slots
        self._n0[entered] = (j_slots >= 0).sum(axis=1)
        self._init_sum += float(self._n0[entered].sum())
        self._last_frac[entered] = np.where(self._n0[entered] > 0, 1.0, np.nan)
        self._last_drop[entered] = 0.0

    def _finish(self):
        if self.n_samples == 0:
            raise ValueError("neighbour persistence: no frame in the time window")
        sums, counts = self._curve.total()
        self.samples = counts
        self.fraction = ratio(sums[:, 0], counts)
        self.dh = 0.5 * (self.edges[1:] + self.edges[:-1])
        bs, bc = self._curve.grouped()
        self.fraction_err = block_error(ratio(bs[..., 0], bc))
        cs, cc = self._cross.total()
        self.crossings = int(cc[0])
        self.kept = float(ratio(cs[0, 0], cc[0]))
        bs, bc = self._cross.grouped()
        per_block = ratio(bs[:, 0, 0], bc[:, 0])
        per_block = per_block[np.isfinite(per_block)]
        self.kept_err = float(block_error(per_block[:, None])[0]) if len(per_block) >= 2 else np.nan
        self.initial_neighbours = self._init_sum / self.tracks if self.tracks else np.nan
