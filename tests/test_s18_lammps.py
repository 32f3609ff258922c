"""Audit 18, ``siloflow run --engine lammps`` (bridges/lammps_run.py, bridges/lammps.py):

* a bed LAMMPS pours in one batch settles before the orifice opens (its kinetic energy was read
  as 0 right after the batch, so it "settled" in mid-air);
* a lost atom (one that left the deck's box: a blow-up) stops the run with exit 1 (it went on,
  and the atom counted as discharged, even through a closed floor);
* a reinsertion run keeps every particle with a large dem.dt (those falling below the box's
  bottom before their refresh were lost).
"""

import dataclasses
import json

import numpy as np
import pytest

from siloflow.bridges import lammps, lammps_run
from siloflow.io.source import open_source
from siloflow.io.trajectory import open_trajectory
from siloflow.scenario import load_scenario
from test_lammps_engine import lammps_cli, small_bed
from test_lammps_parity import needs_lmp

#: 20 spheres in a 4 x 4 d box: one batch of fix pour (the region holds 90 at dem.pour_fraction)
ONE_BATCH = ("particles.count=20", "container.width=4.0", "container.depth=4.0", "container.fill_height=3.0",
             "orifice.width=0", "dem.pour_low=1.0", "dem.pour_high=4.0", "run.duration=0.1",
             "run.snapshot_interval=0.1")


@needs_lmp
def test_a_bed_poured_in_one_batch_settles_before_the_opening(tmp_path):
    out = tmp_path / "run"
    assert lammps_cli("dem-quick", *[a for s in ONE_BATCH for a in ("--set", s)], "--out", str(out)) == 0
    fill = json.loads((out / "summary.json").read_text())["model_figures"]["fill"]
    assert fill["source"] == "LAMMPS fix pour" and fill["settled"] is True
    assert 0 < fill["kinetic_energy_per_particle"] < 1e-4
    assert fill["pour_and_settle_steps"] > 1000  # (was 100: the first check after the batch)
    bed = open_trajectory(out)[0].positions
    assert bed.shape == (20, 3) and np.max(bed[:, 2]) < 2.5  # on the floor, not at the pour height


@needs_lmp
def test_a_lost_atom_stops_the_run_with_exit_1(tmp_path, capsys):
    pos = np.array([[0.0, 0.0, 3.0], [2.0, 0.0, 3.0], [-2.0, 0.0, 3.0]])
    vel = np.zeros_like(pos)
    vel[0, 0] = 2e4  # 4 d per step: through the wall at x = 5 and out of the box
    bed = tmp_path / "fast.data"
    bed.write_text(lammps.data_file(load_scenario("dem-quick"), lammps.BedState(pos, vel, np.zeros_like(pos), "t")))
    out = tmp_path / "run"
    assert lammps_cli("dem-quick", "--set", f'particles.from="{bed}"', "--set", "orifice.width=0",
                      "--set", "run.duration=0.2", "--set", "run.snapshot_interval=0.1", "--out", str(out)) == 1
    err = capsys.readouterr().err
    assert "Lost atoms" in err and "lower dem.dt" in err and "Traceback" not in err
    assert not (out / "summary.json").exists() and (out / "dumps" / "dump.silo.0").exists()


def test_the_reinsertion_decks_box_has_room_for_a_refresh_wait():
    base = ["orifice.width=3.0", "run.reinsert=true", "run.reinsert_height=17.0"]
    default = load_scenario("dem-quick", base)               # dt 2e-4: the default box (2 d below)
    assert lammps_run.refresh_bottom(default, 17.0) > lammps.Z_REMOVE - 1.0
    big = load_scenario("dem-quick", [*base, "dem.dt=2e-3"])  # 0.4 tau between refreshes
    bottom = lammps_run.refresh_bottom(big, 17.0)
    fall = np.sqrt(2 * 18.0) * 0.4 + 0.5 * 0.4 ** 2          # from z = 17 to -1, then 0.4 tau on
    assert bottom < lammps.Z_REMOVE - fall
    assert lammps.box_bounds(big, np.zeros((1, 3)), 0.0, bottom)[2][0] == bottom
    assert lammps.box_bounds(default, np.zeros((1, 3)), 0.0, -1.5)[2][0] == lammps.Z_REMOVE - 1.0


@needs_lmp
def test_a_reinsertion_run_with_a_large_dt_keeps_every_particle(tmp_path):
    bed = small_bed(tmp_path / "bed.data", (6, 4, 3))
    out = tmp_path / "run"
    assert lammps_cli("dem-quick", "--set", f'particles.from="{bed}"', "--set", "orifice.width=3.0",
                      "--set", "run.reinsert=true", "--set", "run.reinsert_height=8.0", "--set", "dem.dt=2e-3",
                      "--set", "run.duration=6.0", "--out", str(out)) == 0
    traj = open_trajectory(out)
    assert all(frame.present.all() for frame in traj)
    assert traj.discharge()[1][-1] > 20
    # its dumps analyse like its folder (their sidecars record the discharge, units, container)
    run_src, dump_src = open_source(str(out)), open_source(str(out / "dumps" / "dump.silo.*"))
    np.testing.assert_array_equal(dump_src.discharge_counts[1], run_src.discharge_counts[1])
    assert dump_src.units.d_m == run_src.units.d_m and dump_src.units.tau_s == run_src.units.tau_s
    assert dataclasses.replace(dump_src.geometry, fill_height=0.0) == dataclasses.replace(run_src.geometry, fill_height=0.0)
    assert dump_src.geometry.fill_height == pytest.approx(run_src.geometry.fill_height, abs=0.5)  # the bed's top



def test_a_drain_without_reinsertion_has_the_same_room_to_fall():
    """Without reinsertion the particles that leave are deleted every CHUNK steps too, falling
    meanwhile: the box leaves them the same room (a lost atom now stops a run)."""
    big = load_scenario("dem-quick", ["orifice.width=3.0", "dem.dt=2e-3"])
    fall = np.sqrt(2 * 18.0) * 0.4 + 0.5 * 0.4 ** 2          # from z = 17 to -1, then 0.4 tau on
    assert lammps_run.refresh_bottom(big, 17.0) < lammps.Z_REMOVE - fall
    assert lammps_run.refresh_bottom(load_scenario("dem-quick", ["orifice.width=0"]), 17.0) is None
