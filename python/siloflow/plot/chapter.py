"""The thesis chapter's figures, redrawn: 2-2 and 2-4 from theory alone, 2-6 to 2-10 from runs."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

from siloflow.analysis.correlation import MIN_SIDE
from siloflow.errors import InputError
from siloflow.io.atomic import make_out_dir
from siloflow.io.trajectory import frame_times
from siloflow.plot import CHAPTER
from siloflow.plot.analyses import correlation_figure, velocity_profile_figure
from siloflow.plot.particles import overlap_closeups_figure, snapshots_figure
from siloflow.plot.style import errorbar, pyplot, save


def velocity_profiles_mm_figure(profile, path, *, d_m: float, tau_s: float, title: str = "") -> Path:
    """Downward velocity (mm/s) against x (mm) at each height: the chapter's Fig. 2-6 (there
    against Choi's experiment; here the simulation alone)."""
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(6.4, 4.2))
    speed, mm = d_m / tau_s * 1e3, d_m * 1e3
    for k, z in enumerate(profile.heights):
        errorbar(ax, profile.x * mm, profile.v_down[k] * speed, profile.v_down_err[k] * speed,
                  fmt="o-", ms=3, lw=0.8, color=f"C{k}", label=f"z = {z * mm:.3g} mm ({z:.3g} d)")
    ax.set_xlabel("x / mm")
    ax.set_ylabel("downward velocity / (mm/s)")
    ax.set_title(title or "Velocity profiles", fontsize=9)
    ax.legend(fontsize=8, title=f"d = {mm:.3g} mm, τ = {tau_s * 1e3:.3g} ms", title_fontsize=7)
    ax.grid(alpha=0.3)
    return save(fig, path)


def tracer_density_figure(path, *, x0: float = 1.6, z0: float = 2.0, b: float = 1.0) -> Path:
    """Fig. 2-2: the probability density of a void-model tracer that started at (x0, z0), at
    heights z = 0.1, 0.3, ..., 1.9 (docs/physics.md's corrected variance 2 b z (1 - z/z0))."""
    from siloflow import theory

    plt = pyplot()
    fig, ax = plt.subplots(figsize=(6.4, 4.2))
    x = np.linspace(-2.5, 4.0, 600)
    heights = np.arange(0.1, 1.95, 0.2)
    for z in heights:
        mean, var = theory.tracer_mean(x0, z0, z), theory.tracer_variance(z, z0, b)
        rho = np.exp(-(x - mean) ** 2 / (2 * var)) / np.sqrt(2 * np.pi * var)
        if np.isclose(z, heights[0]):
            kw = dict(color="C0", lw=1.6, label=f"z = {z:.1f} d (near the orifice)")
        elif np.isclose(z, heights[-1]):
            kw = dict(color="C3", lw=1.6, label=f"z = {z:.1f} d (near the start)")
        else:
            kw = dict(color="m", lw=0.9, label="z = 0.3, 0.5, …, 1.7 d" if np.isclose(z, 0.3) else None)
        ax.plot(x, rho, **kw)
    ax.set_xlabel("x / d")
    ax.set_ylabel("tracer probability density ρ(x, z) / (1/d)")
    ax.set_title(f"Void model: a tracer from (x0, z0) = ({x0:g}, {z0:g}) d, b = {b:g} d\n"
                 "mean x0 z / z0, variance 2 b z (1 − z / z0)", fontsize=9)
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    return save(fig, path)


def spot_correlation_figure(path, *, radius: float = 2.5) -> Path:
    """Fig. 2-4: the spot model's velocity correlation C(r) in 2D and 3D."""
    from siloflow.theory import spot_correlation

    plt = pyplot()
    fig, ax = plt.subplots(figsize=(6.4, 4.2))
    r = np.linspace(0, 2.5 * radius, 500)
    ax.plot(r, spot_correlation(r, radius, 2), "-", color="C0", lw=1.6, label="2D: overlap of two disks")
    ax.plot(r, spot_correlation(r, radius, 3), "-", color="C3", lw=1.6, label="3D: overlap of two spheres")
    ax.axvline(2 * radius, color="0.5", ls=":", lw=1, label=f"r = 2 R_s = {2 * radius:g} d")
    ax.set_xlabel("r / d")
    ax.set_ylabel("velocity correlation C(r)")
    ax.set_title(f"Spot model, spot radius R_s = {radius:g} d", fontsize=9)
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    return save(fig, path)




def run_names(paths) -> list[str]:
    """A distinct name per input, for file tags and titles: a run folder's name (also for its
    ``trajectory.h5``), a file's name without its extension, ``_2``, ``_3``... on a clash (two
    inputs named alike wrote one set of figures over the other's)."""
    names, seen = [], {}
    for k, path in enumerate(paths):
        p = Path(str(path).rstrip("/"))
        name = (p.parent.name if p.name == "trajectory.h5" else p.stem if p.suffix else p.name).replace("*", "")
        name = name.strip(".") or f"run{k}"
        seen[name] = seen.get(name, 0) + 1
        names.append(name if seen[name] == 1 else f"{name}_{seen[name]}")
    return names


def _run_label(name: str, geo, n_runs: int) -> str:
    """A figure's title for a run: its scenario, model and dimension (and its folder's name
    when several runs are drawn: two of one scenario looked alike)."""
    what = ("DEM" if geo.model == "dem" else f"{geo.model} model") if geo.model else ""
    label = f"{geo.name or name} ({what}, {geo.dimension}D)" if what else f"{geo.name or name} ({geo.dimension}D)"
    return f"{name}: {label}" if n_runs > 1 and geo.name and geo.name != name else label


def chapter_figures(runs=(), out_dir="figures", *, time: float | None = None, only=None,
                    progress: bool = False, **source_options) -> dict:
    """Redraw the chapter's figures: from theory alone (Fig. 2-2 tracer density of the void
    model, Fig. 2-4 spot-model C(r)) and from runs (2-6 velocity profiles at two heights, 2-7 and
    2-8 correlations in three test squares for the wall and bulk slices, fitted apart into a silo
    too narrow for the chapter's (:func:`~siloflow.analysis.correlation.fit_test_squares`), 2-9 runs side by side at
    one time, 2-10 overlap close-ups near the orifice). ``runs`` are run directories, H5MD files
    or dumps; ``only`` a subset of :data:`CHAPTER`. Returns {figure: path}."""
    from siloflow.analysis import Options, measure
    from siloflow.io import open_source

    # every input opened (and checked) before the first figure is written
    sources = [open_source(r, **source_options) for r in runs]
    out_dir = Path(out_dir)
    want = set(only or CHAPTER)
    ends = [frame_times(s.trajectory) for s in sources]
    per_run = sorted(want - {"fig2-2", "fig2-4"})
    if only and per_run and not sources:       # (it wrote nothing, and an empty folder)
        raise InputError(f"--only {','.join(per_run)}: drawn from runs; give at least one run")
    if time is not None and "fig2-9" in want:
        for s, times in zip(sources, ends):
            if not times[0] - 1e-9 <= time <= times[-1] + 1e-9:
                raise InputError(f"--time: {time:g} is outside {s.path} (its frames span t = {times[0]:.6g}..{times[-1]:.6g})")
    make_out_dir(out_dir)
    files = {}
    if "fig2-2" in want:
        files["fig2-2"] = tracer_density_figure(out_dir / "fig2-2_tracer_density.png")
    if "fig2-4" in want:
        files["fig2-4"] = spot_correlation_figure(out_dir / "fig2-4_spot_correlation.png")
    names = run_names([s.path for s in sources])
    for name, src in zip(names, sources):
        tag = f"_{name}" if len(sources) > 1 else ""
        geo, units = src.geometry, src.units
        label = _run_label(name, geo, len(sources))
        todo = [a for a, f in (("profile", "fig2-6"), ("correlation", "fig2-7"), ("correlation", "fig2-8")) if f in want]
        opts = Options().resolved(geo, len(src.trajectory))
        # the chapter's squares, fitted apart where the silo is too narrow for them (Options)
        square_notes = opts.region_notes if "correlation" in todo else []
        if square_notes and (len(opts.regions) < 3 or opts.side < MIN_SIDE):
            # fewer regions than the chapter's, or none of a useful size: said on the terminal too
            for note in square_notes:
                print(f"siloflow: warning: {label}: Fig. 2-7/2-8: {note}", file=sys.stderr)
        res = measure(src, opts, only=tuple(set(todo)), progress=progress) if todo else None
        if res is not None and res.profile is not None and "fig2-6" in want:
            p = out_dir / f"fig2-6_velocity_profiles{tag}.png"
            if units.speed:
                files[f"fig2-6{tag}"] = velocity_profiles_mm_figure(res.profile, p, d_m=units.d_m, tau_s=units.tau_s,
                                                                   title=f"{label}: velocity profiles")
            else:
                files[f"fig2-6{tag}"] = velocity_profile_figure(res.profile, p, title=f"{label}: velocity profiles")
        if res is not None and res.correlations:
            slices = {"wall": ("fig2-7", "front-wall slice"), "bulk": ("fig2-8", "bulk slice"),
                      "plane": ("fig2-7", "2D")}
            for key, (fig_id, what) in slices.items():
                items = [(f"test square at (x, z) = ({c[0]:g}, {c[1]:g}) d", vc)
                         for n, c, vc in res.correlations if n == key]
                if items and fig_id in want:
                    y = items[0][1].y_range
                    where = "" if y is None else (f", y > {y[0]:g} d" if not np.isfinite(y[1]) else f", {y[0]:g} < y < {y[1]:g} d")
                    files[f"{fig_id}{tag}"] = correlation_figure(
                        [(f"{what}{where}", items)], out_dir / f"{fig_id}_correlation_{key}{tag}.png",
                        dimension=geo.dimension, title=f"{label}: velocity correlations, {opts.side:g} d test squares",
                        notes=square_notes)
        if "fig2-10" in want:
            files[f"fig2-10{tag}"] = overlap_closeups_figure(
                src.trajectory, out_dir / f"fig2-10_overlap_closeups{tag}.png", title=f"{label}: overlaps near the orifice")
    if sources and "fig2-9" in want:
        t = time if time is not None else min(e[-1] for e in ends)
        panels, shown = [], []
        for name, src, times in zip(names, sources, ends):
            k = int(np.argmin(np.abs(times - t)))
            geo = src.geometry
            panels.append((_run_label(name, geo, len(sources)), src.trajectory[k]))
            shown.append(float(times[k]))
        when = f"{shown[0]:.4g} τ" if np.ptp(shown) == 0 else ", ".join(f"{v:.4g}" for v in shown) + " τ"
        files["fig2-9"] = snapshots_figure(panels, out_dir / "fig2-9_snapshots.png", title=f"Colour bands at t = {when}")
    return files
