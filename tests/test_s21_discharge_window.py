"""Session 21: ``siloflow analyze`` leaves a void or spot run's start-up transient out of the
discharge (docs/measurements.md §5.1). Until ~2 / (w x injection rate) the bed gives up fewer
particles than the steady rate, so a rate from the first frame read low (spot-quick: 4.2
particles/tau against its steady 5.04); the run's summary records the transient, and the
analysis starts the discharge's window there unless ``--start`` says otherwise."""

import json
import math

import pytest

from siloflow.analysis.suite import Options, measure
from siloflow.cli import main
from siloflow.io.source import open_source

QUIET = ["--quiet", "--no-figures"]


def discharge(src, **options):
    res = measure(src, Options(**options).resolved(src.geometry, len(src.trajectory)), only=("discharge",))
    return res.discharge, res.discharge_source


@pytest.fixture(scope="module")
def spot_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("s21") / "spot"
    assert main(["run", "spot-quick", "--out", str(out), *QUIET]) == 0
    return out, json.loads((out / "summary.json").read_text())


def test_the_discharge_window_starts_after_the_runs_transient(spot_run):
    out, summary = spot_run
    src = open_source(out)
    start = summary["transient"]["value"]
    assert src.transient == pytest.approx(start)
    (q, source), steady = discharge(src), summary["discharge_rate"]
    assert q.times[0] >= start and q.times[0] - start < 1.0 + 1e-9     # frames every tau
    assert "start-up transient" in source
    # the steady rate the run's summary measures (its second half), within both errors
    assert abs(q.rate - steady["value"]) < 3 * math.hypot(q.rate_err, steady["error"]), (q.rate, steady)
    # from the first frame (--start 0) the rate reads low, by about lag / duration (4.2 here)
    whole, _ = discharge(src, start=0.0)
    assert whole.times[0] == 0.0 and whole.rate < q.rate, (whole.rate, q.rate)
    assert abs(whole.rate - steady["value"]) > 2 * abs(q.rate - steady["value"]), (whole.rate, q.rate, steady)


def test_analyze_says_over_which_window(spot_run, capsys):
    out, summary = spot_run
    assert main(["analyze", str(out), "--out", str(out / "a"), "--no-figures"]) == 0
    line = next(l for l in capsys.readouterr().out.splitlines() if l.strip().startswith("discharge"))
    assert "the run's start-up left out" in line, line
    data = json.loads((out / "a" / "analysis.json").read_text())
    assert data["discharge"]["window"]["values"][0] >= summary["transient"]["value"]


def test_the_transient_travels_with_the_trajectory(spot_run, tmp_path):
    """/parameters transient_tau goes with the file (a copy, an export); a trajectory without it
    and without a run's summary.json beside it (another code's, an older export) keeps the
    whole window."""
    import h5py

    out, summary = spot_run
    lone = tmp_path / "copy.h5"
    lone.write_bytes((out / "trajectory.h5").read_bytes())
    assert open_source(lone).transient == pytest.approx(summary["transient"]["value"])
    with h5py.File(lone, "a") as f:
        del f["parameters"].attrs["transient_tau"]
    src = open_source(lone)
    assert src.transient is None
    assert discharge(src)[0].times[0] == 0.0
    # an exported dump's sidecar carries it too
    dump = tmp_path / "d.lammpstrj"
    assert main(["export", str(out), "--format", "lammps", "--out", str(dump)]) == 0
    assert open_source(dump).transient == pytest.approx(summary["transient"]["value"])
