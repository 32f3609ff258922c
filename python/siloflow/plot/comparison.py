"""The figures of ``siloflow compare``: the models side by side, each panel drawn with the
same helpers as a single run's figure. ``runs`` maps a model key to its measured run (with
``.source.trajectory``, ``.results`` and ``.dimension``), ``labels`` a key to its legend label.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from siloflow.io.trajectory import frame_times
from siloflow.plot.analyses import diffusion_figure, draw_nearest_neighbours, draw_overlap_time, draw_profile
from siloflow.plot.particles import snapshots_figure
from siloflow.plot.style import errorbar, finish, pyplot


def drained_fractions(source, results=None) -> np.ndarray:
    """The fraction of the first frame's particles drained by each frame of ``source``: from the
    run's own cumulative count where it recorded one (``source.discharge_counts``), else from the
    frame-to-frame count of ``results.discharge`` (particles that left or were reinserted), else
    from the particles missing. With periodic reinsertion none is ever missing, so the count is
    what says how far a run has drained."""
    traj = source.trajectory
    n0 = int(traj[0].present.sum())
    if not n0:
        return np.zeros(len(traj))
    t = frame_times(traj)
    counted = source.discharge_counts
    if counted is None:
        q = getattr(results, "discharge", None)
        if q is not None and getattr(q, "times", None) is not None and len(q.times) > 1:
            counted = (q.times, q.cumulative)
    if counted is not None:
        times, counts = (np.asarray(c, dtype=np.float64) for c in counted)
        drained = np.interp(t, times, counts)
        return (drained - drained[0]) / n0
    return np.array([1.0 - int(f.present.sum()) / n0 for f in traj])


def equal_drained_frames(runs: dict) -> tuple[float, dict]:
    """For each run, the frame whose drained fraction of the initial particles is closest to
    the smallest final drained fraction among the runs (so every panel can reach it)."""

    fractions = {key: drained_fractions(r.source, getattr(r, "results", None)) for key, r in runs.items()}
    target = min(float(f[-1]) for f in fractions.values())
    picks = {}
    for key, f in fractions.items():
        k = int(np.argmin(np.abs(f - target)))
        picks[key] = (k, float(f[k]), float(frame_times(runs[key].source.trajectory)[k]))
    return target, picks


def draw_figures(runs: dict, out: Path, opts, labels: dict, *, spot_radius: float | None = None) -> dict:
    """The comparison's figures: mixing snapshots at equal drained amount, velocity profiles at
    three heights, diffusion against distance dropped, packing validity over time, C(r) against
    the spot formula (``spot_radius``: the spot run's R_s) and g(r); ``opts`` are the measurement
    :class:`~siloflow.analysis.Options` the runs share."""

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
    if any(r.results.correlations for r in runs.values()):
        files["correlation"] = correlation_figure(runs, out / "compare_correlation.png", labels, spot_radius)
    files["g"] = g_figure(runs, out / "compare_g.png", labels)
    return files


def profiles_figure(runs: dict, path, labels: dict) -> Path:
    """Downward velocity against x at three heights (from the second to the last of the fit
    heights), every model in each panel."""
    plt = pyplot()
    heights = next(iter(runs.values())).results.profile.heights
    n = len(heights)
    pick = sorted({int(round(k)) for k in np.linspace(1, n - 1, 3)}) if n > 3 else list(range(n))
    fig, axes = plt.subplots(1, len(pick), figsize=(5.4 * len(pick), 4.2), squeeze=False)
    for ax, k in zip(axes[0], pick):
        for c, key in enumerate(runs):
            draw_profile(ax, runs[key].results.profile, k, label=labels[key], color=f"C{c}")
        ax.set_title(f"z = {heights[k]:.3g} d", fontsize=9)
    return finish(fig, axes, path, "Velocity profiles of the models")


def packing_time_figure(runs: dict, path, labels: dict) -> Path:
    """Packing validity: the nearest-neighbour distances (all frames), particles overlapping a
    neighbour (%) and the bulk packing fraction against time, every model on the same axes."""
    plt = pyplot()
    fig, (n, a, b) = plt.subplots(1, 3, figsize=(15.0, 4.2))
    for c, key in enumerate(runs):
        pk = runs[key].results.packing
        draw_nearest_neighbours(n, pk, label=labels[key], color=f"C{c}")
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
    n.set_xlim(0.8, 1.3)
    n.set_yscale("log")           # the overlaps are the tail below 1 d, decades under the peak
    return finish(fig, (n, a, b), path, "Packing validity")


def correlation_figure(runs: dict, path, labels: dict, spot_radius: float | None) -> Path:
    """C(r) in each slice (3D: bulk and front wall; a 2D run's plane appears in every panel) in
    the first test region: DEM's instantaneous and over one snapshot interval, the spot and void
    runs', the spot formula at the spot run's R_s (3D), and DEM's fit A C_spot(r; R_s) over r >= 1 d."""
    from siloflow.theory import spot_correlation

    plt = pyplot()
    slices = []
    for r in runs.values():
        for name, _, _ in r.results.correlations:
            if name != "plane" and name not in slices:
                slices.append(name)
    slices = slices or ["plane"]
    fig, axes = plt.subplots(1, len(slices), figsize=(5.6 * len(slices), 4.3), squeeze=False)
    rmax = 8.0
    for ax, name in zip(axes[0], slices):
        for c, (key, r) in enumerate(runs.items()):
            sets = [("", r.results.correlations)]
            if r.results.displacement_correlations:
                sets = [(", instantaneous", r.results.correlations),
                        (", over one snapshot interval", r.results.displacement_correlations)]
            for k, (what, items) in enumerate(sets):
                vc = next((vc for n, _, vc in items if n in (name, "plane")), None)
                if vc is None:
                    continue
                rmax = float(vc.edges[-1])
                ok = vc.pairs > 0
                dim = "" if r.dimension == 3 else f" ({r.dimension}D)"
                errorbar(ax, vc.r[ok], vc.C[ok], vc.C_err[ok], fmt="o-" if k == 0 else "s--", ms=2.5, lw=0.8,
                         color=f"C{c}", alpha=1.0 if k == len(sets) - 1 else 0.55, label=f"{labels[key]}{dim}{what}")
                if key == "dem":
                    fit = vc.fit_spot_radius(r.dimension)
                    if np.isfinite(fit.radius):
                        x = np.linspace(1.0, rmax, 200)
                        # dotted for the instantaneous fit, dash-dotted over an interval (two fits, one colour)
                        ax.plot(x, fit.amplitude * spot_correlation(x, fit.radius, r.dimension),
                                ":" if k == 0 else "-.", color=f"C{c}" if k == 0 else "0.25",
                                lw=1.4, label=f"fit{what}: A = {fit.amplitude:.2f}, R_s = {fit.radius:.2f} d")
        if spot_radius:
            x = np.linspace(0.0, rmax, 300)
            ax.plot(x, spot_correlation(x, spot_radius, 3), "k--", lw=1.1, label=f"spot formula, 3D, R_s = {spot_radius:g} d")
        ax.axhline(0.0, color="0.6", lw=0.6)
        ax.set_xlim(0, rmax)
        ax.set_xlabel("r / d")
        ax.set_ylabel("C(r)")
        ax.set_title({"bulk": "bulk slice", "wall": "front-wall slice", "plane": "(x, z) plane"}.get(name, name), fontsize=9)
    return finish(fig, axes, path, "Velocity correlations (first test region)", legend_size=6)


def g_figure(runs: dict, path, labels: dict) -> Path:
    """g(r) in each run's bulk region, with its first and second peaks marked."""
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(6.4, 4.3))
    for c, (key, r) in enumerate(runs.items()):
        pk = r.results.packing
        first, second = pk.g_peaks()
        errorbar(ax, pk.r, pk.g, pk.g_err, fmt="-", lw=1.0, color=f"C{c}",
                 label=f"{labels[key]} ({r.dimension}D): peaks {first.position:.2f}, {second.position:.2f} d")
        for p in (first, second):
            if np.isfinite(p.position):
                ax.plot([p.position], [p.height], "v", color=f"C{c}", ms=5)
    ax.axhline(1.0, color="0.6", lw=0.6)
    ax.set_xlabel("r / d")
    ax.set_ylabel("g(r)")
    return finish(fig, ax, path, "Radial distribution function in the bulk")
