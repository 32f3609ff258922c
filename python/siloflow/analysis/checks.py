"""Checks of the analyses' parameters, shared by the analysis classes (each checks its own when
constructed, as HOOMD-blue does) and by ``siloflow analyze``'s options
(:func:`~siloflow.analysis.suite.check_options`), so that the library and the command line refuse
the same values in the same words.

Each problem function returns what is wrong with a value, e.g. ``"must be a positive finite
number (got nan)"``, or None when it is fine. :class:`Params` collects the problems of one
class's parameters and raises them all at once as a :class:`ParameterError` (a ``ValueError``,
and an :class:`~siloflow.errors.InputError`, so the command line reports it as invalid input)
naming the class, each parameter and its value:

    >>> from siloflow.analysis import VelocityProfile
    >>> VelocityProfile(heights=[float("nan")], blocks=0)
    Traceback (most recent call last):
    ...
    siloflow.analysis.checks.ParameterError: VelocityProfile: heights must be finite numbers (got [nan]); blocks must be a whole number >= 1 (got 0)
"""

from __future__ import annotations

import math
import operator
from typing import Iterable

import numpy as np

from siloflow.errors import InputError

#: Most bins a distance or position axis may have (``r_max / bin_width``): beyond it the binned
#: sums outgrow the memory long before they mean anything.
MAX_BINS = 100_000

#: Most blocks an error bar may come from: it wants far fewer blocks than samples, and blocked
#: sums keep 16 chunks a block (:mod:`siloflow.analysis.blocking`).
MAX_BLOCKS = 1000

#: Most bytes of sums one analysis may keep (the defaults keep a few MB): more is a parameter
#: that asks for far finer bins, cells or blocks than a trajectory can fill, refused before it
#: exhausts the memory.
MAX_SUMS_BYTES = 2**30


class ParameterError(InputError, ValueError):
    """An analysis parameter no analysis can use; the message names the class, the parameter and
    its value."""


def show(value) -> str:
    """A value as the messages quote it: numbers as Python writes floats, lists element-wise."""
    if isinstance(value, (str, bytes)):
        return repr(value)
    if isinstance(value, (bool, np.bool_)):
        return str(bool(value))
    if isinstance(value, (int, np.integer)):
        return str(int(value))
    if isinstance(value, (float, np.floating)):
        return repr(float(value))
    if isinstance(value, np.ndarray) and value.ndim == 0:
        return show(value[()])
    if isinstance(value, (list, tuple, np.ndarray)):
        items = list(value)
        shown = ", ".join(show(v) for v in items[:8]) + (", ..." if len(items) > 8 else "")
        return f"({shown}{',' if len(items) == 1 else ''})" if isinstance(value, tuple) else f"[{shown}]"
    return repr(value)


def number(value) -> float | None:
    """``value`` as a float, None where it is no real number (a string, a bool, None, a list)."""
    if isinstance(value, (str, bytes, bool, np.bool_)) or value is None:
        return None
    if isinstance(value, np.ndarray) and value.ndim != 0:
        return None
    try:
        return float(value)
    except (TypeError, ValueError):
        return None


def positive(value) -> str | None:
    x = number(value)
    if x is None or not (math.isfinite(x) and x > 0):
        return f"must be a positive finite number (got {show(value)})"
    return None


def horizontal(component: int, dimension: int) -> str | None:
    """The problem with a velocity ``component`` on a ``dimension``-D trajectory: a 2D one has no
    y, so component 1 would be the height (dx = -dh)."""
    if component > dimension - 2:
        return f"{component} is not a horizontal axis of a {dimension}D trajectory (0 = x; 1 = y in 3D only)"
    return None


def at_least_zero(value) -> str | None:
    x = number(value)
    if x is None or not (math.isfinite(x) and x >= 0):
        return f"must be a finite number at least 0 (got {show(value)})"
    return None


def whole(value, least: int = 1) -> str | None:
    """A count: an integer (or a float with no fraction, e.g. 10.0) at least ``least``."""
    x = number(value)
    if x is None or not (math.isfinite(x) and x == int(x) and x >= least):
        return f"must be a whole number >= {least} (got {show(value)})"
    return None


def finite_numbers(values, what: str = "numbers") -> str | None:
    """One or more finite numbers (a 1-d list, or one number)."""
    try:
        arr = np.atleast_1d(np.asarray(values, dtype=np.float64))
    except (TypeError, ValueError):
        arr = None
    if isinstance(values, (str, bytes)) or arr is None or arr.ndim != 1 or not np.isfinite(arr).all():
        return f"must be finite {what} (got {show(values)})"
    if len(arr) == 0:
        return f"must be one or more finite {what} (got none)"
    return None


def span(r, *, open_ends: bool = False) -> str | None:
    """A ``(lo, hi)`` range with ``lo < hi``; with ``open_ends`` an end may be infinite (a slice
    with one side open), else both are finite."""
    try:
        lo, hi = (number(v) for v in r)
    except (TypeError, ValueError):
        lo = hi = None
    if lo is None or hi is None or not lo < hi:
        return f"must be (lo, hi) with lo < hi (got {show(r)})"
    if not open_ends and not (math.isfinite(lo) and math.isfinite(hi)):
        return f"must be (lo, hi) with finite ends (got {show(r)})"
    return None


def point(c, size: int = 2) -> str | None:
    """A point: ``size`` finite numbers."""
    try:
        xs = [number(v) for v in c]
    except TypeError:
        xs = []
    if len(xs) != size or any(x is None or not math.isfinite(x) for x in xs):
        return f"must be {size} finite numbers (got {show(c)})"
    return None


def choice(value, options: Iterable[str]) -> str | None:
    options = list(options)
    if not isinstance(value, str) or value not in options:
        listed = ", ".join(repr(o) for o in options[:-1]) + f" or {options[-1]!r}"
        return f"must be {listed} (got {show(value)})"
    return None


def too_many_bins(length, width, *, about: str) -> str | None:
    """``length / width`` bins, where both are positive and finite (check those first): more
    than :data:`MAX_BINS` is a problem, ``"gives 4e+09 bins {about}, more than 100000"``."""
    if positive(length) or positive(width):
        return None
    n = float(length) / float(width)
    if n > MAX_BINS:
        return f"gives {n:.3g} bins {about}, more than {MAX_BINS}"
    return None


def too_many_blocks(value, least: int = 1) -> str | None:
    """A block count: a whole number from ``least`` to :data:`MAX_BLOCKS`."""
    problem = whole(value, least)
    if problem is None and int(number(value)) > MAX_BLOCKS:
        problem = f"must be at most {MAX_BLOCKS} (got {show(value)})"
    return problem


def too_large(nbytes: float, *, about: str) -> str | None:
    """Sums of ``nbytes`` bytes: more than :data:`MAX_SUMS_BYTES` is a problem, ``"{about} would keep
    12 GiB of sums, more than 1 GiB"``."""
    if nbytes > MAX_SUMS_BYTES:
        return f"{about} would keep {nbytes / 2**30:.3g} GiB of sums, more than {MAX_SUMS_BYTES / 2**30:g} GiB"
    return None


def time_bounds(start, stop) -> list[tuple[str, str]]:
    """``(name, problem)`` for ``start`` and ``stop``: numbers (-inf and inf for no bound), not
    NaN, and ``start <= stop``."""
    out = []
    for name, value in (("start", start), ("stop", stop)):
        x = number(value)
        if x is None or math.isnan(x):
            out.append((name, f"must be a time in tau, -inf or inf for no bound (got {show(value)})"))
    if not out and number(start) > number(stop):
        out.append(("start", f"{show(start)} is after stop {show(stop)}"))
    return out


class Params:
    """The problems with one analysis' parameters, raised all at once by :meth:`done`.

    Each method checks one parameter and returns its value (counts as ``int``), so a constructor
    reads ``self.blocks = p.blocks(blocks)`` and ends with ``p.done()``.
    """

    def __init__(self, owner: str):
        self.owner = owner
        self.problems: list[str] = []

    def add(self, name: str, problem: str | None) -> bool:
        """Record ``problem`` (if any) of parameter ``name``; True if there was one."""
        if problem:
            self.problems.append(f"{name} {problem}")
        return bool(problem)

    def positive(self, name: str, value):
        self.add(name, positive(value))
        return value

    def at_least_zero(self, name: str, value):
        self.add(name, at_least_zero(value))
        return value

    def count(self, name: str, value, least: int = 1):
        if self.add(name, whole(value, least)):
            return value
        return operator.index(value) if isinstance(value, (int, np.integer)) else int(value)

    def blocks(self, value, name: str = "blocks"):
        """A block count (at most :data:`MAX_BLOCKS`), as ``int``."""
        if self.add(name, too_many_blocks(value)):
            return value
        return int(number(value))

    def sums(self, nbytes: float, about: str) -> None:
        """What the parameters in ``about`` make keep ``nbytes`` of sums: at most :data:`MAX_SUMS_BYTES`."""
        problem = too_large(nbytes, about=about)
        if problem:
            self.problems.append(problem)

    def lateral_axis(self, name: str, value):
        """A horizontal axis: 0 (x) or 1 (y, 3D only)."""
        if whole(value, 0) or int(value) > 1:
            self.add(name, f"must be 0 (x) or 1 (y, in 3D) (got {show(value)})")
            return value
        return int(value)

    def finite_numbers(self, name: str, values, what: str = "numbers"):
        self.add(name, finite_numbers(values, what))
        return values

    def span(self, name: str, r, *, open_ends: bool = False):
        if r is not None:
            self.add(name, span(r, open_ends=open_ends))
        return r

    def point(self, name: str, c, size: int = 2):
        self.add(name, point(c, size))
        return c

    def choice(self, name: str, value, options: Iterable[str]):
        self.add(name, choice(value, options))
        return value

    def bins(self, name: str, value, length, width, about: str) -> None:
        """Parameter ``name`` (of ``value``) makes ``length / width`` bins: no more than
        :data:`MAX_BINS` (``about`` says of what, e.g. "of bin_width 0.25")."""
        problem = too_many_bins(length, width, about=about)
        self.add(name, problem and f"{show(value)} {problem}")

    def time_bounds(self, start, stop) -> None:
        for name, problem in time_bounds(start, stop):
            self.add(name, problem)

    def done(self) -> None:
        """Raise :class:`ParameterError` with every problem found, if any."""
        if self.problems:
            raise ParameterError(f"{self.owner}: " + "; ".join(self.problems))
