"""The second calibration pass of ``siloflow compare`` (docs/calibration.md §6.7).

The first pass sets ``b_s = b_ref`` and ``w = b_p,ref / (kappa b_s)``, but the spot run's
measured ``b`` and ``b_p`` need not come out at the reference's: the walls and the converging
zone bend the profiles, and the relaxation moves particles too (the demo's 3D spot run gave
b = 0.76 d against DEM's 0.82 d after one pass). Both are near proportional to their
parameters, so the second pass rescales them by target over measured:

    b_s' = b_s · b_ref / b_1
    w'   = w · (b_p,ref / b_p,1) · (kappa(b_s) b_s) / (kappa(b_s') b_s')

(``b_p = kappa w b_s``: the new b_s changes b_p by itself, and kappa with it), and reruns the
spot model with them over several seeds, as one sweep (:func:`siloflow.report.sweep.sweep`).
The seeds' spread is the pass's error.

    >>> b, w, _ = refined_parameters(b_s=0.8, w=0.02, b_target=Value(0.9), b_measured=Value(0.72),
    ...                              bp_target=Value(0.011), bp_measured=Value(0.0088))
    >>> round(b.value, 6), round(w.value, 6)
    (1.0, 0.02)
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from siloflow.report.calibrate import MIN_B_S, Value
from siloflow.report.sweep import SweepResult, sweep
from siloflow.report.sweep_file import SweepSpec

#: The most w the spot model is given (as in the first pass: a larger one is implausible).
MAX_W = 0.5


def relative_error(*values: Value) -> float:
    """Relative errors added in quadrature (those not known left out)."""
    rel = [v.error / v.value for v in values if math.isfinite(v.error) and v.value]
    return math.sqrt(sum(r * r for r in rel)) if rel else float("nan")


def refined_b_s(b_s: float, b_target: Value, b_measured: Value) -> tuple[Value, list]:
    """``b_s' = b_s b_target / b_measured`` and notes: the first pass's b_s where the measured b
    is not positive, at least :data:`~siloflow.report.calibrate.MIN_B_S`."""
    notes = []
    if math.isfinite(b_measured.value) and b_measured.value > 0 and math.isfinite(b_target.value):
        value = b_s * b_target.value / b_measured.value
        b2 = Value(value, value * relative_error(b_target, b_measured), "d")
    else:
        notes.append(f"pass 1 measured b = {b_measured.text()} d: b_s kept at {b_s:.3g} d")
        b2 = Value(b_s, float("nan"), "d")
    if not b2.value > MIN_B_S:
        notes.append(f"pass 2 b_s = {b2.text()} d is below {MIN_B_S} d; clipped to {MIN_B_S} d")
        b2 = Value(MIN_B_S, b2.error, "d")
    return b2, notes


def refined_w(w: float, b_s: float, b_s2: Value, bp_target: Value, bp_measured: Value,
              kappa_ratio: Value = Value(1.0, 0.0)) -> tuple[Value, list]:
    """``w' = w (b_p,target / b_p,measured) (b_s / b_s') kappa_ratio`` (``kappa(b_s) / kappa(b_s')``,
    1 for the start rule) and notes: the first pass's w where the measured b_p is not positive,
    below :data:`MAX_W`."""
    notes = []
    if math.isfinite(bp_measured.value) and bp_measured.value > 0 and math.isfinite(bp_target.value):
        value = w * bp_target.value / bp_measured.value * (b_s / b_s2.value) * kappa_ratio.value
        w2 = Value(value, value * relative_error(bp_target, bp_measured, b_s2, kappa_ratio), "")
    else:
        notes.append(f"pass 1 measured b_p = {bp_measured.text()} d: w kept at {w:.3g}")
        w2 = Value(w, float("nan"), "")
    if w2.value >= MAX_W:
        notes.append(f"pass 2 w = {w2.text()} is implausibly large; clipped to {MAX_W}")
        w2 = Value(MAX_W, w2.error, "")
    return w2, notes


def refined_parameters(*, b_s: float, w: float, b_target: Value, b_measured: Value, bp_target: Value,
                       bp_measured: Value, kappa_ratio: Value = Value(1.0, 0.0)) -> tuple[Value, Value, list]:
    """``(b_s', w', notes)`` of the second pass from the first pass's ``b_s`` and ``w`` and what
    its run measured (:func:`refined_b_s`, :func:`refined_w`). Errors: the relative errors of
    the ratios' terms in quadrature."""
    b2, notes = refined_b_s(b_s, b_target, b_measured)
    w2, more = refined_w(w, b_s, b2, bp_target, bp_measured, kappa_ratio)
    return b2, w2, notes + more


def seed_mean(values: list[Value]) -> Value:
    """The mean over seeds of one quantity and its standard error across them (the sample
    standard deviation over sqrt(n); NaN for fewer than two finite values)."""
    x = np.array([v.value for v in values], dtype=np.float64)
    x = x[np.isfinite(x)]
    unit = values[0].unit if values else ""
    if not len(x):
        return Value(float("nan"), float("nan"), unit)
    err = float(np.std(x, ddof=1) / math.sqrt(len(x))) if len(x) > 1 else float("nan")
    return Value(float(np.mean(x)), err, unit)


def seed_sweep(base: Path, settings: dict, out: Path, seeds: int, *, workers: int | None = None,
               processes: bool = True, progress: bool = False) -> SweepResult:
    """The base scenario file with ``settings`` (dotted keys) over seeds 1..``seeds``, one sweep
    into ``out`` (``out/variants/seed=K``; a rerun resumes it): in parallel on a local Dask
    cluster of ``workers`` (default: one per seed, at most the cores) single-thread workers."""
    import os

    spec = SweepSpec(name=out.name, description="second calibration pass of siloflow compare",
                     scenario=str(Path(base).resolve()), seeds=int(seeds), set=dict(settings))
    workers = workers or max(1, min(int(seeds), os.cpu_count() or 1))
    return sweep(spec, out, workers=workers, processes=processes, progress=progress, source=str(base))
