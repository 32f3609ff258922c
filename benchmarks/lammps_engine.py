"""``siloflow run --engine lammps`` against siloflow's engine on one bed, side by side, and the
expected cost of the built-in ``dem-choi-silo`` extrapolated from the measured rates.

Both engines drain the same start state (``particles.from``: a run directory or data file) with
the same scenario and overrides, each ``siloflow run`` its own process, one after the other
(alternated when repeated); the rate is summary.json's ``particle_steps_per_s`` (particle-steps
since the orifice opened over the run's wall time, conversion of the dumps not included for
LAMMPS: see ``wall_time_s``), the discharge its ``discharged``, and the discharge rate after the
transient (``--skip-tau``, default the first tau) is the trajectory's recorded count over the
rest of the run, its error from ``--blocks`` consecutive blocks in time
(siloflow.analysis.discharge). ``--scenario`` picks the base scenario (default dem-quick).

The Choi silo (docs/physics.md §4.8; 174,249 spheres) costs, in particle-steps at dt = 1e-4:

* pour: B = ceil(N / n_b) batches of n_b = pour_fraction x region volume / (pi/6) spheres,
  one every t_b = sqrt(2 (pour_high - pour_low) / g) (the top of a batch falls to pour_low),
  holding on average N/2 spheres: N/2 x B t_b / dt;
* settle: N x T_settle / dt with T_settle from 20 tau to dem.settle_max_time (100 tau);
* drain: N x run.duration / dt (the slit lets out a few per cent in 200 tau).

Pouring is siloflow's (``--engine lammps`` starts from a bed), so the pour is divided by
siloflow's rate, the drain by each engine's.

    .venv/bin/python benchmarks/lammps_engine.py BED [--set KEY=VALUE ...] [--np 1,2] [--repeat 1]
    .venv/bin/python benchmarks/lammps_engine.py /tmp/bed --set 'orifice.shape="slit"' --set orifice.width=3
    nice -n 5 .venv/bin/python benchmarks/lammps_engine.py /tmp/bed20k.data --scenario dem-correlation-silo \
        --set container.fill_height=45 --set run.reinsert_height=50 --set run.duration=10 \
        --set run.snapshot_interval=0.1 --np 1 --skip-tau 1 --blocks 9 [--engines lammps] \
        [--launcher benchmarks/lammps_frictionless_rim.sh] [--keep DIR]
"""

from __future__ import annotations

import argparse
import json
import math
import os
import subprocess
import sys
import tempfile
from pathlib import Path

from siloflow.analysis.discharge import discharge_from_counts
from siloflow.io.trajectory import open_trajectory
from siloflow.models.dem import particle_count, pour_region
from siloflow.scenario import load_scenario


def run_once(scenario: str, bed: str, sets: list[str], engine: str, np_: int, out: Path,
             launcher: str | None = None) -> dict:
    cmd = [sys.executable, "-m", "siloflow.cli", "run", scenario, "--set", f'particles.from="{bed}"',
           *[a for s in sets for a in ("--set", s)], "--engine", engine, "--out", str(out), "--force",
           "--no-figures", "--quiet"]
    if engine == "lammps":
        cmd += ["--np", str(np_)] + (["--launcher", launcher] if launcher else [])
    else:
        cmd += ["--threads", str(np_)]
    done = subprocess.run(cmd, capture_output=True, text=True)
    if done.returncode != 0:
        raise SystemExit(f"{' '.join(cmd)} failed:\n{done.stderr[-3000:]}")
    return json.loads((out / "summary.json").read_text())


def steady_discharge(out: Path, skip_tau: float, blocks: int):
    """Rate and block error of the recorded discharge from ``skip_tau`` on."""
    times, counts = open_trajectory(out).discharge()
    return discharge_from_counts(times, counts, blocks=blocks, start=skip_tau)


def choi_particle_steps() -> dict:
    scn = load_scenario("dem-choi-silo")
    d, c = scn.dem, scn.container
    n = particle_count(scn)
    low, high = pour_region(scn)
    batch = d.pour_fraction * c.width * c.depth * (high - low) / (math.pi / 6)
    batches = math.ceil(n / batch)
    t_batch = math.sqrt(2 * (high - low) / d.gravity)
    return {"particles": n, "batches": batches, "pour_tau": batches * t_batch,
            "pour": n / 2 * batches * t_batch / d.dt,
            "settle": (n * 20.0 / d.dt, n * d.settle_max_time / d.dt),
            "drain": n * scn.run.duration / d.dt, "duration_tau": scn.run.duration}


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("bed", help="start state for particles.from (run directory, H5MD or data file)")
    p.add_argument("--set", dest="sets", action="append", default=[], metavar="KEY=VALUE")
    p.add_argument("--np", default="1,2", help="MPI ranks for LAMMPS and threads for siloflow (default 1,2)")
    p.add_argument("--repeat", type=int, default=1)
    p.add_argument("--scenario", default="dem-quick", help="base scenario (default dem-quick)")
    p.add_argument("--skip-tau", type=float, default=1.0, help="transient left out of the rate (default 1 tau)")
    p.add_argument("--blocks", type=int, default=10, help="blocks in time for the rate's error (default 10)")
    p.add_argument("--launcher", help="--launcher for the LAMMPS runs (e.g. a script that edits the deck)")
    p.add_argument("--engines", default="siloflow,lammps", help="which engines to run (default both)")
    p.add_argument("--keep", metavar="DIR", help="keep the run directories in DIR (default: a temporary one)")
    args = p.parse_args()
    print(f"machine: {os.cpu_count()} cores, load average {os.getloadavg()[0]:.1f} at the start")
    rates: dict[tuple[str, int], float] = {}
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(args.keep or tmp)
        root.mkdir(parents=True, exist_ok=True)
        print(f"{args.scenario} from {args.bed}, {' '.join(args.sets)}; rate after {args.skip_tau} tau, "
              f"error from {args.blocks} blocks")
        print(f"{'engine':<9} {'np':>3} {'particles':>9} {'discharged':>10} {'rate/tau':>14} {'wall s':>8} "
              f"{'M p-steps/s':>11} {'load':>5}")
        for k in range(args.repeat):
            for np_ in [int(v) for v in args.np.split(",")]:
                engines = args.engines.split(",")
                for engine in engines if k % 2 == 0 else engines[::-1]:
                    out = root / f"{engine}-{np_}-{k}"
                    s = run_once(args.scenario, args.bed, args.sets, engine, np_, out, args.launcher)
                    r = s["particle_steps_per_s"] / 1e6
                    rates[(engine, np_)] = max(rates.get((engine, np_), 0.0), r)
                    q = steady_discharge(out, args.skip_tau, args.blocks)
                    print(f"{engine:<9} {np_:>3} {s['particles']:>9} {s['discharged']:>10} "
                          f"{q.rate:>7.4g} ± {q.rate_err:<5.2g} {s['wall_time_s']:>8.1f} {r:>11.3f} "
                          f"{os.getloadavg()[0]:>5.1f}")
    cost = choi_particle_steps()
    print(f"\ndem-choi-silo: {cost['particles']} spheres, {cost['batches']} batches, pour ~{cost['pour_tau']:.0f} tau "
          f"= {cost['pour']:.3g} particle-steps, settle {cost['settle'][0]:.3g}-{cost['settle'][1]:.3g}, "
          f"drain {cost['duration_tau']:.0f} tau = {cost['drain']:.3g}")
    for (engine, np_), r in sorted(rates.items()):
        pour_rate = rates.get(("siloflow", np_), r) * 1e6
        pour_h = (cost["pour"] + cost["settle"][0]) / pour_rate / 3600, (cost["pour"] + cost["settle"][1]) / pour_rate / 3600
        drain_h = cost["drain"] / (r * 1e6) / 3600
        print(f"  drain with {engine} np={np_} at the best measured {r:.3g} M/s: {drain_h:.0f} h; pour and settle "
              f"with siloflow ({np_} threads): {pour_h[0]:.0f}-{pour_h[1]:.0f} h")
    return 0


if __name__ == "__main__":
    sys.exit(main())
