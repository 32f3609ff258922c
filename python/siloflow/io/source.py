"""Opening any trajectory for analysis: a run directory, an H5MD file or LAMMPS/LIGGGHTS
dumps, with what can be known about it — the container's geometry (from the run's scenario,
or from a dump's box and particles) and the physical units.

A dump's box is the container's only where siloflow's sidecar says so (``DUMP.siloflow.json``,
io/lammps_dump.py: ``siloflow export --format lammps`` and ``siloflow run --engine lammps``
write one); other boxes often reach below the floor, so where the box's bottom lies more than
1 d under the lowest particle of the first frame the floor is taken at that particle's bottom,
with a note.

A sidecar written by ``siloflow export`` also carries what the run's H5MD told the analysis
(:func:`run_record`: the container and model, the units, the recorded discharge), which is then
used as the H5MD's would be, so that the export analyses like the run.

Dumps whose particle diameter is not 1 are rescaled to units of their diameter, with
``tau = sqrt(d / g)`` (``g`` = 9.81 for SI dumps, whose diameter is under 0.1; otherwise 1).

Output goes to ``out``, else the run directory (a run folder, or its own ``trajectory.h5``), else
the input file's folder; but a file in a run's folder that is not its ``trajectory.h5`` (an
export) gets ``FILE.analysis/`` beside it (:func:`default_out_dir`): the run's analysis stays.
"""

from __future__ import annotations

import json
import math
import os
import tomllib
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from siloflow.errors import InputError
from siloflow.theory import particle_volume
from siloflow.io.trajectory import RUN_MARKER, Frame, frame_times, open_trajectory, pattern_files
from siloflow.scenario import validate


@dataclass(kw_only=True)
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


#: The physical scales a :class:`Units` holds (what a run's /parameters and a sidecar record).
UNIT_SCALES = ("d_m", "density_kg_m3", "tau_s")


@dataclass(kw_only=True)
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
        return self.density_kg_m3 * particle_volume(3) * self.d_m ** 3 if self.d_m and self.density_kg_m3 else None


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
        if isinstance(k, slice):                 # the inner trajectory gives a list of frames
            return [self._scale(f) for f in self.inner[k]]
        return self._scale(self.inner[k])

    def __iter__(self):
        for f in self.inner:
            yield self._scale(f)

    @property
    def times(self) -> np.ndarray:
        return frame_times(self.inner) / self.time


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
    #: options that override what the input records (also in ``notes``): ``analyze`` prints them
    warnings: list[str] = field(default_factory=list)
    #: a void or spot run's start-up transient (tau), as its summary.json records it: the
    #: discharge is below its steady rate until then (run.loop.transient)
    transient: float | None = None


#: What :func:`default_out_dir` appends to the name of a file in a run's folder.
ANALYSIS_SUFFIX = ".analysis"


def default_out_dir(path) -> Path:
    """Where the analysis of ``path`` goes without ``--out``: a run folder, or the folder of its
    own ``trajectory.h5``, is the run's; other files (and dump patterns) go to their folder,
    unless it holds a run (``scenario.toml``): then to ``NAME.analysis`` beside them (``NAME``:
    the file's name, or a pattern's up to its first wildcard), not over the run's analysis."""
    path = os.fspath(path)
    if os.path.isdir(path):
        return Path(path)
    files = pattern_files(path)
    first = Path(files[0] if files else path)
    folder = first.parent if str(first.parent) else Path(".")
    own = folder / "trajectory.h5"
    if not (folder / RUN_MARKER).is_file() or (files is None and own.exists() and os.path.samefile(first, own)):
        return folder
    tail = os.path.basename(path)
    wild = [tail.index(c) for c in "*?[" if c in tail]
    if files is None or not wild:             # a file, or a pattern in the folders only
        name = first.name
    else:
        name = tail[:min(wild)].rstrip("._-") or "dumps"
    return folder / (name + ANALYSIS_SUFFIX)


def run_record(traj) -> dict | None:
    """What the analysis of an H5MD trajectory takes from the file beyond its frames, for the
    sidecar of a dump exported from it: ``geometry`` (a :class:`Geometry` as a dict, where the
    file's scenario gives it), ``units`` (its /parameters d_m, density_kg_m3, tau_s) and
    ``discharge`` (the recorded cumulative counts) and ``transient`` (the run's start-up, from its
    summary.json, for a void or spot run's own trajectory.h5). None for other trajectories."""
    if not (hasattr(traj, "file") and hasattr(traj, "scenario_text")):
        return None
    geo = _scenario_geometry(traj, traj.path)
    units = _h5md_units(traj)
    scale = {k: getattr(units, k) for k in UNIT_SCALES}
    record = {"geometry": None if geo is None else asdict(geo),
              "units": scale if any(v is not None for v in scale.values()) else None}
    if getattr(traj, "has_discharge", False):
        times, values = traj.discharge()
        steps = traj.file["observables/discharge/step"][:len(times)]
        record["discharge"] = {"steps": [int(s) for s in steps], "times": [float(t) for t in times],
                               "values": [int(v) for v in values]}
    record["transient"] = _h5md_transient(traj)
    return record


def open_source(path, *, d: float | None = None, density: float | None = None,
                timestep: float | None = None, gravity: float | None = None,
                out: str | os.PathLike | None = None) -> Source:
    """Open a run directory, H5MD file or LAMMPS dumps, and work out geometry, units and where
    the output goes (``out``, else the run directory or the dumps' folder)."""
    for name, value in (("d", d), ("density", density), ("timestep", timestep), ("gravity", gravity)):
        if value is not None and not (isinstance(value, (int, float)) and not isinstance(value, bool)
                                      and math.isfinite(value) and value > 0):
            raise InputError(f"open_source: {name} must be a positive finite number, not {value!r}")
    path = os.fspath(path)
    traj = open_trajectory(path, timestep=timestep)
    if len(traj) == 0:
        raise InputError(f"{path}: the trajectory has no frame")
    if not getattr(traj, "time_known", True) and len(traj) > 1:
        # Reading steps as tau would make every rate wrong by the time step (5000x for DEM).
        raise InputError(f"{path}: the dump carries no time (no ITEM: TIME, no siloflow sidecar "
                         f"{os.path.basename(traj.paths[0])}.siloflow.json): give --timestep, the time "
                         "per step in tau (e.g. 1e-4 for the default dem.dt)")
    notes: list[str] = []
    out_dir = Path(out) if out is not None else default_out_dir(path)
    warnings: list[str] = []
    counts = None
    if hasattr(traj, "file") and hasattr(traj, "scenario_text"):       # H5MD
        geo, units = _from_h5md(traj, path)
        counts = traj.discharge() if getattr(traj, "has_discharge", True) else None
        if counts is not None and len(counts[0]) < 2:
            counts = None
        where = f"{path}'s /parameters"
    else:
        if timestep is not None and hasattr(traj, "timestep_conflict"):
            warnings += _timestep_warning(traj, timestep)
        where = f"the sidecar {_sidecar_name(traj)}"
        traj, geo, units, counts = _from_dump(traj, path, d, density, gravity, notes)
    # The option wins, as documented, but a value that differs from the input's own is
    # usually a mistake (--timestep 1e-4 on a void run's dump: rates hundreds of times too high): say so.
    for option, value, recorded, unit in (("--d", d, units.d_m, " m"), ("--density", density, units.density_kg_m3, " kg/m^3")):
        if value is not None and recorded is not None and _differs(value, recorded):
            warnings.append(f"{option} {value:g}{unit} differs from the {recorded:g}{unit} that {where} records; "
                            f"using {option} {value:g}")
    if d is not None:
        units.d_m, units.source = d, "--d"
        units.tau_s = math.sqrt(d / 9.81)
    if density is not None:
        units.density_kg_m3 = density
    transient = _h5md_transient(traj) if hasattr(traj, "file") else getattr(traj, "recorded", {}).get("transient")
    return Source(path, traj, geo, units, out_dir, notes + warnings, counts, warnings, transient)


def _h5md_transient(traj) -> float | None:
    """The start-up transient (tau) of the void or spot run an H5MD trajectory comes from: its
    ``/parameters`` ``transient_tau`` (written by the run, copied by an export), else, for a run
    written before that, the ``summary.json`` beside its own trajectory.h5; None for DEM."""
    attrs = traj.file["parameters"].attrs if "parameters" in traj.file else {}
    value = attrs.get("transient_tau")
    if value is None and os.path.basename(traj.path) == "trajectory.h5":
        try:
            summary = Path(traj.path).with_name("summary.json").read_text(encoding="utf-8")
            value = json.loads(summary)["transient"]["value"]
        except (OSError, ValueError, KeyError, TypeError):   # no summary (yet), or none recorded
            return None
    try:
        value = float(value)
    except (TypeError, ValueError):
        return None
    return value if math.isfinite(value) and value > 0 else None


def _differs(a: float, b: float) -> bool:
    return abs(a - b) > 1e-9 * max(abs(a), abs(b))


def _timestep_warning(dump, timestep: float) -> list[str]:
    clash = dump.timestep_conflict(timestep)
    if clash is None:
        return []
    step, t = clash
    side = _sidecar_name(dump)
    per = f" ({t / step:.6g} tau per step)" if step else ""
    return [f"--timestep {timestep:g} differs from the times the sidecar {side} records: step {step} is at "
            f"t = {t:.6g} tau there{per}, {step * timestep:.6g} tau with --timestep; using --timestep "
            "(leave it out to use the sidecar's times)"]


def _sidecar_name(dump) -> str:
    """The (first) sidecar's file name, for messages."""
    sides = [p for p, side in getattr(dump, "sidecars", {}).items() if side is not None]
    return os.path.basename(sides[0] if sides else dump.paths[0]) + ".siloflow.json"


def _h5md_units(traj) -> Units:
    attrs = dict(traj.file["parameters"].attrs) if "parameters" in traj.file else {}
    return Units(d_m=_num(attrs.get("d_m")), density_kg_m3=_num(attrs.get("density_kg_m3")),
                 tau_s=_num(attrs.get("tau_s")), source="trajectory /parameters")


def scenario_geometry(scn, dimension: int, fill_height: float | None = None) -> Geometry:
    """The container a scenario gives, in ``dimension`` dimensions (``fill_height``: the bed's own,
    where it is known and need not be the scenario's)."""
    c, o = scn.container, scn.orifice
    return Geometry(dimension=dimension, width=c.width, depth=c.depth if dimension == 3 else None,
                    fill_height=c.fill_height if fill_height is None else fill_height, orifice_width=o.width,
                    orifice_shape=o.shape, model=scn.model, name=scn.name)


def _scenario_geometry(traj, path: str) -> Geometry | None:
    """The container as the H5MD's scenario gives it, or None (no scenario, or one that does not load)."""
    text = traj.scenario_text
    if text:
        try:
            return scenario_geometry(validate(tomllib.loads(text), f"{path} /parameters scenario"), traj.dimension)
        except (InputError, tomllib.TOMLDecodeError):
            pass
    return None


def _from_h5md(traj, path: str) -> tuple[Geometry, Units]:
    geo = _scenario_geometry(traj, path)
    return geo or _geometry_from_frames(traj, traj.box, traj.dimension), _h5md_units(traj)


def _geometry_from_frames(traj, box: np.ndarray, dim: int) -> Geometry:
    first = traj[0]
    z = first.positions[first.present, -1]
    fill = float(np.percentile(z, 99.5)) + 0.5 - float(box[-1, 0]) if len(z) else float(box[-1, 1] - box[-1, 0])
    width = float(box[0, 1] - box[0, 0])
    depth = float(box[1, 1] - box[1, 0]) if dim == 3 else None
    return Geometry(dimension=dim, width=width, depth=depth, fill_height=fill, x_centre=float(box[0].mean()),
                    y_centre=float(box[1].mean()) if dim == 3 else 0.0, z_floor=float(box[-1, 0]))


def _from_dump(traj, path, d, density, gravity, notes):
    known = getattr(traj, "geometry_known", True)    # a siloflow sidecar gives the container
    recorded = getattr(traj, "recorded", {})         # and, from an export, what the run's H5MD said
    first = traj[0]
    dim = first.dimension
    units = Units(source="none")
    diam = float(np.median(2 * first.radius[first.present])) if first.radius is not None and first.present.any() else 1.0
    counts, geo = None, None
    if abs(diam - 1.0) <= 1e-3:                      # in d, as the run was: its record applies
        rec = recorded.get("units")
        if rec is not None:
            units = Units(d_m=rec["d_m"], density_kg_m3=rec["density_kg_m3"], tau_s=rec["tau_s"],
                          source="dump sidecar (the run's /parameters)")
        counts = recorded.get("discharge")
        if counts is not None and len(counts[0]) < 2:
            counts = None
        geo = recorded.get("geometry")
        if geo is not None and geo["dimension"] != dim:
            notes.append(f"the sidecar's container is {geo['dimension']}D, the dump's frames {dim}D: "
                         "the container is taken from the dump's box and particles")
            geo = None
        if geo is not None:
            return traj, Geometry(**geo), units, counts
    if abs(diam - 1.0) > 1e-3:
        g = gravity if gravity is not None else (9.81 if diam < 0.1 else 1.0)
        tau = math.sqrt(diam / g)
        traj = ScaledTrajectory(traj, diam, tau)
        notes.append(f"lengths rescaled by the particle diameter {diam:.6g} and times by "
                     f"tau = sqrt(d/g) = {tau:.6g} (g = {g:g} in the dump's units)")
        if diam < 0.1 and d is None:
            units = Units(d_m=diam, density_kg_m3=density, tau_s=math.sqrt(diam / 9.81), source="SI dump (diameter in m)")
        first = traj[0]
    box = np.array(first.box, dtype=np.float64)
    if not known:
        _floor_from_particles(first, box, notes)
    return traj, _geometry_from_frames(traj, box, dim), units, counts


#: How far (d) a dump's box may reach below the lowest particle of its first frame before its
#: bottom is not taken for the floor.
FLOOR_GAP = 1.0


def _floor_from_particles(first: Frame, box: np.ndarray, notes: list[str]) -> None:
    """A box bottom more than ``FLOOR_GAP`` under the first frame's lowest particle is room
    below the floor (for particles falling out, as in siloflow's LAMMPS deck), not the floor:
    move ``box``'s bottom up to that particle's bottom, and say so."""
    present = first.present
    if not present.any():
        return
    bottom = float(np.min(first.positions[present, -1] - first.radii()[present]))
    gap = bottom - float(box[-1, 0])
    if gap > FLOOR_GAP:
        notes.append(f"no siloflow sidecar gives the container: the dump's box reaches {gap:.3g} d below the "
                     f"lowest particle of the first frame, so the floor is taken at that particle's bottom, "
                     f"z = {bottom:.4g} (not the box's z = {float(box[-1, 0]):.4g}); width and depth are the box's; "
                     "choose the places with --heights, --window and --regions")
        box[-1, 0] = bottom


def _num(v):
    try:
        v = float(v)
    except (TypeError, ValueError):
        return None
    return v if math.isfinite(v) else None
