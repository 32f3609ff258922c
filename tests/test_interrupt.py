"""Ctrl-C is answered within a snapshot interval of any length (issue 14 §3, stretch): the
engines are called in short pieces, which changes no result."""

import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from siloflow.models import dem as dem_module
from siloflow.models.base import build_model
from siloflow.scenario import load_scenario


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_ctrl_c_in_one_long_snapshot_interval(tmp_path, sig):
    """Ctrl-C, or SIGTERM (a batch scheduler's stop), is answered within seconds: exit 130."""
    out = tmp_path / "long"
    # one interval of 1e8 voids (about a minute in one engine call)
    cmd = [sys.executable, "-m", "siloflow.cli", "run", "void-quick", "--out", str(out), "--no-figures", "--quiet",
           "--set", "run.reinsert=true", "--set", "void.injection_rate=1e6", "--set", "run.duration=100",
           "--set", "run.snapshot_interval=100"]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 60
    while not (out / "trajectory.h5").exists() and time.monotonic() < deadline:
        time.sleep(0.02)
    time.sleep(0.5)
    assert proc.poll() is None, proc.stderr.read()
    sent = time.monotonic()
    proc.send_signal(sig)
    rc = proc.wait(timeout=30)
    took = time.monotonic() - sent
    assert rc == 130 and "interrupted" in proc.stderr.read()
    assert took < 5, f"answered after {took:.1f} s"
    # the log says why the run has fewer rows than it asked for
    assert (out / "log.txt").read_text().splitlines()[-1].startswith("# stopped at step "), (out / "log.txt").read_text()
    assert "interrupted" in (out / "log.txt").read_text().splitlines()[-1]


def test_a_stop_amid_frame_writing_is_not_swallowed(tmp_path):
    """Large frames written back to back (a 2-million-site lattice, a frame every tau): most
    of the time goes to h5py, whose weakref callbacks swallowed the KeyboardInterrupt that
    SIGTERM raised, and the run went on to its end (exit 0). Each of a few stops is answered
    within seconds, quietly (no "Exception ignored")."""
    for k in range(3):
        out = tmp_path / f"big{k}"
        cmd = [sys.executable, "-m", "siloflow.cli", "run", "void-quick", "--out", str(out), "--no-figures",
               "--quiet", "--set", "container.fill_height=1e5", "--set", "run.duration=40"]   # (1.3 GB of frames: check_room)
        proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
        deadline = time.monotonic() + 60
        while not (out / "trajectory.h5").exists() and time.monotonic() < deadline:
            time.sleep(0.02)
        time.sleep(1.0 + 0.37 * k)
        assert proc.poll() is None, proc.stderr.read()
        sent = time.monotonic()
        proc.send_signal(signal.SIGTERM)
        rc = proc.wait(timeout=60)
        err = proc.stderr.read()
        assert rc == 130 and "interrupted" in err and "Exception ignored" not in err, (rc, err)
        assert time.monotonic() - sent < 10


@pytest.mark.parametrize("name", ["void-quick", "spot-quick"])
def test_event_calls_in_pieces_change_nothing(name, monkeypatch):
    scn = load_scenario(name, ["run.duration=3"])
    whole, pieces = build_model(scn), build_model(scn)
    whole.events_per_call, pieces.events_per_call = 10**9, 3
    for t in (1.0, 3.0):
        whole.advance_to(t)
        pieces.advance_to(t)
    assert np.array_equal(whole.positions(), pieces.positions(), equal_nan=True)
    assert whole.step == pieces.step > 6


def test_dem_calls_in_pieces_change_nothing(monkeypatch):
    scn = load_scenario("dem-quick", ["particles.count=80", "dem.settle_max_time=0.5"])
    runs = []
    for per_call in (10**12, 80 * 7):
        monkeypatch.setattr(dem_module, "PARTICLE_STEPS_PER_CALL", per_call)
        model = build_model(scn, threads=1)
        model.prepare()
        model.advance_to(0.05)
        runs.append((model.positions(), model.velocities(), model.step))
    assert np.array_equal(runs[0][0], runs[1][0], equal_nan=True)
    assert np.array_equal(runs[0][1], runs[1][1], equal_nan=True) and runs[0][2] == runs[1][2]


CRASH_PROBE = """
import os, signal, sys, threading
import numpy as np
from scipy.spatial import cKDTree
from siloflow.analysis.packing import particle_overlaps
p = np.random.default_rng(0).uniform(0, 40, size=(200_000, 3))
tree = cKDTree(p)
threading.Timer(0.05, lambda: os.kill(os.getpid(), signal.SIGINT)).start()
try:
    for _ in range(200):
        particle_overlaps(p, np.full(len(p), 0.5), tree)
except KeyboardInterrupt:
    sys.exit(130)
"""


def test_ctrl_c_amid_a_parallel_neighbour_query_is_an_interrupt_not_a_crash():
    # scipy's threaded k-d tree query, cut short by a KeyboardInterrupt, left its threads writing
    # into freed arrays: a segmentation fault (rc -11) in about one try of three
    for _ in range(3):
        proc = subprocess.run([sys.executable, "-c", CRASH_PROBE], capture_output=True, text=True, timeout=120)
        assert proc.returncode == 130, (proc.returncode, proc.stderr[-2000:])


def test_a_deferred_interrupt_comes_at_the_check():
    import os

    from siloflow.interrupt import deferred_interrupt

    reached = []
    with pytest.raises(KeyboardInterrupt):
        with deferred_interrupt() as check:
            os.kill(os.getpid(), signal.SIGINT)
            time.sleep(0.01)
            reached.append("after the signal")      # held back: the block goes on
            check()
            reached.append("after the check")
    assert reached == ["after the signal"]
    assert signal.getsignal(signal.SIGINT) is signal.default_int_handler


def test_ctrl_c_while_the_spot_model_builds_its_packing(tmp_path):
    """The packing was one engine call that never looked at signals: Ctrl-C waited ~15 s for it,
    then broke numpy's first import and the engine panicked (exit 1, a Rust backtrace)."""
    out = tmp_path / "packing"
    # a 3D spot-quick: its dense packing of ~2,600 spheres takes ~15 s
    cmd = [sys.executable, "-m", "siloflow.cli", "run", "spot-quick", "--out", str(out), "--no-figures", "--quiet",
           "--threads", "1", "--set", "dimension=3", "--set", "container.depth=6", "--set", "run.duration=2"]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    time.sleep(3.0)
    assert proc.poll() is None, proc.stderr.read()
    sent = time.monotonic()
    proc.send_signal(signal.SIGINT)
    rc = proc.wait(timeout=30)
    took, err = time.monotonic() - sent, proc.stderr.read()
    assert rc == 130 and "interrupted" in err and "panicked" not in err, err
    assert took < 3, f"answered after {took:.1f} s"
    assert not out.exists()


@pytest.mark.parametrize("fmt", ["lammps", "vtk"])
def test_a_stop_taken_amid_an_export_ends_it_and_writes_nothing(fmt, tmp_path, monkeypatch):
    """The exports check for a stop between frames (h5py, reading them, may swallow the
    KeyboardInterrupt itself: the export then ran to its end and exited 0): a stop remembered
    by siloflow.interrupt ends the export at its next frame, and no file is left."""
    from siloflow import interrupt
    from siloflow.io.lammps_dump import write_dump
    from siloflow.io.trajectory import Frame
    from siloflow.io.vtk import write_vtk

    frames = [Frame(step=k, time=float(k), positions=np.full((3, 3), float(k)), ids=np.arange(3),
                    species=np.zeros(3, np.int32), box=np.array([[-5.0, 5.0], [-5.0, 5.0], [0.0, 10.0]]))
              for k in range(4)]

    def stop_after_two():
        for k, f in enumerate(frames):
            if k == 2:
                monkeypatch.setattr(interrupt, "_requested", True)
            yield f

    with pytest.raises(KeyboardInterrupt):
        if fmt == "lammps":
            write_dump(stop_after_two(), tmp_path / "d.lammpstrj")
        else:
            write_vtk(stop_after_two(), tmp_path / "vtk")
    left = [p.name for p in tmp_path.rglob("*") if p.is_file()]
    assert left == [], left
