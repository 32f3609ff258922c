"""The comparison's table: the same numbers for every model (discharge, bulk flux, profile
width, diffusion, neighbours kept, overlap, packing fraction, wall time, speed-up over DEM),
each a :class:`~siloflow.report.calibrate.Value` with its error."""

from __future__ import annotations

import math

import numpy as np

from siloflow.report.calibrate import Value, fit_profile_width, number_density

MODELS = ("dem", "spot", "void")
LABELS = {"dem": "DEM (reference)", "spot": "spot (calibrated)", "void": "void (calibrated)"}
REFINED = "spot_refined"          # the second calibration pass's column (report.refine), when it ran


def quantity(value, error=float("nan"), unit="", why: str = "") -> Value:
    """A :class:`Value` from numbers that may be None (then NaN); ``why`` it may be missing."""
    v = float(value) if value is not None else float("nan")
    e = float(error) if error is not None else float("nan")
    return Value(v, e, unit, why)


def model_figures(run) -> dict:
    """The comparison's numbers for one measured run (a :class:`~siloflow.report.compare.ModelRun`),
    each a :class:`Value`."""
    res = run.results
    q, vp, dif, nb, pk = res.discharge, res.profile, res.diffusion, res.neighbours, res.packing
    n = number_density(run.phi, run.dimension)
    flux_factor = 1.0 / (n * (run.depth if run.dimension == 3 else 1.0))
    try:
        b = fit_profile_width(vp.heights, vp.variance, vp.variance_err, vp.block_variance)
    except ValueError:
        b = Value(float("nan"))
    fit = interval_correlation_fit(run)
    first, second = pk.g_peaks()
    kept = quantity(100 * nb.kept, 100 * nb.kept_err, "%")
    if not np.isfinite(kept.value):
        kept.why = (f"no track dropped min_drop = {nb.min_drop:.3g} d through the window in the run "
                    f"({nb.crossings} crossings)")
    g_why = "" if np.isfinite(first.position) else \
        f"{pk.g_centres_per_frame * len(pk.times):.0f} g(r) centres in all frames (the bulk region is narrow)"
    return {
        "dimension": quantity(run.dimension),
        "discharge": quantity(q.rate, q.rate_err, "particles/τ"),
        "bulk_flux": quantity(q.rate * flux_factor, q.rate_err * flux_factor, "d²/τ per d of depth"),
        "b": Value(b.value, b.error, "d"),
        "b_p": quantity(dif.b_p, dif.b_p_err, "d"),
        "Pe": quantity(dif.Pe, dif.Pe_err, ""),
        "kept": kept,
        "overlap": quantity(100 * pk.mean_overlap_fraction, 100 * pk.mean_overlap_fraction_err, "%"),
        "phi": quantity(run.phi, pk.mean_packing_fraction_err if np.isfinite(pk.mean_packing_fraction) else None, ""),
        "g1": quantity(first.position, first.position_err, "d", g_why),
        "g1_height": quantity(first.height, first.height_err, "", g_why),
        "g2": quantity(second.position, second.position_err, "d"),
        "spot_R": quantity(fit.radius, fit.radius_err, "d"),
        "spot_A": quantity(fit.amplitude, fit.amplitude_err, ""),
        "particles": quantity(run.n_particles),
    }


def interval_correlation_fit(run):
    """``A C_spot(r; R_s)`` fitted to C(r) over one snapshot interval (DEM: its displacement
    correlation; void and spot give no other) in the bulk slice (2D: the plane), first test
    region: the :class:`~siloflow.analysis.correlation.SpotFit`, NaNs if not measured."""
    from siloflow.analysis.correlation import SpotFit

    res = run.results
    for items in (res.displacement_correlations, res.correlations):
        for name, _, vc in items:
            if name in ("bulk", "plane"):
                return vc.fit_spot_radius(run.dimension)
    return SpotFit(*(4 * [float("nan")]))


ROWS = [("dimension", "dimension of the run", ""),
        ("discharge", "discharge", "particles/τ"),
        ("bulk_flux", "bulk flux Q / (n · depth), matched by the calibration", "d²/τ"),
        ("b", "b: growth of the velocity-profile variance, var = 2 b z + c", "d"),
        ("b_p", "b_p: particle diffusion length", "d"),
        ("Pe", "Pe = d / b_p", ""),
        ("kept", "neighbours kept across the window", "%"),
        ("overlap", "particles overlapping a neighbour by > 0.1 d", "%"),
        ("phi", "packing fraction (bulk)", ""),
        ("g1", "g(r): first peak", "d"),
        ("g1_height", "g(r): height of the first peak (0.05 d bins)", ""),
        ("g2", "g(r): second peak", "d"),
        ("spot_R", "C(r) over one snapshot interval, bulk: R_s of A C_spot(r; R_s), r ≥ 1 d", "d"),
        ("spot_A", "the same fit: amplitude A", ""),
        ("particles", "particles", ""),
        ("wall", "wall time of the drainage run", "s"),
        ("speedup", "speed-up over the reference", "×")]


def run_figures(run, dem_wall: float | None) -> dict:
    """:func:`model_figures` with the run's wall time and its speed-up over DEM's ``dem_wall``."""
    f = model_figures(run)
    f["wall"] = quantity(run.wall_s, None, "s")
    f["speedup"] = quantity(dem_wall / run.wall_s if dem_wall and run.wall_s else None, None, "×")
    return f


def comparison_table(runs: dict, refined: dict | None = None) -> list[dict]:
    """One entry per model: its :func:`run_figures`; ``refined`` (the second pass's
    ``{"label", "dimension", "path", "values"}``, values averaged over seeds) goes after the spot run."""
    dem_wall = runs["dem"].wall_s
    table = []
    for key in MODELS:
        r = runs[key]
        label = LABELS[key]
        model = getattr(r.source.geometry, "model", None) if key == "dem" else None
        if model not in (None, "dem"):          # --dem took another model's run: say which
            label = f"{model} (reference)"
        table.append({"key": key, "label": label, "dimension": r.dimension, "path": r.path,
                      "values": run_figures(r, dem_wall)})
        if key == "spot" and refined is not None:
            table.append({"key": REFINED, **refined})
    return table


def table_json(table):
    return [{"key": t["key"], "label": t["label"], "dimension": t["dimension"], "path": t["path"],
             **{k: v.as_dict() for k, v in t["values"].items()}} for t in table]


def cell(v: Value, key: str) -> str:
    if not math.isfinite(v.value):
        return "not recorded" if key in ("wall", "speedup") else "n/a"
    if key == "particles":
        return f"{v.value:.0f}"
    if key == "dimension":
        return f"{v.value:.0f}D"
    if key == "wall":
        return f"{v.value:.3g}"
    if key == "speedup":
        return f"{v.value:.3g}"
    return v.text(".4g" if key in ("discharge", "bulk_flux", "phi") else ".3g")


def model_rows(table) -> list[list[str]]:
    rows = []
    for key, what, unit in ROWS:
        rows.append([what + (f" ({unit})" if unit else "")] + [cell(t["values"][key], key) for t in table])
    return rows
