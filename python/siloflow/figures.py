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


def draw_particles(ax, frame: Frame, *, y_range=(-2.0, 2.0)) -> int:
    """Draw the frame's particles as true-size disks coloured by band; returns how many.

    3D frames are shown as the slice ``y_range[0] < y < y_range[1]`` seen along y.
    """
    from matplotlib.collections import EllipseCollection

    ok = frame.present
    pos = frame.positions
    if frame.dimension == 3:
        ok &= (pos[:, 1] > y_range[0]) & (pos[:, 1] < y_range[1])
    xz = pos[ok][:, [0, -1]]
    d = 2.0 * frame.radii()[ok]
    colours = np.array(band_colours(frame.species[ok]), dtype=object)
    ax.add_collection(EllipseCollection(d, d, np.zeros_like(d), units="xy", offsets=xz,
                                        offset_transform=ax.transData, facecolors=list(colours),
                                        edgecolors="none"))
    return int(ok.sum())


def mixing_figure(trajectory, path, *, times=None, title: str = "") -> Path:
    """Panels of the colour bands at several times (default: start, middle, end)."""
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
        shown = draw_particles(ax, frame)
        ax.set_xlim(box[0]); ax.set_ylim(box[-1][0], box[-1][1] + 1)
        ax.set_aspect("equal")
        ax.set_title(f"t = {frame.time:.4g} τ\n{shown} particles", fontsize=8)
        ax.set_xlabel("x / d")
        ax.plot([box[0, 0], box[0, 0], box[0, 1], box[0, 1]], [box[-1, 1], 0, 0, box[-1, 1]], "k-", lw=1)
    axes[0][0].set_ylabel("z / d")
    if first.dimension == 3:
        title = (title + "  " if title else "") + "(slice |y| < 2 d)"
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
    traj.close()
    return out
