"""The figures of ``siloflow compare``: the models side by side, each panel drawn with the
same helpers as a single run's figure. ``runs`` maps a model key to its measured run (with
``.source.trajectory``, ``.results`` and ``.dimension``), ``labels`` a key to its legend label.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from siloflow.io.trajectory import frame_times
from siloflow.plot.analyses import diffusion_figure, draw_overlap_time, draw_profile
from siloflow.plot.particles import snapshots_figure
from siloflow.plot.style import finish, pyplot


def drained_fraction(frame, n0: int) -> float:
    return 1.0 - int(frame.present.sum()) / n0 if n0 else 0.0


def equal_drained_frames(runs: dict) -> tuple[float, dict]:
    """For each run, the frame whose drained fraction of the initial particles is closest to
    the smallest final drained fraction among the runs (so every panel can reach it)."""

    fractions = {}
    for key, r in runs.items():
        traj = r.source.trajectory
        n0 = int(traj[0].present.sum())
        fractions[key] = np.array([drained_fraction(f, n0) for f in traj])
    target = min(float(f[-1]) for f in fractions.values())
    picks = {}
    for key, f in fractions.items():
        k = int(np.argmin(np.abs(f - target)))
        picks[key] = (k, float(f[k]), float(frame_times(runs[key].source.trajectory)[k]))
    return target, picks


def draw_figures(runs: dict, out: Path, opts, labels: dict) -> dict:
    """The comparison's figures: mixing snapshots at equal drained amount, velocity profiles at
    two heights, diffusion against distance dropped, packing validity over time; ``opts`` are
    the measurement :class:`~siloflow.analysis.Options` the runs share."""

    files = {}
    target, picks = equal_drained_frames(runs)
    panels = [(f"{labels[k]}, {100 * picks[k][1]:.3g} % drained", runs[k].source.trajectory[picks[k][0]]) for k in runs]
    files["mixing"] = snapshots_figure(panels, out / "compare_mixing.png",
                                       title=f"Colour bands at equal drained amount (≈ {100 * target:.3g} % of the particles)")
    files["profiles"] = profiles_figure(runs, out / "compare_profiles.png", labels)
    files["diffusion"] = diffusion_figure([(labels[k], runs[k].results.diffusion) for k in runs],
                                          out / "compare_diffusion.png", log=True,
                                          title=f"Diffusion through the window z = {opts.window[0]:g}–{opts.window[1]:g} d")
    files["packing"] = packing_time_figure(runs, out / "compare_packing.png", labels)
    return files


def profiles_figure(runs: dict, path, labels: dict) -> Path:
    """Downward velocity against x at two heights (the second and last of the fit heights),
    every model in each panel."""
    plt = pyplot()
    heights = next(iter(runs.values())).results.profile.heights
    pick = [1, len(heights) - 1] if len(heights) > 2 else list(range(len(heights)))
    fig, axes = plt.subplots(1, len(pick), figsize=(5.4 * len(pick), 4.2), squeeze=False)
    for ax, k in zip(axes[0], pick):
        for c, key in enumerate(runs):
            draw_profile(ax, runs[key].results.profile, k, label=labels[key], color=f"C{c}")
        ax.set_title(f"z = {heights[k]:.3g} d", fontsize=9)
    return finish(fig, axes, path, "Velocity profiles of the models")


def packing_time_figure(runs: dict, path, labels: dict) -> Path:
    """Packing validity against time: particles overlapping a neighbour (%) and the bulk
    packing fraction, every model on the same axes."""
    plt = pyplot()
    fig, (a, b) = plt.subplots(1, 2, figsize=(10.5, 4.2))
    for c, key in enumerate(runs):
        pk = runs[key].results.packing
        draw_overlap_time(a, pk, label=labels[key], color=f"C{c}")
        b.plot(pk.times, pk.packing_fraction, "o-", ms=2.5, lw=0.9, color=f"C{c}",
               label=f"{labels[key]} ({runs[key].dimension}D)")
    thr = next(iter(runs.values())).results.packing.threshold
    a.set_xlabel("t / τ")
    a.set_ylabel(f"particles overlapping > {thr:g} d / %")
    a.set_title("overlap fraction", fontsize=9)
    b.set_xlabel("t / τ")
    b.set_ylabel("bulk packing fraction (2D: area, 3D: volume)")
    b.set_title("packing fraction", fontsize=9)
    return finish(fig, (a, b), path, "Packing validity over time")
