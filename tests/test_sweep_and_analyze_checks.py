"""A sweep's size is checked from its [vary] lengths before any variant is made; ``analyze``
names what it was given (no --r-bin), says which frames it analysed, warns of y ranges a 2D run
cannot use, and leaves no figure of an earlier analysis beside an analysis.json that has none;
and the reference pages say what the code does (dem-quick's pour, the LAMMPS export's refusal
of run.reinsert, demo's --refine-seeds)."""

import json
import re
import time
from pathlib import Path

import pytest

from siloflow.bridges.lammps import check_exportable
from siloflow.cli import main
from siloflow.errors import InputError
from siloflow.report.sweep_file import SweepSpec, parse_sweep, variants
from siloflow.scenario import load_scenario
from siloflow.scenario.limits import pour_estimate

DOCS = Path(__file__).resolve().parents[1] / "docs"


# ---- sweep: the number of variants -----------------------------------------------------------

def sweep_text(vary: str, top: str = "") -> str:
    return f'scenario = "void-quick"\n{top}\n[set]\n"run.duration" = 1.0\n[vary]\n{vary}\n'


# 400 x 300 = 120,000 variants: more than the cap, yet few enough that, unchecked, listing them
# takes seconds (not minutes) before this test fails
TOO_MANY = ('"orifice.width" = {start = 1, stop = 3, num = 400}\n'
            '"void.injection_rate" = {start = 1, stop = 3, num = 300}\n')


def test_too_many_variants_are_refused_from_the_lengths_alone():
    t0 = time.monotonic()
    with pytest.raises(InputError) as exc:
        parse_sweep(sweep_text(TOO_MANY), "s.toml")
    msg = str(exc.value)
    assert time.monotonic() - t0 < 2.0, "the count must not build the variants"
    assert msg.startswith("s.toml: vary: 120,000 variants") and "\n" not in msg, msg
    assert "orifice.width: 400 x void.injection_rate: 300" in msg and "more than the 100,000" in msg, msg


class NoProduct:
    """Stands in for itertools in sweep_file: building the product at all fails the test (without
    the count, 1e11 variants would take every byte of memory before failing)."""

    @staticmethod
    def product(*axes):
        raise AssertionError(f"the product of {[len(a) for a in axes]} values was built")


def test_a_product_of_1e11_variants_is_refused_at_once(monkeypatch):
    monkeypatch.setattr("siloflow.report.sweep_file.itertools", NoProduct)
    text = sweep_text('"orifice.width" = {start = 1, stop = 3, num = 10000}\n'
                      '"void.injection_rate" = {start = 1, stop = 3, num = 10000}\n'
                      '"run.snapshot_interval" = {start = 0.1, stop = 0.5, num = 1000}\n')
    t0 = time.monotonic()
    with pytest.raises(InputError, match=r"100,000,000,000 variants \(orifice.width: 10,000 x "
                                         r"void.injection_rate: 10,000 x run.snapshot_interval: 1,000\)"):
        parse_sweep(text, "s.toml")
    assert time.monotonic() - t0 < 2.0


def test_zip_counts_the_common_length_times_the_seeds():
    zipped = ('"orifice.width" = {start = 1, stop = 3, num = 10000}\n'
              '"void.injection_rate" = {start = 1, stop = 3, num = 10000}\n')
    with pytest.raises(InputError, match=r"200,000 variants \(zipped orifice.width: 10,000, "
                                         r"void.injection_rate: 10,000 x seeds: 20\)"):
        parse_sweep(sweep_text(zipped, 'mode = "zip"\nseeds = 20'), "s.toml")
    spec = parse_sweep(sweep_text('"orifice.width" = [2, 3, 4]\n"void.injection_rate" = [5, 6, 7]\n',
                                  'mode = "zip"\nseeds = [4, 7]'), "s.toml")
    assert spec.variant_count() == len(variants(spec)) == 6


def test_variants_of_a_spec_made_in_code_are_counted_first():
    spec = SweepSpec.model_validate({"scenario": "void-quick", "seeds": 100_000,
                                     "vary": {"orifice.width": [2.0, 3.0]}})
    assert spec.variant_count() == 200_000
    with pytest.raises(InputError, match="200,000 variants"):
        variants(spec)


def test_sweep_command_refuses_too_many_variants_with_exit_2_writing_nothing(tmp_path, capsys, monkeypatch):
    def started(*args, **kwargs):
        raise AssertionError("the sweep started: its size was not checked")
    monkeypatch.setattr("siloflow.report.sweep.sweep", started)
    path = tmp_path / "s.toml"
    path.write_text(sweep_text(TOO_MANY))
    out = tmp_path / "out"
    assert main(["sweep", str(path), "--out", str(out), "--quiet"]) == 2
    err = capsys.readouterr().err
    assert err.startswith(f"siloflow: error: {path}: vary: 120,000 variants") and "Traceback" not in err, err
    assert err.count("\n") == 1 and "orifice.width" in err and "void.injection_rate" in err, err
    assert not out.exists()


def test_the_manifest_is_not_rewritten_after_every_variant_of_a_large_sweep():
    """Each save writes every variant (0.3 s for 10,000): a save per variant was quadratic."""
    from siloflow.report.sweep import _Saver

    class Book:
        saves = 0

        def save(self):
            self.saves += 1
            time.sleep(0.01)

    book = Book()
    saver = _Saver(book)
    for _ in range(200):        # variants ending faster than a save takes
        saver.changed()
    saver.flush()
    assert 2 <= book.saves <= 10, book.saves
    saver.flush()               # nothing new: no save
    assert book.saves <= 10


# ---- analyze ---------------------------------------------------------------------------------

def test_r_max_message_names_no_r_bin_option(tmp_path, capsys):
    assert main(["analyze", str(tmp_path / "no-such-run"), "--quiet", "--r-max", "1e7"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("siloflow: error: --r-max: ") and "--r-bin" not in err, err
    assert "4e+07 bins of 0.25 d" in err, err


@pytest.fixture(scope="module")
def void_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("checks") / "void"
    assert main(["run", "void-quick", "--out", str(out), "--quiet", "--no-figures",
                 "--set", "run.duration=4", "--set", "run.snapshot_interval=1"]) == 0
    return out


def test_no_figures_removes_the_figures_of_an_earlier_analysis(void_run, tmp_path, capsys):
    out = tmp_path / "a"
    assert main(["analyze", str(void_run), "--out", str(out), "--quiet"]) == 0
    drawn = sorted(json.loads((out / "analysis.json").read_text())["figures"].values())
    assert len(drawn) == 8 and drawn == sorted(p.name for p in out.glob("analysis_*.png"))
    (out / "mine.png").write_text("not analyze's")
    (out / "analysis_mine.png").write_text("not analyze's either")
    assert main(["analyze", str(void_run), "--out", str(out), "--quiet", "--no-figures"]) == 0
    assert not any((out / name).exists() for name in drawn), sorted(p.name for p in out.iterdir())
    assert (out / "mine.png").is_file() and (out / "analysis_mine.png").is_file()
    assert (out / "analysis.json").is_file() and (out / "analysis.npz").is_file()
    assert "figures" not in json.loads((out / "analysis.json").read_text())

    from siloflow.report.analyze import FIGURES     # the names it removes: every one it draws
    assert sorted(FIGURES) == drawn


def test_the_header_counts_the_frames_analysed(void_run, tmp_path, capsys):
    assert main(["analyze", str(void_run), "--out", str(tmp_path / "a"), "--quiet", "--no-figures",
                 "--start", "3", "--stop", "3"]) == 0
    first = capsys.readouterr().out.splitlines()[0]
    assert first.endswith("1 of 5 frames (t = 3 tau, of 0–4 tau)"), first
    assert main(["analyze", str(void_run), "--out", str(tmp_path / "b"), "--quiet", "--no-figures",
                 "--start", "1", "--stop", "2.5"]) == 0
    assert capsys.readouterr().out.splitlines()[0].endswith("2 of 5 frames (t = 1–2 tau, of 0–4 tau)")
    assert main(["analyze", str(void_run), "--out", str(tmp_path / "c"), "--quiet", "--no-figures"]) == 0
    assert capsys.readouterr().out.splitlines()[0].endswith(", 5 frames (t = 0–4 tau)")


def test_a_y_range_on_a_2d_run_warns_on_stderr(void_run, tmp_path, capsys):
    assert main(["analyze", str(void_run), "--out", str(tmp_path / "w"), "--quiet", "--no-figures",
                 "--wall-slice", "1:2"]) == 0
    captured = capsys.readouterr()
    assert "siloflow: warning: --wall-slice: not used, the run is 2D (x, z) and has no y" in captured.err
    assert "note: --wall-slice: not used" in captured.out   # and the note, as --window-y and --bulk-slice


# ---- the docs say what the code does -----------------------------------------------------------

def test_dem_quick_row_says_how_many_batches_it_pours():
    row = next(line for line in (DOCS / "scenario.md").read_text().splitlines() if line.startswith("| `dem-quick` |"))
    scn = load_scenario("dem-quick")
    pour = pour_estimate(scn, scn.particles.count)
    assert pour["batches"] == 2 and "two batches" in row and "one tall batch" not in row, row
    assert f"{int(pour['per_batch'])} spheres, then {scn.particles.count - int(pour['per_batch'])}" in row, row


def test_lammps_export_refuses_reinsert_only_with_an_open_orifice(capsys):
    check_exportable(load_scenario("dem-quick", ["orifice.width=0", "run.reinsert=true"]))
    with pytest.raises(InputError, match="run.reinsert"):
        check_exportable(load_scenario("dem-quick", ['orifice.shape="slit"', "run.reinsert=true"]))
    cli = (DOCS / "cli.md").read_text()
    assert "* `run.reinsert = true` with an open orifice (`orifice.width > 0`)" in cli
    assert main(["lammps", "export", "--help"]) == 0
    helptext = " ".join(capsys.readouterr().out.split())
    assert "run.reinsert with an open orifice" in helptext and "orifice.width = 0" in helptext, helptext


def test_demo_section_gives_demos_refine_seeds_default(capsys):
    assert main(["demo", "--help"]) == 0
    assert "(default 0;" in " ".join(capsys.readouterr().out.split())
    section = (DOCS / "cli.md").read_text().split("## siloflow demo", 1)[1].split("\n## ", 1)[0]
    assert re.search(r"`--refine-seeds` defaults to 0 here", section), section
