"""A void or spot run's start-up transient (``run.loop.transient``: ~2 / (w x injection rate),
w = 1 for voids; docs/measurements.md §5.1). Until then the bed gives up fewer particles than the
steady rate, so a rate from the first frame reads low (spot-quick: 4.2 particles/tau against its
steady 5.04). The run's summary records the transient, and a run shorter than twice it says so
(the built-in scenarios are longer); the transient travels with the trajectory and its exports,
and ``siloflow analyze`` starts the discharge's window there unless ``--start`` says otherwise."""

import json
import math
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from siloflow.analysis.suite import Options, measure
from siloflow.cli import main
from siloflow.io.source import open_source
from siloflow.models.base import build_model
from siloflow.models.spot import particles_per_spot, spot_w
from siloflow.run.loop import transient
from siloflow.scenario import load_scenario

QUIET = ["--quiet", "--no-figures"]
SCENARIOS = Path(__file__).resolve().parent.parent / "scenarios"


def test_a_spot_or_void_run_shorter_than_its_transient_says_so(tmp_path, capsys):
    out = tmp_path / "spot"
    assert main(["run", "spot-quick", "--set", "run.duration=2", "--out", str(out), *QUIET]) == 0
    err = capsys.readouterr().err
    summary = json.loads((out / "summary.json").read_text())
    tr = summary["transient"]
    assert tr["unit"] == "tau" and 6 < tr["value"] < 10     # 2 / (w rate): w = 0.01, ~25 spots per tau
    assert tr["note"].startswith("run.duration = 2 tau is shorter than twice the spot model's start-up transient")
    assert f"siloflow: warning: {tr['note']}" in err and "run for at least" in err
    assert "note" not in summary["discharge_rate"]        # (the target note's reason would be wrong)
    out = tmp_path / "void"
    assert main(["run", "void-quick", "--set", "run.duration=0.3", "--set", "run.snapshot_interval=0.1",
                 "--out", str(out), *QUIET]) == 0
    assert "the void model's start-up transient (~0.2 tau" in capsys.readouterr().err
    # a closed floor drains nothing by design: no note
    assert main(["run", "spot-quick", "--set", "run.duration=2", "--set", "orifice.width=0",
                 "--out", str(tmp_path / "closed"), *QUIET]) == 0
    assert "transient" not in capsys.readouterr().err


def test_the_built_in_scenarios_are_past_their_transient(tmp_path, capsys):
    for name in ("spot-quick", "void-quick"):              # run: seconds
        out = tmp_path / name
        assert main(["run", name, "--out", str(out), *QUIET]) == 0
        assert "transient" not in capsys.readouterr().err
        tr = json.loads((out / "summary.json").read_text())["transient"]
        assert "note" not in tr and tr["value"] > 0
    # the others from their rate with the bulk N_s (a little above the measured one: the
    # estimate errs long); spot-silo-3d's packing alone takes minutes
    for path in sorted(SCENARIOS.glob("*.toml")):
        scn = load_scenario(str(path))
        if scn.model == "void":
            model = SimpleNamespace(clock=SimpleNamespace(rate=scn.void.injection_rate))
        elif scn.model == "spot":
            phi = scn.particles.packing_fraction
            w = spot_w(scn, phi)
            n_s = particles_per_spot(phi, scn.spot.radius, scn.dimension)
            model = SimpleNamespace(w=w, clock=SimpleNamespace(rate=scn.spot.injection_rate or scn.spot.discharge / (n_s * w)))
        else:
            assert transient(scn, None) is None
            continue
        assert scn.run.duration >= 2 * transient(scn, model), path.name
    # the demo's calibrated spot run (docs: w = 0.0173, 35.2 spots per tau, 30 tau)
    demo_spot = SimpleNamespace(model="spot")
    assert 30.0 >= 2 * transient(demo_spot, SimpleNamespace(w=0.0173, clock=SimpleNamespace(rate=35.2)))


def test_the_spot_discharge_lags_by_about_one_over_w_spots():
    """The estimate behind the transient: over 4 seeds of spot-quick the cumulative count's
    line over the second half crosses zero at ~1/(w rate), for w = 0.01 and 0.02 (10 seeds:
    0.87 and 1.00 of it, 0.12 between seeds). The estimate is good to a quarter: 4 standard
    errors of a 4-seed mean (0.06 each), which a lag of 0.87 passes and one of 0.7 or 1.3 fails."""
    for w in (0.01, 0.02):
        ratios = []
        for seed in range(1, 5):
            scn = load_scenario("spot-quick", [f"spot.w={w}", f"seed={seed}", "run.duration=30"])
            model = build_model(scn, threads=1)
            times = np.arange(0.0, 30.0 + 1e-9, 0.25)
            counts = []
            for t in times:
                model.advance_to(t)
                counts.append(model.discharged)
            late = times >= 15.0
            slope, intercept = np.polyfit(times[late], np.array(counts)[late], 1)
            ratios.append(-intercept / slope * w * model.clock.rate)
        assert abs(np.mean(ratios) - 1.0) < 4 * 0.12 / np.sqrt(len(ratios)), (w, ratios)


def discharge(src, **options):
    res = measure(src, Options(**options).resolved(src.geometry, len(src.trajectory)), only=("discharge",))
    return res.discharge, res.discharge_source


@pytest.fixture(scope="module")
def spot_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("transient") / "spot"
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
