"""The calibrated three-model comparison: what ``siloflow compare`` and ``siloflow demo`` run.

1. **Reference.** A DEM run of the scenario (into ``DIR/dem``), or an existing run given with
   ``--dem`` (a run directory, an H5MD file or LAMMPS dumps that
   :func:`siloflow.trajectory.open_trajectory` reads).
2. **Calibration** (SPEC.md §6, :mod:`siloflow.calibrate`): the reference's discharge sets the
   void run's injection rate and the spot run's target discharge (matched bulk flux per unit
   depth: ``Q_2D = Q_3D / depth * n_2D / n_3D``), the growth of its velocity-profile variance
   with height (``var = 2 b z + c``) sets the spot model's ``b_s`` (the void model's ``b`` is the
   lattice's 0.144 d: the mismatch is reported), and its particle diffusion ``b_p`` sets ``w``
   through ``b_p = kappa w b_s``.
3. **Runs.** A 2D void run and a 2D spot run on the reference's (x, z) geometry: its width, its
   bed height as fill height, a slit of its orifice's width (a circular orifice becomes a slit of
   the same width), for as long as the reference and with the same snapshot interval.
4. **Analyses.** All three measured with the same :class:`~siloflow.analyze.Options` (the same
   heights, window and thresholds), by :func:`siloflow.analyze.measure`.
5. **Report.** ``DIR/report.md`` and ``DIR/report.html`` (self-contained, figures embedded),
   ``DIR/compare.json`` (every number with its error), and the figures as PNG files.

    >>> from siloflow.compare import compare
    >>> result = compare("demo-silo", "runs/demo", threads=2)        # doctest: +SKIP
    >>> result.report_html                                            # doctest: +SKIP
"""

from __future__ import annotations

import base64
import html
import json
import math
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from . import __version__
from .analyze import Options, measure, open_source
from .calibrate import Calibration, Value, calibrate, number_density
from .errors import InputError
from .scenario import Scenario, load_scenario, validate

MARKER = "compare.json"          # a directory holding this is a comparison (safe to replace)
MEASURED = ("profile", "discharge", "diffusion", "neighbours", "packing")
MODELS = ("dem", "spot", "void")
LABELS = {"dem": "DEM (reference)", "spot": "spot (calibrated)", "void": "void (calibrated)"}


@dataclass
class ModelRun:
    """One model's run and its measurements."""

    name: str
    path: str
    source: object
    results: object
    dimension: int
    n_particles: int
    phi: float
    wall_s: float | None
    depth: float | None = None
    summary: dict = field(default_factory=dict)


@dataclass
class CompareResult:
    out: Path
    calibration: Calibration
    runs: dict
    table: list
    data: dict
    report_md: Path
    report_html: Path
    figures: dict


def _say(progress: bool, text: str) -> None:
    if progress:
        print(f"[compare] {text}", file=sys.stderr, flush=True)


def prepare(out: Path, force: bool) -> None:
    """An empty output folder; ``force`` replaces a previous comparison, nothing else."""
    from .run import prepare_out_dir
    prepare_out_dir(out, force, marker=MARKER, what="comparison")


def bed_height(frame) -> float:
    """Height of a bed's free surface: the 99th percentile of the centres plus a radius."""
    z = frame.positions[frame.present, -1]
    return float(np.percentile(z, 99.0)) + 0.5 if len(z) else float("nan")


def comparison_options(fill: float, width: float, orifice: float) -> Options:
    """The measurement places shared by the three runs, from the reference's bed height
    ``fill``, width and orifice width: profile heights from 0.1 to 0.5 of the fill (six, for the
    b fit); an observation window for diffusion and neighbours over 0.4–0.9 of the fill, as wide
    as the orifice on either side of the axis (at least an eighth of the width). The window sits
    high because b_p = kappa w b_s holds where the flow is nearly uniform: in the converging
    zone near the orifice the measured b_p of a spot run comes out up to 30 % low."""
    heights = [round(float(h), 2) for h in np.linspace(0.1 * fill, 0.5 * fill, 6)]
    half = float(min(width / 2, max(orifice, 0.125 * width)))
    return Options(heights=heights, slab=2.0, window=(round(0.4 * fill, 2), round(0.9 * fill, 2)),
                   window_x=(-half, half))


def packing_fraction(res, frame, dimension: int, box, fill: float) -> float:
    """Mean bulk packing fraction measured by :class:`~siloflow.analysis.Packing`, else the
    particle volume over the container volume up to the bed height."""
    pk = res.packing
    if pk is not None and np.isfinite(pk.mean_packing_fraction):
        return float(pk.mean_packing_fraction)
    n = int(frame.present.sum())
    area = float(box[0, 1] - box[0, 0]) * (float(box[1, 1] - box[1, 0]) if dimension == 3 else 1.0)
    from .calibrate import particle_volume
    return n * particle_volume(dimension) / (area * fill)


#: File names taken for LAMMPS dumps in a --dem folder without trajectory.h5.
DUMP_PATTERNS = ("dump.*", "*.lammpstrj", "*.dump", "*.liggghts")


def reference_path(dem) -> str:
    """``--dem`` as :func:`~siloflow.trajectory.open_trajectory` takes it: a run directory, an
    H5MD file, a dump file or glob — or a folder of LAMMPS dumps, which becomes the glob of the
    first of :data:`DUMP_PATTERNS` that matches files in it."""
    p = Path(dem)
    if p.is_dir() and not (p / "trajectory.h5").exists():
        for pattern in DUMP_PATTERNS:
            if any(f.is_file() for f in p.glob(pattern)):
                return str(p / pattern)
        raise InputError(f"--dem {p}: a folder with neither trajectory.h5 nor LAMMPS dumps "
                         f"({', '.join(DUMP_PATTERNS)})")
    return str(dem)


def _wall_time(path) -> float | None:
    p = Path(path)
    p = p if p.is_dir() else p.parent
    if any(c in str(path) for c in "*?["):
        return None                                    # dumps: no siloflow summary
    try:
        return float(json.loads((p / "summary.json").read_text())["wall_time_s"])
    except (OSError, KeyError, ValueError, TypeError):
        return None


def _measure_run(name: str, path, opts: Options, progress: bool, **source_kw) -> ModelRun:
    src = open_source(path, **source_kw)
    res = measure(src, opts, only=MEASURED, progress=progress)
    first = src.trajectory[0]
    dim = first.dimension
    box = np.asarray(first.box)
    fill = bed_height(first)
    return ModelRun(name, str(path), src, res, dim, int(first.present.sum()),
                    packing_fraction(res, first, dim, box, fill), _wall_time(path),
                    float(box[1, 1] - box[1, 0]) if dim == 3 else None)


def model_scenario(model: str, *, name: str, width: float, fill: float, orifice: float, duration: float,
                   interval: float, seed: int, bands: int, units, spot=None, calibration: Calibration = None) -> Scenario:
    """The 2D void or spot scenario of a comparison, on the reference's geometry."""
    data = {"name": f"{name}-{model}", "model": model, "dimension": 2, "seed": int(seed),
            "description": f"{model} model calibrated to {name} by siloflow compare",
            "container": {"width": float(width), "fill_height": float(fill)},
            "orifice": {"shape": "slit", "width": float(orifice)},
            "run": {"duration": float(duration), "snapshot_interval": float(interval)},
            "bands": {"count": int(bands)},
            "units": {"d": float(units.d), "density": float(units.density)}}
    c = calibration
    if model == "void":
        data["void"] = {"injection_rate": float(c.void_rate.value)}
    else:
        data["spot"] = {"radius": float(spot.radius), "dz": float(spot.dz), "rule": spot.rule,
                        "relax": bool(spot.relax), "relax_strength": float(spot.relax_strength),
                        "relax_reach": float(spot.relax_reach),
                        "b_s": float(c.b_s.value), "w": float(c.w.value), "discharge": float(c.spot_discharge.value)}
    return validate(data, f"{model} run of the comparison")


def compare(scenario, out, *, dem=None, threads: int | None = None, force: bool = False,
            progress: bool = True, figures: bool = True, kappa_spots: int = 100_000,
            source_options: dict | None = None) -> CompareResult:
    """Run (or reuse, ``dem``) the reference, calibrate, run the void and spot models, measure
    all three and write the report into ``out``. ``scenario`` (a :class:`Scenario`, a built-in
    name or a TOML path) gives the reference's geometry and run when ``dem`` is None, and the
    spot model's radius, step, rule and relaxation, the seed, the bands and the units in every case."""
    from .run import run

    scn = scenario if isinstance(scenario, Scenario) else load_scenario(scenario)
    out = Path(out)
    if dem is None and scn.model != "dem":
        raise InputError(f"{scn.name}: compare runs DEM on the scenario, whose model is {scn.model!r}; "
                         "give a DEM scenario, or an existing reference run with --dem")
    if dem is not None:
        dem = reference_path(dem)
        open_source(dem, **(source_options or {}))     # bad --dem fails before anything is written
    prepare(out, force)
    t0 = time.perf_counter()

    if dem is None:
        _say(progress, f"1/5 DEM reference run of {scn.name} (pour, settle, drain) -> {out / 'dem'}")
        run(scn, out / "dem", progress=progress, figures=False, threads=threads)
        dem = out / "dem"
    else:
        _say(progress, f"1/5 reference: {dem}")
    _say(progress, "2/5 measuring the reference")
    probe = open_source(dem, **(source_options or {}))
    first = probe.trajectory[0]
    box = np.asarray(first.box)
    width = float(box[0, 1] - box[0, 0])
    fill = bed_height(first)
    geo = probe.geometry
    orifice = float(geo.orifice_width if geo.orifice_width else scn.orifice.width)
    from .analyze import _times
    times = _times(probe.trajectory)
    duration, interval = float(times[-1] - times[0]), float(np.median(np.diff(times)))
    opts = comparison_options(fill, width, orifice).resolved(geo, len(probe.trajectory))
    runs = {"dem": _measure_run("dem", dem, opts, progress, **(source_options or {}))}
    ref = runs["dem"]
    ref.summary["orifice_shape"] = geo.orifice_shape or scn.orifice.shape

    _say(progress, "3/5 calibrating the void and spot models")
    cal = calibrate_from(ref, scn, kappa_spots=kappa_spots)

    common = dict(name=scn.name, width=width, fill=fill, orifice=orifice, duration=duration,
                  interval=interval, seed=scn.seed, bands=scn.bands.count, units=scn.units,
                  spot=scn.spot, calibration=cal)
    for k, model in enumerate(("spot", "void")):
        _say(progress, f"4/5 {model} run ({k + 1}/2) -> {out / model}")
        s = model_scenario(model, **common)
        run(s, out / model, progress=progress, figures=False)
        runs[model] = _measure_run(model, out / model, opts, progress)
        runs[model].summary = json.loads((out / model / "summary.json").read_text())

    _say(progress, "5/5 report")
    table = comparison_table(runs)
    figs = draw_figures(runs, out, opts) if figures else {}
    data = {"siloflow": __version__, "scenario": scn.name, "reference": str(dem),
            "geometry": {"width": width, "fill_height": fill, "orifice_width": orifice,
                         "reference_orifice": ref.summary["orifice_shape"], "depth": ref.depth,
                         "duration_tau": duration, "snapshot_interval_tau": interval},
            "options": {"heights": list(opts.heights), "window": list(opts.window),
                        "window_x": list(opts.window_x), "cutoff": opts.cutoff, "overlap": opts.overlap},
            "calibration": cal.as_dict(),
            "spot_relax": {"on": scn.spot.relax, "strength": scn.spot.relax_strength, "reach": scn.spot.relax_reach},
            "models": {row["key"]: row for row in _table_json(table)},
            "figures": {k: v.name for k, v in figs.items()},
            "total_wall_s": time.perf_counter() - t0}
    (out / MARKER).write_text(json.dumps(data, indent=1, default=_json_default) + "\n", encoding="utf-8")
    md, page = write_report(out, data, cal, table, figs, runs)
    return CompareResult(out, cal, runs, table, data, md, page, figs)


def calibrate_from(ref: ModelRun, scn: Scenario, kappa_spots: int = 100_000) -> Calibration:
    """SPEC.md §6 from a measured reference run (:func:`siloflow.calibrate.calibrate`)."""
    from .theory import LATTICE_H

    res = ref.results
    for need in ("profile", "discharge", "diffusion"):
        if getattr(res, need) is None:
            raise InputError(f"{ref.path}: cannot calibrate, the reference's {need} was not measured "
                             f"({res.skipped.get(need, 'no data')})")
    vp, q, dif = res.profile, res.discharge, res.diffusion
    return calibrate(
        discharge=Value(q.rate, q.rate_err, "particles/tau"), reference_dimension=ref.dimension,
        depth=ref.depth, phi_ref=ref.phi, phi_void=number_to_phi(1.0 / LATTICE_H),
        phi_spot=scn.particles.packing_fraction if scn.dimension == 2 else 0.80,
        heights=vp.heights, variance=vp.variance, variance_err=vp.variance_err,
        b_p=Value(dif.b_p, dif.b_p_err, "d"), spot_radius=scn.spot.radius, spot_dz=scn.spot.dz,
        spot_rule=scn.spot.rule, kappa_spots=kappa_spots)


def number_to_phi(n2: float) -> float:
    """2D packing fraction of ``n2`` unit disks per d² (the void lattice: 1/h)."""
    return n2 * math.pi / 4.0


# --------------------------------------------------------------------------- the table


def _q(value, error=float("nan"), unit="") -> Value:
    v = float(value) if value is not None else float("nan")
    e = float(error) if error is not None else float("nan")
    return Value(v, e, unit)


def model_figures(run: ModelRun) -> dict:
    """The comparison's numbers for one run, each a :class:`Value`."""
    from .calibrate import fit_profile_width

    res = run.results
    q, vp, dif, nb, pk = res.discharge, res.profile, res.diffusion, res.neighbours, res.packing
    n = number_density(run.phi, run.dimension)
    flux_factor = 1.0 / (n * (run.depth if run.dimension == 3 else 1.0))
    try:
        b = fit_profile_width(vp.heights, vp.variance, vp.variance_err)
    except ValueError:
        b = Value(float("nan"))
    return {
        "discharge": _q(q.rate, q.rate_err, "particles/τ"),
        "bulk_flux": _q(q.rate * flux_factor, q.rate_err * flux_factor, "d²/τ per d of depth"),
        "b": Value(b.value, b.error, "d"),
        "b_p": _q(dif.b_p, dif.b_p_err, "d"),
        "Pe": _q(dif.Pe, dif.Pe_err, ""),
        "kept": _q(100 * nb.kept, 100 * nb.kept_err, "%"),
        "overlap": _q(100 * pk.mean_overlap_fraction, 100 * pk.mean_overlap_fraction_err, "%"),
        "phi": _q(run.phi, pk.mean_packing_fraction_err if np.isfinite(pk.mean_packing_fraction) else None, ""),
        "particles": _q(run.n_particles),
    }


ROWS = [("discharge", "discharge", "particles/τ"),
        ("bulk_flux", "bulk flux Q / (n · depth), matched by the calibration", "d²/τ"),
        ("b", "b: growth of the velocity-profile variance, var = 2 b z + c", "d"),
        ("b_p", "b_p: particle diffusion length", "d"),
        ("Pe", "Pe = d / b_p", ""),
        ("kept", "neighbours kept across the window", "%"),
        ("overlap", "particles overlapping a neighbour by > 0.1 d", "%"),
        ("phi", "packing fraction (bulk)", ""),
        ("particles", "particles", ""),
        ("wall", "wall time of the drainage run", "s"),
        ("speedup", "speed-up over DEM", "×")]


def comparison_table(runs: dict) -> list[dict]:
    """One entry per model: its :func:`model_figures`, wall time and speed-up over DEM."""
    dem_wall = runs["dem"].wall_s
    table = []
    for key in MODELS:
        r = runs[key]
        f = model_figures(r)
        f["wall"] = _q(r.wall_s, None, "s")
        f["speedup"] = _q(dem_wall / r.wall_s if dem_wall and r.wall_s else None, None, "×")
        table.append({"key": key, "label": LABELS[key], "dimension": r.dimension, "path": r.path, "values": f})
    return table


def _table_json(table):
    return [{"key": t["key"], "label": t["label"], "dimension": t["dimension"], "path": t["path"],
             **{k: v.as_dict() for k, v in t["values"].items()}} for t in table]


def _json_default(o):
    if isinstance(o, (np.floating, np.integer)):
        return o.item()
    if isinstance(o, Path):
        return str(o)
    raise TypeError(type(o))


def _cell(v: Value, key: str) -> str:
    if not math.isfinite(v.value):
        return "not recorded" if key in ("wall", "speedup") else "n/a"
    if key == "particles":
        return f"{v.value:.0f}"
    if key == "wall":
        return f"{v.value:.3g}"
    if key == "speedup":
        return f"{v.value:.3g}"
    return v.text(".4g" if key in ("discharge", "bulk_flux", "phi") else ".3g")


# --------------------------------------------------------------------------- figures


def drained_fraction(frame, n0: int) -> float:
    return 1.0 - int(frame.present.sum()) / n0 if n0 else 0.0


def equal_drained_frames(runs: dict) -> tuple[float, dict]:
    """For each run, the frame whose drained fraction of the initial particles is closest to
    the smallest final drained fraction among the runs (so every panel can reach it)."""
    from .analyze import _times

    fractions = {}
    for key, r in runs.items():
        traj = r.source.trajectory
        n0 = int(traj[0].present.sum())
        fractions[key] = np.array([drained_fraction(f, n0) for f in traj])
    target = min(float(f[-1]) for f in fractions.values())
    picks = {}
    for key, f in fractions.items():
        k = int(np.argmin(np.abs(f - target)))
        picks[key] = (k, float(f[k]), float(_times(runs[key].source.trajectory)[k]))
    return target, picks


def draw_figures(runs: dict, out: Path, opts: Options) -> dict:
    """The comparison's figures (figures.py's helpers): mixing snapshots at equal drained
    amount, velocity profiles at two heights, diffusion against distance dropped, packing
    validity over time."""
    from .figures import diffusion_figure, snapshots_figure

    files = {}
    target, picks = equal_drained_frames(runs)
    panels = [(f"{LABELS[k]}, {100 * picks[k][1]:.3g} % drained", runs[k].source.trajectory[picks[k][0]]) for k in MODELS]
    files["mixing"] = snapshots_figure(panels, out / "compare_mixing.png",
                                       title=f"Colour bands at equal drained amount (≈ {100 * target:.3g} % of the particles)")
    files["profiles"] = profiles_figure(runs, out / "compare_profiles.png")
    files["diffusion"] = diffusion_figure([(LABELS[k], runs[k].results.diffusion) for k in MODELS],
                                          out / "compare_diffusion.png", log=True,
                                          title=f"Diffusion through the window z = {opts.window[0]:g}–{opts.window[1]:g} d")
    files["packing"] = packing_time_figure(runs, out / "compare_packing.png")
    return files


def profiles_figure(runs: dict, path) -> Path:
    """Downward velocity against x at two heights (the second and last of the fit heights),
    the three models in each panel."""
    from .figures import _errorbar, _finish, _matplotlib

    plt = _matplotlib()
    heights = runs["dem"].results.profile.heights
    pick = [1, len(heights) - 1] if len(heights) > 2 else list(range(len(heights)))
    fig, axes = plt.subplots(1, len(pick), figsize=(5.4 * len(pick), 4.2), squeeze=False)
    for ax, k in zip(axes[0], pick):
        for c, key in enumerate(MODELS):
            vp = runs[key].results.profile
            _errorbar(ax, vp.x, vp.v_down[k], vp.v_down_err[k], fmt="o-", ms=2.5, lw=0.9, color=f"C{c}",
                      label=f"{LABELS[key]}: var {vp.variance[k]:.3g} d²")
        ax.set_xlabel("x / d")
        ax.set_ylabel("downward velocity / (d/τ)")
        ax.set_title(f"z = {heights[k]:.3g} d", fontsize=9)
    return _finish(fig, axes, path, "Velocity profiles of the three models")


def packing_time_figure(runs: dict, path) -> Path:
    """Packing validity against time: particles overlapping a neighbour (%) and the bulk
    packing fraction, the three models on the same axes."""
    from .figures import _errorbar, _finish, _matplotlib

    plt = _matplotlib()
    fig, (a, b) = plt.subplots(1, 2, figsize=(10.5, 4.2))
    for c, key in enumerate(MODELS):
        pk = runs[key].results.packing
        _errorbar(a, pk.times, 100 * pk.overlap_fraction, 100 * pk.overlap_fraction_err, fmt="o-", ms=2.5,
                  lw=0.9, color=f"C{c}", label=f"{LABELS[key]}: mean {100 * pk.mean_overlap_fraction:.3g} %")
        b.plot(pk.times, pk.packing_fraction, "o-", ms=2.5, lw=0.9, color=f"C{c}",
               label=f"{LABELS[key]} ({runs[key].dimension}D)")
    thr = runs["dem"].results.packing.threshold
    a.set_xlabel("t / τ")
    a.set_ylabel(f"particles overlapping > {thr:g} d / %")
    a.set_title("overlap fraction", fontsize=9)
    b.set_xlabel("t / τ")
    b.set_ylabel("bulk packing fraction (2D: area, 3D: volume)")
    b.set_title("packing fraction", fontsize=9)
    return _finish(fig, (a, b), path, "Packing validity over time")


# --------------------------------------------------------------------------- report


def _calibration_rows(cal: Calibration, ref: ModelRun) -> list[tuple[str, str, str]]:
    depth = f"{ref.depth:g} d" if ref.depth else "—"
    return [
        ("reference discharge Q_ref", cal.discharge_ref.text(".4g") + " particles/τ",
         f"{ref.dimension}D reference, depth {depth}, packing fraction {cal.phi_ref:.3g}"),
        ("void injection rate", cal.void_rate.text(".4g") + " voids/τ",
         "Q_2D = Q_ref / depth · n_2D / n_ref, n_2D = 1/h = 1.155 per d² (the lattice)"),
        ("spot discharge", cal.spot_discharge.text(".4g") + " particles/τ",
         "the same, n_2D of the spot packing"),
        ("b of the reference", cal.b_ref.text() + " d", "fit of var = 2 b z + c over the profile heights"),
        ("spot b_s", cal.b_s.text() + " d", "= b of the reference"),
        ("void b", f"{cal.b_void:.3g} d (fixed)",
         f"the lattice's d_x²/(2h): {cal.b_mismatch:.3g} × the reference's — not calibratable"),
        ("reference b_p", cal.b_p_ref.text() + " d", "particle diffusion through the window"),
        ("kappa", cal.kappa.text(), "siloflow.theory.spot_kappa, 2D, for b_s and the spot rule"),
        ("spot w", cal.w.text(), "w = b_p / (kappa b_s)"),
    ]


def _markdown_table(header, rows) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    lines += ["| " + " | ".join(r) + " |" for r in rows]
    return "\n".join(lines)


def _model_rows(table) -> list[list[str]]:
    rows = []
    for key, what, unit in ROWS:
        rows.append([what + (f" ({unit})" if unit else "")] + [_cell(t["values"][key], key) for t in table])
    return rows


FIGURE_TITLES = {"mixing": "Mixing: colour bands at equal drained amount",
                 "profiles": "Velocity profiles at two heights",
                 "diffusion": "Diffusion against distance dropped (left) and time (right)",
                 "packing": "Packing validity over time"}


def write_report(out: Path, data: dict, cal: Calibration, table, figs: dict, runs: dict) -> tuple[Path, Path]:
    """``report.md`` (figures linked) and ``report.html`` (figures embedded as base64)."""
    ref = runs["dem"]
    g = data["geometry"]
    intro = (f"Scenario **{data['scenario']}**; reference `{data['reference']}` ({ref.dimension}D, "
             f"{ref.n_particles} particles, {g['duration_tau']:.4g} τ of drainage). The void and spot runs are 2D "
             f"on its (x, z) geometry: width {g['width']:.4g} d, fill height {g['fill_height']:.4g} d (the reference's "
             f"bed), a slit of {g['orifice_width']:.4g} d (the reference's orifice: {g['reference_orifice']}), "
             f"snapshots every {g['snapshot_interval_tau']:.3g} τ. All three are measured the same way: profiles at "
             f"z = {', '.join(f'{h:g}' for h in data['options']['heights'])} d, the window "
             f"z = {data['options']['window'][0]:g}–{data['options']['window'][1]:g} d, "
             f"|x| < {data['options']['window_x'][1]:g} d.")
    mapping = ("Discharge mapping: the 2D runs move the same bulk per unit depth as the reference, "
               "Q_2D = Q_3D / depth · n_2D / n_3D (n the particle number densities: a layer one particle "
               "diameter deep at the 2D packing's density), so their mean velocities match the reference's.")
    model_header = ["quantity"] + [t["label"] for t in table]
    relax = data["spot_relax"]
    cal_rows = _calibration_rows(cal, ref) + [
        ("spot relaxation", f"on: strength {relax['strength']:g}, reach {relax['reach']:g} d" if relax["on"]
         else "off (the basic model)", "spot.relax, SPEC.md §7: keeps the spot packing valid")]
    notes = [f"- {n}" for n in cal.notes]
    md = [f"# siloflow compare: {data['scenario']}", "", intro, "", mapping, "", "## Calibration (SPEC.md §6)", "",
          _markdown_table(["quantity", "value", "how"], cal_rows), ""] + notes + [
          "", "## The three models", "", _markdown_table(model_header, _model_rows(table)), "",
          "Errors are one standard error (blocks of frames or of tracks). Wall time: the drainage run only "
          "(DEM without its pouring and settling).", ""]
    for key, path in figs.items():
        md += [f"## {FIGURE_TITLES.get(key, key)}", "", f"![{key}]({path.name})", ""]
    md_path = out / "report.md"
    md_path.write_text("\n".join(md), encoding="utf-8")

    def html_table(header, rows):
        head = "".join(f"<th>{html.escape(h)}</th>" for h in header)
        body = "".join("<tr>" + "".join(f"<td>{html.escape(c)}</td>" for c in r) + "</tr>" for r in rows)
        return f"<table><thead><tr>{head}</tr></thead><tbody>{body}</tbody></table>"

    parts = [f"<h1>siloflow compare: {html.escape(data['scenario'])}</h1>",
             f"<p>{html.escape(intro).replace('**', '')}</p>", f"<p>{html.escape(mapping)}</p>",
             "<h2>Calibration (SPEC.md §6)</h2>", html_table(["quantity", "value", "how"], cal_rows)]
    if cal.notes:
        parts.append("<ul>" + "".join(f"<li>{html.escape(n)}</li>" for n in cal.notes) + "</ul>")
    parts += ["<h2>The three models</h2>", html_table(model_header, _model_rows(table)),
              "<p>Errors are one standard error (blocks of frames or of tracks). Wall time: the drainage run only "
              "(DEM without its pouring and settling).</p>"]
    for key, path in figs.items():
        b64 = base64.b64encode(Path(path).read_bytes()).decode("ascii")
        parts += [f"<h2>{html.escape(FIGURE_TITLES.get(key, key))}</h2>",
                  f'<img alt="{key}" src="data:image/png;base64,{b64}">']
    style = ("body{font-family:sans-serif;max-width:1150px;margin:2em auto;line-height:1.4}"
             "table{border-collapse:collapse;margin:1em 0}td,th{border:1px solid #bbb;padding:4px 8px;text-align:left}"
             "th{background:#eee}img{max-width:100%}")
    page = (f"<!DOCTYPE html><html><head><meta charset=\"utf-8\"><title>siloflow compare: "
            f"{html.escape(data['scenario'])}</title><style>{style}</style></head><body>"
            + "\n".join(parts) + f"<p><small>siloflow {__version__}</small></p></body></html>\n")
    html_path = out / "report.html"
    html_path.write_text(page, encoding="utf-8")
    return md_path, html_path


def demo(out="runs/demo", *, threads: int | None = None, force: bool = True, progress: bool = True) -> CompareResult:
    """``compare`` on the built-in ``demo-silo`` (a few minutes on 2 cores). ``out`` may hold a
    previous comparison, or a previous siloflow run (what ``make demo`` wrote before it ran the
    comparison): with ``force`` either is replaced."""
    from .run import RUN_MARKER, prepare_out_dir

    out = Path(out)
    if force and (out / RUN_MARKER).is_file() and not (out / MARKER).exists():
        prepare_out_dir(out, True)            # an old run directory: replaced, as run --force does
    return compare("demo-silo", out, threads=threads, force=force, progress=progress)


def print_comparison(res: CompareResult) -> None:
    """The calibration and the three models in a few lines, and where the report is."""
    c = res.calibration
    print(f"calibration: void rate {c.void_rate.text('.4g')} /tau, spot discharge {c.spot_discharge.text('.4g')} /tau, "
          f"b_s {c.b_s.text()} d (void b {c.b_void:.3g} d), w {c.w.text()} (kappa {c.kappa.text()})")
    for note in c.notes:
        print(f"  note: {note}")
    for t in res.table:
        v = t["values"]
        print(f"  {t['label']:<18} Q {_cell(v['discharge'], 'discharge'):>16}  b {_cell(v['b'], 'b'):>14} d  "
              f"b_p {_cell(v['b_p'], 'b_p'):>18} d  kept {_cell(v['kept'], 'kept'):>12} %  "
              f"speed-up {_cell(v['speedup'], 'speedup')}")
    print(f"report: {res.report_html}")
    print(f"        {res.report_md}")
