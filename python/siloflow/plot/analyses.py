"""The figure of each analysis (docs/measurements.md §5), drawn from its computed object. The ``draw_*``
functions draw onto a given matplotlib Axes, so the comparison of several runs reuses them;
the ``*_figure`` functions make and save a whole figure.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from siloflow.analysis.velocity_profile import VelocityProfile
from siloflow.plot.particles import mixing_figure
from siloflow.plot.style import errorbar, finish, pyplot, save


def _var_text(var: float) -> str:
    """A profile's variance for a legend: "var n/a (no flow)" where the slab's flux was not
    clearly downward (VelocityProfile leaves it NaN)."""
    return f"var {var:.3g} d²" if np.isfinite(var) else "var n/a: no clear flow"


def pm(value, error, fmt: str = ".3g") -> str:
    """``value ± error`` for a legend; "n/a" where nothing was measured (a bed at rest has no
    b_p), and no "± nan" where the error is unknown.

    >>> pm(0.00512, 0.0003), pm(float("nan"), float("nan")), pm(2.0, float("nan"))
    ('0.00512 ± 0.0003', 'n/a', '2')
    """
    if not np.isfinite(value):
        return "n/a"
    return f"{value:{fmt}} ± {error:.2g}" if np.isfinite(error) else f"{value:{fmt}}"


def velocity_profile_figure(profile: VelocityProfile, path, *, theory=None, title: str = "",
                            units: tuple[float, float] | None = None) -> Path:
    """Measured profiles with block error bars, and theory curves ``theory(x, z)`` if given.

    ``units = (d_m, tau_s)`` adds a secondary axis in mm/s.
    """
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(6.4, 4.2))
    xs = np.linspace(profile.x[0], profile.x[-1], 400)
    for k, z in enumerate(profile.heights):
        colour = f"C{k}"
        ax.errorbar(profile.x, profile.v_down[k], yerr=profile.v_down_err[k], fmt="o", ms=3,
                    color=colour, label=f"simulation, z = {z:.3g} d  ({_var_text(profile.variance[k])})")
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


def draw_profile(ax, profile: VelocityProfile, k: int, *, label: str, color=None):
    """The downward-velocity profile at the ``k``-th height, with block error bars."""
    errorbar(ax, profile.x, profile.v_down[k], profile.v_down_err[k], fmt="o-", ms=2.5, lw=0.9,
             color=color, label=f"{label}: {_var_text(profile.variance[k])}")
    ax.set_xlabel("x / d")
    ax.set_ylabel("downward velocity / (d/τ)")


def draw_overlap_time(ax, packing, *, label: str, color=None):
    """Particles overlapping a neighbour by more than the threshold (%) against time."""
    errorbar(ax, packing.times, 100 * packing.overlap_fraction, 100 * packing.overlap_fraction_err,
             fmt="o-", ms=2.5, lw=0.9, color=color,
             label=f"{label}: mean {100 * packing.mean_overlap_fraction:.3g} %")


def mean_field_figure(mf, path, *, title: str = "") -> Path:
    """Map of the mean downward speed in the (x, z) plane (3D: averaged over y, weighted by
    samples), with arrows of the mean velocity."""
    plt = pyplot()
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
    speed = float(np.nanmax(np.hypot(U, W))) if np.isfinite(U).any() else 0.0
    if speed > 0:            # (a bed at rest has no arrows to scale: the colours say it all)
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
    return save(fig, path)


def draw_correlation(ax, items, dimension, *, title=""):
    """C(r) of each test region with error bars, and one spot-model curve for them all: a single
    fit of ``A C_spot(r; R_s)`` to their C(r) averaged with inverse-variance weights
    (:func:`~siloflow.analysis.correlation.combined_spot_fit`; the plain mean of the regions'
    fitted parameters, drawn before, followed one bad fit). Regions left out of that fit (a
    failed fit, a square sharing particles with another, an outlier) are named in the legend."""
    from siloflow.analysis.correlation import combined_spot_fit
    from siloflow.theory import spot_correlation

    for k, (label, vc) in enumerate(items):
        ok = vc.pairs > 0
        errorbar(ax, vc.r[ok], vc.C[ok], vc.C_err[ok], fmt="o-", ms=2.5, lw=0.8, color=f"C{k}",
                  label=label)
    r = np.linspace(0, items[0][1].edges[-1], 300) if items else np.linspace(0, 8, 300)
    combined = combined_spot_fit([vc for _, vc in items], dimension) if items else None
    if combined is not None and np.isfinite(combined.radius):
        n = len(combined.used)
        what = "fitted" if n == 1 else f"one fit to the {n} regions' C(r), inverse-variance mean"
        R, A = combined.radius, combined.amplitude
        ax.plot(r, A * spot_correlation(r, R, dimension), "k--", lw=1.2,
                label=f"A C_spot(r; R_s), {dimension}D: A = {pm(A, combined.amplitude_err, '.2f')}, "
                      f"R_s = {pm(R, combined.radius_err, '.2f')} d\n({what}, r ≥ 1 d)")
    if combined is not None and combined.left_out:
        import textwrap
        why = "\n".join(textwrap.fill(f"{items[k][0]}: {reason}", 70, subsequent_indent="   ")
                        for k, reason in combined.left_out.items())
        ax.plot([], [], " ", label=f"left out of the fit:\n{why}")
    ax.axhline(0.0, color="0.6", lw=0.6)
    ax.set_xlabel("r / d")
    ax.set_ylabel("C(r)")
    ax.set_xlim(0, r[-1])
    ax.set_title(title, fontsize=9)
    ax.legend(fontsize=7)
    ax.grid(alpha=0.3)


def correlation_figure(groups, path, *, dimension: int, title: str = "", notes=()) -> Path:
    """C(r) with error bars: one panel per slice, one curve per test region, and the spot-model
    form with the fitted radius. ``groups`` = [(panel title, [(label, VelocityCorrelation)])];
    ``notes``: lines printed under the panels (how the test squares were fitted to the silo)."""
    plt = pyplot()
    fig, axes = plt.subplots(1, len(groups), figsize=(5.6 * len(groups), 4.3 + 0.18 * len(notes)), squeeze=False)
    for ax, (panel, items) in zip(axes[0], groups):
        draw_correlation(ax, items, dimension, title=panel)
    if title:
        fig.suptitle(title, fontsize=10)
    if notes:
        import textwrap
        lines = [textwrap.fill(f"Note: {n}", int(24 * fig.get_figwidth()), subsequent_indent="   ") for n in notes]
        rows = sum(t.count("\n") + 1 for t in lines)
        fig.text(0.01, 0.005, "\n".join(lines), fontsize=6.5, va="bottom", ha="left", color="0.25")
        fig.tight_layout(rect=(0, min(0.4, 0.012 + 0.12 * rows / fig.get_figheight()), 1, 1))
        fig.savefig(path, dpi=150)
        plt.close(fig)
        return Path(path)
    return save(fig, path)


def diffusion_figure(runs, path, *, title: str = "", log: bool = False) -> Path:
    """Lateral variance against distance dropped (left) and time since entry (right), with the
    fitted 2 b_p dh and 2 D_t dt. ``runs`` = [(label, Diffusion)]: several runs overlay, which
    is the collapse check of docs/measurements.md §5.4. ``log``: log-log axes, for runs whose b_p differ by
    orders of magnitude (the fits are then parallel lines)."""
    plt = pyplot()
    fig, (a, b) = plt.subplots(1, 2, figsize=(10.5, 4.2))
    for k, (label, df) in enumerate(runs):
        c = f"C{k}"
        ok = df.samples >= df.min_samples
        errorbar(a, df.dh[ok], df.variance[ok], df.variance_err[ok], fmt="o", ms=3, color=c,
                  label=f"{label}: b_p = {pm(df.b_p, df.b_p_err)} d, Pe = {pm(df.Pe, np.nan)}")
        if np.isfinite(df.b_p):
            h = np.linspace(0, np.nanmax(df.dh[ok]) if ok.any() else 1, 50)
            a.plot(h, 2 * df.b_p * h, "-", color=c, lw=1)
        okt = df.lag_samples >= df.min_samples
        errorbar(b, df.lag[okt], df.time_variance[okt], df.time_variance_err[okt], fmt="s", ms=3,
                  color=c, label=f"{label}: D_t = {pm(df.D_t, df.D_t_err)} d²/τ")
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
    return finish(fig, (a, b), path, title)


def neighbours_figure(nb, path, *, title: str = "") -> Path:
    """Fraction of initial neighbours kept against distance dropped through the window."""
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(6.4, 4.2))
    ok = nb.samples > 0
    errorbar(ax, nb.dh[ok], nb.fraction[ok], nb.fraction_err[ok], fmt="o-", ms=3,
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
    ax.legend(fontsize=7, loc="best")
    ax.grid(alpha=0.3)
    return save(fig, path)


def draw_nearest_neighbours(ax, pk, *, label: str = "", **style) -> None:
    """The density of nearest-neighbour distances over all frames of a Packing analysis."""
    centres = 0.5 * (pk.nn_edges[1:] + pk.nn_edges[:-1])
    ax.plot(centres, pk.nn_density, "-", lw=1, **style,
            label=f"{label + ': ' if label else ''}mean {pk.nn_mean:.4g} ± {pk.nn_mean_err:.2g} d")
    ax.set_xlabel("nearest-neighbour distance / d")
    ax.set_ylabel("probability density / (1/d)")
    ax.set_title("nearest-neighbour distances (all frames)", fontsize=9)


def packing_figure(pk, path, *, title: str = "") -> Path:
    """Packing validity: nearest-neighbour distances, overlap fraction and packing fraction
    against time, and g(r) in the bulk."""
    plt = pyplot()
    fig, axes = plt.subplots(2, 2, figsize=(10.5, 7.2))
    a, b, c, d = axes.ravel()
    draw_nearest_neighbours(a, pk)
    a.axvline(1.0 - pk.threshold, color="C3", ls="--", lw=1, label=f"overlap threshold ({pk.threshold:g} d)")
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
    errorbar(c, pk.r, pk.g, pk.g_err, fmt="-", lw=1, label="g(r), bulk region")
    c.axhline(1.0, color="0.6", lw=0.6, label="ideal gas")
    c.set_xlabel("r / d")
    c.set_ylabel("g(r)")
    c.set_title("radial distribution function", fontsize=9)
    d.plot(pk.times, pk.packing_fraction, "o-", ms=2.5, lw=0.8, color="C2",
           label=f"bulk region; mean {pk.mean_packing_fraction:.4g} ± {pk.mean_packing_fraction_err:.2g}")
    d.set_xlabel("t / τ")
    d.set_ylabel("packing fraction")
    d.set_title("packing fraction against time", fontsize=9)
    return finish(fig, axes, path, title)


def packing_maps_figure(pk, path, *, title: str = "") -> Path:
    """Where packings go wrong: overlap fraction and local packing fraction on the (x, z) grid,
    averaged over the frames."""
    plt = pyplot()
    ex, ez = pk.map_edges
    aspect = (ex[-1] - ex[0]) / (ez[-1] - ez[0])
    fig, axes = plt.subplots(1, 2, figsize=(2 * min(6.0, 1.6 + 5.5 * aspect) + 0.5, 6.0), sharey=True)
    over = 100 * pk.overlap_map.T
    top = float(np.nanmax(over)) if np.isfinite(over).any() else 0.0
    # from 0: a fraction is never negative (an all-zero map had a colour bar from -0.1 to 0.1 %)
    m1 = axes[0].pcolormesh(ex, ez, over, cmap="magma_r", shading="flat", vmin=0.0, vmax=max(top, 1.0))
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
    return save(fig, path)


def void_theory(geo, res):
    """docs/physics.md §2's profile for a void run (a 2D slit, the measured discharge), as
    ``siloflow run`` draws it; None for other models or without a discharge."""
    from siloflow import theory

    if (geo.model != "void" or geo.dimension != 2 or not geo.orifice_width
            or res.profile is None or res.discharge is None or not np.isfinite(res.discharge.rate)):
        return None
    v = theory.void_profile(res.discharge.rate, geo.orifice_width, geo.width, slab=res.profile.thickness)
    # the geometry's own frame: a dump's box need not put the orifice at x = 0 or the floor at z = 0
    return lambda x, z: v(np.asarray(x) - geo.x_centre, np.asarray(z) - geo.z_floor)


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
            theory=void_theory(geo, res), units=(units.d_m, units.tau_s) if units.speed else None).name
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
