"""The ``siloflow`` command line (DESIGN.md, "Command line").

Exit status: 0 done; 2 invalid input (message names the key or file, nothing written);
1 a run that failed, with the reason; 130 interrupted.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from . import __version__
from .errors import InputError, RunError

EPILOG = """examples:
  siloflow scenarios
  siloflow run void-silo --out runs/void-silo
  siloflow run my-silo.toml --set orifice.width=4 --set seed=7
  siloflow export runs/void-silo --format lammps     # for OVITO, VMD, MDAnalysis
"""


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="siloflow", description="Granular drainage from silos: void, spot and DEM "
                                "models with shared measurements.", epilog=EPILOG,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--version", action="version", version=f"siloflow {__version__}")
    sub = p.add_subparsers(dest="command", required=True, metavar="COMMAND")

    r = sub.add_parser("run", help="run a scenario into a run directory",
                       description="Run SCENARIO (a built-in name or a TOML path) and write DIR/trajectory.h5, "
                       "scenario.toml, summary.json, log.txt and figures.")
    r.add_argument("scenario", metavar="SCENARIO")
    r.add_argument("--out", metavar="DIR", help="run directory (default: runs/NAME, made unique)")
    r.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="override a scenario key, e.g. --set container.width=40 (repeatable)")
    r.add_argument("--threads", type=int, default=None, metavar="N",
                   help="worker threads for models that use them (default: all cores)")
    r.add_argument("--force", action="store_true", help="replace DIR if it holds a previous run")
    r.add_argument("--no-figures", action="store_true", help="skip the figures at the end")
    r.add_argument("--quiet", action="store_true", help="no progress output")

    s = sub.add_parser("scenarios", help="list the built-in scenarios")
    s.add_argument("--show", metavar="NAME", help="print one scenario, resolved, as TOML")

    e = sub.add_parser("export", help="export a run's trajectory to LAMMPS dumps or VTK",
                       description="Export DIR/trajectory.h5 for other tools: a LAMMPS text dump "
                       "(OVITO, VMD, MDAnalysis) or VTK .vtp files with a .pvd collection (ParaView).")
    e.add_argument("run_dir", metavar="DIR")
    e.add_argument("--format", required=True, choices=["lammps", "vtk"])
    e.add_argument("--out", metavar="PATH",
                   help="output file (lammps, default DIR/dump.silo.lammpstrj) or folder (vtk, default DIR/vtk)")
    return p


def _default_out(name: str) -> Path:
    base = Path("runs") / name
    out, k = base, 1
    while out.exists() and any(out.iterdir()):
        k += 1
        out = base.with_name(f"{base.name}-{k}")
    return out


def _cmd_run(args) -> int:
    from .run import run
    from .scenario import load_scenario

    if args.threads is not None and args.threads < 1:
        raise InputError(f"--threads: must be at least 1 (got {args.threads})")
    scenario = load_scenario(args.scenario, args.overrides)
    out = Path(args.out) if args.out else _default_out(scenario.name)
    summary = run(scenario, out, force=args.force, progress=not args.quiet, figures=not args.no_figures,
                  threads=args.threads)
    rate = summary["discharge_rate"]["value"]
    print(f"{scenario.name}: {summary['particles']} particles, {summary['discharged']} discharged "
          f"({rate:.4g} per tau) in {summary['wall_time_s']:.2f} s wall")
    print(f"run directory: {out}")
    for name in summary.get("figures", {}).values():
        print(f"  figure: {out / name}")
    return 0


def _cmd_scenarios(args) -> int:
    from .scenario import builtin_names, load_scenario

    if args.show:
        print(load_scenario(args.show).to_toml(), end="")
        return 0
    for name in builtin_names():
        scn = load_scenario(name)
        print(f"{name:<24} {scn.model:<5} {scn.dimension}D  {scn.description}")
    return 0


def _cmd_export(args) -> int:
    from .trajectory import open_trajectory

    run_dir = Path(args.run_dir)
    traj = open_trajectory(run_dir)
    if args.format == "lammps":
        from .formats.lammps import write_dump
        target = Path(args.out) if args.out else run_dir / "dump.silo.lammpstrj"
        write_dump(iter(traj), target)
    else:
        from .formats.vtk import write_vtk
        folder = Path(args.out) if args.out else run_dir / "vtk"
        folder.mkdir(parents=True, exist_ok=True)
        target = write_vtk(iter(traj), folder)
    print(f"wrote {target} ({len(traj)} frames)")
    return 0


COMMANDS = {"run": _cmd_run, "scenarios": _cmd_scenarios, "export": _cmd_export}


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    try:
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


if __name__ == "__main__":
    sys.exit(main())
