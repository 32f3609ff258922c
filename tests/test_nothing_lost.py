"""Nothing lost (issue 14 §5): --force keeps the old run until the new one has output, summary
JSON says why a value is missing, corrupt run files on --resume are exit 2 naming the file."""

import json
import pickle
import shutil

import numpy as np
import pytest

from siloflow.cli import main
from siloflow.errors import RunError
from siloflow.run import loop

QUICK = ["--quiet", "--no-figures", "--set", "run.duration=4", "--set", "run.snapshot_interval=1",
         "--set", "run.checkpoint_every=2"]


@pytest.fixture(scope="module")
def quick_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("lost") / "run"
    assert main(["run", "void-quick", "--out", str(out), *QUICK]) == 0
    return out


@pytest.fixture
def old_run(quick_run, tmp_path):
    out = tmp_path / "run"
    shutil.copytree(quick_run, out)
    return out, {p.name: p.read_bytes() for p in out.iterdir()}


def _unchanged(out, files):
    assert {p.name: p.read_bytes() for p in out.iterdir()} == files
    assert [p.name for p in out.parent.iterdir() if p.name.startswith(".")] == []


def test_force_with_bad_input_keeps_the_old_run(old_run, tmp_path, capsys):
    out, files = old_run
    start = tmp_path / "bad.data"
    start.write_text("not a data file\n")
    assert main(["run", "spot-quick", "--out", str(out), "--force", *QUICK,
                 "--set", f"particles.from={str(start)!r}"]) == 2
    assert "not a LAMMPS data file" in capsys.readouterr().err
    _unchanged(out, files)


def test_force_that_fails_before_any_output_keeps_the_old_run(old_run, monkeypatch):
    out, files = old_run

    def fail(*args, **kwargs):
        raise RunError("pouring failed: boom")
    monkeypatch.setattr(loop, "_run_into", fail)
    with pytest.raises(RunError):
        loop.run(_scenario(), out, force=True, progress=False)
    _unchanged(out, files)


def test_force_crash_midway_keeps_the_old_run(old_run, monkeypatch):
    out, files = old_run
    real = loop.H5MDWriter.write

    def crash(self, **kwargs):
        real(self, **kwargs)
        raise MemoryError("simulated")
    monkeypatch.setattr(loop.H5MDWriter, "write", crash)
    with pytest.raises(MemoryError):
        loop.run(_scenario(["seed=9"]), out, force=True, progress=False)
    _unchanged(out, files)


def test_force_replaces_the_old_run_when_done(old_run, capsys):
    out, files = old_run
    assert main(["run", "void-quick", "--out", str(out), "--force", *QUICK, "--set", "seed=5"]) == 0
    assert "seed = 5" in (out / "scenario.toml").read_text()
    assert sorted(p.name for p in out.parent.iterdir()) == ["run"]


def test_summary_says_why_a_value_is_missing(tmp_path):
    out = tmp_path / "short"
    # two snapshots in the second half: a rate, but no error for it
    assert main(["run", "void-quick", "--out", str(out), "--quiet", "--no-figures", "--set", "run.duration=2",
                 "--set", "run.snapshot_interval=1"]) == 0
    text = (out / "summary.json").read_text()
    assert "NaN" not in text and "Infinity" not in text
    rate = json.loads(text)["discharge_rate"]
    assert rate["error"] is None and "need at least 3" in rate["why"]


def test_non_finite_values_get_a_reason():
    got = loop.explain_non_finite({"a": {"value": 1.0, "error": float("nan")}, "b": np.float64("inf"),
                                   "c": {"value": float("nan"), "why": "given"}})
    assert got == {"a": {"value": 1.0, "error": None, "why": "error was nan (not a finite number)"},
                   "b": None, "b_why": "b was inf (not a finite number)", "c": {"value": None, "why": "given"}}


def _scenario(overrides=()):
    from siloflow.scenario import load_scenario
    return load_scenario("void-quick", ["run.duration=4", "run.snapshot_interval=1", "run.checkpoint_every=2",
                                        *overrides])


def _corrupt_npz_pickle(path):
    np.savez(path, meta=np.array([{"format": 1}], dtype=object))


CORRUPTIONS = {
    "checkpoint.npz": [(lambda p: p.write_bytes(b"garbage"), "not a siloflow checkpoint (not an .npz archive"),
                       (lambda p: p.write_bytes(p.read_bytes()[:200]), "not a siloflow checkpoint"),
                       (_corrupt_npz_pickle, "holds Python objects"),
                       (lambda p: np.savez(p, meta=np.array("{not json")), "not a siloflow checkpoint"),
                       (lambda p: np.savez(p, meta=np.array('{"format": 1, "model": "void", "frames": 2, '
                                                            '"step": 1}')), "not a usable void checkpoint"),
                       (lambda p: p.write_bytes(pickle.dumps({"a": 1})), "not a siloflow checkpoint (not an .npz archive")],
    "scenario.toml": [(lambda p: p.write_text("[[[ not toml"), "not a scenario file"),
                      (lambda p: p.write_bytes(b"\xff\xfe"), "cannot read it to resume"),
                      (lambda p: p.write_text(""), "empty"),
                      (lambda p: p.write_text('name = "void-quick"\n'), "not the scenario a run wrote")],
    "log.txt": [(lambda p: p.write_bytes(b"\xff\xfe\x00"), "cannot read it to resume"),
                (lambda p: p.write_text("garbage line\n"), "line 1 is not a row of a run's log"),
                (lambda p: p.write_text(""), "holds 0 rows, fewer than the checkpoint's"),
                (lambda p: p.unlink(), "missing")],
    "trajectory.h5": [(lambda p: p.write_bytes(b"\x89HDF\r\n\x1a\ngarbage"), "trajectory.h5"),
                      (lambda p: p.write_bytes(p.read_bytes()[:20000]), "the file is cut short")],
}


@pytest.mark.parametrize("name, k", [(n, k) for n, cs in CORRUPTIONS.items() for k in range(len(cs))])
def test_corrupt_run_files_on_resume_exit_2_naming_the_file(old_run, capsys, name, k):
    out, _ = old_run
    damage, expect = CORRUPTIONS[name][k]
    damage(out / name)
    damaged = {p.name: p.read_bytes() for p in out.iterdir()}
    assert main(["run", "void-quick", "--out", str(out), "--resume", *QUICK]) == 2
    err = capsys.readouterr().err
    assert err.startswith(f"siloflow: error: {out / name}: ") or f"{out / name}" in err, err
    assert expect in err and "allow_pickle" not in err and "Traceback" not in err, err
    # nothing else touched (the log not emptied, no recovery copy left behind)
    assert {p.name: p.read_bytes() for p in out.iterdir()} == damaged


def test_a_cut_short_trajectory_is_an_error_at_once(quick_run, tmp_path):
    """HDF5's SWMR readers wait for a missing end (a run still writing it) forever: a file cut
    short, with or without a killed writer's flag, is exit 2 at once, for analyze and resume."""
    import subprocess
    import sys

    flagged = tmp_path / "flagged.h5"
    shutil.copy(quick_run / "trajectory.h5", flagged)
    # a writer killed while the file is open for SWMR writing: its flag stays set
    subprocess.run([sys.executable, "-c", "import h5py, os; f = h5py.File(os.sys.argv[1], 'a', libver='latest'); "
                    "f.swmr_mode = True; f.flush(); os._exit(0)", str(flagged)], check=True)
    for source in (quick_run / "trajectory.h5", flagged):
        cut = tmp_path / f"cut-{source.name}"
        cut.write_bytes(source.read_bytes()[:len(source.read_bytes()) // 3])
        proc = subprocess.run([sys.executable, "-m", "siloflow.cli", "analyze", str(cut), "--quiet", "--no-figures"],
                              capture_output=True, text=True, timeout=120)
        assert proc.returncode == 2 and "the file is cut short" in proc.stderr, proc.stderr
        assert "Traceback" not in proc.stderr
    # the flagged file itself, whole, still reads (a killed run is analysed as it stands)
    from siloflow.io.h5md import H5MDTrajectory
    traj = H5MDTrajectory(flagged)
    assert len(traj) == 5
    traj.close()


def test_an_analysis_stopped_on_the_way_leaves_the_previous_one_whole(quick_run, tmp_path, monkeypatch):
    from siloflow.plot import analyses

    out = tmp_path / "an"
    assert main(["analyze", str(quick_run), "--out", str(out), "--quiet"]) == 0
    before = {p.name: p.read_bytes() for p in out.iterdir()}
    assert "analysis.json" in before and any(name.endswith(".png") for name in before)
    real = analyses.analysis_figures

    def drawn_then_stopped(src, res, folder):
        real(src, res, folder)           # every figure drawn (aside), then Ctrl-C
        raise KeyboardInterrupt

    monkeypatch.setattr(analyses, "analysis_figures", drawn_then_stopped)
    assert main(["analyze", str(quick_run), "--out", str(out), "--quiet", "--heights", "1,2"]) == 130
    assert {p.name: p.read_bytes() for p in out.iterdir()} == before
