"""particles.from that no model can start from: exit 2 naming the atom (issue 14 §4), a DEM
sphere sunk into the floor or a wall included; a frame PATH@K the file does not have is one of
the validation's problems, reported with the others. The run records the start state's own
particle count."""

import warnings

import numpy as np
import pytest

from siloflow.cli import main

QUIET = ["--quiet", "--no-figures"]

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
    ("duplicate_with_velocities", "atom id 1 appears more than once"),
    ("coincident", "atoms 1 and 3 are at the same place (-1, 0, 1)"),
    ("beyond_x", "atom 2 at x = 5.5 is outside the walls (at x = +-5: container.width = 10.0)"),
    ("beyond_y", "atom 3 at y = -3.2 is outside the walls (at y = +-3: container.depth = 6.0)"),
    ("below", "atom 1 at z = -0.5 is below the floor (z = 0)"),
    # the bed's only atom below the floor: named, not a fill height < 1 d or spot.dz blamed
    ("all_below", "atom 1 at z = -5 is below the floor (z = 0)"),
    ("no_atoms", "holds no atoms (the header says 0 atoms); a start state needs at least one particle"),
])
def test_bad_atoms_are_refused_naming_them(tmp_path, capsys, model, case, expect):
    pos, ids, vel = GOOD.copy(), None, None
    if case == "nan":
        pos[1, 0] = np.nan
    elif case == "inf_velocity":
        vel = [(1, 0, 0, 0), (2, 0, 0, 0), (3, 0, "inf", 0)]
    elif case == "duplicate":
        ids = [1, 2, 1]
    elif case == "duplicate_with_velocities":    # Velocities lists 1, 2, 3: still the duplicate that is named
        ids, vel = [1, 2, 1], [(1, 0, 0, 0), (2, 0, 0, 0), (3, 0, 0, 0)]
    elif case == "coincident":
        pos[2] = pos[0]
    elif case == "beyond_x":
        pos[1, 0] = 5.5
    elif case == "beyond_y":
        pos[2, 1] = -3.2
    elif case == "below":
        pos[0, 2] = -0.5
    elif case == "all_below":
        pos = np.array([[0.0, 0.0, -5.0]])
    elif case == "no_atoms":                     # "0 atoms" and an empty Atoms section
        pos = np.zeros((0, 3))
    data = write_data(tmp_path / "bad.data", rows(pos, ids), vel)
    with warnings.catch_warnings():
        warnings.simplefilter("error")           # no numpy warning on the way (loadtxt of no rows)
        rc, err, out = _run(tmp_path, capsys, data, model)
    assert rc == 2, err
    assert err == f"siloflow: error: particles.from: {data}: {expect}\n"
    assert not out.exists()


def test_a_frame_of_a_draining_run_drops_what_falls_out(tmp_path, capsys):
    """A trajectory frame mid-drain has particles in the orifice, below the floor: they are
    leaving, so the start state leaves them out (a data file with one is still refused)."""
    from siloflow.io.h5md import H5MDWriter
    from siloflow.io.start_state import load_start_state

    pos = np.vstack([GOOD, [[0.0, 0.0, -0.4]]])
    box = np.array([[-5.0, 5.0], [-3.0, 3.0], [0.0, 40.0]])
    with H5MDWriter(tmp_path / "t.h5", ids=np.arange(1, 5), species=np.zeros(4, np.int32), box=box) as w:
        w.write(step=0, time=0.0, positions=pos, discharge=0)
    state = load_start_state(f"{tmp_path / 't.h5'}@0", 3)
    np.testing.assert_array_equal(state.ids, [1, 2, 3])
    np.testing.assert_array_equal(state.positions, GOOD)
    rc, err, _ = _run(tmp_path, capsys, f"{tmp_path / 't.h5'}@0", model="spot-quick")
    assert rc == 0, err


# --- container.fill_height with a start state (the bed's height) -------------------------------

def test_the_fill_height_is_the_start_beds(tmp_path, capsys):
    """Without a fill height of its own (dem-quick's 16 d is its pour's), a start state sets it:
    its highest particle's top. The box, the reinsertion default, the resolved scenario and so
    the analyses' default places follow the bed."""
    from siloflow.scenario import load_scenario

    data = write_data(tmp_path / "ok.data", rows(GOOD))            # top centre at z = 2.5
    s = load_scenario("dem-quick", [f"particles.from={str(data)!r}"])
    assert s.container.fill_height == 3.0 and s.run.reinsert_height == 3.0 and s.box[-1] == [0.0, 3.0]
    assert 'fill_height = 3.0' in s.to_toml()
    rc, err, out = _run(tmp_path, capsys, data)
    assert rc == 0, err
    import h5py
    with h5py.File(out / "trajectory.h5") as f:
        box = f["particles/all/box/edges"][()]
    assert box[-1] == pytest.approx(3.0)
    # a scenario file's own particles.from goes with its own fill height, which must agree
    scn = tmp_path / "mine.toml"
    scn.write_text(f'model = "dem"\n[container]\nwidth = 10.0\ndepth = 6.0\nfill_height = 3.4\n'
                   f'[particles]\nfrom = {str(data)!r}\n')
    assert load_scenario(str(scn)).container.fill_height == 3.4     # within a diameter of 3.0
    assert load_scenario(str(scn), ["container.fill_height=4.5"]).container.fill_height == 4.5


def test_a_shown_scenario_takes_a_start_state_given_on_the_command_line(tmp_path, capsys, monkeypatch):
    """`scenarios --show` writes fill_height and reinsert_height out; a --set particles.from
    replaces the first (written for the pour), and the second, written as the first's default,
    follows it; set below the bed's top, it is no rule without run.reinsert."""
    from siloflow.scenario import load_scenario

    monkeypatch.chdir(tmp_path)
    column = np.array([[0.0, 0.0, 0.5 + k] for k in range(20)])      # top at 20: above dem-quick's 16
    write_data(tmp_path / "bed.data", rows(column))
    assert main(["scenarios", "--show", "dem-quick"]) == 0
    (tmp_path / "my.toml").write_text(capsys.readouterr().out)
    s = load_scenario("my.toml", ['particles.from="bed.data"', "run.reinsert=true"])
    assert s.container.fill_height == 20.0 and s.run.reinsert_height == 20.0
    s = load_scenario("my.toml", ['particles.from="bed.data"', "run.reinsert_height=16"])
    assert s.container.fill_height == 20.0 and s.run.reinsert_height == 16.0 and not s.run.reinsert
    with pytest.raises(Exception, match=r"run.reinsert_height: 16.0 is below container.fill_height = 20.0, "
                                        r"the top of the bed of particles.from = 'bed.data'"):
        load_scenario("my.toml", ['particles.from="bed.data"', "run.reinsert_height=16", "run.reinsert=true"])


@pytest.mark.parametrize("fill, ok", [(8.0, True), (7.9, False), (15.0, True), (15.1, False)])
def test_a_given_fill_height_must_agree_with_the_bed(tmp_path, capsys, fill, ok):
    """Given with the start state (here both with --set), the fill height may lie a diameter
    below the bed's surface and half the bed (at least a diameter) above its top. A column of
    10 spheres: top 10, surface 9 (the top of its last full layer, one sphere a diameter)."""
    column = np.array([[0.0, 0.0, 0.5 + k] for k in range(10)])
    data = write_data(tmp_path / "column.data", rows(column))
    out = tmp_path / "o"
    sets = [f"particles.from={str(data)!r}", f"container.fill_height={fill}", "run.duration=0.5",
            "run.snapshot_interval=0.5", "container.width=10", "container.depth=6", "orifice.width=2"]
    rc = main(["run", "dem-quick", "--out", str(out), "--quiet", "--no-figures", *[a for s in sets for a in ("--set", s)]])
    err = capsys.readouterr().err
    if ok:
        assert rc == 0, err
    else:
        where = "below" if fill < 10 else "far above"
        assert rc == 2 and not out.exists(), err
        assert err == (f"siloflow: error: dem-quick (built-in): container.fill_height: {fill} is {where} the bed of "
                       f"particles.from = '{data}': surface 9, top 10 (with a start state the fill height is the "
                       f"bed's: leave container.fill_height out to take 10.0)\n")


def test_frame_problems_are_listed_with_the_others(tmp_path, capsys):
    """PATH@K's K (a whole number, a frame of the file) is checked with the other keys."""
    from siloflow.io.h5md import H5MDWriter

    box = np.array([[-5.0, 5.0], [-3.0, 3.0], [0.0, 40.0]])
    with H5MDWriter(tmp_path / "t.h5", ids=np.arange(1, 4), species=np.zeros(3, np.int32), box=box) as w:
        for k in range(2):
            w.write(step=k, time=float(k), positions=GOOD, discharge=0)
    for frame, expect in (("abc", "the frame must be a whole number (0..1, or negative from the end)"),
                          ("9", "no such frame (0..1)")):
        out = tmp_path / "o"
        sets = [f"particles.from='{tmp_path / 't.h5'}@{frame}'", "seed=-1", "container.depth=0.5", 'orifice.shape="slit"']
        rc = main(["run", "dem-quick", "--out", str(out), "--quiet", *[a for s in sets for a in ("--set", s)]])
        err = capsys.readouterr().err
        assert rc == 2 and not out.exists()
        assert err == (f"siloflow: error: dem-quick (built-in): 3 problems:\n"
                       f"  seed: Input should be greater than or equal to 0 (got -1)\n"
                       f"  particles.from: {tmp_path / 't.h5'}@{frame}: {expect}\n"
                       f"  container.depth: 0.5 is shallower than one particle diameter\n")


def test_a_missing_frame_of_particles_from_is_a_validation_problem(tmp_path, capsys):
    src = tmp_path / "src"
    assert main(["run", "spot-quick", "--set", "dimension=3", "--set", "container.depth=6", "--set",
                 "container.width=12", "--set", "container.fill_height=12", "--set", "run.duration=2",
                 "--out", str(src), *QUIET]) == 0
    capsys.readouterr()
    out = tmp_path / "x"
    spec = f"{src / 'trajectory.h5'}@99999"
    assert main(["run", "spot-silo-3d", "--set", f"particles.from={spec}", "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert err.strip() == f"siloflow: error: spot-silo-3d (built-in): particles.from: {spec}: no such frame (0..2)"
    assert not out.exists()
    assert main(["run", "spot-silo-3d", "--set", f"particles.from={spec}", "--set", "spot.radius=-1",
                 "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert "2 problems" in err and "spot.radius" in err and "@99999: no such frame (0..2)" in err
    assert "Traceback" not in err and not out.exists()


def test_a_dem_start_sunk_into_the_floor_or_a_wall_is_refused_naming_the_atom():
    """A frame of a run through a wider orifice, started with a closed one, can hold spheres sunk
    0.45 d into the new floor: refused naming the atom, where the run would stop at step 12 as a
    blow-up advising dem.dt."""
    import numpy as np

    from siloflow.errors import InputError
    from siloflow.io.start_state import StartState, check_start_state
    from siloflow.scenario import load_scenario

    def check(z, x=0.0, orifice=("orifice.width=0",)):
        pos = np.array([[x, 0.0, z], [2.0, 0.0, 0.5]])
        check_start_state(StartState(pos, None, np.array([7, 8]), "bed"), load_scenario("dem-quick", list(orifice)))

    with pytest.raises(InputError, match=r"atom 7 at z = 0.2 overlaps the floor by 0.3 d, more than dem.max_overlap"):
        check(0.2)
    check(0.45)                                               # within dem.max_overlap
    check(0.2, orifice=("orifice.width=3",))                  # over the hole: falling through it
    with pytest.raises(InputError, match=r"atom 7 at x = 4.8 overlaps the wall at x = \+-5 by 0.3 d"):
        check(3.0, x=4.8)


def test_a_dem_start_states_count_is_the_one_recorded(tmp_path):
    """particles.count = 5 with a bed of 24 runs the 24 and records count = 24."""
    import tomllib

    from test_lammps_engine import small_bed

    bed = small_bed(tmp_path / "bed.data")
    out = tmp_path / "d"
    assert main(["run", "dem-quick", "--set", f'particles.from="{bed}"', "--set", "particles.count=5", "--set",
                 "run.duration=0.1", "--set", "run.snapshot_interval=0.1", "--out", str(out), "--quiet",
                 "--no-figures"]) == 0
    assert tomllib.loads((out / "scenario.toml").read_text())["particles"]["count"] == 24
