"""Golden "bad input -> expected message" cases (lumol style).

Each ``tests/bad_input/NAME.toml`` is run as ``siloflow run NAME.toml --out OUT`` plus the
arguments in ``NAME.args`` (one per line) if present; the command must exit 2, print exactly
``NAME.err`` on stderr (no traceback), and leave no output directory behind.
Regenerate after an intended message change with ``UPDATE_GOLDEN=1 pytest tests/test_bad_input.py``
and review the diff.
"""

import os
from pathlib import Path

import pytest

from siloflow.cli import main

CASES = Path(__file__).parent / "bad_input"


def _cases():
    return sorted(p.stem for p in CASES.glob("*.toml"))


@pytest.mark.parametrize("name", _cases())
def test_bad_input(name, tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(CASES)
    args_file = CASES / f"{name}.args"
    extra = args_file.read_text().split("\n") if args_file.exists() else []
    out = tmp_path / "out"
    rc = main(["run", f"{name}.toml", "--out", str(out), "--quiet", *[a for a in extra if a]])
    err = capsys.readouterr().err
    golden = CASES / f"{name}.err"
    if os.environ.get("UPDATE_GOLDEN"):
        golden.write_text(err)
    assert rc == 2
    assert "Traceback" not in err
    assert err == golden.read_text()
    assert not out.exists()


def test_missing_scenario_file(tmp_path, capsys):
    out = tmp_path / "out"
    assert main(["run", str(tmp_path / "nope.toml"), "--out", str(out)]) == 2
    assert capsys.readouterr().err == f"siloflow: error: {tmp_path / 'nope.toml'}: no such scenario file\n"
    assert not out.exists()


def test_unknown_builtin_lists_the_builtins(capsys):
    assert main(["run", "no-such-silo"]) == 2
    err = capsys.readouterr().err
    assert "'no-such-silo' is neither a scenario file nor a built-in scenario" in err
    assert "void-silo" in err


def test_unreadable_scenario(tmp_path, capsys):
    bad = tmp_path / "binary.toml"
    bad.write_bytes(b"\xff\xfe\x00")
    assert main(["run", str(bad), "--out", str(tmp_path / "o")]) == 2
    assert f"{bad}: cannot read:" in capsys.readouterr().err


def test_out_dir_that_is_not_a_run_is_never_deleted(tmp_path, capsys):
    keep = tmp_path / "precious"
    keep.mkdir()
    (keep / "data.txt").write_text("mine")
    assert main(["run", "void-quick", "--out", str(keep), "--force", "--quiet"]) == 2
    assert "not a siloflow run directory; refusing to delete it" in capsys.readouterr().err
    assert (keep / "data.txt").read_text() == "mine"


def test_a_byte_order_mark_is_read_past(tmp_path):
    """Windows editors start UTF-8 files with a BOM; TOML forbids it, but it says nothing."""
    from siloflow.scenario import load_scenario

    plain, bom = tmp_path / "plain.toml", tmp_path / "bom.toml"
    plain.write_text('model = "spot"\n[container]\nwidth = 20.0\n', encoding="utf-8")
    bom.write_bytes(b"\xef\xbb\xbf" + plain.read_bytes())
    same = {"name"}
    assert load_scenario(str(bom)).model_dump(exclude=same) == load_scenario(str(plain)).model_dump(exclude=same)


def test_particles_from_in_a_file_is_the_files_and_on_the_command_line_the_current_folders(tmp_path, monkeypatch):
    """A relative particles.from written in a scenario file is relative to the file (as LAMMPS
    include files); one given with --set is the command line's, relative to the current folder."""
    from siloflow.errors import InputError
    from siloflow.scenario import load_scenario

    monkeypatch.chdir(tmp_path)
    (tmp_path / "sub").mkdir()
    write_column(tmp_path / "sub" / "bed.data", 3)         # next to the file
    write_column(tmp_path / "here.data", 5)                # in the current folder
    (tmp_path / "sub" / "my.toml").write_text('model = "dem"\n[particles]\nfrom = "bed.data"\n')
    assert load_scenario("sub/my.toml").particles.from_ == str(Path("sub") / "bed.data")
    s = load_scenario("sub/my.toml", ['particles.from="here.data"'])
    assert s.particles.from_ == "here.data" and s.container.fill_height == 5.0
    with pytest.raises(InputError, match=r"^sub/my.toml: particles.from: bed.data: no such file"):
        load_scenario("sub/my.toml", ['particles.from="bed.data"'])     # not sub/bed.data


def write_column(path, n):
    """A LAMMPS data file of n spheres stacked on the floor at x = y = 0 (top at z = n)."""
    lines = ["column", "", f"{n} atoms", "1 atom types", "", "Atoms # sphere", ""]
    path.write_text("\n".join(lines + [f"{i + 1} 1 1.0 1.9099 0 0 {0.5 + i}" for i in range(n)]) + "\n")
    return path


def test_unreadable_references_and_start_states_say_what_they_are(tmp_path, capsys):
    """An empty trajectory.h5 as a reference is named an empty HDF5 file (not read as a LAMMPS
    dump: "expected 'ITEM: TIMESTEP'"), and a checkpoint given as a start state not a text file
    (not "'utf-8' codec can't decode byte 0xa6")."""
    import numpy as np

    ref = tmp_path / "ref"
    ref.mkdir()
    (ref / "trajectory.h5").write_bytes(b"")
    assert main(["compare", "dem-quick", "--dem", str(ref), "--out", str(tmp_path / "c"), "--quiet"]) == 2
    assert "trajectory.h5: not an HDF5 file (empty" in capsys.readouterr().err
    np.savez(tmp_path / "checkpoint.npz", a=np.arange(3))
    assert main(["run", "dem-quick", "--set", f'particles.from="{tmp_path / "checkpoint.npz"}"', "--out",
                 str(tmp_path / "r"), "--quiet"]) == 2
    assert "not a text file, so not a LAMMPS data file" in capsys.readouterr().err
