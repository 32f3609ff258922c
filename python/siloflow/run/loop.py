"""The run loop shared by every model: snapshots, trajectory, log and summary.

    >>> from siloflow.scenario import load_scenario
    >>> from siloflow.run import run
    >>> summary = run(load_scenario("void-quick"), "runs/quick", force=True)   # doctest: +SKIP

A run directory (docs/formats.md) holds ``trajectory.h5``, ``scenario.toml`` (resolved),
``summary.json`` and ``log.txt`` (the figures are drawn afterwards, by :func:`siloflow.plot.run.run_figures`). Everything that can be checked is checked
before the directory is created, so invalid input never leaves a half-written output.
"""

from __future__ import annotations

import json
import math
import os
import shutil
import sys
import time
from pathlib import Path
from typing import Iterable, Iterator

import numpy as np

from siloflow import __version__
from siloflow.run.checkpoint import CHECKPOINT, load_checkpoint, save_checkpoint, scenario_differences
from siloflow.errors import InputError, RunError
from siloflow.analysis.discharge import flow_stopped
from siloflow.io.atomic import check_out_dir, make_out_dir, room, write_json, write_text
from siloflow.io.h5md import H5MDWriter
from siloflow.models.base import build_model
from siloflow.progress import Progress
from siloflow.scenario import Scenario
from siloflow.io.trajectory import RUN_MARKER, Frame, open_trajectory

SUMMARY = "summary.json"      # ... and this a finished one


def prepare_out_dir(out: Path, force: bool, *, marker: str = RUN_MARKER, what: str = "run") -> None:
    """Refuse to mix a new run with old files; with ``force`` replace an old *run* directory
    (one holding ``marker``; ``what`` names it in the messages, e.g. "comparison")."""
    if _check_out_dir(out, force, marker, what):
        shutil.rmtree(out)
    make_out_dir(out)


def set_aside_out_dir(out: Path, force: bool, *, marker: str | tuple[str, ...] = RUN_MARKER,
                      what: str = "run") -> Path | None:
    """As :func:`prepare_out_dir`, but an old directory that ``force`` replaces moves aside to
    ``.NAME.old`` instead of being deleted, and is returned: the caller deletes it once the new
    output is complete, or puts it back (:func:`restore_out_dir`) if it fails."""
    if not _check_out_dir(out, force, marker, what):
        make_out_dir(out)
        return None
    old = _move_aside(out)
    out.mkdir()
    return old


def _move_aside(out: Path) -> Path:
    """Rename ``out`` to ``.NAME.old`` beside it (replacing one a killed replacement left)."""
    old = out.with_name(f".{out.name}.old")
    if old.exists():
        shutil.rmtree(old)
    os.replace(out, old)
    return old


def restore_out_dir(out: Path, old: Path) -> None:
    """Put back what :func:`set_aside_out_dir` moved aside, dropping the unfinished new output."""
    shutil.rmtree(out, ignore_errors=True)
    os.replace(old, out)


def _check_out_dir(out: Path, force: bool, marker: str | tuple[str, ...], what: str) -> bool:
    """Whether ``out`` holds an old run that ``force`` may replace (a file named ``marker``, or one
    of several); InputError if it may not."""
    check_out_dir(out)
    if not out.exists():
        return False
    if not any(out.iterdir()):
        return False
    if not force:
        raise InputError(f"--out {out}: directory is not empty (use --force to replace a previous {what})")
    if not any((out / m).exists() for m in ((marker,) if isinstance(marker, str) else marker)):
        raise InputError(f"--out {out}: not a siloflow {what} directory; refusing to delete it")
    return True


def staging_dir(out: Path, force: bool) -> Path:
    """Where a new run writes: ``out`` itself, or, when ``force`` replaces an old run there, a
    fresh sibling ``.NAME.new`` that :func:`replace_run` moves into place once the new run has
    something to show, so that a new run that fails at its start (or a crash) loses nothing."""
    if not _check_out_dir(out, force, RUN_MARKER, "run"):
        make_out_dir(out)
        return out
    staging = out.with_name(f".{out.name}.new")
    try:
        if staging.exists():
            shutil.rmtree(staging)  # a replacement that never finished
        staging.mkdir()
    except OSError as exc:         # the new run is made beside the old one: its folder must be writable
        raise InputError(f"--out {out}: cannot replace it: cannot write in {out.parent} "
                         f"({exc.strerror or exc})") from None
    return staging


def replace_run(out: Path, staging: Path) -> None:
    """Move the finished ``staging`` run to ``out`` and only then delete the old one."""
    old = _move_aside(out)
    os.replace(staging, out)
    shutil.rmtree(old)


def snapshot_times(scenario: Scenario) -> np.ndarray:
    """Every ``run.snapshot_interval`` from 0, and ``run.duration`` itself where it is not one of
    those (the run goes to its duration, its last interval shorter)."""
    r = scenario.run
    n = int(np.floor(r.duration / r.snapshot_interval + 1e-9))
    times = np.arange(n + 1) * r.snapshot_interval
    if r.duration - times[-1] > 1e-9 * r.snapshot_interval:
        times = np.append(times, r.duration)
    return times


def check_room(out: Path, scenario: Scenario, n_frames: int) -> None:
    """InputError where the frames alone (uncompressed: positions, and DEM's velocities) would
    not fit in the space free where ``out`` goes: a run that filled the disk stopped there, hours
    in (a 1e6 d wide void silo wrote 53 GB in 3 minutes). From the scenario's particle count,
    before the model is built (a spot packing takes minutes)."""
    from siloflow.scenario.limits import particles_needed

    # (the void lattice's columns are LATTICE_DX = half a diameter apart, a particle in every other)
    n = int(particles_needed(scenario) / (2 if scenario.model == "void" else 1))
    need = n_frames * n * scenario.effective_dimension * 8 * (2 if scenario.model == "dem" else 1)
    where = Path(out).absolute()
    while not where.exists():
        where = where.parent
    free = shutil.disk_usage(where).free
    if need > free:
        raise InputError(f"run.snapshot_interval, run.duration: {n_frames} frames of {n:,} particles make about "
                         f"{need / 1e9:.3g} GB of trajectory, more than the {free / 1e9:.3g} GB free in {where}; "
                         "raise run.snapshot_interval, shorten run.duration, or free some space")


def frames(model, times: Iterable[float]) -> Iterator[Frame]:
    """Advance ``model`` through ``times`` and yield a :class:`Frame` at each: a trajectory in
    memory, for analyses and tests that need finer snapshots than are worth writing to disk."""
    for t in times:
        model.advance_to(float(t))
        yield Frame(step=model.step, time=float(t), positions=model.positions(), ids=model.ids,
                    species=model.species, box=model.box, velocities=model.velocities())


def run(scenario: Scenario, out: str | os.PathLike, *, force: bool = False, progress: bool = True,
        threads: int | None = None, resume: bool = False) -> dict:
    """Run a scenario into directory ``out`` and return its summary (``threads``: DEM and spot workers).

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
    n_frames = len(snapshot_times(scenario))
    if checkpoint is None:
        check_out_dir(out)  # (first: a folder that cannot be made is no question of disk space)
        check_room(out, scenario, n_frames)
    # input errors surface before any output exists
    try:
        model = build_model(scenario, threads=threads, checkpoint=checkpoint, progress=progress)
    except (KeyError, TypeError, ValueError) as exc:
        if checkpoint is None:
            raise
        raise InputError(f"{checkpoint['path']}: not a usable {scenario.model} checkpoint ({exc!r})") from None
    done = finished_summary(out, toml_text) if checkpoint is not None and int(checkpoint["meta"]["frames"]) == n_frames \
        else None
    if done is not None:            # nothing to resume: the files stay as the run left them
        _resume_history(out, n_frames)               # (but a damaged log or trajectory is named, as ever)
        open_trajectory(out / "trajectory.h5")
        print(f"siloflow: {out}: the run is complete (all {n_frames} frames); nothing to resume", file=sys.stderr)
        return done
    if checkpoint is not None:
        drop_stale_analysis(out)
        return _run_into(out, scenario, model, toml_text, checkpoint, progress)
    staging = staging_dir(out, force)
    if staging == out:
        return _run_into(out, scenario, model, toml_text, None, progress)
    try:
        summary = _run_into(staging, scenario, model, toml_text, None, progress)
    except (RunError, KeyboardInterrupt):
        # a run that failed or was stopped keeps its output (and checkpoint, to resume) where
        # the user asked for it, if it wrote any; else the old run stays
        if (staging / "trajectory.h5").exists() or (staging / CHECKPOINT).exists():
            replace_run(out, staging)
        else:
            shutil.rmtree(staging, ignore_errors=True)
        raise
    except BaseException:
        shutil.rmtree(staging, ignore_errors=True)
        raise
    replace_run(out, staging)
    return summary


def drop_stale_analysis(out: Path) -> None:
    """An analysis of the run so far, left in ``out`` (``siloflow analyze`` of a stopped run), is
    of frames the resumed run rewrites and extends: removed, and said, not left to be read as
    the finished run's."""
    from siloflow.analysis.suite import OUTPUT_FILES

    stale = [out / f for f in OUTPUT_FILES if (out / f).is_file()]
    for f in stale:
        f.unlink()
    if stale:
        print(f"siloflow: {out}: removed its analysis of the run so far ({', '.join(f.name for f in stale)}); "
              "siloflow analyze it again once it has finished", file=sys.stderr)


def finished_summary(run_dir: Path, toml_text: str) -> dict | None:
    """The run's summary if ``run_dir`` holds a finished run of exactly this scenario."""
    try:
        if (run_dir / RUN_MARKER).read_text(encoding="utf-8") != toml_text:
            return None
        return json.loads((run_dir / SUMMARY).read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None


def run_or_reuse(scenario: Scenario, run_dir: Path, *, threads: int | None = None,
                 progress: bool = False) -> tuple[dict, str]:
    """The summary of this scenario's run in ``run_dir``, and how it came: "reused" a finished
    run of it there, "resumed" an interrupted one from its checkpoint, or "ran" it afresh
    (replacing whatever run was there). What a sweep's rerun and ``compare --resume`` do."""
    from siloflow.models.base import CHECKPOINTED

    toml_text = scenario.to_toml()
    summary = finished_summary(run_dir, toml_text)
    if summary is not None:
        return summary, "reused"
    try:
        same = (run_dir / RUN_MARKER).read_text(encoding="utf-8") == toml_text
    except (OSError, UnicodeDecodeError):
        same = False
    if same and scenario.model in CHECKPOINTED and (run_dir / CHECKPOINT).is_file():
        try:
            return run(scenario, run_dir, resume=True, progress=progress, threads=threads), "resumed"
        except InputError:
            pass  # an unusable checkpoint: start afresh, as for any unfinished run
    return run(scenario, run_dir, force=True, progress=progress, threads=threads), "ran"


def _run_into(out: Path, scenario: Scenario, model, toml_text: str, checkpoint: dict | None,
              progress: bool) -> dict:
    """The run loop proper, writing into ``out`` (which exists, empty unless resuming); a run
    that fails or is stopped says why at the end of its ``log.txt`` (a failed pour has only that)."""
    try:
        return _run_loop(out, scenario, model, toml_text, checkpoint, progress)
    except RunError as exc:
        _log_stop(out, scenario, model, f"run failed: {exc}")
        raise
    except KeyboardInterrupt:
        _log_stop(out, scenario, model, "interrupted (Ctrl-C or SIGTERM)")
        raise


def _log_header(scenario: Scenario, model) -> str:
    ids = getattr(model, "ids", None)           # (a DEM bed still being poured has none yet)
    count = "its bed not poured yet" if ids is None else f"{len(ids)} particles"
    return (f"# siloflow {__version__} {scenario.model} model, scenario {scenario.name}, "
            f"seed {scenario.seed}, {count}\n")


def _log_stop(out: Path, scenario: Scenario, model, why: str) -> None:
    """Append why the run stopped to ``out/log.txt`` (created, with its header, if the run
    stopped before its first frame). A log that cannot be written does not hide the reason."""
    log = out / "log.txt"
    try:
        head = "" if log.exists() else _log_header(scenario, model)
        with open(log, "a", encoding="utf-8") as fh:
            fh.write(f"{head}# stopped at step {model.step}: {why}\n")
    except OSError:
        pass


def _run_loop(out: Path, scenario: Scenario, model, toml_text: str, checkpoint: dict | None,
              progress: bool) -> dict:
    can_checkpoint = hasattr(model, "checkpoint_state")
    times = snapshot_times(scenario)
    params = {"d_m": scenario.units.d, "density_kg_m3": scenario.units.density,
              "tau_s": scenario.tau_seconds, "model": scenario.model}
    start_up = transient(scenario, model)
    if start_up is not None:            # analyses leave it out of the discharge (io.source)
        params["transient_tau"] = start_up
    every = scenario.run.checkpoint_every

    first = int(checkpoint["meta"]["frames"]) if checkpoint is not None else 0
    if checkpoint is None:
        write_text(out / "scenario.toml", toml_text)
    startup = since_process_start()       # the command to the model's first step (or pour step)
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
    # the trajectory first: a resume that cannot open it leaves the log as it was
    with open_traj() as traj, open(out / "log.txt", "w", encoding="utf-8") as log, \
            Progress(float(times[-1]), scenario.name, unit="tau", enabled=progress) as bar:
        if log_head is None:
            log.write(_log_header(scenario, model))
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
            _check_room(out, frame, index, first)
            discharge.append(model.discharged)
            wall = wall_before + time.perf_counter() - wall0
            try:
                traj.write(step=frame.step, time=frame.time, positions=frame.positions,
                           velocities=frame.velocities, discharge=model.discharged)
                log.write(f"  {frame.step:>10} {frame.time:>10.4g} {model.n_inside:>9} {model.discharged:>10} "
                          f"{wall:>9.3f}\n")
                log.flush()
                if can_checkpoint and ((index + 1) % every == 0 or index + 1 == len(times)):
                    save_checkpoint(out, model, frames=index + 1, wall=wall)
            except (OSError, RuntimeError) as exc:     # h5py reports a failed write as RuntimeError
                raise RunError(f"{out}: writing frame {index} failed ({exc}); the frames before it and the "
                               f"last checkpoint are kept: fix the cause and continue with --resume") from None
            bar.update(frame.time - last, out=model.discharged)
            last = frame.time
    wall = wall_before + time.perf_counter() - wall0

    summary = summarize(scenario, model, times, np.array(discharge), wall)
    if "note" in summary.get("transient", {}):
        print(f"siloflow: warning: {summary['transient']['note']}", file=sys.stderr)
    summary["startup_s"] = startup
    if startup is None:
        summary["startup_why"] = "no /proc on this system to time the process from its start"
    if checkpoint is not None:
        summary["resumed_after_frame"] = first
    write_json(out / "summary.json", summary)
    return summary


def since_process_start() -> float | None:
    """Seconds since this process started (Linux: /proc; None elsewhere): start-up time is the
    interpreter, the imports and reading the start state, before the first step."""
    try:
        with open("/proc/self/stat", encoding="ascii") as fh:
            start_ticks = int(fh.read().rsplit(")", 1)[1].split()[19])     # field 22: starttime
        with open("/proc/uptime", encoding="ascii") as fh:
            uptime = float(fh.read().split()[0])
        return max(0.0, uptime - start_ticks / os.sysconf("SC_CLK_TCK"))
    except (OSError, ValueError, IndexError):
        return None


def _check_room(out: Path, frame: Frame, index: int, first: int) -> None:
    """Stop before a frame the disk (or ``ulimit -f``) has no room for: HDF5 that runs out of
    space mid-write leaves a file it cannot close. Twice the frame's bytes, plus a checkpoint's
    worth and 1 MiB for the log and metadata, must fit."""
    need = 2 * (frame.positions.nbytes + (0 if frame.velocities is None else frame.velocities.nbytes))
    ckpt = out / CHECKPOINT
    need += (ckpt.stat().st_size if ckpt.exists() else need) + 2**20
    short = [p.name for p in (out / "trajectory.h5", ckpt) if room(p) < need]
    if short:
        raise RunError(f"{out}: no room for frame {index} (about {need / 2**20:.3g} MiB needed for "
                       f"{', '.join(short)}: the disk is full or a file-size limit is reached). The "
                       f"trajectory holds frames 0..{index - 1}; free some space and continue with --resume")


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
    if not os.access(out, os.W_OK | os.X_OK):
        raise InputError(f"--resume: cannot write in {out} (permission denied): the run cannot go on there")
    diff = scenario_differences(_read_text(saved), toml_text, str(saved))
    if diff:
        raise InputError(f"--resume: the scenario differs from the one in {saved}: " + "; ".join(diff))
    ckpt = load_checkpoint(out)
    meta = ckpt["meta"]
    if meta.get("model") != scenario.model:
        raise InputError(f"{ckpt['path']}: a checkpoint of the {meta.get('model')} model, not {scenario.model}")
    if not (0 if "pour" in meta else 1) <= int(meta["frames"]) <= len(snapshot_times(scenario)):
        raise InputError(f"{ckpt['path']}: frame count {meta['frames']} does not fit this scenario")
    return ckpt


def _read_text(path: Path) -> str:
    try:
        return path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise InputError(f"{path}: cannot read it to resume ({exc})") from None


def _resume_history(out: Path, first: int) -> tuple[list[int], str]:
    """Discharge counts of the first ``first`` frames, and log.txt's lines up to them."""
    from siloflow.io.h5md import open_for_reading

    if not (out / "trajectory.h5").is_file():
        raise InputError(f"{out / 'trajectory.h5'}: missing; the run's trajectory is needed to resume it "
                         f"(its checkpoint follows {first} frames of it); run again with --force instead of "
                         "--resume to start afresh")
    try:
        with open_for_reading(out / "trajectory.h5") as f:
            discharge = [int(v) for v in f["observables/discharge/value"][:first]]
    except (OSError, RuntimeError, KeyError) as exc:   # swmr reads report some damage as RuntimeError
        raise InputError(f"{out / 'trajectory.h5'}: cannot read it to resume: {exc}") from None
    if len(discharge) < first:
        raise InputError(f"{out / 'trajectory.h5'}: holds fewer frames than the checkpoint ({first}); cannot resume")
    # the log's rows of those frames, kept: each a step, a time, two counts and a wall time
    head, rows = [], 0
    log_path = out / "log.txt"
    if not log_path.is_file():
        raise InputError(f"{log_path}: missing; the run's log is needed to resume it")
    for number, line in enumerate(_read_text(log_path).splitlines(keepends=True), start=1):
        if not line.startswith("#"):
            if rows == first:
                break
            if not _is_log_row(line):
                raise InputError(f"{log_path}: line {number} is not a row of a run's log "
                                 f"(step, time, inside, discharged, wall_s): {line.strip()[:60]!r}; cannot resume")
            rows += 1
        head.append(line if line.endswith("\n") else line + "\n")
    if rows < first:
        raise InputError(f"{log_path}: holds {rows} rows, fewer than the checkpoint's {first} frames; cannot resume")
    return discharge, "".join(head)


def _is_log_row(line: str) -> bool:
    fields = line.split()
    try:
        return len(fields) == 5 and all(np.isfinite(float(v)) for v in fields)
    except ValueError:
        return False


def steady_rate(times: np.ndarray, counts: np.ndarray) -> tuple[float, float]:
    """Discharge rate (per tau) and its standard error: least-squares slope of the cumulative
    count over the second half of the run, past the start-up transient; with fewer than three
    frames there (:func:`too_few_for_a_slope`), the mean rate over the whole run, error NaN."""
    if too_few_for_a_slope(times):
        return (float(counts[-1] / times[-1]) if times[-1] > 0 else 0.0), float("nan")
    keep = times >= 0.5 * times[-1]
    t, c = times[keep], counts[keep].astype(np.float64)
    if np.ptp(c) == 0:
        return 0.0, 0.0                       # nothing left: exactly none (a fit gives round-off)
    (slope, icpt), cov = np.polyfit(t, c, 1, cov=True)
    return float(slope), float(np.sqrt(max(cov[0, 0], 0.0)))


def too_few_for_a_slope(times: np.ndarray) -> bool:
    """Whether the second half of ``times`` holds fewer than three frames to fit a slope to."""
    return int(np.count_nonzero(times >= 0.5 * times[-1])) < 3


def summarize(scenario: Scenario, model, times: np.ndarray, discharge: np.ndarray, wall: float) -> dict:
    """summary.json of a run: ``model`` gives ids, n_inside, discharged, work and stats() (also
    the LAMMPS engine's, bridges/lammps_run.py)."""
    duration = float(times[-1])
    stopped = flow_stopped(times, discharge)
    if stopped is not None:
        # the flow stopped (the silo emptied, or it jammed): the rate is that of the flow before
        flowing = times <= stopped
        rate, rate_err = steady_rate(times[flowing], discharge[flowing])
        how = "mean over the flow" if too_few_for_a_slope(times[flowing]) else \
            "slope over the second half of the flow"
        method = f"{how}, which stopped at t = {stopped:.6g} tau"
    else:
        rate, rate_err = steady_rate(times, discharge)
        method = "mean over the run (too few frames for a slope over its second half)" \
            if too_few_for_a_slope(times) else "slope over the second half of the run"
    summary = {
        "siloflow": __version__,
        "scenario": scenario.name,
        "model": scenario.model,
        "seed": scenario.seed,
        "particles": int(len(model.ids)),
        "particles_inside": int(model.n_inside),
        "discharged": int(model.discharged),
        "frames": int(len(times)),
        "duration_tau": duration,
        "discharge_rate": {"value": rate, "error": rate_err, "unit": "particles/tau", "method": method},
        "discharge_mean": {"value": model.discharged / duration, "unit": "particles/tau"},
        "discharge_rate_kg_s": {
            "value": rate * scenario.particle_mass_kg / scenario.tau_seconds,
            "error": rate_err * scenario.particle_mass_kg / scenario.tau_seconds, "unit": "kg/s",
            "assumes": f"d = {scenario.units.d} m, density = {scenario.units.density} kg/m^3"},
        "wall_time_s": wall,
        "particle_steps_per_s": model.work / wall if wall > 0 else None,
        "model_figures": model.stats(),
    }
    if stopped is not None:
        summary["flow_stopped_tau"] = stopped
    if not math.isfinite(rate_err):
        why = (f"no error: fewer than 3 snapshots in the second half of the {'run' if stopped is None else 'flow'}; "
               f"a slope and its error need at least 3 (lower run.snapshot_interval)")
        summary["discharge_rate"]["why"] = summary["discharge_rate_kg_s"]["why"] = why
    if wall <= 0:
        summary["particle_steps_per_s_why"] = "the run took no measurable wall time"
    start_up = transient(scenario, model)
    short = start_up is not None and duration < 2 * start_up and scenario.orifice.width > 0
    if start_up is not None:
        summary["transient"] = {"value": start_up, "unit": "tau", "method": TRANSIENT_METHOD}
        if short:
            summary["transient"]["note"] = _transient_note(scenario, duration, start_up,
                                                             start_up * model.clock.rate)
    # (a run cut short misses its target for that reason, not the one the target note gives)
    note = None if short else _target_note(scenario, rate, rate_err, stopped)
    if note:
        summary["discharge_rate"]["note"] = note
    return explain_non_finite(summary)


TRANSIENT_METHOD = ("2 / (w x injection rate), w = 1 for the void model: the discharge lags its steady rate by "
                    "about 1/w events (a spot run's N_s / Q) and is within ~10 % of it after twice that")


def transient(scenario: Scenario, model) -> float | None:
    """The start-up transient of a void or spot run, in tau: ``2 / (w rate)``, ``rate`` the
    events (voids, spots) per tau and ``w`` the fraction of an event's step a particle takes (a
    void moves it a whole site: w = 1); None for DEM. The events climb the whole bed the moment
    they enter (docs/physics.md §2.4, §3.3), so the mean flow is there from the first one, but
    the discharge is not: the bed gives up about N_s particles (the drain of 1/w spots) before
    particles leave at the steady rate (measured, docs/measurements.md §5.1: a lag of 0.85-1.0 /
    (w rate) on spot-quick and a small 3D silo, for several w, radii, dz, b_s and Q; 0.45
    relaxed), within ~10 % of it after twice that. A void drains its particle at once: the lag
    is the first void's wait."""
    if scenario.model not in ("void", "spot"):
        return None
    w = model.w if scenario.model == "spot" else 1.0
    value = 2.0 / (w * model.clock.rate)
    return value if math.isfinite(value) else None


def _transient_note(scenario: Scenario, duration: float, start_up: float, events: float) -> str:
    """A run shorter than twice its transient (of ``events`` voids or spots): the summary's
    rate, the slope over the second half of the run, then starts before the discharge is steady."""
    return (f"run.duration = {duration:g} tau is shorter than twice the {scenario.model} model's start-up transient "
            f"(~{start_up:.3g} tau = 2 / (w x injection rate), the first {events:.0f} {scenario.model}s, while "
            f"particles leave below the steady rate): the discharge rate, the slope over the run's second half, "
            f"measures the start-up; run for at least {2 * start_up:.3g} tau")


#: How far a spot run's discharge may miss spot.discharge before its summary says so.
TARGET_SLACK = 0.2


def _target_note(scenario: Scenario, rate: float, err: float, stopped) -> str | None:
    """Where a spot run's steady discharge misses its target ``spot.discharge`` by more than
    TARGET_SLACK and three standard errors: its spots are injected for N_s w particles each, as
    the packing was at the start, and a spot drains less where the packing has loosened (by
    the spots' own dilation, or a bed that is not the one the target assumed) or w is large."""
    from siloflow.scenario.limits import DEFAULT_DISCHARGE

    sp = scenario.spot
    if scenario.model != "spot" or sp.injection_rate is not None or stopped is not None or scenario.orifice.width <= 0:
        return None
    target = sp.discharge or DEFAULT_DISCHARGE
    if not (math.isfinite(rate) and math.isfinite(err)) or abs(rate - target) <= max(TARGET_SLACK * target, 3 * err):
        return None
    return (f"{rate:.4g} ± {err:.2g} particles/tau, {100 * (rate - target) / target:+.0f} % off spot.discharge = "
            f"{target:g}: spots are injected for N_s w particles each, as the packing was at the start; a "
            "loosened packing, or a large spot.w, drains less a spot")


def explain_non_finite(data: dict) -> dict:
    """``data`` with every non-finite float as None and a reason beside it (``why``, or
    ``KEY_why`` outside a ``value`` table) unless one is given: JSON has no NaN or Infinity,
    and a bare null would not say what happened."""
    out = {}
    for key, value in data.items():
        if isinstance(value, dict):
            value = explain_non_finite(value)
        elif isinstance(value, (float, np.floating)) and not math.isfinite(value):
            why = "why" if key in ("value", "error") else f"{key}_why"
            if why not in data and why not in out:
                out[why] = f"{key} was {float(value)} (not a finite number)"
            value = None
        out[key] = value
    return out
