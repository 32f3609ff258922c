"""What every analysis shares: one pass over the frames, and the velocity samples they yield.

An analysis (``VelocityProfile``, ``MeanField``, ``Diffusion``, ...) is configured in its
constructor, consumes a trajectory frame by frame in :meth:`FrameAnalysis.compute`, and is then
read through its properties. :func:`compute_all` feeds one pass over a trajectory to several
analyses at once (``siloflow analyze`` uses it), so each frame is read, paired with the previous
one and put in a k-d tree only once.

Velocity samples. Where frames carry velocities (DEM) a sample is a frame's present particles
and their velocities. Where they do not (void, spot) it is an *interval* between consecutive
frames: positions at its start and displacement divided by its length, for the particles present
at both ends. A particle whose height rises by more than half the container over one interval was
reinserted at the top (a periodic run), not moved: it is left out of the interval's samples and
counted in ``Interval.n_reinserted``.

Hooks a subclass overrides (all optional): ``_reset()`` before the first frame; ``_frame(snap)``
for every frame in ``[start, stop]``; ``_interval(iv)`` for every pair of consecutive frames in it;
``_samples(positions, velocities, snap)`` for every velocity sample; ``_finish()`` after the last.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Iterable, Sequence

import numpy as np

from siloflow.analysis.checks import ParameterError, Params
from siloflow.interrupt import check_requested
from siloflow.io.trajectory import Frame


def pair(prev: Frame, cur: Frame) -> tuple[np.ndarray, np.ndarray, np.ndarray, int]:
    """Positions at the start and end of an interval for particles present in both frames.

    Returns ``(ids, a, b, n_left)``: ``n_left`` counts particles present in ``prev`` and gone
    (NaN or missing) from ``cur``. Frames with the same id rows (H5MD) pair row by row; others
    (LAMMPS dumps whose atoms come and go) pair by id.
    """
    if prev.ids.shape == cur.ids.shape and (prev.ids is cur.ids or np.array_equal(prev.ids, cur.ids)):
        ids, a, b = cur.ids, prev.positions, cur.positions
        was = ~np.isnan(a[:, -1])
        n_prev = int(was.sum())
    else:
        ids, ia, ib = np.intersect1d(prev.ids, cur.ids, assume_unique=True, return_indices=True)
        a, b = prev.positions[ia], cur.positions[ib]
        n_prev = int((~np.isnan(prev.positions[:, -1])).sum())
    ok = ~(np.isnan(a[:, -1]) | np.isnan(b[:, -1]))  # absent particles are NaN in every axis
    n_both = int(ok.sum())
    if not ok.all():
        ids, a, b = ids[ok], a[ok], b[ok]
    return ids, a, b, n_prev - n_both


class Snapshot:
    """One frame as an analysis sees it: the present particles, and a k-d tree made on demand."""

    def __init__(self, frame: Frame):
        self.frame = frame
        self.time = frame.time
        self.box = np.asarray(frame.box, dtype=np.float64)
        self.dimension = frame.dimension
        present = ~np.isnan(frame.positions[:, -1])
        self.all_present = bool(present.all())
        self.rows = slice(None) if self.all_present else np.flatnonzero(present)
        self._tree = None

    @property
    def positions(self) -> np.ndarray:
        return self.frame.positions[self.rows]

    @property
    def ids(self) -> np.ndarray:
        return self.frame.ids[self.rows]

    @property
    def species(self) -> np.ndarray:
        return self.frame.species[self.rows]

    @property
    def velocities(self) -> np.ndarray | None:
        v = self.frame.velocities
        return None if v is None else v[self.rows]

    @property
    def radii(self) -> np.ndarray:
        return self.frame.radii()[self.rows]

    @property
    def n(self) -> int:
        return len(self.frame.ids) if self.all_present else len(self.rows)

    @property
    def tree(self):
        """``scipy.spatial.cKDTree`` of the present positions (built once, shared)."""
        if self._tree is None:
            from scipy.spatial import cKDTree
            # Unbalanced trees build twice as fast and answer as fast here (uniform packings).
            self._tree = cKDTree(self.positions, balanced_tree=False, compact_nodes=False)
        return self._tree


@dataclass
class Interval:
    """Two consecutive frames: start and end positions of the particles present in both."""

    prev: Snapshot
    cur: Snapshot
    ids: np.ndarray
    a: np.ndarray
    b: np.ndarray
    n_left: int            # present at the start, gone at the end (through the orifice)
    n_reinserted: int      # moved from the bottom to the top (periodic runs)
    dt: float = field(init=False)

    def __post_init__(self):
        self.dt = self.cur.time - self.prev.time

    @classmethod
    def between(cls, prev: Snapshot, cur: Snapshot) -> "Interval":
        ids, a, b, n_left = pair(prev.frame, cur.frame)
        height = cur.box[-1, 1] - cur.box[-1, 0]
        jumped = (b[:, -1] - a[:, -1]) > 0.5 * height if np.isfinite(height) else np.zeros(len(a), bool)
        n_jumped = int(jumped.sum())
        if n_jumped:
            keep = ~jumped
            ids, a, b = ids[keep], a[keep], b[keep]
        return cls(prev, cur, ids, a, b, n_left, n_jumped)

    @property
    def velocity(self) -> np.ndarray:
        """Displacement over the interval divided by its length, d/tau."""
        return (self.b - self.a) / self.dt


class FrameAnalysis:
    """Base class: ``start``/``stop`` bound the frames used (times in tau, inclusive)."""

    #: what the progress bar and error messages call this analysis
    label = "analysis"

    def __init__(self, *, start: float = -np.inf, stop: float = np.inf, params: Params | None = None):
        """``params``: a subclass's :class:`~siloflow.analysis.checks.Params`, to which the problems
        of ``start`` and ``stop`` are added (the subclass raises them with its own); without it
        they are raised here."""
        p = params if params is not None else Params(type(self).__name__)
        before = len(p.problems)
        p.time_bounds(start, stop)
        if params is None:
            p.done()
        bad = len(p.problems) > before      # (then the subclass's p.done() raises)
        self.start, self.stop = (np.nan, np.nan) if bad else (float(start), float(stop))

    # hooks -------------------------------------------------------------------------------
    def _bind(self, trajectory) -> None:
        """Settings that depend on what is measured (e.g. the model that wrote it), before ``_reset``."""
    def _reset(self) -> None: ...
    def _frame(self, snap: Snapshot) -> None: ...
    def _interval(self, iv: Interval) -> None: ...
    def _samples(self, positions: np.ndarray, velocities: np.ndarray, snap: Snapshot) -> None: ...
    def _finish(self) -> None: ...

    #: set True by analyses that override ``_samples`` (saves pairing frames for the others)
    wants_samples = False
    #: set True by analyses that override ``_interval``
    wants_intervals = False
    #: set True by sample analyses that want displacements between frames even where frames
    #: carry velocities (a velocity averaged over one interval instead of the instantaneous one)
    from_displacements = False

    def compute(self, trajectory: Iterable[Frame], progress: bool = False):
        """Consume the trajectory (any iterable of frames); returns ``self``."""
        compute_all([self], trajectory, progress=progress, desc=self.label)
        return self

    def __getattr__(self, name: str):
        # only for attributes not found: the results, which _finish sets, read before compute()
        if name.startswith("_"):
            raise AttributeError(name)
        raise AttributeError(f"{type(self).__name__} has no {name!r} yet: its results are set by "
                             f"compute(trajectory), which has not finished")


def compute_all(analyses: Sequence[FrameAnalysis], trajectory: Iterable[Frame], *,
                progress: bool = False, desc: str = "analysis",
                failures: dict[int, str] | None = None) -> Sequence[FrameAnalysis]:
    """Run several analyses over one pass of the trajectory; returns them, computed.

    An analysis with nothing to measure (no frame or sample in its window) raises ValueError
    when it finishes; with a ``failures`` dict the message is stored there under the analysis'
    index instead, and the others still finish.
    """
    from siloflow.progress import Progress

    wrong = [f"{k}: {type(a).__name__}" for k, a in enumerate(analyses) if not isinstance(a, FrameAnalysis)]
    if wrong:
        raise TypeError(f"compute_all: analyses must be FrameAnalysis objects (VelocityProfile(), Packing(), ...); "
                        f"got {', '.join(wrong)}")
    for a in analyses:
        a._bind(trajectory)
        a._reset()
    prev: dict[int, Snapshot] = {}
    total = len(trajectory) if hasattr(trajectory, "__len__") else 0
    last_time = -np.inf
    with Progress(total, desc, unit="frame", enabled=progress and total > 0) as bar:
        for index, frame in enumerate(trajectory):
            check_requested()
            bar.update(1)
            # Frames out of time order would pair the wrong frames (intervals, tracks, blocks)
            # and give other numbers, or none at all, for the same frames: refuse them.
            if frame.time < last_time:
                raise ParameterError(f"trajectory: frame {index} at t = {frame.time:.6g} comes after a frame at "
                                     f"t = {last_time:.6g}: frames must be in time order")
            last_time = frame.time
            if index == 0:
                dimension = frame.dimension
            elif frame.dimension != dimension:
                raise ParameterError(f"trajectory: frame {index} is {frame.dimension}D, the frames before it "
                                     f"{dimension}D: one trajectory has one dimension")
            snap = Snapshot(frame)
            intervals: dict[int, Interval] = {}
            for k, a in enumerate(analyses):
                if not (a.start <= frame.time <= a.stop):
                    continue
                a._frame(snap)
                p = prev.get(k)
                displaced = a.wants_samples and (frame.velocities is None or a.from_displacements)
                if (a.wants_intervals or displaced) and p is not None and frame.time > p.time:
                    iv = intervals.get(id(p))
                    if iv is None:
                        iv = intervals[id(p)] = Interval.between(p, snap)
                    a._interval(iv)
                    if displaced and len(iv.a):
                        a._samples(iv.a, iv.velocity, p)
                if a.wants_samples and not displaced:
                    a._samples(snap.positions, snap.velocities, snap)
                prev[k] = snap
    for k, a in enumerate(analyses):
        try:
            a._finish()
        except ValueError as exc:
            if failures is None:
                raise
            failures[k] = str(exc)
    return analyses


def centred_edges(r_max: float, width: float) -> np.ndarray:
    """Distance bins centred on multiples of ``width``: ``[0, w/2), [w/2, 3w/2), ...`` up to about
    ``r_max``. Lattice distances (1, 2, 3 d, ...) then fall at bin centres rather than on edges,
    where rounding would decide their bin."""
    n = max(1, int(round(r_max / width)))
    return np.concatenate([[0.0], (np.arange(n) + 0.5) * width])


def bin_centres(edges: np.ndarray) -> np.ndarray:
    return 0.5 * (edges[1:] + edges[:-1])


def ratio(sums: np.ndarray, counts: np.ndarray, empty: float = np.nan) -> np.ndarray:
    """``sums / counts`` elementwise, ``empty`` where a count is 0."""
    sums = np.asarray(sums, dtype=np.float64)
    counts = np.broadcast_to(np.asarray(counts, dtype=np.float64), sums.shape)
    out = np.full(sums.shape, empty, dtype=np.float64)
    np.divide(sums, counts, out=out, where=counts > 0)
    return out
