"""Pictures of the particles themselves: mixing pictures of the colour bands (docs/measurements.md §5.7),
runs side by side, and close-ups of overlaps near the orifice (the spot model's density problem).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from siloflow.io.trajectory import Frame, frame_times
from siloflow.plot.style import BAND_COLOURS, band_colours, pyplot


def draw_particles(ax, frame: Frame, *, y_range=(-2.0, 2.0), view: str = "slice", colours=None,
                   on_top=None) -> int:
    """Draw the frame's particles as true-size disks coloured by band; returns how many.

    3D frames are shown as the slice ``y_range[0] < y < y_range[1]`` seen along y
    (``view="slice"``), or every particle seen from the front, the front-most on top
    (``view="projection"``). ``colours`` (one per particle) replaces the band colours;
    ``on_top`` (one value per particle) draws the largest last.
    """
    from matplotlib.collections import EllipseCollection

    ok = frame.present
    pos = frame.positions
    if frame.dimension == 3 and view == "slice":
        ok &= (pos[:, 1] > y_range[0]) & (pos[:, 1] < y_range[1])
    rows = np.flatnonzero(ok)
    if frame.dimension == 3 and view == "projection":
        rows = rows[np.argsort(pos[rows, 1], kind="stable")]   # front (+y) drawn last
    if on_top is not None:
        rows = rows[np.argsort(np.asarray(on_top)[rows], kind="stable")]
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
    plt = pyplot()
    n = len(trajectory)
    indices = [0, n // 2, n - 1] if times is None else [int(np.argmin(np.abs(frame_times(trajectory) - t))) for t in times]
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
    handles = [Patch(color=BAND_COLOURS[b % len(BAND_COLOURS)], label=f"band {b}") for b in bands[:8]]
    fig.legend(handles=handles, loc="lower center", ncol=min(4, len(handles)), fontsize=7, frameon=False,
               title="initial height band (0 = bottom)", title_fontsize=7)
    fig.tight_layout(rect=(0, 0.1, 1, 0.95))
    fig.savefig(path, dpi=150)
    plt.close(fig)
    return Path(path)


def snapshots_figure(panels, path, *, title: str = "", view: str = "slice") -> Path:
    """Fig. 2-9: runs side by side at one time. ``panels`` = [(label, Frame)]."""
    plt = pyplot()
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
    handles = [Patch(color=BAND_COLOURS[b % len(BAND_COLOURS)], label=f"band {b}") for b in sorted(bands)[:8]]
    fig.legend(handles=handles, loc="lower center", ncol=min(4, len(handles)), fontsize=7, frameon=False,
               title="initial height band (0 = bottom)", title_fontsize=7)
    fig.suptitle(title or "Models side by side", fontsize=10)
    fig.tight_layout(rect=(0, 0.13, 1, 0.93))   # room for the legend below and the suptitle above two-line titles
    fig.savefig(path, dpi=150)
    plt.close(fig)
    return Path(path)


def overlap_closeups_figure(trajectory, path, *, times=None, region=None, threshold: float = 0.1,
                            title: str = "", y_range=(-0.5, 0.5)) -> Path:
    """Fig. 2-10: close-ups near the orifice at several times, particles coloured by their
    largest overlap with a neighbour (grey: none beyond ``threshold``), the overlapping ones on
    top; a 3D run's slice one diameter thick (a thicker one piled grey disks over them)."""
    from matplotlib.cm import ScalarMappable
    from matplotlib.colors import Normalize

    from siloflow.analysis.packing import particle_overlaps

    plt = pyplot()
    n = len(trajectory)
    if times is None:
        indices = sorted(set(np.linspace(0, n - 1, min(4, n)).round().astype(int).tolist()))
    else:
        all_t = frame_times(trajectory)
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
        draw_particles(ax, frame, y_range=y_range, colours=colours, on_top=overlap)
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
