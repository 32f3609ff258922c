"""The figures of one finished run, drawn into its directory (``siloflow run`` asks for them
unless ``--no-figures``; ``siloflow figures RUN_DIR`` redraws them)."""

from __future__ import annotations

import tomllib
from pathlib import Path

import numpy as np

from siloflow.analysis.suite import profile_x_range
from siloflow.analysis.velocity_profile import VelocityProfile
from siloflow.io.source import scenario_geometry
from siloflow.io.trajectory import open_trajectory
from siloflow.plot.analyses import draw_correlation, velocity_profile_figure
from siloflow.plot.particles import mixing_figure
from siloflow.plot.style import pyplot, save


def default_heights(fill_height: float) -> list[float]:
    """Two heights in the converging zone above the orifice, as in the chapter's Fig. 2-6."""
    return [round(0.1 * fill_height, 1), round(0.3 * fill_height, 1)]


def run_figures(run_dir) -> dict:
    """Draw a finished run's figures into its directory; returns {name: filename}."""
    from siloflow import theory
    from siloflow.scenario import validate

    run_dir = Path(run_dir)
    traj = open_trajectory(run_dir / "trajectory.h5")
    scn = validate(tomllib.loads((run_dir / "scenario.toml").read_text()), str(run_dir / "scenario.toml"))
    out = {}
    label = f"{scn.name}: {'DEM' if scn.model == 'dem' else scn.model + ' model'}"
    out["mixing"] = mixing_figure(traj, run_dir / "mixing.png", title=label).name

    if len(traj) >= 2:
        heights = default_heights(scn.container.fill_height)
        # the bins analyze's profile has (a void lattice's half a site off its sites)
        x_range = profile_x_range(scenario_geometry(scn, scn.dimension), 1.0)
        vp = VelocityProfile(heights, x_range=x_range).compute(traj)
        curve = None
        if scn.model == "void":
            times, discharge = traj.discharge()
            q = (discharge[-1] - discharge[0]) / (times[-1] - times[0])
            curve = theory.void_profile(q, scn.orifice.width, scn.container.width, slab=vp.thickness)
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
    against docs/physics.md's formula for the run's own spot radius."""
    from siloflow.analysis import VelocityCorrelation
    from siloflow.theory import spot_correlation

    c, dim, R = scn.container, scn.dimension, scn.spot.radius
    side = min(16.0, c.width - 2.0)
    centre = (0.0, min(0.7 * c.fill_height, c.fill_height - side / 2 - 2.0))
    vc = VelocityCorrelation(centre, side=side, y_range=(-2.0, 2.0) if dim == 3 else None,
                             r_max=min(8.0, side / 2)).compute(traj)
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(5.6, 4.3))
    draw_correlation(ax, [(f"simulation, square of side {side:g} d at (x, z) = ({centre[0]:g}, {centre[1]:.3g}) d", vc)],
                      dim, title=f"{scn.name}: velocity correlation of the spot model")
    r = np.linspace(0, vc.edges[-1], 300)
    ax.plot(r, spot_correlation(r, R, dim), "r-", lw=1.2, label=f"docs/physics.md {dim}D formula, R_s = {R:g} d (the run's)")
    ax.legend(fontsize=7)
    return save(fig, path)
