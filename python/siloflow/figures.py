"""Figures people look at: mixing pictures of the colour bands (SPEC.md §5.7) and velocity
profiles against theory. Every figure has labelled axes with units and a legend.

``run_figures(run_dir)`` draws the figures a finished run writes next to its trajectory.
"""

from __future__ import annotations

import tomllib
from pathlib import Path

import numpy as np

from .analysis.velocity_profile import VelocityProfile
from .trajectory import Frame, open_trajectory

# Two alternating colours per band, as in the chapter's layered pictures, darkening with height
# so bands stay distinguishable.
_BAND_COLOURS = ["#1f5fa8", "#f2b134", "#3a8f4a", "#d1495b", "#6b4c9a", "#e07b39", "#2a9d8f", "#8d6e63"]


def _matplotlib():
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    return plt


def band_colours(species: np.ndarray) -> list[str]:
    return [_BAND_COLOURS[s % len(_BAND_COLOURS)] for s in species]


def draw_particles(ax, frame: Frame, *, y_range=(-2.0, 2.0), view: str = "slice", colours=None) -> int:
    """Draw the frame's particles as true-size disks coloured by band; returns how many.

    3D frames are shown as the slice ``y_range[0] < y < y_range[1]`` seen along y
    (``view="slice"``), or every particle seen from the front, the front-most on top
    (``view="projection"``). ``colours`` (one per particle) replaces the band colours.
    """
    from matplotlib.collections import EllipseCollection

    ok = frame.present
    pos = frame.positions
    if frame.dimension == 3 and view == "slice":
        ok &= (pos[:, 1] > y_range[0]) & (pos[:, 1] < y_range[1])
    rows = np.flatnonzero(ok)
    if frame.dimension == 3 and view == "projection":
        rows = rows[np.argsort(pos[rows, 1], kind="stable")]   # front (+y) drawn last
    xz = pos[rows][:, [0, -1]]
    d = 2.0 * frame.radii()[rows]
    face = list(np.array(band_colours(frame.species[rows]), dtype=object)) if colours is None \
        else [colours[i] for i in rows]
    ax.add_collection(EllipseCollection(d, d, np.zeros_like(d), units="xy", offsets=xz,
                                        offset_transform=ax.transData, facecolors=face,
                                        edgecolors="none"))
    return int(len(rows))


def mixing_figure(trajectory, path, *, times=None, title: str = "", view: str = "slice",
                  y_range=(-2.0, 2.0)) -> Path:
    """Panels of the colour bands at several times (default: start, middle, end); 3D runs as
    the slice ``y_range`` or, with ``view="projection"``, every particle seen from the front."""
    plt = _matplotlib()
    n = len(trajectory)
    indices = [0, n // 2, n - 1] if times is None else [int(np.argmin(np.abs(_times(trajectory) - t))) for t in times]
    first = trajectory[0]
    box = first.box
    width, height = box[0, 1] - box[0, 0], box[-1, 1] - box[-1, 0]
    panel_h = 4.3
    panel_w = max(1.9, min(6.0, panel_h * width / height + 0.8))
    fig, axes = plt.subplots(1, len(indices), figsize=(panel_w * len(indices) + 0.4, panel_h + 1.4),
                             squeeze=False, sharey=True)
    for ax, i in zip(axes[0], indices):
        frame = trajectory[i]
        shown = draw_particles(ax, frame, y_range=y_range, view=view)
        ax.set_xlim(box[0]); ax.set_ylim(box[-1][0], box[-1][1] + 1)
        ax.set_aspect("equal")
        ax.set_title(f"t = {frame.time:.4g} τ\n{shown} particles", fontsize=8)
        ax.set_xlabel("x / d")
        ax.plot([box[0, 0], box[0, 0], box[0, 1], box[0, 1]], [box[-1, 1], 0, 0, box[-1, 1]], "k-", lw=1)
    axes[0][0].set_ylabel("z / d")
    if first.dimension == 3:
        seen = f"(slice {y_range[0]:g} < y < {y_range[1]:g} d)" if view == "slice" else "(all particles, seen from the front)"
        title = (title + "  " if title else "") + seen
    fig.suptitle(title or "Mixing of colour bands", fontsize=10)
    from matplotlib.patches import Patch
    bands = np.unique(first.species)
    handles = [Patch(color=_BAND_COLOURS[b % len(_BAND_COLOURS)], label=f"band {b}") for b in bands[:8]]
    fig.legend(handles=handles, loc="lower center", ncol=min(4, len(handles)), fontsize=7, frameon=False,
               title="initial height band (0 = bottom)", title_fontsize=7)
    fig.tight_layout(rect=(0, 0.1, 1, 0.95))
    fig.savefig(path, dpi=150)
    plt.close(fig)
    return Path(path)


def _times(trajectory) -> np.ndarray:
    if hasattr(trajectory, "times"):
        return np.asarray(trajectory.times)
    return np.array([f.time for f in trajectory])


def velocity_profile_figure(profile: VelocityProfile, path, *, theory=None, title: str = "",
                            units: tuple[float, float] | None = None) -> Path:
    """Measured profiles with block error bars, and theory curves ``theory(x, z)`` if given.

    ``units = (d_m, tau_s)`` adds a secondary axis in mm/s.
    """
    plt = _matplotlib()
    fig, ax = plt.subplots(figsize=(6.4, 4.2))
    xs = np.linspace(profile.x[0], profile.x[-1], 400)
    for k, z in enumerate(profile.heights):
        colour = f"C{k}"
        ax.errorbar(profile.x, profile.v_down[k], yerr=profile.v_down_err[k], fmt="o", ms=3,
                    color=colour, label=f"simulation, z = {z:.3g} d  (var {profile.variance[k]:.3g} d²)")
        if theory is not None:
            ax.plot(xs, theory(xs, z), "-", color=colour, lw=1.2, label=f"theory, z = {z:.3g} d")
    ax.set_xlabel("x / d")
    ax.set_ylabel("downward velocity / (d/τ)")
    if units is not None:
        d_m, tau_s = units
        factor = d_m / tau_s * 1e3
        sec = ax.secondary_yaxis("right", functions=(lambda v: v * factor, lambda v: v / factor))
        sec.set_ylabel("downward velocity / (mm/s)")
    ax.set_title(title or "Velocity profiles", fontsize=10)
    ax.legend(fontsize=7)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=150)
    plt.close(fig)
    return Path(path)


def default_heights(fill_height: float) -> list[float]:
    """Two heights in the converging zone above the orifice, as in the chapter's Fig. 2-6."""
    return [round(0.1 * fill_height, 1), round(0.3 * fill_height, 1)]


def run_figures(run_dir) -> dict:
    """Draw a finished run's figures into its directory; returns {name: filename}."""
    from . import theory
    from .scenario import validate

    run_dir = Path(run_dir)
    traj = open_trajectory(run_dir / "trajectory.h5")
    scn = validate(tomllib.loads((run_dir / "scenario.toml").read_text()), str(run_dir / "scenario.toml"))
    out = {}
    label = f"{scn.name}: {scn.model} model"
    out["mixing"] = mixing_figure(traj, run_dir / "mixing.png", title=label).name

    if len(traj) >= 2:
        heights = default_heights(scn.container.fill_height)
        vp = VelocityProfile(heights).compute(traj)
        curve = None
        if scn.model == "void":
            times, discharge = traj.discharge()
            q = (discharge[-1] - discharge[0]) / (times[-1] - times[0])
            sites = theory.lattice_orifice_sites(scn.orifice.width)
            walls = scn.container.width / 2 - 0.5 + theory.LATTICE_DX / 2

            def curve(x, z):
                return theory.void_velocity(x, z, q, sources=sites, walls=walls)
        out["velocity_profile"] = velocity_profile_figure(
            vp, run_dir / "velocity_profile.png", theory=curve,
            title=f"{label}, averaged over t = {traj.times[0]:.3g}–{traj.times[-1]:.3g} τ",
            units=(scn.units.d, scn.tau_seconds)).name
        if scn.model == "spot":
            out["correlation"] = spot_run_correlation_figure(traj, scn, run_dir / "correlation.png").name
    traj.close()
    return out


def spot_run_correlation_figure(traj, scn, path) -> Path:
    """C(r) of a spot run in a test square high in the silo (bulk slice |y| < 2 d in 3D),
    against SPEC.md's formula for the run's own spot radius."""
    from .analysis import VelocityCorrelation
    from .theory import spot_correlation

    c, dim, R = scn.container, scn.dimension, scn.spot.radius
    side = min(16.0, c.width - 2.0)
    centre = (0.0, min(0.7 * c.fill_height, c.fill_height - side / 2 - 2.0))
    vc = VelocityCorrelation(centre, side=side, y_range=(-2.0, 2.0) if dim == 3 else None,
                             r_max=min(8.0, side / 2)).compute(traj)
    plt = _matplotlib()
    fig, ax = plt.subplots(figsize=(5.6, 4.3))
    _correlation_axes(ax, [(f"simulation, square of side {side:g} d at (x, z) = ({centre[0]:g}, {centre[1]:.3g}) d", vc)],
                      dim, title=f"{scn.name}: velocity correlation of the spot model")
    r = np.linspace(0, vc.edges[-1], 300)
    ax.plot(r, spot_correlation(r, R, dim), "r-", lw=1.2, label=f"SPEC.md {dim}D formula, R_s = {R:g} d (the run's)")
    ax.legend(fontsize=7)
    return _save(fig, path)


# --------------------------------------------------------------------------- analysis figures
# Drawn by ``siloflow analyze`` (analysis_figures) and ``siloflow figures`` (chapter_figures).


def _save(fig, path) -> Path:
    plt = _matplotlib()
    fig.tight_layout()
    fig.savefig(path, dpi=150)
    plt.close(fig)
    return Path(path)


def _finish(fig, axes, path, title: str = "", legend_size: int = 7) -> Path:
    """Legend and grid on every panel, the figure's title, and save."""
    for ax in np.ravel(axes):
        ax.legend(fontsize=legend_size)
        ax.grid(alpha=0.3)
    if title:
        fig.suptitle(title, fontsize=10)
    return _save(fig, path)


def _errorbar(ax, x, y, err, **kw):
    """Error bars where the error is known, plain markers elsewhere."""
    y = np.asarray(y, dtype=float)
    err = np.where(np.isfinite(err), err, 0.0) if err is not None else None
    ok = np.isfinite(y)
    return ax.errorbar(np.asarray(x)[ok], y[ok], yerr=None if err is None else err[ok], **kw)


def mean_field_figure(mf, path, *, title: str = "") -> Path:
    """Map of the mean downward speed in the (x, z) plane (3D: averaged over y, weighted by
    samples), with arrows of the mean velocity."""
    plt = _matplotlib()
    v, n = mf.velocity, mf.counts
    if v.ndim == 4:          # (x, y, z, 3) -> (x, z, 2), sample-weighted over y
        w = n[..., None]
        with np.errstate(invalid="ignore"):
            v = np.nansum(np.nan_to_num(v) * w, axis=1)[..., [0, 2]] / n.sum(axis=1)[..., None]
        n = n.sum(axis=1)
    down = np.where(n > 0, -v[..., -1], np.nan)
    ex, ez = mf.edges[0], mf.edges[-1]
    width, height = ex[-1] - ex[0], ez[-1] - ez[0]
    fig, ax = plt.subplots(figsize=(float(np.clip(2.6 + 6.0 * width / height, 3.8, 9.0)), 6.6))
    mesh = ax.pcolormesh(ex, ez, down.T, cmap="viridis", shading="flat")
    fig.colorbar(mesh, ax=ax, label="mean downward speed / (d/τ)")
    cx, cz = mf.centres[0], mf.centres[-1]
    step = max(1, int(round(len(cx) / 12)))
    X, Z = np.meshgrid(cx[step // 2::step], cz[step // 2::step], indexing="ij")
    U, W = v[step // 2::step, step // 2::step, 0], v[step // 2::step, step // 2::step, -1]
    speed = float(np.nanmax(np.hypot(U, W))) if np.isfinite(U).any() else 1.0
    ax.quiver(X, Z, U, W, color="white", angles="xy", scale_units="xy",
                  scale=speed / (0.9 * step * mf.cell), width=0.006, headwidth=3.5)
    from matplotlib.lines import Line2D
    arrow = Line2D([], [], color="white", marker=r"$\downarrow$", ls="none", markersize=9,
                   markeredgecolor="k", markeredgewidth=0.3)
    ax.legend([arrow], [f"mean velocity\n(longest {speed:.2g} d/τ)"], fontsize=7, loc="upper right",
              facecolor="0.3", labelcolor="white", framealpha=0.8)
    ax.set_aspect("equal")
    ax.set_xlabel("x / d")
    ax.set_ylabel("z / d")
    fig.suptitle(title or "Mean velocity field", fontsize=9)
    return _save(fig, path)


def _correlation_axes(ax, items, dimension, *, title=""):
    from .theory import spot_correlation

    radii = []
    for k, (label, vc) in enumerate(items):
        ok = vc.pairs > 0
        _errorbar(ax, vc.r[ok], vc.C[ok], vc.C_err[ok], fmt="o-", ms=2.5, lw=0.8, color=f"C{k}",
                  label=label)
        R, _ = vc.fit_spot_radius(dimension)
        if np.isfinite(R):
            radii.append(R)
    r = np.linspace(0, items[0][1].edges[-1], 300) if items else np.linspace(0, 8, 300)
    if radii:
        R = float(np.mean(radii))
        ax.plot(r, spot_correlation(r, R, dimension), "k--", lw=1.2,
                label=f"spot model, {dimension}D, R_s = {R:.2f} d (fitted)")
    ax.axhline(0.0, color="0.6", lw=0.6)
    ax.set_xlabel("r / d")
    ax.set_ylabel("C(r)")
    ax.set_xlim(0, r[-1])
    ax.set_title(title, fontsize=9)
    ax.legend(fontsize=7)
    ax.grid(alpha=0.3)


def correlation_figure(groups, path, *, dimension: int, title: str = "") -> Path:
    """C(r) with error bars: one panel per slice, one curve per test region, and the spot-model
    form with the fitted radius. ``groups`` = [(panel title, [(label, VelocityCorrelation)])]."""
    plt = _matplotlib()
    fig, axes = plt.subplots(1, len(groups), figsize=(5.6 * len(groups), 4.3), squeeze=False)
    for ax, (panel, items) in zip(axes[0], groups):
        _correlation_axes(ax, items, dimension, title=panel)
    if title:
        fig.suptitle(title, fontsize=10)
    return _save(fig, path)


def diffusion_figure(runs, path, *, title: str = "", log: bool = False) -> Path:
    """Lateral variance against distance dropped (left) and time since entry (right), with the
    fitted 2 b_p dh and 2 D_t dt. ``runs`` = [(label, Diffusion)]: several runs overlay, which
    is the collapse check of SPEC.md §5.4. ``log``: log-log axes, for runs whose b_p differ by
    orders of magnitude (the fits are then parallel lines)."""
    plt = _matplotlib()
    fig, (a, b) = plt.subplots(1, 2, figsize=(10.5, 4.2))
    for k, (label, df) in enumerate(runs):
        c = f"C{k}"
        ok = df.samples >= df.min_samples
        _errorbar(a, df.dh[ok], df.variance[ok], df.variance_err[ok], fmt="o", ms=3, color=c,
                  label=f"{label}: b_p = {df.b_p:.3g} ± {df.b_p_err:.2g} d, Pe = {df.Pe:.3g}")
        if np.isfinite(df.b_p):
            h = np.linspace(0, np.nanmax(df.dh[ok]) if ok.any() else 1, 50)
            a.plot(h, 2 * df.b_p * h, "-", color=c, lw=1)
        okt = df.lag_samples >= df.min_samples
        _errorbar(b, df.lag[okt], df.time_variance[okt], df.time_variance_err[okt], fmt="s", ms=3,
                  color=c, label=f"{label}: D_t = {df.D_t:.3g} ± {df.D_t_err:.2g} d²/τ")
        if np.isfinite(df.D_t) and okt.any():
            t = np.linspace(0, df.lag[okt].max(), 50)
            b.plot(t, 2 * df.D_t * t, "-", color=c, lw=1)
    a.set_xlabel("distance dropped Δh / d")
    a.set_ylabel("lateral variance ⟨Δx²⟩ / d²  (mean drift removed)")
    b.set_xlabel("time since entering the window / τ")
    b.set_ylabel("lateral variance ⟨Δx²⟩ / d²")
    if log:
        for ax in (a, b):
            ax.set_xscale("log")
            ax.set_yscale("log")
    a.set_title("against distance dropped", fontsize=9)
    b.set_title("against time", fontsize=9)
    return _finish(fig, (a, b), path, title)


def neighbours_figure(nb, path, *, title: str = "") -> Path:
    """Fraction of initial neighbours kept against distance dropped through the window."""
    plt = _matplotlib()
    fig, ax = plt.subplots(figsize=(6.4, 4.2))
    ok = nb.samples > 0
    _errorbar(ax, nb.dh[ok], nb.fraction[ok], nb.fraction_err[ok], fmt="o-", ms=3,
              label=f"all tracks (centres within {nb.cutoff:g} d at entry)")
    if np.isfinite(nb.kept):
        err = nb.kept_err if np.isfinite(nb.kept_err) else 0.0
        ax.axhspan(nb.kept - err, nb.kept + err, color="C1", alpha=0.25)
        ax.axhline(nb.kept, color="C1", lw=1.2,
                   label=f"kept after dropping ≥ {nb.min_drop:.3g} d: {100 * nb.kept:.3g} ± {100 * err:.2g} % "
                         f"({nb.crossings} crossings)")
    ax.axhline(0.9, color="0.4", ls=":", lw=1, label="Choi et al.: about 90 % over 87 d")
    ax.set_xlabel("distance dropped since entering the window Δh / d")
    ax.set_ylabel("fraction of initial neighbours kept")
    ax.set_ylim(0, 1.05)
    ax.set_title(title or "Neighbour persistence", fontsize=9)
    ax.legend(fontsize=7, loc="lower left")
    ax.grid(alpha=0.3)
    return _save(fig, path)


def packing_figure(pk, path, *, title: str = "") -> Path:
    """Packing validity: nearest-neighbour distances, overlap fraction and packing fraction
    against time, and g(r) in the bulk."""
    plt = _matplotlib()
    fig, axes = plt.subplots(2, 2, figsize=(10.5, 7.2))
    a, b, c, d = axes.ravel()
    centres = 0.5 * (pk.nn_edges[1:] + pk.nn_edges[:-1])
    a.plot(centres, pk.nn_density, "-", lw=1, label=f"mean {pk.nn_mean:.4g} ± {pk.nn_mean_err:.2g} d")
    a.axvline(1.0 - pk.threshold, color="C3", ls="--", lw=1, label=f"overlap threshold ({pk.threshold:g} d)")
    a.set_xlabel("nearest-neighbour distance / d")
    a.set_ylabel("probability density / (1/d)")
    a.set_title("nearest-neighbour distances (all frames)", fontsize=9)
    f, fe = 100 * pk.overlap_fraction, 100 * pk.overlap_fraction_err
    b.fill_between(pk.times, f - fe, f + fe, color="C3", alpha=0.25, lw=0)
    b.plot(pk.times, f, "o-", ms=2.5, lw=0.8, color="C3", label=f"overlap > {pk.threshold:g} d (band: binomial error); "
           f"mean {100 * pk.mean_overlap_fraction:.3g} ± {100 * pk.mean_overlap_fraction_err:.2g} %")
    for k, (name, series) in enumerate(getattr(pk, "region_overlap_fraction", {}).items()):
        b.plot(pk.times, 100 * series, "s--", ms=2.5, lw=0.8, color=f"C{4 + k}",
               label=f"{name.replace('_', ' ')} only")
    b.set_xlabel("t / τ")
    b.set_ylabel("particles overlapping a neighbour / %")
    b.set_title("overlap fraction against time", fontsize=9)
    _errorbar(c, pk.r, pk.g, pk.g_err, fmt="-", lw=1, label="g(r), bulk region")
    c.axhline(1.0, color="0.6", lw=0.6, label="ideal gas")
    c.set_xlabel("r / d")
    c.set_ylabel("g(r)")
    c.set_title("radial distribution function", fontsize=9)
    d.plot(pk.times, pk.packing_fraction, "o-", ms=2.5, lw=0.8, color="C2",
           label=f"bulk region; mean {pk.mean_packing_fraction:.4g} ± {pk.mean_packing_fraction_err:.2g}")
    d.set_xlabel("t / τ")
    d.set_ylabel("packing fraction")
    d.set_title("packing fraction against time", fontsize=9)
    return _finish(fig, axes, path, title)


def packing_maps_figure(pk, path, *, title: str = "") -> Path:
    """Where packings go wrong: overlap fraction and local packing fraction on the (x, z) grid,
    averaged over the frames."""
    plt = _matplotlib()
    ex, ez = pk.map_edges
    aspect = (ex[-1] - ex[0]) / (ez[-1] - ez[0])
    fig, axes = plt.subplots(1, 2, figsize=(2 * min(6.0, 1.6 + 5.5 * aspect) + 0.5, 6.0), sharey=True)
    m1 = axes[0].pcolormesh(ex, ez, 100 * pk.overlap_map.T, cmap="magma_r", shading="flat")
    fig.colorbar(m1, ax=axes[0], label=f"particles overlapping > {pk.threshold:g} d / %")
    m2 = axes[1].pcolormesh(ex, ez, pk.packing_map.T, cmap="viridis", shading="flat")
    fig.colorbar(m2, ax=axes[1], label="local packing fraction (cells span the depth)")
    for ax, t in zip(axes, ("overlap fraction", "packing fraction")):
        ax.set_aspect("equal")
        ax.set_xlabel("x / d")
        ax.set_title(t, fontsize=9)
    axes[0].set_ylabel("z / d")
    if title:
        fig.suptitle(title, fontsize=10)
    return _save(fig, path)


def velocity_profiles_mm_figure(profile, path, *, d_m: float, tau_s: float, title: str = "") -> Path:
    """Downward velocity (mm/s) against x (mm) at each height: the chapter's Fig. 2-6 (there
    against Choi's experiment; here the simulation alone)."""
    plt = _matplotlib()
    fig, ax = plt.subplots(figsize=(6.4, 4.2))
    speed, mm = d_m / tau_s * 1e3, d_m * 1e3
    for k, z in enumerate(profile.heights):
        _errorbar(ax, profile.x * mm, profile.v_down[k] * speed, profile.v_down_err[k] * speed,
                  fmt="o-", ms=3, lw=0.8, color=f"C{k}", label=f"z = {z * mm:.3g} mm ({z:.3g} d)")
    ax.set_xlabel("x / mm")
    ax.set_ylabel("downward velocity / (mm/s)")
    ax.set_title(title or "Velocity profiles", fontsize=9)
    ax.legend(fontsize=8, title=f"d = {mm:.3g} mm, τ = {tau_s * 1e3:.3g} ms", title_fontsize=7)
    ax.grid(alpha=0.3)
    return _save(fig, path)


def tracer_density_figure(path, *, x0: float = 1.6, z0: float = 2.0, b: float = 1.0) -> Path:
    """Fig. 2-2: the probability density of a void-model tracer that started at (x0, z0), at
    heights z = 0.1, 0.3, ..., 1.9 (SPEC.md's corrected variance 2 b z (1 - z/z0))."""
    from . import theory

    plt = _matplotlib()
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
    return _save(fig, path)


def spot_correlation_figure(path, *, radius: float = 2.5) -> Path:
    """Fig. 2-4: the spot model's velocity correlation C(r) in 2D and 3D."""
    from .theory import spot_correlation

    plt = _matplotlib()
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
    return _save(fig, path)


def snapshots_figure(panels, path, *, title: str = "", view: str = "slice") -> Path:
    """Fig. 2-9: runs side by side at one time. ``panels`` = [(label, Frame)]."""
    plt = _matplotlib()
    boxes = [np.asarray(f.box) for _, f in panels]
    height = max(b[-1, 1] - b[-1, 0] for b in boxes)
    widths = [b[0, 1] - b[0, 0] for b in boxes]
    panel_h = 5.0
    fig, axes = plt.subplots(1, len(panels), squeeze=False, sharey=True,
                             figsize=(max(6.0, sum(max(1.8, panel_h * w / height + 0.6) for w in widths) + 0.4), panel_h + 1.6),
                             gridspec_kw={"width_ratios": widths})
    bands = set()
    for ax, (label, frame), box in zip(axes[0], panels, boxes):
        shown = draw_particles(ax, frame, view=view)
        bands |= set(np.unique(frame.species).tolist())
        ax.set_xlim(box[0])
        ax.set_ylim(box[-1][0], box[-1][0] + height + 1)
        ax.set_aspect("equal")
        ax.plot([box[0, 0], box[0, 0], box[0, 1], box[0, 1]], [box[-1, 1], 0, 0, box[-1, 1]], "k-", lw=1)
        three = " (slice |y| < 2 d)" if frame.dimension == 3 and view == "slice" else ""
        ax.set_title(f"{label}\nt = {frame.time:.4g} τ, {shown} particles{three}", fontsize=8)
        ax.set_xlabel("x / d")
    axes[0][0].set_ylabel("z / d")
    from matplotlib.patches import Patch
    handles = [Patch(color=_BAND_COLOURS[b % len(_BAND_COLOURS)], label=f"band {b}") for b in sorted(bands)[:8]]
    fig.legend(handles=handles, loc="lower center", ncol=min(4, len(handles)), fontsize=7, frameon=False,
               title="initial height band (0 = bottom)", title_fontsize=7)
    fig.suptitle(title or "Models side by side", fontsize=10)
    fig.tight_layout(rect=(0, 0.13, 1, 0.93))   # room for the legend below and the suptitle above two-line titles
    fig.savefig(path, dpi=150)
    plt.close(fig)
    return Path(path)


def overlap_closeups_figure(trajectory, path, *, times=None, region=None, threshold: float = 0.1,
                            title: str = "", y_range=(-2.0, 2.0)) -> Path:
    """Fig. 2-10: close-ups near the orifice at several times, particles coloured by their
    largest overlap with a neighbour (grey: none beyond ``threshold``)."""
    from matplotlib.cm import ScalarMappable
    from matplotlib.colors import Normalize

    from .analysis.packing import particle_overlaps

    plt = _matplotlib()
    n = len(trajectory)
    if times is None:
        indices = sorted(set(np.linspace(0, n - 1, min(4, n)).round().astype(int).tolist()))
    else:
        all_t = _times(trajectory)
        indices = [int(np.argmin(np.abs(all_t - t))) for t in times]
    first = trajectory[0]
    box = np.asarray(first.box)
    if region is None:
        half = min(12.0, 0.5 * (box[0, 1] - box[0, 0]))
        region = ((-half, half), (box[-1, 0], box[-1, 0] + 1.6 * half))
    (x0, x1), (z0, z1) = region
    cmap = plt.get_cmap("inferno_r")
    vmax = max(0.3, 2 * threshold)
    norm = Normalize(vmin=threshold, vmax=vmax)
    fig, axes = plt.subplots(1, len(indices), squeeze=False, sharey=True, layout="constrained",
                             figsize=(3.2 * len(indices) + 1.2, 3.2 * (z1 - z0) / (x1 - x0) + 1.5))
    for ax, i in zip(axes[0], indices):
        frame = trajectory[i]
        ok = frame.present
        pos = frame.positions
        _, over = particle_overlaps(pos[ok], frame.radii()[ok])
        overlap = np.full(len(pos), -np.inf)
        overlap[ok] = over
        colours = [cmap(norm(o)) if o > threshold else "0.78" for o in overlap]
        draw_particles(ax, frame, y_range=y_range, colours=colours)
        sel = ok & (pos[:, 0] > x0) & (pos[:, 0] < x1) & (pos[:, -1] > z0) & (pos[:, -1] < z1)
        if frame.dimension == 3:
            sel &= (pos[:, 1] > y_range[0]) & (pos[:, 1] < y_range[1])
        frac = float((overlap[sel] > threshold).mean()) if sel.any() else float("nan")
        ax.set_xlim(x0, x1)
        ax.set_ylim(z0, z1)
        ax.set_aspect("equal")
        ax.set_xlabel("x / d")
        ax.set_title(f"t = {frame.time:.4g} τ\n{100 * frac:.3g} % overlapping", fontsize=8)
    axes[0][0].set_ylabel("z / d")
    from matplotlib.patches import Patch
    fig.legend(handles=[Patch(color="0.78", label=f"no overlap beyond {threshold:g} d"),
                        Patch(color=cmap(norm(vmax)), label=f"overlap ≥ {vmax:g} d")],
               loc="outside lower center", ncol=2, fontsize=7, frameon=False)
    sm = ScalarMappable(norm=norm, cmap=cmap)
    fig.colorbar(sm, ax=axes[0].tolist(), label=f"largest overlap / d (grey: ≤ {threshold:g} d)", shrink=0.9)
    three = f" (slice {y_range[0]:g} < y < {y_range[1]:g} d)" if first.dimension == 3 else ""
    fig.suptitle((title or "Overlaps near the orifice") + three, fontsize=10)
    fig.savefig(path, dpi=150)
    plt.close(fig)
    return Path(path)


def analysis_figures(src, res, out_dir) -> dict:
    """The figures of ``siloflow analyze``, into ``out_dir``; returns {name: filename}."""
    out_dir = Path(out_dir)
    geo, units, opts = src.geometry, src.units, res.options
    label = f"{geo.name or Path(src.path).name}" + (f" ({geo.model} model)" if geo.model else "")
    files = {}
    traj = src.trajectory
    files["mixing"] = mixing_figure(traj, out_dir / "analysis_mixing.png", title=label,
                                    view=opts.mixing_view,
                                    y_range=tuple(opts.bulk_slice) if opts.bulk_slice else (-2.0, 2.0)).name
    if res.profile is not None:
        files["velocity_profile"] = velocity_profile_figure(
            res.profile, out_dir / "analysis_velocity_profile.png", title=f"{label}: velocity profiles",
            units=(units.d_m, units.tau_s) if units.speed else None).name
    if res.mean_field is not None:
        files["mean_field"] = mean_field_figure(res.mean_field, out_dir / "analysis_mean_field.png",
                                                title=f"{label}: mean velocity (mirror-folded)").name
    if res.correlations:
        groups = {}
        for name, centre, vc in res.correlations:
            groups.setdefault(name, []).append((f"test square at (x, z) = ({centre[0]:g}, {centre[1]:g}) d", vc))
        titles = {"wall": "front-wall slice", "bulk": "bulk slice", "plane": "2D"}
        panels = []
        for name, items in groups.items():
            y = items[0][1].y_range
            where = "" if y is None else (f": y > {y[0]:g} d" if not np.isfinite(y[1]) else f": {y[0]:g} < y < {y[1]:g} d")
            panels.append((titles.get(name, name) + where, items))
        files["correlation"] = correlation_figure(panels, out_dir / "analysis_correlation.png",
                                                  dimension=geo.dimension,
                                                  title=f"{label}: velocity correlations, {opts.side:g} d test squares").name
    if res.diffusion is not None:
        w = res.diffusion.window
        files["diffusion"] = diffusion_figure([("this run", res.diffusion)], out_dir / "analysis_diffusion.png",
                                              title=f"{label}: diffusion through the window z = {w.z[0]:g}–{w.z[1]:g} d").name
    if res.neighbours is not None:
        files["neighbours"] = neighbours_figure(res.neighbours, out_dir / "analysis_neighbours.png",
                                                title=f"{label}: neighbour persistence").name
    if res.packing is not None:
        files["packing"] = packing_figure(res.packing, out_dir / "analysis_packing.png",
                                          title=f"{label}: packing validity").name
        files["packing_maps"] = packing_maps_figure(res.packing, out_dir / "analysis_packing_maps.png",
                                                    title=f"{label}: packing by region").name
    return files


CHAPTER = ("fig2-2", "fig2-4", "fig2-6", "fig2-7", "fig2-8", "fig2-9", "fig2-10")


def chapter_figures(runs=(), out_dir="figures", *, time: float | None = None, only=None,
                    progress: bool = False, **source_options) -> dict:
    """Redraw the chapter's figures: from theory alone (Fig. 2-2 tracer density of the void
    model, Fig. 2-4 spot-model C(r)) and from runs (2-6 velocity profiles at two heights, 2-7 and
    2-8 correlations in three test squares for the wall and bulk slices, 2-9 runs side by side at
    one time, 2-10 overlap close-ups near the orifice). ``runs`` are run directories, H5MD files
    or dumps; ``only`` a subset of :data:`CHAPTER`. Returns {figure: path}."""
    from .analyze import Options, measure, open_source

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    want = set(only or CHAPTER)
    files = {}
    if "fig2-2" in want:
        files["fig2-2"] = tracer_density_figure(out_dir / "fig2-2_tracer_density.png")
    if "fig2-4" in want:
        files["fig2-4"] = spot_correlation_figure(out_dir / "fig2-4_spot_correlation.png")
    sources = [open_source(r, **source_options) for r in runs]
    names = [Path(s.path.rstrip("/")).name.replace("*", "") or f"run{k}" for k, s in enumerate(sources)]
    for name, src in zip(names, sources):
        tag = f"_{name}" if len(sources) > 1 else ""
        geo, units = src.geometry, src.units
        label = (geo.name or name) + (f" ({geo.model} model)" if geo.model else "")
        todo = [a for a, f in (("profile", "fig2-6"), ("correlation", "fig2-7"), ("correlation", "fig2-8")) if f in want]
        opts = Options().resolved(geo, len(src.trajectory))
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
                        dimension=geo.dimension, title=f"{label}: velocity correlations")
        if "fig2-10" in want:
            files[f"fig2-10{tag}"] = overlap_closeups_figure(
                src.trajectory, out_dir / f"fig2-10_overlap_closeups{tag}.png", title=f"{label}: overlaps near the orifice")
    if sources and "fig2-9" in want:
        from .analyze import _times
        ends = [(_times(s.trajectory)) for s in sources]
        t = time if time is not None else min(e[-1] for e in ends)
        panels = []
        for name, src, times in zip(names, sources, ends):
            k = int(np.argmin(np.abs(times - t)))
            geo = src.geometry
            panels.append(((geo.name or name) + (f" ({geo.model})" if geo.model else ""), src.trajectory[k]))
        files["fig2-9"] = snapshots_figure(panels, out_dir / "fig2-9_snapshots.png",
                                           title=f"Colour bands at t ≈ {t:.4g} τ")
    return files
