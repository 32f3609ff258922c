"""``siloflow sweep``: the variants of a sweep file (:mod:`siloflow.report.sweep_file`) as tasks
on Dask, one run directory each, gathered into one table.

    >>> from siloflow.report.sweep import sweep
    >>> result = sweep("benchmarks/beverloo_sweep.toml", "runs/bev", workers=2)   # doctest: +SKIP
    >>> result.table[["orifice.width", "discharge_rate", "discharge_rate_error"]]  # doctest: +SKIP

Layout of ``OUT``: ``variants/NAME/`` (a run directory, :func:`siloflow.run.run`, with
``analysis.json`` when the sweep says ``analyze = true``), ``sweep.json`` (the manifest: the sweep
and every variant's overrides and status, rewritten as variants finish), ``results.csv``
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
import os
import time
import uuid
from dataclasses import dataclass, field
from pathlib import Path

from siloflow import __version__
from siloflow.errors import InputError, RunError
from siloflow.interrupt import ignored_interrupt
from siloflow.io.atomic import write_bytes, write_json, write_text
from siloflow.progress import Progress
from siloflow.report.sweep_file import (SweepSpec, Variant, base_problems, fixed_overrides, read_sweep, refuse,
                                        variants)
from siloflow.run import SUMMARY, finished_summary, run_or_reuse
from siloflow.scenario import load_scenario

MANIFEST = "sweep.json"     # a directory holding this is a sweep (a rerun resumes it)
ANALYSIS = "analysis.json"
CONNECT_TIMEOUT = "20s"  # to a --scheduler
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
    """The main numbers of an analysis.json (docs/measurements.md §5); measurements that were skipped are blank."""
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


def run_variant(base: str, overrides: list[str], run_dir: str, analyze: bool, threads: int | None) -> dict:
    """One variant: its run (and analysis) into ``run_dir``; the table's columns, never an exception."""
    from siloflow.report.analyze import analyze as analyze_run

    run_dir = Path(run_dir)
    try:
        scenario = load_scenario(base, overrides)
        summary = run_or_reuse(scenario, run_dir, threads=threads)[0]
        row = {"status": "ok", "error": "", **summary_columns(summary)}
        if analyze:
            row.update(analysis_columns(analyze_run(run_dir, figures=False).data))
        return row
    except (InputError, RunError) as exc:
        return {"status": "failed", "error": str(exc)}
    except Exception as exc:  # noqa: BLE001 - a bug in one variant is its row's error, not the sweep's end
        return {"status": "failed", "error": f"{type(exc).__name__}: {exc}"}


# ---- the sweep (runs on the client) ------------------------------------------------------------

def prepare_sweep_dir(out: Path) -> None:
    """Refuse an ``out`` that holds something other than a sweep (new, empty or a sweep's is fine)."""
    if out.exists() and not out.is_dir():
        raise InputError(f"--out {out}: exists and is not a directory")
    if out.exists() and any(out.iterdir()) and not (out / MANIFEST).is_file():
        raise InputError(f"--out {out}: directory is not empty and holds no {MANIFEST}: not a sweep; "
                         f"refusing to mix a sweep into it")


def _client(scheduler: str | None, workers: int | None, processes: bool):
    from distributed import Client, LocalCluster

    if scheduler:
        try:
            return Client(scheduler, timeout=CONNECT_TIMEOUT), None
        except (OSError, TimeoutError, ValueError) as exc:
            raise InputError(f"--scheduler {scheduler}: cannot connect: {exc}") from None
    # The workers start with Ctrl-C ignored: Ctrl-C stops the sweep here, which closes them,
    # instead of each printing its own tracebacks as it dies. ":0": a free port for the
    # scheduler's HTTP server, so that sweeps side by side do not clash.
    with ignored_interrupt():
        cluster = LocalCluster(n_workers=workers or os.cpu_count() or 1, threads_per_worker=1, processes=processes,
                               dashboard_address=":0", silence_logs=logging.ERROR)
    return Client(cluster), cluster


@dataclass
class _Book:
    """Every variant's row so far, and the manifest that records them."""

    spec: SweepSpec
    out: Path
    source: str
    variants: list[Variant]
    rows: dict = field(default_factory=dict)       # name -> table columns (status, error, figures)
    state: dict = field(default_factory=dict)      # name -> manifest entry

    def enter(self, name: str, row: dict, finished: bool = False) -> None:
        self.rows[name] = row
        self.state[name] = {"status": row["status"], "error": row["error"]}
        if finished:
            self.state[name]["finished"] = time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())

    def save(self) -> None:
        write_json(self.out / MANIFEST, {
            "siloflow": __version__, "source": self.source, "sweep": self.spec.record(),
            "variants": {v.name: {"values": v.values, "overrides": list(v.overrides), **self.state[v.name]}
                         for v in self.variants}})

    def table(self):
        import pandas as pd

        keys = list(self.variants[0].values)
        df = pd.DataFrame.from_records([{"variant": v.name, **v.values, **self.rows[v.name],
                                         "run_dir": f"variants/{v.name}"} for v in self.variants])
        front = ["variant", *keys, "status", "error"]
        df = df[front + [c for c in df.columns if c not in front]]
        for c in df.columns.difference([*front, "run_dir", "analysis_skipped", *INTEGER_COLUMNS]):
            if df[c].dtype == object and df[c].isna().all():  # a figure no row has (e.g. every rate's error)
                df[c] = df[c].astype("float64")
        for c in INTEGER_COLUMNS:
            if c in df:
                df[c] = df[c].astype("Int64")   # counts stay integers beside the blanks of failed rows
        for c in keys:
            if df[c].dtype == object and len({type(x) for x in df[c]}) > 1:
                number = df[c].map(lambda x: isinstance(x, (int, float)) and not isinstance(x, bool))
                if number.any() and (df.loc[~number, "status"] == "failed").all():
                    # numbers, and values that failed as the key's (their error says so): numbers stay
                    df[c] = pd.to_numeric(df[c].where(number), errors="coerce")
                else:
                    df[c] = df[c].astype(str)   # a column of mixed kinds (parquet needs one type)
        return df


def _manifest_variants(out: Path) -> dict:
    """The variants an earlier run of the sweep recorded in ``OUT/sweep.json`` ({} where it has none)."""
    try:
        data = json.loads((out / MANIFEST).read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return {}
    variants = data.get("variants") if isinstance(data, dict) else None
    return variants if isinstance(variants, dict) else {}


def sweep(spec: SweepSpec | str | Path, out: str | Path, *, scheduler: str | None = None,
          workers: int | None = None, threads: int | None = 1, processes: bool = True,
          progress: bool = True, source: str | None = None) -> SweepResult:
    """Run every unfinished variant of a sweep and write ``OUT/results.csv`` and ``.parquet``."""
    source = source or (str(spec) if not isinstance(spec, SweepSpec) else "(in memory)")
    spec = spec if isinstance(spec, SweepSpec) else read_sweep(spec)
    out = Path(out)
    # the base and [set] must hold before anything runs (read_sweep checked a file's; a spec made in code not)
    problems = base_problems(spec.base, fixed_overrides(spec))
    if problems:
        refuse(source, problems)
    prepare_sweep_dir(out)

    book = _Book(spec, out, source, variants(spec))
    before = _manifest_variants(out)     # a rerun keeps the finished times of the variants it skips
    result = SweepResult(out=out.resolve(), table=None)
    todo: list[Variant] = []
    for v in book.variants:
        run_dir = out / "variants" / v.name
        try:
            scenario = load_scenario(spec.base, v.overrides)
        except InputError as exc:          # invalid values: this variant's failure, not the sweep's
            book.enter(v.name, {"status": "failed", "error": str(exc)})
            continue
        # (the resolved TOML only where a run may be finished: it is a third of the time a variant takes here)
        summary = finished_summary(run_dir, scenario.to_toml()) if (run_dir / SUMMARY).is_file() else None
        if summary is None or (spec.analyze and not (run_dir / ANALYSIS).is_file()):
            todo.append(v)
            book.enter(v.name, {"status": "pending", "error": ""})
            continue
        row = {"status": "ok", "error": "", **summary_columns(summary)}
        if spec.analyze:
            try:
                row.update(analysis_columns(json.loads((run_dir / ANALYSIS).read_text(encoding="utf-8"))))
            except (OSError, ValueError, AttributeError, TypeError, KeyError):   # damaged: run it again
                todo.append(v)
                book.enter(v.name, {"status": "pending", "error": ""})
                continue
        book.enter(v.name, row)
        finished = before.get(v.name, {}).get("finished") if isinstance(before.get(v.name), dict) else None
        if isinstance(finished, str):
            book.state[v.name]["finished"] = finished
        result.skipped.append(v.name)

    # connect before writing anything: an unreachable scheduler is bad input, and leaves nothing
    client, cluster = _client(scheduler, workers, processes) if todo else (None, None)
    try:
        (out / "variants").mkdir(parents=True, exist_ok=True)
        book.save()
        if todo:
            _run_tasks(book, todo, client, threads, progress)
            result.ran = [v.name for v in todo]
    finally:
        if client is not None:
            client.close()
        if cluster is not None:
            cluster.close()
    result.failed = {name: row["error"] for name, row in book.rows.items() if row["status"] != "ok"}

    result.table = book.table()
    write_text(out / "results.csv", result.table.to_csv(index=False))
    write_bytes(out / "results.parquet", result.table.to_parquet(index=False))
    result.files = [out / "results.csv", out / "results.parquet", out / MANIFEST]
    return result


def _run_tasks(book: _Book, todo: list[Variant], client, threads: int | None, progress: bool) -> None:
    """Submit ``todo`` and enter each row as its task ends (manifest saved each time)."""
    from distributed import as_completed

    futures = {}
    for v in todo:
        run_dir = str((book.out / "variants" / v.name).resolve())
        fut = client.submit(run_variant, book.spec.base, list(v.overrides), run_dir, book.spec.analyze,
                            threads, key=f"siloflow-{v.name}-{uuid.uuid4().hex[:8]}", pure=False)
        futures[fut] = v
    ok = failed = 0
    saver = _Saver(book)
    try:
        with Progress(len(todo), f"sweep {book.spec.name}", unit="variant", enabled=progress) as bar:
            for fut in as_completed(futures):
                try:
                    row = fut.result()
                except Exception as exc:  # noqa: BLE001 - e.g. a worker that died: the variant failed
                    row = {"status": "failed", "error": f"{type(exc).__name__}: {exc}"}
                book.enter(futures[fut].name, row, finished=True)
                saver.changed()
                ok, failed = (ok + 1, failed) if row["status"] == "ok" else (ok, failed + 1)
                bar.update(1, ok=ok, failed=failed)
    finally:
        saver.flush()       # stopped (Ctrl-C) or done: the manifest has every variant that ended


class _Saver:
    """Saves the manifest as variants end, but spends at most about 1/:attr:`SHARE` of the time
    writing it: each save writes every variant, so saving after each one of a sweep of 10,000
    (a 4 MB manifest, 0.3 s a save) would take 50 minutes, growing as the square of the sweep."""

    SHARE = 20

    def __init__(self, book: _Book):
        self.book, self.pending, self.next_at = book, False, 0.0

    def changed(self) -> None:
        self.pending = True
        if time.monotonic() >= self.next_at:
            self.flush()

    def flush(self) -> None:
        if not self.pending:
            return
        t0 = time.monotonic()
        self.book.save()
        t1 = time.monotonic()
        self.pending, self.next_at = False, t1 + self.SHARE * (t1 - t0)
