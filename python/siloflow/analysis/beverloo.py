"""Beverloo's law (docs/physics.md §7.2), and its fit to discharge rates against orifice width.

``W = C rho_b sqrt(g) (D_o - k d)^(5/2)`` for a circular orifice of diameter D_o; a slit gives
``(W_s - k d)^(3/2)`` per unit length (3D: times the slit's length, the container depth; 2D:
the rate is already per unit length). Beverloo's values (docs/physics.md §7.2): C ≈ 0.58, k ≈ 1.5. In simulation units
(d, tau, particle mass m) ``rho_b`` is the number of particles per d^3 (2D: per d^2).

    >>> import numpy as np
    >>> D = np.array([4.0, 5.0, 6.0, 7.0])
    >>> W = beverloo_rate(D, C=0.58, k=1.5, rho_b=1.1, exponent=2.5)
    >>> fit = fit_beverloo(D, W, 0.01 * W, exponent=2.5, rho_b=1.1)
    >>> round(fit.C, 3), round(fit.k, 3)
    (0.58, 1.5)
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np

from siloflow.errors import InputError

BEVERLOO_C, BEVERLOO_K = 0.58, 1.5


def beverloo_exponent(shape: str) -> float:
    return 2.5 if shape == "circle" else 1.5


def beverloo_rate(width, *, C: float, k: float, rho_b: float, exponent: float, g: float = 1.0,
                  length: float = 1.0):
    """Particles per tau through an orifice of ``width`` (d); zero below ``k`` d."""
    gap = np.clip(np.asarray(width, dtype=np.float64) - k, 0.0, None)
    return C * rho_b * math.sqrt(g) * length * gap ** exponent


@dataclass
class BeverlooFit:
    C: float
    C_err: float
    k: float
    k_err: float
    chi2_per_dof: float | None   # None without errors on the rates (then the errors are the scatter's)
    points: int
    exponent: float
    rho_b: float
    g: float
    length: float

    def rate(self, width):
        return beverloo_rate(width, C=self.C, k=self.k, rho_b=self.rho_b, exponent=self.exponent,
                             g=self.g, length=self.length)

    def as_dict(self) -> dict:
        return asdict(self)


def fit_beverloo(widths, rates, errors=None, *, exponent: float, rho_b: float, g: float = 1.0,
                 length: float = 1.0) -> BeverlooFit:
    """Least-squares C and k (weighted by ``errors`` where every rate has one). Where the scatter
    exceeds the errors (chi^2 per degree of freedom above 1) the parameter errors are scaled up
    by its square root, so they are never smaller than the points' scatter says."""
    from scipy.optimize import curve_fit

    D = np.asarray(widths, dtype=np.float64)
    W = np.asarray(rates, dtype=np.float64)
    keep = np.isfinite(D) & np.isfinite(W)
    D, W = D[keep], W[keep]
    sigma = None
    if errors is not None:
        e = np.asarray(errors, dtype=np.float64)[keep]
        if np.all(np.isfinite(e) & (e > 0)):
            sigma = e
    if len(np.unique(D)) < 3:
        raise InputError(f"Beverloo fit: needs discharge rates at three orifice widths at least (got {len(np.unique(D))})")
    if np.any(W <= 0):
        raise InputError("Beverloo fit: an orifice with no discharge (jammed?) cannot be fitted; "
                         f"widths {', '.join(f'{d:g}' for d in D[W <= 0])} drained nothing")
    scale = rho_b * math.sqrt(g) * length
    # start from the straight line W^(1/p) = (C scale)^(1/p) (D - k)
    slope, icpt = np.polyfit(D, W ** (1.0 / exponent), 1)
    if not slope > 0:      # (curve_fit then ran to C ~ 1e-16, k ~ -7e10 and called it a fit)
        raise InputError("Beverloo fit: the discharge does not grow with the orifice width "
                         f"(rates {', '.join(f'{w:.4g}' for w in W)} at widths {', '.join(f'{d:g}' for d in D)}); "
                         "Beverloo's law has nothing to fit")
    k0 = min(-icpt / slope if slope > 0 else 0.0, D.min() - 0.1)
    C0 = max(slope, 1e-9) ** exponent / scale

    def model(x, C, k):
        return C * scale * np.clip(x - k, 1e-12, None) ** exponent

    (C, k), cov = curve_fit(model, D, W, p0=(C0, k0), sigma=sigma, absolute_sigma=sigma is not None,
                            bounds=([0.0, -np.inf], [np.inf, D.min() - 1e-6]), maxfev=20000)
    dof = len(D) - 2
    chi2 = None
    if sigma is not None and dof > 0:
        chi2 = float(np.sum(((W - model(D, C, k)) / sigma) ** 2) / dof)
        cov = cov * max(chi2, 1.0)
    err = np.sqrt(np.clip(np.diag(cov), 0.0, None))
    if not (np.all(np.isfinite(err)) and C > 0 and k < D.min() - 1e-3):
        raise InputError(f"Beverloo fit: did not converge (C = {C:.3g} ± {err[0]:.2g}, k = {k:.3g} ± {err[1]:.2g} d, "
                         "k at its bound below the smallest width): the rates do not follow the law")
    return BeverlooFit(C=float(C), C_err=float(err[0]), k=float(k), k_err=float(err[1]), chi2_per_dof=chi2,
                       points=int(len(D)), exponent=exponent, rho_b=rho_b, g=g, length=length)
