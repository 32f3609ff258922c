"""The run loop shared by every model: snapshots, trajectory, log and summary.

    >>> from siloflow.scenario import load_scenario
    >>> from siloflow.run import run
    >>> summary = run(load_scenario("void-quick"), "runs/quick", force=True)   # doctest: +SKIP

A run directory (docs/formats.md) holds ``trajectory.h5``, ``scenario.toml`` (resolved),
``summary.json`` and ``log.txt`` (the figures are drawn afterwards, by :func:`siloflow.plot.run.run_figures`). Everything that can be checked is checked
before the directory is created, so invalid input never leaves a half-written output.
"""

from __future__ import annotations

import os
import shutil
import time
from pathlib import Path
from typing import Iterable, Iterator

import numpy as np

from siloflow import __version__
from siloflow.run.checkpoint import CHECKPOINT, load_checkpoint, save_checkpoint, scenario_differences
from siloflow.errors import InputError
from siloflow.io.atomic import write_json, write_text
from siloflow.io.h5md import H5MDWriter
from siloflow.models.base import build_model
from siloflow.progress import Progress
from siloflow.scenario import Scenario
from siloflow.io.trajectory import Frame

RUN_MARKER = "scenario.toml"  # a directory holding this is a siloflow run (safe to replace)


def prepare_out_dir(out: Path, force: bool, *, marker: str = RUN_MARKER, what: str = "run") -> None:
    """Refuse to mix a new run with old files; with ``force`` replace an old *run* directory
    (one holding ``marker``; ``what`` names it in the messages, e.g. "comparison")."""
    if out.exists():
        if not out.is_dir():
            raise InputError(f"--out {out}: exists and is not a directory")
        if any(out.iterdir()):
            if not force:
                raise InputError(f"--out {out}: directory is not empty (use --force to replace a previous {what})")
            if not (out / marker).exists():
                raise InputError(f"--out {out}: not a siloflow {what} directory; refusing to delete it")
            shutil.rmtree(out)
    out.mkdir(parents=True, exist_ok=True)


def frame_times(scenario: Scenario) -> np.ndarray:
    r = scenario.run
    n = int(np.floor(r.duration / r.snapshot_interval + 1e-9))
    return np.arange(n + 1) * r.snapshot_interval


def frames(model, times: Iterable[float]) -> Iterator[Frame]:
    """Advance ``model`` through ``times`` and yield a :class:`Frame` at each: a trajectory in
    memory, for analyses and tests that need finer snapshots than are worth writing to disk."""
    for t in times:
        model.advance_to(float(t))
        yield Frame(step=model.step, time=float(t), positions=model.positions(), ids=model.ids,
                    species=model.species, box=model.box, velocities=model.velocities())


def run(scenario: Scenario, out: str | os.PathLike, *, force: bool = False, progress: bool = True,
        threads: int | None = None, resume: bool = False) -> dict:
    """Run a scenario into directory ``out`` and return its summary (``threads``: DEM workers).

    Models with checkpoints (all three) write ``out/checkpoint.npz`` every ``run.checkpoint_every``
    snapshots and at the end; ``resume`` continues from it (the scenario must be the one in
    ``out/scenario.toml``), rewriting the frames after it, bit-identical to an uninterrupted run.
    A DEM pour checkpoints as well (:meth:`siloflow.dem.DemModel.prepare`; no frames yet:
    the trajectory starts when the orifice opens), and ``resume`` of such a checkpoint goes on
    pouring.
    """
    out = Path(out)
    toml_text = scenario.to_toml()
    checkpoint = _resume_checkpoint(scenario, out, toml_text, force) if resume else None
    # input errors surface before any output exists
    model = build_model(scenario, threads=threads, checkpoint=checkpoint)
    can_checkpoint = hasattr(model, "checkpoint_state")
    times = frame_times(scenario)
    params = {"d_m": scenario.units.d, "density_kg_m3": scenario.units.density,
              "tau_s": scenario.tau_seconds, "model": scenario.model}
    every = scenario.run.checkpoint_every

    first = int(checkpoint["meta"]["frames"]) if checkpoint is not None else 0
    if checkpoint is None:
        prepare_out_dir(out, force)
        write_text(out / "scenario.toml", toml_text)
    model.prepare(save=lambda: save_checkpoint(out, model, frames=0, wall=0.0), progress=progress)
    if first == 0:
        wall_before, discharge, log_head = 0.0, [], None
        open_traj = lambda: H5MDWriter(out / "trajectory.h5", ids=model.ids, species=model.species,  # noqa: E731
                                       box=model.box, scenario_text=toml_text, parameters=params,
                                       velocities=model.has_velocities)
    else:
        wall_before = float(checkpoint["meta"].get("wall_time_s", 0.0))
        discharge, log_head = _resume_history(out, first)
        open_traj = lambda: H5MDWriter.reopen(out / "trajectory.h5", first)  # noqa: E731

    wall0 = time.perf_counter()
    with open(out / "log.txt", "w", encoding="utf-8") as log, open_traj() as traj, \
            Progress(float(times[-1]), scenario.name, unit="tau", enabled=progress) as bar:
        if log_head is None:
            log.write(f"# siloflow {__version__} {scenario.model} model, scenario {scenario.name}, "
                      f"seed {scenario.seed}, {len(model.ids)} particles\n")
            if checkpoint is not None:
                log.write(f"# resumed the pour from {CHECKPOINT} at pour step {checkpoint['meta']['step']}\n")
            log.write(f"# {'step':>10} {'time':>10} {'inside':>9} {'discharged':>10} {'wall_s':>9}\n")
        else:
            log.write(log_head + f"# resumed from {CHECKPOINT} after frame {first} (t = {times[first - 1]:.6g})\n")
        log.flush()
        last = float(times[first - 1]) if first else 0.0
        if last:
            bar.update(last, out=model.discharged)
        for index, frame in enumerate(frames(model, times[first:]), start=first):
            discharge.append(model.discharged)
            traj.write(step=frame.step, time=frame.time, positions=frame.positions,
                       velocities=frame.velocities, discharge=model.discharged)
            wall = wall_before + time.perf_counter() - wall0
            log.write(f"  {frame.step:>10} {frame.time:>10.4g} {model.n_inside:>9} {model.discharged:>10} "
                      f"{wall:>9.3f}\n")
            log.flush()
            if can_checkpoint and ((index + 1) % every == 0 or index + 1 == len(times)):
                save_checkpoint(out, model, frames=index + 1, wall=wall)
            bar.update(frame.time - last, out=model.discharged)
            last = frame.time
    wall = wall_before + time.perf_counter() - wall0

    summary = summarize(scenario, model, times, np.array(discharge), wall)
    if checkpoint is not None:
        summary["resumed_after_frame"] = first
    write_json(out / "summary.json", summary)
    return summary


def _resume_checkpoint(scenario: Scenario, out: Path, toml_text: str, force: bool) -> dict:
    """The checkpoint to resume from, after checking that ``out`` is this scenario's run."""
    from siloflow.models.base import CHECKPOINTED

    if force:
        raise InputError("--resume: cannot be combined with --force (which starts the run afresh)")
    if scenario.model not in CHECKPOINTED:
        raise InputError(f"--resume: the {scenario.model} model has no checkpoints yet "
                         f"(resumable: {', '.join(CHECKPOINTED)})")
    saved = out / RUN_MARKER
    if not saved.is_file():
        raise InputError(f"--resume: {saved} does not exist: {out} is not a siloflow run directory")
    diff = scenario_differences(saved.read_text(encoding="utf-8"), toml_text)
    if diff:
        raise InputError(f"--resume: the scenario differs from the one in {saved}: " + "; ".join(diff))
    ckpt = load_checkpoint(out)
    meta = ckpt["meta"]
    if meta.get("model") != scenario.model:
        raise InputError(f"{ckpt['path']}: a checkpoint of the {meta.get('model')} model, not {scenario.model}")
    if not (0 if "pour" in meta else 1) <= int(meta["frames"]) <= len(frame_times(scenario)):
        raise InputError(f"{ckpt['path']}: frame count {meta['frames']} does not fit this scenario")
    return ckpt


def _resume_history(out: Path, first: int) -> tuple[list[int], str]:
    """Discharge counts of the first ``first`` frames, and log.txt's lines up to them."""
    import h5py

    try:
        with h5py.File(out / "trajectory.h5", "r") as f:
            discharge = [int(v) for v in f["observables/discharge/value"][:first]]
    except (OSError, KeyError) as exc:
        raise InputError(f"{out / 'trajectory.h5'}: cannot read it to resume: {exc}") from None
    if len(discharge) < first:
        raise InputError(f"{out / 'trajectory.h5'}: holds fewer frames than the checkpoint ({first}); cannot resume")
    head, rows = [], 0
    log_path = out / "log.txt"
    lines = log_path.read_text(encoding="utf-8").splitlines(keepends=True) if log_path.exists() else []
    for line in lines:
        if not line.startswith("#"):
            if rows == first:
                break
            rows += 1
        head.append(line if line.endswith("\n") else line + "\n")
    return discharge, "".join(head)


def steady_rate(times: np.ndarray, counts: np.ndarray) -> tuple[float, float]:
    """Discharge rate (per tau) and its standard error: least-squares slope of the cumulative
    count over the second half of the run, past the start-up transient."""
    keep = times >= 0.5 * times[-1]
    t, c = times[keep], counts[keep].astype(np.float64)
    if len(t) < 3:
        return (float(counts[-1] / times[-1]) if times[-1] > 0 else 0.0), float("nan")
    (slope, icpt), cov = np.polyfit(t, c, 1, cov=True)
    return float(slope), float(np.sqrt(max(cov[0, 0], 0.0)))


def summarize(scenario: Scenario, model, times: np.ndarray, discharge: np.ndarray, wall: float) -> dict:
    """summary.json of a run: ``model`` gives ids, n_inside, discharged, work and stats() (also
    the LAMMPS engine's, bridges/lammps_run.py)."""
    duration = float(times[-1])
    rate, rate_err = steady_rate(times, discharge)
    return {
        "siloflow": __version__,
        "scenario": scenario.name,
        "model": scenario.model,
        "seed": scenario.seed,
        "particles": int(len(model.ids)),
        "particles_inside": int(model.n_inside),
        "discharged": int(model.discharged),
        "frames": int(len(times)),
        "duration_tau": duration,
        "discharge_rate": {"value": rate, "error": rate_err, "unit": "particles/tau",
                           "method": "slope over the second half of the run"},
        "discharge_mean": {"value": model.discharged / duration, "unit": "particles/tau"},
        "discharge_rate_kg_s": {
            "value": rate * scenario.particle_mass_kg / scenario.tau_seconds,
            "error": rate_err * scenario.particle_mass_kg / scenario.tau_seconds, "unit": "kg/s",
            "assumes": f"d = {scenario.units.d} m, density = {scenario.units.density} kg/m^3"},
        "wall_time_s": wall,
        "particle_steps_per_s": model.work / wall if wall > 0 else None,
        "model_figures": model.stats(),
    }
