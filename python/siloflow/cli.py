"""The ``siloflow`` command line (docs/cli.md, "Command line").

Exit status: 0 done; 2 invalid input (message names the key or file, nothing written);
1 a run that failed, with the reason; 130 interrupted.
"""

from __future__ import annotations

import argparse
import contextlib
import errno
import math
import os
import shutil
import sys
from pathlib import Path

from siloflow import __version__
from siloflow.errors import InputError, RunError, is_engine_panic
from siloflow.interrupt import taken_signals

EPILOG = """examples:
  siloflow scenarios
  siloflow run void-silo --out runs/void-silo
  siloflow run my-silo.toml --set orifice.width=4 --set seed=7
  siloflow run dem-quick --out runs/q --resume       # continue an interrupted run from its checkpoint
  siloflow export runs/void-silo --format lammps     # for OVITO, VMD, MDAnalysis
  siloflow analyze runs/void-silo                    # docs/measurements.md §5 measurements -> analysis.json + figures
  siloflow analyze "dump.silo.*" --d 0.003 --density 2500 --timestep 1e-4
  siloflow figures runs/dem runs/spot runs/void      # the chapter's figures
  siloflow compare demo-silo --out runs/cmp          # DEM, then void and spot calibrated to it
  siloflow compare demo-silo --out runs/cmp2 --dem runs/cmp/dem   # reuse a DEM run (or dumps)
  siloflow compare demo-silo --out runs/cmp --resume # go on after Ctrl-C or a failure
  siloflow demo                                      # compare on the built-in demo silo
  siloflow sweep benchmarks/beverloo_sweep.toml --workers 2 --fit beverloo   # variants on Dask -> results.csv
  siloflow lammps export dem-quick --set orifice.width=0 --out lmp/quick   # then: mpirun -np 2 lmp -in in.silo
"""


def _add_overrides(parser, example: str) -> None:
    parser.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                        help=f"override a scenario key, e.g. --set {example} (repeatable)")


def _threads(text: str) -> int:
    """``--threads N``: checked here, before any work starts, for every command that takes it."""
    from siloflow.models.base import MAX_THREADS_PER_CORE, max_threads   # (the model API's limit too)

    try:
        n = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be an integer (got {text!r})") from None
    most = max_threads()
    if n < 1:
        raise argparse.ArgumentTypeError(f"must be at least 1 (got {n})")
    if n > most:
        raise argparse.ArgumentTypeError(f"must be at most {most}, {MAX_THREADS_PER_CORE} per core of this "
                                         f"machine (got {n})")
    return n


def _add_threads(parser, what: str = "worker threads for models that use them") -> None:
    parser.add_argument("--threads", type=_threads, default=None, metavar="N", help=f"{what} (default: all cores)")


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="siloflow", description="Granular drainage from silos: void, spot and DEM "
                                "models with shared measurements.", epilog=EPILOG,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--version", action="version", version=f"siloflow {__version__}")
    sub = p.add_subparsers(dest="command", required=True, metavar="COMMAND")

    r = sub.add_parser("run", help="run a scenario into a run directory",
                       description="Run SCENARIO (a built-in name or a TOML path) and write DIR/trajectory.h5, "
                       "scenario.toml, summary.json, log.txt and figures, and DIR/checkpoint.npz "
                       "every run.checkpoint_every snapshots (default 10) and at the end (a DEM pour checkpoints "
                       "too, every run.checkpoint_every x run.snapshot_interval of pour time); --resume continues "
                       "from it, bit-identical to a run that was never interrupted.")
    r.add_argument("scenario", metavar="SCENARIO")
    r.add_argument("--out", metavar="DIR", help="run directory (default: runs/NAME, made unique)")
    _add_overrides(r, "container.width=40")
    _add_threads(r)
    r.add_argument("--force", action="store_true", help="replace DIR if it holds a previous run")
    r.add_argument("--resume", action="store_true",
                   help="continue the run in DIR (default runs/NAME) from DIR/checkpoint.npz (--engine lammps: "
                   "from the newest complete LAMMPS restart file in DIR/restarts); the scenario and "
                   "--set options must resolve to DIR/scenario.toml")
    r.add_argument("--no-figures", action="store_true", help="skip the figures at the end")
    r.add_argument("--quiet", action="store_true", help="no progress output")
    g = r.add_argument_group("LAMMPS engine (DEM from a start state, particles.from)")
    g.add_argument("--engine", choices=["siloflow", "lammps"], default="siloflow",
                   help="who integrates a DEM scenario: siloflow's engine (default) or LAMMPS (deck, data and "
                   "dumps in DIR, converted to DIR/trajectory.h5 afterwards)")
    g.add_argument("--np", type=int, default=1, metavar="N", help="MPI ranks: mpirun -np N lmp (default 1)")
    g.add_argument("--launcher", metavar="CMD", help='replaces "mpirun -np N", e.g. --launcher "srun"')

    s = sub.add_parser("scenarios", help="list the built-in scenarios")
    s.add_argument("--show", metavar="NAME", help="print one scenario, resolved, as TOML")

    e = sub.add_parser("export", help="export a run's trajectory for OVITO, VMD, MDAnalysis or ParaView",
                       description="Export DIR/trajectory.h5 for other tools: a LAMMPS text dump with its "
                       "time sidecar (OVITO, VMD, MDAnalysis; siloflow analyze reads it back with no "
                       "--timestep), VTK .vtp files with a .pvd collection (ParaView, OVITO), or an H5MD file "
                       "in physical units (nm, ps) that MDAnalysis opens with its defaults. See docs/formats.md.")
    e.add_argument("run_dir", metavar="DIR")
    e.add_argument("--format", required=True, choices=["lammps", "vtk", "h5md"])
    e.add_argument("--out", metavar="PATH",
                   help="output file (lammps: default DIR/dump.silo.lammpstrj; h5md: DIR/trajectory.h5md) "
                        "or folder (vtk: default DIR/vtk)")
    e.add_argument("--constant-n", action="store_true",
                   help="lammps: every particle in every frame, those that left parked below the floor "
                        "(MDAnalysis needs a fixed atom count)")
    e.add_argument("--binary", action="store_true", help="vtk: base64 binary arrays (exact, faster) instead of ASCII")
    _analyze_parser(sub)
    _figures_parser(sub)
    _compare_parsers(sub)
    _lammps_parser(sub)
    _sweep_parser(sub)
    return p


def _workers(text: str) -> int:
    try:
        n = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be an integer (got {text!r})") from None
    if n < 1:
        raise argparse.ArgumentTypeError(f"must be at least 1 (got {n})")
    return n


def _sweep_parser(sub) -> None:
    w = sub.add_parser("sweep", help="run the variants of a sweep file on Dask: one table of results",
                       description="Run every variant of SWEEP.toml (a base scenario, [vary] keys with lists or "
                       "ranges, seeds; mode product or zip) as a task on Dask, each into DIR/variants/NAME (a run "
                       "directory, analysed if the sweep says analyze = true), and gather DIR/results.csv and "
                       "DIR/results.parquet, one row per variant. A failed variant is a row with its error; the "
                       "others go on. Rerunning skips finished variants, so an interrupted sweep resumes. "
                       "Exit status 1 if any variant failed. See README, \"siloflow sweep\".")
    w.add_argument("sweep_file", metavar="SWEEP.toml")
    w.add_argument("--out", metavar="DIR", help="sweep folder (default runs/NAME, NAME the sweep's; a rerun "
                   "into it resumes)")
    w.add_argument("--scheduler", metavar="ADDRESS", help="a running Dask scheduler, e.g. tcp://host:8786 (its "
                   "workers must import siloflow and see DIR); default: a local cluster")
    w.add_argument("--workers", type=_workers, metavar="N", help="local worker processes, one thread each "
                   "(default: one per core)")
    w.add_argument("--threads", type=_threads, default=1, metavar="N",
                   help="threads of each variant, for models that use them (default 1)")
    w.add_argument("--fit", choices=["beverloo"], help="afterwards, fit Beverloo's law to the discharge rate "
                   "against orifice.width: DIR/beverloo.json and DIR/beverloo.png")
    w.add_argument("--quiet", action="store_true", help="no progress output")


def _lammps_parser(sub) -> None:
    lp = sub.add_parser("lammps", help="LAMMPS bridge: export a DEM scenario as a LAMMPS input deck",
                        description="The LAMMPS bridge (docs/formats.md): DEM scenarios as LAMMPS runs that compute "
                        "the same forces (docs/physics.md section 4, \"LAMMPS mapping\").")
    lsub = lp.add_subparsers(dest="lammps_command", required=True, metavar="ACTION")
    x = lsub.add_parser("export", help="write DIR/in.silo and DIR/data.silo for a DEM scenario",
                        description="Write DIR/in.silo (input deck: gran/hertz/history or gran/hooke/history with "
                        "siloflow's constants mapped, fix wall/gran walls and floor, gravity, nve/sphere, a canonical "
                        "dump every run.snapshot_interval) and DIR/data.silo (atom style sphere, with Velocities) "
                        "from particles.from, or from a bed poured and settled by siloflow's DEM. "
                        "Then, in DIR: mpirun -np 2 lmp -in in.silo (as root add --allow-run-as-root). "
                        "The floor is closed (orifice.width = 0) or has a slit of at least 1 d (two zero-thickness "
                        "fix wall/gran/region plates, drained particles evaporated below z = -1); a circular "
                        "orifice and run.reinsert with an open orifice have no exact LAMMPS equivalent and are "
                        "refused (exit 2; with orifice.width = 0 nothing drains, and run.reinsert exports).")
    x.add_argument("scenario", metavar="SCENARIO")
    x.add_argument("--out", metavar="DIR", required=True, help="folder for in.silo and data.silo")
    _add_overrides(x, "orifice.width=0")
    _add_threads(x, "threads for pouring the bed when there is no particles.from")


def _compare_parsers(sub) -> None:
    c = sub.add_parser("compare", help="DEM, and void and spot runs calibrated to it (docs/calibration.md section 6): a report",
                       description="Run DEM on SCENARIO (or reuse a DEM run with --dem), calibrate a void run (2D, on "
                       "the (x, z) plane) and a spot run (3D on the reference's own geometry for a 3D reference; "
                       "--spot-dimension 2 maps it to the plane) to it (injection rates from the discharge, b_s from the "
                       "velocity-profile width, w from the particle diffusion), run both, measure all three the same "
                       "way and write DIR/report.md, DIR/report.html (self-contained), DIR/compare.json and figures.")
    c.add_argument("scenario", metavar="SCENARIO", nargs="?", default="demo-silo",
                   help="a DEM scenario (built-in name or TOML path; default demo-silo, the demo's quasi-2D silo); "
                   "with --dem, any model's, of which the spot settings (radius, dz, rule and the relaxation's), seed, bands and units are used")
    _add_overrides(c, "spot.relax=true")
    c.add_argument("--out", required=True, metavar="DIR", help="output folder (DIR/dem, DIR/spot, DIR/void and the report)")
    c.add_argument("--dem", metavar="DIR|FILE", help="reuse this reference run, normally DEM's (a spot or void run is taken too, and the report names "
                   "its model): a run directory, H5MD file, LAMMPS dumps (a glob) or a folder of dumps")
    c.add_argument("--spot-dimension", type=int, choices=(2, 3), default=None,
                   help="the spot run's dimension: 3 (default for a 3D reference) on the reference's own geometry, "
                   "or 2 on its (x, z) plane with the discharge mapping")
    _add_refine_seeds(c)
    _add_threads(c, "worker threads of the DEM and spot runs")
    c.add_argument("--force", action="store_true", help="replace DIR if it holds a previous comparison (kept until the new one is written)")
    c.add_argument("--resume", action="store_true", help="continue the comparison in DIR that failed or was interrupted, "
                   "with the same arguments: its finished runs are reused, an interrupted one continues from its checkpoint")
    c.add_argument("--quiet", action="store_true", help="no progress output")
    _source_options(c)
    d = sub.add_parser("demo", help="compare the three models on a small built-in silo (a few minutes)",
                       description="siloflow compare on the built-in quasi-2D silo demo-silo (4,000 spheres): "
                       "DEM, then void and spot runs calibrated to it, and the report.")
    d.add_argument("--out", default="runs/demo", metavar="DIR", help="output folder (default runs/demo; replaced "
                   "if it holds a previous comparison)")
    _add_refine_seeds(d, default=0)
    _add_threads(d, "worker threads of the DEM and spot runs")
    d.add_argument("--quiet", action="store_true", help="no progress output")


def _add_refine_seeds(p, default: int = 4) -> None:
    p.add_argument("--refine-seeds", type=int, default=default, metavar="N",
                   help="second calibration pass: rerun the spot model with b_s and w rescaled by the reference's "
                   f"b and b_p over the first pass's, over N seeds in parallel (Dask) into DIR/spot-refined "
                   f"(default {default}; 0: one pass only)")


def _range(text: str):
    """``LO:HI`` (either may be empty for an open end) as two floats."""
    lo, sep, hi = text.partition(":")
    try:
        if not sep:
            raise ValueError
        pair = (float(lo) if lo.strip() else float("-inf"), float(hi) if hi.strip() else float("inf"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected LO:HI, e.g. 3.2: or -2:2, got {text!r}") from None
    if not pair[0] < pair[1]:
        raise argparse.ArgumentTypeError(f"needs LO < HI, got {text!r}")
    return pair


def _floats(text: str):
    try:   # (whether they are finite, check_options says, naming the option)
        return [float(v) for v in text.rstrip().removesuffix(",").split(",")]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected numbers separated by commas, got {text!r}") from None


def _centres(text: str):
    try:
        return [(float(a), float(b)) for a, b in (c.split(":") for c in text.rstrip().removesuffix(",").split(","))]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected X:Z centres separated by commas, e.g. 0:88,14:88,0:32, "
                                         f"got {text!r}") from None


def _source_options(p) -> None:
    g = p.add_argument_group("units and dumps")
    g.add_argument("--d", type=float, metavar="M", help="particle diameter in metres (for mm/s and kg/s; "
                   "default from the run or a dump's siloflow sidecar; none for other dumps)")
    g.add_argument("--density", type=float, metavar="KG_M3", help="material density in kg/m^3 (for kg/s)")
    g.add_argument("--timestep", type=float, metavar="TAU", help="time per step, for dumps without ITEM: TIME "
                   "(an exported dump's sidecar has its times: a different value warns)")


def _analyze_parser(sub) -> None:
    a = sub.add_parser("analyze", help="measure a trajectory (docs/measurements.md section 5): analysis.json and figures",
                       description="Measure a run directory, an H5MD file or LAMMPS/LIGGGHTS dumps (a glob such "
                       "as 'dump.silo.*'): velocity profiles and discharge, the mean velocity field, velocity "
                       "correlations, diffusion and neighbour persistence through a window, packing validity, "
                       "mixing pictures. Writes OUT/analysis.json (every number with unit and error), "
                       "OUT/analysis.npz and OUT/analysis_*.png. Places default to the container's.")
    a.add_argument("inputs", nargs="+", metavar="DIR|FILE", help="run directory, H5MD file, dump file or glob; "
                   "several: each is analysed, and diffusion is checked to collapse on distance dropped")
    a.add_argument("--out", metavar="DIR", help="output folder (default: the run directory, or the dumps' "
                   "folder; a file exported into a run's folder gets FILE.analysis/ beside it; with several "
                   "inputs, where the collapse check goes)")
    a.add_argument("--start", type=float, default=float("-inf"), metavar="T", help="first time used, tau")
    a.add_argument("--stop", type=float, default=float("inf"), metavar="T", help="last time used, tau")
    a.add_argument("--heights", type=_floats, metavar="Z,Z", help="velocity profile heights, d (default 0.1 and "
                   "0.3 of the fill height)")
    a.add_argument("--slab", type=float, default=2.0, metavar="D", help="profile slab thickness, d (default 2)")
    a.add_argument("--regions", type=_centres, metavar="X:Z,...", help="correlation test square centres, d "
                   "(default the chapter's, scaled: (0, 0.8 F), (0.28 W, 0.8 F), (0, 0.29 F), F the fill height, W the width)")
    a.add_argument("--side", type=float, default=16.0, metavar="D", help="test square side, d (default 16)")
    a.add_argument("--wall-slice", type=_range, metavar="LO:HI", help="front-wall slice in y, d (default y > depth/2 - 0.8)")
    a.add_argument("--bulk-slice", type=_range, metavar="LO:HI", help="bulk slice in y, d (default |y| < depth/4)")
    a.add_argument("--r-max", type=float, default=8.0, metavar="D", help="largest r of C(r), d (default 8)")
    a.add_argument("--window", type=_range, metavar="ZLO:ZHI", help="observation window heights, d (default "
                   "Choi's: 0.33 of the fill height, centred at 0.57 of it)")
    a.add_argument("--window-x", type=_range, metavar="LO:HI", help="window extent in x, d (default -8.5:8.5, at most the container's half-width)")
    a.add_argument("--window-y", type=_range, metavar="LO:HI", help="window extent in y, d (default all)")
    a.add_argument("--cutoff", type=float, default=1.2, metavar="D", help="neighbour cut-off, d (default 1.2)")
    a.add_argument("--overlap", type=float, default=0.1, metavar="D", help="overlap threshold, d (default 0.1)")
    a.add_argument("--packing-every", type=int, metavar="N", help="packing on every N-th frame "
                   "(default: at most 50 frames)")
    a.add_argument("--mixing-view", choices=["slice", "projection"], default="slice",
                   help="3D mixing pictures: the bulk slice, or every particle seen from the front")
    _source_options(a)
    a.add_argument("--no-figures", action="store_true", help="only analysis.json and analysis.npz")
    a.add_argument("--quiet", action="store_true", help="no progress output")


def _figures_parser(sub) -> None:
    from siloflow.plot import CHAPTER

    f = sub.add_parser("figures", help="redraw the chapter's figures, from theory and from runs",
                       description="Theory alone: Fig. 2-2 (void-model tracer density) and 2-4 (spot-model C(r)). "
                       "From runs: 2-6 velocity profiles at two heights, 2-7/2-8 correlations in three test "
                       "squares (wall and bulk slices), 2-9 the runs side by side, 2-10 overlap close-ups "
                       "near the orifice.")
    f.add_argument("runs", nargs="*", metavar="DIR|FILE", help="runs to draw from (none: theory figures only)")
    f.add_argument("--out", metavar="DIR", help="output folder (default: the run directory for one run, else figures/)")
    f.add_argument("--time", type=float, metavar="T", help="time of the side-by-side snapshots, tau "
                   "(default the last time all runs reach)")
    f.add_argument("--only", type=lambda t: t.split(","), metavar="FIG,...",
                   help=f"draw only these ({', '.join(CHAPTER)})")
    _source_options(f)
    f.add_argument("--quiet", action="store_true", help="no progress output")


def _options(args):
    from siloflow.analysis import Options

    return Options(heights=args.heights, slab=args.slab, regions=args.regions, side=args.side,
                   wall_slice=args.wall_slice, bulk_slice=args.bulk_slice, r_max=args.r_max,
                   window=args.window, window_x=args.window_x, window_y=args.window_y, cutoff=args.cutoff,
                   overlap=args.overlap, start=args.start, stop=args.stop, packing_every=args.packing_every,
                   mixing_view=args.mixing_view)


def _check_units(args) -> None:
    for name in ("d", "density", "timestep"):
        v = getattr(args, name)
        if v is not None and not (math.isfinite(v) and v > 0):
            raise InputError(f"--{name}: must be a positive finite number (got {v})")
    d, rho = args.d or 1.0, args.density or 1.0
    if not math.isfinite(rho * d * d * d):  # (d**3 would raise rather than overflow)
        raise InputError(f"--d: {args.d} m with --density {args.density} gives a particle mass that overflows")
    t = getattr(args, "time", None)
    if t is not None and not (math.isfinite(t) and t >= 0):
        raise InputError(f"--time: must be a finite time at least 0 (got {t})")


def _cmd_analyze(args) -> int:
    from siloflow.analysis import check_options
    from siloflow.io.atomic import check_out_dir
    from siloflow.report.analyze import analyze_source, open_analysis

    options = _options(args)
    check_options(options)
    _check_units(args)
    if args.out:
        check_out_dir(args.out)
    reports = []
    single_out = args.out if len(args.inputs) == 1 else None
    # every input opened and checked before any is measured: a bad one among several writes nothing
    # (each holds its file open until measured: the soft limit on open files raised to fit them)
    _room_for_open_files(len(args.inputs))
    opened, problems = [], []
    for path in args.inputs:
        try:
            opened.append(open_analysis(path, options=options, out=single_out, d=args.d, density=args.density,
                                        timestep=args.timestep, check_places=True))
        except InputError as exc:
            problems.append(str(exc))
    # one run named twice (RUN and RUN/trajectory.h5, a dumps folder and its glob) would be
    # measured twice into one folder and "collapse" on itself
    if not problems:                    # (then opened is aligned with the inputs)
        seen: dict[str, str] = {}
        for path, (src, _) in zip(args.inputs, opened):
            where = os.path.realpath(src.out_dir)
            if where in seen:
                problems.append(f"{path}: the same run as {seen[where]} (both analyses would go to "
                                f"{src.out_dir}); give each run once")
            seen.setdefault(where, path)
    if len(problems) == 1:
        raise InputError(problems[0])
    if problems:
        raise InputError(f"analyze: {len(problems)} of {len(args.inputs)} inputs have problems:\n"
                         + "\n".join(f"  {line}" for p in problems for line in p.splitlines()))
    for src, opts in opened:
        try:
            rep = analyze_source(src, opts, figures=not args.no_figures, progress=not args.quiet)
        finally:                        # (its file no longer needed: the results are in rep)
            getattr(src.trajectory, "close", lambda: None)()
        print("\n".join(rep.summary))
        print(f"  wrote {rep.files[0]}" + (f" and {len(rep.files) - 1} more files in {rep.files[0].parent}"
                                           if len(rep.files) > 1 else ""))
        reports.append(rep)
    if len(reports) > 1:
        _collapse(reports, Path(args.out) if args.out else reports[0].source.out_dir, not args.no_figures)
    return 0


def _room_for_open_files(n: int) -> None:
    """Raise the soft limit on open files (1,024 on many systems) toward its hard limit where
    ``n`` inputs, a few files each, would not fit under it."""
    try:
        import resource
        soft, hard = resource.getrlimit(resource.RLIMIT_NOFILE)
        want = 4 * n + 64
        if soft != resource.RLIM_INFINITY and soft < want:
            resource.setrlimit(resource.RLIMIT_NOFILE, (want if hard == resource.RLIM_INFINITY else min(want, hard), hard))
    except (ImportError, ValueError, OSError):
        pass


def collapse_verdict(check: dict) -> str:
    """What the diffusion of several runs collapses on, in words (analysis.collapse's result)."""
    return {(True, False): "distance dropped, not time", (False, True): "time, not distance dropped",
            (True, True): "both distance and time", (False, False): "neither distance nor time"}[
        (bool(check["collapses_on_distance"]), bool(check["collapses_on_time"]))]


def _collapse(reports, out: Path, figures: bool) -> None:
    from siloflow.analysis import collapse

    runs = [(r.source.path, r.results.diffusion) for r in reports if r.results.diffusion is not None]
    if len(runs) < 2:
        print("collapse check: needs diffusion from at least two inputs")
        return
    check = collapse([d for _, d in runs], [p for p, _ in runs])
    from siloflow.io.atomic import make_out_dir, write_json
    make_out_dir(out)
    write_json(out / "diffusion_collapse.json", check)
    verdict = collapse_verdict(check)
    models = sorted({r.source.geometry.model or "unknown" for r in reports if r.results.diffusion is not None})
    if len(models) > 1:     # the check is of one material at several flow rates (Choi et al.), not across models
        print(f"siloflow: warning: the collapse check compares runs of different models ({', '.join(models)}); it "
              "asks whether one system's diffusion follows distance dropped over flow rates, which runs of "
              "different models do not answer", file=sys.stderr)
    print(f"collapse check over {len(runs)} runs: diffusion collapses on {verdict} "
          f"(b_p: p = {check['distance']['p']:.3g}; D_t: p = {check['time']['p']:.3g}) -> {out / 'diffusion_collapse.json'}")
    if figures:
        from siloflow.plot.analyses import diffusion_figure
        path = diffusion_figure(runs, out / "diffusion_collapse.png", title="Diffusion collapse across runs")
        print(f"  figure: {path}")
    else:   # an earlier check's figure would no longer be this json's
        (out / "diffusion_collapse.png").unlink(missing_ok=True)


def _cmd_figures(args) -> int:
    from siloflow.io.atomic import check_out_dir
    from siloflow.plot import CHAPTER
    from siloflow.plot.chapter import chapter_figures

    _check_units(args)
    if args.only is not None and "" in args.only:
        raise InputError(f"--only: an empty figure name in {','.join(args.only)!r} (choose from {', '.join(CHAPTER)})")
    unknown = [f for f in (args.only or []) if f not in CHAPTER]
    if unknown:
        raise InputError(f"--only: unknown figure {', '.join(unknown)} (choose from {', '.join(CHAPTER)})")
    out = check_out_dir(Path(args.out) if args.out else (Path(args.runs[0]) if len(args.runs) == 1 and
                                                         Path(args.runs[0]).is_dir() else Path("figures")))
    files = chapter_figures(args.runs, out, time=args.time, only=args.only, progress=not args.quiet,
                            d=args.d, density=args.density, timestep=args.timestep)
    for name, path in files.items():
        print(f"{name:<14} {path}")
    return 0


def _default_out(name: str) -> Path:
    base = Path("runs") / name
    out, k = base, 1
    while out.exists() and any(out.iterdir()):
        k += 1
        out = base.with_name(f"{base.name}-{k}")
    return out


def _cmd_run(args) -> int:
    from siloflow.run import run
    from siloflow.scenario import load_scenario

    scenario = load_scenario(args.scenario, args.overrides)
    width = scenario.orifice.width
    if scenario.model in ("void", "spot") and 0 < width < 1:
        # their discharge is an input (voids or spots injected at a rate): nothing jams
        print(f"siloflow: warning: orifice.width = {width:g} d is narrower than a particle; the {scenario.model} model "
              f"drains through it at the rate it is given all the same (a DEM silo would jam)", file=sys.stderr)
    out = Path(args.out) if args.out else (Path("runs") / scenario.name if args.resume
                                           else _default_out(scenario.name))
    if args.engine == "lammps":
        from siloflow.bridges.lammps_run import run_lammps

        summary = run_lammps(scenario, out, np_=args.np, launcher=args.launcher, force=args.force,
                             progress=not args.quiet, resume=args.resume)
    else:
        if args.np != 1 or args.launcher:
            raise InputError("--np, --launcher: only with --engine lammps (siloflow's engine takes --threads)")
        summary = run(scenario, out, force=args.force, progress=not args.quiet, threads=args.threads,
                      resume=args.resume)
    if summary["discharge_rate"].get("note"):
        print(f"siloflow: warning: the discharge: {summary['discharge_rate']['note']}", file=sys.stderr)
    packing = (summary.get("model_figures") or {}).get("packing") or {}
    from siloflow.models.spot import PACKING_MAX_SWEEPS, PACKING_TOLERANCE
    if packing.get("relaxed") is False and packing["max_overlap"] > 2 * PACKING_TOLERANCE:   # (stuck, not just short)
        print(f"siloflow: warning: the generated packing still overlaps by {packing['max_overlap']:.3g} d after "
              f"{PACKING_MAX_SWEEPS} sweeps (the generator stops at {PACKING_TOLERANCE:g} d): "
              f"particles.packing_fraction = {scenario.particles.packing_fraction:g} is near the densest this "
              "container takes; a lower one starts from a valid packing", file=sys.stderr)
    fill = (summary.get("model_figures") or {}).get("fill") or {}
    if fill.get("settled") is False:
        d = scenario.dem
        print(f"siloflow: warning: the poured bed did not settle within dem.settle_max_time = {d.settle_max_time:g} tau "
              f"(kinetic energy per particle {fill.get('kinetic_energy_per_particle', float('nan')):.3g}, "
              f"dem.settle_ke = {d.settle_ke:g}); the orifice opened on a moving bed", file=sys.stderr)
    if not args.no_figures:
        from siloflow.io.atomic import write_json
        from siloflow.plot.run import run_figures

        summary["figures"] = run_figures(out)
        write_json(out / "summary.json", summary)
    rate, stopped = summary["discharge_rate"]["value"], summary.get("flow_stopped_tau")
    flow = "no rate" if rate is None else f"{rate:.4g} per tau"
    if stopped is not None:
        flow += f" while it flowed; the flow stopped at t = {stopped:.4g} tau"
    print(f"{scenario.name}: {summary['particles']} particles, {summary['discharged']} discharged "
          f"({flow}) in {summary['wall_time_s']:.2f} s wall")
    print(f"run directory: {out}")
    for name in summary.get("figures", {}).values():
        if (out / name).is_file():  # (a finished run resumed keeps its summary, not always its figures)
            print(f"  figure: {out / name}")
    return 0


def _cmd_scenarios(args) -> int:
    from siloflow.scenario import builtin_names, load_scenario

    if args.show:
        print(load_scenario(args.show).to_toml(), end="")
        return 0
    for name in builtin_names():
        scn = load_scenario(name)
        print(f"{name:<24} {scn.model:<5} {scn.dimension}D  {scn.description}")
    return 0


#: The files of a run directory that an export must not write over.
RUN_FILES = ("scenario.toml", "trajectory.h5", "summary.json", "log.txt", "checkpoint.npz", "analysis.json",
             "analysis.npz", "mixing.png", "velocity_profile.png", "correlation.png")


def _export_target(target: Path, source: Path) -> Path:
    """``--out`` of an export, checked: not the trajectory it reads, nor a file of a run."""
    from siloflow.io.lammps_dump import FAMILY_PREFIX, SIDECAR
    from siloflow.io.trajectory import pattern_files
    from siloflow.run import RUN_MARKER

    files = pattern_files(source)
    inputs = [source] if files is None else [Path(p) for p in files]
    inputs = [p / "trajectory.h5" if p.is_dir() else p for p in inputs]
    if any(target.exists() and p.exists() and os.path.samefile(target, p) for p in inputs):
        raise InputError(f"--out {target}: is the trajectory this export reads; give another file name")
    in_run = (target.parent / RUN_MARKER).is_file()
    if in_run and (target.name in RUN_FILES or (target.name.startswith("analysis_") and target.suffix == ".png")):
        raise InputError(f"--out {target}: is a file of the run in {target.parent}; give another file name")
    if target.name.endswith(SIDECAR) or (target.name.startswith(FAMILY_PREFIX) and target.suffix == ".json"):
        raise InputError(f"--out {target}: is the name of a dump's sidecar ({SIDECAR}); give another file name")
    return target


def _cmd_export(args) -> int:
    from siloflow.io.atomic import check_out_file, make_out_dir
    from siloflow.io.trajectory import open_trajectory, pattern_files

    run_dir = Path(args.run_dir)
    for option, fmt in (("constant_n", "lammps"), ("binary", "vtk")):
        if getattr(args, option) and args.format != fmt:
            raise InputError(f"--{option.replace('_', '-')}: applies to --format {fmt} only (got --format {args.format})")
    traj = open_trajectory(run_dir)
    if len(traj) == 0:                 # as analyze refuses it; before anything is written
        raise InputError(f"{run_dir}: the trajectory has no frame")
    # without --out, the output goes beside the input: in a run folder given, else in the folder
    # of the file (an H5MD file, a dump, or a pattern's first dump)
    files = pattern_files(run_dir)
    beside = run_dir if run_dir.is_dir() else Path(files[0] if files else run_dir).parent
    one_file = {"lammps": "dump.silo.lammpstrj", "h5md": "trajectory.h5md"}.get(args.format)
    if one_file:
        default = beside / one_file
        if not args.out and any(default.exists() and os.path.samefile(default, p) for p in files or [run_dir]):
            raise InputError(f"{run_dir}: the default output {default} is the file this export reads; give --out")
        target = check_out_file(_export_target(Path(args.out), run_dir) if args.out else default)
    if args.format == "lammps":
        from siloflow.io.lammps_dump import write_dump
        from siloflow.io.source import run_record
        make_out_dir(target.parent)
        write_dump(iter(traj), target, constant_n=args.constant_n, run=run_record(traj))
    elif args.format == "h5md":
        from siloflow.io.h5md import write_physical_h5md
        from siloflow.io.source import open_source
        units = open_source(run_dir).units
        if not (units.d_m and units.tau_s):
            raise InputError(f"{run_dir}: the trajectory gives no particle diameter in metres (/parameters d_m), "
                             "which the physical units need")
        make_out_dir(target.parent)
        target = write_physical_h5md(traj, target,
                                     d_m=units.d_m, tau_s=units.tau_s, scenario_text=getattr(traj, "scenario_text", ""))
    else:
        from siloflow.io.vtk import write_vtk
        folder = Path(args.out) if args.out else beside / "vtk"
        fresh = not folder.exists()
        folder = make_out_dir(folder)
        try:
            target = write_vtk(iter(traj), folder, binary=args.binary)
        except BaseException:
            if fresh:                  # an export stopped on the way leaves no folder it made
                shutil.rmtree(folder, ignore_errors=True)
            raise
    print(f"wrote {target} ({len(traj)} frames)")
    return 0


def _cmd_lammps(args) -> int:
    from siloflow.bridges.lammps import check_exportable, export, find_lmp
    from siloflow.scenario import load_scenario

    scenario = load_scenario(args.scenario, args.overrides)
    check_exportable(scenario)
    deck, data, state = export(scenario, args.out, threads=args.threads)
    print(f"wrote {deck}, {data} ({len(state.positions)} particles from {state.source}) and "
          f"{deck.parent / 'siloflow-dump.silo.json'} (the dumps' container and times, for siloflow analyze)")
    lmp = find_lmp() or "lmp"
    print(f"run it: cd {deck.parent} && mpirun -np 2 {lmp} -in {deck.name}   (as root: mpirun --allow-run-as-root ...)")
    return 0


def _cmd_compare(args) -> int:
    from siloflow.report.compare import compare, print_comparison
    from siloflow.scenario import load_scenario

    _check_units(args)
    source = {k: getattr(args, k) for k in ("d", "density", "timestep") if getattr(args, k) is not None}
    scenario = load_scenario(args.scenario, args.overrides)
    with _kept_hint(args.out, "the same command with --resume"):
        res = compare(scenario, args.out, dem=args.dem, threads=args.threads, force=args.force, resume=args.resume,
                      progress=not args.quiet, source_options=source, spot_dimension=args.spot_dimension,
                      refine_seeds=args.refine_seeds)
    print_comparison(res)
    return 0


def _cmd_demo(args) -> int:
    from siloflow.report.compare import demo, print_comparison

    with _kept_hint(args.out, "the same command"):
        res = demo(args.out, threads=args.threads, progress=not args.quiet, refine_seeds=args.refine_seeds)
    print_comparison(res)
    return 0


@contextlib.contextmanager
def _kept_hint(out: str, how: str):
    """A comparison that fails or is stopped keeps its runs so far (unless it put an old one back):
    say so, and how to go on."""
    from siloflow.report.compare import unfinished

    try:
        yield
    except (RunError, KeyboardInterrupt):
        if unfinished(out):
            print(f"siloflow: the comparison so far is kept in {out}; {how} goes on from it", file=sys.stderr)
        raise


def _cmd_sweep(args) -> int:
    from siloflow.report.sweep import sweep
    from siloflow.report.sweep_file import read_sweep

    spec = read_sweep(args.sweep_file)
    if args.scheduler and args.workers:
        raise InputError("--workers: the workers of --scheduler are its own; give one or the other")
    out = Path(args.out) if args.out else Path("runs") / spec.name
    if args.fit == "beverloo":
        from siloflow.report.beverloo import check_sweep
        check_sweep(spec)       # before the variants run, not after
    result = sweep(spec, out, scheduler=args.scheduler, workers=args.workers, threads=args.threads,
                   progress=not args.quiet, source=args.sweep_file)
    t = result.table
    print(f"{spec.name}: {len(t)} variants: {len(result.ran)} ran, {len(result.skipped)} already done, "
          f"{len(result.failed)} failed")
    for _, row in t.iterrows():
        if row["status"] == "ok":
            rate, err = row["discharge_rate"], row["discharge_rate_error"]
            err = 0.0 if abs(err) <= 1e-9 * abs(rate) else err     # an exact line's fit leaves ~1e-16
            print(f"  {row['variant']:<40} {rate:10.4g} ± {err:.2g} per tau  {row['wall_time_s']:8.2f} s")
        else:
            print(f"  {row['variant']:<40} failed: {row['error']}")
    print(f"table: {out / 'results.csv'} and {out / 'results.parquet'}")
    if args.fit == "beverloo":
        from siloflow.report.beverloo import describe, fit_sweep
        print("\n".join(describe(fit_sweep(out, t))))
        print(f"  wrote {out / 'beverloo.json'} and {out / 'beverloo.png'}")
    elif result.ran and (out / "beverloo.json").exists():   # a fit of the table before these runs
        for stale in ("beverloo.json", "beverloo.png"):
            (out / stale).unlink(missing_ok=True)
        print(f"  removed {out / 'beverloo.json'} and .png: they fitted the table before this sweep (--fit beverloo "
              "fits it again)")
    if result.failed:
        print(f"siloflow: {len(result.failed)} of {len(t)} variants failed (rerun to retry them)", file=sys.stderr)
        return 1
    return 0


COMMANDS = {"run": _cmd_run, "sweep": _cmd_sweep, "lammps": _cmd_lammps, "scenarios": _cmd_scenarios, "export": _cmd_export,
            "analyze": _cmd_analyze, "figures": _cmd_figures,
            "compare": _cmd_compare, "demo": _cmd_demo}


#: File-system errors that come from the paths given (exit 2, bad input); others (a full disk)
#: are the run's failure (exit 1).
BAD_PATH = {errno.ENAMETOOLONG, errno.EACCES, errno.EPERM, errno.EROFS, errno.ENOENT, errno.ENOTDIR, errno.EISDIR,
            errno.ELOOP}


def _negative_values_joined(parser: argparse.ArgumentParser, argv: list[str]) -> list[str]:
    """``argv`` with each value that starts with a minus sign and a digit or point (``-1.5:1.5``,
    ``-2e-3``) joined to the option it follows (``--bulk-slice=-1.5:1.5``): argparse would take
    it for an option, and say the option before it expected an argument."""
    takes_value = set()
    for action in parser._actions:                      # the subcommands' options (argparse's own tables)
        for sub in (action.choices or {}).values() if isinstance(action, argparse._SubParsersAction) else ():
            takes_value |= {o for a in sub._actions if a.option_strings and a.nargs is None and a.const is None
                            and not isinstance(a, (argparse._StoreTrueAction, argparse._HelpAction)) for o in a.option_strings}
    out: list[str] = []
    for tok in argv:
        if out and out[-1] in takes_value and len(tok) > 1 and tok[0] == "-" and (tok[1].isdigit() or tok[1] == "."):
            out[-1] = f"{out[-1]}={tok}"
        else:
            out.append(tok)
    return out


def main(argv: list[str] | None = None) -> int:
    # Ctrl-C and SIGTERM alike stop a run cleanly (SIGTERM's default would end this process at
    # once and leave LAMMPS under mpirun running), even where Python swallows the first
    # KeyboardInterrupt (siloflow.interrupt)
    with taken_signals():
        return _main(argv)


def _main(argv: list[str] | None) -> int:
    try:
        parser = _parser()
        args = parser.parse_args(_negative_values_joined(parser, sys.argv[1:] if argv is None else list(argv)))
    except SystemExit as exc:               # argparse: --help (0) or a bad option (2, message printed)
        return int(exc.code or 0)
    try:
        if getattr(args, "out", None) == "":     # not the same as leaving --out out
            raise InputError("--out: an empty path; give a folder or file name, or leave --out out")
        return COMMANDS[args.command](args)
    except InputError as exc:
        print(f"siloflow: error: {exc}", file=sys.stderr)
        return 2
    except RunError as exc:
        print(f"siloflow: run failed: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print("siloflow: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:  # output piped into `head` and the like
        sys.stderr.close()
        return 0
    except OSError as exc:   # what the file system refused where no check foresaw it: no traceback
        where = f"{exc.filename}: " if exc.filename else ""
        print(f"siloflow: error: {where}{exc.strerror or exc}", file=sys.stderr)
        return 2 if exc.errno in BAD_PATH else 1
    except BaseException as exc:
        if not is_engine_panic(exc):
            raise
        print(f"siloflow: run failed: the engine stopped on an internal error ({exc}). This is a bug in "
              f"siloflow, not in the input: please report it with the scenario and command "
              f"(RUST_BACKTRACE=1 shows where it stopped)", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
