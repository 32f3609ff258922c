"""``siloflow sweep --fit beverloo``: Beverloo's law fitted to a sweep over ``orifice.width``.

Reads the sweep's table (``OUT/results.parquet``) and one variant's resolved scenario for the
geometry, and writes ``OUT/beverloo.json`` and ``OUT/beverloo.png``. The rates are the runs'
steady ones (summary.json: the slope of the count over the second half of each run, past the
start-up that the analysis's mean over the whole run includes); where their scatter exceeds
their errors the fit's errors grow with it (:func:`~siloflow.analysis.beverloo.fit_beverloo`). The bulk
density is ``phi / v_particle`` with phi the measured packing fraction where analysed, else the
scenario's ``particles.packing_fraction``.

Only DEM's discharge comes from the grains' mechanics: the void and spot models drain at the
rate they are given (``void.injection_rate``, ``spot.discharge``), so a fit to them says nothing
about Beverloo (reported as a note).
"""

from __future__ import annotations

import math
from pathlib import Path


from siloflow.analysis.beverloo import BEVERLOO_C, BEVERLOO_K, beverloo_exponent, fit_beverloo
from siloflow.errors import InputError
from siloflow.report.sweep_file import fixed_overrides
from siloflow.io.atomic import write_json
from siloflow.plot.beverloo import beverloo_figure
from siloflow.scenario import load_scenario
from siloflow.theory import particle_volume

KEY = "orifice.width"


def check_sweep(spec) -> None:
    """Refuse, before any variant runs, a sweep that ``--fit beverloo`` could not fit: one that
    does not vary ``orifice.width`` over three widths at least, or varies anything else (seeds
    are replicates)."""
    model = load_scenario(spec.base, list(fixed_overrides(spec))).model
    if model != "dem":
        raise InputError(f"--fit beverloo: the sweep's scenario is a {model} model, which drains at the rate it is "
                         "given (void.injection_rate, spot.discharge), not by Beverloo's law: sweep a DEM scenario")
    axes = spec.axes()
    if KEY not in axes:
        raise InputError(f"--fit beverloo: the sweep does not vary {KEY}")
    others = [k for k in axes if k not in (KEY, "seed")]
    if others:
        raise InputError(f"--fit beverloo: the sweep also varies {', '.join(others)}; Beverloo's law is "
                         f"a curve in {KEY} alone (seeds are replicates)")
    widths = {float(w) for w in axes[KEY] if isinstance(w, (int, float)) and not isinstance(w, bool)}
    if len(widths) < 3:
        raise InputError(f"--fit beverloo: needs three orifice widths at least, the sweep varies {KEY} over "
                         f"{len(widths)}")


def fit_sweep(out: str | Path, table=None) -> dict:
    """Fit the sweep in ``out``; returns what ``beverloo.json`` holds."""
    import pandas as pd

    out = Path(out)
    if table is None:
        try:
            table = pd.read_parquet(out / "results.parquet")
        except (OSError, ValueError) as exc:
            raise InputError(f"{out / 'results.parquet'}: cannot read the sweep's table: {exc}") from None
    if KEY not in table:
        raise InputError(f"--fit beverloo: the sweep does not vary {KEY}")
    others = [c for c in table.columns[1:table.columns.get_loc("status")] if c not in (KEY, "seed")]
    if others:
        raise InputError(f"--fit beverloo: the sweep also varies {', '.join(others)}; Beverloo's law is "
                         f"a curve in {KEY} alone (seeds are replicates)")
    ok = table[table["status"] == "ok"]
    if ok.empty:
        raise InputError("--fit beverloo: no variant finished")
    scenario = load_scenario(str(out / ok["run_dir"].iloc[0] / "scenario.toml"))
    dim = scenario.effective_dimension
    rate_col = "discharge_rate"
    measured_phi = "packing_fraction" in ok and ok["packing_fraction"].notna().all()
    phi = float(ok["packing_fraction"].mean()) if measured_phi else float(scenario.particles.packing_fraction)
    slit_3d = scenario.orifice.shape == "slit" and dim == 3
    fit = fit_beverloo(ok[KEY].to_numpy(float), ok[rate_col].to_numpy(float),
                       ok[f"{rate_col}_error"].to_numpy(float), exponent=beverloo_exponent(scenario.orifice.shape),
                       rho_b=phi / particle_volume(dim), g=scenario.dem.gravity if scenario.model == "dem" else 1.0,
                       length=scenario.container.depth if slit_3d else 1.0)
    notes = []
    if scenario.model != "dem":
        notes.append(f"the {scenario.model} model drains at the rate it is given, not by Beverloo's law: "
                     "this fit tests nothing physical")
    data = {"law": "W = C rho_b sqrt(g) L (D - k d)^p", **fit.as_dict(),
            "shape": scenario.orifice.shape, "dimension": dim, "model": scenario.model,
            "rates_from": rate_col, "packing_fraction": phi,
            "packing_fraction_from": "measured (analysis)" if measured_phi else "scenario particles.packing_fraction",
            "reference": {"C": BEVERLOO_C, "k": BEVERLOO_K, "source": "Beverloo 1961 (docs/physics.md §7.2)"}, "notes": notes,
            "measured": {"width": ok[KEY].tolist(), "rate": ok[rate_col].tolist(),
                       "error": ok[f"{rate_col}_error"].tolist()},
            "figure": "beverloo.png"}
    data["pulls"] = {"C": _pull(fit.C, fit.C_err, BEVERLOO_C), "k": _pull(fit.k, fit.k_err, BEVERLOO_K)}
    beverloo_figure(ok[KEY].to_numpy(float), ok[rate_col].to_numpy(float), ok[f"{rate_col}_error"].to_numpy(float),
                    fit, out / "beverloo.png", title=f"Beverloo's law: {scenario.model}, {scenario.orifice.shape}")
    write_json(out / "beverloo.json", data)
    return data


def _pull(value: float, error: float, expected: float) -> float | None:
    """(fit - reference) / error: how many errors the fit is from Beverloo's value."""
    return (value - expected) / error if error and math.isfinite(error) and error > 0 else None


def describe(data: dict) -> list[str]:
    chi = data["chi2_per_dof"]
    lines = [f"Beverloo fit over {data['points']} variants ({data['shape']}, exponent {data['exponent']:g}, rho_b = {data['rho_b']:.3g} from "
             f"packing fraction {data['packing_fraction']:.3g}, {data['packing_fraction_from']}):",
             f"  C = {data['C']:.3g} ± {data['C_err']:.2g}   (Beverloo 1961: {BEVERLOO_C})",
             f"  k = {data['k']:.3g} ± {data['k_err']:.2g}   (Beverloo 1961: {BEVERLOO_K})"
             + (f"   chi2/dof = {chi:.3g}" if chi is not None else "")]
    lines += [f"  note: {n}" for n in data["notes"]]
    return lines
