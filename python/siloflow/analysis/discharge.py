"""Discharge rate (docs/measurements.md §5.1): particles out of the orifice per tau, with an error bar.

From any trajectory, each frame interval's events are the particles that left the container
(present, then gone: NaN in H5MD, missing in a LAMMPS dump) plus those reinserted at the top in a
periodic run (a rise of more than half the container). Where a run recorded its own cumulative
count (H5MD ``/observables/discharge``), :func:`discharge_from_counts` uses it instead. The rate
is total events over total time; its error comes from consecutive blocks of intervals.

    >>> q = Discharge().compute(traj); q.rate, q.rate_err         # particles/tau  # doctest: +SKIP

Public API: ``Discharge(*, blocks=10, start=-inf, stop=inf)``; after ``compute``: ``rate``,
``rate_err`` (particles/tau), ``events`` (total), ``duration`` (tau), ``times`` and
``cumulative`` (events since the first frame, per frame), ``stopped`` (the time of the last
event where that came before nine tenths of the window: the silo emptied or jammed, and the
rate is a mean over flow and standstill; else None). ``discharge_from_counts(times,
counts, blocks=10, start, stop)`` returns the same attributes from a recorded count;
``flow_stopped(times, cumulative)`` is the ``stopped`` test on any cumulative count.
"""

from __future__ import annotations

import numpy as np

from siloflow.analysis.base import FrameAnalysis
from siloflow.analysis.blocking import block_error
from siloflow.analysis.checks import Params


#: The flow has stopped where the count last rose before this fraction of the window
#: (:func:`flow_stopped`; summary.json's rate too, run/loop.py).
STOPPED = 0.9


class Discharge(FrameAnalysis):
    """Particles leaving through the orifice per tau."""

    label = "discharge"
    wants_intervals = True

    def __init__(self, *, blocks: int = 10, start: float = -np.inf, stop: float = np.inf):
        p = Params(type(self).__name__)
        blocks = p.blocks(blocks)
        super().__init__(start=start, stop=stop, params=p)
        p.done()
        self.blocks = blocks

    def _reset(self):
        self._events: list[float] = []
        self._dt: list[float] = []
        self._t: list[float] = []

    def _interval(self, iv):
        if not self._t:
            self._t.append(iv.prev.time)
        self._events.append(float(iv.n_left + iv.n_reinserted))
        self._dt.append(iv.dt)
        self._t.append(iv.cur.time)

    def _finish(self):
        _fill(self, np.asarray(self._t), np.asarray(self._events), np.asarray(self._dt), self.blocks)


def _fill(out, times, events, dt, blocks):
    if len(dt) == 0 or dt.sum() <= 0:
        raise ValueError("discharge: the trajectory has no frame interval in the time window")
    out.times = times
    out.cumulative = np.concatenate([[0.0], np.cumsum(events)])
    out.events = float(events.sum())
    out.duration = float(dt.sum())
    out.rate = out.events / out.duration
    groups = np.array_split(np.arange(len(dt)), min(blocks, len(dt)))
    est = np.array([events[g].sum() / dt[g].sum() for g in groups])
    out.rate_err = float(block_error(est[:, None])[0])
    out.stopped = flow_stopped(times, out.cumulative)
    return out


def flow_stopped(times, cumulative) -> float | None:
    """When the flow stopped: the time of the count's last rise where that came before
    :data:`STOPPED` of the window (the silo emptied or jammed); None where it rose later, or never."""
    rises = np.flatnonzero(np.diff(cumulative))
    if not len(rises):
        return None
    last = float(times[rises[-1] + 1])
    return last if last < times[0] + STOPPED * (times[-1] - times[0]) else None


class _Counted:
    """Result of :func:`discharge_from_counts` (the attributes of :class:`Discharge`)."""


def discharge_from_counts(times, counts, *, blocks: int = 10, start: float = -np.inf,
                          stop: float = np.inf):
    """Discharge rate from a recorded cumulative count of particles out (H5MD observable)."""
    p = Params("discharge_from_counts")
    blocks = p.blocks(blocks)
    p.time_bounds(start, stop)
    times = np.asarray(times, dtype=np.float64)
    counts = np.asarray(counts, dtype=np.float64)
    # Mismatched lengths raised an IndexError; times out of order gave a rate from negative
    # intervals without a word.
    if times.ndim != 1 or counts.shape != times.shape:
        p.add("counts", f"must be one count per time (got shapes {times.shape} and {counts.shape})")
    elif not np.isfinite(times).all() or (np.diff(times) < 0).any():
        p.add("times", "must be finite and in increasing order")
    p.done()
    keep = (times >= start) & (times <= stop)
    times, counts = times[keep], counts[keep]
    return _fill(_Counted(), times, np.diff(counts), np.diff(times), blocks)
