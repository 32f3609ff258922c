"""LAMMPS parity (issue 3 section 5): the exported deck computes the same forces as siloflow's DEM.

The same small dense packing (288 spheres on a slightly compressed cubic lattice, every sphere
overlapping its neighbours, the outer layers overlapping the four side walls and the floor,
random velocities and spins, gravity, friction) runs in both codes, Hertz (each wall pair with
its own friction: x walls 0.3, y walls 0.7, floor 0.2) and Hooke (0.5 for all):

* forces and torques at step 0 (LAMMPS: a dump at the setup of the run) agree to round-off:
  measured max |dF| / max |F| = 2.6e-16 (Hertz), 2.0e-16 (Hooke); the test allows 1e-12. A
  wrong mapping factor (say sqrt(2) missing on the walls) is an O(1) relative error.
* positions, velocities and spins after 400 steps agree to 1e-11 d, 1e-9 d/tau, 1e-9 /tau.
  The only difference between the codes is the order in which contact forces are summed, so the
  trajectories differ by round-off that grows exponentially (chaos): measured max |dx| over all
  particles for Hertz 9e-16 (400 steps), 4e-15 (1000), 1.8e-13 (5000), 7.8e-12 (10,000),
  1.6e-8 (20,000): an e-folding time of about 1200 steps (0.12 tau), the same growth as between
  two siloflow runs whose positions differ by one ulp (1.6e-8 at 20,000 steps too). Hooke
  (gamma_t = 0) grows faster, e-folding about 400 steps: 5e-15 (400), 4e-14 (1000), 1.6e-9
  (5000), saturating at O(0.1 d) after about 1.2 tau. At 400 steps the growth factor is at most
  e, so the measured differences (Hertz 9e-16 / 1.3e-13 / 1.2e-13, Hooke 5e-15 / 1.3e-12 /
  2.4e-12 for x / v / omega) sit two to three orders below the tolerances, which leave room for
  other compilers and CPUs, and five or more orders below any real discrepancy (one step of an
  O(1) force error changes v by 1e-4).
"""

import subprocess

import numpy as np
import pytest

from siloflow import _engine
from siloflow.bridges import lammps
from siloflow.cli import main
from siloflow.io.lammps_dump import LammpsDump
from siloflow.scenario import load_scenario

LMP = lammps.find_lmp()
needs_lmp = pytest.mark.skipif(LMP is None, reason="the LAMMPS binary (lmp, lmp_serial, ...) is not installed; "
                               "apt-get install --no-install-recommends lammps")

A = 0.995  # lattice spacing: 0.5 % overlap between neighbours
N_XYZ = (6, 6, 8)
WIDTH = (N_XYZ[0] - 1) * A + 0.995  # the outer centres sit 0.4975 from the walls
STEPS, EVERY = 400, 50
WALL_MUS = ("dem.mu_wall_x=0.3", "dem.mu_wall_y=0.7", "dem.mu_floor=0.2")
COLUMNS = ("id", "x", "y", "z", "vx", "vy", "vz", "omegax", "omegay", "omegaz", "fx", "fy", "fz", "tqx", "tqy", "tqz")


def packing(seed=3):
    nx, ny, nz = N_XYZ
    g = np.stack(np.meshgrid(np.arange(nx), np.arange(ny), np.arange(nz), indexing="ij"), -1).reshape(-1, 3)
    rng = np.random.default_rng(seed)
    pos = (g - [(nx - 1) / 2, (ny - 1) / 2, 0]) * A + [0, 0, 0.497] + rng.uniform(-0.002, 0.002, g.shape)
    return pos, rng.normal(0, 0.3, pos.shape), rng.normal(0, 0.5, pos.shape)


def scenario(contact, overrides=()):
    return load_scenario("dem-quick", [f"container.width={WIDTH!r}", f"container.depth={WIDTH!r}",
                                       "container.fill_height=10.0", "orifice.width=0.0", f'dem.contact="{contact}"',
                                       "dem.dt=1e-4", *overrides])


def parity_scenario(contact, overrides=()):
    """The parity runs' scenario: Hertz with each wall its own friction, Hooke with one for all."""
    return scenario(contact, [*(WALL_MUS if contact == "hertz" else ()), *overrides])


def read_dump(path):
    """{step: rows sorted by id} of a single-file custom dump."""
    frames = {}
    for block in path.read_text().split("ITEM: TIMESTEP\n")[1:]:
        lines = block.splitlines()
        n = int(lines[2])
        table = np.array([[float(v) for v in row.split()] for row in lines[8:8 + n]])
        frames[int(lines[0])] = table[np.argsort(table[:, 0])]
    return frames


def run_lammps(scn, state, folder):
    (folder / "data.silo").write_text(lammps.data_file(scn, state))
    (folder / "in.silo").write_text(lammps.input_deck(scn, steps=STEPS, dump_every=EVERY, dump_file="dump.parity",
                                                      dump_columns=COLUMNS, float_format="%.17g"))
    done = subprocess.run([LMP, "-in", "in.silo", "-log", "log.lammps", "-screen", "none"], cwd=folder,
                          capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, (folder / "log.lammps").read_text()[-3000:]
    return read_dump(folder / "dump.parity")


def siloflow_engine(scn, pos, vel, om):
    d = scn.dem
    eng = _engine.DemEngine(width=WIDTH, depth=WIDTH, orifice_width=0.0, orifice_shape="slit", contact=d.contact,
                            kn=d.kn, kt=d.kt, gamma_n=d.gamma_n, gamma_t=d.gamma_t, mu=d.mu,
                            mu_walls=d.mu_walls, dt=d.dt, gravity=d.gravity, skin=d.skin, max_overlap=d.max_overlap,
                            reinsert_height=None, threads=1, seed=1)
    eng.add_particles(pos, velocities=vel, omegas=om)
    eng.setup()
    return eng


@pytest.fixture(scope="module", params=["hertz", "hooke"])
def both(request, tmp_path_factory):
    if LMP is None:
        pytest.skip("the LAMMPS binary (lmp, lmp_serial, ...) is not installed")
    contact = request.param
    # Hertz with each wall its own friction (the outer layers slide on them within the 400
    # steps, so a friction on the wrong wall is an O(1) force error); Hooke with one for all
    scn = parity_scenario(contact)
    pos, vel, om = packing()
    frames = run_lammps(scn, lammps.BedState(pos, vel, om, "parity packing"), tmp_path_factory.mktemp(contact))
    return contact, siloflow_engine(scn, pos, vel, om), frames, pos


@needs_lmp
def test_packing_loads_every_kind_of_contact(both):
    _, eng, _, pos = both
    half = WIDTH / 2
    assert eng.contacts > 600  # pairs in contact (of 732 lattice bonds)
    assert np.sum(half - np.abs(pos[:, 0]) < 0.5) > 50 and np.sum(half - np.abs(pos[:, 1]) < 0.5) > 50
    assert np.sum(pos[:, 2] < 0.5) > 10  # floor contacts


@needs_lmp
def test_forces_and_torques_at_step_0_agree_to_round_off(both):
    contact, eng, frames, _ = both
    f0 = frames[0]
    for name, ours, theirs in (("force", eng.forces(), f0[:, 10:13]), ("torque", eng.torques(), f0[:, 13:16])):
        # (Hooke torques are all zero at step 0: gamma_t = 0 and no tangential history yet)
        scale, err = np.abs(theirs).max(), np.abs(ours - theirs).max()
        print(f"{contact} {name}: max |d| {err:.2e}, max |value| {scale:.4g}")
        assert err <= 1e-12 * scale, f"{contact} {name}s differ from LAMMPS by {err:.3g} (largest {scale:.3g})"
    # the state LAMMPS read is the one siloflow started from, to the last digit
    assert np.array_equal(f0[:, 1:4], eng.positions()) and np.array_equal(f0[:, 4:7], eng.velocities())


@needs_lmp
def test_trajectories_agree_after_400_steps(both):
    contact, eng, frames, _ = both
    done, worst = 0, None
    for step in sorted(frames):
        eng.run(step - done)
        done = step
        fr = frames[step]
        worst = (np.abs(eng.positions() - fr[:, 1:4]).max(), np.abs(eng.velocities() - fr[:, 4:7]).max(),
                 np.abs(eng.omegas() - fr[:, 7:10]).max())
        print(f"{contact} step {step}: max |dx| {worst[0]:.2e}, |dv| {worst[1]:.2e}, |domega| {worst[2]:.2e}")
    assert done == STEPS
    assert worst[0] < 1e-11 and worst[1] < 1e-9 and worst[2] < 1e-9, worst


def test_export_refuses_a_circular_orifice_and_writes_nothing(tmp_path, capsys):
    out = tmp_path / "deck"
    assert main(["lammps", "export", "dem-quick", "--out", str(out)]) == 2  # dem-quick: circle of width 4
    assert "orifice.shape" in capsys.readouterr().err and not out.exists()
    assert main(["lammps", "export", "void-quick", "--out", str(out)]) == 2
    assert "model" in capsys.readouterr().err and not out.exists()


def test_mapping_factors():
    _, _, (xw, yw, fw) = lammps.mapped_coefficients(scenario("hertz", WALL_MUS))
    assert (xw.mu, yw.mu, fw.mu) == (0.3, 0.7, 0.2) and xw.kn == yw.kn == fw.kn
    _, pair, (wall, *_) = lammps.mapped_coefficients(scenario("hertz"))
    assert (pair.kn, pair.kt, pair.gamma_n, pair.gamma_t) == (4e5, 2 * 2 / 7 * 2e5, 100.0, 100.0)
    assert wall.kn == pytest.approx(np.sqrt(2) * 2e5) and wall.gamma_t == pytest.approx(np.sqrt(2) * 50)
    assert pair.dampflag == wall.dampflag == 1
    _, pair, (wall, *_) = lammps.mapped_coefficients(scenario("hooke"))
    assert pair == wall and (pair.kn, pair.gamma_n, pair.gamma_t, pair.dampflag) == (2e5, 50.0, 0.0, 0)


@needs_lmp
def test_exported_deck_runs_and_its_dumps_read_back(tmp_path):
    pos, vel, om = packing()
    start = tmp_path / "start.data"
    start.write_text(lammps.data_file(scenario("hertz"), lammps.BedState(pos, vel, om, "test")))
    out = tmp_path / "deck"
    assert main(["lammps", "export", "dem-quick", "--out", str(out), "--set", "orifice.width=0",
                 "--set", f"container.width={WIDTH!r}", "--set", f"container.depth={WIDTH!r}",
                 "--set", "container.fill_height=10.0", "--set", f"particles.from={str(start)!r}",
                 "--set", "run.duration=0.1", "--set", "run.snapshot_interval=0.05"]) == 0
    done = subprocess.run([LMP, "-in", "in.silo", "-log", "log.lammps", "-screen", "none"], cwd=out,
                          capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, (out / "log.lammps").read_text()[-3000:]
    dumps = sorted(out.glob("dump.silo.*"), key=lambda p: int(p.suffix[1:]))
    assert [int(p.suffix[1:]) for p in dumps] == [0, 250, 500]  # dem-quick's dt = 2e-4
    traj = LammpsDump([str(p) for p in dumps], timestep=2e-4)
    first = traj[0]
    assert first.positions.shape == (len(pos), 3)
    assert np.allclose(first.positions, pos, rtol=0, atol=1e-11)  # %.12g in the canonical dump
    assert np.all(np.isfinite(traj[-1].positions))


def test_export_without_a_start_state_pours_a_bed_first(tmp_path):
    from siloflow.io.start_state import load_start_state

    out = tmp_path / "poured"
    assert main(["lammps", "export", "dem-quick", "--out", str(out), "--threads", "1", "--set", "orifice.width=0",
                 "--set", "particles.count=60", "--set", "container.fill_height=4.0"]) == 0
    state = load_start_state(str(out / "data.silo"), 3)
    assert len(state.positions) == 60 and state.velocities is not None
    assert np.all(np.abs(state.positions[:, 0]) < 5) and np.all(np.abs(state.positions[:, 1]) < 3)
    assert np.all(state.positions[:, 2] > 0) and np.all(state.positions[:, 2] < 6)  # settled, not in the air
    deck = (out / "in.silo").read_text()
    assert "read_data       data.silo" in deck and "gran/hertz/history 400000.0" in deck
    assert "zplane 0.0 NULL" in deck and "run             40000" in deck  # 8 tau at dt = 2e-4


def test_find_lmp_honours_siloflow_lmp(monkeypatch, tmp_path):
    monkeypatch.setenv("SILOFLOW_LMP", str(tmp_path / "no-such-lmp"))
    assert lammps.find_lmp() is None
    fake = tmp_path / "my_lmp"
    fake.write_text("#!/bin/sh\n")
    fake.chmod(0o755)
    monkeypatch.setenv("SILOFLOW_LMP", str(fake))
    assert lammps.find_lmp() == str(fake)


@needs_lmp
def test_a_spinning_start_state_read_through_particles_from_tracks_lammps(both, tmp_path):
    """particles.from reads the Velocities section's spins (wx wy wz): a run started from a
    LAMMPS state that rotates follows LAMMPS to round-off, as the engine fed directly does."""
    from siloflow.models import build_model

    contact, _, frames, _ = both
    pos, vel, om = packing()
    data = tmp_path / "spinning.data"
    data.write_text(lammps.data_file(parity_scenario(contact), lammps.BedState(pos, vel, om, "parity packing")))
    model = build_model(parity_scenario(contact, [f'particles.from="{data}"']).resolved(), threads=1)
    model.prepare()
    eng = model.engine
    np.testing.assert_array_equal(eng.omegas(), om)          # read, not dropped
    done = 0
    for step in sorted(frames)[:7]:                          # 300 steps
        eng.run(step - done)
        done = step
    fr = frames[done]
    assert np.abs(eng.positions() - fr[:, 1:4]).max() < 1e-11
    assert np.abs(eng.omegas() - fr[:, 7:10]).max() < 1e-9
