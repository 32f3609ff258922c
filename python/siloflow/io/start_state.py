"""Start states for ``particles.from``: a LAMMPS data file or a frame of an H5MD trajectory.

Shared by every off-lattice model (spot, DEM): the run starts from these positions (and
velocities, where the file has them) at t = 0 instead of making its own packing.

* LAMMPS data file: the ``Atoms`` section in the styles ``sphere`` (``id type diameter density
  x y z``), ``atomic`` (``id type x y z``) or any style whose ``# style`` comment names it;
  an optional ``Velocities`` section (``id vx vy vz``, and for style sphere ``wx wy wz``: the
  spins are read too, so a LAMMPS state with rotation continues as it would in LAMMPS).
* H5MD: ``trajectory.h5`` or a run directory (the last frame), or ``PATH.h5@K`` for frame K.
  Particles that had left (NaN) are dropped, and so are those already below the floor: in a
  frame of a draining run they are falling out through the orifice.

2D models read ``(x, z)`` from files whose y is zero throughout (our own 2D exports).
:func:`check_start_state` refuses, naming the atom, what no model can start from: non-finite
coordinates or velocities, duplicate ids, coincident atoms, centres beyond the walls or below
the floor. :func:`bed_summary` gives validation the bed's height (``container.fill_height``
follows the start state) and the frame problems of ``PATH@K``, before any model is built.
"""

from __future__ import annotations

import os
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from siloflow.errors import InputError


@dataclass
class StartState:
    positions: np.ndarray
    velocities: np.ndarray | None
    ids: np.ndarray
    source: str
    omegas: np.ndarray | None = None      # angular velocities (rad/tau), where the file has them


class FrameError(InputError):
    """A ``PATH@K`` whose K names no frame of PATH (validation lists it with the other problems)."""


def _file_of(spec: str) -> tuple[Path, str, str]:
    """The file of a ``particles.from`` value, its ``@`` (or ''), and the frame after it."""
    path, at, frame = spec.partition("@")
    p = Path(path)
    return (p / "trajectory.h5" if p.is_dir() else p), at, frame


#: The state read last, by file, frame, dimension and modification time: validation reads the bed
#: (bed_summary), then the model reads it again (a 55,000-sphere data file takes ~0.2 s).
_LAST: dict[tuple, StartState] = {}


def load_start_state(spec: str, dimension: int) -> StartState:
    """The start state ``spec`` names, as ``dimension``-D positions (copies: callers may change them)."""
    p, _, frame = _file_of(spec)
    try:
        st = os.stat(p)
        key = (str(p.resolve()), frame, dimension, st.st_mtime_ns, st.st_size)
    except OSError:
        key = None
    if key is None or key not in _LAST:
        state = _read_start_state(spec, dimension)
        if key is None:
            return state
        _LAST.clear()
        _LAST[key] = state
    s = _LAST[key]
    copy = (lambda a: None if a is None else a.copy())  # noqa: E731
    return StartState(s.positions.copy(), copy(s.velocities), s.ids.copy(), s.source, copy(s.omegas))


def _read_start_state(spec: str, dimension: int) -> StartState:
    p, at, frame = _file_of(spec)
    if not p.is_file():
        raise InputError(f"particles.from: {p}: no such file")
    with open(p, "rb") as fh:
        is_hdf5 = fh.read(8) == b"\x89HDF\r\n\x1a\n"
    if at and not is_hdf5:
        # a data file holds one state: a frame asked of it would be dropped without a word (an
        # InputError, not a FrameError: validation leaves a file it cannot read to the model)
        raise InputError(f"particles.from: {p}@{frame}: @K picks a frame of an H5MD trajectory; "
                         f"{p} is not one (a LAMMPS data file holds one state)")
    state = _from_h5md(p, frame) if is_hdf5 else _from_lammps_data(p)
    return _to_dimension(state, dimension)


@dataclass(frozen=True)
class BedSummary:
    """What validation needs of a start state: its size and its bed's height."""

    heights: np.ndarray     # the centres' heights, highest first

    @property
    def count(self) -> int:
        return len(self.heights)

    @property
    def top(self) -> float:
        """The highest particle's top: its centre + 0.5 d."""
        return float(self.heights[0]) + 0.5

    @property
    def surface(self) -> float:
        """The free surface: the 99th percentile of the centres + 0.5 d (as ``siloflow compare``
        measures a bed), or, where lower, the top of the last full layer (as many particles
        above it as the bed holds per d of its height): grains in flight (a reinsertion, a frame
        mid-drain) lift the percentile, and a tall bed's 1 % is several layers deep."""
        k = min(self.count - 1, int(self.count / self.top))
        return min(float(np.percentile(self.heights, 99.0)), float(self.heights[k])) + 0.5


_SUMMARIES: dict[tuple, BedSummary | None] = {}


def bed_summary(spec: str, dimension: int) -> tuple[BedSummary | None, str | None]:
    """``(summary, frame problem)`` of a ``particles.from`` value. The summary is None when
    the state cannot be read, holds no particle or has a centre below the floor: the model
    names that problem when it loads the state (as it always did). The frame problem of ``PATH@K`` (K not a whole number, or no
    such frame) is returned instead, for validation to list with the rest.

    Cached by file, frame and modification time: a sweep validates the same start state once
    per variant, and a 55,000-sphere data file takes ~0.2 s to read."""
    p, _, frame = _file_of(spec)
    try:
        st = os.stat(p)
    except OSError:
        return None, None                        # (validation reports a missing file itself)
    key = (str(p.resolve()), frame, dimension, st.st_mtime_ns, st.st_size)
    if key not in _SUMMARIES:
        try:
            z = load_start_state(spec, dimension).positions[:, -1]
        except FrameError as exc:
            return None, str(exc)
        except (InputError, OSError, KeyError, ValueError):
            return None, None
        z = z[np.isfinite(z)]
        # a centre below the floor: no bed height to take (it would blame container.fill_height);
        # the model names the atom when it loads the state (check_start_state)
        _SUMMARIES[key] = BedSummary(np.sort(z)[::-1]) if len(z) and not (z < 0.0).any() else None
    return _SUMMARIES[key], None


#: Atoms closer than this (d) are coincident: no contact normal between them.
COINCIDENT = 1e-6


def check_unique_ids(ids: np.ndarray, where: str) -> None:
    """Raise InputError naming the first atom id that appears more than once."""
    order = np.argsort(ids, kind="stable")
    same = np.flatnonzero(np.diff(ids[order]) == 0)
    if len(same):
        raise InputError(f"{where}: atom id {ids[order][same[0]]} appears more than once")


def check_start_state(state: StartState, scenario) -> None:
    """Raise InputError naming the first atom the scenario's container cannot start from."""
    src, pos, ids = state.source, state.positions, state.ids
    where = f"particles.from: {src}"
    for name, values in (("coordinate", pos), ("velocity", state.velocities), ("angular velocity", state.omegas)):
        if values is not None and not np.isfinite(values).all():
            k = int(np.flatnonzero(~np.isfinite(values).all(axis=1))[0])
            raise InputError(f"{where}: atom {ids[k]} has a non-finite {name} ({_vector(values[k])})")
    check_unique_ids(ids, where)
    box, axes = np.array(scenario.box), "xyz" if pos.shape[1] == 3 else "xz"
    c = scenario.container
    for a in range(pos.shape[1] - 1):
        half = box[a, 1]
        out = np.flatnonzero(np.abs(pos[:, a]) > half)
        if len(out):
            k = out[0]
            key = "container.width" if a == 0 else "container.depth"
            raise InputError(f"{where}: atom {ids[k]} at {axes[a]} = {pos[k, a]:.6g} is outside the walls "
                             f"(at {axes[a]} = +-{half:.6g}: {key} = {getattr(c, key.split('.')[1])})")
    below = np.flatnonzero(pos[:, -1] < 0.0)
    if len(below):
        k = below[0]
        raise InputError(f"{where}: atom {ids[k]} at z = {pos[k, -1]:.6g} is below the floor (z = 0)")
    if scenario.model == "dem":
        _check_wall_overlaps(state, scenario, where, axes)
    pair = _coincident_pair(pos)
    if pair is not None:
        i, j = pair
        raise InputError(f"{where}: atoms {ids[i]} and {ids[j]} are at the same place ({_vector(pos[i])})")


def _check_wall_overlaps(state: StartState, scenario, where: str, axes: str) -> None:
    """A DEM start whose sphere overlaps a wall or the solid floor by more than
    ``dem.max_overlap`` stops at its first steps as a blow-up, with advice about dem.dt that does
    not apply (a frame of a run through a wider orifice holds spheres sunk into the new floor)."""
    pos, ids, limit = state.positions, state.ids, scenario.dem.max_overlap
    box = np.array(scenario.box)
    for a in range(pos.shape[1] - 1):
        depth = np.abs(pos[:, a]) - (box[a, 1] - 0.5)
        bad = np.flatnonzero(depth > limit)
        if len(bad):
            k = bad[0]
            raise InputError(f"{where}: atom {ids[k]} at {axes[a]} = {pos[k, a]:.6g} overlaps the wall at "
                             f"{axes[a]} = +-{box[a, 1]:.6g} by {depth[k]:.3g} d, more than dem.max_overlap = {limit:g}")
    o = scenario.orifice
    r = 0.5 * o.width
    x, y = pos[:, 0], (pos[:, 1] if pos.shape[1] == 3 else np.zeros(len(pos)))
    over = (np.abs(x) < r) if o.shape == "slit" else (x * x + y * y < r * r)
    depth = np.where(over, -np.inf, 0.5 - pos[:, -1])
    bad = np.flatnonzero(depth > limit)
    if len(bad):
        k = bad[0]
        raise InputError(f"{where}: atom {ids[k]} at z = {pos[k, -1]:.6g} overlaps the floor by {depth[k]:.3g} d, "
                         f"more than dem.max_overlap = {limit:g} (it is not over the orifice: orifice.width = "
                         f"{o.width:g}); a frame of a run through a wider orifice holds spheres sunk into it")


def _coincident_pair(pos: np.ndarray) -> tuple[int, int] | None:
    """The first two rows closer than COINCIDENT, or None. Sorted by x, such a pair lies within
    COINCIDENT in x, so only runs of near-equal x need a closer look (no scipy import: this runs
    before every start from a file, and scipy.spatial costs a second of start-up)."""
    order = np.argsort(pos[:, 0], kind="stable")
    xs = pos[order, 0]
    for a in np.flatnonzero(np.diff(xs) < COINCIDENT):
        i = order[a]
        b = a + 1
        while b < len(xs) and xs[b] - xs[a] < COINCIDENT:
            j = order[b]
            if np.sum((pos[i] - pos[j]) ** 2) < COINCIDENT ** 2:
                return (min(i, j), max(i, j))
            b += 1
    return None


def _vector(v) -> str:
    return ", ".join(f"{x:.6g}" for x in v)


def _to_dimension(state: StartState, dimension: int) -> StartState:
    d = state.positions.shape[1]
    if d == dimension:
        return state
    if d == 3 and dimension == 2:
        if np.any(state.positions[:, 1] != 0.0):
            raise InputError(f"particles.from: {state.source}: a 2D model needs y = 0 for every particle")
        keep = [0, 2]
        vel = None if state.velocities is None else state.velocities[:, keep]
        return StartState(state.positions[:, keep], vel, state.ids, state.source)
    raise InputError(f"particles.from: {state.source}: holds {d}D positions, the scenario is {dimension}D")


def _from_h5md(path: Path, frame: str) -> StartState:
    from siloflow.io.h5md import H5MDTrajectory

    traj = H5MDTrajectory(path)
    try:
        if len(traj) == 0:
            raise FrameError(f"particles.from: {path}: the trajectory has no frame")
        try:
            k = int(frame) if frame else -1
        except ValueError:
            raise FrameError(f"particles.from: {path}@{frame}: the frame must be a whole number "
                             f"(0..{len(traj) - 1}, or negative from the end)") from None
        try:
            f = traj[k]
        except IndexError:
            raise FrameError(f"particles.from: {path}@{frame}: no such frame (0..{len(traj) - 1})") from None
        ok = f.present.copy()
        ok[ok] = f.positions[ok, -1] >= 0.0          # falling out through the orifice: gone
        vel = None if f.velocities is None else f.velocities[ok]
        spin = traj.file.get("particles/all/angular_velocity/value")     # other writers' spins
        om = None if spin is None or spin.shape[1:] != (len(ok), 3) else spin[k if k >= 0 else len(traj) + k][ok]
        return StartState(f.positions[ok].copy(), vel, f.ids[ok].copy(), str(path), om)
    finally:
        traj.close()


_SECTION = re.compile(r"^\s*([A-Z][A-Za-z]+(?: [A-Z][A-Za-z]+)*)\s*(?:#\s*(\S+))?\s*$")
_COORDS = {"sphere": (4, 5, 6), "atomic": (2, 3, 4), "granular": (4, 5, 6), "bond": (3, 4, 5),
           "molecular": (3, 4, 5), "full": (4, 5, 6), "charge": (3, 4, 5)}


def _from_lammps_data(path: Path) -> StartState:
    try:
        lines = path.read_text(encoding="utf-8").splitlines()
    except UnicodeDecodeError:         # a binary file: a checkpoint, an image, a restart file...
        raise InputError(f"particles.from: {path}: not a text file, so not a LAMMPS data file (a start state is a "
                         "LAMMPS data file, an H5MD trajectory or a run directory)") from None
    except OSError as exc:
        raise InputError(f"particles.from: {path}: cannot read: {exc.strerror or exc}") from None
    n_atoms = None
    sections: dict[str, tuple[int, str | None]] = {}
    for i, line in enumerate(lines):
        text = line.split("#")[0].strip()
        if n_atoms is None and text.endswith(" atoms"):
            try:
                n_atoms = int(text.split()[0])
            except ValueError:
                raise InputError(f"{path}:{i + 1}: cannot read the atom count") from None
        m = _SECTION.match(line)
        if m and m.group(1) in ("Atoms", "Velocities"):
            sections[m.group(1)] = (i, m.group(2))
    if n_atoms is None:
        raise InputError(f"{path}: not a LAMMPS data file (no 'N atoms' line in the header)")
    if n_atoms < 1:                  # (before loadtxt, which warns of an empty block)
        raise InputError(f"particles.from: {path}: holds no atoms (the header says {n_atoms} atoms); "
                         "a start state needs at least one particle")
    if "Atoms" not in sections:
        raise InputError(f"{path}: no Atoms section")
    start, style = sections["Atoms"]
    table = _rows(path, lines, start, n_atoms)
    cols = _COORDS.get(style or ("sphere" if table.shape[1] >= 7 else "atomic"))
    if cols is None:
        raise InputError(f"{path}:{start + 1}: atom style {style!r} is not supported (sphere, atomic, ...)")
    if table.shape[1] <= max(cols):
        raise InputError(f"{path}:{start + 1}: Atoms rows have {table.shape[1]} columns, too few for style {style or 'sphere'}")
    ids = table[:, 0].astype(np.int64)
    # before the Velocities cross-check, which a duplicate id fails without naming it
    check_unique_ids(ids, f"particles.from: {path}")
    order = np.argsort(ids)
    pos = table[order][:, list(cols)]
    vel = om = None
    if "Velocities" in sections:
        # id vx vy vz, and for atom style sphere also wx wy wz (the spins LAMMPS writes)
        vt = _rows(path, lines, sections["Velocities"][0], n_atoms)
        if vt.shape[1] < 4:
            raise InputError(f"{path}:{sections['Velocities'][0] + 1}: Velocities rows need id vx vy vz")
        vids = vt[:, 0].astype(np.int64)
        vorder = np.argsort(vids, kind="stable")
        if not np.array_equal(vids[vorder], ids[order]):
            missing = np.setdiff1d(ids, vids)
            what = f"has no row for atom {missing[0]}" if len(missing) else "does not list the atoms of Atoms once each"
            raise InputError(f"{path}: Velocities {what}")
        vel = vt[vorder][:, 1:4]
        if vt.shape[1] >= 7:
            om = vt[vorder][:, 4:7]
    return StartState(pos, vel, ids[order], str(path), om)


def _rows(path: Path, lines: list[str], header: int, n: int) -> np.ndarray:
    """The n numeric rows after a section header (one blank line, then data).

    numpy's loadtxt parses the block at once (the 20,000-atom bed in ~0.08 s, a third of a
    Python loop's time) and refuses ragged rows; the line by line reading below only runs to
    name the line of a problem."""
    first = header + 1
    while first < len(lines) and not lines[first].split("#")[0].strip():
        first += 1
    block = lines[first:first + n]
    try:
        table = np.loadtxt(block, dtype=np.float64, comments="#", ndmin=2)
        if table.shape[0] == n:
            return table
    except ValueError:
        pass
    rows, i = [], header + 1
    while i < len(lines) and len(rows) < n:
        text = lines[i].split("#")[0].strip()
        if text:
            try:
                rows.append([float(v) for v in text.split()])
            except ValueError:
                raise InputError(f"{path}:{i + 1}: non-numeric value in {lines[header].strip()}") from None
        elif rows:
            break
        i += 1
    if len(rows) != n:
        raise InputError(f"{path}:{i + 1}: {lines[header].strip()} has {len(rows)} rows, the header says {n} atoms")
    width = {len(r) for r in rows}
    if len(width) != 1:
        raise InputError(f"{path}:{header + 1}: rows of {lines[header].strip()} differ in length")
    return np.array(rows)
