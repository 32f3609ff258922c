"""No value of any numeric key crashes, hangs or panics a run (issue 14).

Every numeric key of the schema is set to each of inf, -inf, nan, 0, -1, 1e308 and 1e-300 on each quick
scenario, with a short run: the command must end with exit 0 (a value that validates runs) or 2
(a clear error naming the key), quickly, and never with a traceback or an engine panic.
Before issue 14, container sizes, run.duration, run.reinsert_height, void.injection_rate,
spot.radius, dem.pour_high and units.d crashed (engine capacity overflow, int conversions),
spot.b_s and spot.dz hung a spot's climb, a tiny spot.w asked for 1e300 spots and a tiny
container.fill_height reached the engine's own error. The whole walk takes about 20 s.
"""

import math
import time

import pytest

from siloflow.cli import main
from siloflow.scenario import builtin_names
from siloflow.scenario.schema import Scenario, schema_keys

VALUES = ["inf", "-inf", "nan", "0", "-1", "1e308", "1e-300"]
#: Short runs (and a small DEM pour) so that a value that validates ends in a second or so.
SHORT = {"void-quick": ["run.duration=2", "run.snapshot_interval=1"],
         "spot-quick": ["run.duration=2", "run.snapshot_interval=1", "container.width=14",
                        "container.fill_height=14"],
         "dem-quick": ["run.duration=0.05", "run.snapshot_interval=0.05", "particles.count=60",
                       "dem.settle_max_time=0.5"]}
SECONDS = 20.0


def numeric_keys() -> list[str]:
    """The schema's keys that take a number (floats and ints, bools and strings left out)."""
    def annotation(key):
        model = Scenario
        *tables, last = key.split(".")
        for t in tables:
            model = model.model_fields[t].annotation
        field = model.model_fields["from_" if last == "from" else last]
        return str(field.annotation)
    return [k for k in schema_keys() if ("float" in annotation(k) or "int" in annotation(k)
                                         or "Literal[2, 3]" in annotation(k))]


def test_numeric_keys_cover_the_schema():
    keys = numeric_keys()
    assert {"container.width", "seed", "dimension", "particles.count", "dem.kn", "spot.dz"} <= set(keys)
    assert not {"name", "model", "run.reinsert", "particles.from", "orifice.shape"} & set(keys)


def _run(capsys, tmp_path, scenario, key, value):
    out = tmp_path / f"{key}={value}"
    args = ["run", scenario, "--out", str(out), "--quiet", "--no-figures"]
    for s in SHORT[scenario] + [f"{key}={value}"]:
        args += ["--set", s]
    t0 = time.perf_counter()
    rc = main(args)   # a traceback or PanicException would escape main and fail the test
    took = time.perf_counter() - t0
    err = capsys.readouterr().err
    assert rc in (0, 2), f"{key}={value}: exit {rc}: {err}"
    assert "Traceback" not in err and "panicked" not in err, err
    if rc == 2:
        assert key in err, f"{key}={value}: the message does not name the key: {err}"
    assert took < SECONDS, f"{key}={value}: took {took:.1f} s"


@pytest.mark.parametrize("value", VALUES)
def test_non_finite_floats_are_refused_naming_the_key(value, tmp_path, capsys):
    if math.isfinite(float(value)):
        pytest.skip("finite")
    out = tmp_path / "o"
    assert main(["run", "void-quick", "--out", str(out), "--quiet", "--set", f"container.width={value}"]) == 2
    assert f"container.width: Input should be a finite number (got {value})" in capsys.readouterr().err
    assert not out.exists()


@pytest.mark.parametrize("scenario", list(SHORT))
def test_every_numeric_key(scenario, tmp_path, capsys):
    for key in numeric_keys():
        for value in VALUES:
            _run(capsys, tmp_path, scenario, key, value)


def test_memory_estimate_names_the_keys(monkeypatch):
    from siloflow.errors import InputError
    from siloflow.scenario import limits, load_scenario

    monkeypatch.setattr(limits, "memory_bytes", lambda: 2.0**30)    # a 1 GiB machine
    load_scenario("dem-quick", ["particles.count=100000"])          # 0.2 GiB: fits
    with pytest.raises(InputError, match=r"container.width, container.depth, particles.count: this silo needs "
                                         r"about 1e\+06 particles .* of this machine's 1 GiB"):
        load_scenario("dem-quick", ["particles.count=1000000"])
    with pytest.raises(InputError, match=r"container.width, container.fill_height: .* lattice sites"):
        load_scenario("void-quick", ["container.width=30000", "container.fill_height=30000"])


@pytest.mark.parametrize("value", ["1e308", "1e6", "5.01"])
def test_a_relaxation_reach_beyond_two_spot_radii_is_refused(value, tmp_path, capsys):
    """spot.relax_reach = 1e6 asked the relaxer for a 14 TB grid (exit 134); the walk above
    leaves spot.relax off, where the reach is not used."""
    out = tmp_path / "o"
    assert main(["run", "spot-quick", "--out", str(out), "--quiet", "--set", "spot.relax=true",
                 "--set", f"spot.relax_reach={value}", "--set", "run.duration=1"]) == 2
    assert f"spot.relax_reach: {float(value)} is more than 2 x spot.radius = 2.5" in capsys.readouterr().err
    assert not out.exists()


#: The scenarios siloflow ships or runs on purpose, which the work limits must never refuse:
#: the built-ins, benchmarks/beverloo_sweep.toml's variants, and tests/test_interrupt.py's
#: deliberately long void run (1e8 voids, a minute).
SHIPPED = [(name, []) for name in builtin_names()] + [
    ("dem-quick", ['orifice.shape="slit"', "run.duration=4.0", "run.snapshot_interval=0.25", f"orifice.width={w}"])
    for w in (3.0, 4.0, 5.0, 6.0, 7.0)] + [
    ("void-quick", ["run.reinsert=true", "void.injection_rate=1e6", "run.duration=100", "run.snapshot_interval=100"])]


@pytest.mark.parametrize("name, sets", SHIPPED)
def test_shipped_scenarios_are_within_the_work_limits(name, sets):
    from siloflow.scenario import load_scenario, limits

    s = load_scenario(name, sets)
    assert limits.size_problems(s) == []


def test_the_pour_estimate_is_dem_choi_silos():
    """The pour as docs/scenario.md costs dem-choi-silo (benchmarks/lammps_engine.py): 50 batches,
    408 tau, 3.6e11 particle-steps; the whole run 8.8e11 with 100 tau of settling."""
    from siloflow.scenario import limits, load_scenario

    s = load_scenario("dem-choi-silo")
    pour = limits.pour_estimate(s, limits.particles_needed(s))
    assert pour["batches"] == 50 and pour["tau"] == pytest.approx(408, abs=1)
    assert pour["particle_steps"] == pytest.approx(3.56e11, rel=0.01)
    assert limits.MAX_WORK["dem"] > 10 * (pour["particle_steps"] + 174249 * 300 / 1e-4)


@pytest.mark.parametrize("sets, expect", [
    (["spot.discharge=1e9", "run.duration=1"], "spot.discharge, run.duration: about 5e+09 spots of 200 steps each"),
    (["spot.discharge=1e8", "run.duration=10", "run.reinsert=true"], "1e+12 spot steps of work, more than 1e+11"),
])
def test_a_spot_run_far_beyond_any_sensible_one_is_refused(sets, expect, tmp_path, capsys):
    out = tmp_path / "o"
    assert main(["run", "spot-quick", "--out", str(out), "--quiet", *[a for s in sets for a in ("--set", s)]]) == 2
    err = capsys.readouterr().err
    assert expect in err and "lower spot.discharge or run.duration" in err
    assert not out.exists()


def test_a_pour_of_one_particle_a_batch_is_refused(tmp_path, capsys):
    out = tmp_path / "o"
    assert main(["run", "dem-quick", "--out", str(out), "--quiet", "--set", "dem.pour_fraction=1e-6"]) == 2
    err = capsys.readouterr().err
    assert "dem.pour_fraction: a batch of 1e-06 of the pour region (1.5e+03 d^3) holds 0.0029 particles" in err
    assert "1000 batches over about 7.1e+03 tau" in err and not out.exists()
