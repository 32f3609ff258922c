"""Run directories, the H5MD layout, determinism, kill-safety and export (docs/formats.md contracts).

A run's scenario.toml records its paths absolute, so the run can be run again from it anywhere;
progress lines say no ETA until there is a rate; a void run through an orifice narrower than a
particle warns that the model drains all the same."""

import io
import json
import os
import signal
import subprocess
import sys
import time
import tomllib

import h5py
import numpy as np
import pytest

from siloflow.cli import main
from siloflow.io.h5md import H5MDTrajectory
from siloflow.io.lammps_dump import LammpsDump
from siloflow.io.vtk import read_vtp
from siloflow.progress import Progress
from siloflow.scenario import load_scenario, validate


def run_cli(*args):
    return main(["run", *args, "--quiet"])


@pytest.fixture(scope="module")
def quick_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("runs") / "quick"
    assert run_cli("void-quick", "--out", str(out)) == 0
    return out


def test_a_silo_that_empties_reports_the_rate_while_it_flowed(tmp_path, capsys):
    """void-quick empties at t = 103 tau (1022 voids at 10 per tau): a run four times as long
    reports the flow's own rate and when it stopped, not a slope over the empty silo."""
    out = tmp_path / "long"
    assert run_cli("void-quick", "--out", str(out), "--set", "run.duration=400", "--no-figures") == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["flow_stopped_tau"] == pytest.approx(103.0)
    assert summary["discharge_rate"]["value"] == pytest.approx(10.0, rel=0.01)
    assert "stopped at t = 103 tau" in summary["discharge_rate"]["method"]
    assert "the flow stopped at t = 103 tau" in capsys.readouterr().out
    # emptied at t = 2 of a run with frames at every tau: too few frames for a slope, the
    # mean over the flow, and said so (it said "slope")
    out = tmp_path / "fast"
    assert run_cli("void-quick", "--out", str(out), "--set", "run.duration=5", "--set", "void.injection_rate=1000",
                   "--no-figures") == 0
    rate = json.loads((out / "summary.json").read_text())["discharge_rate"]
    assert rate["method"] == "mean over the flow, which stopped at t = 2 tau" and rate["error"] is None
    assert rate["value"] == pytest.approx(1022 / 2)
    out = tmp_path / "short"
    assert run_cli("void-quick", "--out", str(out), "--set", "run.duration=2", "--no-figures") == 0
    rate = json.loads((out / "summary.json").read_text())["discharge_rate"]
    assert rate["method"].startswith("mean over the run") and rate["value"] == pytest.approx(10.0)


def test_run_directory_contents(quick_run):
    names = {p.name for p in quick_run.iterdir()}
    assert {"trajectory.h5", "scenario.toml", "summary.json", "log.txt", "mixing.png",
            "velocity_profile.png"} <= names
    summary = json.loads((quick_run / "summary.json").read_text())
    # Voids at 10 per tau, evenly spaced: the cumulative count is floor(10 t), slope 10.
    assert summary["discharge_rate"]["value"] == pytest.approx(10.0, abs=1e-9)
    assert summary["discharge_rate"]["unit"] == "particles/tau"
    assert summary["discharge_mean"]["value"] == 10.0
    assert summary["frames"] == 21 and summary["model"] == "void"
    log = (quick_run / "log.txt").read_text().splitlines()
    assert log[0].startswith("# siloflow") and len([l for l in log if not l.startswith("#")]) == 21


def test_h5md_layout_with_plain_h5py(quick_run):
    with h5py.File(quick_run / "trajectory.h5", "r") as f:
        assert list(f["h5md"].attrs["version"]) == [1, 1]
        assert f["h5md/creator"].attrs["name"] == "siloflow"
        box = f["particles/all/box"]
        assert box.attrs["dimension"] == 2 and list(box.attrs["boundary"]) == [b"none", b"none"]
        np.testing.assert_allclose(box["edges"][()], [30.0, 40.0])
        pos = f["particles/all/position"]
        n = f["particles/all/id"].shape[0]
        assert pos["value"].shape == (21, n, 2) and pos["value"].dtype == np.float64
        np.testing.assert_allclose(pos["time"][()], np.arange(21.0))
        assert pos["step"][-1] == 200
        assert "velocity" not in f["particles/all"]  # the void model has none
        assert f["particles/all/species"].shape == (n,)
        assert list(f["observables/discharge/value"][[0, -1]]) == [0, 200]
        scn = tomllib.loads(f["parameters"].attrs["scenario"])
        assert scn["model"] == "void" and scn["void"]["injection_rate"] == 10.0
        assert f["parameters"].attrs["d_m"] == 0.003
        # Drained particles are NaN.
        last = pos["value"][-1]
        assert np.isnan(last[:, 0]).sum() == 200


def test_resolved_scenario_reloads_identically(quick_run):
    text = (quick_run / "scenario.toml").read_text()
    scn = validate(tomllib.loads(text), "scenario.toml")
    assert scn.to_toml() == text
    assert scn == load_scenario("void-quick")
    assert scn.dimension == 2 and scn.dem.kt == pytest.approx(2e5 * 2 / 7)


def test_same_seed_bit_identical_other_seed_differs(tmp_path):
    for name, seed in (("a", 5), ("b", 5), ("c", 6)):
        assert run_cli("void-quick", "--out", str(tmp_path / name), "--set", f"seed={seed}", "--no-figures") == 0
    read = lambda n: H5MDTrajectory(tmp_path / n / "trajectory.h5").file["particles/all/position/value"][()]  # noqa: E731
    a, b, c = read("a"), read("b"), read("c")
    assert a.tobytes() == b.tobytes()
    assert a.tobytes() != c.tobytes()


def test_overrides_reach_the_run(tmp_path):
    out = tmp_path / "o"
    assert run_cli("void-quick", "--out", str(out), "--set", "void.injection_rate=4",
                   "--set", "run.duration=5", "--no-figures") == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["discharged"] == 20 and summary["frames"] == 6


def test_an_inline_table_override_keeps_the_tables_other_keys():
    """--set 'container={width=30}' is --set container.width=30: void-quick's fill height (40)
    stays; the table replaced whole took the schema's default (264) and ran another silo."""
    from siloflow.scenario import load_scenario

    scn = load_scenario("void-quick", ["container={width=30}", "void={injection_rate=4}"])
    base = load_scenario("void-quick")
    assert scn.container.width == 30 and scn.container.fill_height == base.container.fill_height
    assert scn.void.injection_rate == 4
    assert load_scenario("void-quick", ["container.width=30"]).container == scn.container


def test_a_trajectory_larger_than_the_free_space_is_refused_up_front(tmp_path, monkeypatch, capsys):
    """The frames' size against the space free where the run goes: refused before any output
    (a run that fills the disk stops there, hours in). Here the disk is made to look small."""
    import collections
    import shutil

    usage = collections.namedtuple("usage", "total used free")
    monkeypatch.setattr(shutil, "disk_usage", lambda path: usage(10**6, 10**6 - 5000, 5000))
    out = tmp_path / "big"
    assert run_cli("void-quick", "--out", str(out), "--no-figures") == 2
    err = capsys.readouterr().err
    assert "run.snapshot_interval, run.duration: 21 frames of" in err and "GB free in" in err, err
    assert not out.exists()


def test_a_duration_between_snapshots_is_run_to_its_end(tmp_path):
    """2.5 tau in frames of 1 tau: frames at 0, 1, 2 and 2.5 (it stopped at 2 before, silently)."""
    out = tmp_path / "o"
    assert run_cli("void-quick", "--out", str(out), "--set", "run.duration=2.5", "--set", "run.snapshot_interval=1",
                   "--no-figures") == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["frames"] == 4 and summary["duration_tau"] == pytest.approx(2.5)
    assert summary["discharged"] == 25                          # the void-quick rate, 10 per tau
    from siloflow.io.trajectory import frame_times, open_trajectory
    np.testing.assert_allclose(frame_times(open_trajectory(out)), [0.0, 1.0, 2.0, 2.5])


def test_existing_run_needs_force(tmp_path, capsys):
    out = tmp_path / "o"
    assert run_cli("void-quick", "--out", str(out), "--no-figures") == 0
    assert run_cli("void-quick", "--out", str(out), "--no-figures") == 2
    assert "use --force" in capsys.readouterr().err
    assert run_cli("void-quick", "--out", str(out), "--no-figures", "--force") == 0


def test_killed_run_leaves_a_readable_file(tmp_path):
    # Many small frames so that the kill lands while frames are being written; the delays count
    # from the trajectory's creation (start-up time varies with the machine's load).
    for delay in (0.0, 0.3, 0.9):
        out = tmp_path / f"killed-{delay}"
        cmd = [sys.executable, "-m", "siloflow.cli", "run", "void-quick", "--out", str(out), "--quiet",
               "--set", "run.duration=2000", "--set", "run.snapshot_interval=0.01", "--no-figures"]
        proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
        deadline = time.monotonic() + 60
        while not (out / "trajectory.h5").exists() and time.monotonic() < deadline:
            time.sleep(0.02)
        time.sleep(delay + 0.1)
        assert proc.poll() is None, proc.stderr.read().decode()
        proc.send_signal(signal.SIGKILL)
        proc.wait()
        traj = H5MDTrajectory(out / "trajectory.h5")
        assert len(traj) >= 1
        last = traj[-1]
        assert last.positions.shape[1] == 2 and np.isfinite(last.positions).any()
        times, discharge = traj.discharge()
        assert len(discharge) >= len(traj)
        traj.close()
        assert not (out / "summary.json").exists()


def test_plain_progress_lines_without_a_terminal(tmp_path):
    proc = subprocess.run([sys.executable, "-m", "siloflow.cli", "run", "void-quick", "--out",
                           str(tmp_path / "p"), "--no-figures"], capture_output=True, text=True,
                          env={**os.environ, "CI": "true"})
    assert proc.returncode == 0, proc.stderr
    assert "void-quick: 100.0% 20/20 tau" in proc.stderr
    assert "\r" not in proc.stderr


def test_a_progress_line_with_no_rate_says_no_eta():
    log = io.StringIO()
    with Progress(10.0, "x", unit="tau", stream=log):
        pass                                        # closed at once: nothing done
    assert "nan" not in log.getvalue() and "eta" not in log.getvalue()
    log = io.StringIO()
    p = Progress(10.0, "x", unit="tau", stream=log, every=0.0)
    p.start -= 1.0
    p.update(5.0)
    assert "eta 1 s" in log.getvalue()


def test_export_lammps_and_vtk_round_trip(quick_run):
    assert main(["export", str(quick_run), "--format", "lammps"]) == 0
    dump = LammpsDump([quick_run / "dump.silo.lammpstrj"])
    h5 = H5MDTrajectory(quick_run / "trajectory.h5")
    assert len(dump) == len(h5) and dump.dimension == 2
    for i in (0, len(h5) - 1):
        want = h5[i]
        keep = want.present
        got = dump[i]
        np.testing.assert_array_equal(got.ids, want.ids[keep])
        np.testing.assert_allclose(got.positions, want.positions[keep], atol=1e-9)
        np.testing.assert_array_equal(got.species, want.species[keep])
        assert got.velocities is None
    text = (quick_run / "dump.silo.lammpstrj").read_text().splitlines()
    assert text[:2] == ["ITEM: TIMESTEP", "0"]
    assert "ITEM: BOX BOUNDS ff ff fm" in text and "ITEM: ATOMS id type x y z radius" in text  # void: no velocities
    assert not any(line.strip() in ("ITEM: UNITS", "ITEM: TIME") for line in text)

    assert main(["export", str(quick_run), "--format", "vtk"]) == 0
    pvd = (quick_run / "vtk" / "frame.pvd").read_text()
    assert pvd.count("<DataSet") == len(h5)
    last = read_vtp(quick_run / "vtk" / f"frame_{len(h5) - 1:05d}.vtp")
    np.testing.assert_allclose(last["positions"][:, [0, 2]], h5[-1].positions[h5[-1].present], atol=1e-9)


def test_scenarios_command_lists_builtins(capsys):
    assert main(["scenarios"]) == 0
    out = capsys.readouterr().out
    assert "void-silo" in out and "void-quick" in out
    assert main(["scenarios", "--show", "void-silo"]) == 0
    shown = tomllib.loads(capsys.readouterr().out)
    assert shown["orifice"]["width"] == 5.333 and shown["model"] == "void"


def test_help_runs(capsys):
    assert main(["--help"]) == 0
    assert "siloflow run void-silo" in capsys.readouterr().out


def test_a_full_disk_stops_the_run_cleanly_and_resume_finishes_it(tmp_path):
    """ulimit -f stands in for a full disk: exit 1 with the reason, a trajectory that reads to
    its last frame, and --resume (once there is room) ends where an uninterrupted run does."""
    import resource

    args = ["run", "void-quick", "--quiet", "--no-figures", "--set", "run.duration=300",
            "--set", "run.snapshot_interval=1", "--set", "run.checkpoint_every=5"]
    limit = 2_000_000                      # bytes: room for about 60 of the 301 frames

    def cap():
        resource.setrlimit(resource.RLIMIT_FSIZE, (limit, limit))

    out = tmp_path / "full"
    proc = subprocess.run([sys.executable, "-m", "siloflow.cli", *args, "--out", str(out)],
                          capture_output=True, text=True, preexec_fn=cap)
    assert proc.returncode == 1, proc.stderr
    assert "no room for frame" in proc.stderr and "--resume" in proc.stderr and "Traceback" not in proc.stderr
    traj = H5MDTrajectory(out / "trajectory.h5")
    n = len(traj)
    assert 10 < n < 301 and np.isfinite(traj[-1].positions).any() and traj[-1].positions.any()
    traj.close()
    assert main([*args, "--out", str(out), "--resume"]) == 0
    assert main([*args, "--out", str(tmp_path / "ref")]) == 0
    a, b = H5MDTrajectory(out / "trajectory.h5"), H5MDTrajectory(tmp_path / "ref" / "trajectory.h5")
    assert len(a) == len(b) == 301
    np.testing.assert_array_equal(a[-1].positions, b[-1].positions)


def test_a_runs_scenario_toml_runs_again_from_another_folder(tmp_path, monkeypatch):
    """A scenario file's relative particles.from ('../ref/bed.data') goes into the run's
    scenario.toml as an absolute path: relative to where the run started, the run could not be
    run again from another folder."""
    from siloflow.scenario import load_scenario
    from test_lammps_engine import small_bed

    (tmp_path / "ref").mkdir()
    (tmp_path / "sc").mkdir()
    small_bed(tmp_path / "ref" / "bed.data")
    (tmp_path / "sc" / "from.toml").write_text('model = "dem"\n[particles]\nfrom = "../ref/bed.data"\n'
                                              "[run]\nduration = 0.1\nsnapshot_interval = 0.1\n")
    monkeypatch.chdir(tmp_path)
    assert main(["run", "sc/from.toml", "--out", "rr/a", "--quiet", "--no-figures"]) == 0
    saved = (tmp_path / "rr" / "a" / "scenario.toml").read_text()
    assert f'from = "{tmp_path / "sc" / ".." / "ref" / "bed.data"}"' in saved
    monkeypatch.chdir(tmp_path / "rr")
    assert main(["run", "a/scenario.toml", "--out", "b", "--quiet", "--no-figures"]) == 0
    assert load_scenario("a/scenario.toml").particles.from_.startswith(str(tmp_path))


def test_a_void_orifice_narrower_than_a_particle_warns(tmp_path, capsys):
    assert main(["run", "void-quick", "--set", "orifice.width=0.5", "--out", str(tmp_path / "v"), "--quiet",
                 "--no-figures"]) == 0
    err = capsys.readouterr().err
    assert "orifice.width = 0.5 d is narrower than a particle" in err and "void model drains" in err
    assert main(["run", "void-quick", "--out", str(tmp_path / "w"), "--quiet", "--no-figures"]) == 0
    assert "narrower" not in capsys.readouterr().err


def test_a_resolved_scenario_rerun_with_set_derives_its_defaults_anew(tmp_path):
    """A run's scenario.toml writes kt = 2/7 kn, gamma_t and reinsert_height out; run again with
    --set dem.kn (or contact, fill_height) they follow the new value, unless set themselves."""
    from siloflow.scenario import load_scenario
    path = tmp_path / "resolved.toml"
    path.write_text(load_scenario("dem-quick").to_toml())
    s = load_scenario(str(path), ["dem.kn=1e5", 'dem.contact="hooke"', "container.fill_height=20"])
    assert s.dem.kt == pytest.approx(2 / 7 * 1e5) and s.dem.gamma_t == 0.0
    assert s.run.reinsert_height == 20.0
    s = load_scenario(str(path), ["dem.kn=1e5", "dem.kt=3"])
    assert s.dem.kt == 3.0
    assert load_scenario(str(path)).to_toml() == path.read_text()
