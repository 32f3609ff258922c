"""One figure style: headless matplotlib, error bars where the error is known, a legend and
grid on every panel, saved at 150 dpi. Every figure module draws through these.

    >>> import numpy as np, tempfile, pathlib
    >>> plt = pyplot()
    >>> fig, ax = plt.subplots()
    >>> _ = errorbar(ax, [0, 1, 2], [1.0, np.nan, 2.0], [0.1, 0.1, np.nan], fmt="o", label="data")
    >>> finish(fig, ax, pathlib.Path(tempfile.mkdtemp()) / "f.png").suffix
    '.png'
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

# Two alternating colours per band, as in the chapter's layered pictures, darkening with height
# so bands stay distinguishable.
BAND_COLOURS = ["#1f5fa8", "#f2b134", "#3a8f4a", "#d1495b", "#6b4c9a", "#e07b39", "#2a9d8f", "#8d6e63"]


def pyplot():
    """matplotlib.pyplot on the Agg backend (no display needed), imported on first use."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    return plt


def band_colours(species: np.ndarray) -> list[str]:
    return [BAND_COLOURS[s % len(BAND_COLOURS)] for s in species]


def save(fig, path) -> Path:
    plt = pyplot()
    fig.tight_layout()
    fig.savefig(path, dpi=150)
    plt.close(fig)
    return Path(path)


def finish(fig, axes, path, title: str = "", legend_size: int = 7) -> Path:
    """Legend and grid on every panel, the figure's title, and save."""
    for ax in np.ravel(axes):
        ax.legend(fontsize=legend_size)
        ax.grid(alpha=0.3)
    if title:
        fig.suptitle(title, fontsize=10)
    return save(fig, path)


def errorbar(ax, x, y, err, **kw):
    """Error bars where the error is known, plain markers elsewhere."""
    y = np.asarray(y, dtype=float)
    err = np.where(np.isfinite(err), err, 0.0) if err is not None else None
    ok = np.isfinite(y)
    return ax.errorbar(np.asarray(x)[ok], y[ok], yerr=None if err is None else err[ok], **kw)
