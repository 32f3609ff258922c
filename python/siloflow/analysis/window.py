"""Observation windows and the particle tracks that cross them (docs/measurements.md §5.4, §5.5).

A :class:`Window` is a box in the container: a height range ``z``, and optionally an ``x``
range and (3D) a ``y`` range; by default it spans the whole container horizontally. A *track*
starts the first frame a particle is seen inside the window (its entry position is the
reference) and follows it while its height stays within the window's, wherever it wanders
sideways: ending a track when a particle crosses a side would keep the ones that moved least,
and bias diffusion low. It ends the first frame the particle is below the window's floor (it
dropped through), above its top, or gone from the container. A particle that comes back later
(a periodic run reinserts it at the top) starts a new track.

:class:`Tracks` keeps the per-particle state in arrays indexed by a dense *slot* per particle id
(:class:`IdSlots`), so it works on H5MD frames (fixed rows) and on LAMMPS dumps (atoms in any
order, appearing and disappearing) alike.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from siloflow.analysis.checks import Params


@dataclass(frozen=True)
class Window:
    """An axis-aligned observation window, lengths in d.

    Args:
        z: ``(lo, hi)`` heights.
        x: ``(lo, hi)`` or None for the whole width.
        y: ``(lo, hi)`` or None for the whole depth (3D only; ignored in 2D).
    """

    z: tuple[float, float]
    x: tuple[float, float] | None = None
    y: tuple[float, float] | None = None

    def __post_init__(self):
        # The height and width enter every measure of the window, so they are finite; the depth
        # may be open at an end (a slice by the front wall).
        p = Params(type(self).__name__)
        p.span("z", self.z)
        p.span("x", self.x)
        p.span("y", self.y, open_ends=True)
        p.done()

    @property
    def height(self) -> float:
        return float(self.z[1] - self.z[0])

    def contains(self, positions: np.ndarray) -> np.ndarray:
        """Boolean mask of the rows inside (NaN rows are outside)."""
        z = positions[:, -1]
        inside = (z > self.z[0]) & (z < self.z[1])
        if self.x is not None:
            x = positions[:, 0]
            inside &= (x > self.x[0]) & (x < self.x[1])
        if self.y is not None and positions.shape[1] == 3:
            y = positions[:, 1]
            inside &= (y > self.y[0]) & (y < self.y[1])
        return inside

    def as_dict(self) -> dict:
        return {"z": list(self.z), "x": None if self.x is None else list(self.x),
                "y": None if self.y is None else list(self.y), "unit": "d"}


class IdSlots:
    """Dense slots ``0..n-1`` for particle ids, growing as new ids appear."""

    def __init__(self):
        self.sorted_ids = np.empty(0, dtype=np.int64)
        self.sorted_slots = np.empty(0, dtype=np.int64)
        self.n = 0
        self._last_ids = None
        self._last_slots = None

    def slots(self, ids: np.ndarray) -> np.ndarray:
        """Slot of each id (new ids get new slots)."""
        if self._last_ids is not None and (ids is self._last_ids or (
                ids.shape == self._last_ids.shape and np.array_equal(ids, self._last_ids))):
            return self._last_slots
        ids = np.asarray(ids, dtype=np.int64)
        pos = np.searchsorted(self.sorted_ids, ids)
        known = pos < len(self.sorted_ids)
        known[known] = self.sorted_ids[pos[known]] == ids[known]
        if not known.all():
            new = np.unique(ids[~known])
            new_slots = np.arange(self.n, self.n + len(new))
            self.n += len(new)
            merged = np.concatenate([self.sorted_ids, new])
            order = np.argsort(merged, kind="stable")
            self.sorted_ids = merged[order]
            self.sorted_slots = np.concatenate([self.sorted_slots, new_slots])[order]
            pos = np.searchsorted(self.sorted_ids, ids)
        out = self.sorted_slots[pos]
        self._last_ids, self._last_slots = ids, out
        return out


def grow(a: np.ndarray, n: int, fill) -> np.ndarray:
    if len(a) >= n:
        return a
    extra = np.full((max(n, 2 * len(a)) - len(a),) + a.shape[1:], fill, dtype=a.dtype)
    return np.concatenate([a, extra])


class Tracks:
    """Entry reference of every particle currently followed through a window.

    Call :meth:`update` with each frame's present ids and positions (and time); it returns a
    :class:`TrackStep` naming the particles that entered, stayed and left.
    """

    def __init__(self, window: Window, dimension: int | None = None):
        self.window = window
        self.ids = IdSlots()
        self.inside = np.zeros(0, dtype=bool)
        self.ref = np.zeros((0, 3))           # entry position (padded to 3 columns)
        self.t0 = np.zeros(0)
        self.last = np.zeros((0, 3))          # last position seen inside
        self.key = np.zeros(0, dtype=np.int64)  # frame number (from 0) at which the track began
        self.frames = 0

    def update(self, ids: np.ndarray, positions: np.ndarray, time: float) -> "TrackStep":
        slots = self.ids.slots(ids)
        n = self.ids.n
        self.inside = grow(self.inside, n, False)
        self.ref = grow(self.ref, n, np.nan)
        self.t0 = grow(self.t0, n, np.nan)
        self.last = grow(self.last, n, np.nan)
        self.key = grow(self.key, n, -1)
        dim = positions.shape[1]
        start = np.zeros(len(self.inside), dtype=bool)
        start[slots[self.window.contains(positions)]] = True
        band = np.zeros(len(self.inside), dtype=bool)
        z = positions[:, -1]
        band[slots[(z > self.window.z[0]) & (z < self.window.z[1])]] = True
        entered = start & ~self.inside
        left = self.inside & ~band
        now = (self.inside & band) | entered
        # Where did the leavers go? Below the window's floor, or elsewhere (a side, the orifice).
        below = np.zeros(len(self.inside), dtype=bool)
        row_of = np.full(len(self.inside), -1, dtype=np.int64)
        row_of[slots] = np.arange(len(slots))
        left_rows = row_of[left]
        seen = left_rows >= 0
        z_now = np.full(len(left_rows), np.nan)
        z_now[seen] = positions[left_rows[seen], -1]
        below_left = z_now <= self.window.z[0]
        below[np.flatnonzero(left)[below_left]] = True
        entered_rows = row_of[entered]
        self.ref[entered, :dim] = positions[entered_rows]
        self.t0[entered] = time
        self.key[entered] = self.frames
        self.frames += 1
        stayed = self.inside & band
        step = TrackStep(entered=np.flatnonzero(entered), stayed=np.flatnonzero(stayed),
                         left=np.flatnonzero(left), left_below=np.flatnonzero(left & below),
                         row_of=row_of)
        self.inside = now
        self.last[now, :dim] = positions[row_of[now]]
        return step


@dataclass
class TrackStep:
    """Slots that entered the window this frame, stayed in it, and left it (of which through the
    bottom); ``row_of[slot]`` is the slot's row in this frame's arrays (-1 if absent)."""

    entered: np.ndarray
    stayed: np.ndarray
    left: np.ndarray
    left_below: np.ndarray
    row_of: np.ndarray
