"""Where the relaxed spot model's packing fraction departs from DEM's (issue 11 §2), measured.

On the chapter comparison (benchmarks/chapter_comparison.py) the relaxed 3D spot run is about
2 % denser than DEM in the bulk. This script separates the two things that could do it:

* DEM dilates as it starts to flow (Reynolds dilatancy: a sheared packing must open up to move),
  from the settled bed's packing fraction to a lower flowing one within a few tau;
* the spot model's blocks move rigidly and its relaxation only pushes overlapping pairs apart,
  so nothing in it opens a packing up: like a tapped packing, it compacts slowly instead,
  towards a packing fraction of its own.

It measures DEM's packing fraction over time, the spot run of the comparison (started from the
settled bed, like DEM), and the same calibrated spot scenario started instead from DEM's own
frame at ``--at`` tau, once DEM's packing has dilated: how far that run stays from DEM's
flowing packing fraction is what the spot dynamics add by themselves. Packing fractions are those of
``siloflow analyze`` (analysis.Packing: the bulk region, 2 d from the side walls and floor, 1 d
from the front walls, up to 0.6 of the bed height) and of the column above the orifice
(|x| < orifice radius, the same y and heights).

    .venv/bin/python benchmarks/chapter_comparison.py --out runs/chapter --docs docs/chapter
    .venv/bin/python benchmarks/spot_density.py --compare runs/chapter/compare --docs docs/chapter

It takes a minute (two spot runs of 50 tau and their analysis) once the comparison exists.
"""

from __future__ import annotations

import argparse
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np

from machine import describe


def packing(path, column: float):
    """Per-frame times and packing fractions of the bulk region and of the column |x| < column."""
    from siloflow.analysis import Packing
    from siloflow.io import open_trajectory

    traj = open_trajectory(path)
    bulk = Packing(g_centres=10).compute(traj)
    reg = bulk.region.copy()
    reg[0] = (-column, column)
    col = Packing(region=reg, g_centres=10).compute(traj)
    return (np.asarray(bulk.times), np.asarray(bulk.packing_fraction), np.asarray(col.packing_fraction),
            float(bulk.mean_overlap_fraction), float(bulk.nn_mean))


def developed(t, phi, after: float) -> float:
    return float(np.mean(phi[t >= after]))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--compare", type=Path, required=True, help="a chapter comparison's compare/ folder (dem/, spot/)")
    ap.add_argument("--at", type=float, default=10.0, help="DEM frame time (tau) the second spot run starts from")
    ap.add_argument("--out", type=Path, default=None, help="where the second spot run goes (default COMPARE/spot-from-dem)")
    ap.add_argument("--docs", type=Path, default=None, help="also copy the figure here")
    ap.add_argument("--threads", type=int, default=None)
    args = ap.parse_args(argv)
    cmp_dir = args.compare
    dem, spot = cmp_dir / "dem", cmp_dir / "spot"
    for p in (dem / "trajectory.h5", spot / "scenario.toml"):
        if not p.exists():
            sys.exit(f"spot_density: {p}: no such file (run benchmarks/chapter_comparison.py first)")
    print(f"machine: {describe()}")
    from siloflow.io import frame_times, open_trajectory
    from siloflow.scenario import load_scenario

    scn = load_scenario(str(spot / "scenario.toml"))
    radius = 0.5 * float(scn.orifice.width)
    times = frame_times(open_trajectory(dem))
    k = int(np.argmin(np.abs(times - args.at)))
    out = args.out or cmp_dir / "spot-from-dem"
    cmd = [str(Path(sys.executable).with_name("siloflow")), "run", str(spot / "scenario.toml"), "--out", str(out), "--force",
           "--no-figures", "--quiet", "--set", f"particles.from={str((dem / 'trajectory.h5').resolve()) + f'@{k}'!r}",
           # the bed's own height, not that of the reinserted particles still falling onto it
           "--set", f"container.fill_height={scn.run.reinsert_height!r}"]
    if args.threads:
        cmd += ["--threads", str(args.threads)]
    subprocess.run(cmd, check=True)

    after = float(times[k])        # the flow has developed by then: compare what follows
    rows, curves = [], {}
    for name, path, t0 in (("DEM", dem, 0.0), ("spot from the bed", spot, 0.0),
                           (f"spot from DEM at {times[k]:g} tau", out, float(times[k]))):
        t, phi, col, ov, nn = packing(path, radius)
        t = t + t0
        curves[name] = (t, phi)
        rows.append((name, phi[0], developed(t, phi, after), developed(t, col, after), 100 * ov, nn))
    ref, ref_col = rows[0][2], rows[0][3]
    print(f"packing fraction, mean over t >= {after:g} tau (DEM has dilated by then)")
    print(f"{'run':28s} {'start':>7s} {'bulk':>7s} {'vs DEM':>7s} {'column':>7s} {'vs DEM':>7s} {'overlap>0.1d':>12s} {'mean nn':>8s}")
    for name, start, bulk, col, ov, nn in rows:
        print(f"{name:28s} {start:7.4f} {bulk:7.4f} {100 * (bulk / ref - 1):+6.2f}% {col:7.4f} "
              f"{100 * (col / ref_col - 1):+6.2f}% {ov:11.4f}% {nn:8.4f}")

    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, ax = plt.subplots(figsize=(6.4, 3.6))
    for name, (t, phi) in curves.items():
        ax.plot(t, phi, marker=".", label=name)
    ax.axvline(after, color="0.6", lw=0.8, ls="--")
    ax.set(xlabel="t / tau", ylabel="bulk packing fraction",
           title="DEM dilates as it flows; the spot model compacts")
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    png = cmp_dir / "spot_density.png"
    fig.savefig(png, dpi=130)
    print(f"figure: {png}")
    if args.docs:
        args.docs.mkdir(parents=True, exist_ok=True)
        shutil.copy(png, args.docs / png.name)
        print(f"copied into {args.docs}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
