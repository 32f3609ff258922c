"""The whole report of docs/measurements.md §5 on one trajectory: what ``siloflow analyze`` runs.

Works on any model's H5MD run (a run directory or its ``trajectory.h5``) and on LAMMPS or
LIGGGHTS text dumps (a file or a ``dump.silo.*`` glob). Window positions, heights, test regions
and slices default to places taken from the container (the chapter's, scaled to it) and can be
set in :class:`~siloflow.analysis.Options`; :func:`~siloflow.analysis.measure` does the measuring,
this module the writing and the summary.

    >>> from siloflow.report.analyze import analyze
    >>> from siloflow.analysis import Options
    >>> report = analyze("runs/demo", options=Options(heights=[20.0, 60.0]))   # doctest: +SKIP
    >>> report.data["diffusion"]["b_p"]          # {"value": ..., "error": ..., "unit": "d"}  # doctest: +SKIP
    >>> print("\\n".join(report.summary))                                         # doctest: +SKIP

Output: ``OUT/analysis.json`` (every measured number as ``{"value", "error", "unit"}``, curves as
lists with errors), ``OUT/analysis.npz`` (the mean-field grid and the packing maps) and PNG
figures. Units: lengths d, times tau; physical values (mm/s, kg/s) where the run gives ``d`` and
the material density (H5MD ``/parameters`` attributes ``d_m``, ``density_kg_m3``, ``tau_s``) or
the caller does (``d``, ``density``). Dumps whose particle diameter is not 1 are rescaled to
units of their diameter, with ``tau = sqrt(d / g)`` (``g`` = 9.81 for SI dumps, whose diameter
is under 0.1; otherwise 1). ``--d``, ``--density`` or ``--timestep`` differing from what the
input records (H5MD ``/parameters``, a dump's sidecar) still win, with a warning on stderr and
in the report's ``notes``. Without ``out``, a file in a run's folder other than its
``trajectory.h5`` (an export) is analysed into ``FILE.analysis/`` beside it
(:func:`~siloflow.io.source.default_out_dir`), leaving the run's own analysis as it was.
"""

from __future__ import annotations

import math
import os
import shutil
import sys
import tempfile
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

# FIGURES: every figure analyze writes; those of an earlier analysis in the same folder that this
# one does not write again (--no-figures, or an analysis skipped this time) are removed with it,
# so that the folder's figures are analysis.json's
from siloflow.analysis.suite import FIGURES, Options, Results, check_options, measure, near_orifice
from siloflow.analysis.packing import MIN_G_CENTRES
from siloflow.analysis.correlation import shared_squares as squares_share
from siloflow.errors import InputError
from siloflow.interrupt import deferred_interrupt
from siloflow.io.atomic import json_text, make_out_dir, write_npz, write_text
from siloflow.io.source import Source, open_source
from siloflow.io.trajectory import frame_times


def _v(x):
    """A JSON number: finite float or None."""
    if x is None:
        return None
    try:
        x = float(x)
    except (TypeError, ValueError):
        return None
    return x if math.isfinite(x) else None


def quantity(value, error, unit: str, why: str = "") -> dict:
    """A number for analysis.json: ``why`` goes beside a value that could not be measured."""
    out = {"value": _v(value), "error": _v(error), "unit": unit}
    if why and out["value"] is None:
        out["why"] = why
    return out


def series(values, errors=None, unit: str = "") -> dict:
    out = {"values": [_v(v) for v in np.ravel(values)], "unit": unit}
    if errors is not None:
        out["errors"] = [_v(e) for e in np.ravel(errors)]
    return out


def report(src: Source, res: Results) -> dict:
    """The JSON-ready report of a :class:`Results`."""
    o, geo, u = res.options, src.geometry, src.units
    traj = src.trajectory
    times = frame_times(traj)
    data: dict = {
        "input": src.path,
        "model": geo.model,
        "dimension": geo.dimension,
        "frames": len(traj),
        "time_range": {"values": [_v(times[0]), _v(times[-1])], "unit": "tau"},
        "geometry": {k: v for k, v in asdict(geo).items()},
        "units": {"d_m": u.d_m, "density_kg_m3": u.density_kg_m3, "tau_s": u.tau_s, "source": u.source},
        "settings": _settings(o, geo.dimension),
        "notes": src.notes,
        "skipped": dict(res.skipped),
    }
    speed, mass = u.speed, u.mass_kg
    if res.discharge is not None:
        q = res.discharge
        d = {"rate": quantity(q.rate, q.rate_err, "particles/tau"), "source": res.discharge_source,
             "particles": _v(q.events), "duration": quantity(q.duration, None, "tau"),
             "window": {"values": [_v(q.times[0]), _v(q.times[-1])], "unit": "tau"}}
        if q.stopped is not None:
            d["flow_stopped"] = quantity(q.stopped, None, "tau")
        if u.tau_s:
            d["rate_per_s"] = quantity(q.rate / u.tau_s, q.rate_err / u.tau_s, "particles/s")
        if mass and u.tau_s:
            f = mass / u.tau_s
            d["rate_kg_s"] = quantity(q.rate * f, q.rate_err * f, "kg/s")
        data["discharge"] = d
    if res.profile is not None:
        vp = res.profile
        prof = {"x": series(vp.x, unit="d"), "slab_thickness": quantity(vp.thickness, None, "d"),
                "heights": []}
        if u.d_m:
            prof["x_mm"] = series(vp.x * u.d_m * 1e3, unit="mm")
        for k, z in enumerate(vp.heights):
            peak = int(np.argmax(vp.v_down[k]))
            h = {"z": quantity(z, None, "d"),
                 "v_down": series(vp.v_down[k], vp.v_down_err[k], "d/tau"),
                 "samples": series(vp.counts[k], unit="particle samples"),
                 "centre": quantity(vp.mean_x[k], vp.mean_x_err[k], "d"),
                 "variance": quantity(vp.variance[k], vp.variance_err[k], "d^2"),
                 "peak_v_down": quantity(vp.v_down[k, peak], vp.v_down_err[k, peak], "d/tau")}
            if speed:
                h["v_down_mm_s"] = series(vp.v_down[k] * speed, vp.v_down_err[k] * speed, "mm/s")
                h["peak_v_down_mm_s"] = quantity(vp.v_down[k, peak] * speed, vp.v_down_err[k, peak] * speed, "mm/s")
                h["z_mm"] = quantity(z * u.d_m * 1e3, None, "mm")
            prof["heights"].append(h)
        data["velocity_profiles"] = prof
    if res.mean_field is not None:
        mf = res.mean_field
        vz = mf.velocity[..., -1]
        k = np.unravel_index(int(np.nanargmin(np.where(mf.counts > 0, vz, np.inf))), vz.shape)
        data["mean_field"] = {
            "file": "analysis.npz", "cell": quantity(mf.cell, None, "d"),
            "shape": list(mf.shape), "folded_axes": ["xyz"[a] if geo.dimension == 3 else "xz"[a] for a in mf.axes],
            "samples": mf.n_samples,
            "fastest_downward": quantity(-vz[k], mf.velocity_err[k][-1], "d/tau"),
            "fastest_at": {"values": [float(c[i]) for c, i in zip(mf.centres, k)], "unit": "d"}}
    if res.correlations:
        data["correlations"] = [correlation_item(name, centre, vc, geo.dimension)
                                for name, centre, vc in res.correlations]
    if res.displacement_correlations:
        data["displacement_correlations"] = [correlation_item(name, centre, vc, geo.dimension)
                                             for name, centre, vc in res.displacement_correlations]
    if res.diffusion is not None:
        df = res.diffusion
        data["diffusion"] = {
            "window": df.window.as_dict(), "detrend": df.detrend, "tracks": df.tracks,
            "b_p": quantity(df.b_p, df.b_p_err, "d", df.b_p_why), "Pe": quantity(df.Pe, df.Pe_err, "", df.b_p_why),
            "D_t": quantity(df.D_t, df.D_t_err, "d^2/tau"),
            "dh": series(df.dh, unit="d"), "variance": series(df.variance, df.variance_err, "d^2"),
            "samples": series(df.samples, unit="samples"),
            "lag": series(df.lag, unit="tau"), "time_variance": series(df.time_variance, df.time_variance_err, "d^2")}
    if res.neighbours is not None:
        nb = res.neighbours
        data["neighbours"] = {
            "window": nb.window.as_dict(), "cutoff": quantity(nb.cutoff, None, "d"),
            "kept": quantity(nb.kept, nb.kept_err, "fraction of initial neighbours"),
            "min_drop": quantity(nb.min_drop, None, "d"), "crossings": nb.crossings,
            "initial_neighbours": quantity(nb.initial_neighbours, None, "neighbours"), "tracks": nb.tracks,
            "dh": series(nb.dh, unit="d"), "fraction": series(nb.fraction, nb.fraction_err, "fraction")}
    if res.packing is not None:
        pk = res.packing
        first, second = pk.g_peaks()
        data["packing"] = {
            "threshold": quantity(pk.threshold, None, "d"),
            "times": series(pk.times, unit="tau"),
            "overlap_fraction": series(pk.overlap_fraction, pk.overlap_fraction_err, "fraction of particles"),
            "mean_overlap_fraction": quantity(pk.mean_overlap_fraction, pk.mean_overlap_fraction_err, "fraction of particles"),
            "max_overlap": series(pk.max_overlap, unit="d"),
            "near_orifice": {"region": {"values": [[_v(a) for a in r] for r in near_orifice(geo)], "unit": "d"},
                             "overlap_fraction": series(pk.region_overlap_fraction["near_orifice"],
                                                        unit="fraction of particles")},
            "packing_fraction": series(pk.packing_fraction, unit=""),
            "mean_packing_fraction": quantity(pk.mean_packing_fraction, pk.mean_packing_fraction_err, ""),
            "nearest_neighbour_mean": quantity(pk.nn_mean, pk.nn_mean_err, "d"),
            "nearest_neighbour": {"edges": series(pk.nn_edges, unit="d"), "density": series(pk.nn_density, unit="1/d")},
            "g": {"r": series(pk.r, unit="d"), "g": series(pk.g, pk.g_err, ""),
                  "peaks": [peak_item(p) for p in (first, second)]},
            "bulk_region": None if pk.region is None else {"values": pk.region.tolist(), "unit": "d"},
            "maps": "analysis.npz (overlap_map, packing_map, map_x_edges, map_z_edges)"}
    return data


def correlation_item(name: str, centre, vc, dimension: int) -> dict:
    """One test region's C(r) and the spot-model fits: ``spot_fit`` is ``A C_spot(r; R_s)`` over
    r >= 1 d (the amplitude free), ``spot_radius_fit_unit_amplitude`` the fit with C(0) = 1 forced
    over every bin, kept to show how far the contact value pulls it."""
    fit = vc.fit_spot_radius(dimension)
    unit = vc.fit_spot_radius(dimension, r_min=0.0, amplitude=False)
    return {"slice": name, "y_range": None if vc.y_range is None else [_v(y) for y in vc.y_range],
            "velocity": vc.velocity,
            "centre": {"values": list(centre), "unit": "d"}, "side": quantity(vc.side, None, "d"),
            "r": series(vc.r, unit="d"), "r_mean": series(vc.r_mean, unit="d"),
            "C": series(vc.C, vc.C_err, ""),
            "pairs": series(vc.pairs, unit="pairs"),
            "particles_per_sample": _v(vc.n_particles),
            "u_variance": quantity(vc.variance, vc.variance_err, "(d/tau)^2"),
            "spot_fit": {"radius": quantity(fit.radius, fit.radius_err, "d"),
                         "amplitude": quantity(fit.amplitude, fit.amplitude_err, ""), "r_min": 1.0},
            "spot_radius_fit_unit_amplitude": quantity(unit.radius, unit.radius_err, "d")}


def peak_item(p) -> dict:
    return {"position": quantity(p.position, p.position_err, "d"), "height": quantity(p.height, p.height_err, "")}


def _settings(o: Options, dimension: int) -> dict:
    d = asdict(o)
    for k, v in list(d.items()):
        if isinstance(v, float) and not math.isfinite(v):
            d[k] = None
        elif isinstance(v, (list, tuple)):
            d[k] = [[_v(a) for a in x] if isinstance(x, (list, tuple)) else _v(x) for x in v]
    d["slices"] = [name for name, _ in o.slices(dimension)]
    return d


def arrays(res: Results) -> dict:
    """The grids for ``analysis.npz``."""
    out = {}
    if res.mean_field is not None:
        mf = res.mean_field
        out["mean_velocity"] = mf.velocity
        out["mean_velocity_err"] = mf.velocity_err
        out["mean_velocity_counts"] = mf.counts
        for k, e in enumerate(mf.edges):
            out[f"mean_velocity_edges_{k}"] = e
    if res.packing is not None:
        pk = res.packing
        out["overlap_map"], out["packing_map"] = pk.overlap_map, pk.packing_map
        out["map_x_edges"], out["map_z_edges"] = pk.map_edges
    return out


def frames_line(src: Source, data: dict) -> str:
    """The frames analysed and their times: ``21 frames (t = 0–20 tau)``, or where --start/--stop
    leave some out, ``1 of 21 frames (t = 20 tau, of 0–20 tau)``."""
    t0, t1 = data["time_range"]["values"]
    settings = data.get("settings") or {}
    start, stop = settings.get("start"), settings.get("stop")      # None: open (infinite)
    times = np.asarray(frame_times(src.trajectory), dtype=float)
    used = times[(times >= (-math.inf if start is None else start)) & (times <= (math.inf if stop is None else stop))]
    if len(used) == len(times) or not len(used):
        return f"{len(times)} frames (t = {t0:.4g}–{t1:.4g} tau)"
    span = f"{used[0]:.4g}" if used[0] == used[-1] else f"{used[0]:.4g}–{used[-1]:.4g}"
    return f"{len(used)} of {len(times)} frames (t = {span} tau, of {t0:.4g}–{t1:.4g} tau)"


def summary_lines(src: Source, data: dict) -> list[str]:
    """A short human-readable summary for the terminal."""
    def pm(q, fmt=".3g", scale=1.0, unit=""):
        if q is None or q.get("value") is None:
            return "n/a"                                   # (and no unit: "n/a %" reads as a number)
        v = q["value"] * scale
        e = q.get("error")
        return (f"{v:{fmt}} ± {e * scale:.2g}" if e is not None else f"{v:{fmt}}") + unit

    t0, t1 = data["time_range"]["values"]
    geo = src.geometry
    lines = [f"{src.path}: {geo.model or 'unknown'} model, {geo.dimension}D, {frames_line(src, data)}"]
    lines += [f"  note: {n}" for n in src.notes]
    if "discharge" in data:
        d = data["discharge"]
        extra = f"  ({pm(d['rate_kg_s'])} kg/s)" if "rate_kg_s" in d else ""
        w0, w1 = d["window"]["values"]
        if w0 > t0 or w1 < t1:
            extra += f", over t = {w0:.4g}–{w1:.4g} tau" + (" (the run's start-up left out)" if "start-up" in d["source"] else "")
        if "flow_stopped" in d:
            extra += (f"; the flow stopped at t = {d['flow_stopped']['value']:.4g} tau (emptied or jammed): a mean over "
                      "flow and standstill, --stop sets the window")
        lines.append(f"  discharge        {pm(d['rate'], '.4g')} particles/tau{extra}")
    if "velocity_profiles" in data:
        for h in data["velocity_profiles"]["heights"]:
            mm = f" = {pm(h['peak_v_down_mm_s'])} mm/s" if "peak_v_down_mm_s" in h else ""
            lines.append(f"  profile z={h['z']['value']:<6g} peak {pm(h['peak_v_down'])} d/tau{mm}, "
                         f"variance {pm(h['variance'])} d^2")
    if "diffusion" in data:
        d = data["diffusion"]
        w = d["window"]
        lines.append(f"  diffusion        b_p = {pm(d['b_p'])} d, Pe = {pm(d['Pe'])}  (window z {w['z'][0]:g}–"
                     f"{w['z'][1]:g} d, {d['tracks']} tracks)")
    if "neighbours" in data:
        d = data["neighbours"]
        lines.append(f"  neighbours       {pm(d['kept'], '.3g', 100, ' %')} kept over >= {d['min_drop']['value']:.3g} d "
                     f"({d['crossings']} crossings, {pm(d['initial_neighbours'])} initial)")
    if "packing" in data:
        d = data["packing"]
        lines.append(f"  packing          overlapping {pm(d['mean_overlap_fraction'], '.3g', 100, ' %')} "
                     f"(> {d['threshold']['value']:g} d), packing fraction {pm(d['mean_packing_fraction'])}, "
                     f"nearest neighbour {pm(d['nearest_neighbour_mean'])} d")
        p1, p2 = d["g"]["peaks"]
        lines.append(f"  g(r) peaks       {pm(p1['position'])} d (g = {pm(p1['height'])}), "
                     f"{pm(p2['position'])} d (g = {pm(p2['height'])})")
    for key, what in (("correlations", ""), ("displacement_correlations", " (displacements)")):
        if key in data:
            parts = [f"{c['slice']} ({c['centre']['values'][0]:g}, {c['centre']['values'][1]:g}): "
                     f"R_s {pm(c['spot_fit']['radius'])} d, A {pm(c['spot_fit']['amplitude'])}" for c in data[key]]
            lines.append(f"  C(r) spot fit{what} " + "; ".join(parts))
    for name, why in data["skipped"].items():
        lines.append(f"  skipped {name}: {why}")
    return lines


def stale_figures(out_dir: Path, written) -> list[Path]:
    """The figures an earlier analysis left in ``out_dir`` that this one, writing ``written``, did not."""
    return [out_dir / name for name in FIGURES if name not in set(written) and (out_dir / name).is_file()]


@dataclass
class Report:
    data: dict
    summary: list[str]
    results: Results
    source: Source
    files: list[Path]


def shared_squares(o: Options, src: Source) -> list[str]:
    """Notes on test squares that mostly cover the same particles (--regions close together, or
    a --side too large for the silo): their C(r) then repeat one another."""
    geo, regions = src.geometry, list(o.regions or ())
    pairs = squares_share(regions, o.side, (geo.x_centre - 0.5 * geo.width, geo.x_centre + 0.5 * geo.width),
                          (geo.z_floor, geo.z_floor + geo.fill_height))
    return [f"the test squares at ({regions[i][0]:g}, {regions[i][1]:g}) and ({regions[j][0]:g}, {regions[j][1]:g}) "
            f"(side {o.side:g} d) share {100 * f:.0f} % of what they cover of the container: their C(r) repeat "
            "one another; give --side or --regions" for i, j, f in pairs]


#: Below this many centres a frame, g(r) says so (its peaks then rest on a few particles' shells).
FEW_G_CENTRES = 50


def few_g_centres(res: Results) -> list[str]:
    """A note where g(r) had few centres: they lie r_max from the bulk region's ends in x and z
    (in y a 3D silo's shells are normalised instead), which a narrow or shallow silo leaves few of."""
    pk = res.packing
    if pk is None or not pk.g_centres_per_frame >= 0 or pk.g_centres_per_frame >= FEW_G_CENTRES:
        return []
    where = f"at least r_max = {pk.g_edges[-1]:.3g} d from the ends of the bulk region in x and z"
    total = pk.g_centres_per_frame * len(pk.times)
    if total == 0:
        return [f"g(r) not measured: no particle lies {where} (the silo is too narrow or shallow for it)"]
    if total < MIN_G_CENTRES:
        return [f"g(r)'s peaks not given: {total:.0f} centres in all frames (the particles {where}), fewer than "
                f"{MIN_G_CENTRES}"]
    return [f"g(r) rests on {pk.g_centres_per_frame:.3g} centres a frame (the particles {where}): its peaks are "
            "rough (a wider or taller silo, or more frames, give more)"]


def unused_y(o: Options, src: Source) -> list[str]:
    """Notes for the y ranges a 2D run, which has no y, leaves unused (they apply to 3D runs: with
    several inputs the same options serve both, so they are not refused); ``analyze`` also prints
    them as warnings on stderr."""
    if src.geometry.dimension != 2:
        return []
    given = [name for name, span in (("--window-y", o.window_y), ("--wall-slice", o.wall_slice),
                                     ("--bulk-slice", o.bulk_slice)) if span is not None]
    return [f"{', '.join(given)}: not used, the run is 2D (x, z) and has no y"] if given else []


def check_against_source(o: Options, src: Source, places: bool = False) -> None:
    """Raise InputError for options the trajectory cannot serve: a --start/--stop window that
    holds no frame, --heights outside the bed, and with ``places`` (the command line, where
    they were given) --regions outside the bed, or a --window, --window-x/-y or a 3D run's
    --wall-slice/--bulk-slice beside the container (each problem named at once). The library
    measures such places as empty instead."""
    times = frame_times(src.trajectory)
    problems = []
    if not ((times >= o.start) & (times <= o.stop)).any():
        problems.append(f"--start/--stop: {o.start:g}..{o.stop:g} holds none of the frames "
                        f"(t = {times[0]:.6g}..{times[-1]:.6g})")
    geo = src.geometry
    lo, hi = geo.z_floor, geo.z_floor + geo.fill_height
    outside = [h for h in o.heights if not lo <= h <= hi]
    if outside:
        problems.append(f"--heights: {', '.join(f'{h:g}' for h in outside)} outside the bed "
                        f"(z = {lo:g}..{hi:.4g})")
    if places:
        x0, x1 = geo.x_centre - 0.5 * geo.width, geo.x_centre + 0.5 * geo.width
        away = [f"{x:g}:{z:g}" for x, z in (o.regions or ()) if not (x0 <= x <= x1 and lo <= z <= hi)]
        if away:
            problems.append(f"--regions: {', '.join(away)} outside the bed (x = {x0:g}..{x1:g}, z = {lo:g}..{hi:.4g})")
        if o.window is not None and not (o.window[0] < hi and o.window[1] > lo):
            problems.append(f"--window: {o.window[0]:g}:{o.window[1]:g} misses the bed (z = {lo:g}..{hi:.4g})")
        if o.window_x is not None and not (o.window_x[0] < x1 and o.window_x[1] > x0):
            problems.append(f"--window-x: {o.window_x[0]:g}:{o.window_x[1]:g} misses the container (x = {x0:g}..{x1:g})")
        if geo.dimension == 3 and geo.depth:
            y0, y1 = geo.y_centre - 0.5 * geo.depth, geo.y_centre + 0.5 * geo.depth
            for option, span in (("--window-y", o.window_y), ("--wall-slice", o.wall_slice),
                                 ("--bulk-slice", o.bulk_slice)):
                if span is not None and not (span[0] < y1 and span[1] > y0):
                    problems.append(f"{option}: {span[0]:g}:{span[1]:g} misses the container (y = {y0:g}..{y1:g})")
    if problems:
        raise InputError(f"{src.path}: " + "; ".join(problems))


def analyze(path, *, options: Options | None = None, out=None, d: float | None = None,
            density: float | None = None, timestep: float | None = None, gravity: float | None = None,
            figures: bool = True, progress: bool = False, check_places: bool = False) -> Report:
    """Analyse one trajectory and write ``analysis.json``, ``analysis.npz`` and figures, removing
    the figures of an earlier analysis there that this one does not draw (:data:`FIGURES`).
    ``check_places``: refuse --regions and --window beside the bed (:func:`check_against_source`)."""
    src, opts = open_analysis(path, options=options, out=out, d=d, density=density, timestep=timestep,
                              gravity=gravity, check_places=check_places)
    return analyze_source(src, opts, figures=figures, progress=progress)


def open_analysis(path, *, options: Options | None = None, out=None, d: float | None = None,
                  density: float | None = None, timestep: float | None = None, gravity: float | None = None,
                  check_places: bool = False) -> tuple[Source, Options]:
    """The source and its resolved options, every check of :func:`analyze` done (InputError)
    and nothing written: so that several inputs are all checked before any is measured."""
    options = options or Options()
    check_options(options)
    src = open_source(path, d=d, density=density, timestep=timestep, gravity=gravity, out=out)
    for warning in src.warnings:            # also in the notes, but a wrong unit is easy to miss there
        print(f"siloflow: warning: {warning}", file=sys.stderr)
    opts = options.resolved(src.geometry, len(src.trajectory))
    check_options(opts)
    check_against_source(opts, src, places=check_places)
    unused = unused_y(opts, src)
    for line in unused:                     # an option given and not used: said where it is seen
        print(f"siloflow: warning: {line}", file=sys.stderr)
    src.notes += opts.region_notes + shared_squares(opts, src) + unused
    return src, opts


def analyze_source(src: Source, opts: Options, *, figures: bool = True, progress: bool = False) -> Report:
    """:func:`analyze` of a source that :func:`open_analysis` opened and checked."""
    res = measure(src, opts, progress=progress)
    src.notes += few_g_centres(res)
    data = report(src, res)
    make_out_dir(src.out_dir)
    # The figures are drawn aside and everything goes in together at the end: an analysis
    # stopped or failed on the way leaves the previous one whole (its JSON, arrays and figures).
    staging = Path(tempfile.mkdtemp(prefix=".siloflow-analysis-", dir=src.out_dir))
    try:
        if figures:
            from siloflow.plot.analyses import analysis_figures
            data["figures"] = analysis_figures(src, res, staging)
        # encoded first: an encoding problem leaves the previous analysis untouched
        text = json_text(data)
        with deferred_interrupt():
            for name in data.get("figures", {}).values():
                os.replace(staging / name, src.out_dir / name)
            write_npz(src.out_dir / "analysis.npz", arrays(res))
            write_text(src.out_dir / "analysis.json", text)    # the JSON, which names them, last
            for path in stale_figures(src.out_dir, data.get("figures", {}).values()):
                path.unlink(missing_ok=True)                   # an earlier analysis's, out of date
    finally:
        shutil.rmtree(staging, ignore_errors=True)
    files = [src.out_dir / f for f in ("analysis.json", "analysis.npz", *data.get("figures", {}).values())]
    return Report(data, summary_lines(src, data), res, src, files)
