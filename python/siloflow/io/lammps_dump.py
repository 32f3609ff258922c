"""LAMMPS and LIGGGHTS text dumps: the export OVITO, VMD and MDAnalysis read, and an input format.

We write one canonical layout (docs/formats.md, "LAMMPS text dumps"): no ``ITEM: UNITS`` or
``ITEM: TIME``, because MDAnalysis rejects them, and velocity columns only where the model has
velocities (DEM; void and spot frames have none, and zeros would look like data). The time of
each frame goes instead into a sidecar, ``DUMP.siloflow.json`` (the step and time of every
frame: spot and void runs step by events, at uneven times), which this reader uses, so a dump
siloflow wrote analyses like its H5MD with no ``--timestep``. A dump exported from a run's H5MD
also gets in its sidecar what the analysis takes from that file and the dump cannot say: the
container (``geometry``: the model, fill height, orifice, width and depth), the physical scale
(``units``: d_m, density_kg_m3, tau_s) and the discharge the run recorded (``discharge``), so
that it analyses like the run. ``constant_n=True`` writes every particle in every frame, those
that left parked below the floor (MDAnalysis needs a fixed atom count); the sidecar names the
parking height, and this reader turns them back into NaN.
Atom ids are siloflow's plus one (LAMMPS's start at 1), and every frame's box reaches
``FLOOR_REACH`` below the floor, so that it is the same box in every frame; the sidecar records
both, and this reader undoes them. A sidecar may also hold ``box``, the container's bounds
where the dump's box is wider (``siloflow run --engine lammps`` writes one beside each dump of
its deck, whose box has a margin of 1 d round the container and reaches 2 d below the floor,
:func:`write_sidecar`); the reader gives the frames that box. We read the variants real runs
produce, so users can analyse their own simulations: ``ITEM: UNITS``/``ITEM: TIME`` blocks,
any boundary flags, triclinic boxes, columns in any order, wrapped, unwrapped or scaled
coordinates, ``radius`` or ``diameter``. Dumps list atoms in arbitrary order, so frames come back sorted by id.

    >>> traj = LammpsDump(["dump.0", "dump.1000"], timestep=1e-4)   # doctest: +SKIP
    >>> traj[-1].positions.shape                                     # doctest: +SKIP
    (4800, 2)
"""

from __future__ import annotations

import dataclasses
import io
import mmap
import operator
import os
from collections.abc import Sequence
from dataclasses import dataclass, fields
from typing import Iterable, Iterator

import numpy as np

from siloflow.errors import InputError
from siloflow.interrupt import check_requested
from siloflow.io.atomic import atomic_path, write_json
from siloflow.io.source import UNIT_SCALES, Geometry
from siloflow.io.trajectory import Frame

# 12 significant digits round-trip to ~1e-12 relative, in files about a quarter smaller than %.17g.
_FLOAT = "%.12g"
_COLUMNS = ("id", "type", "x", "y", "z", "vx", "vy", "vz", "radius")
_STILL = ("id", "type", "x", "y", "z", "radius")         # frames without velocities
SIDECAR = ".siloflow.json"
#: A deck's sidecar, for all its dumps: FAMILY_PREFIX + STEM + ".json" (:func:`family_sidecar`).
FAMILY_PREFIX = "siloflow-"
#: Particles that left, in a constant-N dump, sit this far below the lowest point of the box.
PARK_BELOW = 10.0
#: How far below the floor every frame's box reaches, so that the box (and a constant-N dump's
#: parking height) is the same in every frame: centres in the orifice are above it (DEM removes
#: a particle one diameter below the floor, the spot model at the floor). MDAnalysis measures
#: positions from the box's corner, so a box that moved would move every particle with it.
FLOOR_REACH = 2.0
#: LAMMPS atom ids start at 1: a dump writes siloflow's id + 1 (the sidecar says so).
ID_OFFSET = 1
_CHUNK_ROWS = 65536
# Per axis, the column forms we accept, in order of preference, and whether each is scaled to
# the box (xs = (x - xlo) / (xhi - xlo)).
_COORDINATE_FORMS = (("", False), ("u", False), ("s", True), ("su", True))


# --------------------------------------------------------------------------- writing


def write_dump(frames: Iterable[Frame], path: str | os.PathLike, *, constant_n: bool = False,
               run: dict | None = None) -> str:
    """Write frames, concatenated, to one text dump with the canonical header and its time
    sidecar ``PATH.siloflow.json``; returns the path.

    Only present (non-NaN) particles are written, as LAMMPS would after deleting lost atoms,
    unless ``constant_n``: then every particle, those that left at ``PARK_BELOW`` d under the
    box. 2D frames ``(x, z)`` become ``x 0 z`` in a box one d thick, so the vertical axis stays
    z. The box reaches below the floor far enough to hold the centres already in the orifice.

    ``run``: :func:`~siloflow.io.source.run_record` of the H5MD trajectory the frames come from,
    whose container, units and discharge go into the sidecar; without it the sidecar has times
    only.
    """
    path = os.fspath(path)
    steps, times, dims, park, floor = [], [], set(), None, None
    boxes, raised = set(), False
    with atomic_path(path) as tmp:                   # written whole, then renamed: never half a dump
        try:
            fh = open(tmp, "w", encoding="ascii")
        except OSError as exc:
            raise InputError(f"{path}: cannot write: {exc.strerror or exc}") from None
        with fh:
            for frame in frames:
                check_requested()            # (h5py's reads may swallow the KeyboardInterrupt itself)
                here, top = _write_frame(fh, frame, constant_n)
                box = np.asarray(frame.box, dtype=np.float64)
                floor = float(box[-1, 0]) if floor is None else floor
                park = here if park is None or here is None else max(park, here)
                steps.append(int(frame.step))
                times.append(float(frame.time))
                dims.add(frame.dimension)
                boxes.add(tuple(map(tuple, box)))
                raised |= top > box[-1, 1]
    # a box raised to hold a bed above the container: the sidecar keeps the container's
    container = None
    if raised and len(boxes) == 1 and len(dims) == 1:
        b = np.array(boxes.pop())
        container = b if len(b) == 3 else np.array([b[0], (-0.5, 0.5), b[1]])
    write_sidecar(path, steps, times, dimension=dims.pop() if len(dims) == 1 else None, constant_n=constant_n,
                  parked_below_z=park, id_offset=ID_OFFSET, floor_z=floor, box=container, run=run)
    return path


#: What a sidecar's ``geometry`` holds: io.source.Geometry's fields, and whether each may be null.
GEOMETRY_KEYS = {f.name: "None" in str(f.type) for f in fields(Geometry)}
#: What its ``units`` hold: io.source.Units's scales.
UNIT_KEYS = UNIT_SCALES


def write_sidecar(path: str | os.PathLike, steps: Sequence[int], times: Sequence[float], *,
                  dimension: int | None, constant_n: bool = False, parked_below_z: float | None = None,
                  id_offset: int = ID_OFFSET, floor_z: float | None = None,
                  box: Sequence[Sequence[float]] | None = None, run: dict | None = None) -> str:
    """Write ``PATH.siloflow.json`` beside the dump ``path``: the step and time of each of its
    frames and what the dump's box does not say; returns the sidecar's path.

    ``floor_z``: the container's floor (the dump's box reaches below it); ``box``: the
    container's bounds ``[[xlo, xhi], [ylo, yhi], [zlo, zhi]]`` in the dump's axes (y from -0.5
    to 0.5 for a 2D frame), for dumps whose box is wider than the container; the reader gives
    the frames this box. ``run``: :func:`~siloflow.io.source.run_record` of the run the frames
    come from; its ``geometry``, ``units``, ``discharge`` and ``transient`` are written as they are. Readers
    before ``box`` and ``run`` ignore them (the format stays version 1).
    """
    path = os.fspath(path)
    side = {"format": "siloflow dump sidecar", "version": 1, "dump": os.path.basename(path),
            "dimension": dimension, "constant_n": constant_n, "parked_below_z": parked_below_z,
            "id_offset": id_offset, "floor_z": floor_z, "steps": [int(s) for s in steps],
            "times": [float(t) for t in times]}
    return _save_sidecar(path + SIDECAR, side, box, run)


def _save_sidecar(target: str, side: dict, box, run: dict | None) -> str:
    """Write the sidecar ``side`` to ``target``, with the container's ``box`` and the ``run``'s
    record where given; returns ``target``."""
    if box is not None:
        side["box"] = [[float(lo), float(hi)] for lo, hi in box]
    for key in ("geometry", "units", "discharge", "transient"):
        if run and run.get(key) is not None:
            side[key] = run[key]
    try:
        write_json(target, side)
    except OSError as exc:
        raise InputError(f"{target}: cannot write: {exc.strerror or exc}") from None
    return target


def family_sidecar(path: str | os.PathLike) -> str | None:
    """The sidecar of a family of dumps that one deck writes, ``siloflow-STEM.json`` beside the
    dumps ``STEM.STEP`` (``dump silo all custom N dump.silo.*``; a name the dumps' own wildcard
    does not match, so OVITO's ``dump.silo.*`` loads the dumps alone), or None where the file's
    name ends in no step."""
    head, name = os.path.split(os.fspath(path))
    stem, _, step = name.rpartition(".")
    return os.path.join(head, FAMILY_PREFIX + stem + ".json") if stem and step.isdigit() else None


def write_family_sidecar(stem: str | os.PathLike, *, timestep: float, dimension: int, id_offset: int = 0,
                         floor_z: float | None = None, box: Sequence[Sequence[float]] | None = None,
                         run: dict | None = None) -> str:
    """Write ``siloflow-STEM.json`` (:func:`family_sidecar`), the sidecar of every dump
    ``STEM.STEP`` a deck will write (``siloflow lammps export``): a frame's time is its step times
    ``timestep``, and ``box``, ``floor_z`` and ``run`` are as :func:`write_sidecar`'s. A dump's own
    sidecar wins over it; returns its path."""
    if not (isinstance(timestep, (int, float)) and np.isfinite(timestep) and timestep > 0):
        raise ValueError(f"timestep must be a positive number, not {timestep!r}")
    stem = os.fspath(stem)
    side = {"format": "siloflow dump sidecar", "version": 1, "dump": os.path.basename(stem) + ".*",
            "dimension": dimension, "constant_n": False, "parked_below_z": None, "id_offset": id_offset,
            "floor_z": floor_z, "steps": [], "times": [], "timestep": float(timestep)}
    return _save_sidecar(family_sidecar(stem + ".0"), side, box, run)


def format_rows(table: np.ndarray, row_format: str) -> Iterator[str]:
    """Text of the rows of a 2D array, one ``%`` operation per chunk of rows.

    Formatting a chunk at once keeps the per-row work in C, unlike ``numpy.savetxt``'s Python
    loop over rows; chunking bounds the memory the intermediate tuple takes.
    """
    for start in range(0, len(table), _CHUNK_ROWS):
        block = table[start:start + _CHUNK_ROWS]
        yield (row_format * len(block)) % tuple(block.ravel().tolist())


def _write_frame(fh, frame: Frame, constant_n: bool = False) -> tuple[float | None, float]:
    """One frame; returns the height particles that left are parked at (constant_n) or None,
    and the top of the box written."""
    table, box, columns, park = _atom_table(frame, constant_n)
    fh.write(f"ITEM: TIMESTEP\n{int(frame.step)}\nITEM: NUMBER OF ATOMS\n{len(table)}\n"
             "ITEM: BOX BOUNDS ff ff fm\n")
    for lo, hi in box:
        fh.write(f"{_FLOAT % lo} {_FLOAT % hi}\n")
    fh.write(f"ITEM: ATOMS {' '.join(columns)}\n")
    row = "%d %d " + " ".join([_FLOAT] * (len(columns) - 2)) + "\n"
    for text in format_rows(table, row):
        fh.write(text)
    return park, float(box[2, 1])


def _atom_table(frame: Frame, constant_n: bool = False):
    """The particles as rows of the frame's columns, the box as three (lo, hi) rows, the
    column names, and the parking height (constant_n) or None."""
    dimension = frame.dimension
    if dimension not in (2, 3):
        raise ValueError(f"frame positions must have 2 or 3 columns, not {dimension}")
    axes = [0, 2] if dimension == 2 else [0, 1, 2]
    columns = _COLUMNS if frame.velocities is not None else _STILL
    keep = frame.present if not constant_n else np.ones(len(frame.ids), dtype=bool)
    table = np.zeros((int(keep.sum()), len(columns)))
    table[:, 0] = np.asarray(frame.ids)[keep] + ID_OFFSET
    table[:, 1] = np.asarray(frame.species)[keep] + 1  # LAMMPS atom types start at 1
    table[:, [2 + a for a in axes]] = frame.positions[keep]
    if frame.velocities is not None:
        table[:, [5 + a for a in axes]] = frame.velocities[keep]
    radius = frame.radii()[keep]
    table[:, -1] = radius
    box = np.asarray(frame.box, dtype=np.float64)
    if dimension == 2:
        box = np.array([box[0], (-0.5, 0.5), box[1]])
    else:
        box = box.copy()
    present = frame.present[keep]
    box[2, 0] -= FLOOR_REACH               # centres already in the orifice are below the floor
    if present.any():                       # (deeper ones, from other codes: this frame reaches them)
        box[2, 0] = min(box[2, 0], float(np.min(table[present, 4])))
        # and up to the highest particle: a reinserting run's bed may rise above the container's
        # fill height (the declared box must hold every particle: OVITO, MDAnalysis)
        box[2, 1] = max(box[2, 1], float(np.max(table[present, 4] + radius[present])))
    park = None
    if constant_n:
        park = box[2, 0] - PARK_BELOW
        gone = ~present
        table[gone, 2:5] = (0.0, 0.0, park)
        table[np.ix_(gone, range(5, len(columns) - 1))] = 0.0
        box[2, 0] = park - 1.0
    return table, box, columns, park


# --------------------------------------------------------------------------- reading


class LammpsDump(Sequence):
    """Frames of one or more LAMMPS/LIGGGHTS text dumps, in timestep order, read on access.

    The files are indexed once (byte offset and line of each frame, step, time) so that
    ``dump[k]`` parses one frame only, and format errors in the frame headers or atom counts
    surface at construction, before any analysis writes output.

    Args:
        paths: dump files, each holding one or several frames.
        timestep: tau per step, for dumps without ``ITEM: TIME``; None means time = step.
        dimension: 2 returns positions ``(x, z)``, 3 ``(x, y, z)``; None infers 2 when every
            y of the first frame is exactly 0 (as :func:`write_dump` writes 2D frames).
    """

    def __init__(self, paths: Sequence[str | os.PathLike] | str | os.PathLike, *,
                 timestep: float | None = None, dimension: int | None = None):
        if isinstance(paths, (str, os.PathLike)):
            paths = [paths]
        self.paths = [os.fspath(p) for p in paths]
        if not self.paths:
            raise InputError("no LAMMPS dump files given")
        if dimension not in (None, 2, 3):
            raise ValueError(f"dimension must be 2, 3 or None, not {dimension!r}")
        if timestep is not None and not (isinstance(timestep, (int, float)) and not isinstance(timestep, bool)
                                         and np.isfinite(timestep) and timestep > 0):
            raise ValueError(f"timestep must be a positive finite time per step (tau) or None, not {timestep!r}")
        self.timestep = timestep
        self.sidecars = {p: _read_sidecar(p) for p in self.paths}
        entries = []
        for path in self.paths:
            found = _index_file(path)
            side = self.sidecars[path]
            # the k-th frame of a file takes its sidecar's k-th time: an event model's frames
            # may share a step (no event between two snapshots), so the step alone is ambiguous
            if side is not None and [e.step for e in found] == side["steps"]:
                found = [dataclasses.replace(e, side_time=t) for e, t in zip(found, side["time_list"])]
            entries += found
        self._entries = sorted(entries, key=lambda e: e.step)  # stable: ties keep file order
        self._check_repeats()
        self._dimension = dimension if dimension is not None else self._infer_dimension()

    def _check_repeats(self) -> None:
        """Refuse a frame given twice: a timestep that comes again at the same time (a dump
        concatenated with itself, or a glob matching two copies), which would make intervals of
        zero length. An event model's frames may share a step at different times (no event
        between two snapshots: the sidecar's or ITEM: TIME's times tell them apart), and are kept."""
        for a, b in zip(self._entries, self._entries[1:]):
            if a.step != b.step or self._time(a) != self._time(b):
                continue
            where = f"line {a.line}" if a.path == b.path else f"{a.path}:{a.line}"
            own = [e.time if e.time is not None else self._sidecar_time(e) for e in (a, b)]
            if self.timestep is not None and None not in own and own[0] != own[1]:
                raise InputError(f"{b.path}:{b.line}: the frame at timestep {b.step} and the one at {where} share "
                                 f"this step, and with --timestep {self.timestep:g} the same time, "
                                 f"t = {self._time(b):.6g}, though {'ITEM: TIME' if b.time is not None else 'the sidecar'} "
                                 "gives them different times: leave --timestep out to use those")
            raise InputError(f"{b.path}:{b.line}: timestep {b.step} comes again (t = {self._time(b):.6g}), as the frame "
                             f"at {where}: each frame must come once, in time order (a dump concatenated with "
                             "itself, or the same frames in two files?)")

    @property
    def dimension(self) -> int:
        return self._dimension

    @property
    def n_frames(self) -> int:
        return len(self._entries)

    def __len__(self) -> int:
        return len(self._entries)

    def __getitem__(self, index):
        if isinstance(index, slice):
            return [self._read(entry, self._dimension) for entry in self._entries[index]]
        try:
            k = operator.index(index)
        except TypeError:
            raise TypeError(f"frame index must be an integer or a slice, "
                            f"not {type(index).__name__}") from None
        if not -len(self) <= k < len(self):
            raise IndexError(f"frame {k} out of range for {len(self)} frames")
        return self._read(self._entries[k], self._dimension)

    def close(self) -> None:
        """Nothing to release (each frame is read from its file on access); as the H5MD reader's."""

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def __iter__(self) -> Iterator[Frame]:
        for entry in self._entries:
            yield self._read(entry, self._dimension)

    def __repr__(self) -> str:
        return (f"LammpsDump({len(self)} frames from {len(self.paths)} files, "
                f"dimension={self._dimension})")

    def _infer_dimension(self) -> int:
        for entry in self._entries:
            frame = self._read(entry, 3)
            if len(frame.ids):
                return 2 if bool(np.all(frame.positions[:, 1] == 0.0)) else 3
        return 3

    @property
    def geometry_known(self) -> bool:
        """Whether every file's sidecar gives the container (its floor, or its whole box), so
        that the frames' box is the container's rather than the dump's box, which may reach
        below the floor and beyond the walls."""
        return all(side is not None and (side["floor_z"] is not None or side["box"] is not None)
                   for side in self.sidecars.values())

    @property
    def recorded(self) -> dict:
        """What the sidecars record of the run the dumps come from: ``geometry`` and ``units``
        (dicts, from the first sidecar that has them, else None) and ``discharge`` (times and
        cumulative counts, in step order, from every sidecar that has it, else None; the times
        are ``step * timestep`` where ``timestep`` is given, as the frames' are)."""
        sides = [s for s in self.sidecars.values() if s is not None]
        out = {key: next((s[key] for s in sides if s[key] is not None), None) for key in ("geometry", "units", "transient")}
        seen = {}
        for s in sides:
            if s["discharge"] is not None:
                seen.update(zip(s["discharge"][0], zip(*s["discharge"][1:])))   # a step twice: once
        out["discharge"] = None
        if seen:
            steps = sorted(seen)
            times = [s * self.timestep if self.timestep is not None else seen[s][0] for s in steps]
            out["discharge"] = (np.array(times), np.array([seen[s][1] for s in steps], dtype=np.int64))
        return out

    def timestep_conflict(self, timestep: float) -> tuple[int, float] | None:
        """The step and sidecar time of the first frame whose time ``step * timestep`` differs
        from the time its sidecar records (by more than 1e-9 relative), or None."""
        for e in self._entries:
            t = self._sidecar_time(e) if e.time is None else None
            if t is not None and abs(e.step * timestep - t) > 1e-9 * max(abs(t), abs(e.step * timestep)):
                return e.step, t
        return None

    @property
    def times(self) -> np.ndarray:
        """Each frame's time, from the index alone (no frame is read)."""
        return np.array([self._time(e) for e in self._entries])

    @property
    def time_known(self) -> bool:
        """Whether every frame's time is known (ITEM: TIME, a sidecar or ``timestep``); else
        frames are one tau per step apart, which is almost never right."""
        return self.timestep is not None or all(
            e.time is not None or self._sidecar_time(e) is not None for e in self._entries)

    def _sidecar_time(self, entry: _Entry) -> float | None:
        if entry.side_time is not None:
            return entry.side_time
        side = self.sidecars.get(entry.path)
        if side is None:
            return None
        t = side["times"].get(entry.step)
        return entry.step * side["timestep"] if t is None and side["timestep"] is not None else t

    def _time(self, entry: _Entry) -> float:
        if entry.time is not None:
            return entry.time
        if self.timestep is not None:          # the caller's word wins over the sidecar
            return entry.step * self.timestep
        t = self._sidecar_time(entry)
        return t if t is not None else float(entry.step)

    def _read(self, entry: _Entry, dimension: int) -> Frame:
        try:
            with open(entry.path, "rb") as fh:
                fh.seek(entry.begin)
                data = fh.read(entry.end - entry.begin)
        except OSError as exc:
            raise InputError(f"{entry.path}: cannot read: {exc.strerror or exc}") from None
        lines = _Lines(entry.path, data, entry.line)
        header = _parse_header(lines)
        table = _parse_atoms(entry.path, data[lines.pos:], lines.line, header)
        frame = _to_frame(header, table, dimension, self._time(entry))
        if len(frame.ids) > 1 and np.any(frame.ids[1:] == frame.ids[:-1]):   # (sorted by id: a repeat is adjacent)
            _check_ids(entry.path, table, lines.line, header)
        side = self.sidecars.get(entry.path)
        if side is not None and side["parked_below_z"] is not None:     # constant-N: back to NaN
            frame.positions[frame.positions[:, -1] <= side["parked_below_z"] + 1e-9] = np.nan
        if side is not None and side["id_offset"]:                       # siloflow's own ids again
            frame.ids -= side["id_offset"]
        if side is not None and side["box"] is not None:                 # the container's box
            axes = [0, 2] if dimension == 2 else [0, 1, 2]
            frame.box = side["box"][axes].copy()
        if side is not None and side["floor_z"] is not None:             # the box as the run had it
            frame.box[-1, 0] = side["floor_z"]
        return frame


def _read_sidecar(path: str) -> dict | None:
    """The times siloflow wrote beside its dump, or for the deck that writes it
    (:func:`family_sidecar`); None if there is no sidecar."""
    import json

    side = path + SIDECAR
    if not os.path.exists(side):
        side = family_sidecar(path)
        if side is None or not os.path.exists(side):
            return None
    try:
        with open(side, encoding="utf-8") as fh:
            data = json.load(fh)
        if data.get("format") != "siloflow dump sidecar" or len(data["steps"]) != len(data["times"]):
            raise ValueError("not a siloflow dump sidecar")
        box = data.get("box")
        if box is not None:
            box = np.array(box, dtype=np.float64)
            if box.shape != (3, 2) or not np.all(np.isfinite(box)) or np.any(box[:, 1] < box[:, 0]):
                raise ValueError("box must be three finite [lo, hi] pairs")
        timestep = data.get("timestep")
        if timestep is not None:
            timestep = _finite(timestep, "timestep")
            if timestep <= 0:
                raise ValueError(f"timestep must be positive, not {timestep}")
        return {"times": {int(s): float(t) for s, t in zip(data["steps"], data["times"])}, "timestep": timestep,
                "steps": [int(s) for s in data["steps"]], "time_list": [float(t) for t in data["times"]],
                "parked_below_z": data.get("parked_below_z"), "id_offset": int(data.get("id_offset", 0)),
                "floor_z": data.get("floor_z"), "box": box, "geometry": _sidecar_geometry(data.get("geometry")),
                "units": _sidecar_units(data.get("units")), "discharge": _sidecar_discharge(data.get("discharge")),
                "transient": _sidecar_transient(data.get("transient"))}
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise InputError(f"{side}: unreadable time sidecar of {path} ({exc}); delete it and give --timestep") from None


def _finite(value, what: str) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not np.isfinite(value):
        raise ValueError(f"{what} must be a finite number, not {value!r}")
    return float(value)


def _sidecar_geometry(geo) -> dict | None:
    """A sidecar's ``geometry``, checked (None where it has none); keys we do not know are left out."""
    if geo is None:
        return None
    if not isinstance(geo, dict):
        raise ValueError("geometry must be an object")
    out = {}
    for key, nullable in GEOMETRY_KEYS.items():
        value = geo.get(key)
        if value is None and nullable:
            out[key] = None
        elif key in ("orifice_shape", "model", "name"):
            if not isinstance(value, str):
                raise ValueError(f"geometry.{key} must be a string, not {value!r}")
            out[key] = value
        else:
            out[key] = _finite(value, f"geometry.{key}")
    if out["dimension"] not in (2, 3) or out["width"] <= 0 or out["fill_height"] <= 0:
        raise ValueError("geometry needs dimension 2 or 3 and a positive width and fill_height")
    out["dimension"] = int(out["dimension"])
    return out


def _sidecar_units(units) -> dict | None:
    if units is None:
        return None
    if not isinstance(units, dict):
        raise ValueError("units must be an object")
    out = {k: None if units.get(k) is None else _finite(units[k], f"units.{k}") for k in UNIT_KEYS}
    if any(v is not None and v <= 0 for v in out.values()):
        raise ValueError("units must be positive")
    return out


def _sidecar_transient(value) -> float | None:
    """A sidecar's ``transient`` (the run's start-up, tau), checked; None where it has none."""
    if value is None:
        return None
    value = _finite(value, "transient")
    if value <= 0:
        raise ValueError(f"transient must be positive, not {value}")
    return value


def _sidecar_discharge(dis) -> tuple[list[int], list[float], list[int]] | None:
    if dis is None:
        return None
    steps, times, values = dis["steps"], dis["times"], dis["values"]
    if not len(steps) == len(times) == len(values):
        raise ValueError("discharge steps, times and values differ in length")
    return [int(s) for s in steps], [_finite(t, "discharge.times") for t in times], [int(v) for v in values]


@dataclass(frozen=True)
class _Entry:
    """Where one frame lies: enough to seek to it and to number its lines in errors."""

    path: str
    begin: int  # byte offset of its first line (ITEM: UNITS, ITEM: TIME or ITEM: TIMESTEP)
    end: int  # byte offset just past its last atom line
    line: int  # 1-based line number of its first line
    step: int
    time: float | None  # from ITEM: TIME
    side_time: float | None = None  # this frame's time in its file's sidecar (by position)


@dataclass
class _Header:
    step: int
    time: float | None
    n_atoms: int
    box: np.ndarray  # (3, 2) lo, hi; tilt factors dropped
    names: list[str]  # the ITEM: ATOMS columns
    columns: dict[str, int]  # column name -> index (first occurrence)


class _Lines:
    """Reads header lines one at a time, keeping the 1-based number of the next line."""

    def __init__(self, path: str, data, line: int = 1):
        self.path, self.data, self.pos, self.line = path, data, 0, line

    def error(self, line: int, what: str) -> InputError:
        return InputError(f"{self.path}:{line}: {what}")

    def next(self, expected: str) -> tuple[int, str]:
        """The next line's number and stripped text; running out of file is an error."""
        if self.pos >= len(self.data):
            raise self.error(self.line, f"file ends where {expected} was expected")
        newline = self.data.find(b"\n", self.pos)
        if newline < 0:
            newline = len(self.data)
        text = self.data[self.pos:newline].decode("latin-1").strip()
        self.pos = newline + 1
        self.line += 1
        return self.line - 1, text

    def item(self, item: str) -> str:
        """The next line, which must be ``item`` (possibly followed by arguments)."""
        number, text = self.next(item)
        self.expect(number, text, item)
        return text

    def expect(self, number: int, text: str, item: str) -> None:
        if text != item and not text.startswith(item + " "):
            raise self.error(number, f"expected {item!r}, found {_shown(text, 60)}")

    def number(self, kind: type, what: str):
        number, text = self.next(what)
        try:
            value = kind(text)
        except ValueError:
            article = "an integer" if kind is int else "a number"
            raise self.error(number, f"{what} must be {article}, found {_shown(text, 60)}") from None
        if kind is float and not np.isfinite(value):
            raise self.error(number, f"{what} must be a finite number, found {_shown(text, 60)}")
        return value


def _parse_header(lines: _Lines) -> _Header:
    """Parse from the first line of a frame through its ``ITEM: ATOMS`` line."""
    time = None
    number, text = lines.next("ITEM: TIMESTEP")
    while text in ("ITEM: UNITS", "ITEM: TIME"):  # LAMMPS 'dump_modify units/time yes'
        if text == "ITEM: TIME":
            time = lines.number(float, "the time after ITEM: TIME")
        else:
            lines.next("the unit style after ITEM: UNITS")
        number, text = lines.next("ITEM: TIMESTEP")
    lines.expect(number, text, "ITEM: TIMESTEP")
    step = lines.number(int, "the step after ITEM: TIMESTEP")
    lines.item("ITEM: NUMBER OF ATOMS")
    n_atoms = lines.number(int, "the atom count after ITEM: NUMBER OF ATOMS")
    if n_atoms < 0:
        raise lines.error(lines.line - 1, f"negative atom count {n_atoms}")
    lines.item("ITEM: BOX BOUNDS")
    box = np.array([_bounds(lines) for _ in range(3)])
    number = lines.line
    names = lines.item("ITEM: ATOMS").split()[2:]
    return _Header(step, time, n_atoms, box, names, _column_map(lines, number, names))


def _bounds(lines: _Lines) -> tuple[float, float]:
    """One box bounds line: ``lo hi``, or ``lo hi tilt`` for triclinic boxes (tilt ignored)."""
    number, text = lines.next("a box bounds line")
    parts = text.split()
    try:
        if len(parts) < 2:
            raise ValueError
        lo, hi = float(parts[0]), float(parts[1])
    except ValueError:
        raise lines.error(number, f"box bounds line must start with two numbers lo hi, "
                                  f"found {_shown(text, 60)}") from None
    if not (np.isfinite(lo) and np.isfinite(hi)):
        raise lines.error(number, f"box bounds must be finite numbers, found {_shown(text, 60)}")
    return lo, hi


def _column_map(lines: _Lines, number: int, names: list[str]) -> dict[str, int]:
    columns: dict[str, int] = {}
    for index, name in enumerate(names):
        columns.setdefault(name, index)
    for axis in "xyz":
        forms = [axis + suffix for suffix, _ in _COORDINATE_FORMS]
        if not any(form in columns for form in forms):
            raise lines.error(number, f"ITEM: ATOMS has no {axis} coordinate column "
                                      f"(one of {', '.join(forms)})")
    return columns


def _index_file(path: str) -> list[_Entry]:
    try:
        with open(path, "rb") as fh:
            if os.fstat(fh.fileno()).st_size == 0:
                raise InputError(f"{path}:1: empty file, expected 'ITEM: TIMESTEP'")
            with mmap.mmap(fh.fileno(), 0, access=mmap.ACCESS_READ) as data:
                _check_is_dump(path, data[:_SNIFF])
                return _index_data(path, data)
    except OSError as exc:
        raise InputError(f"{path}: cannot read: {exc.strerror or exc}") from None


#: How much of a file's start :func:`_check_is_dump` looks at.
_SNIFF = 4096
#: What a file that is not a dump is, by its first bytes (for :func:`_check_is_dump`).
_SIGNATURES = ((b"\x89HDF\r\n\x1a\n", "an HDF5 file"), (b"\x89PNG\r\n\x1a\n", "a PNG image"),
               (b"PK\x03\x04", "a zip archive (a NumPy .npz, such as a run's checkpoint.npz?)"),
               (b"\x93NUMPY", "a NumPy .npy array"),
               (b"\x1f\x8b", "gzip-compressed data (a compressed dump? gunzip it first)"),
               (b"BZh", "bzip2-compressed data (a compressed dump? bunzip2 it first)"),
               (b"\xfd7zXZ\x00", "xz-compressed data (a compressed dump? unxz it first)"),
               (b"%PDF-", "a PDF document"), (b"\xff\xd8\xff", "a JPEG image"))
#: Bytes that no text file holds (control characters other than whitespace).
_CONTROL = bytes(set(range(32)) - {9, 10, 11, 12, 13}) + b"\x7f"
NOT_A_TRAJECTORY = "not a trajectory (a run directory, an H5MD file or a LAMMPS dump)"


def _shown(text: str | bytes, limit: int = 40) -> str:
    """``repr`` of the start of ``text``, at most about ``limit`` characters (with ``...`` where cut)."""
    if len(repr(text)) <= limit:
        return repr(text)
    n = min(len(text), limit)
    while n > 1 and len(repr(text[:n])) > limit:
        n -= 1
    return repr(text[:n]) + "..."


def _check_is_dump(path: str, head: bytes) -> None:
    """Refuse a file that is not a LAMMPS text dump at all (an image, an archive, a JSON file),
    by its first bytes, saying what it looks like, rather than quoting it as a bad first line."""
    for signature, kind in _SIGNATURES:
        if head.startswith(signature):
            if signature.startswith(b"\x89HDF"):
                raise InputError(f"{path}: an HDF5 file (an H5MD trajectory?), not a LAMMPS dump: give it on its own, "
                                 "not in a list or pattern of dumps")
            raise InputError(f"{path}: {NOT_A_TRAJECTORY}: {kind}, starting {_shown(head[:32])}")
    if head.lstrip().startswith(b"ITEM:"):   # a dump (whose frames may be wrong: _index_data says where)
        return
    try:
        head.decode("utf-8")
        text = True
    except UnicodeDecodeError as exc:        # (a character cut at the end of ``head`` is not binary)
        text = exc.start >= len(head) - 3
    if not text or any(c in _CONTROL for c in head):
        raise InputError(f"{path}: {NOT_A_TRAJECTORY}: binary data, starting {_shown(head[:32])}")
    lines = head.decode("utf-8", errors="replace").splitlines()
    number, first = next(((k, line.strip()) for k, line in enumerate(lines, 1) if line.strip()), (1, ""))
    if not first:
        raise InputError(f"{path}:1: {NOT_A_TRAJECTORY}: expected 'ITEM: TIMESTEP', found only blank lines")
    hint = ""
    if path.endswith(SIDECAR):
        hint = f" (the time sidecar of the dump {os.path.basename(path[:-len(SIDECAR)])}: give the dump itself)"
    elif first[0] in "{[":
        hint = " (JSON text)"
    elif first.startswith("<"):
        hint = " (XML: a VTK .vtp/.pvd export? analyze reads the run or its trajectory.h5, not VTK)"
    elif any(line.split()[1:] == ["atoms"] for line in lines[1:40] if line.strip()):
        hint = " (a LAMMPS data file: a start state, for particles.from, not a trajectory)"
    raise InputError(f"{path}:{number}: {NOT_A_TRAJECTORY}: expected 'ITEM: TIMESTEP', found {_shown(first)}{hint}")


def _index_data(path: str, data) -> list[_Entry]:
    """Entries of every frame in ``data``, checking headers and atom line counts as we go."""
    entries = []
    lines = _Lines(path, data)
    while lines.pos < len(data):
        begin, line = lines.pos, lines.line
        header = _parse_header(lines)
        end = _skip_atoms(lines, header)
        entries.append(_Entry(path, begin, end, line, header.step, header.time))
    return entries


def _skip_atoms(lines: _Lines, header: _Header) -> int:
    """Move past a frame's atom lines without parsing them; returns the offset after them.

    The block ends at the next line starting with ``ITEM:`` (the next frame) or at the end of
    the file, and must hold exactly the announced number of lines.
    """
    data = lines.data
    start = min(lines.pos, len(data))
    following = data.find(b"\nITEM:", max(start - 1, 0))
    end = len(data) if following < 0 else following + 1
    block = data[start:end]
    body = block.rstrip()
    found = body.count(b"\n") + 1 if body else 0
    if found != header.n_atoms:
        raise _count_error(lines.path, lines.line, found, header.n_atoms, following < 0)
    if found:  # a file cut mid-line usually leaves its last line short
        last = body[body.rfind(b"\n") + 1:].decode("latin-1")
        _check_row(lines.path, lines.line + found - 1, last, header.names)
    lines.pos = end
    lines.line += block.count(b"\n")
    return end


def _count_error(path: str, first_line: int, found: int, n_atoms: int,
                 at_end: bool) -> InputError:
    if found > n_atoms:
        return InputError(f"{path}:{first_line + n_atoms}: more atom lines than the {n_atoms} "
                          f"given by ITEM: NUMBER OF ATOMS")
    where = "file ends" if at_end else "next ITEM line comes"
    return InputError(f"{path}:{first_line + found}: {where} after {found} of the {n_atoms} "
                      f"atom lines given by ITEM: NUMBER OF ATOMS")


def _check_row(path: str, line: int, row: str, names: list[str]) -> None:
    tokens = row.split()
    if len(tokens) != len(names):
        raise InputError(f"{path}:{line}: expected {len(names)} values "
                         f"(ITEM: ATOMS {' '.join(names)}), found {len(tokens)}")
    for name, token in zip(names, tokens):
        try:
            float(token)
        except ValueError:
            raise InputError(f"{path}:{line}: non-numeric value {token[:40]!r} "
                             f"in column {name}") from None


def _parse_atoms(path: str, block: bytes, first_line: int, header: _Header) -> np.ndarray:
    """The atom lines as an ``(n_atoms, n_columns)`` float array."""
    text = block.decode("latin-1")
    table = np.empty((0, len(header.names)))
    if text.strip():
        try:
            table = np.loadtxt(io.StringIO(text), dtype=np.float64, comments=None, ndmin=2)
        except ValueError:
            table = None
    if table is None or table.shape != (header.n_atoms, len(header.names)):
        raise _diagnose(path, text, first_line, header)
    used = _used_columns(header.columns)
    bad = ~np.isfinite(table[:, used])
    if bad.any():                 # float() reads 'nan' and 'inf': no analysis can take them
        row, column = np.argwhere(bad)[0]
        index = used[column]
        token = [r for r in text.splitlines() if r.strip()][row].split()[index]
        raise InputError(f"{path}:{first_line + row}: non-finite value {token[:40]!r} in column {header.names[index]}")
    return table


def _used_columns(columns: dict[str, int]) -> list[int]:
    """The indices of the columns a frame is made of (:func:`_to_frame`): id, type, the
    coordinate form of each axis that is read, velocities where all three are there, and radius
    (or diameter). Other columns (a compute's output) are not read, and not checked."""
    used = [columns[name] for name in ("id", "type") if name in columns]
    for axis in "xyz":
        used += [next(columns[axis + s] for s, _ in _COORDINATE_FORMS if axis + s in columns)]
    if all(v in columns for v in ("vx", "vy", "vz")):
        used += [columns[v] for v in ("vx", "vy", "vz")]
    size = next((name for name in ("radius", "diameter") if name in columns), None)
    return used + ([columns[size]] if size else [])


def _check_ids(path: str, table: np.ndarray, first_line: int, header: _Header) -> None:
    """Refuse a frame that lists an atom id twice (two dumps' atoms pasted into one frame?):
    the frames pair particles by id. Called where the sorted frame shows a repeat, to name its lines."""
    if "id" not in header.columns or len(table) < 2:
        return
    ids = table[:, header.columns["id"]]
    order = np.argsort(ids, kind="stable")
    same = np.flatnonzero(ids[order][1:] == ids[order][:-1])
    if len(same):
        again = int(order[same + 1].min())             # the first line that repeats an id
        first = int(np.flatnonzero(ids == ids[again])[0])
        raise InputError(f"{path}:{first_line + again}: atom id {int(ids[again])} comes twice in the frame at "
                         f"timestep {header.step} (also on line {first_line + first}): each atom once per frame")


def _diagnose(path: str, text: str, first_line: int, header: _Header) -> InputError:
    """Name the first bad atom line; runs only after the fast parse has failed."""
    rows = text.rstrip().splitlines() if text.strip() else []
    for offset, row in enumerate(rows):
        try:
            _check_row(path, first_line + offset, row, header.names)
        except InputError as exc:
            return exc
    if len(rows) != header.n_atoms:
        return _count_error(path, first_line, len(rows), header.n_atoms, True)
    return InputError(f"{path}:{first_line}: cannot parse the atom lines")


def _to_frame(header: _Header, table: np.ndarray, dimension: int, time: float) -> Frame:
    columns = header.columns
    axes = [0, 2] if dimension == 2 else [0, 1, 2]
    xyz = np.column_stack([_coordinate(table, columns, axis, header.box[a])
                           for a, axis in enumerate("xyz")])
    n = len(table)
    ids = table[:, columns["id"]].astype(np.int64) if "id" in columns else np.arange(n)
    species = (table[:, columns["type"]].astype(np.int32) - 1 if "type" in columns
               else np.zeros(n, dtype=np.int32))
    velocities = None
    if all(v in columns for v in ("vx", "vy", "vz")):
        velocities = table[:, [columns[v] for v in ("vx", "vy", "vz")]][:, axes]
        # Our writer fills the columns with zeros for models without velocities (void, spot);
        # a real DEM frame is never exactly at rest, so all-zero means "none".
        if not velocities.any():
            velocities = None
    radius = None
    if "radius" in columns:
        radius = table[:, columns["radius"]].copy()
    elif "diameter" in columns:
        radius = table[:, columns["diameter"]] / 2
    frame = Frame(header.step, time, xyz[:, axes], ids.astype(np.int64), species,
                  header.box[axes].copy(), velocities, radius)
    return frame.sorted_by_id()


def _coordinate(table: np.ndarray, columns: dict[str, int], axis: str,
                bounds: np.ndarray) -> np.ndarray:
    """One axis in units of d, from whichever accepted column form the dump has."""
    for suffix, scaled in _COORDINATE_FORMS:
        index = columns.get(axis + suffix)
        if index is not None:
            values = table[:, index]
            return bounds[0] + values * (bounds[1] - bounds[0]) if scaled else values
    raise AssertionError(f"no {axis} column; _column_map should have refused this header")
