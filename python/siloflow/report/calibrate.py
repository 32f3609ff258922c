"""Calibration of the void and spot models to a reference run (docs/calibration.md §6): the fitting functions.

The reference is usually a 3D DEM run. The calibrated void run is 2D on the reference's (x, z)
geometry; the spot run is 3D on the reference's own geometry for a 3D reference (or 2D, like
the void run, on request). Three numbers carry over:

* **Discharge → injection rate.** The 2D models must move their particles as fast as the
  reference does, so what is matched is the *bulk* flux, not the particle count: a 3D silo of
  depth ``D`` and particle number density ``n_3 = phi_3 / (pi/6)`` that discharges ``Q_3``
  particles per tau moves ``Q_3 / (n_3 D)`` d² of bulk per tau per d of depth; a 2D packing of
  number density ``n_2 = phi_2 / (pi/4)`` (particles per d²) moves the same bulk with
  ``Q_2 = Q_3 / D * n_2 / n_3`` particles per tau — the particles of a layer one diameter deep,
  at the 2D packing's density (:func:`discharge_2d`). The mean velocity field is then the same.
  The void model drains one particle per void, so ``void.injection_rate = Q_2`` with
  ``n_2 = 1/h`` of the triangular lattice; a 2D spot run takes ``spot.discharge = Q_2`` with
  ``n_2`` of its own start packing, a 3D one the reference's discharge itself.
* **Velocity-profile width → b_s (and b).** Above the orifice the downward-velocity profile is
  a Gaussian whose variance grows as ``2 b z`` (plus a constant from the orifice's width);
  :func:`fit_profile_width` fits ``var = 2 b z + c`` over several heights, weighted by the
  block errors. The spot model takes ``b_s = b``. The void model cannot: its ``b`` is fixed by
  the lattice at ``d_x² / (2 h) = 0.144 d``; the mismatch is reported.
* **Particle diffusion → w.** The spot model's particles diffuse with ``b_p = kappa w b_s``
  (docs/physics.md §3), kappa from :func:`siloflow.theory.spot_kappa` for the run's rule (midpoint:
  below 1; start: 1), so ``w = b_p / (kappa b_s)`` (:func:`w_from_diffusion`).

Every fitted value comes with a standard error, propagated to first order.

    >>> round(fit_profile_width([5, 10, 15], [11.0, 21.0, 31.0]).value, 6)
    1.0
    >>> round(discharge_2d(100.0, 3, depth=5.0, phi_ref=0.58, phi_model=0.8).value, 2)
    18.39
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np

from siloflow.errors import InputError
from siloflow.theory import particle_volume


class CalibrationError(InputError, ValueError):
    """A reference the calibration cannot use (exit 2 on the command line, and a ValueError):
    the message says what it lacks."""


@dataclass
class Value:
    """A number with its standard error and unit (error NaN when unknown)."""

    value: float
    error: float = float("nan")
    unit: str = ""
    why: str = ""          # why the value is missing (NaN), where that is known

    def __post_init__(self):
        # as_dict writes a missing number as None (JSON has no NaN): read back, it is NaN again
        self.value = float("nan") if self.value is None else self.value
        self.error = float("nan") if self.error is None else self.error

    def as_dict(self) -> dict:
        f = lambda v: float(v) if v is not None and math.isfinite(v) else None  # noqa: E731
        out = {"value": f(self.value), "error": f(self.error), "unit": self.unit}
        if self.why and out["value"] is None:
            out["why"] = self.why
        return out

    def text(self, fmt: str = ".3g") -> str:
        if not math.isfinite(self.value):
            return "n/a"
        if math.isfinite(self.error):
            return f"{self.value:{fmt}} ± {self.error:.2g}"
        return f"{self.value:{fmt}}"


def number_density(phi: float, dimension: int) -> float:
    """Particles per d³ (3D) or per d² (2D) at packing fraction ``phi``."""
    return phi / particle_volume(dimension)


def fit_profile_width(heights, variance, variance_err=None, block_variance=None) -> Value:
    """``b`` of ``var(z) = 2 b z + c``, the growth of the velocity profile's variance with
    height, by weighted least squares (weights 1/err²; unweighted where the errors are not all
    finite and positive). The error is the fit's, scaled by sqrt(chi²/dof) when that exceeds 1,
    or, with ``block_variance`` (blocks x heights: each time block's variances, as
    :class:`~siloflow.analysis.VelocityProfile` keeps them), the standard error of the same fit
    made block by block, where that is larger: the heights' variances share their flow's
    fluctuations, which the fit, taking them as independent, leaves out (one run's fit error
    was 0.6 of the spread of b between seeds). Needs at least two heights with a finite
    variance (three for an error)."""
    z = np.asarray(heights, dtype=np.float64)
    v = np.asarray(variance, dtype=np.float64)
    e = None if variance_err is None else np.asarray(variance_err, dtype=np.float64)
    ok = np.isfinite(z) & np.isfinite(v)
    if e is not None:
        ok &= np.isfinite(e)
    z, v = z[ok], v[ok]
    if len(np.unique(z)) < 2:     # (one height, however often: no slope; the inverse below was singular)
        raise CalibrationError("profile width: needs at least two different heights with a measured variance")
    if e is not None and np.all(e[ok] > 0):
        w = 1.0 / e[ok] ** 2
    else:
        w = np.ones_like(z)
    A = np.column_stack([2.0 * z, np.ones_like(z)])
    Aw = A * w[:, None]
    cov = np.linalg.inv(A.T @ Aw)
    beta = cov @ (Aw.T @ v)
    dof = len(z) - 2
    if dof > 0:
        chi2 = float(np.sum(w * (v - A @ beta) ** 2))
        scale = max(1.0, chi2 / dof) if e is not None and np.all(e[ok] > 0) else chi2 / dof
        err = math.sqrt(cov[0, 0] * scale)
    else:
        err = float("nan")
    if block_variance is not None:
        per_block = []
        for bv in np.asarray(block_variance, dtype=np.float64)[:, ok]:
            good = np.isfinite(bv)
            if len(np.unique(z[good])) >= 2:
                Ab, wb = A[good], w[good]
                per_block.append(np.linalg.solve(Ab.T @ (Ab * wb[:, None]), (Ab * wb[:, None]).T @ bv[good])[0])
        if len(per_block) >= 2:
            err = max(err, float(np.std(per_block, ddof=1) / math.sqrt(len(per_block))))
    return Value(float(beta[0]), err, "d")


def discharge_2d(q_ref: float, ref_dimension: int, *, depth: float | None, phi_ref: float,
                 phi_model: float, q_ref_err: float = float("nan")) -> Value:
    """The 2D discharge (particles per tau) that moves the same bulk as the reference's
    ``q_ref``: ``Q_2 = Q_ref / depth * n_2 / n_3`` for a 3D reference of the given depth
    (number densities from the packing fractions), ``Q_ref n_2 / n_ref`` for a 2D one."""
    n_model = number_density(phi_model, 2)
    n_ref = number_density(phi_ref, ref_dimension)
    if ref_dimension == 3:
        if not depth or depth <= 0:
            raise CalibrationError("discharge_2d: a 3D reference needs its depth")
        factor = n_model / (n_ref * depth)
    else:
        factor = n_model / n_ref
    return Value(q_ref * factor, q_ref_err * factor, "particles/tau")


def w_from_diffusion(b_p: Value, b_s: Value, kappa: Value) -> Value:
    """``w = b_p / (kappa b_s)``, with the relative errors of the three added in quadrature."""
    w = b_p.value / (kappa.value * b_s.value)
    rel = [x.error / x.value for x in (b_p, b_s, kappa) if math.isfinite(x.error) and x.value]
    return Value(w, abs(w) * math.sqrt(sum(r * r for r in rel)) if rel else float("nan"), "")


@dataclass
class Calibration:
    """What a reference run sets in the void and spot models, with uncertainties."""

    discharge_ref: Value          # the reference's, particles/tau (its own dimension)
    phi_ref: float                # its packing fraction
    void_rate: Value              # voids per tau = particles per tau of the void run
    spot_discharge: Value         # spot.discharge of the spot run
    b_ref: Value                  # fitted width growth of the reference's profiles
    b_s: Value                    # = b_ref
    b_void: float                 # the lattice's, fixed
    b_p_ref: Value                # the reference's particle diffusion length
    kappa: Value                  # spot_kappa for the spot run's rule, b_s and dimension
    w: Value                      # b_p / (kappa b_s)
    notes: list
    spot_dimension: int = 2       # 3: the spot run is 3D on the reference's geometry (no mapping)

    @property
    def b_mismatch(self) -> float:
        """The void model's b over the reference's (1 would be calibrated)."""
        return self.b_void / self.b_ref.value if self.b_ref.value else float("nan")

    def as_dict(self) -> dict:
        out = {}
        for k, v in asdict(self).items():
            out[k] = getattr(self, k).as_dict() if isinstance(getattr(self, k), Value) else v
        out["b_mismatch"] = self.b_mismatch
        return out


#: Smallest b_s accepted from a fit (d): below it the spot walk is narrower than a particle.
MIN_B_S = 0.05


def calibrate(*, discharge: Value, reference_dimension: int, depth: float | None, phi_ref: float,
              phi_void: float, phi_spot: float, heights, variance, variance_err, b_p: Value,
              spot_radius: float, spot_dz: float, spot_rule: str = "midpoint",
              kappa_spots: int = 100_000, spot_dimension: int = 2, block_variance=None,
              b_p_why: str = "") -> Calibration:
    """docs/calibration.md §6 from a reference's measurements: the void rate from its ``discharge``
    (:func:`discharge_2d`: the void run is 2D), the spot discharge the same way for a 2D spot
    run and the reference's own for a 3D one (``spot_dimension = 3``, which needs a 3D
    reference), ``b_s`` from its profile variances at ``heights`` (:func:`fit_profile_width`),
    and ``w`` from its particle diffusion ``b_p`` with kappa of the spot model in
    ``spot_dimension`` for ``spot_rule``. A fitted b_s or w outside what the spot model accepts
    is clipped and the clipping recorded in ``notes``; ``b_p_why``: why b_p was not measured, for
    the message where it is not positive."""
    from siloflow.theory import lattice_b, spot_kappa

    notes = []
    void_rate = discharge_2d(discharge.value, reference_dimension, depth=depth, phi_ref=phi_ref,
                             phi_model=phi_void, q_ref_err=discharge.error)
    if spot_dimension == 3:
        if reference_dimension != 3:
            raise CalibrationError("calibration: a 3D spot run needs a 3D reference")
        spot_q = Value(discharge.value, discharge.error, "particles/tau")   # same silo: no mapping
    else:
        spot_q = discharge_2d(discharge.value, reference_dimension, depth=depth, phi_ref=phi_ref,
                              phi_model=phi_spot, q_ref_err=discharge.error)
    b_ref = fit_profile_width(heights, variance, variance_err, block_variance)
    b_s = Value(b_ref.value, b_ref.error, "d")
    if not b_s.value > MIN_B_S:
        notes.append(f"fitted b = {b_ref.text()} d is below {MIN_B_S} d; the spot run uses b_s = {MIN_B_S} d")
        b_s = Value(MIN_B_S, b_ref.error, "d")
    if spot_rule == "start":
        kappa = Value(1.0, 0.0, "")
    else:
        k, ke = spot_kappa(spot_radius, b_s.value, spot_dz, spot_dimension, spot_rule, n_spots=kappa_spots)
        kappa = Value(k, ke, "")
    if not (math.isfinite(b_p.value) and b_p.value > 0):
        raise CalibrationError(f"calibration: the reference's particle diffusion b_p = {b_p.value} is not positive"
                               f"{' (' + b_p_why + ')' if b_p_why else ''}; w cannot be set: give a reference run "
                               "that drains longer")
    w = w_from_diffusion(b_p, b_s, kappa)
    if w.value >= 0.5:
        notes.append(f"w = {w.text()} from b_p is implausibly large; the spot run uses w = 0.5")
        w = Value(0.5, w.error, "")
    return Calibration(discharge, phi_ref, void_rate, spot_q, b_ref, b_s, lattice_b(), b_p, kappa, w, notes,
                       spot_dimension)
