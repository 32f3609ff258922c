"""``siloflow sweep``: the variants of a sweep file (:mod:`siloflow.report.sweep_file`) as tasks
on Dask, one run directory each, gathered into one table.

    >>> from siloflow.report.sweep import sweep
    >>> result = sweep("benchmarks/beverloo_sweep.toml", "runs/bev", workers=2)   # doctest: +SKIP
    >>> result.table[["orifice.width", "discharge_rate", "discharge_rate_error"]]  # doctest: +SKIP

Layout of ``OUT``: ``variants/NAME/`` (a run directory, :func:`siloflow.run.run`, with
``analysis.json`` when the sweep says ``analyze = true``), ``sweep.json`` (the manifest: the sweep
and every variant's overrides and status, rewritten as each variant finishes), ``results.csv``
and ``results.parquet`` (one row per variant).

A variant is finished when its directory holds ``summary.json`` (written last by a run) and a
``scenario.toml`` equal to the variant's resolved scenario (and ``analysis.json`` if analysed):
a rerun skips those, resumes interrupted runs from their checkpoints and retries failed ones.
A failed variant (invalid values, a run that failed, even a bug) is a row with status ``failed``
and its message; the others go on.

Tasks run on a :class:`distributed.LocalCluster` (``workers`` processes of one thread each) or
on a running scheduler (``scheduler``: its workers must import siloflow and see ``OUT``).
"""

from __future__ import annotations

import json
import logging
import time
import uuid
from dataclasses import dataclass, field
from pathlib import Path

from siloflow import __version__
from siloflow.errors import InputError, RunError
from siloflow.io.atomic import write_bytes, write_json, write_text
from siloflow.models.base import CHECKPOINTED
from siloflow.progress import Progress
from siloflow.report.sweep_file import SweepSpec, Variant, fixed_overrides, read_sweep, variants
from siloflow.run import RUN_MARKER, run
from siloflow.scenario import load_scenario

MANIFEST = "sweep.json"     # a directory holding this is a sweep (a rerun resumes it)
SUMMARY = "summary.json"
ANALYSIS = "analysis.json"
INTEGER_COLUMNS = ("particles", "particles_inside", "discharged", "frames")


@dataclass
class SweepResult:
    out: Path
    table: object                 # pandas.DataFrame, one row per variant
    ran: list[str] = field(default_factory=list)
    skipped: list[str] = field(default_factory=list)
    failed: dict[str, str] = field(default_factory=dict)   # name -> error message
    files: list[Path] = field(default_factory=list)


# ---- one variant (runs on a worker) ------------------------------------------------------------

def _pair(prefix: str, q: dict | None) -> dict:
    """``{"value", "error"}`` as two columns."""
    q = q or {}
    return {prefix: q.get("value"), f"{prefix}_error": q.get("error")}


def summary_columns(summary: dict) -> dict:
    """The table's figures from a run's summary.json."""
    return {"particles": summary.get("particles"), "particles_inside": summary.get("particles_inside"),
            "discharged": summary.get("discharged"), "frames": summary.get("frames"),
            "duration_tau": summary.get("duration_tau"),
            **_pair("discharge_rate", summary.get("discharge_rate")),
            "discharge_mean": (summary.get("discharge_mean") or {}).get("value"),
            **_pair("discharge_rate_kg_s", summary.get("discharge_rate_kg_s")),
            "wall_time_s": summary.get("wall_time_s"), "particle_steps_per_s": summary.get("particle_steps_per_s")}


def analysis_columns(data: dict) -> dict:
    """The main numbers of an analysis.json (SPEC.md §5); measurements that were skipped are blank."""
    cols = {}
    cols.update(_pair("analysis_discharge_rate", (data.get("discharge") or {}).get("rate")))
    for h in (data.get("velocity_profiles") or {}).get("heights", []):
        z = f"{h['z']['value']:g}"
        cols.update(_pair(f"profile_variance_z{z}", h.get("variance")))
        cols.update(_pair(f"profile_peak_v_down_z{z}", h.get("peak_v_down")))
    diffusion = data.get("diffusion") or {}
    for name in ("b_p", "Pe", "D_t"):
        cols.update(_pair(name, diffusion.get(name)))
    cols.update(_pair("neighbours_kept", (data.get("neighbours") or {}).get("kept")))
    packing = data.get("packing") or {}
    cols.update(_pair("overlap_fraction", packing.get("mean_overlap_fraction")))
    cols.update(_pair("packing_fraction", packing.get("mean_packing_fraction")))
    cols["analysis_skipped"] = "; ".join(f"{k}: {v}" for k, v in (data.get("skipped") or {}).items())
    return cols


def finished_summary(run_dir: Path, toml_text: str) -> dict | None:
    """The run's summary if ``run_dir`` holds a finished run of exactly this scenario."""
    try:
        if (run_dir / RUN_MARKER).read_text(encoding="utf-8") != toml_text:
            return None
        return json.loads((run_dir / SUMMARY).read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None


def _run_or_resume(scenario, run_dir: Path, threads: int | None) -> dict:
    """Run into ``run_dir``; continue from its checkpoint when it holds an interrupted run of this scenario."""
    try:
        same = (run_dir / RUN_MARKER).read_text(encoding="utf-8") == scenario.to_toml()
    except OSError:
        same = False
    if same and scenario.model in CHECKPOINTED and (run_dir / "checkpoint.npz").is_file():
        try:
            return run(scenario, run_dir, resume=True, progress=False, threads=threads)
        except InputError:
            pass  # an unusable checkpoint: start afresh, as for any unfinished run
    return run(scenario, run_dir, force=True, progress=False, threads=threads)


def run_variant(base: str, overrides: list[str], run_dir: str, analyze: bool, threads: int | None) -> dict:
    """One variant: its run (and analysis) into ``run_dir``; the table's columns, never an exception."""
    from siloflow.report.analyze import analyze as analyze_run

    run_dir = Path(run_dir)
    try:
        scenario = load_scenario(base, overrides)
        summary = finished_summary(run_dir, scenario.to_toml()) or _run_or_resume(scenario, run_dir, threads)
        row = {"status": "ok", "error": "", **summary_columns(summary)}
        if analyze:
            row.update(analysis_columns(analyze_run(run_dir, figures=False).data))
        return row
    except (InputError, RunError) as exc:
        return {"status": "failed", "error": str(exc)}
    except Exception as exc:  # noqa: BLE001 - a bug in one variant is its row's error, not the sweep's end
        return {"status": "failed", "error": f"{type(exc).__name__}: {exc}"}


# ---- the sweep (runs on the client) ------------------------------------------------------------

def prepare_sweep_dir(out: Path) -> dict:
    """Check ``out`` is new, empty or a sweep's; return its manifest's variants (empty if new)."""
    if out.exists() and not out.is_dir():
        raise InputError(f"--out {out}: exists and is not a directory")
    manifest = out / MANIFEST
    if manifest.is_file():
        try:
            return json.loads(manifest.read_text(encoding="utf-8")).get("variants", {})
        except (OSError, ValueError, AttributeError):
            return {}  # unreadable: the run directories themselves say what is finished
    if out.exists() and any(out.iterdir()):
        raise InputError(f"--out {out}: directory is not empty and holds no {MANIFEST}: not a sweep; "
                         f"refusing to mix a sweep into it")
    return {}


def _client(scheduler: str | None, workers: int | None, processes: bool):
    from distributed import Client, LocalCluster

    if scheduler:
        try:
            return Client(scheduler, timeout="20s"), None
        except (OSError, TimeoutError, ValueError) as exc:
            raise InputError(f"--scheduler {scheduler}: cannot connect: {exc}") from None
    import os
    cluster = LocalCluster(n_workers=workers or os.cpu_count() or 1, threads_per_worker=1, processes=processes,
                           dashboard_address=":0", silence_logs=logging.ERROR)
    return Client(cluster), cluster


def _table(spec: SweepSpec, vs: list[Variant], rows: dict, out: Path):
    import pandas as pd

    records = []
    for v in vs:
        records.append({"variant": v.name, **v.values, **rows[v.name], "run_dir": f"variants/{v.name}"})
    df = pd.DataFrame.from_records(records)
    front = ["variant", *vs[0].values, "status", "error"] if vs else []
    df = df[front + [c for c in df.columns if c not in front]]
    for c in INTEGER_COLUMNS:
        if c in df:
            df[c] = df[c].astype("Int64")
    for c in vs[0].values if vs else []:
        if df[c].dtype == object and len({type(x) for x in df[c]}) > 1:
            df[c] = df[c].astype(str)   # a column of mixed kinds (parquet needs one type)
    return df


def _write_manifest(out: Path, spec: SweepSpec, source: str, vs: list[Variant], state: dict) -> None:
    write_json(out / MANIFEST, {"siloflow": __version__, "source": source, "sweep": spec.record(),
                                "variants": {v.name: {"values": v.values, "overrides": list(v.overrides),
                                                      **state[v.name]} for v in vs}})


def sweep(spec: SweepSpec | str | Path, out: str | Path, *, scheduler: str | None = None,
          workers: int | None = None, threads: int | None = 1, processes: bool = True,
          progress: bool = True, source: str | None = None) -> SweepResult:
    """Run every unfinished variant of a sweep and write ``OUT/results.csv`` and ``.parquet``."""
    source = source or (str(spec) if not isinstance(spec, SweepSpec) else "(in memory)")
    spec = spec if isinstance(spec, SweepSpec) else read_sweep(spec)
    out = Path(out)
    vs = variants(spec)
    load_scenario(spec.base, fixed_overrides(spec))   # the base and [set] must hold before anything runs
    prepare_sweep_dir(out)
    (out / "variants").mkdir(parents=True, exist_ok=True)

    result = SweepResult(out=out.resolve(), table=None)
    rows: dict[str, dict] = {}
    state: dict[str, dict] = {}
    todo: list[Variant] = []
    for v in vs:
        run_dir = out / "variants" / v.name
        try:
            scenario = load_scenario(spec.base, v.overrides)
        except InputError as exc:          # invalid values: this variant's failure, not the sweep's
            rows[v.name] = {"status": "failed", "error": str(exc)}
            continue
        summary = finished_summary(run_dir, scenario.to_toml())
        if summary is not None and not (spec.analyze and not (run_dir / ANALYSIS).is_file()):
            row = {"status": "ok", "error": "", **summary_columns(summary)}
            if spec.analyze:
                row.update(analysis_columns(json.loads((run_dir / ANALYSIS).read_text(encoding="utf-8"))))
            rows[v.name] = row
            result.skipped.append(v.name)
        else:
            todo.append(v)
    for name, row in rows.items():
        state[name] = {"status": row["status"], "error": row["error"]}
    for v in todo:
        state[v.name] = {"status": "pending", "error": ""}
    _write_manifest(out, spec, source, vs, state)

    if todo:
        _run_tasks(spec, todo, out, rows, state, vs, source, scheduler, workers, threads, processes, progress)
        result.ran = [v.name for v in todo]
    result.failed = {v.name: rows[v.name]["error"] for v in vs if rows[v.name]["status"] != "ok"}

    table = _table(spec, vs, rows, out)
    write_text(out / "results.csv", table.to_csv(index=False))
    write_bytes(out / "results.parquet", table.to_parquet(index=False))
    result.table = table
    result.files = [out / "results.csv", out / "results.parquet", out / MANIFEST]
    return result


def _run_tasks(spec, todo, out, rows, state, vs, source, scheduler, workers, threads, processes, progress) -> None:
    from distributed import as_completed

    client, cluster = _client(scheduler, workers, processes)
    try:
        futures = {}
        for v in todo:
            run_dir = str((out / "variants" / v.name).resolve())
            fut = client.submit(run_variant, spec.base, list(v.overrides), run_dir, spec.analyze, threads,
                                key=f"siloflow-{v.name}-{uuid.uuid4().hex[:8]}", pure=False)
            futures[fut] = v
        ok = failed = 0
        with Progress(len(todo), f"sweep {spec.name}", unit="variant", enabled=progress) as bar:
            for fut in as_completed(futures):
                v = futures[fut]
                try:
                    row = fut.result()
                except Exception as exc:  # noqa: BLE001 - e.g. a worker that died: the variant failed
                    row = {"status": "failed", "error": f"{type(exc).__name__}: {exc}"}
                rows[v.name] = row
                state[v.name] = {"status": row["status"], "error": row["error"],
                                 "finished": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())}
                _write_manifest(out, spec, source, vs, state)
                ok, failed = (ok + 1, failed) if row["status"] == "ok" else (ok, failed + 1)
                bar.update(1, ok=ok, failed=failed)
    finally:
        client.close()
        if cluster is not None:
            cluster.close()
