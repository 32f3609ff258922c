"""The spot model's scenario plumbing: w rules, injection rate, start states, determinism; a
start packing denser than random close packing refused, and a run that misses its target
discharge saying so."""

import numpy as np
import pytest

from siloflow.cli import main
from siloflow.io.h5md import H5MDTrajectory
from siloflow.scenario import load_scenario
from siloflow.models.spot import SpotModel, particles_per_spot, spot_w
from siloflow.io.start_state import load_start_state
from siloflow.errors import InputError


def test_w_rules_and_rate_from_the_target_discharge():
    scn = load_scenario("spot-quick")
    assert spot_w(scn, 0.8) == pytest.approx(0.01)  # w = dphi/phi
    bazant = load_scenario("spot-quick", ["spot.w_rule=phi2"])
    assert spot_w(bazant, 0.8) == pytest.approx(0.01 / 0.8)  # w = dphi/phi^2
    assert spot_w(load_scenario("spot-quick", ["spot.w=0.003"]), 0.8) == 0.003
    assert particles_per_spot(0.6, 2.5, 3) == pytest.approx(75.0)  # docs/physics.md: ~75 for D = 5 d
    m = SpotModel(load_scenario("spot-quick", ["spot.discharge=8"]))
    phi = m.packing["packing_fraction"]
    assert 0.77 < phi <= 0.80 and m.packing["max_overlap"] <= 0.01
    assert m.injection_rate == pytest.approx(8.0 / (m.n_s * 0.01))
    # N_s measured on the packing is the formula's phi (2R)^2 less what the walls cut off.
    assert 0.85 * phi * 25.0 < m.n_s < 1.05 * phi * 25.0


def test_injection_rate_and_discharge_are_exclusive(tmp_path, capsys):
    out = tmp_path / "o"
    assert main(["run", "spot-quick", "--out", str(out), "--set", "spot.injection_rate=3", "--quiet"]) == 2
    assert "spot.injection_rate: give it or spot.discharge" in capsys.readouterr().err
    assert not out.exists()


def test_same_seed_same_run_and_a_run_restarts_from_its_own_frame(tmp_path):
    for name in ("a", "b"):
        assert main(["run", "spot-quick", "--out", str(tmp_path / name), "--quiet", "--no-figures",
                     "--set", "run.duration=5"]) == 0
    a = H5MDTrajectory(tmp_path / "a" / "trajectory.h5")
    b = H5MDTrajectory(tmp_path / "b" / "trajectory.h5")
    assert a.file["particles/all/position/value"][()].tobytes() == b.file["particles/all/position/value"][()].tobytes()
    last = a[-1]
    # particles.from = a run directory: its last frame, without the particles that left.
    assert main(["run", "spot-quick", "--out", str(tmp_path / "c"), "--quiet", "--no-figures",
                 "--set", f"particles.from='{tmp_path / 'a'}'", "--set", "run.duration=1"]) == 0
    c = H5MDTrajectory(tmp_path / "c" / "trajectory.h5")
    np.testing.assert_array_equal(c[0].positions, last.positions[last.present])



@pytest.mark.parametrize("extra", [[], ["--set", "spot.relax=true"]])
def test_spots_climbing_at_once_give_the_serial_run(tmp_path, extra):
    """--threads 2: the spots of an epoch climb at once (several at a time in this 40 d deep
    silo: each waits for the one above it to be ~10 d ahead, 15 d with relaxation), and the
    trajectory is the one-thread trajectory bit for bit (src/spot/mod.rs)."""
    import json
    runs = {}
    for threads in (1, 2):
        out = tmp_path / f"t{threads}"
        assert main(["run", "spot-quick", "--out", str(out), "--quiet", "--no-figures", "--threads", str(threads),
                     "--set", "run.duration=4", "--set", "run.reinsert=true", *extra]) == 0
        runs[threads] = H5MDTrajectory(out / "trajectory.h5").file["particles/all/position/value"][()]
        summary = json.loads((out / "summary.json").read_text())
        assert summary["model_figures"]["threads"] == threads and summary["discharged"] > 5
    assert runs[1].tobytes() == runs[2].tobytes()


def test_a_spot_packing_denser_than_random_close_packing_is_refused_and_a_stuck_one_warned(tmp_path, capsys):
    """phi = 0.99 in 2D is refused: its packing's particles would overlap by 0.175 d. A 3D packing
    that cannot be made without overlaps runs with a warning."""
    assert main(["run", "spot-quick", "--set", "particles.packing_fraction=0.99", "--out", str(tmp_path / "a")]) == 2
    assert "denser than random close packing in 2D (0.84)" in capsys.readouterr().err
    assert not (tmp_path / "a").exists()
    assert main(["run", "spot-quick", "--set", "dimension=3", "--set", "container.width=8", "--set",
                 "container.depth=5", "--set", "container.fill_height=8", "--set", "orifice.width=3", "--set",
                 "particles.packing_fraction=0.63", "--set", "run.duration=1", "--out", str(tmp_path / "b"),
                 "--quiet", "--no-figures"]) == 0
    assert "the generated packing still overlaps by" in capsys.readouterr().err


def test_a_spot_run_that_misses_its_discharge_says_so(tmp_path, capsys):
    """spot.w = 0.6 drains 1.3 per tau of the 5 asked (a reinserted bed loosens, and large spots
    drain less than N_s w each): the run warns, and its summary notes it."""
    import json

    base = ["run", "spot-quick", "--set", "run.duration=100", "--set", "run.snapshot_interval=5", "--set",
            "run.reinsert=true", "--quiet", "--no-figures"]
    assert main(base + ["--set", "spot.w=0.6", "--out", str(tmp_path / "a")]) == 0
    assert "% off spot.discharge = 5" in capsys.readouterr().err
    assert "off spot.discharge" in json.loads((tmp_path / "a" / "summary.json").read_text())["discharge_rate"]["note"]
    assert main(base + ["--out", str(tmp_path / "b")]) == 0            # the default w: on target
    assert "off spot.discharge" not in capsys.readouterr().err


LAMMPS_DATA = """LAMMPS data file written by hand

3 atoms
1 atom types

-5 5 xlo xhi
-0.5 0.5 ylo yhi
0 10 zlo zhi

Atoms # sphere

2 1 1.0 1.9099 1.0 0.0 2.5
1 1 1.0 1.9099 -1.0 0.0 0.5
3 1 1.0 1.9099 0.0 0.0 1.5

Velocities

1 0.1 0 -0.2 0 0 0
2 0 0 0 0 0 0
3 0.3 0 0 0 0 0
"""


def test_lammps_data_start_state(tmp_path):
    path = tmp_path / "bed.data"
    path.write_text(LAMMPS_DATA)
    s3 = load_start_state(str(path), 3)
    np.testing.assert_array_equal(s3.ids, [1, 2, 3])
    np.testing.assert_allclose(s3.positions, [[-1, 0, 0.5], [1, 0, 2.5], [0, 0, 1.5]])
    np.testing.assert_allclose(s3.velocities[0], [0.1, 0, -0.2])
    s2 = load_start_state(str(path), 2)  # y = 0 throughout: a 2D state (x, z)
    np.testing.assert_allclose(s2.positions[:, 1], [0.5, 2.5, 1.5])


@pytest.mark.parametrize("text, message", [
    ("no header\n", "not a LAMMPS data file"),
    ("x\n\n2 atoms\n\nAtoms # sphere\n\n1 1 1 1 0 0 0\n", ":8: Atoms # sphere has 1 rows, the header says 2 atoms"),
    ("x\n\n1 atoms\n\nAtoms # sphere\n\n1 1 1 1 zero 0 0\n", ":7: non-numeric value in Atoms"),
    ("x\n\n1 atoms\n\nAtoms # line\n\n1 1 1 1 0 0 0\n", "atom style 'line' is not supported"),
])
def test_bad_lammps_data_names_file_and_line(tmp_path, text, message):
    path = tmp_path / "bad.data"
    path.write_text(text)
    with pytest.raises(InputError, match=message):
        load_start_state(str(path), 3)


def test_a_fill_height_above_the_start_beds_top_changes_nothing(tmp_path):
    """container.fill_height may lie up to half the bed above a start state's top: the spot
    model measures N_s (hence its injection rate), the packing fraction and the colour bands on
    the bed itself, not on the empty space above it (N_s was sampled there, the rate raised)."""
    from siloflow.bridges.lammps import BedState, data_file

    g = np.stack(np.meshgrid(np.arange(9), np.arange(5), np.arange(8), indexing="ij"), -1).reshape(-1, 3)
    pos = (g - [4, 2, 0]) * 1.05 + [0.0, 0.0, 0.6]          # a loose cubic bed, top 8.45
    bed = tmp_path / "bed.data"
    bed.write_text(data_file(load_scenario("dem-quick"), BedState(pos, 0 * pos, 0 * pos, "lattice")))
    sets = ["dimension=3", "container.width=10", "container.depth=6", "orifice.shape='circle'",
            "orifice.width=3", f"particles.from='{bed}'"]
    at_top, above = SpotModel(load_scenario("spot-quick", sets)), \
        SpotModel(load_scenario("spot-quick", sets + ["container.fill_height=12.0"]))
    assert at_top.scenario.container.fill_height == pytest.approx(8.45)
    assert above.n_s == at_top.n_s and above.injection_rate == at_top.injection_rate
    assert above.packing["packing_fraction"] == at_top.packing["packing_fraction"]
    np.testing.assert_array_equal(above.species, at_top.species)
    assert set(above.species) == {0, 1, 2, 3}
