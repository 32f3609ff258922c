"""An engine panic (a bug, not bad input) never reaches the user as a traceback (issue 14 §3)."""

import os
import subprocess
import sys

import pytest

from siloflow.cli import main
from siloflow.errors import is_engine_panic

#: The engine, asked directly (past the scenario checks) for a lattice it cannot allocate.
PANIC = "from siloflow import _engine; _engine.VoidLattice(width=1e308, fill_height=40.0, orifice_width=3.0, " \
        "orifice_shape='slit', reinsert=False, seed=1)"


def _panic(*args, **kwargs):
    exec(PANIC, {})


def test_a_panic_is_recognised():
    with pytest.raises(BaseException) as info:
        _panic()
    assert is_engine_panic(info.value)
    assert not is_engine_panic(RuntimeError("x")) and not is_engine_panic(KeyboardInterrupt())


def test_cli_reports_a_panic_in_one_line(monkeypatch, tmp_path, capsys):
    import siloflow.run

    monkeypatch.setattr(siloflow.run, "run", _panic)
    assert main(["run", "void-quick", "--out", str(tmp_path / "o"), "--quiet"]) == 1
    err = capsys.readouterr().err
    assert err.startswith("siloflow: run failed: the engine stopped on an internal error (capacity overflow)")
    assert "Traceback" not in err and err.count("\n") == 1


def test_the_engine_prints_nothing_of_its_own_unless_asked():
    env = {k: v for k, v in os.environ.items() if k != "RUST_BACKTRACE"}
    quiet = subprocess.run([sys.executable, "-c", PANIC], capture_output=True, text=True, env=env)
    assert "panicked" not in quiet.stderr and "PanicException" in quiet.stderr
    loud = subprocess.run([sys.executable, "-c", PANIC], capture_output=True, text=True,
                          env={**env, "RUST_BACKTRACE": "1"})
    assert "panicked at" in loud.stderr
