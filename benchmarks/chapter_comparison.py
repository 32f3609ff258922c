"""The chapter's three-model comparison on the correlation silo's cross-section (issue 11 §4).

DEM, the relaxed 3D spot model and the 2D void model, calibrated to DEM by ``siloflow compare``
(docs/calibration.md §6), all starting from the LAMMPS-settled 20,000-sphere bed
(``beds/settled_20k.data.xz``, bed top near 46 d) in the correlation silo's geometry:
walls at x = ±25 and y = ±4, a circular orifice of radius 4 (width 8) at x = y = 0, periodic
reinsertion. ``compare`` writes the full report into ``OUT/compare``: velocity profiles at
three heights, b and b_p, C(r) in the bulk and front-wall slices against the spot formula and
DEM, g(r) and the overlap over time, mixing pictures, and the table with each run's wall time
and speed-up over DEM. This script then prints the table's key figures, the wall time of every
stage, and (unless ``--no-animation``) draws ``OUT/compare/draining.gif``: the three draining
side by side.

    .venv/bin/python benchmarks/chapter_comparison.py --out runs/chapter --docs docs/chapter   # full: 10-17 min on 2 cores
    .venv/bin/python benchmarks/chapter_comparison.py --out runs/chapter-smoke --duration 10 --interval 0.5   # smoke: 3 min

DEM costs about 55 s per tau of drainage on one core here (20,000 spheres, 10^4 steps per tau);
the full length (50 tau) is most of an hour.
"""

from __future__ import annotations

import argparse
import json
import lzma
import os
import platform
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

BED = Path(__file__).resolve().parents[1] / "beds" / "settled_20k.data.xz"


def bed_file(bed: Path, out: Path) -> Path:
    """The LAMMPS data file, decompressed into ``out`` when it is .xz (particles.from reads plain files)."""
    if bed.suffix != ".xz":
        return bed.resolve()
    plain = out / bed.with_suffix("").name
    if not plain.exists():
        plain.write_bytes(lzma.decompress(bed.read_bytes()))
    return plain.resolve()


def scenario_text(bed: Path, *, duration: float, interval: float, reinsert_height: float, fill: float) -> str:
    """The DEM scenario: docs/physics.md §4.8's correlation silo (its constants are the bed's, see
    the bed's README) on the settled bed, with the spot run's relaxation on."""
    return f"""name = "chapter-correlation-20k"
description = "Correlation silo cross-section (50 x 8 d, circular orifice of radius 4, periodic reinsertion) on the LAMMPS-settled 20,000-sphere bed: DEM, relaxed 3D spot and 2D void compared (benchmarks/chapter_comparison.py)."
model = "dem"
seed = 1

[container]
width = 50.0
depth = 8.0
fill_height = {fill:.3f}

[orifice]
shape = "circle"
width = 8.0

[run]
duration = {duration:g}
snapshot_interval = {interval:g}
reinsert = true
reinsert_height = {reinsert_height:g}

[dem]
contact = "hertz"
mu = 0.5
mu_wall = 0.5

[spot]
relax = true

[particles]
from = "{bed}"

[bands]
count = 8
"""


def bed_top(path: Path) -> float:
    """The bed's height: the 99th percentile of its centres plus a radius (as compare measures it)."""
    from siloflow.io.start_state import load_start_state

    z = load_start_state(str(path), 3).positions[:, 2]
    return float(np.percentile(z, 99.0)) + 0.5


def siloflow_command() -> list[str]:
    exe = Path(sys.executable).with_name("siloflow")
    return [str(exe)] if exe.exists() else [sys.executable, "-c", "import sys; from siloflow.cli import main; sys.exit(main())"]


def animation(cmp_dir: Path, path: Path, *, frames: int = 24, dpi: int = 80) -> Path:
    """The three runs draining side by side (the bulk slice |y| < 2 d of the 3D runs), at equal
    times: a small GIF through matplotlib's FuncAnimation and Pillow."""
    from matplotlib.animation import FuncAnimation, PillowWriter

    from siloflow.io import open_source
    from siloflow.io.trajectory import frame_times
    from siloflow.plot.particles import draw_particles
    from siloflow.plot.style import pyplot

    plt = pyplot()
    reference = json.loads((cmp_dir / "compare.json").read_text())["reference"]
    runs = [("DEM", reference), ("spot, relaxed (3D)", cmp_dir / "spot"), ("void (2D)", cmp_dir / "void")]
    trajs = [(label, open_source(p).trajectory) for label, p in runs]
    times = [frame_times(t) for _, t in trajs]
    end = min(float(t[-1] - t[0]) for t in times)
    picks = np.linspace(0.0, end, min(frames, min(len(t) for t in times)))
    first = [t[0] for _, t in trajs]
    # up to the reinsertion height, where DEM drops the particles it reinserts
    height = max(float(np.asarray(f.box)[-1, 1]) for f in first) + 1.0
    box = np.asarray(first[0].box)
    aspect = float(box[0, 1] - box[0, 0]) / height
    fig, axes = plt.subplots(1, 3, figsize=(9.0, 0.5 + 2.9 / max(aspect, 0.3)), sharey=True)
    fig.subplots_adjust(left=0.05, right=0.99, bottom=0.1, top=0.86, wspace=0.06)

    def draw(k):
        for ax, (label, traj), t in zip(axes, trajs, times):
            ax.clear()
            i = int(np.argmin(np.abs(t - t[0] - picks[k])))
            f = traj[i]
            draw_particles(ax, f)
            box = np.asarray(f.box)
            ax.set_xlim(box[0])
            ax.set_ylim(0, height)
            ax.set_aspect("equal")
            ax.set_title(f"{label}\nt = {t[i] - t[0]:.3g} τ", fontsize=8)
            ax.tick_params(labelsize=6)
        return []

    anim = FuncAnimation(fig, draw, frames=len(picks), blit=False)
    anim.save(path, writer=PillowWriter(fps=6), dpi=dpi)
    plt.close(fig)
    return path


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--out", default="runs/chapter", help="output folder (OUT/compare holds the report)")
    p.add_argument("--duration", type=float, default=50.0, help="tau of drainage (default 50: 10-17 min on 2 cores; "
                   "10 for a smoke run)")
    p.add_argument("--interval", type=float, default=1.0, help="snapshot interval, tau (default 1)")
    p.add_argument("--reinsert-height", type=float, default=50.0,
                   help="where DEM reinserts the drained particles, d (default 50: 5 d above the bed)")
    p.add_argument("--threads", type=int, default=2, help="DEM worker threads (results are the same for any)")
    p.add_argument("--bed", default=str(BED), help="the start bed, a LAMMPS data file (.xz allowed)")
    p.add_argument("--no-animation", action="store_true", help="skip the GIF")
    p.add_argument("--force", action="store_true", help="replace OUT/compare if it holds a previous comparison")
    p.add_argument("--dem", help="reuse this finished DEM run (a run directory of this scenario, e.g. a previous "
                                 "OUT/compare/dem moved aside) instead of running DEM again")
    p.add_argument("--docs", help="also copy the report's figures and the animation into this folder "
                                  "(docs/chapter: what docs/chapter.md shows)")
    a = p.parse_args(argv)

    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    bed = bed_file(Path(a.bed), out)
    fill = bed_top(bed)
    scn = out / "chapter-silo.toml"
    scn.write_text(scenario_text(bed, duration=a.duration, interval=a.interval,
                                 reinsert_height=max(a.reinsert_height, fill + 1.0), fill=fill))
    cmd = siloflow_command() + ["compare", str(scn), "--out", str(out / "compare"), "--threads", str(a.threads)]
    if a.dem:
        cmd += ["--dem", str(Path(a.dem).resolve())]
    if a.force:
        cmd.append("--force")
    print(f"# {platform.node()} {platform.machine()}, {os.cpu_count()} cores, load "
          f"{', '.join(f'{x:.2f}' for x in os.getloadavg())}; python {platform.python_version()}")
    print("# " + " ".join(cmd))
    t0 = time.perf_counter()
    rc = subprocess.call(cmd)
    wall = time.perf_counter() - t0
    if rc:
        print(f"siloflow compare failed (exit {rc})", file=sys.stderr)
        return rc
    data = json.loads((out / "compare" / "compare.json").read_text())
    report(data, wall)
    if not a.no_animation:
        t1 = time.perf_counter()
        gif = animation(out / "compare", out / "compare" / "draining.gif")
        print(f"animation: {gif} ({gif.stat().st_size / 1e3:.0f} kB, {time.perf_counter() - t1:.1f} s)")
    if a.docs:
        docs = Path(a.docs)
        docs.mkdir(parents=True, exist_ok=True)
        for f in sorted((out / "compare").glob("compare_*.png")) + sorted((out / "compare").glob("draining.gif")):
            shutil.copyfile(f, docs / f.name)
        print(f"figures copied into {docs}")
    return 0


def report(data: dict, wall: float) -> None:
    """The figures of the comparison that RESULTS.md records."""
    def v(q, fmt=".3g"):
        if not q or q.get("value") is None:
            return "n/a"
        e = q.get("error")
        return f"{q['value']:{fmt}}" + (f" ± {e:.2g}" if e is not None else "")

    g = data["geometry"]
    print(f"duration {g['duration_tau']:.3g} tau, snapshots every {g['snapshot_interval_tau']:.3g} tau, "
          f"bed {g['fill_height']:.3g} d; dimensions {data['dimensions']}")
    cal = data["calibration"]
    print(f"calibration: b_s {v(cal['b_s'])} d, w {v(cal['w'])}, kappa {v(cal['kappa'])}, "
          f"spot discharge {v(cal['spot_discharge'], '.4g')} /tau, void rate {v(cal['void_rate'], '.4g')} /tau")
    for s in data["reference_spot_size"]:
        print(f"DEM C(r) {s['slice']:>4} slice, {s['velocity']:>12}: R_s {v(s['radius'])} d, A {v(s['amplitude'])}")
    keys = ("dimension", "discharge", "b", "b_p", "overlap", "phi", "g1", "g2", "spot_R", "spot_A", "wall", "speedup")
    print(f"{'':<10}" + "".join(f"{k:>18}" for k in keys))
    for name, row in data["models"].items():
        print(f"{name:<10}" + "".join(f"{v(row[k]):>18}" for k in keys))
    print(f"total wall time of siloflow compare: {wall:.1f} s (report {data['total_wall_s']:.1f} s inside)")


if __name__ == "__main__":
    sys.exit(main())
