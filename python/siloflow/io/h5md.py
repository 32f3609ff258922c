"""H5MD 1.1 trajectories: siloflow's native format (docs/formats.md, "Trajectory").

Layout, readable with plain h5py::

    /h5md                              version = [1, 1]; creator, author groups
    /particles/all/box                 dimension, boundary; edges
    /particles/all/position/{value,step,time}   value[frame, particle, dim], units of d
    /particles/all/velocity/{value,step,time}   when the model has velocities
    /particles/all/id, /species        fixed per particle
    /observables/discharge/{value,step,time}    cumulative particles out of the orifice
    /parameters                        attrs: scenario (resolved TOML), d_m, density_kg_m3, tau_s, model,
                                       transient_tau (void and spot runs: the start-up, tau)

The file is flushed after every frame, so a run killed at any moment leaves a readable file with
every frame written before the kill. It is written in HDF5's single-writer/multiple-reader mode
(SWMR), so a run in progress can be read: :class:`H5MDTrajectory` (and ``siloflow analyze``)
open it with ``swmr=True`` while it is open for writing (:func:`open_for_reading`), as must
other h5py readers (``h5py.File(path, "r", swmr=True)``) while the run writes. A file cut short
(an interrupted copy) is refused at once: a SWMR reader would wait for its end. A killed run
leaves the file's "open for writing" flag set: readers with ``swmr=True`` still read it,
``--resume`` rewrites it without the flag, and other tools need HDF5's ``h5clear -s`` first.
"""

from __future__ import annotations

import os

import numpy as np

from siloflow import __version__
from siloflow.errors import InputError
from siloflow.interrupt import deferred_interrupt
from siloflow.io.atomic import atomic_path
from siloflow.io.trajectory import Frame

_POS = "particles/all/position"
_VEL = "particles/all/velocity"
_DIS = "observables/discharge"


def _element(group, name: str, shape: tuple[int, ...], dtype) -> None:
    """A time-dependent H5MD element: value[frame, ...] with step and time, growing by frame."""
    g = group.create_group(name)
    g.create_dataset("value", shape=(0, *shape), maxshape=(None, *shape), dtype=dtype,
                     chunks=(1, *shape) if shape else (1024,))
    g.create_dataset("step", shape=(0,), maxshape=(None,), dtype=np.int64, chunks=(1024,))
    g.create_dataset("time", shape=(0,), maxshape=(None,), dtype=np.float64, chunks=(1024,))


def _header(f, group: str, dimension: int):
    """The H5MD 1.1 header and an open box: returns the particle group and its box."""
    h5 = f.create_group("h5md")
    h5.attrs["version"] = np.array([1, 1], dtype=np.int32)
    h5.create_group("creator").attrs.update({"name": "siloflow", "version": __version__})
    h5.create_group("author").attrs["name"] = "siloflow"
    part = f.create_group(f"particles/{group}")
    b = part.create_group("box")
    b.attrs["dimension"] = np.int32(dimension)
    b.attrs["boundary"] = np.array([b"none"] * dimension)
    return part, b


def _append(g, value, step: int, time: float) -> None:
    n = g["step"].shape[0]
    for name, v in (("value", value), ("step", step), ("time", time)):
        ds = g[name]
        ds.resize(n + 1, axis=0)
        ds[n] = v


class H5MDWriter:
    """Write frames of a fixed set of particles to an H5MD file.

    >>> w = H5MDWriter("t.h5", ids=ids, species=bands, box=[[-5, 5], [0, 20]],
    ...                scenario_text=toml_text, velocities=False)        # doctest: +SKIP
    >>> w.write(step=0, time=0.0, positions=pos, discharge=0)          # doctest: +SKIP
    >>> w.close()                                                      # doctest: +SKIP
    """

    def __init__(self, path, *, ids, species, box, scenario_text: str = "",
                 parameters: dict | None = None, velocities: bool = False):
        import h5py

        box = np.asarray(box, dtype=np.float64)
        self.dimension = box.shape[0]
        self.n = len(ids)
        self.file = f = h5py.File(path, "w", libver="latest")
        part, b = _header(f, "all", self.dimension)
        b.create_dataset("edges", data=box[:, 1] - box[:, 0])
        # H5MD boxes have no origin; keep the container's lower corner beside the edges.
        b.create_dataset("lower", data=box[:, 0])
        part.create_dataset("id", data=np.asarray(ids, dtype=np.int64))
        part.create_dataset("species", data=np.asarray(species, dtype=np.int32))
        _element(f, _POS, (self.n, self.dimension), np.float64)
        if velocities:
            _element(f, _VEL, (self.n, self.dimension), np.float64)
        _element(f, _DIS, (), np.int64)
        params = f.create_group("parameters")
        params.attrs["scenario"] = scenario_text
        for key, value in (parameters or {}).items():
            params.attrs[key] = value
        f.swmr_mode = True                   # every object exists: from here on frames only grow
        f.flush()

    @classmethod
    def reopen(cls, path, frames: int) -> "H5MDWriter":
        """Open a trajectory this class wrote to append to it, cut back to its first ``frames``
        frames (``--resume``: the frames after the checkpoint are written again)."""
        import h5py

        self = cls.__new__(cls)
        try:
            self.file = f = h5py.File(path, "a", libver="latest")
        except OSError:
            _clear_writer_flag(path)        # a killed SWMR writer leaves its flag set
            try:
                self.file = f = h5py.File(path, "a", libver="latest")
            except OSError as exc:
                raise InputError(f"{path}: cannot open the trajectory to resume it: {exc}") from None
        groups = [g for g in (_POS, _VEL, _DIS) if g in f]
        if _POS not in f or any(f[g][k].shape[0] < frames for g in groups for k in ("value", "step", "time")):
            f.close()
            raise InputError(f"{path}: holds fewer frames than the checkpoint ({frames}); cannot resume")
        for g in groups:
            for k in ("value", "step", "time"):
                f[g][k].resize(frames, axis=0)
        _, self.n, self.dimension = f[_POS]["value"].shape
        f.swmr_mode = True
        f.flush()
        return self

    def write(self, *, step: int, time: float, positions, discharge: int, velocities=None) -> None:
        positions = np.asarray(positions, dtype=np.float64)
        if positions.shape != (self.n, self.dimension):
            raise ValueError(f"positions have shape {positions.shape}, expected {(self.n, self.dimension)}")
        _append(self.file[_POS], positions, step, time)
        if _VEL in self.file:
            _append(self.file[_VEL], velocities, step, time)
        _append(self.file[_DIS], int(discharge), step, time)
        self.file.flush()

    def close(self) -> None:
        if self.file.id.valid:
            self.file.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def _stored_end(path) -> int | None:
    """The end of the file as its HDF5 superblock records it (at offset 0; versions 0-3), or
    None where it cannot be read."""
    try:
        with open(path, "rb") as fh:
            head = fh.read(64)
    except OSError:
        return None
    if len(head) < 64 or head[:8] != b"\x89HDF\r\n\x1a\n":
        return None
    version = head[8]
    size = head[13] if version < 2 else head[9]             # bytes of an address
    at = {0: 24 + 2 * size, 1: 28 + 2 * size}.get(version, 12 + 2 * size)
    if size not in (4, 8) or at + size > len(head):
        return None
    return int.from_bytes(head[at:at + size], "little")


def open_for_reading(path):
    """``path`` opened read-only with h5py: whole files as they are, one that a run is writing
    (or whose writer was killed) as a SWMR reader. A file cut short is an input error, at once:
    a SWMR reader would wait for its missing end forever (HDF5 retries such reads)."""
    import h5py

    if not os.path.exists(path):          # (h5py's "unable to synchronously open file ... flags = 40")
        raise InputError(f"{path}: no such file")

    def cut_short(stored: int, size: int) -> InputError:
        return InputError(f"{path}: the file is cut short ({size} of its {stored} bytes): not a whole "
                          "HDF5 trajectory (a copy interrupted, or a full disk)")

    try:
        return h5py.File(path, "r")
    except OSError as exc:
        if "truncated" in str(exc):
            stored = _stored_end(path)
            raise cut_short(stored or 0, os.path.getsize(path)) from None
    # open for writing (a run in progress, or one killed): read what its last flush wrote
    stored = _stored_end(path)
    if stored is not None and os.path.getsize(path) < stored:
        raise cut_short(stored, os.path.getsize(path))
    try:
        return h5py.File(path, "r", swmr=True)
    except (OSError, RuntimeError) as exc:                  # swmr opens report some damage so
        raise InputError(f"{path}: cannot open as HDF5: {exc}") from None


def _clear_writer_flag(path) -> None:
    """Rewrite a trajectory whose SWMR writer was killed (its "open for writing" flag still set,
    so HDF5 refuses to open it for writing) as the same objects in a new file. Readers with
    ``swmr=True`` see the file as it was at its last flush, which is what is copied."""
    import h5py

    tmp = f"{path}.recover.tmp"
    src = open_for_reading(path)
    try:
        with src, h5py.File(tmp, "w", libver="latest") as dst:
            for key in src:
                src.copy(src[key], dst, name=key)
            dst.attrs.update(dict(src.attrs))
        os.replace(tmp, path)
    except (OSError, RuntimeError) as exc:
        if os.path.exists(tmp):
            os.remove(tmp)
        raise InputError(f"{path}: cannot open the trajectory to resume it: {exc}") from None


class H5MDTrajectory:
    """Read an H5MD trajectory frame by frame (any writer's, as long as it has position), in d
    and tau: also siloflow's own export in physical units (:func:`write_physical_h5md`), which
    is converted back with its ``/parameters`` ``d_m`` and ``tau_s``.

    >>> traj = H5MDTrajectory("runs/demo/trajectory.h5")    # doctest: +SKIP
    >>> len(traj), traj.dimension, traj[0].positions.shape   # doctest: +SKIP
    """

    def __init__(self, path):
        self.path = str(path)
        self.file = f = open_for_reading(self.path)             # also while a run writes it
        # nm and ps per d and tau, and the axes kept (a 2D run's export pads y): 1, 1, all
        self._length, self._time, self._axes = 1.0, 1.0, slice(None)
        if _POS in f:
            group = "particles/all"
        elif f"{_PHYS}/position" in f:
            group = _PHYS
            self._physical(f)
        else:
            raise InputError(f"{self.path}: not a trajectory (a run directory, an H5MD file or a LAMMPS dump): "
                             f"an HDF5 file without /{_POS}, so not an H5MD trajectory")
        self._pos, self._vel = f"{group}/position", f"{group}/velocity"
        pos = f[self._pos]["value"]
        self.n_frames = min(pos.shape[0], f[self._pos]["step"].shape[0], f[self._pos]["time"].shape[0])
        part = f[group]
        n = pos.shape[1]
        self.ids = part["id"][()] if "id" in part and part["id"].ndim == 1 else np.arange(n)
        self.species = part["species"][()] if "species" in part and part["species"].ndim == 1 \
            else np.zeros(n, dtype=np.int32)
        if group == _PHYS:
            self.dimension = self._dimension_of_physical(f)
            axes = [0, 2] if self.dimension == 2 else [0, 1, 2]
            self._axes = axes
            edges = part["box/edges/value"][0] if "box/edges/value" in part and len(part["box/edges/value"]) \
                else np.full(3, np.nan)
            lower = part["box/lower"][()] if "box/lower" in part else np.zeros(3)
            edges, lower = edges[axes] / self._length, lower[axes] / self._length
        else:
            self.dimension = int(pos.shape[2])
            edges = part["box/edges"][()] if "box/edges" in part else np.full(self.dimension, np.nan)
            lower = part["box/lower"][()] if "box/lower" in part else np.zeros(self.dimension)
        self.box = np.stack([lower, lower + edges], axis=1)
        self.has_velocities = self._vel in f
        self.has_discharge = _DIS in f
        self.times = f[self._pos]["time"][: self.n_frames] / self._time
        self.steps = f[self._pos]["step"][: self.n_frames]
        # what Frame would refuse mid-analysis (a traceback there), named here with the file
        for name, arr in (("id", self.ids), ("species", self.species)):
            if len(arr) != n:
                raise InputError(f"{self.path}: /{group}/{name} holds {len(arr)} values for {n} particles")
        if not np.all(np.isfinite(self.times)):
            raise InputError(f"{self.path}: /{self._pos}/time holds a value that is not a finite number")

    def _physical(self, f) -> None:
        """Scales of siloflow's physical-units export, or an input error saying what it is."""
        attrs = f["parameters"].attrs if "parameters" in f else {}
        try:
            d_m, tau_s = float(attrs["d_m"]), float(attrs["tau_s"])
        except (KeyError, TypeError, ValueError):
            d_m = tau_s = float("nan")
        units = (f[f"{_PHYS}/position/value"].attrs.get("unit"), f[f"{_PHYS}/position/time"].attrs.get("unit"))
        units = tuple(u.decode() if isinstance(u, bytes) else u for u in units)
        if not (np.isfinite(d_m) and d_m > 0 and np.isfinite(tau_s) and tau_s > 0) or \
                units != (PHYSICAL_UNITS["length"], PHYSICAL_UNITS["time"]):
            raise InputError(f"{self.path}: an H5MD file in physical units (/{_PHYS}) without siloflow's "
                             "/parameters d_m and tau_s and nm/ps unit attributes to convert it back to d and "
                             "tau; analyse the run folder (or its trajectory.h5) instead")
        self._length, self._time = d_m * 1e9, tau_s * 1e12

    @staticmethod
    def _dimension_of_physical(f) -> int:
        """2 where the export padded a 2D run (its /parameters say so), else 3, as written."""
        dim = f["parameters"].attrs.get("dimension") if "parameters" in f else None
        return 3 if dim is None else int(dim)

    @property
    def scenario_text(self) -> str:
        return str(self.file["parameters"].attrs.get("scenario", "")) if "parameters" in self.file else ""

    @property
    def model(self) -> str | None:
        """The model that wrote the file ("void", "spot", "dem"), from its resolved scenario; None
        where it has none (another writer's file)."""
        import tomllib

        try:
            model = tomllib.loads(self.scenario_text).get("model")
        except tomllib.TOMLDecodeError:
            return None
        return model if isinstance(model, str) else None

    def discharge(self) -> tuple[np.ndarray, np.ndarray]:
        """Times and cumulative discharge counts (zeros where the file records none: ``has_discharge``)."""
        if _DIS not in self.file:
            return self.times, np.zeros(self.n_frames, dtype=np.int64)
        g = self.file[_DIS]
        n = min(g["value"].shape[0], g["time"].shape[0])
        return g["time"][:n] / self._time, g["value"][:n]

    def __len__(self) -> int:
        return self.n_frames

    def __getitem__(self, index):
        """Frame ``index``, or a list of frames for a slice (as :class:`~siloflow.io.lammps_dump.LammpsDump`)."""
        if isinstance(index, slice):
            return [self[i] for i in range(*index.indices(self.n_frames))]
        import operator
        try:
            index = operator.index(index)
        except TypeError:
            raise TypeError(f"frame index must be an integer or a slice, not {type(index).__name__}") from None
        given = index
        if index < 0:
            index += self.n_frames
        if not 0 <= index < self.n_frames:
            raise IndexError(f"frame {given} out of range ({self.n_frames} frames: 0..{self.n_frames - 1}, "
                             f"or -{self.n_frames}..-1 from the end)")
        if not self.file.id.valid:
            raise ValueError(f"{self.path}: the trajectory is closed")
        pos = self.file[self._pos]["value"][index][:, self._axes]
        vel = self.file[self._vel]["value"][index][:, self._axes] if self.has_velocities else None
        if self._length != 1.0 or self._time != 1.0:                # physical units: back to d, tau
            pos = pos / self._length
            vel = None if vel is None else vel * (self._time / self._length)
        self._check_finite(index, pos, vel)
        return Frame(step=int(self.steps[index]), time=float(self.times[index]),
                     positions=pos, ids=self.ids, species=self.species,
                     box=self.box, velocities=vel)

    def __iter__(self):
        for i in range(self.n_frames):
            yield self[i]

    def _check_finite(self, index: int, pos: np.ndarray, vel: np.ndarray | None) -> None:
        """Refuse what no analysis can take: an infinite coordinate, or a particle NaN in some
        axes only (NaN in every axis is a particle that has left, as H5MDWriter writes it), and a
        present particle's velocity that is not finite."""
        gone = np.isnan(pos).all(axis=1)
        bad = ~np.isfinite(pos) & ~gone[:, None]
        what = "position"
        if not bad.any() and vel is not None:
            bad = ~np.isfinite(vel) & ~gone[:, None]
            what = "velocity"
        if not bad.any():
            return
        row, axis = np.argwhere(bad)[0]
        value = float((pos if what == "position" else vel)[row, axis])
        axes = "xz" if self.dimension == 2 else "xyz"
        why = repr(value) if not np.isnan(value) else "NaN, for a particle that is present" if what == "velocity" \
            else "NaN in some axes only (a particle that has left is NaN in every axis)"
        raise InputError(f"{self.path}: frame {index} (step {int(self.steps[index])}, t = {float(self.times[index]):.6g}): "
                         f"particle id {int(self.ids[row])} has a non-finite {what} in {axes[axis]}: {why}")

    def close(self) -> None:
        self.file.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


#: The particle group of :func:`write_physical_h5md` (the name MDAnalysis looks for).
_PHYS = "particles/trajectory"
#: Units the MDAnalysis H5MD reader knows, in which :func:`write_physical_h5md` writes.
PHYSICAL_UNITS = {"length": "nm", "time": "ps", "velocity": "nm ps-1"}


def write_physical_h5md(trajectory, path, *, d_m: float, tau_s: float, scenario_text: str = "") -> str:
    """The trajectory as an H5MD 1.1 file in physical units, for MDAnalysis and other MD tools.

    Our own ``trajectory.h5`` is in d and tau, which have no unit strings MDAnalysis accepts,
    so it cannot open it with its default ``convert_units=True``. This export converts with the
    particle diameter ``d_m`` (m) and ``tau_s`` (s): positions in nm, times in ps, velocities
    in nm/ps, each with its ``unit`` attribute; positions are 3D (a 2D run's ``(x, z)`` becomes
    ``(x, 0, z)``), the box is a time-dependent ``edges`` element, and the particle group is
    ``/particles/trajectory`` (the name MDAnalysis looks for). Particles that left are NaN in
    every axis. ``/parameters`` holds ``d_m``, ``tau_s``, the run's ``dimension`` and, where
    ``trajectory`` is an H5MD file, its other parameters (density, model), so that
    :class:`H5MDTrajectory` reads the file back in d and tau.

    >>> import MDAnalysis as mda                                              # doctest: +SKIP
    >>> u = mda.Universe("runs/demo/dem/trajectory.h5md")                      # doctest: +SKIP
    """
    import h5py

    nm, ps = d_m * 1e9, tau_s * 1e12
    first = trajectory[0]
    n, dim = first.positions.shape
    def pad(a):
        if dim == 3:
            return a
        out = np.insert(a, 1, 0.0, axis=1)
        out[np.isnan(a).any(axis=1)] = np.nan         # a particle that left: NaN in y too, not 0
        return out
    source = getattr(trajectory, "file", None)
    params = {k: v for k, v in source["parameters"].attrs.items()} if source is not None and "parameters" in source else {}
    box = np.asarray(first.box, dtype=np.float64)
    lower = box[:, 0] if dim == 3 else np.array([box[0, 0], -0.5, box[1, 0]])
    edges = (box[:, 1] - box[:, 0]) if dim == 3 else np.array([box[0, 1] - box[0, 0], 1.0, box[1, 1] - box[1, 0]])
    # Ctrl-C between frames: inside h5py it may land in a callback that swallows it
    with atomic_path(path) as tmp, deferred_interrupt() as check, h5py.File(tmp, "w") as f:
        part, b = _header(f, "trajectory", 3)
        # the H5MD units module (1.0): the unit attributes below are SI symbols and prefixes
        units = f["h5md"].create_group("modules/units")
        units.attrs["version"] = np.array([1, 0], dtype=np.int32)
        units.attrs["system"] = np.bytes_("SI")
        _element(b, "edges", (3,), np.float64)
        b["edges/value"].attrs["unit"] = PHYSICAL_UNITS["length"]
        b["edges/time"].attrs["unit"] = PHYSICAL_UNITS["time"]
        b.create_dataset("lower", data=lower * nm).attrs["unit"] = PHYSICAL_UNITS["length"]
        part.create_dataset("id", data=np.asarray(first.ids, dtype=np.int64))
        part.create_dataset("species", data=np.asarray(first.species, dtype=np.int32))
        _element(part, "position", (n, 3), np.float64)
        vel = first.velocities is not None
        if vel:
            _element(part, "velocity", (n, 3), np.float64)
        for name, unit in (("position", "length"), ("velocity", "velocity")):
            if name in part:
                part[name]["value"].attrs["unit"] = PHYSICAL_UNITS[unit]
                part[name]["time"].attrs["unit"] = PHYSICAL_UNITS["time"]
        params.update({"scenario": scenario_text, "d_m": d_m, "tau_s": tau_s, "dimension": np.int32(dim),
                       "units": "positions nm, times ps, velocities nm/ps"})
        f.create_group("parameters").attrs.update(params)
        for frame in trajectory:
            check()
            if frame.positions.shape != (n, dim) or not np.array_equal(frame.ids, first.ids):
                # (LAMMPS dumps whose atoms come and go: H5MD rows are the same particles throughout)
                paths = getattr(trajectory, "paths", None) or [getattr(trajectory, "path", "the trajectory")]
                more = f" (and {len(paths) - 1} more dumps)" if len(paths) > 1 else ""
                raise InputError(f"{paths[0]}{more}: the frame at step "
                                 f"{frame.step} holds other particles than the first ({len(frame.ids)}, not {n}): "
                                 "an H5MD export needs the same particles in every frame (export the run's "
                                 "trajectory.h5, or a dump written with --constant-n)")
            t = float(frame.time) * ps
            _append(part["position"], pad(frame.positions) * nm, frame.step, t)
            if vel:
                _append(part["velocity"], pad(frame.velocities) * (nm / ps), frame.step, t)
            _append(b["edges"], edges * nm, frame.step, t)
    return str(path)
