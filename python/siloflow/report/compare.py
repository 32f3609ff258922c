"""The calibrated three-model comparison: what ``siloflow compare`` and ``siloflow demo`` run.

1. **Reference.** A DEM run of the scenario (into ``DIR/dem``), or an existing run given with
   ``--dem`` (a run directory, an H5MD file or LAMMPS dumps that
   :func:`siloflow.io.open_trajectory` reads).
2. **Calibration** (docs/calibration.md §6, :mod:`siloflow.report.calibrate`): the reference's discharge sets the
   void run's injection rate (matched bulk flux per unit depth: ``Q_2D = Q_3D / depth * n_2D /
   n_3D``) and the spot run's target discharge (the same for a 2D spot run; the reference's
   own for a 3D one), the growth of its velocity-profile variance with height
   (``var = 2 b z + c``) sets the spot model's ``b_s`` (the void model's ``b`` is the lattice's
   0.144 d: the mismatch is reported), and its particle diffusion ``b_p`` sets ``w`` through
   ``b_p = kappa w b_s`` (kappa of the spot run's dimension). The reference's C(r) gives the
   spot size it implies (``A C_spot(r; R_s)``), reported beside b_s.
3. **Runs.** The spot run is 3D for a 3D reference (``spot_dimension``, default): on the
   reference's own geometry (width, depth, orifice shape and width, reinsertion and its height,
   its bed as fill height, and its first frame as the start packing where the reference is an
   H5MD run), relaxed unless the scenario sets ``spot.relax = false``. The void run, and a 2D
   spot run (``spot_dimension=2``), are 2D on the reference's (x, z) geometry: its width, its
   bed height as fill height, a slit of its orifice's width (a circular orifice becomes a slit
   of the same width). All run for as long as the reference, with the same snapshot interval.
4. **Analyses.** All three measured with the same :class:`~siloflow.analysis.Options` (the same
   heights, window and thresholds), by :func:`siloflow.analysis.measure`.
5. **Report.** ``DIR/report.md`` and ``DIR/report.html`` (self-contained, figures embedded),
   ``DIR/compare.json`` (every number with its error), and the figures as PNG files.

    >>> from siloflow.report.compare import compare
    >>> result = compare("demo-silo", "runs/demo", threads=2)        # doctest: +SKIP
    >>> result.report_html                                            # doctest: +SKIP
"""

from __future__ import annotations

import json
import math
import shutil
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from siloflow import __version__
from siloflow.analysis import Options, measure
from siloflow.errors import InputError, RunError
from siloflow.io import frame_times, open_source
from siloflow.io.trajectory import pattern_files
from siloflow.io.atomic import write_json, write_text
from siloflow.plot.comparison import draw_figures
from siloflow.report import render
from siloflow.report.calibrate import Calibration, Value, calibrate
from siloflow.report.refine import refined_b_s, refined_w, relative_error, seed_mean, seed_sweep
from siloflow.report.table import LABELS, cell, comparison_table, model_rows, run_figures, table_json
from siloflow.run import (RUN_MARKER, finished_summary, prepare_out_dir, restore_out_dir, run, run_or_reuse,
                          set_aside_out_dir)
from siloflow.run.checkpoint import scenario_differences
from siloflow.scenario import Scenario, load_scenario, validate
from siloflow.theory import particle_volume

MARKER = "compare.json"          # a directory holding this is a finished comparison
INPUTS = "compare.inputs.json"   # ... and this one, written first, any comparison (safe to replace)
MEASURED = ("profile", "discharge", "diffusion", "neighbours", "packing", "correlation")
REFINED_DIR = "spot-refined"     # the second calibration pass's sweep (report.refine)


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
    refinement: dict | None = None


def _say(progress: bool, text: str) -> None:
    if progress:
        print(f"[compare] {text}", file=sys.stderr, flush=True)


def bed_height(frame) -> float:
    """Height of a bed's free surface: the 99th percentile of the centres plus a radius."""
    z = frame.positions[frame.present, -1]
    return float(np.percentile(z, 99.0)) + 0.5 if len(z) else float("nan")


def comparison_options(fill: float, width: float, orifice: float) -> Options:
    """The measurement places shared by the three runs, from the reference's bed height
    ``fill``, width and orifice width: profile heights from 0.1 to 0.5 of the fill (six, for the
    b fit); an observation window for diffusion and neighbours over 0.4–0.9 of the fill, as wide
    as the orifice on either side of the axis (at least an eighth of the width). The window sits
    high, above the orifice's shear zone; the diffusion's "flow" detrend (analysis.diffusion)
    follows the converging flow, so a spot run's b_p through it is kappa w b_s to a few per
    cent (docs/calibration.md §6.3)."""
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
    return n * particle_volume(dimension) / (area * fill)


#: File names taken for LAMMPS dumps in a --dem folder without trajectory.h5.
DUMP_PATTERNS = ("dump.*", "*.lammpstrj", "*.dump", "*.liggghts")


def reference_path(dem) -> str:
    """``--dem`` as :func:`~siloflow.io.open_trajectory` takes it: a run directory, an
    H5MD file, a dump file or glob — or a folder of LAMMPS dumps, which becomes the glob of the
    first of :data:`DUMP_PATTERNS` that matches files in it."""
    p = Path(dem)
    if p.is_dir() and not (p / "trajectory.h5").exists():
        for pattern in DUMP_PATTERNS:
            if any(f.is_file() and not f.name.endswith(".siloflow.json") for f in p.glob(pattern)):
                return str(p / pattern)
        raise InputError(f"--dem {p}: a folder with neither trajectory.h5 nor LAMMPS dumps "
                         f"({', '.join(DUMP_PATTERNS)})")
    return str(dem)


def _wall_time(path) -> float | None:
    p = Path(path)
    p = p if p.is_dir() else p.parent
    if pattern_files(path) is not None:
        return None                                    # dumps: no siloflow summary
    try:
        return float(json.loads((p / "summary.json").read_text())["wall_time_s"])
    except (OSError, KeyError, ValueError, TypeError):
        return None


def measure_run(name: str, path, opts: Options, progress: bool, **source_kw) -> ModelRun:
    src = open_source(path, **source_kw)
    res = measure(src, opts, only=MEASURED, progress=progress)
    first = src.trajectory[0]
    dim = first.dimension
    box = np.asarray(first.box)
    fill = bed_height(first)
    return ModelRun(name, str(path), src, res, dim, int(first.present.sum()),
                    packing_fraction(res, first, dim, box, fill), _wall_time(path),
                    float(box[1, 1] - box[1, 0]) if dim == 3 else None)


@dataclass
class RunGeometry:
    """Where a comparison's runs happen: the reference's container, orifice and reinsertion."""

    width: float
    fill: float
    orifice: float
    depth: float | None = None
    orifice_shape: str = "slit"
    reinsert: bool = False
    reinsert_height: float | None = None
    start: str | None = None        # particles.from of a 3D spot run (the reference's first frame)


def model_scenario(model: str, *, name: str, geometry: RunGeometry, duration: float, interval: float,
                   seed: int, bands: int, units, spot=None, calibration: Calibration = None,
                   dimension: int = 2) -> Scenario:
    """The void or spot scenario of a comparison. ``dimension = 2``: on the reference's (x, z)
    geometry, a slit of its orifice's width. ``dimension = 3`` (spot only): the reference's own
    container, orifice, reinsertion and start packing, relaxed unless ``spot.relax`` was set
    false explicitly."""
    g, c = geometry, calibration
    container = {"width": float(g.width), "fill_height": float(g.fill)}
    orifice = {"shape": "slit", "width": float(g.orifice)}
    run_ = {"duration": float(duration), "snapshot_interval": float(interval)}
    data = {"name": f"{name}-{model}", "model": model, "dimension": int(dimension), "seed": int(seed),
            "description": f"{model} model ({dimension}D) calibrated to {name} by siloflow compare",
            "container": container, "orifice": orifice, "run": run_,
            "bands": {"count": int(bands)},
            "units": {"d": float(units.d), "density": float(units.density)}}
    if dimension == 3:
        container["depth"] = float(g.depth)
        orifice["shape"] = g.orifice_shape
        run_["reinsert"] = bool(g.reinsert)
        if g.reinsert_height:
            run_["reinsert_height"] = float(max(g.reinsert_height, g.fill))
        if g.start:
            data["particles"] = {"from": g.start}
    if model == "void":
        data["void"] = {"injection_rate": float(c.void_rate.value)}
    else:
        data["spot"] = {"radius": float(spot.radius), "dz": float(spot.dz), "rule": spot.rule,
                        "relax": spot_relax(spot, dimension), "relax_strength": float(spot.relax_strength),
                        "relax_reach": float(spot.relax_reach), "relax_every": spot.relax_every,
                        "relax_tolerance": float(spot.relax_tolerance),
                        "b_s": float(c.b_s.value), "w": float(c.w.value), "discharge": float(c.spot_discharge.value)}
    return validate(data, f"{model} run of the comparison")


def _relax_interval_text(relax: dict) -> str:
    """'after every k spot steps (j near the floor; spot.relax_every = "auto"), ' for the
    report's calibration table."""
    k = relax.get("every")
    if k is None:
        return ""
    notes = [f"{relax['every_floor']} near the floor"] if relax.get("every_floor") not in (None, k) else []
    if relax.get("setting") == "auto":
        notes.append('spot.relax_every = "auto"')
    return f"after every {k} spot steps{' (' + '; '.join(notes) + ')' if notes else ''}, "


def spot_relax(spot, dimension: int) -> bool:
    """Whether the comparison's spot run relaxes: a 3D run does unless the scenario turns
    ``spot.relax`` off explicitly (the basic model's overlaps grow fastest in 3D, docs/physics.md
    §3.7); a 2D run follows the scenario."""
    if dimension == 3 and "relax" not in spot.model_fields_set:
        return True
    return bool(spot.relax)


def reference_settings(probe, scn: Scenario, own: bool) -> Scenario:
    """The reference's own scenario (its reinsertion), from its H5MD parameters; the given
    scenario when it ran the reference (``own``) or the reference has none (dumps)."""
    import tomllib

    text = getattr(probe.trajectory, "scenario_text", None)
    if own or not text:
        return scn
    try:
        return validate(tomllib.loads(text), f"{probe.path} /parameters scenario")
    except (InputError, tomllib.TOMLDecodeError):
        return scn


def start_frame(dem) -> str | None:
    """``particles.from`` for the reference's first frame: its H5MD file at frame 0 (None for dumps),
    as an absolute path (the spot run's scenario file, in another folder, would resolve a relative one
    from there)."""
    p = Path(dem).resolve()
    if p.is_dir() and (p / "trajectory.h5").is_file():
        return f"{p / 'trajectory.h5'}@0"
    if p.is_file() and p.suffix in (".h5", ".hdf5"):
        return f"{p}@0"
    return None


def absolute_source(spec: str | None) -> str | None:
    """A ``particles.from`` value (``PATH`` or ``PATH@FRAME``) with its path made absolute."""
    if not spec:
        return spec
    path, at, frame = spec.partition("@")
    return str(Path(path).resolve()) + at + frame


def checked_inputs(scenario, dem=None, *, spot_dimension: int | None = None, refine_seeds: int = 4,
                   source_options: dict | None = None) -> tuple[Scenario, object]:
    """The scenario and the reference path, or :class:`InputError` for what no comparison can
    use, before anything is written."""
    scn = scenario if isinstance(scenario, Scenario) else load_scenario(scenario)
    if not (isinstance(refine_seeds, int) and refine_seeds >= 0):
        raise InputError(f"--refine-seeds: must be a whole number >= 0 (got {refine_seeds})")
    if spot_dimension not in (None, 2, 3):
        raise InputError(f"--spot-dimension: must be 2 or 3 (got {spot_dimension})")
    if dem is None and scn.model != "dem":
        raise InputError(f"{scn.name}: compare runs DEM on the scenario, whose model is {scn.model!r}; "
                         "give a DEM scenario, or an existing reference run with --dem")
    if dem is None and scn.orifice.width == 0:
        raise InputError(f"{scn.name}: orifice.width = 0 closes the orifice, so the DEM reference would drain "
                         "no particles and leave no discharge to calibrate the void and spot models to; "
                         "give an open orifice")
    if dem is not None:
        dem = reference_path(dem)
        # bad input fails before anything is written: an unreadable --dem, a reference that drained
        # nothing, or a 3D spot run asked of a 2D reference
        src = open_source(dem, **(source_options or {}))
        ref = src.trajectory
        if len(ref) < 2:
            raise InputError(f"{dem}: the reference has {len(ref)} frame(s); a comparison measures the flow "
                             "between frames and needs at least two")
        if src.discharge_counts is not None:             # recorded by the run: no need to read the frames
            times, counts = src.discharge_counts
            if counts[-1] - counts[0] <= 0:
                raise drained_nothing(f"--dem {dem}", float(times[-1] - times[0]))
        ref_dim = ref[0].dimension
        if spot_dimension == 3 and ref_dim != 3:
            raise InputError(f"{dem}: --spot-dimension 3 needs a 3D reference (this one is {ref_dim}D)")
        box = np.asarray(ref[0].box)
        geo = RunGeometry(float(box[0, 1] - box[0, 0]), bed_height(ref[0]), reference_orifice(src, scn, dem),
                          depth=float(box[1, 1] - box[1, 0]) if ref_dim == 3 else None,
                          orifice_shape=src.geometry.orifice_shape or scn.orifice.shape)
    else:
        ref_dim, c = scn.dimension, scn.container
        geo = RunGeometry(c.width, c.fill_height, scn.orifice.width, depth=c.depth if ref_dim == 3 else None,
                          orifice_shape=scn.orifice.shape)
    check_model_scenarios(scn, geo, spot_dimension or (3 if ref_dim == 3 else 2))
    return scn, dem


def reference_orifice(src, scn: Scenario, dem) -> float:
    """The orifice width of the runs: the reference's (its run or sidecar records it), else the
    scenario's; InputError where neither has one (the runs would have none to drain through)."""
    recorded = src.geometry.orifice_width
    if recorded is not None and recorded <= 0:
        raise InputError(f"--dem {dem}: the reference's orifice is closed (width 0): no flow to compare")
    width = float(scn.orifice.width if recorded is None else recorded)
    if width <= 0:
        raise InputError(f"--dem {dem}: the reference does not record its orifice (a dump without its "
                         f"sidecar) and {scn.name}'s orifice.width is 0: give the reference's with "
                         "--set orifice.width=W")
    return width


def check_model_scenarios(scn: Scenario, geo: RunGeometry, spot_dimension: int) -> None:
    """Refuse, before the reference runs, the spot settings no spot run of the comparison could
    take (``spot.relax_reach`` beyond two radii, a step ``spot.dz`` out of its bounds): the spot
    and void scenarios are built on the reference's container ``geo`` with stand-in calibration
    values (a narrow b_s: the calibration sets it), and validated."""
    one, narrow = Value(1.0), Value(0.1)
    stand_in = Calibration(discharge_ref=one, phi_ref=0.6, void_rate=one, spot_discharge=one, b_ref=narrow, b_s=narrow,
                           b_void=1.0, b_p_ref=Value(0.01), kappa=one, w=Value(0.01), notes=[],
                           spot_dimension=spot_dimension)
    common = dict(name=scn.name, geometry=geo, duration=1.0, interval=1.0, seed=scn.seed, bands=scn.bands.count,
                  units=scn.units, spot=scn.spot, calibration=stand_in)
    model_scenario("spot", dimension=spot_dimension if geo.depth is not None else 2, **common)
    model_scenario("void", **common)


def drained_nothing(where: str, duration: float) -> InputError:
    """The refusal of a reference with no discharge, which the void and spot runs need as their target."""
    return InputError(f"{where}: the DEM reference drained no particles in its {duration:.4g} tau, so there is "
                      "no discharge to calibrate the void and spot models to; give a reference run whose "
                      "orifice is open and that runs long enough to drain")


#: compare's options that shape what it computes, with their defaults: what ``--resume`` must
#: find as they were (threads and workers only change how fast)
SHAPING = {"spot_dimension": None, "refine_seeds": 4, "kappa_spots": 100_000, "source_options": None,
           "figures": True}


def comparison_inputs(scenario: Scenario, dem, options: dict) -> dict:
    """What a comparison is made of (JSON), as ``DIR/compare.inputs.json`` records it."""
    shaping = {k: options.get(k, default) for k, default in SHAPING.items()}
    shaping["source_options"] = shaping["source_options"] or None          # {} is no options too
    return {"siloflow": __version__, "scenario": scenario.to_toml(),
            "dem": None if dem is None else str(Path(dem).resolve()), **shaping}


def unfinished(out) -> bool:
    """Whether ``out`` holds a comparison that stopped before its report (``--resume`` goes on)."""
    return (Path(out) / INPUTS).is_file() and not (Path(out) / MARKER).exists()


def resume_problem(out: Path, inputs: dict) -> str | None:
    """Why ``out`` cannot be resumed as the comparison of ``inputs`` (None: it can)."""
    if not (out / INPUTS).is_file():
        return (f"--resume: {out} holds no unfinished comparison ({INPUTS} is missing); "
                "start the comparison without --resume")
    if (out / MARKER).exists():
        return f"--resume: {out} holds a finished comparison ({MARKER}); use --force to run it again"
    try:
        saved = json.loads((out / INPUTS).read_text(encoding="utf-8"))
        if not isinstance(saved, dict):
            raise ValueError("not a JSON object")
    except (OSError, ValueError) as exc:
        return f"{out / INPUTS}: cannot read it to resume ({exc})"
    diff = []
    if saved.get("scenario") != inputs["scenario"]:
        saved_text = saved.get("scenario") if isinstance(saved.get("scenario"), str) else ""
        diff += scenario_differences(saved_text, inputs["scenario"], "the scenario") or ["the scenario"]
    for key in ("dem", *SHAPING):
        if saved.get(key) != inputs[key]:
            diff.append(f"{key}: {saved.get(key)!r} then, {inputs[key]!r} now")
    if diff:
        return f"--resume: the comparison in {out} was started with other inputs: " + "; ".join(diff)
    return None


def compare(scenario, out, *, dem=None, force: bool = False, resume: bool = False, **options) -> CompareResult:
    """Run (or reuse, ``dem``) the reference, calibrate, run the void and spot models, measure
    all three and write the report into ``out`` (:func:`compare_into` has the options). With
    ``force`` a previous comparison in ``out`` moves aside until the new one is written and comes
    back if it fails or is interrupted, so that nothing is lost. A comparison that fails or is
    interrupted in a new folder keeps what it had there, and ``resume`` goes on from it with the
    same inputs: its finished runs are reused, interrupted ones continue from their checkpoints."""
    out = Path(out)
    if resume and force:
        raise InputError("--resume: cannot be combined with --force (which starts the comparison afresh)")
    if dem is not None and force and Path(dem).resolve().is_relative_to(out.resolve()):
        raise InputError(f"--dem {dem}: lies inside --out {out}, which --force replaces; "
                         "move the reference run out of it first, or compare into another folder")
    picked = {k: options[k] for k in ("spot_dimension", "refine_seeds", "source_options") if k in options}
    scenario, dem = checked_inputs(scenario, dem, **picked)
    inputs = comparison_inputs(scenario, dem, options)
    if resume:
        problem = resume_problem(out, inputs)
        if problem:
            raise InputError(problem)
        return compare_into(scenario, out, dem=dem, resume=True, **options)
    created = not out.exists()
    old = set_aside_out_dir(out, force, marker=(INPUTS, MARKER), what="comparison")
    try:
        write_json(out / INPUTS, inputs)
        result = compare_into(scenario, out, dem=dem, **options)
    except BaseException as exc:
        if old is not None:
            restore_out_dir(out, old)
        elif created and isinstance(exc, InputError) and all(p.name == INPUTS for p in out.iterdir()):
            shutil.rmtree(out, ignore_errors=True)   # refused before any run: leave no folder behind
        raise
    if old is not None:
        shutil.rmtree(old)
    return result


def compare_into(scenario, out, *, dem=None, threads: int | None = None,
                 progress: bool = True, figures: bool = True, kappa_spots: int = 100_000,
                 source_options: dict | None = None, spot_dimension: int | None = None, refine_seeds: int = 4,
                 refine_workers: int | None = None, refine_processes: bool = True,
                 resume: bool = False) -> CompareResult:
    """:func:`compare` into the empty folder ``out`` (``resume``: into the unfinished comparison
    there, reusing its finished runs), from what :func:`checked_inputs` returned:
    ``scenario`` (a :class:`Scenario`) gives the reference's geometry and run when ``dem`` (the
    reference's path) is None, and the
    spot model's radius, step, rule and relaxation, the seed, the bands and the units in every case.
    ``spot_dimension``: 3 (the default for a 3D reference) runs the spot model in 3D on the
    reference's own geometry; 2 on its (x, z) plane with the discharge mapping, like the void run.
    ``refine_seeds``: the second calibration pass (:func:`second_pass`) over that many seeds, on a
    local Dask cluster of ``refine_workers`` (processes, or threads with ``refine_processes=False``);
    0 skips it."""
    scn, out = scenario, Path(out)
    t0 = time.perf_counter()

    ran_reference = dem is None
    if dem is None:
        _say(progress, f"1/5 DEM reference run of {scn.name} (pour, settle, drain) -> {out / 'dem'}")
        _stage(scn, out / "dem", resume, progress=progress, threads=threads)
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
    orifice = reference_orifice(probe, scn, dem)
    times = frame_times(probe.trajectory)
    duration, interval = float(times[-1] - times[0]), float(np.median(np.diff(times)))
    spot_dim = spot_dimension or (3 if first.dimension == 3 else 2)
    if spot_dim == 3 and not spot_relax(scn.spot, 3):
        # (a run's resolved scenario.toml writes every default, spot.relax = false among them)
        print(f"siloflow: warning: {scn.name}: spot.relax = false, so the 3D spot run is the basic model, whose "
              "overlaps grow (docs/physics.md §3.7); --set spot.relax=true relaxes it, as compare does "
              "where spot.relax is not given", file=sys.stderr)
    own = reference_settings(probe, scn, own=ran_reference)
    shape = geo.orifice_shape or scn.orifice.shape
    where = RunGeometry(width, fill, orifice, depth=float(box[1, 1] - box[1, 0]) if first.dimension == 3 else None,
                        orifice_shape=shape, reinsert=own.run.reinsert, reinsert_height=own.run.reinsert_height,
                        start=start_frame(dem) or absolute_source(scn.particles.from_))
    opts = comparison_options(fill, width, orifice).resolved(geo, len(probe.trajectory))
    runs = {"dem": measure_run("dem", dem, opts, progress, **(source_options or {}))}
    ref = runs["dem"]
    ref.summary["orifice_shape"] = shape

    _say(progress, f"3/5 calibrating the void (2D) and spot ({spot_dim}D) models")
    cal = calibrate_from(ref, scn, kappa_spots=kappa_spots, spot_dimension=spot_dim)

    common = dict(name=scn.name, geometry=where, duration=duration,
                  interval=interval, seed=scn.seed, bands=scn.bands.count, units=scn.units,
                  spot=scn.spot, calibration=cal)
    for k, model in enumerate(("spot", "void")):
        dim = spot_dim if model == "spot" else 2
        _say(progress, f"4/5 {model} run, {dim}D ({k + 1}/2) -> {out / model}")
        s = model_scenario(model, dimension=dim, **common)
        _stage(s, out / model, resume, progress=progress, threads=threads)
        runs[model] = measure_run(model, out / model, opts, progress)
        runs[model].summary = json.loads((out / model / "summary.json").read_text())

    refined = None
    if refine_seeds:
        _say(progress, f"4/5 second calibration pass: spot runs over {refine_seeds} seed{'s' * (refine_seeds != 1)} "
                       f"-> {out / REFINED_DIR}")
        refined = second_pass(out, runs, cal, opts, refine_seeds, kappa_spots=kappa_spots,
                              workers=refine_workers, processes=refine_processes, progress=progress)

    _say(progress, "5/5 report")
    table = comparison_table(runs, refined["column"] if refined else None)
    figs = draw_figures(runs, out, opts, LABELS, spot_radius=scn.spot.radius) if figures else {}
    data = {"siloflow": __version__, "scenario": scn.name, "reference": str(dem),
            "geometry": {"width": width, "fill_height": fill, "orifice_width": orifice,
                         "reference_orifice": ref.summary["orifice_shape"], "depth": ref.depth,
                         "reinsert": where.reinsert, "reinsert_height": where.reinsert_height,
                         "spot_start": where.start if spot_dim == 3 else None,
                         "duration_tau": duration, "snapshot_interval_tau": interval},
            "dimensions": {k: r.dimension for k, r in runs.items()},
            "reference_spot_size": reference_spot_size(ref), "spot_radius": scn.spot.radius,
            "options": {"heights": list(opts.heights), "window": list(opts.window),
                        "window_x": list(opts.window_x), "cutoff": opts.cutoff, "overlap": opts.overlap},
            "calibration": cal.as_dict(),
            "spot_relax": {"on": spot_relax(scn.spot, spot_dim), "strength": scn.spot.relax_strength,
                           "reach": scn.spot.relax_reach, "tolerance": scn.spot.relax_tolerance,
                           "setting": scn.spot.relax_every,
                           "every": runs["spot"].summary.get("model_figures", {}).get("relax_every"),
                           "every_floor": runs["spot"].summary.get("model_figures", {}).get("relax_every_floor")},
            "models": {row["key"]: row for row in table_json(table)},
            "refinement": refinement_json(refined),
            "figures": {k: v.name for k, v in figs.items()},
            "total_wall_s": time.perf_counter() - t0}
    # the report first: the marker says the comparison is finished, so that a report that
    # failed leaves it to --resume
    md, page = write_report(out, data, cal, table, figs, runs, refined)
    write_json(out / MARKER, data)
    return CompareResult(out, cal, runs, table, data, md, page, figs, refined)


def _stage(scenario: Scenario, where: Path, resume: bool, *, progress: bool, threads: int | None) -> None:
    """One of the comparison's runs; resuming, a finished run of it is reused and an interrupted one
    continues from its checkpoint."""
    if not resume:
        run(scenario, where, progress=progress, threads=threads)
        return
    if finished_summary(where, scenario.to_toml()) is not None:
        _say(progress, f"    reusing the finished run in {where}")
    run_or_reuse(scenario, where, threads=threads, progress=progress)


def second_pass(out: Path, runs: dict, cal: Calibration, opts: Options, seeds: int, *,
                kappa_spots: int = 100_000, workers: int | None = None, processes: bool = True,
                progress: bool = False) -> dict:
    """The second calibration pass (docs/calibration.md §6.7, :mod:`siloflow.report.refine`): the
    pass-1 spot run (``runs["spot"]``, its scenario in ``out/spot/scenario.toml``) rescaled by
    the reference's b and b_p over its own, rerun over ``seeds`` seeds as one sweep into
    ``out/spot-refined`` and measured like the others. Returns both passes' figures, the
    per-seed ones and the table column (means over seeds, standard errors across them)."""
    from siloflow.theory import spot_kappa

    first = runs["spot"]
    dem_wall = runs["dem"].wall_s
    f1 = run_figures(first, dem_wall)
    base = load_scenario(str(Path(first.path) / "scenario.toml"))
    b_s1, w1 = float(base.spot.b_s), float(base.spot.w)
    b2, notes = refined_b_s(b_s1, cal.b_ref, f1["b"])
    if base.spot.rule == "start":
        kappa_ratio = Value(1.0, 0.0, "")
    else:        # the same stream for both (seed 0): kappa's Monte Carlo noise mostly cancels in the ratio
        k1 = spot_kappa(base.spot.radius, b_s1, base.spot.dz, base.dimension, base.spot.rule, n_spots=kappa_spots)
        k2 = spot_kappa(base.spot.radius, b2.value, base.spot.dz, base.dimension, base.spot.rule, n_spots=kappa_spots)
        kappa_ratio = Value(k1[0] / k2[0], k1[0] / k2[0] * math.hypot(k1[1] / k1[0], k2[1] / k2[0]), "")
    w2, more = refined_w(w1, b_s1, b2, cal.b_p_ref, f1["b_p"], kappa_ratio)
    notes += more
    settings = {"spot.b_s": b2.value, "spot.w": w2.value}
    if base.particles.from_:      # absolute: the scenario file's relative paths would start at out/spot
        settings["particles.from"] = absolute_source(base.particles.from_)
    res = seed_sweep(Path(first.path) / "scenario.toml", settings, out / REFINED_DIR, seeds,
                     workers=workers, processes=processes, progress=progress)
    ok = [name for name in res.table["variant"] if name not in res.failed]
    seeds_ok = [int(k) for k, name in zip(res.table["seed"], res.table["variant"]) if name not in res.failed]
    notes += [f"pass 2, {name}: failed: {msg}" for name, msg in res.failed.items()]
    if not ok:
        raise RunError(f"{out / REFINED_DIR}: every run of the second calibration pass failed "
                       f"({'; '.join(res.failed.values())})")
    per_seed = [run_figures(measure_run(f"spot {name}", out / REFINED_DIR / "variants" / name, opts, progress),
                            dem_wall) for name in ok]
    mean = {k: seed_mean([f[k] for f in per_seed]) for k in per_seed[0]}
    mean["speedup"] = Value(dem_wall / mean["wall"].value if dem_wall and mean["wall"].value else float("nan"),
                            float("nan"), "×")
    label = f"spot (pass 2, {len(ok)} seed{'s' * (len(ok) != 1)})"
    return {"seeds": seeds_ok, "b_s": (Value(b_s1, cal.b_s.error, "d"), b2), "w": (Value(w1, cal.w.error, ""), w2),
            "kappa_ratio": kappa_ratio, "notes": notes, "pass1": f1, "pass2": mean, "per_seed": per_seed,
            "column": {"label": label, "dimension": first.dimension, "path": str(out / REFINED_DIR),
                       "values": mean}}


#: What the second pass compares with the reference: (key, quantity, unit).
PASS_ROWS = (("b", "b: profile-width growth", "d"), ("b_p", "b_p: particle diffusion length", "d"),
             ("discharge", "discharge", "particles/τ"))


def refinement_json(refined: dict | None) -> dict | None:
    if refined is None:
        return None
    return {"seeds": refined["seeds"], "dir": REFINED_DIR, "notes": refined["notes"],
            "kappa_ratio": refined["kappa_ratio"].as_dict(),
            **{k: {"pass1": refined[k][0].as_dict(), "pass2": refined[k][1].as_dict()} for k in ("b_s", "w")},
            **{k: {"pass1": refined["pass1"][k].as_dict(), "pass2": refined["pass2"][k].as_dict(),
                   "per_seed": [f[k].as_dict() for f in refined["per_seed"]]} for k, _, _ in PASS_ROWS}}


def _ratio(v: Value, target: Value) -> str:
    if not (math.isfinite(v.value) and math.isfinite(target.value) and target.value):
        return "n/a"
    return Value(v.value / target.value, abs(v.value / target.value) * relative_error(v, target)).text()


def pass_blocks(refined: dict, dem: dict) -> list:
    """The report's section on the two passes: each pass's b_s and w, and its b, b_p and
    discharge against the reference's, with the ratios (1 is calibrated)."""
    n = len(refined["seeds"])
    head = ["quantity", "DEM (target)", "pass 1", f"pass 2 (mean of {n} seed{'s' * (n != 1)})", "pass 1 / DEM",
            "pass 2 / DEM"]
    rows = [["spot b_s (d, set)", "—", refined["b_s"][0].text(), refined["b_s"][1].text(), "", ""],
            ["spot w (set)", "—", refined["w"][0].text(), refined["w"][1].text(), "", ""]]
    for key, what, unit in PASS_ROWS:
        t, v1, v2 = dem[key], refined["pass1"][key], refined["pass2"][key]
        rows.append([f"{what} ({unit})", t.text(), v1.text(), v2.text(), _ratio(v1, t), _ratio(v2, t)])
    text = (f"Pass 2 reruns the spot model with b_s' = b_s · b_DEM / b_1 and w' = w · (b_p,DEM / b_p,1) · "
            f"(kappa(b_s) b_s) / (kappa(b_s') b_s') (kappa ratio {refined['kappa_ratio'].text('.4g')}, "
            f"siloflow.theory.spot_kappa), over seeds {', '.join(map(str, refined['seeds']))} "
            f"(`{REFINED_DIR}/variants/seed=K`). Its values are the mean over the seeds, its errors the standard "
            f"error across them. Its wall time is per run, with the seeds' runs sharing the cores.")
    return [("h2", "Second calibration pass (docs/calibration.md §6.7)"), ("p", text),
            ("table", (head, rows))] + ([("list", list(refined["notes"]))] if refined["notes"] else [])


def calibrate_from(ref: ModelRun, scn: Scenario, kappa_spots: int = 100_000, spot_dimension: int = 2) -> Calibration:
    """docs/calibration.md §6 from a measured reference run (:func:`siloflow.report.calibrate.calibrate`)."""
    from siloflow.theory import LATTICE_H

    res = ref.results
    if res.discharge is not None and not res.discharge.events > 0:   # dumps, or a run without a recorded count
        raise drained_nothing(ref.path, res.discharge.duration)
    for need in ("profile", "discharge", "diffusion"):
        if getattr(res, need) is None:
            raise InputError(f"{ref.path}: cannot calibrate, the reference's {need} was not measured "
                             f"({res.skipped.get(need, 'no data')})")
    vp, q, dif = res.profile, res.discharge, res.diffusion
    return calibrate(
        discharge=Value(q.rate, q.rate_err, "particles/tau"), reference_dimension=ref.dimension,
        depth=ref.depth, phi_ref=ref.phi, phi_void=number_to_phi(1.0 / LATTICE_H),
        phi_spot=scn.particles.packing_fraction if scn.dimension == 2 else 0.80,
        heights=vp.heights, variance=vp.variance, variance_err=vp.variance_err, block_variance=vp.block_variance,
        b_p=Value(dif.b_p, dif.b_p_err, "d"), spot_radius=scn.spot.radius, spot_dz=scn.spot.dz,
        spot_rule=scn.spot.rule, kappa_spots=kappa_spots, spot_dimension=spot_dimension,
        b_p_why=getattr(dif, "b_p_why", ""))


def reference_spot_size(ref: ModelRun) -> list[dict]:
    """The spot size the reference's C(r) implies: ``A C_spot(r; R_s)`` fitted over r >= 1 d in
    each slice's first test region (the chapter's upper square on the axis), for the stored
    (instantaneous) velocities and for displacements between frames."""
    out = []
    res = ref.results
    for velocity, items in (("stored", res.correlations), ("displacement", res.displacement_correlations)):
        seen = set()
        for name, centre, vc in items:
            if name in seen:
                continue
            seen.add(name)
            fit = vc.fit_spot_radius(ref.dimension)
            out.append({"slice": name, "centre": list(centre), "velocity": velocity,
                        "radius": Value(fit.radius, fit.radius_err, "d").as_dict(),
                        "amplitude": Value(fit.amplitude, fit.amplitude_err, "").as_dict()})
    return out


def number_to_phi(n2: float) -> float:
    """2D packing fraction of ``n2`` unit disks per d² (the void lattice: 1/h)."""
    return n2 * particle_volume(2)


# --------------------------------------------------------------------------- the table


# --------------------------------------------------------------------------- figures


# --------------------------------------------------------------------------- report


def _calibration_rows(cal: Calibration, ref: ModelRun, spot_size: list, spot_radius: float,
                      interval: float) -> list[tuple[str, str, str]]:
    depth = f"{ref.depth:g} d" if ref.depth else "—"
    sd = cal.spot_dimension
    rows = [
        ("reference discharge Q_ref", cal.discharge_ref.text(".4g") + " particles/τ",
         f"{ref.dimension}D reference, depth {depth}, packing fraction {cal.phi_ref:.3g}"),
        ("void injection rate", cal.void_rate.text(".4g") + " voids/τ",
         "Q_2D = Q_ref / depth · n_2D / n_ref, n_2D = 1/h = 1.155 per d² (the lattice)"),
        ("spot discharge", cal.spot_discharge.text(".4g") + " particles/τ",
         "= Q_ref: the 3D spot run drains the reference's own silo" if sd == 3 else
         "the same mapping, n_2D of the spot packing"),
        ("b of the reference", cal.b_ref.text() + " d", "fit of var = 2 b z + c over the profile heights"),
        ("spot b_s", cal.b_s.text() + " d", "= b of the reference"),
        ("spot radius R_s", f"{spot_radius:g} d", "spot.radius of the scenario (the run's)")]
    for item in spot_size:
        how = ("instantaneous velocities" if item["velocity"] == "stored" and ref.results.displacement_correlations
               else f"displacements over {interval:.3g} τ" if item["velocity"] == "displacement"
               else "velocity samples")
        R, A = Value(**item["radius"]), Value(**item["amplitude"])
        rows.append((f"spot size the reference implies ({item['slice']} slice)",
                     f"R_s = {R.text()} d, A = {A.text()}",
                     f"C(r) ≈ A C_spot(r; R_s) fitted over r ≥ 1 d, {how}, test square at "
                     f"({item['centre'][0]:g}, {item['centre'][1]:g}) d"))
    return rows + [
        ("void b", f"{cal.b_void:.3g} d (fixed)",
         f"the lattice's d_x²/(2h): {cal.b_mismatch:.3g} × the reference's — not calibratable"),
        ("reference b_p", cal.b_p_ref.text() + " d", "particle diffusion through the window"),
        ("kappa", cal.kappa.text(), f"siloflow.theory.spot_kappa, {sd}D, for b_s and the spot rule"),
        ("spot w", cal.w.text(), "w = b_p / (kappa b_s)"),
    ]


FIGURE_TITLES = {"mixing": "Mixing: colour bands at equal drained amount",
                 "profiles": "Velocity profiles at three heights",
                 "diffusion": "Diffusion against distance dropped (left) and time (right)",
                 "packing": "Packing validity: nearest-neighbour distances, overlap and packing fraction over time",
                 "correlation": "Velocity correlations C(r) against the spot formula",
                 "g": "Radial distribution function g(r) in the bulk"}


def write_report(out: Path, data: dict, cal: Calibration, table, figs: dict, runs: dict,
                 refined: dict | None = None) -> tuple[Path, Path]:
    """``report.md`` (figures linked) and ``report.html`` (figures embedded), from one list of
    blocks (:mod:`siloflow.report.render`)."""
    ref = runs["dem"]
    g = data["geometry"]
    dims = data["dimensions"]
    plane = (f"on its (x, z) geometry: width {g['width']:.4g} d, fill height {g['fill_height']:.4g} d (the reference's "
             f"bed), a slit of {g['orifice_width']:.4g} d (the reference's orifice: {g['reference_orifice']})")
    if dims["spot"] == 3:
        start = f", starting from its first frame (`{g['spot_start']}`)" if g["spot_start"] else ""
        reins = (f", reinsertion at z = {g['reinsert_height']:.4g} d" if g["reinsert"] and g["reinsert_height"]
                 else ", reinsertion" if g["reinsert"] else "")
        runs_text = (f"The spot run is **3D** on the reference's own geometry (width {g['width']:.4g} d, depth "
                     f"{g['depth']:.4g} d, {g['reference_orifice']} orifice of {g['orifice_width']:.4g} d, fill height "
                     f"{g['fill_height']:.4g} d{reins}{start}); the void run is **2D** {plane}.")
    else:
        runs_text = f"The void and spot runs are **2D** {plane}."
    intro = (f"Scenario **{data['scenario']}**; reference `{data['reference']}` ({ref.dimension}D, "
             f"{ref.n_particles} particles, {g['duration_tau']:.4g} τ of drainage). {runs_text} "
             f"Snapshots every {g['snapshot_interval_tau']:.3g} τ. All three are measured the same way: profiles at "
             f"z = {', '.join(f'{h:g}' for h in data['options']['heights'])} d, the window "
             f"z = {data['options']['window'][0]:g}–{data['options']['window'][1]:g} d, "
             f"|x| < {data['options']['window_x'][1]:g} d.")
    mapping = ("Discharge mapping: the 2D runs move the same bulk per unit depth as the reference, "
               "Q_2D = Q_3D / depth · n_2D / n_3D (n the particle number densities: a layer one particle "
               "diameter deep at the 2D packing's density), so their mean velocities match the reference's.")
    relax = data["spot_relax"]
    cal_rows = _calibration_rows(cal, ref, data["reference_spot_size"], data["spot_radius"],
                                 g["snapshot_interval_tau"]) + [
        ("spot relaxation", f"on: {_relax_interval_text(relax)}strength {relax['strength']:g}, reach {relax['reach']:g} d"
         if relax["on"] else "off (the basic model)", "spot.relax, docs/physics.md §7: keeps the spot packing valid")]
    title = f"siloflow compare: {data['scenario']}"
    blocks = [("h1", title), ("p", intro), ("p", mapping), ("h2", "Calibration (docs/calibration.md §6)"),
              ("table", (["quantity", "value", "how"], cal_rows)), ("list", list(cal.notes)),
              ("h2", "The three models"),
              ("table", (["quantity"] + [t["label"] for t in table], model_rows(table))),
              ("p", "Errors are one standard error (blocks of frames or of tracks; for pass 2, across its seeds). "
                    "Wall time: the drainage run only (DEM without its pouring and settling).")]
    if refined is not None:
        blocks += pass_blocks(refined, table[0]["values"])
    for key, path in figs.items():
        blocks += [("h2", FIGURE_TITLES.get(key, key)), ("figure", (key, path))]
    md_path, html_path = out / "report.md", out / "report.html"
    write_text(md_path, render.markdown(blocks))
    write_text(html_path, render.html(blocks, title))
    return md_path, html_path


#: The demo makes one calibration pass: on its silo a spot run's profile width scatters between
#: seeds by more than the first pass misses DEM's (benchmarks/RESULTS.md), so a second pass
#: doubles the demo's time without converging; ``siloflow demo --refine-seeds N`` runs it.
DEMO_REFINE_SEEDS = 0


def demo(out="runs/demo", *, threads: int | None = None, force: bool = True, progress: bool = True,
         refine_seeds: int = DEMO_REFINE_SEEDS) -> CompareResult:
    """``compare`` on the built-in ``demo-silo`` (a few minutes on 2 cores). ``out`` may hold a
    previous comparison, which ``force`` replaces; the default ``runs/demo`` may also hold the
    run an old ``make demo`` wrote there before it ran the comparison. Any other run directory is
    refused: ``demo --out`` pointed at a user's run would delete it. A demo that was interrupted
    goes on where it stopped (``compare --resume``)."""
    out = Path(out)
    if force and (out / RUN_MARKER).is_file() and not (out / MARKER).exists():
        if out.resolve() != Path("runs/demo").resolve():
            raise InputError(f"--out {out}: holds a siloflow run, not a comparison; the demo replaces only a "
                             "previous comparison (give another --out, or remove the run first)")
        prepare_out_dir(out, True)            # make demo's old run there: replaced, as run --force does
    scenario = load_scenario("demo-silo")
    options = dict(threads=threads, progress=progress, refine_seeds=refine_seeds)
    if force and resume_problem(out, comparison_inputs(scenario, None, options)) is None:
        _say(progress, f"resuming the unfinished demo in {out} (remove the folder to start afresh)")
        return compare(scenario, out, resume=True, **options)
    return compare(scenario, out, force=force, **options)


def print_comparison(res: CompareResult) -> None:
    """The calibration and the three models in a few lines, and where the report is."""
    c = res.calibration
    print(f"calibration: void rate {c.void_rate.text('.4g')} /tau, spot discharge {c.spot_discharge.text('.4g')} /tau, "
          f"b_s {c.b_s.text()} d (void b {c.b_void:.3g} d), w {c.w.text()} (kappa {c.kappa.text()})")
    for note in c.notes:
        print(f"  note: {note}")
    for t in res.table:
        v = t["values"]
        print(f"  {t['label']:<18} Q {cell(v['discharge'], 'discharge'):>16}  b {cell(v['b'], 'b'):>14} d  "
              f"b_p {cell(v['b_p'], 'b_p'):>18} d  kept {cell(v['kept'], 'kept'):>12} %  "
              f"speed-up {cell(v['speedup'], 'speedup')}")
    if res.refinement:
        r = res.refinement
        print(f"  pass 2 ({len(r['seeds'])} seeds): b_s {r['b_s'][0].value:.3g} -> {r['b_s'][1].text()} d, "
              f"w {r['w'][0].value:.3g} -> {r['w'][1].text()}; b {r['pass1']['b'].text()} -> {r['pass2']['b'].text()} d, "
              f"b_p {r['pass1']['b_p'].text()} -> {r['pass2']['b_p'].text()} d")
    print(f"report: {res.report_html}")
    print(f"        {res.report_md}")
