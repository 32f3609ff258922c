"""Particle diffusion against distance dropped through an observation window (docs/measurements.md §5.4).

Each particle is followed from the frame it is first seen inside the window (its entry position
``(x0, z0)`` at time ``t0``) until it drops below the window's floor, while its height stays in
the window's (sideways it may wander out: see :class:`~siloflow.analysis.window.Tracks`).
Every later frame gives a sample: distance dropped ``dh = z0 - z``, time ``dt = t - t0`` and
lateral displacement ``dx = x - x0``. Samples are binned in ``dh`` (and, for the collapse
check, in ``dt``), and in each bin the spread of ``dx`` is measured *with the mean flow
removed*. By default (``detrend="auto"``: ``"linear"`` for a void run's trajectory, else ``"flow"``,
:func:`default_detrend`) the lateral drift per distance dropped (the
streamlines' slope), odd in the lateral coordinate about the silo's axis (:func:`flow_terms`), is
fitted by least squares on every followed particle's one-interval steps, pooled over the run,
and integrated over each particle's own drops along its own path: ``dx - path . beta`` is the
displacement the mean flow does not explain, whose mean square grows as ``2 b_p dh``. Two older choices come out low in a converging flow
(spot model, docs/calibration.md §6; tests/test_analysis_diffusion.py): a drift taken from the
entry position misses that the flow also squeezes each particle's spread (about the streamline
it grows as ``2 b_p z ln(z0/z)``, not ``2 b_p dh``), and a fit per bin (``"linear"``:
``dx ~ a + b x0 + c z0 + e x0 z0``) also takes out the moves that neighbours share (in the spot
model particles within a spot's reach move together; in a window two spots wide that is a
quarter of the variance). ``"mean"`` subtracts only the bin's mean; ``"none"`` is the raw
``<dx^2>`` of the definition. With ``"flow"``, ``b_p_step`` is also the diffusion length of the
one-interval steps themselves (``sum (dx - s dh)^2 / (2 sum dh)``, s the fitted slope; it counts a DEM particle's
rattling in its cage, which the curve's long drops do not).

From the variance curve ``<dx^2>(dh)``:

    b_p = <dx^2> / (2 dh)        Pe = 2 d dh / <dx^2> = d / b_p

fitted over the bins as the sample-weighted mean of ``<dx^2>/(2 dh)`` (least squares through the
origin with errors growing like dh); ``D_t`` is the same fit against time. Error bars: blocks of
tracks that entered in consecutive stretches of frames (no track is split between blocks).
:func:`collapse` compares runs at different discharge rates: if diffusion is set by distance
dropped, their ``b_p`` agree and their ``D_t`` scale with the flow rate.

    >>> dif = Diffusion(window=(110.0, 190.0), x_range=(-8.5, 8.5)).compute(traj)  # doctest: +SKIP
    >>> dif.b_p, dif.b_p_err, dif.Pe, dif.Pe_err                                      # doctest: +SKIP
    >>> dif.dh, dif.variance, dif.variance_err     # the curve, d and d^2             # doctest: +SKIP

Public API: ``Diffusion(window=(z_lo, z_hi) | Window, *, x_range=None, y_range=None,
component=0, detrend="auto", bins=20, max_lag=200, min_samples=20, blocks=10, start=-inf,
stop=inf)``; after ``compute``: ``dh`` (mean drop per bin, d), ``variance``, ``variance_err``
(d^2), ``mean_dx``, ``samples`` (per bin), ``b_p``, ``b_p_err`` (d), ``b_p_why`` (why b_p is NaN,
else empty), ``Pe``, ``Pe_err``,
``lag`` (mean time per lag bin, tau), ``time_variance``, ``time_variance_err``, ``D_t``,
``D_t_err`` (d^2/tau), ``tracks`` (tracks started), ``n_samples``; with ``"flow"``, ``beta`` (the
drift terms' coefficients, per d dropped) and ``b_p_step`` (d). ``collapse(runs)``.
"""

from __future__ import annotations

from typing import Sequence

import numpy as np

from siloflow.analysis.base import FrameAnalysis
from siloflow.analysis.blocking import KeyedBlocks, add_keyed, block_error
from siloflow.analysis.checks import ParameterError, Params, horizontal
from siloflow.analysis.window import Tracks, Window

_DETRENDS = {"none": 0, "mean": 1, "linear": 4, "flow": 5}
#: Terms of the "flow" detrend's lateral drift per distance dropped (the streamlines' slope
#: dx/dh), odd in the lateral coordinate about the silo's axis (the drift of a symmetric silo):
#: c (1, z, z^2) and c^3, c and z scaled. Per distance dropped, not per time: the streamlines
#: keep their shape while the flow speeds up (a DEM run's first tau) or varies across the silo.
_FLOW_TERMS = 4
#: The time curve's lag unit is the median of the first LAG_FRAMES frame intervals (the
#: time-curve samples of those frames wait for it): one odd interval, such as a shorter first
#: one, does not set it. A sample joins lag bin k when its time since entry is within
#: LAG_TOLERANCE units of k units; others (a run's shorter last interval, frames off the grid)
#: join none, so that each bin keeps one time.
LAG_FRAMES = 16
LAG_TOLERANCE = 0.1


def default_detrend(model: str | None) -> str:
    """The detrend the analysis suite uses for a run of ``model``: ``"flow"``, except for the
    void lattice, whose window b_p "flow" puts at 1.7 times the lattice's b = 0.144 d that the
    tracer theory predicts (docs/physics.md §2.3; the chapter comparison's void run, 50 tau:
    0.247 ± 0.021 d, its one-interval steps 0.138 d) while ``"linear"`` gives b back in a uniform
    flow (0.1434 ± 0.0006 d) and 0.89 b where the flow converges (docs/measurements.md §5.4).
    Why the fitted flow field misses the lattice's drift is not yet understood.

    >>> default_detrend("spot"), default_detrend("void")
    ('flow', 'linear')
    """
    return "linear" if model == "void" else "flow"


def flow_terms(c: np.ndarray, z: np.ndarray) -> np.ndarray:
    """The ``"flow"`` detrend's drift terms at lateral coordinate ``c`` (from the axis) and
    height ``z``, both centred and scaled."""
    return np.column_stack([c, c * z, c * z * z, c ** 3])


def as_window(window, x_range=None, y_range=None, params: Params | None = None) -> Window | None:
    """A :class:`Window` from a ``(z_lo, z_hi)`` pair (with optional x and y ranges) or itself.
    The problems with the ranges go to ``params`` (then None is returned where there are some),
    or are raised."""
    if isinstance(window, Window):
        return window
    p = params if params is not None else Params("Window")
    before = len(p.problems)
    p.span("window", window)
    p.span("x_range", x_range)
    p.span("y_range", y_range, open_ends=True)
    if params is None:
        p.done()
    if len(p.problems) > before:
        return None
    return Window(z=(float(window[0]), float(window[1])),
                  x=None if x_range is None else (float(x_range[0]), float(x_range[1])),
                  y=None if y_range is None else (float(y_range[0]), float(y_range[1])))


class _Moments:
    """Per-bin sums of v v^T for v = [phi (p terms), dx, dh, dt]: enough to fit the drift
    ``dx ~ phi . beta`` and keep the residual variance, in bounded memory."""

    def __init__(self, n_bins: int, p: int, blocks: int):
        self.n_bins, self.p = n_bins, p
        self.q = self.width(p)
        self.blocks = KeyedBlocks(blocks)

    @staticmethod
    def width(p: int) -> int:
        """The length of v for ``p`` drift terms."""
        return p + 3 if p else 4

    def vectors(self, phi: np.ndarray, dx, dh, dt) -> np.ndarray:
        one = np.ones((len(dx), 1))
        cols = [phi] if self.p else [one]
        return np.column_stack(cols + [dx, dh, dt])

    def add(self, bins: np.ndarray, v: np.ndarray, keys: np.ndarray) -> None:
        """Add samples ``v`` (rows) to their ``bins``, in the block chunk of their track's
        ``keys`` (entry frame), so that blocks hold whole tracks."""
        add_keyed(self.blocks, keys, bins, self.n_bins, (v[:, :, None] * v[:, None, :]).reshape(len(v), self.q * self.q),
                  item=(self.q, self.q), count=lambda s: s[:, 0])

    def curves(self, sums: np.ndarray, beta: np.ndarray | None = None) -> dict:
        """Per bin: samples, mean dh, mean dt, mean dx, and the (detrended) dx variance: with
        ``beta``, the mean square of ``dx - phi . beta`` (the drift known, not fitted per bin);
        else the residual variance of the bin's own least-squares fit."""
        p, q = self.p, self.q
        n = sums[..., 0, 0]
        ix, ih, it = q - 3, q - 2, q - 1
        with np.errstate(invalid="ignore", divide="ignore"):
            mean_dh = sums[..., 0, ih] / n
            mean_dt = sums[..., 0, it] / n
            mean_dx = sums[..., 0, ix] / n
            if p == 0:
                var = sums[..., ix, ix] / n
            elif beta is not None:
                a, b = sums[..., :p, :p], sums[..., :p, ix]
                var = (sums[..., ix, ix] - 2.0 * np.einsum("...i,i->...", b, beta)
                       + np.einsum("i,...ij,j->...", beta, a, beta)) / n
            else:
                flat = sums.reshape((-1, q, q))
                var = np.full(len(flat), np.nan)
                use = flat[:, 0, 0] > p
                s = flat[use]
                a, b = s[:, :p, :p], s[:, :p, ix]
                scale = np.sqrt(np.maximum(np.diagonal(a, axis1=1, axis2=2), 1e-300))
                an = a / (scale[:, :, None] * scale[:, None, :])
                bn = b / scale
                beta = np.einsum("kij,kj->ki", np.linalg.pinv(an, rcond=1e-10), bn)
                rank = np.linalg.matrix_rank(an, tol=1e-10 * np.maximum(1.0, np.abs(an).max(axis=(1, 2))))
                rss = s[:, ix, ix] - np.einsum("ki,ki->k", bn, beta)
                var[use] = np.maximum(rss, 0.0) / (s[:, 0, 0] - rank)
                var = var.reshape(n.shape)
        return {"n": n, "dh": mean_dh, "dt": mean_dt, "dx": mean_dx, "var": var}


def _slope(var: np.ndarray, x: np.ndarray, n: np.ndarray, use: np.ndarray) -> float:
    """``<var / (2 x)>`` weighted by samples over the bins ``use`` (where x > 0)."""
    ok = use & (n > 0) & (x > 0) & np.isfinite(var)
    if not ok.any():
        return np.nan
    return float(np.sum(n[ok] * var[ok] / (2.0 * x[ok])) / np.sum(n[ok]))


def _scalar_error(estimates) -> float:
    """Block error of a scalar from its per-block estimates, ignoring blocks without one."""
    e = np.asarray(estimates, dtype=np.float64)
    e = e[np.isfinite(e)]
    return float(block_error(e[:, None])[0]) if len(e) >= 2 else np.nan


class Diffusion(FrameAnalysis):
    """Lateral diffusion of particles dropping through a window.

    Args:
        window: ``(z_lo, z_hi)`` in d, or a :class:`Window`.
        x_range, y_range: horizontal extent of the window (with a ``(z_lo, z_hi)`` window);
            None spans the container.
        component: the lateral axis measured (0 = x; 1 = y in 3D).
        detrend: ``"flow"``, ``"linear"``, ``"mean"`` or ``"none"``; see the module
            docstring. ``"auto"`` (default): :func:`default_detrend` of the model that wrote the
            trajectory (an H5MD run's ``model``; ``"flow"`` where it is not known, e.g. dumps),
            chosen when computing; ``detrend`` then says which.
        bins: number of bins of distance dropped over the window's height.
        max_lag: longest time since entry kept for the time curve, in frame intervals (the
            median of the first ``LAG_FRAMES``: frames need not be evenly spaced).
        min_samples: bins with fewer samples are left out of the b_p and D_t fits (and of b_p's,
            bins whose mean drop is under a quarter of their width: a bed at rest has no b_p).
        blocks: consecutive blocks of frames for the error bars.
        start, stop: only frames with ``start <= time <= stop``.
    """

    label = "diffusion"

    def __init__(self, window, *, x_range=None, y_range=None, component: int = 0,
                 detrend: str = "auto", bins: int = 20, max_lag: int = 200,
                 min_samples: int = 20, blocks: int = 10, start: float = -np.inf,
                 stop: float = np.inf):
        p = Params(type(self).__name__)
        self.window = as_window(window, x_range, y_range, p)
        component = p.lateral_axis("component", component)
        p.choice("detrend", detrend, sorted([*_DETRENDS, "auto"]))
        bins = p.count("bins", bins)
        max_lag = p.count("max_lag", max_lag)
        min_samples = p.count("min_samples", min_samples, 0)
        blocks = p.blocks(blocks)
        if not p.problems:           # moment matrices by drop bin and by lag, each block chunk
            q = _Moments.width(max(_DETRENDS.values()) if detrend == "auto" else _DETRENDS[detrend])
            p.sums(KeyedBlocks.nbytes(blocks, bins + max_lag + 1, q * q),
                   f"bins = {bins}, max_lag = {max_lag} and blocks = {blocks}")
        super().__init__(start=start, stop=stop, params=p)
        p.done()
        self.component, self.detrend, self.n_bins = int(component), detrend, int(bins)
        self._detrend_setting = detrend
        self.max_lag, self.min_samples, self.blocks = int(max_lag), int(min_samples), blocks
        self.edges = np.linspace(0.0, self.window.height, self.n_bins + 1)

    def _bind(self, trajectory):
        if self._detrend_setting == "auto":   # void runs: "linear" (default_detrend's why)
            self.detrend = default_detrend(getattr(trajectory, "model", None))

    def _reset(self):
        p = _DETRENDS[self.detrend]
        self._tracks = Tracks(self.window)
        self._by_dh = _Moments(self.n_bins, p, self.blocks)
        self._by_dt = _Moments(self.max_lag, p, self.blocks)
        self._times = []            # frame times until the lag unit is set
        self._lag_unit = None
        self._pending = []          # time-curve samples (dt, v, key) waiting for it
        self.tracks = 0
        self.n_samples = 0
        self._xc = None
        # "flow": one-interval steps [terms * dt, dx, dh] for the velocity fit, and each
        # track's terms summed along its own path
        self._steps = _Moments(1, _FLOW_TERMS + 1, self.blocks)
        self._path = np.zeros((0, _FLOW_TERMS))
        self.beta = None
        self.b_p_step = np.nan

    def _phi(self, x0: np.ndarray, z0: np.ndarray) -> np.ndarray | None:
        """Drift terms of the entry position, centred and scaled on the window."""
        if self._by_dh.p == 0:
            return None
        if self.detrend == "flow":
            return None
        x = (x0 - self._xc) / self._xs
        z = (z0 - self._zc) / self._zs
        return np.column_stack([np.ones(len(x)), x, z, x * z])[:, :self._by_dh.p]

    def _follow(self, step, last: np.ndarray, now: np.ndarray, dim: int) -> np.ndarray:
        """The "flow" detrend's bookkeeping for one frame: the followed particles' steps since the
        last frame (for the fit of the drift), and each track's drift terms times its drops,
        summed along its own path (at the start of each step), which ``dx - path . beta`` turns
        into the displacement the mean flow does not explain. Returns ``[1, path]`` of the
        ``stayed``."""
        n = len(self._tracks.inside)
        if len(self._path) < n:
            self._path = np.concatenate([self._path, np.zeros((max(n, 2 * len(self._path)) - len(self._path),
                                                               _FLOW_TERMS))])
        self._path[step.entered] = 0.0
        s = step.stayed
        dx1 = now[:, self.component] - last[:, self.component]
        dh1 = last[:, dim - 1] - now[:, -1]
        terms = flow_terms((last[:, self.component] - self._axis) / self._xs,
                           (last[:, dim - 1] - self._zc) / self._zs) * dh1[:, None]
        self._path[s] += terms
        v = np.column_stack([np.ones(len(s)), terms, dx1, dh1, np.zeros(len(s))])
        self._steps.add(np.zeros(len(s), np.int64), v, self._tracks.key[s])
        return np.column_stack([np.ones(len(s)), self._path[s]])

    def _frame(self, snap):
        if self._xc is None:
            p = Params(type(self).__name__)
            p.add("component", horizontal(self.component, snap.dimension))
            p.done()
            # the drift terms are in the measured component's coordinate (x, or y in 3D)
            w, box, c = self.window, snap.box, self.component
            xr = (w.x if c == 0 else w.y) or (box[c, 0], box[c, 1])
            # an open end (a window unbounded on that side) is the box's wall there
            xr = tuple(float(v) if np.isfinite(v) else float(box[c, k]) for k, v in enumerate(xr))
            self._xc, self._xs = 0.5 * (xr[0] + xr[1]), max(0.5 * (xr[1] - xr[0]), 1e-9)
            self._zc, self._zs = 0.5 * (w.z[0] + w.z[1]), max(0.5 * w.height, 1e-9)
            self._axis = 0.5 * (box[self.component, 0] + box[self.component, 1])
        if self._lag_unit is None:
            self._times.append(snap.time)
        pos = snap.positions
        dim = pos.shape[1]
        before = self._tracks.last.copy()    # where each followed particle was last frame
        step = self._tracks.update(snap.ids, pos, snap.time)
        self.tracks += len(step.entered)
        self.n_samples += 1
        s = step.stayed
        p = pos[step.row_of[s]]
        ref = self._tracks.ref[s]            # entry positions, padded to 3 columns
        x0, z0 = ref[:, self.component], ref[:, dim - 1]
        dh = z0 - p[:, -1]
        dt = snap.time - self._tracks.t0[s]
        dx = p[:, self.component] - ref[:, self.component]
        phi = self._phi(x0, z0)
        if self.detrend == "flow":
            phi = self._follow(step, before[s], p, dim)
        b = np.floor(dh / self.window.height * self.n_bins).astype(np.int64)
        ok = (dh >= 0) & (b < self.n_bins)
        key = self._tracks.key[s]
        self._by_dh.add(b[ok], self._by_dh.vectors(None if phi is None else phi[ok],
                                                    dx[ok], dh[ok], dt[ok]), key[ok])
        later = dt > 0
        v = self._by_dt.vectors(None if phi is None else phi[later], dx[later], dh[later], dt[later])
        if self._lag_unit is None:
            self._pending.append((dt[later], v, key[later]))
            if len(self._times) > LAG_FRAMES:
                self._set_lag_unit()
        else:
            self._add_lags(dt[later], v, key[later])

    def _set_lag_unit(self) -> None:
        """The lag unit from the frame intervals seen (the lower median of the positive ones: an
        interval the frames have), then the time-curve samples that waited for it."""
        steps = np.diff(self._times)
        steps = np.sort(steps[steps > 0])
        self._lag_unit = float(steps[(len(steps) - 1) // 2]) if len(steps) else np.inf
        pending, self._pending, self._times = self._pending, [], []
        for dt, v, key in pending:
            self._add_lags(dt, v, key)

    def _add_lags(self, dt: np.ndarray, v: np.ndarray, key: np.ndarray) -> None:
        """Time-curve samples into the lag bins of the actual times since entry."""
        lags = dt / self._lag_unit
        k = np.rint(lags)
        # a time between the lag bins (a run's shorter last interval) belongs to none
        ok = (k >= 1) & (k <= self.max_lag) & (np.abs(lags - k) < LAG_TOLERANCE)
        self._by_dt.add(k[ok].astype(np.int64) - 1, v[ok], key[ok])

    def _fit_flow(self) -> np.ndarray:
        """The lateral drift per drop of the "flow" detrend, by least squares on every followed
        one-interval step (pooled over the run: a fit per bin of distance dropped would also take
        out the part of the diffusion that neighbours share, the spots' collective moves). Sets
        ``beta`` and ``b_p_step``, the diffusion length of those steps. Returns the coefficients
        for ``[1, path]``."""
        q = _FLOW_TERMS + 4
        self.b_p_step = np.nan
        self.beta = np.zeros(_FLOW_TERMS)
        if self._steps.blocks.sums is None:
            return np.r_[0.0, self.beta]
        tot, _ = self._steps.blocks.total()
        m = tot.reshape(q, q)
        a, b = m[1:q - 3, 1:q - 3], m[1:q - 3, q - 3]
        scale = np.sqrt(np.maximum(np.diag(a), 1e-300))
        self.beta = np.linalg.pinv(a / np.outer(scale, scale), rcond=1e-10) @ (b / scale) / scale
        rss = m[q - 3, q - 3] - 2.0 * b @ self.beta + self.beta @ a @ self.beta
        if m[q - 2, 0] > 0:
            self.b_p_step = float(rss / (2.0 * m[q - 2, 0]))
        return np.r_[0.0, self.beta]

    def _finish(self):
        if self.n_samples == 0:
            raise ValueError("diffusion: no frame in the time window")
        if self._lag_unit is None:          # fewer than LAG_FRAMES intervals: all of them
            self._set_lag_unit()
        self._by_dt.add(np.zeros(0, np.int64), np.zeros((0, self._by_dt.q)), np.zeros(0, np.int64))
        beta = self._fit_flow() if self.detrend == "flow" else None
        tot, _ = self._by_dh.blocks.total()
        c = self._by_dh.curves(tot, beta)
        self.samples, self.dh, self.variance, self.mean_dx = c["n"], c["dh"], c["var"], c["dx"]
        # b_p is variance over drop: a bin whose particles dropped on average less than a quarter
        # of its width measures no drop (a bed at rest, whose particles drop ~0.001 d, gave a b_p
        # and a Pe of 4e4 from its first bin); a flowing bed's first bin has about half
        use = (self.samples >= self.min_samples) & (self.dh >= 0.25 * self.window.height / self.n_bins)
        self.b_p = _slope(self.variance, self.dh, self.samples, use)
        self.b_p_why = "" if np.isfinite(self.b_p) else (
            f"no bin of distance dropped holds {self.min_samples} samples that dropped at least a quarter of a bin "
            f"({0.25 * self.window.height / self.n_bins:.3g} d) through the window (z {self.window.z[0]:g}–"
            f"{self.window.z[1]:g} d): the particles did not flow through it long enough")
        grouped, _ = self._by_dh.blocks.grouped()
        cb = self._by_dh.curves(grouped, beta)
        self.variance_err = block_error(cb["var"])
        self.b_p_err = _scalar_error([_slope(cb["var"][k], cb["dh"][k], cb["n"][k], use)
                                      for k in range(len(grouped))])
        self.Pe = 1.0 / self.b_p if self.b_p and np.isfinite(self.b_p) else np.nan
        self.Pe_err = self.b_p_err / self.b_p ** 2 if np.isfinite(self.Pe) else np.nan
        tot_t, _ = self._by_dt.blocks.total()
        ct = self._by_dt.curves(tot_t, beta)
        used = ct["n"] > 0
        self.lag, self.time_variance, self.lag_samples = ct["dt"][used], ct["var"][used], ct["n"][used]
        use_t = ct["n"] >= self.min_samples
        self.D_t = _slope(ct["var"], ct["dt"], ct["n"], use_t)
        gt, _ = self._by_dt.blocks.grouped()
        cbt = self._by_dt.curves(gt, beta)
        self.time_variance_err = block_error(cbt["var"])[used]
        self.D_t_err = _scalar_error([_slope(cbt["var"][k], cbt["dt"][k], cbt["n"][k], use_t)
                                      for k in range(len(gt))])


def collapse(runs: Sequence[Diffusion], labels: Sequence[str] | None = None) -> dict:
    """Do runs at different discharge rates collapse onto distance dropped rather than time?

    Compares the runs' ``b_p`` (diffusion per distance dropped) and ``D_t`` (per time) with a
    chi-square test of consistency with one common value each. Returns a dict with per-run
    values, the chi-squares, degrees of freedom, p-values, and the verdicts
    ``collapses_on_distance`` (b_p consistent, p > 0.001) and ``collapses_on_time``.
    """
    from scipy.stats import chi2

    labels = list(labels) if labels is not None else [f"run {k}" for k in range(len(runs))]
    if len(labels) != len(runs):
        # zip() would silently drop the runs without a label from the per-run list
        raise ParameterError(f"collapse: labels must name each of the {len(runs)} runs (got {len(labels)})")

    def test(values, errors):
        v, e = np.asarray(values, float), np.asarray(errors, float)
        ok = np.isfinite(v) & np.isfinite(e) & (e > 0)
        if ok.sum() < 2:
            return {"mean": np.nan, "chi2": np.nan, "dof": 0, "p": np.nan}
        w = 1.0 / e[ok] ** 2
        mean = float(np.sum(w * v[ok]) / np.sum(w))
        c2 = float(np.sum(w * (v[ok] - mean) ** 2))
        dof = int(ok.sum() - 1)
        return {"mean": mean, "chi2": c2, "dof": dof, "p": float(chi2.sf(c2, dof))}

    dist = test([r.b_p for r in runs], [r.b_p_err for r in runs])
    time = test([r.D_t for r in runs], [r.D_t_err for r in runs])
    return {
        "runs": [{"label": lab, "b_p": r.b_p, "b_p_err": r.b_p_err, "D_t": r.D_t, "D_t_err": r.D_t_err}
                 for lab, r in zip(labels, runs)],
        "distance": dist, "time": time,
        "collapses_on_distance": bool(np.isfinite(dist["p"]) and dist["p"] > 1e-3),
        "collapses_on_time": bool(np.isfinite(time["p"]) and time["p"] > 1e-3),
    }
