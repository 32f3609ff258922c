"""LAMMPS parity with an open slit orifice (python/siloflow/lammps.py, ``floor_commands``).

siloflow's floor is the plane z = 0 less the orifice; a particle over the hole meets the nearest
point of the rim (src/geometry.rs, ``Container::from_floor``). The export gives a slit as two
plates of zero thickness (``region block ... 0.0 0.0 side out`` + ``fix wall/gran/region``),
whose one contact per particle is with the plate's nearest point: straight down, or the edge.

* Single spheres (pairs excluded) on a grid over the plate, at the edges, over the slit, below
  the floor and against the side walls, with random velocities and spins, step-0 forces and
  torques: measured max |dF| / |F| per sphere 6.6e-16 (Hertz; the same ulp the closed floor and
  the side walls show: LAMMPS multiplies by sqrt(2), siloflow does not), Hooke bit for bit.
* A dense packing over a slit whose edges sit just inside the bottom layer (spheres slide off
  the plate onto the edge, with friction), plus spheres touching the edge from below and spheres
  falling through z = -1 (removed: ``fix evaporate`` every step): 400 steps agree as the closed
  floor does in test_lammps_parity.py (measured max |dx| 5e-16, |dv| 1.6e-13, |domega| 3e-13),
  and the same spheres are removed at the same steps.
* End to end, an exported slit deck (60 poured spheres) drained for 10,000 steps: the same 7
  spheres removed, positions equal to the dump's 12 digits (measured 6e-12).
* Refused (exit 2, nothing written): a circular orifice (no exact LAMMPS equivalent in this
  LAMMPS, see ``check_exportable``), a slit narrower than one diameter, reinsertion.
"""

import subprocess

import numpy as np
import pytest

from siloflow import _engine
from siloflow.bridges import lammps
from siloflow.cli import main
from siloflow.scenario import load_scenario
from test_lammps_parity import A, LMP, N_XYZ, WIDTH, needs_lmp, read_dump

COLUMNS = ("id", "x", "y", "z", "vx", "vy", "vz", "omegax", "omegay", "omegaz", "fx", "fy", "fz", "tqx", "tqy", "tqz")


def scenario(contact, slit_width, overrides=()):
    return load_scenario("dem-quick", [f"container.width={WIDTH!r}", f"container.depth={WIDTH!r}",
                                       "container.fill_height=10.0", 'orifice.shape="slit"',
                                       f"orifice.width={slit_width!r}", f'dem.contact="{contact}"', "dem.dt=1e-4",
                                       *overrides])


def engine(scn, pos, vel, om):
    d, o = scn.dem, scn.orifice
    eng = _engine.DemEngine(width=WIDTH, depth=WIDTH, orifice_width=o.width, orifice_shape=o.shape,
                            contact=d.contact, kn=d.kn, kt=d.kt, gamma_n=d.gamma_n, gamma_t=d.gamma_t, mu=d.mu,
                            mu_walls=d.mu_walls, dt=d.dt, gravity=d.gravity, skin=d.skin, max_overlap=d.max_overlap,
                            reinsert_height=None, threads=1, seed=1)
    eng.add_particles(pos, velocities=vel, omegas=om)
    eng.open_orifice()
    eng.setup()
    return eng


def run_lammps(scn, pos, vel, om, folder, steps, every, no_pairs=False):
    (folder / "data.silo").write_text(lammps.data_file(scn, lammps.BedState(pos, vel, om, "orifice test")))
    deck = lammps.input_deck(scn, steps=steps, dump_every=every, dump_file="dump.orifice", dump_columns=COLUMNS,
                             float_format="%.17g", open_first=True)
    if no_pairs:  # single spheres: no pair forces at all
        deck = deck.replace("pair_coeff      * *\n", "pair_coeff      * *\nneigh_modify    exclude type 1 1\n")
    (folder / "in.silo").write_text(deck)
    done = subprocess.run([LMP, "-in", "in.silo", "-log", "log.lammps", "-screen", "none"], cwd=folder,
                          capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, (folder / "log.lammps").read_text()[-3000:]
    return read_dump(folder / "dump.orifice")


def probe_positions(r):
    hw = WIDTH / 2
    xs = [-hw + 0.3, -r - 0.6, -r - 0.2, -r - 1e-9, -r, -r + 1e-9, -r + 0.1, -r + 0.4, 0.0, r - 0.3, r - 0.05, r,
          r + 0.05, r + 0.3, hw - 0.45, hw - 0.2]
    ys = [0.0, 1.1, hw - 0.3]
    zs = [-0.6, -0.3, -0.05, -1e-9, 1e-9, 0.05, 0.2, 0.35, 0.45, 0.499]
    return np.array([(x, y, z) for x in xs for y in ys for z in zs])


@needs_lmp
@pytest.mark.parametrize("contact,slit_width", [("hertz", 2.0), ("hertz", 1.0), ("hooke", 2.9)])
def test_single_spheres_at_the_rim_feel_the_same_force(contact, slit_width, tmp_path):
    scn = scenario(contact, slit_width)
    pos = probe_positions(slit_width / 2)
    rng = np.random.default_rng(5)
    vel, om = rng.normal(0, 0.3, pos.shape), rng.normal(0, 0.5, pos.shape)
    theirs = run_lammps(scn, pos, vel, om, tmp_path, 0, 1, no_pairs=True)[0]
    forces, torques = np.empty_like(pos), np.empty_like(pos)
    for k in range(len(pos)):  # one engine per sphere: siloflow has no pair exclusion
        eng = engine(scn, pos[k:k + 1], vel[k:k + 1], om[k:k + 1])
        forces[k], torques[k] = eng.forces()[0], eng.torques()[0]
    floor = np.abs(forces[:, 2] + 1.0) > 0  # something besides gravity pushes it vertically
    rim = floor & (np.abs(np.abs(pos[:, 0]) - slit_width / 2) < 0.5) & (np.abs(pos[:, 0]) < slit_width / 2)
    assert floor.sum() > 200 and rim.sum() > 40  # the grid reaches the plates, the edges, the walls
    df = np.abs(theirs[:, 10:13] - forces).max(1) / np.abs(forces).max(1)
    dt = np.abs(theirs[:, 13:16] - torques).max()
    print(f"{contact} W={slit_width}: max |dF|/|F| per sphere {df.max():.2e}, max |dT| {dt:.2e}")
    assert df.max() <= 1e-14, pos[np.argmax(df)]
    assert dt <= 1e-12 * np.abs(torques).max()
    if contact == "hooke":  # no sqrt(2) in the mapping: the same operations, the same bits
        assert np.array_equal(theirs[:, 10:13], forces)


def draining_packing(seed=7):
    """test_lammps_parity's packing, plus spheres touching the edges from below and spheres
    about to fall through z = -1."""
    nx, ny, nz = N_XYZ
    g = np.stack(np.meshgrid(np.arange(nx), np.arange(ny), np.arange(nz), indexing="ij"), -1).reshape(-1, 3)
    rng = np.random.default_rng(seed)
    pos = (g - [(nx - 1) / 2, (ny - 1) / 2, 0]) * A + [0, 0, 0.497] + rng.uniform(-0.002, 0.002, g.shape)
    vel, om = rng.normal(0, 0.3, pos.shape), rng.normal(0, 0.5, pos.shape)
    extra = np.array([(s * 1.3, y, -0.45) for s in (-1, 1) for y in (-1.0, 1.0)]
                     + [(s * 0.5, y, -0.9) for s in (-1, 1) for y in (-2.0, 0.0, 2.0)])
    xvel = np.zeros_like(extra)
    xvel[:, 0], xvel[:, 2] = rng.normal(0, 0.3, len(extra)), -rng.uniform(2.0, 5.0, len(extra))
    return np.vstack([pos, extra]), np.vstack([vel, xvel]), np.vstack([om, rng.normal(0, 0.5, extra.shape)])


SLIT = 2.985  # edges at x = +-1.4925, among the bottom spheres of the outer-but-one lattice columns


@needs_lmp
@pytest.mark.parametrize("contact", ["hertz", "hooke"])
def test_draining_through_a_slit_agrees_for_400_steps(contact, tmp_path):
    scn = scenario(contact, SLIT)
    pos, vel, om = draining_packing()
    steps, every = 400, 50
    frames = run_lammps(scn, pos, vel, om, tmp_path, steps, every)
    eng = engine(scn, pos, vel, om)
    f0 = frames[0]
    scale, err = np.abs(f0[:, 10:13]).max(), np.abs(eng.forces() - f0[:, 10:13]).max()
    assert err <= 1e-12 * scale, (err, scale)
    done, sides = 0, []
    for step in sorted(frames):
        eng.run(step - done)
        done = step
        fr = frames[step]
        p = eng.positions()
        inside = np.flatnonzero(~np.isnan(p[:, 0]))
        assert np.array_equal(fr[:, 0].astype(int) - 1, inside), f"step {step}: other spheres removed"
        sides.append(np.abs(p[:, 0]) < SLIT / 2)  # over the slit (NaN rows: False)
        worst = (np.abs(p[inside] - fr[:, 1:4]).max(), np.abs(eng.velocities()[inside] - fr[:, 4:7]).max(),
                 np.abs(eng.omegas()[inside] - fr[:, 7:10]).max())
        print(f"{contact} step {step}: {len(inside)} spheres, max |dx| {worst[0]:.2e}, |dv| {worst[1]:.2e}, "
              f"|domega| {worst[2]:.2e}")
        assert worst[0] < 1e-11 and worst[1] < 1e-9 and worst[2] < 1e-9, worst
    assert done == steps
    # bottom spheres whose floor contact went from a plate to its edge or back (history carried over)
    sides = np.array(sides)
    slid = (sides.min(0) != sides.max(0)) & (pos[:, 2] < 0.6) & (np.abs(pos[:, 0]) > 1.0)
    print(f"{contact}: {int(slid.sum())} bottom spheres crossed an edge, {eng.discharged} removed")
    assert slid.sum() >= 3
    assert eng.discharged >= 4 and len(frames[steps]) == len(pos) - eng.discharged  # some left through z = -1


@pytest.mark.parametrize("setting,key", [
    (['orifice.shape="circle"', "orifice.width=4.0"], "orifice.shape"),
    (['orifice.shape="slit"', "orifice.width=0.8"], "orifice.width"),
    (['orifice.shape="slit"', "orifice.width=2.0", "run.reinsert=true"], "run.reinsert"),
])
def test_export_refuses_what_it_cannot_reproduce(setting, key, tmp_path, capsys):
    out = tmp_path / "deck"
    argv = ["lammps", "export", "dem-quick", "--out", str(out)]
    for s in setting:
        argv += ["--set", s]
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert err.startswith(f"siloflow: error: dem-quick: {key}:") and "Traceback" not in err and not out.exists()


def test_export_names_every_problem_at_once(tmp_path, capsys):
    """The built-in correlation silo has a circle and reinsertion: both keys in one message."""
    assert main(["lammps", "export", "dem-correlation-silo", "--out", str(tmp_path / "deck")]) == 2
    err = capsys.readouterr().err
    assert err.startswith("siloflow: error: dem-correlation-silo: 2 problems:\n  orifice.shape: ")
    assert "\n  run.reinsert: " in err and not (tmp_path / "deck").exists()


def test_export_lists_two_problems_in_the_scenario_format(tmp_path, capsys):
    """A narrow slit and reinsertion: a count, then one problem a line (docs/cli.md)."""
    out = tmp_path / "deck"
    assert main(["lammps", "export", "dem-quick", "--set", 'orifice.shape="slit"', "--set", "orifice.width=0.5",
                 "--set", "run.reinsert=true", "--out", str(out)]) == 2
    lines = capsys.readouterr().err.splitlines()
    assert lines[0] == "siloflow: error: dem-quick: 2 problems:"
    assert [line.split(":")[0] for line in lines[1:]] == ["  orifice.width", "  run.reinsert"]
    assert "; run.reinsert" not in lines[1] and not out.exists()


def test_open_slit_deck_has_plates_and_removal():
    deck = lammps.input_deck(scenario("hertz", 2.0), steps=10)
    assert "region          floorlo block INF -1.0 INF INF 0.0 0.0 side out" in deck
    assert "region          floorhi block 1.0 INF INF INF 0.0 0.0 side out" in deck
    assert "fix             drain all evaporate 1 " in deck
    # the floor closed for the forces of step 0, then the plates: as siloflow run opens it
    closed_first, opened = deck.index("fix             closed closed wall/gran"), deck.index("run             0 post no")
    assert closed_first < opened < deck.index("group           opened type 1") < deck.index("run             10 pre no")
    assert "zplane" not in lammps.input_deck(scenario("hertz", 2.0), steps=10, open_first=True)
    assert "region          below block INF INF INF INF INF -1.0" in deck
    assert lammps.box_bounds(scenario("hertz", 2.0), np.zeros((1, 3)))[2][0] == lammps.Z_REMOVE - 1.0
    closed = lammps.input_deck(scenario("hertz", 0.0), steps=10)
    assert "zplane 0.0 NULL" in closed and "evaporate" not in closed and "floorlo" not in closed


def read_data_file(path):
    """Positions, velocities and spins of a data file that lammps.data_file wrote."""
    text = path.read_text()
    atoms = text.split("Atoms # sphere\n\n")[1].split("\n\nVelocities")[0].splitlines()
    vels = text.split("Velocities\n\n")[1].strip().splitlines()
    a = np.array([[float(v) for v in row.split()] for row in atoms])
    v = np.array([[float(x) for x in row.split()] for row in vels])
    return a[:, 4:7], v[:, 1:4], v[:, 4:7]


@needs_lmp
def test_exported_slit_deck_drains_as_siloflow_does(tmp_path):
    """End to end: `siloflow lammps export` pours 60 spheres over a slit, LAMMPS drains them for
    2 tau (10,000 steps) with the canonical dump; siloflow from the same data file, the orifice
    opened after the forces of step 0 as `siloflow run` opens it, removes the same spheres and its
    positions agree to the dump's 12 digits (measured 6e-12)."""
    out = tmp_path / "deck"
    overrides = ['orifice.shape="slit"', "orifice.width=2.0", "particles.count=60", "container.fill_height=4.0",
                 "run.duration=2.0", "run.snapshot_interval=0.5"]
    argv = ["lammps", "export", "dem-quick", "--out", str(out), "--threads", "1"]
    for s in overrides:
        argv += ["--set", s]
    assert main(argv) == 0
    deck = (out / "in.silo").read_text()
    assert "region          floorhi block 1.0 INF" in deck and "evaporate" in deck
    done = subprocess.run([LMP, "-in", "in.silo", "-log", "log.lammps", "-screen", "none"], cwd=out,
                          capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, (out / "log.lammps").read_text()[-3000:]
    scn = load_scenario("dem-quick", overrides)
    d, c, o = scn.dem, scn.container, scn.orifice
    eng = _engine.DemEngine(width=c.width, depth=c.depth, orifice_width=o.width, orifice_shape=o.shape,
                            contact=d.contact, kn=d.kn, kt=d.kt, gamma_n=d.gamma_n, gamma_t=d.gamma_t, mu=d.mu,
                            mu_walls=d.mu_walls, dt=d.dt, gravity=d.gravity, skin=d.skin, max_overlap=d.max_overlap,
                            reinsert_height=None, threads=1, seed=1)
    pos, vel, om = read_data_file(out / "data.silo")
    eng.add_particles(pos, velocities=vel, omegas=om)
    eng.setup()
    eng.open_orifice()
    done_steps = 0
    for step in (2500, 5000, 7500, 10000):  # dem-quick: dt = 2e-4, a dump every 0.5 tau
        eng.run(step - done_steps)
        done_steps = step
        table = np.loadtxt(out / f"dump.silo.{step}", skiprows=9, ndmin=2)
        ids = np.sort(table[:, 0].astype(int)) - 1
        table = table[np.argsort(table[:, 0])]
        p = eng.positions()
        assert np.array_equal(ids, np.flatnonzero(~np.isnan(p[:, 0]))), f"step {step}: other spheres left"
        err = np.abs(p[ids] - table[:, 2:5]).max()
        print(f"exported slit, step {step}: {len(ids)} spheres, max |dx| {err:.2e}")
        assert err < 1e-10
    assert eng.discharged > 0  # some drained (7 when measured)


def test_a_start_states_spins_go_into_the_deck(tmp_path, capsys):
    """particles.from's angular velocities reach LAMMPS as siloflow's engine takes them (they
    were written as zero), in the export and in --engine lammps's data file alike."""
    scn = load_scenario("dem-quick", ["orifice.width=0"])
    pos = np.array([[x, 0.0, 0.5] for x in (-3.0, -1.5, 0.0, 1.5, 3.0)])
    rng = np.random.default_rng(3)
    vel, om = rng.normal(0, 0.1, pos.shape), rng.normal(0, 0.5, pos.shape)
    (tmp_path / "spin.data").write_text(lammps.data_file(scn, lammps.BedState(pos, vel, om, "spins")))
    out = tmp_path / "deck"
    assert main(["lammps", "export", "dem-quick", "--out", str(out), "--set", "orifice.width=0",
                 "--set", f"particles.from={str(tmp_path / 'spin.data')!r}"]) == 0
    _, v, w = read_data_file(out / "data.silo")
    assert np.allclose(v, vel, rtol=1e-12) and np.allclose(w, om, rtol=1e-12)
    if LMP is None:
        return
    run = tmp_path / "run"
    assert main(["run", "dem-quick", "--engine", "lammps", "--np", "1", "--out", str(run), "--quiet",
                 "--set", "orifice.width=0", "--set", f"particles.from={str(tmp_path / 'spin.data')!r}",
                 "--set", "run.duration=0.01", "--set", "run.snapshot_interval=0.01"]) == 0
    _, v, w = read_data_file(run / "data.silo")
    assert np.allclose(v, vel, rtol=1e-12) and np.allclose(w, om, rtol=1e-12)
