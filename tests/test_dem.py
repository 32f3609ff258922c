"""DEM through the run loop: pouring, H5MD with velocities, start states, threads, blow-ups; a
duration of no whole number of steps refused, and a bed too soft for its weight stopped at the
floor."""

import json

import h5py
import numpy as np
import pytest

from siloflow.cli import main
from siloflow.scenario import load_scenario

SMALL = ["--set", "particles.count=300", "--set", "run.duration=2", "--set", "run.snapshot_interval=0.5"]


def write_data(path, pos, vel=None, box=((-5, 5), (-3, 3), (-1, 40))):
    """A LAMMPS data file (atom style sphere, d = 1, mass 1) with an optional Velocities section."""
    lines = ["siloflow test state", "", f"{len(pos)} atoms", "1 atom types", ""]
    lines += [f"{lo} {hi} {a}lo {a}hi" for (lo, hi), a in zip(box, "xyz")]
    lines += ["", "Atoms # sphere", ""]
    lines += [f"{i + 1} 1 1.0 {6 / np.pi:.17g} {x:.17g} {y:.17g} {z:.17g}" for i, (x, y, z) in enumerate(pos)]
    if vel is not None:
        lines += ["", "Velocities", ""]
        lines += [f"{i + 1} {vx:.17g} {vy:.17g} {vz:.17g} 0 0 0" for i, (vx, vy, vz) in enumerate(vel)]
    path.write_text("\n".join(lines) + "\n")
    return path


def column(n_x=4, n_y=3, n_z=6):
    g = np.stack(np.meshgrid(np.arange(n_x), np.arange(n_y), np.arange(n_z), indexing="ij"), -1).reshape(-1, 3)
    return g * 1.02 + np.array([-(n_x - 1) * 0.51, -(n_y - 1) * 0.51, 0.52])


@pytest.fixture(scope="module")
def quick(tmp_path_factory):
    out = tmp_path_factory.mktemp("dem") / "quick"
    assert main(["run", "dem-quick", "--out", str(out), "--quiet", "--no-figures", "--threads", "2", *SMALL]) == 0
    return out


def test_dem_quick_pours_settles_and_drains(quick):
    summary = json.loads((quick / "summary.json").read_text())
    fill = summary["model_figures"]["fill"]
    assert fill["particles"] == 300 and fill["settled"]
    assert summary["model_figures"]["max_overlap"] < 0.05
    with h5py.File(quick / "trajectory.h5") as f:
        pos = f["particles/all/position/value"][:]
        vel = f["particles/all/velocity/value"][:]
        dis = f["observables/discharge/value"][:]
        assert pos.shape == vel.shape == (5, 300, 3)
        assert np.all(np.diff(dis) >= 0) and dis[0] == 0
        gone = np.isnan(pos[-1, :, 0])
        assert gone.sum() == dis[-1] == summary["discharged"] > 0
        inside = pos[0]
        assert np.all(inside[:, 2] > 0) and np.all(np.abs(inside[:, 0]) < 5) and np.all(np.abs(inside[:, 1]) < 3)


def test_start_state_threads_give_identical_trajectories(tmp_path):
    data = write_data(tmp_path / "start.data", column(), vel=np.zeros((72, 3)))
    runs = []
    for threads in (1, 2):
        out = tmp_path / f"t{threads}"
        assert main(["run", "dem-quick", "--out", str(out), "--quiet", "--no-figures", "--threads", str(threads),
                     "--set", f"particles.from={str(data)!r}", "--set", "run.duration=0.5",
                     "--set", "run.snapshot_interval=0.25"]) == 0
        with h5py.File(out / "trajectory.h5") as f:
            runs.append((f["particles/all/position/value"][:], f["particles/all/velocity/value"][:]))
    # the first frame is the file's state, exactly
    assert np.array_equal(runs[0][0][0], column())
    assert np.array_equal(runs[0][0], runs[1][0]) and np.array_equal(runs[0][1], runs[1][1])


def test_blowup_stops_with_exit_1_and_keeps_the_trajectory(tmp_path, capsys):
    pos = np.array([[-0.6, 0.0, 5.0], [0.6, 0.0, 5.0]])
    data = write_data(tmp_path / "fast.data", pos, vel=np.array([[30.0, 0, 0], [-30.0, 0, 0]]))
    out = tmp_path / "blow"
    rc = main(["run", "dem-quick", "--out", str(out), "--quiet", "--no-figures", "--set", f"particles.from={str(data)!r}",
               "--set", "dem.dt=0.002", "--set", "run.duration=1", "--set", "run.snapshot_interval=0.01"])
    assert rc == 1
    err = capsys.readouterr().err
    assert "overlap" in err and "lower dem.dt or raise dem.kn" in err
    with h5py.File(out / "trajectory.h5") as f:
        assert f["particles/all/position/value"].shape[0] >= 1
    # damping too strong for the step is refused up front, naming it (gamma_n = 1e6 would blow up,
    # and the blow-up's message would blame dem.dt and dem.kn)
    rc = main(["run", "dem-quick", "--out", str(tmp_path / "damped"), "--quiet", "--no-figures",
               "--set", "dem.gamma_n=1e6", "--set", "run.duration=0.1", "--set", "run.snapshot_interval=0.05"])
    err = capsys.readouterr().err
    assert rc == 2 and "dem.gamma_n: 1e+06 is beyond the integrator's stability limit" in err, err
    assert not (tmp_path / "damped").exists()


def test_a_dem_duration_between_steps_is_refused(capsys):
    """run.duration = 1.30001 is refused: its run would stop at step 6500 and record its last
    frame at t = 1.30001."""
    assert main(["run", "dem-quick", "--set", "run.duration=1.30001", "--out", "unused", "--quiet"]) == 2
    assert "run.duration: 1.30001 is not a whole number of dem.dt = 0.0002 steps" in capsys.readouterr().err


def test_a_bed_too_soft_for_its_weight_stops_at_the_floor(tmp_path, capsys):
    """kn = 300 lets every sphere sink through the closed floor during the pour: the floor's
    overlaps are held to dem.max_overlap like the pairs', so the run stops with exit 1 instead of
    'succeeding' with 1000 of 1000 discharged and figures of an empty silo."""
    assert main(["run", "dem-quick", "--set", "dem.kn=300", "--set", "dem.gamma_n=5", "--set", "dem.gamma_t=5",
                 "--set", "particles.count=200", "--threads", "1", "--out", str(tmp_path / "d"), "--quiet",
                 "--no-figures"]) == 1
    err = capsys.readouterr().err
    assert "limit dem.max_overlap = 0.1" in err and "raise dem.kn" in err


def test_dem_scenarios_resolve():
    quick = load_scenario("dem-quick")
    assert quick.model == "dem" and quick.particles.count == 1000
    silo = load_scenario("dem-correlation-silo")
    assert silo.particles.count == 55000 and silo.orifice.width == 8.0 and silo.run.reinsert_height == 181.0
    assert silo.dem.kt == pytest.approx(2 / 7 * 2e5) and silo.dem.gamma_t == 50.0


def test_a_blow_up_while_the_bed_settles_is_named_as_settling(tmp_path, capsys):
    """Hooke springs at a step that the pour survives and the settling does not: the message
    names the stage that failed (it said "pouring failed" for both)."""
    assert main(["run", "dem-quick", "--set", 'dem.contact="hooke"', "--set", "dem.dt=0.0025",
                 "--out", str(tmp_path / "r"), "--quiet"]) == 1
    assert "run failed: settling failed: an overlap reached" in capsys.readouterr().err
    # the pour's checkpoint is kept, and the log, which has no frame yet, says why
    assert (tmp_path / "r" / "checkpoint.npz").is_file()
    log = (tmp_path / "r" / "log.txt").read_text().splitlines()
    assert log[0].startswith("# siloflow ") and "settling failed: an overlap reached" in log[-1], log
    # and what reads the run says it failed (resuming would fail again), not that it was stopped
    assert main(["export", str(tmp_path / "r"), "--format", "lammps"]) == 2
    err = capsys.readouterr().err
    assert "it failed while settling its bed" in err and "settling failed: an overlap reached" in err, err
    assert "--resume" not in err and "--force" in err, err
