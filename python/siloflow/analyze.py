"""The whole report of SPEC.md §5 on one trajectory: what ``siloflow analyze`` runs.

Works on any model's H5MD run (a run directory or its ``trajectory.h5``) and on LAMMPS or
LIGGGHTS text dumps (a file or a ``dump.silo.*`` glob). Window positions, heights, test regions
and slices default to places taken from the container (the chapter's, scaled to it) and can be
set in :class:`Options`. Two passes over the frames: the first computes the velocity profiles,
discharge, mean field, diffusion, neighbour persistence and packing together; the second the
velocity correlations, which subtract the first pass's mean field.

    >>> from siloflow.analyze import analyze, Options
    >>> report = analyze("runs/demo", options=Options(heights=[20.0, 60.0]))   # doctest: +SKIP
    >>> report.data["diffusion"]["b_p"]          # {"value": ..., "error": ..., "unit": "d"}
    >>> print("\\n".join(report.summary))

Output: ``OUT/analysis.json`` (every measured number as ``{"value", "error", "unit"}``, curves as
lists with errors), ``OUT/analysis.npz`` (the mean-field grid and the packing maps) and PNG
figures. Units: lengths d, times tau; physical values (mm/s, kg/s) where the run gives ``d`` and
the material density (H5MD ``/parameters`` attributes ``d_m``, ``density_kg_m3``, ``tau_s``) or
the caller does (``d``, ``density``). Dumps whose particle diameter is not 1 are rescaled to
units of their diameter, with ``tau = sqrt(d / g)`` (``g`` = 9.81 for SI dumps, whose diameter
is under 0.1; otherwise 1).
"""

from __future__ import annotations

import json
import math
import os
import tomllib
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Sequence

import numpy as np

from .analysis import (Diffusion, Discharge, MeanField, NeighbourPersistence, Packing,
                       VelocityCorrelation, VelocityProfile, Window, compute_all,
                       discharge_from_counts)
from .errors import InputError
from .trajectory import Frame, open_trajectory


# --------------------------------------------------------------------------- inputs


@dataclass
class Geometry:
    """What the defaults are taken from: the run's scenario, or a dump's box and particles."""

    dimension: int
    width: float
    depth: float | None
    fill_height: float
    orifice_width: float | None = None
    orifice_shape: str | None = None
    model: str | None = None
    name: str = ""
    x_centre: float = 0.0     # the orifice's axis: siloflow containers are centred on x = y = 0
    y_centre: float = 0.0
    z_floor: float = 0.0      # and have their floor at z = 0


@dataclass
class Units:
    """Physical scale, for conversions: particle diameter (m), material density (kg/m^3), tau (s)."""

    d_m: float | None = None
    density_kg_m3: float | None = None
    tau_s: float | None = None
    source: str = "none"

    @property
    def speed(self) -> float | None:
        """mm/s per d/tau."""
        return self.d_m / self.tau_s * 1e3 if self.d_m and self.tau_s else None

    @property
    def mass_kg(self) -> float | None:
        """Mass of one particle (a sphere of diameter d), kg."""
        return self.density_kg_m3 * math.pi * self.d_m ** 3 / 6 if self.d_m and self.density_kg_m3 else None


@dataclass
class Options:
    """Where and how to measure; None means the default taken from the container.

    Lengths in d, times in tau. ``regions`` are ``(x, z)`` centres of square test regions of side
    ``side``; ``wall_slice``/``bulk_slice`` are ``(lo, hi)`` ranges of y (3D). ``window`` is the
    ``(z_lo, z_hi)`` of the observation window for diffusion and neighbour persistence, with
    ``window_x``/``window_y`` its horizontal extent. ``packing_every`` (default: enough to use
    at most 50 frames) thins the frames of the packing analysis, whose neighbour search over
    every particle is the costliest per frame.
    """

    heights: Sequence[float] | None = None
    slab: float = 2.0
    profile_bin: float = 1.0
    regions: Sequence[tuple[float, float]] | None = None
    side: float = 16.0
    wall_slice: tuple[float, float] | None = None
    bulk_slice: tuple[float, float] | None = None
    r_max: float = 8.0
    r_bin: float = 0.25
    window: tuple[float, float] | None = None
    window_x: tuple[float, float] | None = None
    window_y: tuple[float, float] | None = None
    cutoff: float = 1.2
    overlap: float = 0.1
    start: float = -math.inf
    stop: float = math.inf
    blocks: int = 10
    packing_every: int | None = None
    mixing_view: str = "slice"
    cell: float = 1.0

    def resolved(self, geo: Geometry, frames: int | None = None) -> "Options":
        """A copy with every default filled in from the geometry (and the number of frames)."""
        o = Options(**asdict(self))
        if o.packing_every is None:
            o.packing_every = max(1, -(-(frames or 1) // 50))
        F, W, xc, yc, z0 = geo.fill_height, geo.width, geo.x_centre, geo.y_centre, geo.z_floor
        if o.heights is None:
            o.heights = [round(z0 + 0.1 * F, 1), round(z0 + 0.3 * F, 1)]
        if o.regions is None:
            # The chapter's test squares in its 50 d wide silo filled to 110 d: (0, 88), (14, 88)
            # and (0, 32), scaled to this container.
            o.regions = [(xc, round(z0 + 0.8 * F, 1)), (round(xc + 0.28 * W, 1), round(z0 + 0.8 * F, 1)),
                         (xc, round(z0 + 0.29 * F, 1))]
        if geo.dimension == 3 and geo.depth:
            half = geo.depth / 2
            if o.wall_slice is None:
                o.wall_slice = (round(yc + half - 0.8, 3), math.inf)      # y > 3.2 d for depth 8 d
            if o.bulk_slice is None:
                o.bulk_slice = (round(yc - half / 2, 3), round(yc + half / 2, 3))  # |y| < 2 d for depth 8 d
        if o.window is None:
            # Choi's 17 d x 87 d window centred 150 d above the slit of a silo filled to 264 d.
            centre, height = z0 + 0.568 * F, 0.33 * F
            o.window = (round(centre - height / 2, 1), round(centre + height / 2, 1))
        if o.window_x is None:
            half = min(8.5, W / 2)
            o.window_x = (xc - half, xc + half)
        return o

    def slices(self, dimension: int) -> list[tuple[str, tuple[float, float] | None]]:
        if dimension == 2:
            return [("plane", None)]
        return [("wall", tuple(self.wall_slice)), ("bulk", tuple(self.bulk_slice))]


def check_options(o: Options) -> None:
    """Raise :class:`InputError` naming the option for values no analysis can use."""
    positive = {"slab": o.slab, "profile_bin": o.profile_bin, "side": o.side, "r_max": o.r_max,
                "r_bin": o.r_bin, "cutoff": o.cutoff, "cell": o.cell}
    for name, value in positive.items():
        if not value > 0:
            raise InputError(f"--{name.replace('_', '-')}: must be positive (got {value})")
    if o.overlap < 0:
        raise InputError(f"--overlap: must be at least 0 (got {o.overlap})")
    if o.blocks < 2:
        raise InputError(f"--blocks: must be at least 2 (got {o.blocks})")
    if o.packing_every is not None and o.packing_every < 1:
        raise InputError(f"--packing-every: must be at least 1 (got {o.packing_every})")
    if o.start > o.stop:
        raise InputError(f"--start {o.start} is after --stop {o.stop}")
    for name in ("window", "window_x", "window_y", "wall_slice", "bulk_slice"):
        r = getattr(o, name)
        if r is not None and not r[0] < r[1]:
            raise InputError(f"--{name.replace('_', '-')}: needs LO < HI (got {r[0]}:{r[1]})")
    if o.mixing_view not in ("slice", "projection"):
        raise InputError(f"--mixing-view: must be 'slice' or 'projection' (got {o.mixing_view!r})")


class ScaledTrajectory:
    """A trajectory in other units (e.g. a LIGGGHTS dump in metres and seconds) seen in d and tau."""

    def __init__(self, inner, length: float, time: float):
        self.inner, self.length, self.time = inner, float(length), float(time)

    def __len__(self):
        return len(self.inner)

    def _scale(self, f: Frame) -> Frame:
        L, T = self.length, self.time
        return Frame(f.step, f.time / T, f.positions / L, f.ids, f.species, np.asarray(f.box) / L,
                     None if f.velocities is None else f.velocities * (T / L),
                     None if f.radius is None else f.radius / L)

    def __getitem__(self, k):
        return self._scale(self.inner[k])

    def __iter__(self):
        for f in self.inner:
            yield self._scale(f)


@dataclass
class Source:
    """An opened trajectory and what is known about it."""

    path: str
    trajectory: object
    geometry: Geometry
    units: Units
    out_dir: Path
    notes: list[str] = field(default_factory=list)
    discharge_counts: tuple[np.ndarray, np.ndarray] | None = None


def open_source(path, *, d: float | None = None, density: float | None = None,
                timestep: float | None = None, gravity: float | None = None,
                out: str | os.PathLike | None = None) -> Source:
    """Open a run directory, H5MD file or LAMMPS dumps, and work out geometry, units and where
    the output goes (``out``, else the run directory or the dumps' folder)."""
    path = os.fspath(path)
    traj = open_trajectory(path, timestep=timestep)
    if len(traj) == 0:
        raise InputError(f"{path}: the trajectory has no frame")
    notes: list[str] = []
    if out is not None:
        out_dir = Path(out)
    elif os.path.isdir(path):
        out_dir = Path(path)
    else:
        import glob
        first = Path(sorted(glob.glob(path))[0]) if any(c in path for c in "*?[") else Path(path)
        out_dir = first.parent if str(first.parent) else Path(".")
    counts = None
    if hasattr(traj, "file") and hasattr(traj, "scenario_text"):       # H5MD
        geo, units = _from_h5md(traj, path)
        counts = traj.discharge()
        if len(counts[0]) < 2:
            counts = None
    else:
        traj, geo, units = _from_dump(traj, path, d, density, gravity, notes)
    if d is not None:
        units.d_m, units.source = d, "--d"
        units.tau_s = math.sqrt(d / 9.81)
    if density is not None:
        units.density_kg_m3 = density
    return Source(path, traj, geo, units, out_dir, notes, counts)


def _from_h5md(traj, path: str) -> tuple[Geometry, Units]:
    attrs = dict(traj.file["parameters"].attrs) if "parameters" in traj.file else {}
    units = Units(_num(attrs.get("d_m")), _num(attrs.get("density_kg_m3")), _num(attrs.get("tau_s")),
                  "trajectory /parameters")
    text = traj.scenario_text
    box = traj.box
    dim = traj.dimension
    if text:
        from .scenario import validate
        try:
            scn = validate(tomllib.loads(text), f"{path} /parameters scenario")
            c, o = scn.container, scn.orifice
            return Geometry(dim, c.width, c.depth if dim == 3 else None, c.fill_height, o.width,
                            o.shape, scn.model, scn.name), units
        except (InputError, tomllib.TOMLDecodeError):
            pass
    return _geometry_from_frames(traj, box, dim), units


def _geometry_from_frames(traj, box: np.ndarray, dim: int) -> Geometry:
    first = traj[0]
    z = first.positions[first.present, -1]
    fill = float(np.percentile(z, 99.5)) + 0.5 - float(box[-1, 0]) if len(z) else float(box[-1, 1] - box[-1, 0])
    width = float(box[0, 1] - box[0, 0])
    depth = float(box[1, 1] - box[1, 0]) if dim == 3 else None
    return Geometry(dim, width, depth, fill, x_centre=float(box[0].mean()),
                    y_centre=float(box[1].mean()) if dim == 3 else 0.0, z_floor=float(box[-1, 0]))


def _from_dump(traj, path, d, density, gravity, notes):
    first = traj[0]
    dim = first.dimension
    units = Units(source="none")
    diam = float(np.median(2 * first.radius[first.present])) if first.radius is not None and first.present.any() else 1.0
    if abs(diam - 1.0) > 1e-3:
        g = gravity if gravity is not None else (9.81 if diam < 0.1 else 1.0)
        tau = math.sqrt(diam / g)
        traj = ScaledTrajectory(traj, diam, tau)
        notes.append(f"lengths rescaled by the particle diameter {diam:.6g} and times by "
                     f"tau = sqrt(d/g) = {tau:.6g} (g = {g:g} in the dump's units)")
        if diam < 0.1 and d is None:
            units = Units(diam, density, math.sqrt(diam / 9.81), "SI dump (diameter in m)")
        first = traj[0]
    box = np.asarray(first.box, dtype=np.float64)
    return traj, _geometry_from_frames(traj, box, dim), units


def _num(v):
    try:
        v = float(v)
    except (TypeError, ValueError):
        return None
    return v if math.isfinite(v) else None


# --------------------------------------------------------------------------- measuring


@dataclass
class Results:
    """The computed analyses of one trajectory (None where skipped, with the reason)."""

    options: Options
    profile: VelocityProfile | None = None
    discharge: object | None = None
    discharge_source: str = ""
    mean_field: MeanField | None = None
    correlations: list[tuple[str, tuple, VelocityCorrelation]] = field(default_factory=list)
    diffusion: Diffusion | None = None
    neighbours: NeighbourPersistence | None = None
    packing: Packing | None = None
    skipped: dict[str, str] = field(default_factory=dict)


ALL = ("profile", "discharge", "mean_field", "correlation", "diffusion", "neighbours", "packing")


def measure(src: Source, options: Options, *, only: Sequence[str] = ALL, progress: bool = False) -> Results:
    """Run the analyses named in ``only`` on the source (two passes over its frames)."""
    o = options
    res = Results(o)
    traj, geo = src.trajectory, src.geometry
    kw = dict(start=o.start, stop=o.stop)
    first_pass: dict[str, object] = {}
    if "profile" in only:
        first_pass["profile"] = VelocityProfile(o.heights, thickness=o.slab, bin_width=o.profile_bin,
                                                blocks=o.blocks, **kw)
    if "discharge" in only:
        if src.discharge_counts is not None:
            try:
                res.discharge = discharge_from_counts(*src.discharge_counts, blocks=o.blocks, **kw)
                res.discharge_source = "recorded by the run (/observables/discharge)"
            except ValueError as exc:
                res.skipped["discharge"] = str(exc)
        else:
            first_pass["discharge"] = Discharge(blocks=o.blocks, **kw)
    if "mean_field" in only or "correlation" in only:
        first_pass["mean_field"] = MeanField(cell=o.cell, **kw)
    window = Window(z=tuple(o.window), x=tuple(o.window_x) if o.window_x else None,
                    y=tuple(o.window_y) if o.window_y else None)
    if "diffusion" in only:
        first_pass["diffusion"] = Diffusion(window, blocks=o.blocks, **kw)
    if "neighbours" in only:
        first_pass["neighbours"] = NeighbourPersistence(window, cutoff=o.cutoff, blocks=o.blocks, **kw)
    if "packing" in only:
        first_pass["packing"] = Packing(threshold=o.overlap, every=o.packing_every, blocks=o.blocks,
                                        regions={"near_orifice": near_orifice(geo)}, **kw)
    _run(first_pass, traj, res, progress, "analysis, pass 1")
    if "discharge" in first_pass and "discharge" not in res.skipped:
        res.discharge_source = "particles that left or were reinserted, counted frame to frame"
    for name in ("profile", "discharge", "mean_field", "diffusion", "neighbours", "packing"):
        if name in first_pass and name not in res.skipped:
            setattr(res, name, first_pass[name])

    if "correlation" in only:
        if res.mean_field is None:
            res.skipped["correlation"] = "needs the mean field: " + res.skipped.get("mean_field", "not computed")
        else:
            second = {}
            for name, y in o.slices(geo.dimension):
                for centre in o.regions:
                    key = f"{name} ({centre[0]:g}, {centre[1]:g})"
                    second[key] = VelocityCorrelation(centre, side=o.side, y_range=y, r_max=o.r_max,
                                                      bin_width=o.r_bin, mean_field=res.mean_field,
                                                      blocks=o.blocks, **kw)
            _run(second, traj, res, progress, "analysis, pass 2 (correlations)")
            res.correlations = [(k.split(" ")[0], vc.centre, vc) for k, vc in second.items()
                                if k not in res.skipped]
    return res


def near_orifice(geo: Geometry) -> list[tuple[float, float]]:
    """The region where the spot model's packings go wrong first: above the orifice, as wide as
    twice the orifice (at least 10 d) and 10 d tall, through the whole depth."""
    half = max(5.0, geo.orifice_width or 0.0)
    box = [(geo.x_centre - half, geo.x_centre + half)]
    if geo.dimension == 3:
        box.append((-math.inf, math.inf))
    return box + [(geo.z_floor, geo.z_floor + 10.0)]


def _run(analyses: dict, traj, res: Results, progress: bool, desc: str) -> None:
    """compute_all, but an analysis that has nothing to measure is skipped, not fatal."""
    if not analyses:
        return
    names = list(analyses)
    failures: dict[int, str] = {}
    compute_all([analyses[n] for n in names], traj, progress=progress, desc=desc, failures=failures)
    for k, why in failures.items():
        res.skipped[names[k]] = why


# --------------------------------------------------------------------------- reporting


def _v(x):
    """A JSON number: finite float or None."""
    if x is None:
        return None
    try:
        x = float(x)
    except (TypeError, ValueError):
        return None
    return x if math.isfinite(x) else None


def quantity(value, error, unit: str) -> dict:
    return {"value": _v(value), "error": _v(error), "unit": unit}


def series(values, errors=None, unit: str = "") -> dict:
    out = {"values": [_v(v) for v in np.ravel(values)], "unit": unit}
    if errors is not None:
        out["errors"] = [_v(e) for e in np.ravel(errors)]
    return out


def report(src: Source, res: Results) -> dict:
    """The JSON-ready report of a :class:`Results`."""
    o, geo, u = res.options, src.geometry, src.units
    traj = src.trajectory
    times = _times(traj)
    data: dict = {
        "input": src.path,
        "model": geo.model,
        "dimension": geo.dimension,
        "frames": len(traj),
        "time_range": {"values": [_v(times[0]), _v(times[-1])], "unit": "tau"},
        "geometry": {k: v for k, v in asdict(geo).items()},
        "units": {"d_m": u.d_m, "density_kg_m3": u.density_kg_m3, "tau_s": u.tau_s, "source": u.source},
        "settings": _settings(o, geo.dimension),
        "notes": src.notes,
        "skipped": dict(res.skipped),
    }
    speed, mass = u.speed, u.mass_kg
    if res.discharge is not None:
        q = res.discharge
        d = {"rate": quantity(q.rate, q.rate_err, "particles/tau"), "source": res.discharge_source,
             "particles": _v(q.events), "duration": quantity(q.duration, None, "tau")}
        if u.tau_s:
            d["rate_per_s"] = quantity(q.rate / u.tau_s, q.rate_err / u.tau_s, "particles/s")
        if mass and u.tau_s:
            f = mass / u.tau_s
            d["rate_kg_s"] = quantity(q.rate * f, q.rate_err * f, "kg/s")
        data["discharge"] = d
    if res.profile is not None:
        vp = res.profile
        prof = {"x": series(vp.x, unit="d"), "slab_thickness": quantity(vp.thickness, None, "d"),
                "heights": []}
        if u.d_m:
            prof["x_mm"] = series(vp.x * u.d_m * 1e3, unit="mm")
        for k, z in enumerate(vp.heights):
            peak = int(np.argmax(vp.v_down[k]))
            h = {"z": quantity(z, None, "d"),
                 "v_down": series(vp.v_down[k], vp.v_down_err[k], "d/tau"),
                 "samples": series(vp.counts[k], unit="particle samples"),
                 "centre": quantity(vp.mean_x[k], vp.mean_x_err[k], "d"),
                 "variance": quantity(vp.variance[k], vp.variance_err[k], "d^2"),
                 "peak_v_down": quantity(vp.v_down[k, peak], vp.v_down_err[k, peak], "d/tau")}
            if speed:
                h["v_down_mm_s"] = series(vp.v_down[k] * speed, vp.v_down_err[k] * speed, "mm/s")
                h["peak_v_down_mm_s"] = quantity(vp.v_down[k, peak] * speed, vp.v_down_err[k, peak] * speed, "mm/s")
                h["z_mm"] = quantity(z * u.d_m * 1e3, None, "mm")
            prof["heights"].append(h)
        data["velocity_profiles"] = prof
    if res.mean_field is not None:
        mf = res.mean_field
        vz = mf.velocity[..., -1]
        k = np.unravel_index(int(np.nanargmin(np.where(mf.counts > 0, vz, np.inf))), vz.shape)
        data["mean_field"] = {
            "file": "analysis.npz", "cell": quantity(mf.cell, None, "d"),
            "shape": list(mf.shape), "folded_axes": ["xyz"[a] if geo.dimension == 3 else "xz"[a] for a in mf.axes],
            "samples": mf.n_samples,
            "fastest_downward": quantity(-vz[k], mf.velocity_err[k][-1], "d/tau"),
            "fastest_at": {"values": [float(c[i]) for c, i in zip(mf.centres, k)], "unit": "d"}}
    if res.correlations:
        items = []
        for name, centre, vc in res.correlations:
            R, R_err = vc.fit_spot_radius(geo.dimension)
            items.append({
                "slice": name, "y_range": None if vc.y_range is None else [_v(y) for y in vc.y_range],
                "centre": {"values": list(centre), "unit": "d"}, "side": quantity(vc.side, None, "d"),
                "r": series(vc.r, unit="d"), "r_mean": series(vc.r_mean, unit="d"),
                "C": series(vc.C, vc.C_err, ""),
                "pairs": series(vc.pairs, unit="pairs"),
                "particles_per_sample": _v(vc.n_particles),
                "u_variance": quantity(vc.variance, vc.variance_err, "(d/tau)^2"),
                "spot_radius_fit": quantity(R, R_err, "d")})
        data["correlations"] = items
    if res.diffusion is not None:
        df = res.diffusion
        data["diffusion"] = {
            "window": df.window.as_dict(), "detrend": df.detrend, "tracks": df.tracks,
            "b_p": quantity(df.b_p, df.b_p_err, "d"), "Pe": quantity(df.Pe, df.Pe_err, ""),
            "D_t": quantity(df.D_t, df.D_t_err, "d^2/tau"),
            "dh": series(df.dh, unit="d"), "variance": series(df.variance, df.variance_err, "d^2"),
            "samples": series(df.samples, unit="samples"),
            "lag": series(df.lag, unit="tau"), "time_variance": series(df.time_variance, df.time_variance_err, "d^2")}
    if res.neighbours is not None:
        nb = res.neighbours
        data["neighbours"] = {
            "window": nb.window.as_dict(), "cutoff": quantity(nb.cutoff, None, "d"),
            "kept": quantity(nb.kept, nb.kept_err, "fraction of initial neighbours"),
            "min_drop": quantity(nb.min_drop, None, "d"), "crossings": nb.crossings,
            "initial_neighbours": quantity(nb.initial_neighbours, None, "neighbours"), "tracks": nb.tracks,
            "dh": series(nb.dh, unit="d"), "fraction": series(nb.fraction, nb.fraction_err, "fraction")}
    if res.packing is not None:
        pk = res.packing
        data["packing"] = {
            "threshold": quantity(pk.threshold, None, "d"),
            "times": series(pk.times, unit="tau"),
            "overlap_fraction": series(pk.overlap_fraction, pk.overlap_fraction_err, "fraction of particles"),
            "mean_overlap_fraction": quantity(pk.mean_overlap_fraction, pk.mean_overlap_fraction_err, "fraction of particles"),
            "max_overlap": series(pk.max_overlap, unit="d"),
            "near_orifice": {"region": {"values": [[_v(a) for a in r] for r in near_orifice(geo)], "unit": "d"},
                             "overlap_fraction": series(pk.region_overlap_fraction["near_orifice"],
                                                        unit="fraction of particles")},
            "packing_fraction": series(pk.packing_fraction, unit=""),
            "mean_packing_fraction": quantity(pk.mean_packing_fraction, pk.mean_packing_fraction_err, ""),
            "nearest_neighbour_mean": quantity(pk.nn_mean, pk.nn_mean_err, "d"),
            "nearest_neighbour": {"edges": series(pk.nn_edges, unit="d"), "density": series(pk.nn_density, unit="1/d")},
            "g": {"r": series(pk.r, unit="d"), "g": series(pk.g, pk.g_err, "")},
            "bulk_region": None if pk.region is None else {"values": pk.region.tolist(), "unit": "d"},
            "maps": "analysis.npz (overlap_map, packing_map, map_x_edges, map_z_edges)"}
    return data


def _settings(o: Options, dimension: int) -> dict:
    d = asdict(o)
    for k, v in list(d.items()):
        if isinstance(v, float) and not math.isfinite(v):
            d[k] = None
        elif isinstance(v, (list, tuple)):
            d[k] = [[_v(a) for a in x] if isinstance(x, (list, tuple)) else _v(x) for x in v]
    d["slices"] = [name for name, _ in o.slices(dimension)]
    return d


def _times(traj) -> np.ndarray:
    if hasattr(traj, "times"):
        return np.asarray(traj.times)
    if hasattr(traj, "inner") and hasattr(traj.inner, "times"):
        return np.asarray(traj.inner.times) / traj.time
    if hasattr(traj, "_entries"):
        return np.array([traj._time(e) for e in traj._entries])
    return np.array([f.time for f in traj])


def arrays(res: Results) -> dict:
    """The grids for ``analysis.npz``."""
    out = {}
    if res.mean_field is not None:
        mf = res.mean_field
        out["mean_velocity"] = mf.velocity
        out["mean_velocity_err"] = mf.velocity_err
        out["mean_velocity_counts"] = mf.counts
        for k, e in enumerate(mf.edges):
            out[f"mean_velocity_edges_{k}"] = e
    if res.packing is not None:
        pk = res.packing
        out["overlap_map"], out["packing_map"] = pk.overlap_map, pk.packing_map
        out["map_x_edges"], out["map_z_edges"] = pk.map_edges
    return out


def summary_lines(src: Source, data: dict) -> list[str]:
    """A short human-readable summary for the terminal."""
    def pm(q, fmt=".3g", scale=1.0):
        if q is None or q.get("value") is None:
            return "n/a"
        v = q["value"] * scale
        e = q.get("error")
        return f"{v:{fmt}} ± {e * scale:.2g}" if e is not None else f"{v:{fmt}}"

    t0, t1 = data["time_range"]["values"]
    geo = src.geometry
    lines = [f"{src.path}: {geo.model or 'unknown'} model, {geo.dimension}D, {data['frames']} frames "
             f"(t = {t0:.4g}–{t1:.4g} tau)"]
    lines += [f"  note: {n}" for n in src.notes]
    if "discharge" in data:
        d = data["discharge"]
        extra = f"  ({pm(d['rate_kg_s'])} kg/s)" if "rate_kg_s" in d else ""
        lines.append(f"  discharge        {pm(d['rate'], '.4g')} particles/tau{extra}")
    if "velocity_profiles" in data:
        for h in data["velocity_profiles"]["heights"]:
            mm = f" = {pm(h['peak_v_down_mm_s'])} mm/s" if "peak_v_down_mm_s" in h else ""
            lines.append(f"  profile z={h['z']['value']:<6g} peak {pm(h['peak_v_down'])} d/tau{mm}, "
                         f"variance {pm(h['variance'])} d^2")
    if "diffusion" in data:
        d = data["diffusion"]
        w = d["window"]
        lines.append(f"  diffusion        b_p = {pm(d['b_p'])} d, Pe = {pm(d['Pe'])}  (window z {w['z'][0]:g}–"
                     f"{w['z'][1]:g} d, {d['tracks']} tracks)")
    if "neighbours" in data:
        d = data["neighbours"]
        lines.append(f"  neighbours       {pm(d['kept'], '.3g', 100)} % kept over >= {d['min_drop']['value']:.3g} d "
                     f"({d['crossings']} crossings, {pm(d['initial_neighbours'])} initial)")
    if "packing" in data:
        d = data["packing"]
        lines.append(f"  packing          overlapping {pm(d['mean_overlap_fraction'], '.3g', 100)} % "
                     f"(> {d['threshold']['value']:g} d), packing fraction {pm(d['mean_packing_fraction'])}, "
                     f"nearest neighbour {pm(d['nearest_neighbour_mean'])} d")
    if "correlations" in data:
        parts = [f"{c['slice']} ({c['centre']['values'][0]:g}, {c['centre']['values'][1]:g}): "
                 f"{pm(c['spot_radius_fit'])}" for c in data["correlations"]]
        lines.append("  C(r) spot radius " + "; ".join(parts) + " d")
    for name, why in data["skipped"].items():
        lines.append(f"  skipped {name}: {why}")
    return lines


@dataclass
class Report:
    data: dict
    summary: list[str]
    results: Results
    source: Source
    files: list[Path]


def analyze(path, *, options: Options | None = None, out=None, d: float | None = None,
            density: float | None = None, timestep: float | None = None, gravity: float | None = None,
            figures: bool = True, progress: bool = False) -> Report:
    """Analyse one trajectory and write ``analysis.json``, ``analysis.npz`` and figures."""
    options = options or Options()
    check_options(options)
    src = open_source(path, d=d, density=density, timestep=timestep, gravity=gravity, out=out)
    opts = options.resolved(src.geometry, len(src.trajectory))
    check_options(opts)
    res = measure(src, opts, progress=progress)
    data = report(src, res)
    src.out_dir.mkdir(parents=True, exist_ok=True)
    files = []
    if figures:
        from .figures import analysis_figures
        data["figures"] = analysis_figures(src, res, src.out_dir)
        files += [src.out_dir / f for f in data["figures"].values()]
    np.savez_compressed(src.out_dir / "analysis.npz", **arrays(res))
    _write_json(src.out_dir / "analysis.json", data)
    files = [src.out_dir / "analysis.json", src.out_dir / "analysis.npz"] + files
    return Report(data, summary_lines(src, data), res, src, files)


def _write_json(path: Path, data: dict) -> None:
    tmp = path.with_suffix(path.suffix + ".tmp")
    tmp.write_text(json.dumps(data, indent=1, allow_nan=False) + "\n", encoding="utf-8")
    os.replace(tmp, path)
