"""Session 19, what earlier audits left out:

* ``siloflow lammps export`` writes the sidecar of its deck's dumps (``siloflow-dump.silo.json``),
  so that they analyse with the scenario's container and times (the deck's box is 1 d wider and
  reaches below the floor; times were steps without ``--timestep``);
* ``sweep --fit beverloo`` with fewer than three widths fails before any variant runs (it ran
  the whole sweep, then failed);
* a sweep rerun keeps the finished times of the variants it skips (they vanished from sweep.json);
* a progress line with no rate yet says no ETA (it said "eta nan s");
* a LAMMPS run keeps its newest two restart files only (~40 MB each at 174k spheres).
"""

import io
import json
import os
import subprocess

import numpy as np
import pytest

from siloflow.bridges import lammps, lammps_run
from siloflow.cli import main
from siloflow.io.lammps_dump import LammpsDump, family_sidecar, write_family_sidecar
from siloflow.io.source import open_source
from siloflow.progress import Progress
from siloflow.report.sweep import sweep
from test_lammps_engine import small_bed
from test_lammps_parity import needs_lmp

DUMP = """ITEM: TIMESTEP
{step}
ITEM: NUMBER OF ATOMS
2
ITEM: BOX BOUNDS ff ff fm
-6 6
-4 4
-2 17
ITEM: ATOMS id type x y z vx vy vz radius
1 1 0.5 0.0 1.0 0 0 0 0.5
2 1 -1.5 1.0 2.0 0 0 0 0.5
"""


def test_a_decks_sidecar_gives_every_dump_its_time_and_the_container(tmp_path):
    for step in (0, 500):
        (tmp_path / f"dump.silo.{step}").write_text(DUMP.format(step=step))
    box = [[-5.0, 5.0], [-3.0, 3.0], [0.0, 16.0]]
    geo = {"dimension": 3, "width": 10.0, "depth": 6.0, "fill_height": 16.0, "orifice_width": 0.0,
           "orifice_shape": "slit", "model": "dem", "name": "t", "x_centre": 0.0, "y_centre": 0.0, "z_floor": 0.0}
    side = write_family_sidecar(tmp_path / "dump.silo", timestep=2e-4, dimension=3, floor_z=0.0, box=box,
                                run={"geometry": geo})
    assert side == family_sidecar(tmp_path / "dump.silo.500") and family_sidecar(tmp_path / "dump.lammpstrj") is None
    assert side.endswith("siloflow-dump.silo.json")
    # the dumps' own wildcard (OVITO's "dump.silo.*") matches the dumps alone
    assert sorted(p.name for p in tmp_path.glob("dump.silo.*")) == ["dump.silo.0", "dump.silo.500"]
    traj = LammpsDump(sorted(str(p) for p in tmp_path.glob("dump.silo.*")))
    assert traj.time_known and traj.geometry_known
    np.testing.assert_allclose(traj.times, [0.0, 0.1])
    np.testing.assert_allclose(traj[1].box, box)                 # the container, not the deck's box
    src = open_source(str(tmp_path / "dump.silo.*"))
    assert (src.geometry.width, src.geometry.depth, src.geometry.z_floor) == (10.0, 6.0, 0.0)
    # a dump's own sidecar wins over the deck's
    own = tmp_path / "dump.silo.500.siloflow.json"
    own.write_text(json.dumps({"format": "siloflow dump sidecar", "version": 1, "steps": [500], "times": [7.0]}))
    assert LammpsDump([str(tmp_path / "dump.silo.500")]).times[0] == 7.0
    with pytest.raises(ValueError, match="timestep"):
        write_family_sidecar(tmp_path / "x", timestep=0.0, dimension=3)


@needs_lmp
def test_an_exported_decks_dumps_analyse_with_the_scenarios_container(tmp_path, capsys):
    bed = small_bed(tmp_path / "bed.data")
    out = tmp_path / "deck"
    assert main(["lammps", "export", "dem-quick", "--set", f'particles.from="{bed}"', "--set", "orifice.width=0",
                 "--set", "run.duration=0.2", "--set", "run.snapshot_interval=0.1", "--out", str(out)]) == 0
    assert "siloflow-dump.silo.json" in capsys.readouterr().out
    subprocess.run([lammps.find_lmp(), "-in", "in.silo"], cwd=out, check=True, capture_output=True)
    src = open_source(str(out / "dump.silo.*"))
    np.testing.assert_allclose(src.trajectory.times, [0.0, 0.1, 0.2])   # 500 steps of dem.dt 2e-4 each
    g = src.geometry
    assert (g.width, g.depth, g.z_floor, g.orifice_width) == (10.0, 6.0, 0.0, 0.0)
    assert g.fill_height == pytest.approx(0.6 + 1.1 + 0.5)      # the bed's top, not dem-quick's 16
    assert src.units.d_m == 0.003 and src.units.density_kg_m3 == 2500.0   # dem-quick's units
    assert src.trajectory[0].positions.shape == (24, 3)


def _sweep_file(tmp_path, widths, scenario="void-quick"):
    path = tmp_path / "s.toml"
    path.write_text(f'scenario = "{scenario}"\n[set]\n"run.duration" = 4.0\n'
                    f'[vary]\n"orifice.width" = {widths}\n')
    return path


def test_fit_beverloo_over_two_widths_is_refused_before_the_sweep_runs(tmp_path, capsys):
    out = tmp_path / "out"
    assert main(["sweep", str(_sweep_file(tmp_path, "[2.0, 4.0]", "dem-quick")), "--out", str(out), "--fit",
                 "beverloo", "--quiet"]) == 2
    err = capsys.readouterr().err
    assert "three orifice widths at least" in err and "over 2" in err and "Traceback" not in err
    assert not out.exists()
    # a void or spot sweep drains at the rate it is given: nothing to fit (it gave C = 6e-16, k = -7e10)
    assert main(["sweep", str(_sweep_file(tmp_path, "[2.0, 3.0, 4.0]")), "--out", str(out), "--fit",
                 "beverloo", "--quiet"]) == 2
    assert "a void model, which drains at the rate it is given" in capsys.readouterr().err
    assert not out.exists()


def test_a_rerun_keeps_the_finished_times_of_the_variants_it_skips(tmp_path):
    path, out = _sweep_file(tmp_path, "[2.0]"), tmp_path / "out"
    sweep(path, out, workers=1, processes=False, progress=False)
    first = json.loads((out / "sweep.json").read_text())["variants"]["orifice.width=2"]["finished"]
    res = sweep(path, out, workers=1, processes=False, progress=False)
    assert res.skipped == ["orifice.width=2"]
    assert json.loads((out / "sweep.json").read_text())["variants"]["orifice.width=2"]["finished"] == first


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


def test_a_lammps_run_keeps_its_newest_two_restart_files(tmp_path):
    (tmp_path / lammps_run.RESTART_DIR).mkdir()
    for step in (100, 2000, 300, 40000):
        (tmp_path / lammps_run.RESTART_DIR / f"restart.{step}").write_bytes(b"x")
    (tmp_path / lammps_run.RESTART_DIR / "restart.notes").write_text("kept: not a step")
    lammps_run.prune_restarts(tmp_path)
    assert sorted(os.listdir(tmp_path / lammps_run.RESTART_DIR)) == ["restart.2000", "restart.40000", "restart.notes"]
