"""Checkpoints and ``siloflow run --resume`` (docs/formats.md, "Run directory"): a run interrupted and
resumed ends with the trajectory of a run that never stopped, bit for bit. --resume checks that it
can write in the run's folder before it runs on, and leaves a finished run as it is."""

import os
import signal
import subprocess
import sys
import time

import h5py
import numpy as np
import pytest

from siloflow.models import dem as dem_module
from siloflow.cli import main


def write_data(path, pos, vel):
    """A LAMMPS data file (atom style sphere, d = 1, mass 1) with velocities."""
    lines = ["siloflow test state", "", f"{len(pos)} atoms", "1 atom types", "",
             "-5 5 xlo xhi", "-3 3 ylo yhi", "-1 40 zlo zhi", "", "Atoms # sphere", ""]
    lines += [f"{i + 1} 1 1.0 {6 / np.pi:.17g} {x:.17g} {y:.17g} {z:.17g}" for i, (x, y, z) in enumerate(pos)]
    lines += ["", "Velocities", ""]
    lines += [f"{i + 1} {vx:.17g} {vy:.17g} {vz:.17g} 0 0 0" for i, (vx, vy, vz) in enumerate(vel)]
    path.write_text("\n".join(lines) + "\n")
    return path


@pytest.fixture(scope="module")
def start(tmp_path_factory):
    """A loose column of 400 spheres with random velocities: it collapses and drains at once."""
    g = np.stack(np.meshgrid(np.arange(8), np.arange(5), np.arange(10), indexing="ij"), -1).reshape(-1, 3)
    pos = g * 1.02 + np.array([-3.57, -2.04, 0.52])
    vel = np.random.default_rng(4).uniform(-0.3, 0.3, pos.shape)
    return write_data(tmp_path_factory.mktemp("ckpt") / "start.data", pos, vel)


def args(start, out, *extra, duration=3.0, every=3, threads=1):
    return ["run", "dem-quick", "--out", str(out), "--quiet", "--no-figures", "--threads", str(threads),
            "--set", f"particles.from={str(start)!r}", "--set", f"run.duration={duration}",
            "--set", "run.snapshot_interval=0.25", "--set", f"run.checkpoint_every={every}", *extra]


def trajectory(out):
    with h5py.File(out / "trajectory.h5") as f:
        return {k: f[k][:] for k in ("particles/all/position/value", "particles/all/velocity/value",
                                     "particles/all/position/step", "particles/all/position/time",
                                     "observables/discharge/value")}


def assert_same(a, b):
    assert a.keys() == b.keys()
    for k in a:
        assert a[k].shape == b[k].shape, k
        assert a[k].tobytes() == b[k].tobytes(), k


@pytest.fixture(scope="module")
def reference(start, tmp_path_factory):
    out = tmp_path_factory.mktemp("ref") / "run"
    assert main(args(start, out)) == 0
    return trajectory(out)


def interrupted(start, out, monkeypatch, stop_at, threads=1):
    """Run until the snapshot after time ``stop_at``, then 'press Ctrl-C' (exit 130)."""
    real = dem_module.DemModel.advance_to

    def advance_to(self, t):
        if t > stop_at + 1e-9:
            raise KeyboardInterrupt
        real(self, t)

    with monkeypatch.context() as m:
        m.setattr(dem_module.DemModel, "advance_to", advance_to)
        assert main(args(start, out, threads=threads)) == 130


@pytest.mark.parametrize("threads", [1, 2])
def test_resumed_run_is_bit_identical(start, reference, tmp_path, monkeypatch, threads):
    out = tmp_path / "run"
    # 13 frames; checkpoints after frames 3 and 6; stopped after frame 8: frames 7 and 8 are redone
    interrupted(start, out, monkeypatch, stop_at=1.75, threads=threads)
    assert (out / "checkpoint.npz").is_file()
    assert trajectory(out)["particles/all/position/value"].shape[0] == 8
    assert main(args(start, out, "--resume", threads=threads)) == 0
    got = trajectory(out)
    assert got["observables/discharge/value"][-1] > 0  # the run drained something
    assert_same(got, reference)
    assert "# resumed from checkpoint.npz after frame 6" in (out / "log.txt").read_text()


def test_checkpoint_is_npz_without_pickle(start, tmp_path):
    out = tmp_path / "run"
    assert main(args(start, out, duration=0.5, every=1)) == 0
    with np.load(out / "checkpoint.npz", allow_pickle=False) as z:
        assert "engine_pos" in z.files and "engine_nl_shear" in z.files and z["engine_pos"].dtype == np.float64
    assert not any(p.name.endswith(".tmp") for p in out.iterdir())


def test_resume_after_sigkill(start, reference, tmp_path):
    out = tmp_path / "run"
    cmd = [sys.executable, "-m", "siloflow.cli", *args(start, out, every=1)]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.time() + 60

    def rows():
        try:
            return sum(not line.startswith("#") for line in (out / "log.txt").read_text().splitlines())
        except FileNotFoundError:
            return 0

    # kill it mid-run, at whatever point of a frame or a checkpoint it has reached
    while rows() < 6 and proc.poll() is None and time.time() < deadline:
        time.sleep(0.002)
    if proc.poll() is None:
        os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    assert (out / "checkpoint.npz").exists()
    assert proc.returncode == -signal.SIGKILL, "the run ended before it could be killed"
    assert main(args(start, out, "--resume", every=1)) == 0
    # checkpoint_every does not change the trajectory
    assert_same(trajectory(out), reference)


def test_resume_with_another_scenario_exits_2_naming_the_keys(start, tmp_path, capsys):
    out = tmp_path / "run"
    assert main(args(start, out, duration=0.5)) == 0
    capsys.readouterr()
    assert main(args(start, out, "--resume", "--set", "dem.mu=0.3", "--set", "seed=5", duration=0.5)) == 2
    err = capsys.readouterr().err
    assert "dem.mu" in err and "seed" in err and "Traceback" not in err


def test_resume_without_checkpoint_exits_2(start, tmp_path, capsys):
    out = tmp_path / "run"
    assert main(args(start, out, duration=0.5)) == 0
    (out / "checkpoint.npz").unlink()
    capsys.readouterr()
    assert main(args(start, out, "--resume", duration=0.5)) == 2
    assert "checkpoint.npz does not exist" in capsys.readouterr().err
    assert main(args(start, tmp_path / "nowhere", "--resume", duration=0.5)) == 2
    assert "not a siloflow run directory" in capsys.readouterr().err


def test_resume_of_a_model_without_checkpoints_exits_2(tmp_path, capsys, monkeypatch):
    import siloflow.models.base

    monkeypatch.setattr(siloflow.models.base, "CHECKPOINTED", ("dem",))  # as a model added later might be
    out = tmp_path / "spot"
    assert main(["run", "spot-quick", "--out", str(out), "--quiet", "--no-figures", "--resume"]) == 2
    assert "spot model has no checkpoints yet" in capsys.readouterr().err
    assert not out.exists()


@pytest.mark.parametrize("name, extra", [("void-quick", []), ("spot-quick", ["--set", "run.reinsert=true"]),
                                         ("spot-quick", ["--set", "run.reinsert=true", "--set", "spot.relax=true",
                                                         "--set", "run.duration=8.0"])])
def test_event_model_run_resumes_bit_identical(tmp_path, monkeypatch, name, extra):
    from siloflow.models.base import EventModel

    def go(out, *more):
        return main(["run", name, "--out", str(out), "--quiet", "--no-figures",
                     "--set", "run.checkpoint_every=2", *extra, *more])

    assert go(tmp_path / "ref") == 0
    ref = h5py.File(tmp_path / "ref" / "trajectory.h5")
    times = ref["particles/all/position/time"][:]
    stop = times[len(times) // 2]
    real = EventModel.advance_to

    def advance_to(self, t):
        if t > stop + 1e-9:
            raise KeyboardInterrupt
        real(self, t)

    with monkeypatch.context() as m:
        m.setattr(EventModel, "advance_to", advance_to)
        assert go(tmp_path / "run") == 130
    assert go(tmp_path / "run", "--resume") == 0
    with h5py.File(tmp_path / "run" / "trajectory.h5") as f:
        for k in ("particles/all/position/value", "particles/all/position/step", "observables/discharge/value"):
            assert f[k][:].tobytes() == ref[k][:].tobytes(), k
    assert ref["observables/discharge/value"][-1] > 0
    ref.close()


def test_checkpoint_every_is_validated(start, tmp_path, capsys):
    assert main(args(start, tmp_path / "x", every=0)) == 2
    assert "run.checkpoint_every" in capsys.readouterr().err


def test_resume_in_a_folder_it_cannot_write_is_refused_first(tmp_path, capsys, monkeypatch):
    """Refused before the rest of the run, which would fail at the end writing the summary."""
    import os

    run = tmp_path / "v"
    assert main(["run", "void-quick", "--set", "run.duration=2", "--out", str(run), "--quiet", "--no-figures"]) == 0
    real = os.access
    monkeypatch.setattr(os, "access", lambda p, mode, **kw: False if str(p) == str(run) else real(p, mode, **kw))
    assert main(["run", "void-quick", "--set", "run.duration=2", "--out", str(run), "--resume", "--quiet"]) == 2
    assert "--resume: cannot write in" in capsys.readouterr().err


def test_resume_of_a_finished_run_changes_nothing(tmp_path, capsys):
    """Nothing to resume: no '# resumed from checkpoint.npz after frame 21' in the log, no
    resumption recorded in the summary."""
    import json

    run = tmp_path / "v"
    assert main(["run", "void-quick", "--set", "run.duration=2", "--out", str(run), "--quiet", "--no-figures"]) == 0
    log, summary = (run / "log.txt").read_text(), json.loads((run / "summary.json").read_text())
    assert main(["run", "void-quick", "--set", "run.duration=2", "--out", str(run), "--resume", "--quiet",
                 "--no-figures"]) == 0
    assert "the run is complete" in capsys.readouterr().err
    assert (run / "log.txt").read_text() == log and json.loads((run / "summary.json").read_text()) == summary
    # its figures listed only where they are (a resumed finished run keeps its summary's list)
    assert main(["run", "void-quick", "--set", "run.duration=2", "--out", str(run), "--quiet", "--force"]) == 0
    capsys.readouterr()
    (run / "mixing.png").unlink()
    assert main(["run", "void-quick", "--set", "run.duration=2", "--out", str(run), "--resume", "--quiet",
                 "--no-figures"]) == 0
    shown = capsys.readouterr().out
    assert "mixing.png" not in shown and f"figure: {run / 'velocity_profile.png'}" in shown


# --- checkpoints while a DEM bed is poured and settled (no particles.from) ---------------------

def pour_args(out, *extra, threads=1, every=4, quiet=True):
    """dem-quick cut down: 250 spheres poured in 4 batches, settled, then 2 tau of drainage;
    pour checkpoints every 4 x 0.25 tau = 5,000 steps (every=1: 1,300)."""
    return ["run", "dem-quick", "--out", str(out), *(["--quiet"] if quiet else []), "--no-figures",
            "--threads", str(threads), "--set", "particles.count=250", "--set", "dem.pour_low=8",
            "--set", "dem.pour_high=14", "--set", "dem.pour_fraction=0.1", "--set", "dem.settle_ke=2e-3",
            "--set", "run.duration=2.0",
            "--set", "run.snapshot_interval=0.25", "--set", f"run.checkpoint_every={every}", *extra]


def outcome(out):
    """The trajectory and the summary's deterministic figures (not wall times or rates)."""
    import json

    s = json.loads((out / "summary.json").read_text())
    facts = {k: s[k] for k in ("particles", "particles_inside", "discharged", "frames", "discharge_rate")}
    facts["fill"] = s["model_figures"]["fill"]
    facts["steps"] = s["model_figures"]["steps"]
    return trajectory(out), facts


@pytest.fixture(scope="module")
def poured_reference(tmp_path_factory):
    out = tmp_path_factory.mktemp("pour-ref") / "run"
    assert main(pour_args(out)) == 0
    return outcome(out)


def meta_of(out):
    import json

    with np.load(out / "checkpoint.npz", allow_pickle=False) as z:
        return json.loads(str(z["meta"]))


@pytest.mark.parametrize("threads", [1, 2])
@pytest.mark.parametrize("phase", ["pouring", "settling"])
def test_run_interrupted_while_pouring_resumes_bit_identical(poured_reference, tmp_path, monkeypatch, capsys,
                                                              phase, threads):
    out = tmp_path / "run"
    real = dem_module.DemModel._pour_chunk
    seen = []

    def chunk(self, n):
        got = real(self, n)
        seen.append(got)
        if seen.count(phase) == 3:
            raise KeyboardInterrupt  # the pour went on past its last checkpoint: resume redoes that part
        return got

    with monkeypatch.context() as m:
        m.setattr(dem_module.DemModel, "_pour_chunk", chunk)
        assert main(pour_args(out, threads=threads)) == 130
    meta = meta_of(out)
    assert meta["frames"] == 0 and meta["pour"]["phase"] == phase
    assert not (out / "trajectory.h5").exists()  # frames start when the orifice opens
    assert main(pour_args(out, "--resume", threads=threads)) == 0
    traj, facts = outcome(out)
    assert_same(traj, poured_reference[0])
    assert facts == poured_reference[1]
    assert facts["fill"]["batches"] >= 3 and facts["discharged"] > 0
    assert f"resumed the pour from checkpoint.npz at pour step {meta['step']}" in (out / "log.txt").read_text()
    assert "pouring" not in capsys.readouterr().err  # --quiet


def test_pour_resumes_after_sigkill_with_progress(poured_reference, tmp_path, capsys):
    out = tmp_path / "run"
    # pour checkpoints every 1,300 steps here: the cadence does not change the result
    cmd = [sys.executable, "-m", "siloflow.cli", *pour_args(out, every=1)]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.time() + 60
    while not (out / "checkpoint.npz").exists() and proc.poll() is None and time.time() < deadline:
        time.sleep(0.01)
    time.sleep(0.3)
    if proc.poll() is None:
        os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    assert proc.returncode == -signal.SIGKILL, "the run ended before it could be killed"
    assert "pour" in meta_of(out)
    capsys.readouterr()
    assert main(pour_args(out, "--resume", every=1, quiet=False)) == 0
    traj, facts = outcome(out)
    assert_same(traj, poured_reference[0])
    assert facts == poured_reference[1]
    err = capsys.readouterr().err
    assert "dem-quick settling:" in err and "tau" in err  # progress lines (not a terminal)


def test_pour_checkpoint_steps_are_whole_pour_checks():
    from siloflow.scenario import load_scenario

    scn = load_scenario("dem-quick", ["run.checkpoint_every=1", "run.snapshot_interval=0.25"])
    assert dem_module.pour_checkpoint_steps(scn) == 1300  # 1,250 steps rounded up to 100s
    scn = load_scenario("dem-quick", ["run.checkpoint_every=4", "run.snapshot_interval=0.25"])
    assert dem_module.pour_checkpoint_steps(scn) == 5000
    assert dem_module.POUR_CHUNK % dem_module._engine.DemEngine.POUR_CHECK_EVERY == 0


def test_a_spot_checkpoint_without_the_departed_array_is_refused(tmp_path, capsys):
    """Spot checkpoints hold the particles waiting to rain back (``departed``, since spots climb
    in epochs): one written before that is refused by name, not misread."""
    out = tmp_path / "spot"
    run = ["run", "spot-quick", "--out", str(out), "--quiet", "--no-figures",
           "--set", "run.checkpoint_every=2", "--set", "run.duration=4"]
    assert main(run) == 0
    ckpt = out / "checkpoint.npz"
    with np.load(ckpt, allow_pickle=False) as z:
        arrays = {k: z[k] for k in z.files if k != "departed"}
    np.savez(ckpt, **arrays)
    capsys.readouterr()
    assert main(run + ["--resume"]) == 2
    assert "not a usable spot checkpoint: no departed" in capsys.readouterr().err


def test_an_analysis_of_the_run_so_far_goes_when_it_resumes(tmp_path, monkeypatch, capsys):
    """analyze of a stopped run, then --resume: its analysis.json (of the frames so far) would
    stay beside the finished run, read as its; it is removed, and said."""
    from siloflow.models.base import EventModel

    out = tmp_path / "run"
    go = ["run", "void-quick", "--out", str(out), "--quiet", "--no-figures", "--set", "run.checkpoint_every=2"]
    real = EventModel.advance_to

    def advance_to(self, t):
        if t > 10.0 + 1e-9:
            raise KeyboardInterrupt
        real(self, t)

    with monkeypatch.context() as m:
        m.setattr(EventModel, "advance_to", advance_to)
        assert main(go) == 130
    assert main(["analyze", str(out), "--quiet"]) == 0
    assert (out / "analysis.json").exists() and (out / "analysis_mixing.png").exists()
    capsys.readouterr()
    assert main([*go, "--resume"]) == 0
    assert "removed its analysis of the run so far (analysis.json" in capsys.readouterr().err
    assert not [p.name for p in out.glob("analysis*")]
