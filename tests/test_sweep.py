"""``siloflow sweep``: variants on Dask, one table, failures reported, resumable; and the
Beverloo fit against its closed form. Tiny void-quick variants (a fraction of a second each) on
an in-process cluster, except one test of the default cluster of worker processes.

The table keeps one type a column, as parquet needs: a failed variant's value or a figure no
variant has is NaN in a float column, and whole numbers too large for int64 stay floats. A
sweep file with nothing to run (an empty seed list) and a Beverloo fit that cannot hold (fewer
than three widths, a model that drains at the rate it is given, rates that do not grow with the
width) are refused before any variant runs."""

import json
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from siloflow.analysis.beverloo import beverloo_rate, fit_beverloo
from siloflow.cli import main
from siloflow.errors import InputError
from siloflow.report.beverloo import fit_sweep
from siloflow.report.sweep import sweep
from siloflow.report.sweep_file import Range, parse_sweep, variants
from siloflow.scenario import load_scenario

SHORT = "\n[set.run]\nduration = 2.0\nsnapshot_interval = 0.5\n"


def write(tmp_path, text) -> Path:
    """A void-quick sweep file: ``text`` (top-level keys, then tables) and short runs."""
    path = tmp_path / "s.toml"
    path.write_text('scenario = "void-quick"\n' + text + SHORT)
    return path


def run_sweep(path, out, **kw):
    return sweep(path, out, workers=2, processes=False, progress=False, **kw)


def test_product_sweep_table_has_one_row_per_variant(tmp_path):
    path = write(tmp_path, 'seeds = 2\n[vary]\n"void.injection_rate" = {start = 5, stop = 15, num = 3}\n')
    res = run_sweep(path, tmp_path / "out")
    t = res.table
    assert len(t) == 6 and sorted(res.ran) == sorted(t["variant"]) and not res.failed
    assert list(t.columns[:5]) == ["variant", "void.injection_rate", "seed", "status", "error"]
    assert sorted(zip(t["void.injection_rate"], t["seed"])) == [(r, s) for r in (5, 10, 15) for s in (1, 2)]
    # each row is its own run: the resolved scenario has the variant's values, and the void model
    # drains one particle per void, so the measured rate is the varied injection rate
    for _, row in t.iterrows():
        run_dir = tmp_path / "out" / row["run_dir"]
        scn = load_scenario(str(run_dir / "scenario.toml"))
        assert (scn.void.injection_rate, scn.seed, scn.run.duration) == (row["void.injection_rate"], row["seed"], 2.0)
        summary = json.loads((run_dir / "summary.json").read_text())
        assert row["discharged"] == summary["discharged"] and row["wall_time_s"] == summary["wall_time_s"]
        assert row["discharge_rate"] == pytest.approx(row["void.injection_rate"], rel=1e-6)
    assert len(set(t["discharged"])) > 1
    back = pd.read_parquet(tmp_path / "out" / "results.parquet")
    pd.testing.assert_frame_equal(back, t)
    csv = pd.read_csv(tmp_path / "out" / "results.csv")
    assert list(csv["variant"]) == list(t["variant"])
    manifest = json.loads((tmp_path / "out" / "sweep.json").read_text())
    assert {v["status"] for v in manifest["variants"].values()} == {"ok"}


def test_zip_mode_pairs_values_and_analysis_adds_columns(tmp_path):
    path = write(tmp_path, 'mode = "zip"\nanalyze = true\n[vary]\n"orifice.width" = [2.0, 4.0]\n'
                 '"void.injection_rate" = [6.0, 12.0]\n')
    t = run_sweep(path, tmp_path / "out").table
    assert list(zip(t["orifice.width"], t["void.injection_rate"])) == [(2.0, 6.0), (4.0, 12.0)]
    for col in ("analysis_discharge_rate", "b_p", "Pe", "packing_fraction"):
        assert col in t
    # the analysis counts the discharge from the trajectory, independently of the run's summary
    assert t["analysis_discharge_rate"].to_numpy() == pytest.approx(t["void.injection_rate"].to_numpy(), rel=0.05)
    assert any(c.startswith("profile_variance_z") for c in t.columns)
    assert (tmp_path / "out" / "variants" / t["variant"][0] / "analysis.json").is_file()


def test_turning_analysis_on_analyses_finished_runs_without_rerunning_them(tmp_path):
    path = write(tmp_path, "seeds = [1, 2]\n")
    out = tmp_path / "out"
    first = run_sweep(path, out)
    assert "b_p" not in first.table
    summaries = sorted(out.glob("variants/*/summary.json"))
    mtimes = [p.stat().st_mtime_ns for p in summaries]
    path.write_text(path.read_text().replace("seeds", "analyze = true\nseeds"))
    again = run_sweep(path, out)
    assert sorted(again.ran) == ["seed=1", "seed=2"] and "b_p" in again.table
    assert [p.stat().st_mtime_ns for p in summaries] == mtimes
    assert len(list(out.glob("variants/*/analysis.json"))) == 2
    # a damaged analysis.json is analysed again, not a traceback that stops the sweep
    (out / "variants" / "seed=2" / "analysis.json").write_text("[1, 2")
    third = run_sweep(path, out)
    assert third.ran == ["seed=2"] and third.skipped == ["seed=1"] and third.table["b_p"].notna().all()


def test_a_failing_variant_is_reported_and_the_others_finish(tmp_path, capsys):
    path = write(tmp_path, '[vary]\n"orifice.width" = [2.0, 99.0, 4.0, 6.0]\n')
    out = tmp_path / "out"
    # a variant that fails on its worker: its directory holds something that is not a run
    junk = out / "variants" / "orifice.width=6"
    junk.mkdir(parents=True)
    (junk / "notes.txt").write_text("mine")
    (out / "sweep.json").write_text("{}")
    rc = main(["sweep", str(path), "--out", str(out), "--workers", "2", "--quiet"])
    captured = capsys.readouterr()
    assert rc == 1 and "Traceback" not in captured.out + captured.err
    t = pd.read_csv(out / "results.csv", keep_default_na=False)
    status = dict(zip(t["variant"], t["status"]))
    assert status == {"orifice.width=2": "ok", "orifice.width=99": "failed", "orifice.width=4": "ok",
                      "orifice.width=6": "failed"}
    errors = dict(zip(t["variant"], t["error"]))
    assert "orifice.width: 99.0 is wider than container.width = 30.0" in errors["orifice.width=99"]
    assert "not a siloflow run directory" in errors["orifice.width=6"]
    assert "orifice.width=99" in captured.out and "is wider than" in captured.out
    assert "2 of 4 variants failed" in captured.err
    assert (junk / "notes.txt").read_text() == "mine"


def test_rerun_resumes_running_only_unfinished_variants(tmp_path):
    path = write(tmp_path, '[vary]\n"orifice.width" = [2.0, 3.0, 4.0, 5.0]\n')
    out = tmp_path / "out"
    first = run_sweep(path, out)
    summaries = {n: out / "variants" / n / "summary.json" for n in first.table["variant"]}
    mtimes = {n: p.stat().st_mtime_ns for n, p in summaries.items()}
    # interrupted variants: one whose run never wrote summary.json (its checkpoint is there), one
    # that never started (no directory)
    summaries["orifice.width=3"].unlink()
    shutil.rmtree(out / "variants" / "orifice.width=5")
    again = run_sweep(path, out)
    assert sorted(again.ran) == ["orifice.width=3", "orifice.width=5"]
    assert sorted(again.skipped) == ["orifice.width=2", "orifice.width=4"]
    for name in ("orifice.width=2", "orifice.width=4"):
        assert summaries[name].stat().st_mtime_ns == mtimes[name]
    for name in ("orifice.width=3", "orifice.width=5"):
        assert summaries[name].stat().st_mtime_ns > mtimes[name]
    # the same scenarios and seeds give the same runs, resumed or not
    timing = ["wall_time_s", "particle_steps_per_s"]
    pd.testing.assert_frame_equal(again.table.drop(columns=timing), first.table.drop(columns=timing))
    # a new value runs alone; a changed [set] changes every scenario, so all run again
    path.write_text(path.read_text().replace("5.0]", "5.0, 6.0]"))
    assert run_sweep(path, out).ran == ["orifice.width=6"]
    path.write_text(path.read_text().replace("duration = 2.0", "duration = 1.5"))
    assert len(run_sweep(path, out).ran) == 5


@pytest.mark.slow
def test_interrupted_sweep_resumes_from_the_checkpoint(tmp_path):
    """Ctrl-C (SIGINT) while a long variant runs (~16 s of work; 3,000 tau took 4 s, less than
    the workers' grace, and sometimes finished first): exit 130 within the workers' few seconds
    of grace, the manifest has it pending; the rerun skips the finished variant and continues
    the long one from its checkpoint."""
    path = tmp_path / "s.toml"
    path.write_text('scenario = "void-quick"\n[set.run]\nreinsert = true\nsnapshot_interval = 1.0\n'
                    '[vary]\n"run.duration" = [2.0, 12000.0]\n')
    out = tmp_path / "out"
    long_dir = out / "variants" / "run.duration=12000"
    cmd = [sys.executable, "-m", "siloflow.cli", "sweep", str(path), "--out", str(out), "--workers", "1", "--quiet"]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline and proc.poll() is None:
        time.sleep(0.1)
        try:
            status = json.loads((out / "sweep.json").read_text())["variants"]["run.duration=2"]["status"]
        except (OSError, ValueError, KeyError):
            continue
        if status == "ok" and (long_dir / "checkpoint.npz").is_file():
            break
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 130 and err.strip() == "siloflow: interrupted"
    manifest = json.loads((out / "sweep.json").read_text())["variants"]
    assert manifest["run.duration=2"]["status"] == "ok" and manifest["run.duration=12000"]["status"] == "pending"
    assert not (long_dir / "summary.json").exists()
    again = sweep(path, out, workers=1, processes=False, progress=False)
    assert again.ran == ["run.duration=12000"] and again.skipped == ["run.duration=2"]
    summary = json.loads((long_dir / "summary.json").read_text())
    assert summary["resumed_after_frame"] > 0 and summary["frames"] == 12001


def test_default_cluster_of_processes_and_a_running_scheduler(tmp_path, capsys):
    from distributed import LocalCluster

    path = write(tmp_path, "seeds = [3, 4]\n")
    assert main(["sweep", str(path), "--out", str(tmp_path / "a"), "--workers", "2", "--quiet"]) == 0
    assert "2 variants: 2 ran, 0 already done, 0 failed" in capsys.readouterr().out
    with LocalCluster(n_workers=1, threads_per_worker=1, processes=False, dashboard_address=None) as cluster:
        assert main(["sweep", str(path), "--out", str(tmp_path / "b"), "--scheduler", cluster.scheduler_address,
                     "--quiet"]) == 0
    a = pd.read_parquet(tmp_path / "a" / "results.parquet")
    b = pd.read_parquet(tmp_path / "b" / "results.parquet")
    assert list(a["seed"]) == [3, 4]
    assert list(a["discharged"]) == list(b["discharged"])   # same scenario and seed, same run


def test_unreachable_scheduler_exits_2_and_writes_nothing(tmp_path, capsys, monkeypatch):
    import socket

    import siloflow.report.sweep as sweep_module

    monkeypatch.setattr(sweep_module, "CONNECT_TIMEOUT", "1s")
    with socket.socket() as s:          # a port nobody listens on
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    out = tmp_path / "out"
    assert main(["sweep", str(write(tmp_path, "seeds = 1\n")), "--out", str(out),
                 "--scheduler", f"tcp://127.0.0.1:{port}"]) == 2
    assert f"--scheduler tcp://127.0.0.1:{port}: cannot connect" in capsys.readouterr().err
    assert not out.exists()


@pytest.mark.parametrize("text, message", [
    ('[vary]\n"orifice.width" = [2.0]\nspeed = [3]\n', "vary.speed: not a scenario key"),
    ('mode = "all"\n[vary]\n"orifice.width" = [2.0]\n', "mode: Input should be 'product' or 'zip'"),
    ('colour = "red"\n[vary]\n"orifice.width" = [2.0]\n', "colour: unknown key"),
    ('[vary]\n"orifice.width" = {start = 1, stop = 3}\n', "vary.orifice.width.num: Field required"),
    ('[vary]\n"orifice.width" = 3\n', "vary.orifice.width: expected a list of values or a range"),
    ('mode = "zip"\n[vary]\n"orifice.width" = [2.0, 3.0]\nseed = [1]\n', 'mode = "zip" needs lists of one length'),
    ('seeds = 0\n', "seeds: Input should be greater than or equal to 1"),
    ('analyze = "yes"\nseeds = 1\n', "analyze: Input should be a valid boolean"),
    ('', "vary: nothing to vary"),
    ('[vary.run]\nduration = [1, 1.0]\n', "two variants have the same values (run.duration=1)"),
])
def test_bad_sweep_file_exits_2_naming_the_key(tmp_path, capsys, text, message):
    path = write(tmp_path, text)
    out = tmp_path / "out"
    assert main(["sweep", str(path), "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert err.startswith(f"siloflow: error: {path}: ") and message in err and "Traceback" not in err
    assert not out.exists()


def test_every_problem_of_a_sweep_file_at_once(tmp_path, capsys):
    path = write(tmp_path, 'seedz = 2\n[set]\n"run.durration" = 3\n[vary]\n"orifice.widht" = [1]\n"dem.mu" = 3\n')
    assert main(["sweep", str(path), "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err
    assert f"{path}: 4 problems:\n" in err, err
    for message in ("seedz: unknown key", "set.run.durration: not a scenario key", "vary.orifice.widht: not a scenario key",
                    "vary.dem.mu: expected a list of values or a range"):
        assert f"\n  {message}" in err, err
    assert not (tmp_path / "out").exists()


def test_bad_set_keys_and_the_values_they_make_invalid_at_once(tmp_path, capsys):
    """An unknown [set] key does not hide what the other [set] values do to the base scenario:
    every problem in one message, as ``siloflow run --set`` gives them."""
    path = tmp_path / "s.toml"
    path.write_text('scenario = "void-quick"\nseeds = [1, 1]\n[set]\n"run.durration" = 5.0\n'
                    '"container.width" = -1\n"bands.count" = 0\n')
    out = tmp_path / "out"
    assert main(["sweep", str(path), "--out", str(out)]) == 2
    assert capsys.readouterr().err == (
        f"siloflow: error: {path}: 4 problems:\n"
        "  set.run.durration: not a scenario key (a dotted key such as orifice.width; "
        "see `siloflow scenarios --show NAME`)\n"
        "  seeds: repeats a seed\n"
        "  the base scenario with [set]: void-quick (built-in): container.width: Input should be greater than 0 "
        "(got -1)\n"
        "  the base scenario with [set]: void-quick (built-in): bands.count: Input should be greater than or "
        "equal to 1 (got 0)\n")
    assert not out.exists()
    # a sweep made in code is checked the same way when it runs
    spec = parse_sweep('scenario = "void-quick"\nseeds = 1\n')
    spec.set.update({"container.width": -1, "bands.count": 0})
    with pytest.raises(InputError, match=r"^\(in memory\): 2 problems:\n  the base scenario with \[set\]: "):
        run_sweep(spec, out)
    assert not out.exists()


def test_bad_base_scenario_and_out_dir_exit_2(tmp_path, capsys):
    path = tmp_path / "s.toml"
    path.write_text('scenario = "no-such-silo"\nseeds = 1\n')
    assert main(["sweep", str(path), "--out", str(tmp_path / "o")]) == 2
    assert "'no-such-silo' is neither a scenario file nor a built-in" in capsys.readouterr().err
    path.write_text('scenario = "void-quick"\nseeds = 1\n[set]\n"orifice.width" = 99.0\n')
    assert main(["sweep", str(path), "--out", str(tmp_path / "o")]) == 2
    assert f"{path}: the base scenario with [set]: void-quick (built-in): orifice.width: 99.0 is wider" \
        in capsys.readouterr().err
    assert main(["sweep", str(tmp_path / "none.toml")]) == 2
    assert "none.toml: no such sweep file" in capsys.readouterr().err
    path.write_text('scenario = "void-quick"\nseeds = 1\n')
    (tmp_path / "o" / "x").mkdir(parents=True)
    assert main(["sweep", str(path), "--out", str(tmp_path / "o")]) == 2
    assert "holds no sweep.json: not a sweep" in capsys.readouterr().err
    assert not (tmp_path / "o" / "variants").exists()
    assert not (tmp_path / "o").joinpath("sweep.json").exists()


def test_scenario_paths_are_relative_to_the_sweep_file(tmp_path):
    (tmp_path / "silo.toml").write_text(load_scenario("void-quick").to_toml())
    sub = tmp_path / "sweeps"
    sub.mkdir()
    spec = parse_sweep('scenario = "../silo.toml"\nseeds = [1, 2]\n', "x.toml", base_dir=sub)
    assert spec.base == str((tmp_path / "silo.toml").resolve())
    v = variants(spec)
    assert [x.name for x in v] == ["seed=1", "seed=2"]
    assert load_scenario(spec.base, v[1].overrides).seed == 2


def test_a_folder_named_as_a_builtin_is_not_the_base_scenario(tmp_path, monkeypatch):
    """A run's --out named after its built-in (``siloflow run void-quick --out void-quick``) beside
    the sweep file: ``scenario = "void-quick"`` is still the built-in, as for ``siloflow run``."""
    (tmp_path / "void-quick").mkdir()
    monkeypatch.chdir(tmp_path)
    spec = parse_sweep('scenario = "void-quick"\nseeds = 1\n', "s.toml", base_dir=tmp_path)
    assert spec.base == "void-quick"
    assert load_scenario(spec.base, variants(spec)[0].overrides).model == "void"
    # a path to the folder is still refused, naming it
    with pytest.raises(InputError, match=r"void-quick: is a directory, not a scenario file"):
        parse_sweep('scenario = "./void-quick"\nseeds = 1\n', "s.toml", base_dir=tmp_path)


def test_ranges_are_inclusive_and_keep_integers():
    spec = parse_sweep('scenario = "void-quick"\n[vary]\n"bands.count" = {start = 2, stop = 8, num = 4}\n'
                       '"void.injection_rate" = {start = 1, stop = 100, num = 3, log = true}\n')
    axes = spec.axes()
    assert axes["bands.count"] == [2, 4, 6, 8] and all(isinstance(x, int) for x in axes["bands.count"])
    assert axes["void.injection_rate"] == [1, 10, 100]
    assert len(variants(spec)) == 12
    spec = parse_sweep('scenario = "void-quick"\n[vary]\n"orifice.width" = {start = 0.1, stop = 0.3, num = 3}\n')
    assert spec.axes()["orifice.width"] == [0.1, 0.2, 0.3]


def write_bare(tmp_path, text):
    """A void-quick sweep file of ``text`` alone: the scenario's own run length and snapshots."""
    path = tmp_path / "s.toml"
    path.write_text('scenario = "void-quick"\n' + text)
    return path


def test_an_empty_seed_list_exits_2_naming_seeds(tmp_path, capsys):
    """seeds = [] is refused before anything is written: it gives no variant to run."""
    out = tmp_path / "out"
    assert main(["sweep", str(write_bare(tmp_path, "seeds = []\n")), "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert "seeds: an empty list" in err and "Traceback" not in err
    assert not out.exists()


def test_integer_ranges_beyond_int64_stay_floats():
    """Whole numbers past 2**53 stay floats: as Python ints they are too large for parquet's int64."""
    big = Range(start=1, stop=1e20, num=2, log=True).values()
    assert big == [1.0, 1e20] and all(type(v) is float for v in big)
    small = Range(start=1, stop=1000, num=4, log=True).values()
    assert small == [1, 10, 100, 1000] and all(type(v) is int for v in small)


def test_a_figure_no_variant_has_is_a_float_column(tmp_path, capsys):
    """Two snapshots in the second half: no variant has a rate error. The column is float64 NaN,
    not None (object), so that results.parquet keeps its type and `siloflow sweep` can print
    the rows."""
    path = write_bare(tmp_path, '[set]\n"run.duration" = 2.0\n[vary]\n"orifice.width" = [2.0]\n')
    res = sweep(path, tmp_path / "out", workers=1, processes=False, progress=False)
    t = res.table
    assert t["discharge_rate_error"].dtype == "float64" and t["discharge_rate_error"].isna().all()
    pd.testing.assert_frame_equal(pd.read_parquet(tmp_path / "out" / "results.parquet"), t)
    # the command line's report of the same (finished) sweep
    assert main(["sweep", str(path), "--out", str(tmp_path / "out"), "--quiet"]) == 0
    assert "orifice.width=2" in capsys.readouterr().out


def test_a_bad_value_in_a_varied_list_leaves_the_column_numeric(tmp_path):
    """The variant of the bad value fails and its value is NaN: the column stays float64, not
    strings ('2.0', 'a', '4.0'), in results.parquet."""
    import pandas as pd

    from siloflow.report.sweep import sweep

    path = tmp_path / "s.toml"
    path.write_text('scenario = "void-quick"\n[set]\n"run.duration" = 2.0\n[vary]\n"orifice.width" = [2.0, "a", 4.0]\n')
    res = sweep(path, tmp_path / "out", workers=1, processes=False, progress=False)
    t = pd.read_parquet(tmp_path / "out" / "results.parquet")
    assert t["orifice.width"].dtype == "float64" and t["orifice.width"].isna().sum() == 1
    assert list(t["status"]) == ["ok", "failed", "ok"] and len(res.failed) == 1


def _sweep_file(tmp_path, widths, scenario="void-quick"):
    """A sweep file over ``widths`` (a TOML list) of 4 tau runs."""
    path = tmp_path / "s.toml"
    path.write_text(f'scenario = "{scenario}"\n[set]\n"run.duration" = 4.0\n'
                    f'[vary]\n"orifice.width" = {widths}\n')
    return path


def test_a_rerun_keeps_the_finished_times_of_the_variants_it_skips(tmp_path):
    path, out = _sweep_file(tmp_path, "[2.0]"), tmp_path / "out"
    sweep(path, out, workers=1, processes=False, progress=False)
    first = json.loads((out / "sweep.json").read_text())["variants"]["orifice.width=2"]["finished"]
    res = sweep(path, out, workers=1, processes=False, progress=False)
    assert res.skipped == ["orifice.width=2"]
    assert json.loads((out / "sweep.json").read_text())["variants"]["orifice.width=2"]["finished"] == first


# ---- Beverloo's law -----------------------------------------------------------------------------

def test_beverloo_fit_recovers_the_law_with_honest_errors():
    """Synthetic rates from the closed form with Gaussian noise of known sigma: the fitted C and
    k scatter around the truth by their own error bars (pulls of unit spread)."""
    rng = np.random.default_rng(7)
    D = np.array([4.0, 5.0, 6.0, 7.0, 8.0, 10.0])
    truth = beverloo_rate(D, C=0.58, k=1.5, rho_b=1.1, exponent=2.5)
    sigma = 0.03 * truth
    pulls = []
    for _ in range(300):
        fit = fit_beverloo(D, truth + rng.normal(0, sigma), sigma, exponent=2.5, rho_b=1.1)
        pulls.append(((fit.C - 0.58) / fit.C_err, (fit.k - 1.5) / fit.k_err))
    pulls = np.array(pulls)
    # 300 fits: the mean of a unit-variance pull is within 4/sqrt(300) = 0.23 of 0, its spread
    # within ~0.2 of 1 (errors scaled up by chi^2 when it exceeds 1 make it a little narrower)
    assert np.all(np.abs(pulls.mean(axis=0)) < 0.23)
    assert np.all((pulls.std(axis=0) > 0.75) & (pulls.std(axis=0) < 1.2))


def test_beverloo_fit_refuses_too_few_widths_and_jammed_orifices():
    with pytest.raises(InputError, match="three orifice widths"):
        fit_beverloo([4.0, 4.0, 5.0], [1.0, 1.1, 2.0], None, exponent=1.5, rho_b=1.0)
    with pytest.raises(InputError, match="drained nothing"):
        fit_beverloo([2.0, 4.0, 5.0], [0.0, 1.1, 2.0], None, exponent=1.5, rho_b=1.0)


def test_fit_sweep_on_a_slit_table(tmp_path):
    """A 3D slit sweep's table (rates made from the law): C and k come back, with the depth as
    the slit's length and rho_b from the measured packing fraction; the figure is drawn."""
    scn = load_scenario("dem-quick", ["orifice.shape=slit"])
    widths = np.array([3.0, 4.0, 5.0, 6.0, 7.0])
    rows = []
    for w in widths:
        name = f"orifice.width={w:g}"
        (tmp_path / "variants" / name).mkdir(parents=True)
        (tmp_path / "variants" / name / "scenario.toml").write_text(
            load_scenario("dem-quick", ["orifice.shape=slit", f"orifice.width={w}"]).to_toml())
        rate = float(beverloo_rate(w, C=0.6, k=1.4, rho_b=0.62 / (np.pi / 6), exponent=1.5, length=scn.container.depth))
        rows.append({"variant": name, "orifice.width": w, "status": "ok", "error": "", "discharge_rate": rate,
                     "discharge_rate_error": 0.01 * rate, "packing_fraction": 0.62,
                     "run_dir": f"variants/{name}"})
    data = fit_sweep(tmp_path, pd.DataFrame(rows))
    assert data["C"] == pytest.approx(0.6, rel=1e-4) and data["k"] == pytest.approx(1.4, abs=1e-4)
    assert data["exponent"] == 1.5 and data["length"] == scn.container.depth and not data["notes"]
    assert data["rho_b"] == pytest.approx(0.62 / (np.pi / 6))
    assert (tmp_path / "beverloo.png").stat().st_size > 0
    assert json.loads((tmp_path / "beverloo.json").read_text())["k"] == pytest.approx(1.4, abs=1e-4)
    other = pd.DataFrame(rows).assign(**{"dem.mu": 0.5})
    other = other[["variant", "orifice.width", "dem.mu"] + [c for c in other.columns if c not in
                                                            ("variant", "orifice.width", "dem.mu")]]
    with pytest.raises(InputError, match="also varies dem.mu"):
        fit_sweep(tmp_path, other)


def test_a_beverloo_fit_that_cannot_hold_is_refused():
    """Rates that do not grow with the width are refused, not fitted (C = 2e-10, k = 0)."""
    from siloflow.analysis.beverloo import fit_beverloo
    from siloflow.errors import InputError

    with pytest.raises(InputError, match="does not grow with the orifice width"):
        fit_beverloo([2.0, 3.0, 4.0], [5.0, 5.0, 4.9], None, exponent=2.5, rho_b=1.0)


def test_fit_beverloo_over_two_widths_is_refused_before_the_sweep_runs(tmp_path, capsys):
    out = tmp_path / "out"
    assert main(["sweep", str(_sweep_file(tmp_path, "[2.0, 4.0]", "dem-quick")), "--out", str(out), "--fit",
                 "beverloo", "--quiet"]) == 2
    err = capsys.readouterr().err
    assert "three orifice widths at least" in err and "over 2" in err and "Traceback" not in err
    assert not out.exists()
    # a void or spot sweep drains at the rate it is given: nothing to fit (a fit gives C = 6e-16, k = -7e10)
    assert main(["sweep", str(_sweep_file(tmp_path, "[2.0, 3.0, 4.0]")), "--out", str(out), "--fit",
                 "beverloo", "--quiet"]) == 2
    assert "a void model, which drains at the rate it is given" in capsys.readouterr().err
    assert not out.exists()


def test_the_sweeps_workers_leave_ctrl_c_to_the_sweep():
    # Ctrl-C reaches the whole process group: workers that took it printed their tracebacks
    import signal

    from siloflow.report.sweep import _client

    client, cluster = _client(None, 1, processes=True)
    try:
        handlers = client.run(lambda: int(signal.getsignal(signal.SIGINT) == signal.SIG_IGN))
        assert list(handlers.values()) == [1]
        assert signal.getsignal(signal.SIGINT) is signal.default_int_handler   # the sweep's own is back
    finally:
        client.close()
        cluster.close()
