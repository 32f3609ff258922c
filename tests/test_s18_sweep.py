"""Audit 18, sweeps (report/sweep.py, report/sweep_file.py): an empty seed list, integer ranges
beyond int64, and a figure no variant has (every rate's error None)."""

import pandas as pd

from siloflow.cli import main
from siloflow.report.sweep import sweep
from siloflow.report.sweep_file import Range


def write(tmp_path, text):
    path = tmp_path / "s.toml"
    path.write_text('scenario = "void-quick"\n' + text)
    return path


def test_an_empty_seed_list_exits_2_naming_seeds(tmp_path, capsys):
    """seeds = [] gave no variants and an IndexError traceback, leaving sweep.json behind."""
    out = tmp_path / "out"
    assert main(["sweep", str(write(tmp_path, "seeds = []\n")), "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert "seeds: an empty list" in err and "Traceback" not in err
    assert not out.exists()


def test_integer_ranges_beyond_int64_stay_floats():
    """Whole numbers past 2**53 were made Python ints too large for parquet's int64."""
    big = Range(start=1, stop=1e20, num=2, log=True).values()
    assert big == [1.0, 1e20] and all(type(v) is float for v in big)
    small = Range(start=1, stop=1000, num=4, log=True).values()
    assert small == [1, 10, 100, 1000] and all(type(v) is int for v in small)


def test_a_figure_no_variant_has_is_a_float_column(tmp_path, capsys):
    """Two snapshots in the second half: no variant has a rate error. The column was all None
    (object), and `siloflow sweep` crashed printing the rows (abs(None))."""
    path = write(tmp_path, '[set]\n"run.duration" = 2.0\n[vary]\n"orifice.width" = [2.0]\n')
    res = sweep(path, tmp_path / "out", workers=1, processes=False, progress=False)
    t = res.table
    assert t["discharge_rate_error"].dtype == "float64" and t["discharge_rate_error"].isna().all()
    pd.testing.assert_frame_equal(pd.read_parquet(tmp_path / "out" / "results.parquet"), t)
    # the command line's report of the same (finished) sweep
    assert main(["sweep", str(path), "--out", str(tmp_path / "out"), "--quiet"]) == 0
    assert "orifice.width=2" in capsys.readouterr().out
