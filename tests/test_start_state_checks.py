"""particles.from that no model can start from: exit 2 naming the atom (issue 14 §4)."""

import numpy as np
import pytest

from siloflow.cli import main

# dem-quick's container: walls at x = +-5, y = +-3, floor at z = 0.
GOOD = np.array([[-1.0, 0.0, 1.0], [1.0, 0.0, 1.0], [0.0, 1.0, 2.5]])


def write_data(path, rows, vel=None):
    """A LAMMPS data file (atom style sphere) from (id, x, y, z) rows written as given."""
    lines = ["test", "", f"{len(rows)} atoms", "1 atom types", "", "-5 5 xlo xhi", "-3 3 ylo yhi",
             "-1 40 zlo zhi", "", "Atoms # sphere", ""]
    lines += [f"{i} 1 1.0 1.9 {x} {y} {z}" for i, x, y, z in rows]
    if vel is not None:
        lines += ["", "Velocities", ""] + [f"{i} {vx} {vy} {vz} 0 0 0" for i, vx, vy, vz in vel]
    path.write_text("\n".join(lines) + "\n")
    return path


def rows(pos, ids=None):
    return [(i, *p) for i, p in zip(ids or range(1, len(pos) + 1), pos)]


def _run(tmp_path, capsys, data, model="dem-quick"):
    out = tmp_path / "o"
    extra = ["--set", "dimension=3"] if model == "spot-quick" else []
    rc = main(["run", model, "--out", str(out), "--quiet", "--no-figures", "--set", f"particles.from={str(data)!r}",
               "--set", "run.duration=0.5", "--set", "run.snapshot_interval=0.5", "--set", "container.width=10",
               "--set", "container.depth=6", "--set", "orifice.width=2", *extra])
    return rc, capsys.readouterr().err, out


def test_a_good_start_state_runs(tmp_path, capsys):
    rc, err, _ = _run(tmp_path, capsys, write_data(tmp_path / "ok.data", rows(GOOD)))
    assert rc == 0, err


@pytest.mark.parametrize("model", ["dem-quick", "spot-quick"])
@pytest.mark.parametrize("case, expect", [
    ("nan", "atom 2 has a non-finite coordinate (nan, 0, 1)"),
    ("inf_velocity", "atom 3 has a non-finite velocity (0, inf, 0)"),
    ("duplicate", "atom id 1 appears more than once"),
    ("coincident", "atoms 1 and 3 are at the same place (-1, 0, 1)"),
    ("beyond_x", "atom 2 at x = 5.5 is outside the walls (at x = +-5: container.width = 10.0)"),
    ("beyond_y", "atom 3 at y = -3.2 is outside the walls (at y = +-3: container.depth = 6.0)"),
    ("below", "atom 1 at z = -0.5 is below the floor (z = 0)"),
])
def test_bad_atoms_are_refused_naming_them(tmp_path, capsys, model, case, expect):
    pos, ids, vel = GOOD.copy(), None, None
    if case == "nan":
        pos[1, 0] = np.nan
    elif case == "inf_velocity":
        vel = [(1, 0, 0, 0), (2, 0, 0, 0), (3, 0, "inf", 0)]
    elif case == "duplicate":
        ids = [1, 2, 1]
    elif case == "coincident":
        pos[2] = pos[0]
    elif case == "beyond_x":
        pos[1, 0] = 5.5
    elif case == "beyond_y":
        pos[2, 1] = -3.2
    elif case == "below":
        pos[0, 2] = -0.5
    data = write_data(tmp_path / "bad.data", rows(pos, ids), vel)
    rc, err, out = _run(tmp_path, capsys, data, model)
    assert rc == 2, err
    assert err == f"siloflow: error: particles.from: {data}: {expect}\n"
    assert not out.exists()


def test_a_frame_of_a_draining_run_drops_what_falls_out(tmp_path, capsys):
    """A trajectory frame mid-drain has particles in the orifice, below the floor: they are
    leaving, so the start state leaves them out (a data file with one is still refused)."""
    from siloflow.io.h5md import H5MDWriter
    from siloflow.models.start_state import load_start_state

    pos = np.vstack([GOOD, [[0.0, 0.0, -0.4]]])
    box = np.array([[-5.0, 5.0], [-3.0, 3.0], [0.0, 40.0]])
    with H5MDWriter(tmp_path / "t.h5", ids=np.arange(1, 5), species=np.zeros(4, np.int32), box=box) as w:
        w.write(step=0, time=0.0, positions=pos, discharge=0)
    state = load_start_state(f"{tmp_path / 't.h5'}@0", 3)
    np.testing.assert_array_equal(state.ids, [1, 2, 3])
    np.testing.assert_array_equal(state.positions, GOOD)
    rc, err, _ = _run(tmp_path, capsys, f"{tmp_path / 't.h5'}@0", model="spot-quick")
    assert rc == 0, err
