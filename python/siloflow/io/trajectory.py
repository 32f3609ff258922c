"""Frames and trajectories: the one in-memory shape every model writes and every analysis reads.

A :class:`Frame` is one snapshot. Positions are in units of d with the vertical axis last
(``(x, z)`` in 2D, ``(x, y, z)`` in 3D); a particle that has left the container is NaN.
A *trajectory* is any sequence (or iterable) of frames: an H5MD file, a set of LAMMPS dumps,
or frames produced on the fly by a model. Analyses consume frames one at a time, so they never
need the whole trajectory in memory.

    >>> from siloflow.io import open_trajectory
    >>> traj = open_trajectory("runs/void-silo/trajectory.h5")   # doctest: +SKIP
    >>> frame = traj[-1]; frame.positions.shape                   # doctest: +SKIP
    (4800, 2)
"""

from __future__ import annotations

import glob
import math
import os
from dataclasses import dataclass, field
from typing import Iterator, Protocol, Sequence

import numpy as np

from siloflow.errors import InputError


@dataclass
class Frame:
    """One snapshot of the particles.

    Attributes:
        step: integration step (or event count) of the snapshot.
        time: time in tau.
        positions: ``(N, dim)`` float64, units of d; NaN rows for particles not in the container.
        ids: ``(N,)`` int64 stable particle ids.
        species: ``(N,)`` int32 colour band (or LAMMPS atom type).
        velocities: ``(N, dim)`` float64 in d/tau, or None where the model has none.
        box: ``(dim, 2)`` lower and upper bounds of the container in d.
        radius: ``(N,)`` radii in d, or None for monodisperse unit-diameter particles.
    """

    step: int
    time: float
    positions: np.ndarray
    ids: np.ndarray
    species: np.ndarray
    box: np.ndarray
    velocities: np.ndarray | None = None
    radius: np.ndarray | None = field(default=None)

    def __post_init__(self):
        # shapes only (cheap, every frame read): a mismatch named here, not as a numpy error deep
        # in an analysis
        shape, problems = np.shape(self.positions), []
        if len(shape) != 2 or shape[1] not in (2, 3):
            problems.append(f"positions must be (N, 2) or (N, 3) (got shape {shape})")
        else:
            n, dim = shape
            for name, want in (("ids", (n,)), ("species", (n,)), ("box", (dim, 2)),
                               ("velocities", (n, dim)), ("radius", (n,))):
                got = getattr(self, name)
                if (got is not None or name in ("ids", "species", "box")) and np.shape(got) != want:
                    problems.append(f"{name} must have shape {want} for {n} particles in {dim}D (got {np.shape(got)})")
        try:
            finite = math.isfinite(self.time)
        except TypeError:
            finite = False
        if not finite:
            problems.append(f"time must be a finite number (got {self.time!r})")
        if problems:
            raise ValueError("Frame: " + "; ".join(problems))

    @property
    def dimension(self) -> int:
        return int(self.positions.shape[1])

    @property
    def present(self) -> np.ndarray:
        """Boolean mask of particles that are in the container (not NaN)."""
        return ~np.isnan(self.positions).any(axis=1)

    def radii(self) -> np.ndarray:
        """Per-particle radii, 0.5 d where the frame carries none."""
        if self.radius is not None:
            return self.radius
        return np.full(len(self.ids), 0.5)

    def sorted_by_id(self) -> "Frame":
        """The same frame with rows in increasing id order (LAMMPS dumps come shuffled)."""
        order = np.argsort(self.ids, kind="stable")
        if np.all(order == np.arange(len(order))):
            return self
        take = lambda a: None if a is None else a[order]  # noqa: E731
        return Frame(self.step, self.time, self.positions[order], self.ids[order],
                     self.species[order], self.box, take(self.velocities), take(self.radius))


class Trajectory(Protocol):
    """What an analysis needs of a trajectory: length, indexing and iteration over frames."""

    def __len__(self) -> int: ...
    def __getitem__(self, index: int) -> Frame: ...
    def __iter__(self) -> Iterator[Frame]: ...


def frame_times(trajectory) -> np.ndarray:
    """The times of a trajectory's frames: its ``times`` if it has them (H5MD, dumps: no frame
    is read), else each frame's."""
    times = getattr(trajectory, "times", None)
    if times is not None:
        return np.asarray(times, dtype=float)
    return np.array([f.time for f in trajectory])


#: A folder holding this is a siloflow run (safe to replace; run.loop writes it, io reads by it).
RUN_MARKER = "scenario.toml"


def pattern_files(path: str | os.PathLike) -> list[str] | None:
    """The dump files that the glob ``path`` names, sorted (our ``.siloflow.json`` sidecars left
    out), or None where ``path`` is no pattern: it holds no ``*``, ``?`` or ``[``, or it exists as
    written (a run folder named ``silo[v2]`` is that folder). Folders of a pattern that match
    nothing as patterns are taken as written (``runs/silo[v2]/dump.*``)."""
    path = os.fspath(path)
    if not any(c in path for c in "*?[") or os.path.exists(path):
        return None
    head, tail = os.path.split(path)
    found = glob.glob(path) or glob.glob(os.path.join(glob.escape(head), tail))
    # not our sidecars, nor folders ("dump.silo.*" matches the dump.silo.analysis/ beside the dump)
    return sorted(f for f in found if not f.endswith(".siloflow.json") and not os.path.isdir(f))


def open_trajectory(path: str | os.PathLike, *, timestep: float | None = None,
                    dimension: int | None = None) -> Sequence[Frame]:
    """Open a trajectory by path: a run directory, an H5MD file, or LAMMPS/LIGGGHTS text dumps.

    A run directory means its ``trajectory.h5``. A path containing ``*`` is a glob of dump files
    (one or several frames each), read in timestep order, unless it exists as written
    (:func:`pattern_files`). Anything else that is not HDF5 is read
    as a LAMMPS text dump. ``timestep`` (time per step, for dumps without ``ITEM: TIME``) and
    ``dimension`` are passed to :class:`~siloflow.io.lammps_dump.LammpsDump`.
    """
    path = os.fspath(path)
    if os.path.isdir(path):
        path = os.path.join(path, "trajectory.h5")
    files = pattern_files(path)
    if files is not None:
        if not files:
            raise InputError(f"{path}: no file matches this pattern")
        from siloflow.io.lammps_dump import LammpsDump
        return LammpsDump(files, timestep=timestep, dimension=dimension)
    if not os.path.exists(path):
        raise InputError(_no_frames_yet(path) or f"{path}: no such file")
    with open(path, "rb") as fh:
        magic = fh.read(8)
    if magic == b"\x89HDF\r\n\x1a\n":
        from siloflow.io.h5md import H5MDTrajectory
        return H5MDTrajectory(path)
    if path.endswith((".h5", ".h5md", ".hdf5")):     # (it was read as a dump: "expected 'ITEM: TIMESTEP'")
        what = "empty" if not magic else "it does not start with HDF5's signature"
        raise InputError(f"{path}: not an HDF5 file ({what}: damaged, or not written whole)")
    from siloflow.io.lammps_dump import LammpsDump
    return LammpsDump([path], timestep=timestep, dimension=dimension)


def _no_frames_yet(path: str) -> str | None:
    """What to say of a run folder's missing ``trajectory.h5`` where the run never wrote one: it
    was stopped before its first snapshot (a DEM run while pouring its bed leaves only
    ``scenario.toml`` and a pour checkpoint, which ``--resume`` goes on from). None where the
    file is missing for another reason (a finished run's, deleted)."""
    import json
    import shlex

    run = os.path.dirname(path) or "."
    if os.path.basename(path) != "trajectory.h5" or not os.path.isfile(os.path.join(run, RUN_MARKER)) \
            or os.path.exists(os.path.join(run, "summary.json")):
        return None
    scenario = shlex.quote(os.path.join(run, RUN_MARKER))
    if os.path.isdir(os.path.join(run, "dumps")):     # --engine lammps: trajectory.h5 comes from them at the end
        dumps = shlex.quote(os.path.join(run, "dumps", "dump.silo.*"))
        return (f"{run}: the LAMMPS run has no trajectory.h5 yet (it is made from the run's dumps when the run "
                f"ends): analyse the dumps, {dumps}, or continue the run with: siloflow run {scenario} "
                f"--engine lammps --out {shlex.quote(run)} --resume")
    checkpoint = os.path.join(run, "checkpoint.npz")
    pour: dict | None = {}
    if os.path.exists(checkpoint):
        try:
            with np.load(checkpoint, allow_pickle=False) as z:
                meta = json.loads(str(z["meta"]))
            pour = meta.get("pour") if int(meta["frames"]) == 0 else None
        except Exception:                # damaged: --resume says how
            pour = {}
    if pour is None:                 # the checkpoint follows frames: the trajectory was there, and is gone
        return None
    failed = _failure(run)
    if failed:                       # (resuming would meet the same failure: the input must change)
        stage = next((f" while {verb} its bed" for verb in ("pouring", "settling")
                      if failed.startswith(f"{verb} failed")), "")
        return (f"{run}: the run has no frames: it failed{stage}, before its first snapshot ({failed}); "
                f"fix the cause and start it again with: siloflow run SCENARIO --out {shlex.quote(run)} --force")
    if not os.path.exists(checkpoint):
        return (f"{run}: the run has no frames: it was stopped before its first snapshot, and before any "
                f"checkpoint to continue from; start it again with: siloflow run {scenario} --out {shlex.quote(run)} --force")
    while_ = ""
    if isinstance(pour, dict) and pour.get("phase") in ("pouring", "settling"):
        while_ = (f" while pouring its bed ({pour['inserted']} particles in)" if pour["phase"] == "pouring"
                  and isinstance(pour.get("inserted"), int) else f" while {pour['phase']} its bed")
    return (f"{run}: the run has no frames yet: it was stopped{while_}, before its first snapshot; continue it "
            f"with: siloflow run {scenario} --out {shlex.quote(run)} --resume")


def _failure(run: str) -> str | None:
    """Why the run in folder ``run`` failed, as the last line of its log.txt says (siloflow.run), or None."""
    try:
        with open(os.path.join(run, "log.txt"), encoding="utf-8", errors="replace") as fh:
            last = fh.read()[-4096:].rstrip("\n").rsplit("\n", 1)[-1]
    except OSError:
        return None
    head, sep, why = last.partition(": run failed: ")
    return why.strip() if sep and head.startswith("# stopped at step ") else None
