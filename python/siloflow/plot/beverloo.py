"""Discharge rate against orifice width, with Beverloo's law fitted and with Beverloo's own C 0.58, k 1.5."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from siloflow.analysis.beverloo import BEVERLOO_C, BEVERLOO_K, BeverlooFit, beverloo_rate
from siloflow.plot.style import errorbar, finish, pyplot


def beverloo_figure(widths, rates, errors, fit: BeverlooFit, path, title: str = "") -> Path:
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(5.5, 4.0))
    errorbar(ax, widths, rates, errors, fmt="o", color="#1f5fa8", capsize=3, label="sweep")
    x = np.linspace(min(fit.k, BEVERLOO_K), float(np.nanmax(widths)) * 1.05, 200)
    ax.plot(x, fit.rate(x), color="#d1495b",
            label=f"fit: C = {fit.C:.3g} ± {fit.C_err:.2g}, k = {fit.k:.3g} ± {fit.k_err:.2g}")
    ax.plot(x, beverloo_rate(x, C=BEVERLOO_C, k=BEVERLOO_K, rho_b=fit.rho_b, exponent=fit.exponent, g=fit.g,
                             length=fit.length), "--", color="0.4", label=f"C = {BEVERLOO_C}, k = {BEVERLOO_K} (Beverloo 1961)")
    ax.set_xlabel("orifice width (d)")
    ax.set_ylabel("discharge rate (particles/tau)")
    return finish(fig, ax, path, title=title or f"Beverloo's law, exponent {fit.exponent:g}")
