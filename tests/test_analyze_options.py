"""`siloflow analyze` and `figures` options are checked like scenario keys, before any input is
read or any file written (issue 14 §6)."""

import pytest

from siloflow.cli import main

BAD = [("--slab", "inf"), ("--slab", "nan"), ("--side", "-1"), ("--r-max", "inf"), ("--r-max", "1e308"),
       ("--cutoff", "0"), ("--cutoff", "1e308"), ("--overlap", "nan"), ("--overlap", "inf"),
       ("--start", "nan"), ("--start", "inf"), ("--stop", "-inf"), ("--heights", "inf,5"),
       ("--heights", "5,nan"), ("--regions", "nan:10"), ("--window", "-inf:30"), ("--window-x", "-3:inf"),
       ("--d", "inf"), ("--d", "1e308"), ("--density", "nan"), ("--timestep", "0")]


@pytest.mark.parametrize("option, value", BAD)
def test_bad_analyze_options_exit_2_naming_the_option(tmp_path, capsys, option, value):
    out = tmp_path / "out"
    # the input does not exist: the options are refused before it is looked at
    assert main(["analyze", str(tmp_path / "no-such-run"), "--out", str(out), "--quiet",
                 f"{option}={value}"]) == 2
    err = capsys.readouterr().err
    assert err.startswith(f"siloflow: error: {option}") and "Traceback" not in err, err
    assert not out.exists()


def test_every_bad_option_is_reported_at_once(tmp_path, capsys):
    assert main(["analyze", str(tmp_path / "none"), "--quiet", "--slab=nan", "--r-max=inf", "--start=nan"]) == 2
    err = capsys.readouterr().err
    assert "3 problems" in err and "--slab" in err and "--r-max" in err and "--start" in err


@pytest.mark.parametrize("option, value", [("--time", "nan"), ("--time", "-1"), ("--d", "inf")])
def test_bad_figures_options_write_nothing(tmp_path, capsys, option, value):
    out = tmp_path / "figs"
    assert main(["figures", "--out", str(out), "--quiet", f"{option}={value}"]) == 2
    assert capsys.readouterr().err.startswith(f"siloflow: error: {option}")
    assert not out.exists()


def test_figures_with_a_bad_input_write_no_figure(tmp_path, capsys):
    out = tmp_path / "figs"
    assert main(["figures", str(tmp_path / "no-such-run"), "--out", str(out), "--quiet"]) == 2
    assert "no-such-run" in capsys.readouterr().err
    assert not out.exists() or not any(out.iterdir())


def test_a_negative_lower_end_is_a_value_not_an_option(tmp_path, capsys):
    """--bulk-slice -1.5:1.5 (the default written out) parses as --bulk-slice=-1.5:1.5."""
    from siloflow.cli import _negative_values_joined, _parser
    p = _parser()
    argv = ["analyze", "RUN", "--bulk-slice", "-1.5:1.5", "--regions", "-2:8", "--start", "-1e-3", "--quiet"]
    joined = _negative_values_joined(p, argv)
    assert joined == ["analyze", "RUN", "--bulk-slice=-1.5:1.5", "--regions=-2:8", "--start=-1e-3", "--quiet"]
    args = p.parse_args(joined)
    assert args.bulk_slice == (-1.5, 1.5) and args.start == -1e-3
