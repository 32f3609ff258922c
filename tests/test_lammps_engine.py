"""``siloflow run --engine lammps`` (python/siloflow/bridges/lammps_run.py).

* The circular orifice's construction (the plane for the particles whose centre lies outside the
  rim, a zero-height open cylinder, i.e. the rim circle, for the others): single spheres at rest
  and moving, at and around the rim, over the plate, over the hole and below the floor feel
  siloflow's floor force at step 0 to round-off (friction included, as the rim is a
  wall/gran/region contact).
"""

import subprocess

import numpy as np
import pytest

from siloflow.bridges import lammps, lammps_run
from test_lammps_orifice import COLUMNS, engine
from test_lammps_parity import LMP, WIDTH, needs_lmp, read_dump
from siloflow.scenario import load_scenario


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
    style, _, wall = lammps.mapped_coefficients(scn)
    (folder / "data.silo").write_text(lammps.data_file(scn, lammps.BedState(pos, vel, om, "rim test")))
    deck = (lammps.setup_commands(scn) + lammps_run.circle_floor_commands(scn, style, wall)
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
