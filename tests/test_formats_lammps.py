"""LAMMPS text dumps: our canonical writer round-trips, and the reader accepts real variants.
Sidecars carry the run's record: one beside a dump, or one for a family of dumps (a LAMMPS deck's
``dump.silo.*``), which gives every dump its time and the container; a dump's own one wins."""

import json
import re
import textwrap

import os

import numpy as np
import pytest

from siloflow.errors import InputError
from siloflow.io.lammps_dump import LammpsDump, family_sidecar, write_dump, write_family_sidecar
from siloflow.io.source import open_source
from siloflow.io.trajectory import Frame, open_trajectory


def make_frame(dimension, n=50, step=0, velocities=True, lost=(), seed=0):
    """A frame with shuffled ids (as dumps have them), polydisperse radii and optional NaNs."""
    rng = np.random.default_rng(seed)
    positions = rng.uniform(0, 10, (n, dimension))
    positions[list(lost)] = np.nan
    box = np.tile([0.0, 10.0], (dimension, 1))
    return Frame(step=step, time=step * 0.01, positions=positions,
                 ids=rng.permutation(n).astype(np.int64) + 1,
                 species=rng.integers(0, 4, n).astype(np.int32), box=box,
                 velocities=rng.normal(size=(n, dimension)) if velocities else None,
                 radius=rng.uniform(0.4, 0.6, n))


def expected(frame):
    """What reading back should give: present particles only, sorted by id."""
    keep = frame.present
    take = lambda a: None if a is None else a[keep]  # noqa: E731
    return Frame(frame.step, frame.time, frame.positions[keep], frame.ids[keep],
                 frame.species[keep], frame.box, take(frame.velocities),
                 take(frame.radius)).sorted_by_id()


def assert_same(got, want):
    assert got.step == want.step
    np.testing.assert_array_equal(got.ids, want.ids)
    np.testing.assert_array_equal(got.species, want.species)
    np.testing.assert_allclose(got.positions, want.positions, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(got.radius, want.radius, rtol=1e-9)
    np.testing.assert_allclose(got.box, want.box)
    if want.velocities is None:
        assert got.velocities is None  # written as zeros, read back as "no velocities"
    else:
        np.testing.assert_allclose(got.velocities, want.velocities, rtol=1e-9, atol=1e-12)


def write_text(tmp_path, text, name="dump.txt"):
    path = tmp_path / name
    path.write_text(textwrap.dedent(text).lstrip("\n"))
    return str(path)


@pytest.mark.parametrize("dimension", [2, 3])
@pytest.mark.parametrize("velocities", [True, False])
def test_round_trip(tmp_path, dimension, velocities):
    frames = [make_frame(dimension, step=100 * k, velocities=velocities, lost=[3, 7][:k], seed=k)
              for k in range(3)]
    path = write_dump(frames, tmp_path / "run.dump")
    dump = LammpsDump([path], timestep=0.01)
    assert dump.dimension == dimension and dump.n_frames == len(dump) == 3
    for got, frame in zip(dump, frames):
        assert_same(got, expected(frame))
        assert got.time == pytest.approx(frame.time)
    assert_same(dump[-1], expected(frames[-1]))
    assert [f.step for f in dump[1:]] == [100, 200]


def test_nan_particles_dropped_and_ids_sorted(tmp_path):
    frame = make_frame(3, n=10, lost=[0, 4, 9])
    path = write_dump([frame], tmp_path / "d")
    with open(path) as fh:
        assert "ITEM: NUMBER OF ATOMS\n7\n" in fh.read()
    got = LammpsDump([path])[0]
    assert list(got.ids) == sorted(frame.ids[frame.present])
    assert not np.isnan(got.positions).any()


def test_canonical_header(tmp_path):
    path = write_dump([make_frame(2, n=2, step=7)], tmp_path / "d")
    lines = open(path).read().splitlines()
    assert lines[:5] == ["ITEM: TIMESTEP", "7", "ITEM: NUMBER OF ATOMS", "2",
                         "ITEM: BOX BOUNDS ff ff fm"]
    assert lines[6] == "-0.5 0.5"
    assert lines[8] == "ITEM: ATOMS id type x y z vx vy vz radius"
    assert "UNITS" not in "".join(lines) and "ITEM: TIME\n" not in "".join(lines)


def test_dimension_and_time_options(tmp_path):
    frame = make_frame(2, step=40)
    path = write_dump([frame], tmp_path / "d")
    assert LammpsDump(path).dimension == 2
    assert LammpsDump(path)[0].time == frame.time             # from the sidecar siloflow wrote
    assert LammpsDump(path, timestep=0.5)[0].time == 20.0    # the caller's timestep wins
    os.remove(path + ".siloflow.json")
    assert not LammpsDump(path).time_known
    assert LammpsDump(path)[0].time == 40.0  # no TIME, no sidecar and no timestep: time = step
    as_3d = LammpsDump([path], dimension=3)
    assert as_3d[0].positions.shape[1] == 3 and np.all(as_3d[0].positions[:, 1] == 0)


def test_empty_frame_then_inference_from_next(tmp_path):
    frames = [make_frame(2, n=3, lost=range(3)), make_frame(2, n=3, step=1)]
    dump = LammpsDump(write_dump(frames, tmp_path / "d"))
    assert dump.dimension == 2
    assert dump[0].positions.shape == (0, 2) and len(dump[1].ids) == 3


def test_atom_sets_differ_between_frames(tmp_path):
    text = """
        ITEM: TIMESTEP
        0
        ITEM: NUMBER OF ATOMS
        3
        ITEM: BOX BOUNDS pp pp pp
        0 1
        0 1
        0 1
        ITEM: ATOMS id type x y z
        3 1 0.3 0.1 0.3
        1 2 0.1 0.1 0.1
        2 1 0.2 0.1 0.2
        ITEM: TIMESTEP
        10
        ITEM: NUMBER OF ATOMS
        2
        ITEM: BOX BOUNDS pp pp pp
        0 1
        0 1
        0 1
        ITEM: ATOMS id type x y z
        3 1 0.3 0.1 0.3
        1 2 0.1 0.1 0.1
        """
    dump = LammpsDump([write_text(tmp_path, text)])
    assert dump.dimension == 3
    assert list(dump[0].ids) == [1, 2, 3] and list(dump[1].ids) == [1, 3]
    assert list(dump[0].species) == [1, 0, 0]
    assert dump[0].velocities is None and dump[0].radius is None


def test_scaled_coordinates_columns_in_any_order(tmp_path):
    text = """
        ITEM: TIMESTEP
        5
        ITEM: NUMBER OF ATOMS
        2
        ITEM: BOX BOUNDS pp pp fm
        0 10
        -2 2
        -5 15
        ITEM: ATOMS zs type xs id ys
        0.5 1 0.25 2 0.5
        0 1 1 1 0.75
        """
    frame = LammpsDump([write_text(tmp_path, text)])[0]
    assert frame.dimension == 3
    np.testing.assert_allclose(frame.positions, [[10, 1, -5], [2.5, 0, 5]])
    np.testing.assert_allclose(frame.box, [[0, 10], [-2, 2], [-5, 15]])


@pytest.mark.parametrize("suffix", ["u", "su"])
def test_unwrapped_coordinates(tmp_path, suffix):
    scale = 10.0 if suffix == "su" else 1.0
    text = f"""
        ITEM: TIMESTEP
        0
        ITEM: NUMBER OF ATOMS
        1
        ITEM: BOX BOUNDS pp pp pp
        0 10
        0 10
        0 10
        ITEM: ATOMS id x{suffix} y{suffix} z{suffix}
        1 {12 / scale} {3 / scale} {-4 / scale}
        """
    frame = LammpsDump([write_text(tmp_path, text)])[0]
    np.testing.assert_allclose(frame.positions, [[12, 3, -4]])


def test_units_and_time_blocks(tmp_path):
    text = """
        ITEM: UNITS
        lj
        ITEM: TIME
        0.25
        ITEM: TIMESTEP
        50
        ITEM: NUMBER OF ATOMS
        1
        ITEM: BOX BOUNDS ff ff ff
        0 1
        0 1
        0 1
        ITEM: ATOMS id type x y z
        1 1 0.5 0.5 0.5
        ITEM: TIME
        0.5
        ITEM: TIMESTEP
        100
        ITEM: NUMBER OF ATOMS
        1
        ITEM: BOX BOUNDS ff ff ff
        0 1
        0 1
        0 1
        ITEM: ATOMS id type x y z
        1 1 0.5 0.4 0.5
        """
    dump = LammpsDump([write_text(tmp_path, text)], timestep=99.0)  # TIME wins over timestep
    assert [(f.step, f.time) for f in dump] == [(50, 0.25), (100, 0.5)]
    np.testing.assert_allclose(dump[1].positions, [[0.5, 0.4, 0.5]])


def test_diameter_no_id_no_type_triclinic(tmp_path):
    text = """
        ITEM: TIMESTEP
        0
        ITEM: NUMBER OF ATOMS
        2
        ITEM: BOX BOUNDS xy xz yz pp pp ff
        -1 11 0.5
        0 10 0
        0 20 0.25
        ITEM: ATOMS x y z diameter vx vy vz
        1 2 3 1.2 0.1 0.2 0.3
        4 5 6 0.8 0.4 0.5 0.6
        """
    frame = LammpsDump([write_text(tmp_path, text)])[0]
    np.testing.assert_allclose(frame.box, [[-1, 11], [0, 10], [0, 20]])
    np.testing.assert_array_equal(frame.ids, [0, 1])  # row order
    np.testing.assert_array_equal(frame.species, [0, 0])
    np.testing.assert_allclose(frame.radius, [0.6, 0.4])
    np.testing.assert_allclose(frame.velocities, [[0.1, 0.2, 0.3], [0.4, 0.5, 0.6]])


def test_multi_file_glob_orders_by_timestep(tmp_path):
    for step in (1000, 20, 300):  # lexical order of the names is not timestep order
        write_dump([make_frame(2, n=5, step=step)], tmp_path / f"dump.{step}")
    write_dump([make_frame(2, n=5, step=s) for s in (5, 500)], tmp_path / "dump.pair")
    dump = open_trajectory(str(tmp_path / "dump.*"))
    assert isinstance(dump, LammpsDump)
    assert [f.step for f in dump] == [5, 20, 300, 500, 1000]
    assert dump[-2].step == 500 and len(dump) == 5


def test_index_errors(tmp_path):
    dump = LammpsDump(write_dump([make_frame(3, n=2)], tmp_path / "d"))
    with pytest.raises(IndexError):
        dump[1]
    with pytest.raises(TypeError):
        dump["0"]
    assert dump[np.int64(-1)].step == 0


# --------------------------------------------------------------------------- malformed files

GOOD = """\
ITEM: TIMESTEP
0
ITEM: NUMBER OF ATOMS
2
ITEM: BOX BOUNDS ff ff fm
0 1
0 1
0 1
ITEM: ATOMS id type x y z
1 1 0.1 0.2 0.3
2 1 0.4 0.5 0.6
"""


def raises_at(tmp_path, text, line, *words, **options):
    """Reading ``text`` fails with ``path:line:`` and a message mentioning ``words``."""
    path = tmp_path / "bad.dump"
    path.write_text(text)
    with pytest.raises(InputError) as info:
        list(LammpsDump([str(path)], **options))
    message = str(info.value)
    assert message.startswith(f"{path}:{line}: "), message
    for word in words:
        assert word in message, message
    return message


def test_bad_atom_count(tmp_path):
    raises_at(tmp_path, GOOD.replace("ATOMS\n2", "ATOMS\n3"), 12, "2 of the 3 atom lines")
    raises_at(tmp_path, GOOD.replace("ATOMS\n2", "ATOMS\n1"), 11, "more atom lines", "1")
    raises_at(tmp_path, GOOD.replace("ATOMS\n2", "ATOMS\n3") + GOOD, 12, "next ITEM",
              "2 of the 3")
    raises_at(tmp_path, GOOD.replace("ATOMS\n2", "ATOMS\ntwo"), 4, "atom count", "'two'")


def test_non_numeric_value(tmp_path):
    raises_at(tmp_path, GOOD.replace("0.5 0.6", "abc 0.6"), 11, "non-numeric", "'abc'",
              "column y")  # last atom line: caught while indexing
    for dimension in (None, 3):  # read at construction (inference) or on access
        raises_at(tmp_path, GOOD.replace("0.2 0.3", "0.2 abc"), 10, "non-numeric", "'abc'",
                  "column z", dimension=dimension)
    raises_at(tmp_path, GOOD.replace("0.2 0.3", "0.2"), 10, "expected 5 values", "found 4")
    raises_at(tmp_path, GOOD.replace("0\nITEM: NUMBER", "0.5\nITEM: NUMBER"), 2,
              "step", "integer")
    raises_at(tmp_path, GOOD.replace("0 1\n0 1\n0 1", "0 1\n0 x\n0 1"), 7, "box bounds")


def test_missing_column_or_item(tmp_path):
    raises_at(tmp_path, GOOD.replace("x y z", "x y"), 9, "no z coordinate column")
    raises_at(tmp_path, GOOD.replace("ITEM: NUMBER OF ATOMS", "ITEM: NATOMS"), 3,
              "expected 'ITEM: NUMBER OF ATOMS'", "NATOMS")
    raises_at(tmp_path, "garbage\n" + GOOD, 1, "expected 'ITEM: TIMESTEP'")
    raises_at(tmp_path, "", 1, "empty file")


def test_truncated_file(tmp_path):
    raises_at(tmp_path, GOOD[:GOOD.index("2 1 0.4")], 11, "file ends after 1 of the 2")
    raises_at(tmp_path, GOOD[:GOOD.index("2 1 0.4") + 9], 11, "expected 5 values", "found 4")
    raises_at(tmp_path, GOOD[:GOOD.index("0 1\n0 1")], 6, "file ends", "box bounds")
    raises_at(tmp_path, GOOD + GOOD[:GOOD.index("2\nITEM: BOX")], 15, "file ends",
              "atom count")


def test_unreadable_file(tmp_path):
    missing = tmp_path / "nope.dump"
    with pytest.raises(InputError, match=f"^{re.escape(str(missing))}: cannot read: "):
        LammpsDump([str(missing)])
    with pytest.raises(InputError, match="cannot read"):
        LammpsDump([str(tmp_path)])  # a directory


# --------------------------------------------------------------------------- the run's record

RECORD = {"geometry": {"dimension": 2, "width": 10.0, "depth": None, "fill_height": 8.0, "orifice_width": 3.0,
                       "orifice_shape": "slit", "model": "void", "name": "tiny", "x_centre": 0.0,
                       "y_centre": 0.0, "z_floor": 0.0},
          "units": {"d_m": 0.003, "density_kg_m3": 2500.0, "tau_s": 0.0175},
          "discharge": {"steps": [0, 100, 200], "times": [0.0, 0.25, 0.75], "values": [0, 4, 9]}}


def test_the_sidecar_carries_the_runs_container_units_and_discharge(tmp_path):
    frames = [make_frame(2, n=5, step=100 * k, seed=k) for k in range(3)]
    path = write_dump(frames, tmp_path / "d", run=RECORD)
    rec = LammpsDump(path).recorded
    assert rec["geometry"] == RECORD["geometry"] and rec["units"] == RECORD["units"]
    times, values = rec["discharge"]
    assert list(times) == [0.0, 0.25, 0.75] and list(values) == [0, 4, 9]
    # --timestep wins over the sidecar, for the recorded discharge as for the frames
    dump = LammpsDump(path, timestep=0.01)
    assert list(dump.recorded["discharge"][0]) == [0.0, 1.0, 2.0]
    assert dump.timestep_conflict(0.02) == (100, 1.0)          # make_frame: t = 0.01 step
    assert dump.timestep_conflict(0.01 * (1 + 1e-12)) is None  # the same, to rounding
    # an old sidecar, times only: nothing recorded
    plain = LammpsDump(write_dump(frames, tmp_path / "old")).recorded
    assert plain == {"geometry": None, "units": None, "discharge": None, "transient": None}
    # a void or spot run's start-up transient travels with it (the discharge leaves it out)
    timed = LammpsDump(write_dump(frames, tmp_path / "t", run={**RECORD, "transient": 2.5})).recorded
    assert timed["transient"] == 2.5


@pytest.mark.parametrize("key, value, words", [
    ("geometry", {**RECORD["geometry"], "width": "wide"}, "geometry.width must be a finite number"),
    ("geometry", {**RECORD["geometry"], "dimension": 4}, "dimension 2 or 3"),
    ("units", {"d_m": -1.0}, "units must be positive"),
    ("discharge", {"steps": [0], "times": [0.0, 1.0], "values": [0]}, "differ in length"),
    ("transient", -1.0, "transient must be positive"),
    ("transient", "soon", "transient must be a finite number"),
])
def test_a_bad_record_in_a_sidecar_is_refused_naming_it(tmp_path, key, value, words):
    import json

    path = write_dump([make_frame(2, n=3)], tmp_path / "d", run=RECORD)
    side = json.loads(open(path + ".siloflow.json").read())
    side[key] = value
    open(path + ".siloflow.json", "w").write(json.dumps(side))
    with pytest.raises(InputError, match=f"^{re.escape(path)}.siloflow.json: unreadable time sidecar") as info:
        LammpsDump(path)
    assert words in str(info.value)


def test_a_pattern_skips_the_folders_it_matches(tmp_path):
    """``dump.silo.*`` also matches the analysis folder ``dump.silo.analysis`` beside the dump."""
    write_dump([make_frame(2, n=5, step=3)], tmp_path / "dump.silo.lammpstrj")
    (tmp_path / "dump.silo.analysis").mkdir()
    dump = open_trajectory(str(tmp_path / "dump.silo.*"))
    assert dump.paths == [str(tmp_path / "dump.silo.lammpstrj")] and [f.step for f in dump] == [3]


#: A dump as a deck writes it, in a box 1 d wider than dem-quick's container and reaching below its floor.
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
