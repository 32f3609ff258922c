"""Checkpoints of a run (docs/formats.md, "Run directory"): ``DIR/checkpoint.npz``.

A checkpoint is a plain numpy ``.npz`` (no pickle) holding the model's whole state as arrays
(``model.checkpoint_state()``; for DEM: the engine's particles in its own cell order, forces and
torques, wall and pair contact history with the neighbour list, counters and step; for void and
spot: positions or sites, counters, random stream and, for spot, the cell order) and a JSON
``meta`` string: the number of trajectory frames it follows, the wall time so far and what the
model derived at its start. A DEM run also checkpoints while it pours and settles its bed
(every ``run.checkpoint_every`` x ``run.snapshot_interval`` of simulated pour time, rounded up to
100 steps, and when the bed has settled; :func:`siloflow.dem.pour_checkpoint_steps`): such a
checkpoint follows 0 frames, holds the pour's own state as well (``pour_scalars``) and has a
``pour`` entry in ``meta`` (phase, inserted, step). It is written to a temporary file and moved into place with ``os.replace``, so a
run killed at any moment leaves the previous checkpoint or the new one, never half of one (no
fsync: a power cut may still lose the newest one; frequent snapshots stay cheap).

``siloflow run SCENARIO --out DIR --resume`` truncates the trajectory to the checkpoint's frame
count and continues (from a pour checkpoint: goes on pouring, then writes the trajectory from
its first frame): the trajectory it ends with is bit-identical to an uninterrupted run's.
"""

from __future__ import annotations

import json
import os
import tomllib
import zipfile
from pathlib import Path

import numpy as np

from siloflow.errors import InputError

CHECKPOINT = "checkpoint.npz"
FORMAT = 1


def save_checkpoint(out: Path, model, *, frames: int, wall: float) -> Path:
    """Write ``out/checkpoint.npz`` atomically after ``frames`` trajectory frames."""
    arrays, meta = model.checkpoint_state()
    meta = {"format": FORMAT, "model": model.name, "frames": int(frames), "step": int(model.step),
            "discharged": int(model.discharged), "wall_time_s": float(wall), **meta}
    path = Path(out) / CHECKPOINT
    tmp = path.with_name("." + CHECKPOINT + ".tmp")
    with open(tmp, "wb") as fh:
        np.savez(fh, meta=np.array(json.dumps(meta)), **arrays)
    os.replace(tmp, path)
    return path


def load_checkpoint(out: Path) -> dict:
    """``{"arrays", "meta", "path"}`` of ``out/checkpoint.npz``; InputError when missing or unreadable."""
    path = Path(out) / CHECKPOINT
    if not path.is_file():
        raise InputError(f"--resume: {path} does not exist (no checkpoint yet: the run wrote none before it "
                         f"stopped; checkpoints come every run.checkpoint_every snapshots, and while a DEM "
                         f"bed is poured every run.checkpoint_every x run.snapshot_interval of pour time)")
    afresh = "run again with --force instead of --resume to start afresh"
    if not zipfile.is_zipfile(path):  # np.load would take anything else for a pickle
        raise InputError(f"{path}: not a siloflow checkpoint (not an .npz archive: damaged or replaced); {afresh}")
    try:
        with np.load(path, allow_pickle=False) as z:
            arrays = {k: z[k] for k in z.files}
        meta = json.loads(str(arrays.pop("meta")))
    except ValueError as exc:  # numpy's message for object arrays would suggest allow_pickle
        what = "holds Python objects" if "pickle" in str(exc) else str(exc)
        raise InputError(f"{path}: not a siloflow checkpoint ({what}); {afresh}") from None
    except (OSError, EOFError, KeyError, zipfile.BadZipFile) as exc:
        raise InputError(f"{path}: not a siloflow checkpoint ({exc}); {afresh}") from None
    if not isinstance(meta, dict) or meta.get("format") != FORMAT:
        got = meta.get("format") if isinstance(meta, dict) else meta
        raise InputError(f"{path}: checkpoint format {got!r}, this siloflow reads {FORMAT}")
    missing = [k for k in ("model", "frames", "step") if k not in meta]
    if missing:
        raise InputError(f"{path}: not a siloflow checkpoint (no {', '.join(missing)} in its meta)")
    return {"arrays": arrays, "meta": meta, "path": str(path)}


def _flatten(d: dict, prefix: str = "") -> dict:
    out = {}
    for k, v in d.items():
        if isinstance(v, dict):
            out.update(_flatten(v, f"{prefix}{k}."))
        else:
            out[f"{prefix}{k}"] = v
    return out


def scenario_differences(saved_text: str, resolved_text: str, source: str = "scenario.toml") -> list[str]:
    """Dotted keys whose values differ between two resolved scenario TOML texts (the first
    read from ``source``, named if it is not TOML)."""
    try:
        saved = tomllib.loads(saved_text)
    except tomllib.TOMLDecodeError as exc:
        raise InputError(f"{source}: not a scenario file ({exc})") from None
    if "model" not in saved:                 # a run writes its scenario whole, model included
        what = "empty" if not saved_text.strip() else "not the scenario a run wrote (no model key)"
        raise InputError(f"{source}: {what}; cannot compare it with this scenario")
    a, b = _flatten(saved), _flatten(tomllib.loads(resolved_text))
    return [f"{k} (run directory: {a.get(k, '<unset>')!r}, now: {b.get(k, '<unset>')!r})"
            for k in sorted(set(a) | set(b)) if a.get(k) != b.get(k)]
