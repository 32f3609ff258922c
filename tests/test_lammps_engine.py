"""``siloflow run --engine lammps`` (python/siloflow/bridges/lammps_run.py).

* The circular orifice's construction (the plane for the particles whose centre lies outside the
  rim, a zero-height open cylinder, i.e. the rim circle, for the others): single spheres at rest
  and moving, at and around the rim, over the plate, over the hole and below the floor feel
  siloflow's floor force at step 0 to round-off (friction included, as the rim is a
  wall/gran/region contact).
* The command: refusals (no lmp, narrow orifice, reinsertion into the bed) exit 2 naming what to do and
  write nothing; a LAMMPS error exits 1 with LAMMPS's ERROR line; --launcher replaces
  "mpirun -np N"; the deck's chunks add up to run.duration; thermo rows move the progress.
* The bed and the deck's box: a bed LAMMPS pours in one batch settles before the orifice opens
  (right after the batch its kinetic energy reads 0 in mid-air, so the settle check looks past
  it); a lost atom (one that left the deck's box: a blow-up) stops the run with exit 1 instead of
  counting as discharged; the box reaches far enough below the floor that particles falling
  between two refreshes (reinsertion) or deletions (a plain drain) at a large dem.dt stay in it.
* --resume: a run cut short (a --launcher that shortens the deck) and resumed from its newest
  complete restart file gives the uninterrupted run's dumps digit for digit (slit; circle with
  reinsertion); another scenario or no restart file yet exits 2 naming it. A run keeps only its
  newest two restart files (~40 MB each at 174k spheres), all that --resume can need.
* --force over an older run: a LAMMPS that fails before its first dump leaves it in place (the
  failed deck beside it, in .run.new, named); a run that finishes replaces it, nothing left beside.
* End to end (slow): from one bed poured by siloflow, ``--engine lammps --np 2`` and siloflow's
  engine give the same discharge within statistical error (slit: the same trajectory for the
  first 0.5 tau; circle: the construction), and the run directory passes the same checks as ours
  (open_trajectory, analyze).
* The dumps in ``DIR/dumps`` analyse with the container's geometry (floor z = 0, width, depth) and
  the run's times, from the sidecar written beside each, which also carries the units and the
  discharge (the keys of a native run's export); without one the floor is not the deck's box
  bottom 2 d below it. The deck ``siloflow lammps export`` writes gets one sidecar for all its
  dumps (``siloflow-dump.silo.json``), so they analyse with the scenario's container and times
  too (the deck's box is 1 d wider and reaches below the floor).
"""

import dataclasses
import io
import json
import os
import re
import subprocess

import numpy as np
import pytest

from siloflow.bridges import lammps, lammps_run
from siloflow.cli import main
from siloflow.errors import InputError
from siloflow.io.source import open_source
from siloflow.io.trajectory import open_trajectory
from siloflow.progress import Progress
from test_lammps_orifice import COLUMNS, engine
from test_lammps_parity import LMP, WIDTH, needs_lmp, read_dump
from siloflow.scenario import load_scenario
from analysis_synthetic import frame

QUIET = ["--quiet", "--no-figures"]


def circle_scenario(contact, width, overrides=()):
    return load_scenario("dem-quick", [f"container.width={WIDTH!r}", f"container.depth={WIDTH!r}",
                                       "container.fill_height=10.0", 'orifice.shape="circle"',
                                       f"orifice.width={width!r}", f'dem.contact="{contact}"', "dem.dt=1e-4",
                                       *overrides])


def rim_probes(r):
    """Spheres on rays through the rim at several angles, over the plate, the hole and below.
    Not on the circle itself: there LAMMPS's region counts the centre in the hole, siloflow on the
    plate, and the rim point's rounding (x - r x / rho) leaves a sideways force of 2e-7 |F|."""
    rhos = [0.0, 0.3, r - 0.6, r - 0.3, r - 0.1, r - 1e-9, r + 1e-9, r + 0.1, r + 0.4]
    zs = [-0.6, -0.3, -0.05, 1e-9, 0.05, 0.2, 0.35, 0.45, 0.499]
    return np.array([(rho * np.cos(a), rho * np.sin(a), z) for a in (0.0, 0.7, 2.0, 3.9) for rho in rhos
                     for z in zs if rho < 0.5 * WIDTH - 0.5])


def lammps_step0(scn, pos, vel, om, folder):
    style, _, (_, _, wall) = lammps.mapped_coefficients(scn)
    (folder / "data.silo").write_text(lammps.data_file(scn, lammps.BedState(pos, vel, om, "rim test")))
    deck = (lammps.setup_commands(scn) + lammps_run.circle_floor_commands(scn, style, wall)
            + lammps_run.refresh_commands(scn)
            + "neigh_modify    exclude type 1 1\n"
            + lammps.output_commands(dump_every=1, thermo_every=1, dump_file="dump.rim", dump_columns=COLUMNS,
                                     float_format="%.17g") + "run             0\n")
    (folder / "in.silo").write_text(deck)
    done = subprocess.run([LMP, "-in", "in.silo", "-log", "log.lammps", "-screen", "none"], cwd=folder,
                          capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, (folder / "log.lammps").read_text()[-3000:]
    return read_dump(folder / "dump.rim")[0]


@needs_lmp
@pytest.mark.parametrize("contact,width,moving", [("hertz", 4.0, False), ("hertz", 4.0, True),
                                                  ("hertz", 1.0, True), ("hooke", 2.9, True)])
def test_circle_construction_gives_the_rim_force_at_step_0(contact, width, moving, tmp_path):
    scn = circle_scenario(contact, width)
    pos = rim_probes(width / 2)
    rng = np.random.default_rng(11)
    scale = 1.0 if moving else 0.0
    vel, om = scale * rng.normal(0, 0.3, pos.shape), scale * rng.normal(0, 0.5, pos.shape)
    theirs = lammps_step0(scn, pos, vel, om, tmp_path)
    forces, torques = np.empty_like(pos), np.empty_like(pos)
    for k in range(len(pos)):
        eng = engine(scn, pos[k:k + 1], vel[k:k + 1], om[k:k + 1])
        forces[k], torques[k] = eng.forces()[0], eng.torques()[0]
    rho = np.hypot(pos[:, 0], pos[:, 1])
    rim = (np.abs(forces[:, 2] + 1.0) > 0) & (rho < width / 2) & (np.hypot(width / 2 - rho, pos[:, 2]) < 0.5)
    assert rim.sum() > 30
    df = np.abs(theirs[:, 10:13] - forces).max(1) / np.abs(forces).max(1)
    dt = np.abs(theirs[:, 13:16] - torques).max()
    print(f"{contact} W={width} moving={moving}: {rim.sum()} rim contacts, max |dF|/|F| {df.max():.2e}, "
          f"max |dT| {dt:.2e}")
    assert df.max() <= 1e-13, pos[np.argmax(df)]
    assert dt <= 1e-12 * max(1.0, np.abs(torques).max())


def small_bed(path, n_xyz=(4, 3, 2)):
    """A few spheres on a loose lattice just above the floor of dem-quick's 10 x 6 box."""
    nx, ny, nz = n_xyz
    g = np.stack(np.meshgrid(np.arange(nx), np.arange(ny), np.arange(nz), indexing="ij"), -1).reshape(-1, 3)
    pos = (g - [(nx - 1) / 2, (ny - 1) / 2, 0]) * 1.1 + [0.05, 0.0, 0.6]
    scn = load_scenario("dem-quick")
    path.write_text(lammps.data_file(scn, lammps.BedState(pos, np.zeros_like(pos), np.zeros_like(pos), "lattice")))
    return path


def lammps_cli(*args):
    return main(["run", *args, "--engine", "lammps", "--quiet", "--no-figures"])


def test_without_a_start_state_the_deck_pours_first():
    deck = lammps_run.run_deck(load_scenario("dem-quick"))
    pour, opened, dump = deck.index("fix             pour closed pour 1000 1 "), deck.index("reset_timestep  0"), \
        deck.index("dump            silo")
    assert pour < deck.index("label           settled") < opened < dump < deck.index("run             0 post no")
    assert "region pour vol 0.2 200" in deck and "$(ke+c_rke/atoms) < 0.0001" in deck
    assert "set             group all mass" not in deck[:pour]  # LAMMPS refuses set in an empty box


def test_refuses_a_void_scenario_and_a_narrow_orifice(tmp_path, capsys):
    assert lammps_cli("void-quick", "--out", str(tmp_path / "a")) == 2
    assert "DEM scenarios only" in capsys.readouterr().err
    bed = small_bed(tmp_path / "bed.data")
    assert lammps_cli("dem-quick", "--set", f'particles.from="{bed}"', "--set", "orifice.width=0.8",
                      "--out", str(tmp_path / "b")) == 2
    assert "orifice.width" in capsys.readouterr().err and not (tmp_path / "b").exists()
    # siloflow runs a duration between snapshots to its end; the deck's dumps could not
    assert lammps_cli("dem-quick", "--set", f'particles.from="{bed}"', "--set", "run.duration=2.5",
                      "--set", "run.snapshot_interval=1", "--out", str(tmp_path / "c")) == 2
    assert "run.duration: 2.5 is not a whole number of run.snapshot_interval = 1.0: LAMMPS" in capsys.readouterr().err
    assert not (tmp_path / "c").exists()
    # fix pour's seed is a positive 32-bit integer (seed 0 poured seed 1's bed; 2^31 failed in LAMMPS)
    for seed in (0, 2**31):
        assert lammps_cli("dem-quick", "--set", f"seed={seed}", "--out", str(tmp_path / "d")) == 2
        assert f"seed: LAMMPS's fix pour, which pours the bed, takes a seed from 1 to 2^31 - 1 (got {seed})" \
            in capsys.readouterr().err
        assert not (tmp_path / "d").exists()


def test_np_and_launcher_need_the_lammps_engine(tmp_path, capsys):
    assert main(["run", "dem-quick", "--np", "2", "--out", str(tmp_path / "run"), "--quiet"]) == 2
    assert "only with --engine lammps" in capsys.readouterr().err and not (tmp_path / "run").exists()


def test_missing_lmp_says_what_to_install(tmp_path, capsys, monkeypatch):
    monkeypatch.setenv("SILOFLOW_LMP", str(tmp_path / "no-such-lmp"))
    bed = small_bed(tmp_path / "bed.data")
    assert lammps_cli("dem-quick", "--set", f'particles.from="{bed}"', "--out", str(tmp_path / "run")) == 2
    err = capsys.readouterr().err
    assert "apt-get install lammps" in err and "SILOFLOW_LMP" in err and not (tmp_path / "run").exists()


def test_a_lammps_error_exits_1_with_its_error_line(tmp_path, capsys, monkeypatch):
    fake = tmp_path / "lmp"
    fake.write_text("#!/bin/sh\necho 'LAMMPS (29 Sep 2021)'\necho 'ERROR: Lost atoms: original 24 current 23 "
                    "(src/thermo.cpp:481)'\nexit 1\n")
    fake.chmod(0o755)
    monkeypatch.setenv("SILOFLOW_LMP", str(fake))
    bed = small_bed(tmp_path / "bed.data")
    assert lammps_cli("dem-quick", "--set", f'particles.from="{bed}"', "--np", "1", "--launcher", "env",
                      "--out", str(tmp_path / "run")) == 1
    err = capsys.readouterr().err
    assert "LAMMPS exited with status 1" in err and "ERROR: Lost atoms" in err
    assert (tmp_path / "run" / "in.silo").exists()  # what it had stays, for a look


def test_deck_chunks_add_up_to_the_duration(tmp_path):
    bed = small_bed(tmp_path / "bed.data")
    for overrides, loop in [((), True), (("run.duration=0.03", "run.snapshot_interval=0.01"), True), (('orifice.shape="slit"', "orifice.width=3.0"), False),
                            (('orifice.shape="slit"', "orifice.width=3.0", "run.reinsert=true"), True)]:
        scn = load_scenario("dem-quick", ["run.duration=1.01", f'particles.from="{bed}"', *overrides])
        deck = lammps_run.run_deck(scn)
        steps = round(scn.run.duration / scn.dem.dt)
        runs = [int(line.split()[1]) for line in deck.splitlines() if line.startswith("run ")]
        if loop:
            chunks = int(next((line.split()[3] for line in deck.splitlines()
                               if line.startswith("variable        chunk")), 0))
            # run 0 (the closed floor's forces), the loop's run (chunks times), the rest
            assert runs[0] == 0 and sum(runs) + max(0, chunks - 1) * lammps_run.CHUNK == steps
            assert ("displace_atoms" in deck) == scn.run.reinsert != ("evaporate" in deck)
        else:
            assert runs == [0, steps] and "evaporate" in deck and "jump" not in deck


def test_thermo_rows_move_the_progress():
    stream = io.StringIO()
    bar = Progress(1.0, "t", unit="tau", stream=stream, every=0.0)
    thermo = lammps_run.ThermoProgress(bar, 1e-3, 100)
    for line in ["LAMMPS (29 Sep 2021)", "Step Atoms KinEng c_rke ", "       0      100   0.5   0.1",
                 "     500       97   0.4   0.1", "siloflow-reinsert 600 2", "WARNING: something",
                 "Loop time of 1.0 on 2 procs for 600 steps with 97 atoms", "     600       97   0.4   0.1"]:
        thermo.feed(line)
    assert thermo.shown == pytest.approx(0.6) and thermo.reinserted == 2 and thermo.atoms == 97
    assert "out=5" in stream.getvalue().splitlines()[-1]


@pytest.mark.parametrize("refreshed", [False, True])
def test_a_frame_shows_a_pending_reinsertion_done(refreshed, tmp_path):
    """A dump between a particle's crossing of z = -1 and the refresh that lifts it: the frame
    has it at reinsert_height + (z + 1), counted out once (also where the dump's step is the
    refresh's, whose siloflow-reinsert line counts the same particle)."""
    scn = load_scenario("dem-quick", ["run.duration=0.1", "run.snapshot_interval=0.1", "run.reinsert=true",
                                      "run.reinsert_height=17.0"])
    out = tmp_path / "run"
    (out / lammps_run.DUMP_DIR).mkdir(parents=True)
    start = np.array([[0.0, 0.0, 0.6], [2.0, 0.0, 0.6], [-2.0, 1.0, 0.6]])
    for step, z in [(0, 0.6), (500, -1.25)]:
        rows = "".join(f"{i + 1} 1 {x} {y} {z if i == 0 else zz} 0 0 -2.5 0.5\n" for i, (x, y, zz) in enumerate(start))
        (out / lammps_run.DUMP_DIR / f"dump.silo.{step}").write_text(
            f"ITEM: TIMESTEP\n{step}\nITEM: NUMBER OF ATOMS\n3\nITEM: BOX BOUNDS ff ff fm\n-5 5\n-3 3\n-2 17\n"
            "ITEM: ATOMS id type x y z vx vy vz radius\n" + rows)
    reinserted = (np.array([500]), np.array([1])) if refreshed else (np.array([], dtype=np.int64),) * 2
    summary = lammps_run.convert(scn, out, scn.to_toml(), np.arange(3), start, 1.0, ["lmp"], reinserted,
                                 [(0, 0.0), (500, 1.0)])
    traj = open_trajectory(out)
    assert traj[1].positions[0, 2] == pytest.approx(17.0 + (-1.25 + 1.0)) and traj[1].positions[1, 2] == 0.6
    assert list(traj.discharge()[1]) == [0, 1] and summary["discharged"] == 1


def deck_dump(path, step, positions):
    """A dump as the deck writes it: its box is dem-quick's 10 x 6 container with 1 d of margin,
    reaching 2 d below the floor (bridges/lammps.py, box_bounds)."""
    rows = "".join(f"{i + 1} 1 {x!r} {y!r} {z!r} 0 0 -1e-3 0.5\n" for i, (x, y, z) in enumerate(positions.tolist()))
    path.write_text(f"ITEM: TIMESTEP\n{step}\nITEM: NUMBER OF ATOMS\n{len(positions)}\n"
                    "ITEM: BOX BOUNDS ff ff fm\n-6 6\n-4 4\n-2 17.65\nITEM: ATOMS id type x y z vx vy vz radius\n" + rows)


def test_the_decks_dumps_analyse_with_the_containers_geometry(tmp_path):
    """convert writes a sidecar beside each dump: `siloflow analyze "DIR/dumps/dump.silo.*"` takes
    the container's floor, width and depth (not the deck's wider box) and the frames' times with
    no --timestep; LAMMPS's ids stay. Without the sidecars the box's bottom, 2.5 d under the bed,
    is not taken for the floor (a note says so) and no default profile lies below the bed."""
    from siloflow.analysis.suite import Options
    from siloflow.io.source import open_source
    from siloflow.io.trajectory import frame_times

    scn = load_scenario("dem-quick", ["run.duration=0.1", "run.snapshot_interval=0.1"])  # steps 0, 500
    out = tmp_path / "run"
    (out / lammps_run.DUMP_DIR).mkdir(parents=True)
    g = np.stack(np.meshgrid(np.arange(9), np.arange(5), np.arange(3), indexing="ij"), -1).reshape(-1, 3)
    start = (g - [4, 2, 0]) * 1.05 + [0.0, 0.0, 0.5]  # resting on the floor, inside the walls
    for step in (0, 500):
        deck_dump(out / lammps_run.DUMP_DIR / f"dump.silo.{step}", step, start - [0, 0, 1e-3 * step / 500])
    pattern = str(out / lammps_run.DUMP_DIR / "dump.silo.*")
    for _ in range(2):  # again over dumps with sidecars, as --resume converts
        lammps_run.convert(scn, out, scn.to_toml(), np.arange(len(start)), start, 1.0, ["lmp"],
                           (np.array([], dtype=np.int64),) * 2, [(0, 0.0), (500, 1.0)])
        assert [p.name for p in lammps_run.dump_paths(out)] == ["dump.silo.0", "dump.silo.500"]
    assert sorted(p.name for p in (out / lammps_run.DUMP_DIR).iterdir()) == [
        "dump.silo.0", "dump.silo.0.siloflow.json", "dump.silo.500", "dump.silo.500.siloflow.json"]
    src = open_source(pattern)  # no --timestep
    geo = src.geometry
    assert (geo.z_floor, geo.width, geo.depth, geo.x_centre, geo.y_centre) == (0.0, 10.0, 6.0, 0.0, 0.0)
    assert geo.fill_height == pytest.approx(2 * 1.05 + 1.0, abs=0.01) and src.notes == []
    np.testing.assert_array_equal(frame_times(src.trajectory), [0.0, 0.1])
    assert list(src.trajectory[0].ids[:3]) == [1, 2, 3]
    assert np.array_equal(src.trajectory[1].box, [[-5, 5], [-3, 3], [0, 16]])
    assert min(Options().resolved(geo, len(src.trajectory)).heights) > 0

    for side in (out / lammps_run.DUMP_DIR).glob("*.siloflow.json"):  # dumps of an older siloflow
        side.unlink()
    src = open_source(pattern, timestep=scn.dem.dt)
    assert src.geometry.z_floor == pytest.approx(0.0, abs=1e-9) and src.geometry.width == 12.0
    assert len(src.notes) == 1 and "no siloflow sidecar" in src.notes[0] and "z = -2" in src.notes[0]
    assert min(Options().resolved(src.geometry, len(src.trajectory)).heights) > 0


@needs_lmp
def test_launcher_replaces_mpirun(tmp_path):
    bed = small_bed(tmp_path / "bed.data")
    record = tmp_path / "launched"
    launcher = tmp_path / "launch.sh"
    launcher.write_text(f'#!/bin/sh\necho "$@" > {record}\nexec "$@"\n')
    launcher.chmod(0o755)
    out = tmp_path / "run"
    assert lammps_cli("dem-quick", "--set", f'particles.from="{bed}"', "--set", "run.duration=0.02",
                      "--set", "run.snapshot_interval=0.01", "--launcher", str(launcher), "--out", str(out)) == 0
    assert record.read_text().split()[:3] == [LMP, "-in", "in.silo"]
    traj = open_trajectory(out)
    assert len(traj) == 3 and traj[-1].step == 100 and traj[-1].positions.shape == (24, 3)
    summary = json.loads((out / "summary.json").read_text())
    assert summary["model_figures"]["engine"] == "lammps" and summary["frames"] == 3


@needs_lmp
def test_a_runs_dumps_analyse_like_its_trajectory(tmp_path):
    """The dumps LAMMPS wrote have the container's geometry and the run's times (their sidecars)."""
    from siloflow.io.source import open_source
    from siloflow.io.trajectory import frame_times

    bed = small_bed(tmp_path / "bed.data")
    out = tmp_path / "run"
    assert lammps_cli("dem-quick", "--set", f'particles.from="{bed}"', "--set", "run.duration=0.02",
                      "--set", "run.snapshot_interval=0.01", "--out", str(out)) == 0
    dumps, run = open_source(str(out / "dumps" / "dump.silo.*")), open_source(str(out))
    geo = dumps.geometry
    assert (geo.z_floor, geo.width, geo.depth) == (0.0, 10.0, 6.0) and dumps.notes == []
    assert (geo.x_centre, geo.y_centre) == (0.0, 0.0)  # (the fill height: the bed's top, not the scenario's)
    np.testing.assert_array_equal(frame_times(dumps.trajectory), frame_times(run.trajectory))
    np.testing.assert_array_equal(dumps.trajectory[-1].positions, run.trajectory[-1].positions)
    # as a run stopped before its end leaves them: the deck's sidecar, written first, gives the times
    for side in (out / "dumps").glob("dump.silo.*.siloflow.json"):
        side.unlink()
    stopped = open_source(str(out / "dumps" / "dump.silo.*"))
    np.testing.assert_allclose(frame_times(stopped.trajectory), frame_times(run.trajectory), rtol=1e-12)
    assert (stopped.geometry.width, stopped.geometry.depth) == (10.0, 6.0)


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


def _fake_dumps(tmp_path, scn, steps, times):
    """The dumps a deck writes (canonical LAMMPS text dumps), without LAMMPS: a few spheres over
    the floor of dem-quick's container."""
    from siloflow.io.lammps_dump import write_dump

    (tmp_path / lammps_run.DUMP_DIR).mkdir()
    pos = np.array([[0.0, 0.0, 0.6], [1.5, 0.0, 0.6], [-1.5, 1.0, 1.6]])
    box = np.array(scn.box)
    for step, t in zip(steps, times):
        write_dump([frame(step, t, pos, box, velocities=np.zeros_like(pos), radius=np.full(3, 0.5))],
                   tmp_path / lammps_run.DUMP_DIR / f"dump.silo.{step}")


def test_the_lammps_engines_sidecars_carry_units_geometry_and_discharge(tmp_path):
    scn = load_scenario("dem-quick", ["orifice.width=3.0", "run.reinsert=true"])
    steps, times, counts = [0, 2500, 5000], np.array([0.0, 0.5, 1.0]), [0, 4, 9]
    _fake_dumps(tmp_path, scn, steps, times)
    lammps_run.write_dump_sidecars(scn, tmp_path, steps, times, counts, fill_height=2.1)
    side = json.loads((tmp_path / "dumps" / "dump.silo.2500.siloflow.json").read_text())
    assert side["units"] == {"d_m": scn.units.d, "density_kg_m3": scn.units.density, "tau_s": scn.tau_seconds}
    assert side["discharge"] == {"steps": [2500], "times": [0.5], "values": [4]}
    assert side["geometry"]["orifice_width"] == 3.0 and side["geometry"]["orifice_shape"] == "circle"
    assert side["geometry"]["fill_height"] == 2.1 and side["steps"] == [2500]      # the bed's top
    # the fields a native run's export has (void-quick: the same keys in 2D)
    native = tmp_path / "void"
    assert main(["run", "void-quick", "--set", "run.duration=2", "--out", str(native), *QUIET]) == 0
    assert main(["export", str(native), "--format", "lammps", "--out", str(tmp_path / "v.lammpstrj")]) == 0
    exported = json.loads((tmp_path / "v.lammpstrj.siloflow.json").read_text())
    # (a void or spot run's start-up transient is not DEM's: a DEM run has none to record)
    assert set(exported) - {"constant_n", "transient"} <= set(side) and "transient" in exported
    assert set(exported["geometry"]) == set(side["geometry"])
    # and the dumps analyse with them: the recorded discharge (three frames of 3 spheres would
    # give none), the units, the orifice
    src = open_source(str(tmp_path / "dumps" / "dump.silo.*"))
    assert src.units.d_m == scn.units.d and src.geometry.orifice_width == 3.0
    np.testing.assert_array_equal(src.discharge_counts[1], counts)
    assert src.geometry.fill_height == 2.1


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
    assert fill["pour_and_settle_steps"] > 1000  # (not 100: the first check after the batch)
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
    meanwhile: the box leaves them the same room (a lost atom stops a run)."""
    big = load_scenario("dem-quick", ["orifice.width=3.0", "dem.dt=2e-3"])
    fall = np.sqrt(2 * 18.0) * 0.4 + 0.5 * 0.4 ** 2          # from z = 17 to -1, then 0.4 tau on
    assert lammps_run.refresh_bottom(big, 17.0) < lammps.Z_REMOVE - fall
    assert lammps_run.refresh_bottom(load_scenario("dem-quick", ["orifice.width=0"]), 17.0) is None


# ---------------------------------------------------------------- end to end (slow)

@pytest.fixture(scope="module")
def poured_bed(tmp_path_factory):
    """dem-quick's 1,000 spheres poured and settled by siloflow, orifice closed (frame 0 is the bed)."""
    out = tmp_path_factory.mktemp("bed") / "bed"
    assert main(["run", "dem-quick", "--set", "orifice.width=0", "--set", "run.duration=0.5", "--set",
                 "run.snapshot_interval=0.5", "--out", str(out), "--quiet", "--no-figures"]) == 0
    return out


def both_engines(bed, folder, sets, np_=2):
    runs = {}
    for engine in ("siloflow", "lammps"):
        out = folder / engine
        args = ["run", "dem-quick", "--set", f'particles.from="{bed}"', *[a for s in sets for a in ("--set", s)],
                "--engine", engine, "--out", str(out), "--quiet", "--no-figures"]
        assert main(args + (["--np", str(np_)] if engine == "lammps" else [])) == 0
        runs[engine] = out
    return open_trajectory(runs["siloflow"]), open_trajectory(runs["lammps"]), runs


def same_discharge(ours, theirs):
    """Final discharge counts equal within statistical error: the difference of two independent
    counts has variance n1 + n2 at most (granular discharge is sub-Poissonian); three sigma."""
    n1, n2 = int(ours.discharge()[1][-1]), int(theirs.discharge()[1][-1])
    print(f"discharged: siloflow {n1}, LAMMPS {n2}")
    assert n1 > 10 and n2 > 10
    assert abs(n1 - n2) <= 3 * np.sqrt(n1 + n2)


def same_early_frames(ours, theirs, frames, tol):
    """Same frames (steps, times, ids, who is gone) and positions to ``tol`` over ``frames``:
    the decks reproduce siloflow's forces, the dumps carry 12 digits, chaos grows it slowly."""
    assert len(ours) == len(theirs)
    np.testing.assert_array_equal(ours.times, theirs.times)
    for k in range(frames):
        a, b = ours[k], theirs[k]
        assert a.step == b.step and np.array_equal(a.ids, b.ids) and np.array_equal(a.present, b.present)
        assert np.nanmax(np.abs(a.positions - b.positions)) < tol, k


@needs_lmp
@pytest.mark.slow
def test_slit_run_in_lammps_is_siloflows_run(poured_bed, tmp_path):
    # (a 5 d slit: through 3 d the bed hardly moved in the analysis window, 0.01 d, too little
    # for the comparison's calibration to measure a b_p)
    ours, theirs, runs = both_engines(poured_bed, tmp_path, ['orifice.shape="slit"', "orifice.width=5.0",
                                                              "run.duration=3.0", "run.snapshot_interval=0.25"])
    same_early_frames(ours, theirs, 3, 1e-8)  # 2,500 steps: measured 5e-11, the dumps' %.12g
    same_discharge(ours, theirs)
    # the contract of our runs: analyze takes the directory unchanged
    assert main(["analyze", str(runs["lammps"]), "--no-figures", "--quiet"]) == 0
    result = json.loads((runs["lammps"] / "analysis.json").read_text())
    assert "discharge" in json.dumps(result)
    summary = json.loads((runs["lammps"] / "summary.json").read_text())
    assert summary["discharged"] == int(theirs.discharge()[1][-1]) and summary["particles"] == 1000
    log = (runs["lammps"] / "log.txt").read_text().splitlines()
    assert len([ln for ln in log if not ln.startswith("#")]) == len(theirs)
    assert main(["compare", "dem-quick", "--dem", str(runs["lammps"]), "--out", str(tmp_path / "cmp"),
                 "--quiet"]) == 0
    assert (tmp_path / "cmp" / "report.md").exists()


@needs_lmp
@pytest.mark.slow
def test_circle_run_in_lammps_discharges_as_siloflow(poured_bed, tmp_path):
    ours, theirs, _ = both_engines(poured_bed, tmp_path, ["orifice.width=5.0", "run.duration=3.0",
                                                         "run.snapshot_interval=0.25"])
    same_early_frames(ours, theirs, 2, 1e-6)
    same_discharge(ours, theirs)


@needs_lmp
@pytest.mark.slow
def test_reinsertion_in_lammps_matches_siloflow(poured_bed, tmp_path):
    ours, theirs, _ = both_engines(poured_bed, tmp_path, ["orifice.width=5.0", "run.reinsert=true",
                                                         "run.reinsert_height=18.0", "run.duration=3.0",
                                                         "run.snapshot_interval=0.25"], np_=1)
    # reinserted particles fall freely before and after the move, so moving them up to 20 steps
    # late changes nothing (width 4, every 200 steps: 1.5e-9 d after 3 tau, 16 reinserted), and
    # a frame between shows them moved (lammps_run.convert); here the runs part at
    # t = 1.25 when the first particle slides from the plate over the rim (5e-4 d): LAMMPS's rim
    # fix starts a fresh tangential history, siloflow's floor keeps it (reassigning the groups
    # every 20 steps instead of 200 parts them the same way)
    same_early_frames(ours, theirs, 5, 1e-6)
    same_discharge(ours, theirs)
    last = theirs[-1]
    assert last.present.all() and np.nanmax(last.positions[:, 2]) < 18.0 + 1.0  # nobody shot out of the bed


@needs_lmp
@pytest.mark.slow
def test_pour_in_lammps_then_drain(tmp_path):
    """Without particles.from LAMMPS pours (fix pour), settles to dem.settle_ke and opens."""
    out = tmp_path / "run"
    assert lammps_cli("dem-quick", "--set", "particles.count=150", "--set", "run.duration=1.0", "--np", "1",
                      "--out", str(out)) == 0
    traj = open_trajectory(out)
    bed = traj[0].positions
    assert bed.shape == (150, 3) and np.all(bed[:, 2] > 0.4) and np.all(np.abs(bed[:, 0]) < 5.0)
    fill = json.loads((out / "summary.json").read_text())["model_figures"]["fill"]
    assert fill["source"] == "LAMMPS fix pour" and fill["kinetic_energy_per_particle"] < 1e-4
    assert traj[0].step == 0 and traj[-1].time == 1.0


# ---------------------------------------------------------------- --resume from restart files

def stopping_launcher(path, step):
    """A --launcher that makes the deck quit (status 1) at the first run boundary from ``step`` on,
    after the restart file written there, before starting LAMMPS: an interrupted run, stopped at a
    known step."""
    path.write_text("#!/bin/sh\n"
                    f"sed -i '/^if  *\"\\$(step) > 0 .*write_restart/a if \"$(step) >= {step}\" then \"quit 1\"' "
                    'in.silo\nexec "$@"\n')
    path.chmod(0o755)
    return path


#: A bed LAMMPS pours (fix pour) in a few seconds: 300 spheres from a low pour region.
POURED = ("particles.count=300", "dem.pour_low=3.0", "dem.pour_high=9.0")
REINSERT = ("orifice.width=3.0", "run.reinsert=true", "run.reinsert_height=17.0")


@needs_lmp
@pytest.mark.parametrize("poured,orifice", [(False, ('orifice.shape="slit"', "orifice.width=3.0")),
                                            (False, REINSERT), (True, REINSERT)])
def test_resume_from_a_restart_file_gives_the_uninterrupted_run(poured, orifice, tmp_path, capsys):
    start = POURED if poured else (f'particles.from="{small_bed(tmp_path / "bed.data", (6, 4, 3))}"',)
    sets = [a for s in (*start, "run.duration=2.0", "run.snapshot_interval=0.1",
                        "run.checkpoint_every=2", *orifice) for a in ("--set", s)]
    assert lammps_cli("dem-quick", *sets, "--out", str(tmp_path / "whole")) == 0
    cut = tmp_path / "cut"
    # stopped at step 3000 after its restart file: restarts every 1000 steps; 2000's is the newest
    # with a dump after it once 3000's dump is cut short
    assert lammps_cli("dem-quick", *sets, "--launcher", str(stopping_launcher(tmp_path / "stop.sh", 3000)),
                      "--out", str(cut)) == 1
    assert "--resume" in capsys.readouterr().err
    # the newest two are kept (1000's deleted): all --resume can need
    assert sorted(p.name for p in (cut / "restarts").iterdir()) == ["restart.2000", "restart.3000"]
    assert len(list((cut / "dumps").glob("dump.silo.*"))) == 7  # steps 0, 500, ..., 3000 (and the sidecar)
    assert (cut / "dumps" / "siloflow-dump.silo.json").exists()
    (cut / "dumps" / "dump.silo.3000").write_text("half a dump\n")  # as a kill mid-write leaves it
    (cut / "analysis.json").write_text("{}\n")   # an analysis of the run so far: removed, and said
    assert lammps_cli("dem-quick", *sets, "--out", str(cut), "--resume") == 0
    assert not (cut / "analysis.json").exists() and "removed its analysis" in capsys.readouterr().err
    assert "read_restart    restarts/restart.2000" in (cut / "in.resume").read_text()
    whole, resumed = open_trajectory(tmp_path / "whole"), open_trajectory(cut)
    assert len(whole) == len(resumed) == 21
    for a, b in zip(whole, resumed):  # binary restarts: the same dumps, digit for digit ...
        assert a.step == b.step and np.array_equal(a.present, b.present)
        # ... but for a bed poured by LAMMPS, where one force component parts by one ulp (1e-16)
        # 5,600 steps after the restart (from the same bed as a data file the resumption is exact;
        # the state the pour leaves that a restart file does not hold was not found) and chaos
        # grows it to 1e-12 d at step 10,000: the first dump after the restart exact, then 1e-9
        tol = 0.0 if not poured or a.step <= 2500 else 1e-9
        np.testing.assert_allclose(a.positions, b.positions, rtol=0, atol=tol)
        np.testing.assert_allclose(a.velocities, b.velocities, rtol=0, atol=tol)
    np.testing.assert_array_equal(whole.discharge()[1], resumed.discharge()[1])
    assert whole.discharge()[1][-1] > 0
    summary = json.loads((cut / "summary.json").read_text())
    whole_summary = json.loads((tmp_path / "whole" / "summary.json").read_text())
    assert summary["model_figures"]["resumed_from_step"] == 2000
    assert summary["discharged"] == whole_summary["discharged"]
    if poured:  # the pour's facts survive the resumption; its wall time was the cut run's
        fill, whole_fill = summary["model_figures"]["fill"], whole_summary["model_figures"]["fill"]
        assert fill["source"] == "LAMMPS fix pour" and summary["particles"] == 300
        assert {k: v for k, v in whole_fill.items() if k != "pour_wall_s"} == fill


@needs_lmp
def test_resume_refuses_another_scenario_and_a_run_without_restart_files(tmp_path, capsys):
    bed = small_bed(tmp_path / "bed.data")
    sets = ["--set", f'particles.from="{bed}"', "--set", "run.duration=0.2", "--set", "run.snapshot_interval=0.1"]
    out = tmp_path / "run"
    assert lammps_cli("dem-quick", *sets, "--launcher", str(stopping_launcher(tmp_path / "stop.sh", 50)),
                      "--out", str(out)) == 1
    capsys.readouterr()
    assert lammps_cli("dem-quick", *sets, "--out", str(out), "--resume") == 2
    err = capsys.readouterr().err
    assert "no complete LAMMPS restart file" in err and "restarts" in err
    assert lammps_cli("dem-quick", *sets, "--set", "run.duration=0.3", "--out", str(out), "--resume") == 2
    assert "run.duration" in capsys.readouterr().err
    assert lammps_cli("dem-quick", *sets, "--out", str(tmp_path / "nothing"), "--resume") == 2
    assert "not a run directory of --engine lammps" in capsys.readouterr().err


def test_a_lammps_run_keeps_its_newest_two_restart_files(tmp_path):
    (tmp_path / lammps_run.RESTART_DIR).mkdir()
    for step in (100, 2000, 300, 40000):
        (tmp_path / lammps_run.RESTART_DIR / f"restart.{step}").write_bytes(b"x")
    (tmp_path / lammps_run.RESTART_DIR / "restart.notes").write_text("kept: not a step")
    lammps_run.prune_restarts(tmp_path)
    assert sorted(os.listdir(tmp_path / lammps_run.RESTART_DIR)) == ["restart.2000", "restart.40000", "restart.notes"]


@needs_lmp
def test_a_bed_lammps_pours_drains_without_reinsertion(tmp_path):
    """fix evaporate schedules its first step when it is defined: defined before the pour, whose
    reset_timestep 0 ends it, it never fired, and the drained spheres left the box (lost atoms)."""
    out = tmp_path / "run"
    assert lammps_cli("dem-quick", *[a for s in POURED for a in ("--set", s)], "--set", 'orifice.shape="slit"',
                      "--set", "orifice.width=3.0", "--set", "run.duration=2.0", "--np", "1", "--out", str(out)) == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["discharged"] >= 5, summary["discharged"]  # 9 when measured
    last = open_trajectory(out)[-1].positions
    assert np.isfinite(last[:, 0]).sum() == 300 - summary["discharged"]


@pytest.mark.parametrize("launcher, words", [('mpirun "-np', "not a command line (No closing quotation)"),
                                             ("", "--launcher: empty")])
def test_a_launcher_that_is_no_command_line_is_an_input_error(launcher, words):
    with pytest.raises(InputError, match=re.escape(words)):
        lammps_run.launch_command("lmp", 1, launcher)


def test_a_start_state_outside_the_container_is_refused_as_by_siloflows_engine(tmp_path, capsys):
    """--engine lammps checks particles.from as siloflow's engine does (it ran a bed wider than
    the walls), and a launcher that writes no dump is a failed run that says so."""
    bed = tmp_path / "wide.data"
    scn = load_scenario("dem-quick", ["orifice.width=0"])
    pos = np.array([[x, 0.0, 0.5] for x in (-7.9, 0.0, 3.0)])
    bed.write_text(lammps.data_file(scn, lammps.BedState(pos, np.zeros_like(pos), np.zeros_like(pos), "wide")))
    out = tmp_path / "run"
    assert lammps_cli("dem-quick", "--set", f'particles.from="{bed}"', "--out", str(out)) == 2
    assert "atom 1 at x = -7.9 is outside the walls" in capsys.readouterr().err and not out.exists()


def test_a_launcher_that_writes_no_dump_is_a_failed_run(tmp_path, capsys, monkeypatch):
    bed = small_bed(tmp_path / "bed.data")
    monkeypatch.setenv("SILOFLOW_LMP", "/bin/true")
    out = tmp_path / "run"
    assert lammps_cli("dem-quick", "--set", f'particles.from="{bed}"', "--set", "run.duration=0.01",
                      "--set", "run.snapshot_interval=0.01", "--np", "1", "--out", str(out)) == 1
    assert "ended without writing a dump" in capsys.readouterr().err


def _old_run(out):
    """A finished run's folder to be replaced (--force deletes only a folder with scenario.toml)."""
    out.mkdir()
    (out / "scenario.toml").write_text("# an older run\n")
    (out / "summary.json").write_text("{}\n")


def _force_with_a_fake_lmp(tmp_path, monkeypatch, script: str) -> tuple:
    """``run --engine lammps --force`` over an older run, LAMMPS being the shell ``script``:
    (exit status, the run folder)."""
    fake = tmp_path / "lmp"
    fake.write_text("#!/bin/sh\n" + script)
    fake.chmod(0o755)
    monkeypatch.setenv("SILOFLOW_LMP", str(fake))
    bed, out = small_bed(tmp_path / "bed.data"), tmp_path / "run"
    _old_run(out)
    return lammps_cli("dem-quick", "--set", f'particles.from="{bed}"', "--np", "1", "--launcher", "env",
                      "--out", str(out), "--force"), out


def test_force_over_an_old_run_keeps_it_when_lammps_fails_before_its_first_dump(tmp_path, capsys, monkeypatch):
    status, out = _force_with_a_fake_lmp(tmp_path, monkeypatch, "echo 'ERROR: Unknown command (src/input.cpp:1)'\n"
                                                                "exit 1\n")
    assert status == 1
    err = capsys.readouterr().err
    assert "ERROR: Unknown command" in err and f"the previous run in {out} is kept" in err
    assert (out / "scenario.toml").read_text() == "# an older run\n" and (out / "summary.json").exists()
    assert (tmp_path / ".run.new" / "in.silo").exists()   # the failed deck, named in the message, for a look
    assert str(tmp_path / ".run.new") in err


@needs_lmp
def test_force_replaces_an_old_run_once_lammps_has_run(tmp_path):
    bed, out = small_bed(tmp_path / "bed.data"), tmp_path / "run"
    _old_run(out)
    assert lammps_cli("dem-quick", "--set", f'particles.from="{bed}"', "--set", "run.duration=0.02",
                      "--set", "run.snapshot_interval=0.01", "--np", "1", "--out", str(out), "--force") == 0
    assert "older run" not in (out / "scenario.toml").read_text() and (out / "dumps" / "dump.silo.0").exists()
    assert json.loads((out / "summary.json").read_text())["model_figures"]["engine"] == "lammps"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["bed.data", "run"]


def test_force_keeps_the_dumps_of_a_lammps_run_whose_conversion_fails(tmp_path, capsys, monkeypatch):
    """LAMMPS wrote dumps, then reading them failed (here a garbled dump): the new run's files
    take the older run's place, to look at or --resume, and the message names them there (the
    staging folder was deleted with them, hours of LAMMPS)."""
    status, out = _force_with_a_fake_lmp(tmp_path, monkeypatch, "echo 'not a dump' > dumps/dump.silo.0\nexit 0\n")
    assert status == 2
    err = capsys.readouterr().err
    assert f"{out / 'dumps' / 'dump.silo.0'}" in err and ".run.new" not in err and "Traceback" not in err, err
    assert (out / "dumps" / "dump.silo.0").read_text() == "not a dump\n" and (out / "in.silo").exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["bed.data", "lmp", "run"]
