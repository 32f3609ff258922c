"""VTK export: well-formed XML ParaView can load, one point per present particle, time in the pvd."""

import os
import xml.etree.ElementTree as ET

import numpy as np
import pytest

from siloflow.errors import InputError
from siloflow.io.vtk import read_vtp, write_vtk
from siloflow.io.trajectory import Frame


def make_frame(dimension, n=30, step=0, velocities=True, lost=(), seed=0):
    rng = np.random.default_rng(seed)
    positions = rng.uniform(0, 10, (n, dimension))
    positions[list(lost)] = np.nan
    return Frame(step=step, time=0.125 * step, positions=positions,
                 ids=rng.permutation(n).astype(np.int64),
                 species=rng.integers(0, 3, n).astype(np.int32),
                 box=np.tile([0.0, 10.0], (dimension, 1)),
                 velocities=rng.normal(size=(n, dimension)) if velocities else None)


def padded(values):
    if values.shape[1] == 3:
        return values
    return np.column_stack([values[:, 0], np.zeros(len(values)), values[:, 1]])


@pytest.mark.parametrize("binary", [False, True])
@pytest.mark.parametrize("dimension", [2, 3])
def test_round_trip(tmp_path, dimension, binary):
    frames = [make_frame(dimension, step=k, velocities=k != 1, lost=range(k), seed=k)
              for k in range(3)]
    pvd = write_vtk(frames, tmp_path / "vtk", binary=binary)
    assert pvd == os.path.join(tmp_path / "vtk", "frame.pvd")
    for k, frame in enumerate(frames):
        data = read_vtp(tmp_path / "vtk" / f"frame_{k:05d}.vtp")
        keep = frame.present
        np.testing.assert_allclose(data["positions"], padded(frame.positions[keep]), rtol=1e-9)
        np.testing.assert_array_equal(data["id"], frame.ids[keep])
        np.testing.assert_array_equal(data["species"], frame.species[keep])
        np.testing.assert_allclose(data["Radius"], 0.5)
        if frame.velocities is None:
            assert "Velocity" not in data
        else:
            np.testing.assert_allclose(data["Velocity"], padded(frame.velocities[keep]),
                                       rtol=1e-9)


def test_vtp_is_polydata_with_one_vertex_per_present_particle(tmp_path):
    frame = make_frame(3, n=12, lost=[2, 5])
    write_vtk([frame], tmp_path, name="silo")
    root = ET.parse(tmp_path / "silo_00000.vtp").getroot()
    assert root.tag == "VTKFile" and root.get("type") == "PolyData"
    piece = root.find("PolyData/Piece")
    assert piece.get("NumberOfPoints") == piece.get("NumberOfVerts") == "10"
    connectivity = piece.find("Verts/DataArray[@Name='connectivity']").text.split()
    offsets = piece.find("Verts/DataArray[@Name='offsets']").text.split()
    assert connectivity == [str(i) for i in range(10)]
    assert offsets == [str(i) for i in range(1, 11)]
    names = {a.get("Name"): a for a in piece.findall("PointData/DataArray")}
    assert {n: a.get("type") for n, a in names.items()} == {
        "id": "Int64", "species": "Int32", "Radius": "Float64", "Velocity": "Float64"}
    assert names["Velocity"].get("NumberOfComponents") == "3"
    assert all(a.get("format") == "ascii" for a in root.iter("DataArray"))  # the default


def test_pvd_lists_every_frame_with_its_time(tmp_path):
    frames = [make_frame(2, n=4, step=s) for s in (0, 3, 8)]
    pvd = write_vtk(iter(frames), tmp_path)  # any iterable, consumed once
    root = ET.parse(pvd).getroot()
    assert root.get("type") == "Collection"
    datasets = root.findall("Collection/DataSet")
    assert [d.get("file") for d in datasets] == [f"frame_{k:05d}.vtp" for k in range(3)]
    assert [float(d.get("timestep")) for d in datasets] == [0.0, 0.375, 1.0]
    assert all(os.path.exists(tmp_path / d.get("file")) for d in datasets)


def test_empty_frame(tmp_path):
    frame = make_frame(2, n=3, lost=range(3))
    write_vtk([frame], tmp_path)
    data = read_vtp(tmp_path / "frame_00000.vtp")
    assert data["positions"].shape == (0, 3) and len(data["id"]) == 0


def test_read_vtp_errors(tmp_path):
    bad = tmp_path / "bad.vtp"
    bad.write_text('<?xml version="1.0"?>\n<VTKFile type="PolyData">\n<PolyData>\n')
    with pytest.raises(InputError, match=r"bad\.vtp:\d+: malformed XML"):
        read_vtp(bad)
    bad.write_text('<VTKFile type="ImageData"/>')
    with pytest.raises(InputError, match="not a VTK PolyData"):
        read_vtp(bad)
    with pytest.raises(InputError, match="cannot read"):
        read_vtp(tmp_path / "missing.vtp")


def test_no_field_data_before_the_piece(tmp_path):
    """OVITO 3.17 reads a .vtp with <FieldData> before <Piece> as empty: time lives in the .pvd."""
    write_vtk([make_frame(3, n=5)], tmp_path)
    assert b"FieldData" not in (tmp_path / "frame_00000.vtp").read_bytes()


def test_binary_is_exact(tmp_path):
    frame = make_frame(3, n=200)
    write_vtk([frame], tmp_path, binary=True)
    data = read_vtp(tmp_path / "frame_00000.vtp")
    np.testing.assert_array_equal(data["positions"], frame.positions)       # bit for bit, no 12-digit rounding
    np.testing.assert_array_equal(data["Velocity"], frame.velocities)


@pytest.mark.parametrize("binary", [False, True])
def test_ovito_reads_every_frame(tmp_path, binary):
    io = pytest.importorskip("ovito.io", reason="ovito not installed (pip install ovito)")
    frames = [make_frame(3, n=40, step=k, lost=range(k), seed=k) for k in range(3)]
    pvd = write_vtk(frames, tmp_path, binary=binary)
    pipeline = io.import_file(pvd)
    assert pipeline.source.num_frames == 3
    for k, frame in enumerate(frames):
        data = pipeline.compute(k)
        assert data.particles.count == int(frame.present.sum())
        np.testing.assert_allclose(np.asarray(data.particles.positions), frame.positions[frame.present])
        np.testing.assert_allclose(np.asarray(data.particles["Velocity"]), frame.velocities[frame.present])
        np.testing.assert_allclose(np.asarray(data.particles["Radius"]), 0.5)


@pytest.mark.parametrize("binary", [False, True])
def test_pyvista_reads_every_frame(tmp_path, binary):
    pv = pytest.importorskip("pyvista", reason="pyvista not installed (pip install pyvista)")
    frames = [make_frame(3, n=40, step=k, lost=range(k), seed=k) for k in range(3)]
    pvd = write_vtk(frames, tmp_path, binary=binary)
    reader = pv.get_reader(pvd)
    assert list(reader.time_values) == [f.time for f in frames]
    for k, frame in enumerate(frames):
        reader.set_active_time_point(k)
        mesh = reader.read()[0]
        assert mesh.n_points == mesh.n_cells == int(frame.present.sum())
        np.testing.assert_allclose(mesh.points, frame.positions[frame.present])
        np.testing.assert_allclose(mesh.point_data["Velocity"], frame.velocities[frame.present])


def snapshot(folder):
    """Every entry under ``folder`` (hidden ones included) with its bytes."""
    return {str(p.relative_to(folder)): (p.read_bytes() if p.is_file() else None)
            for p in sorted(folder.rglob("*"))}


def interrupted_after(frames, count, exc=KeyboardInterrupt):
    for k, frame in enumerate(frames):
        if k == count:
            raise exc()
        yield frame


@pytest.mark.parametrize("exc", [KeyboardInterrupt, RuntimeError])
def test_interrupted_export_leaves_the_earlier_one_intact(tmp_path, exc):
    """Ctrl-C (or a failing source) mid-export: no half-written .vtp, no mix of two runs."""
    out = tmp_path / "vtk"
    write_vtk([make_frame(3, n=20, step=k, seed=k) for k in range(3)], out)
    before = snapshot(out)
    newer = [make_frame(3, n=50, step=10 + k, seed=100 + k) for k in range(5)]
    with pytest.raises(exc):
        write_vtk(interrupted_after(newer, 2, exc), out)
    assert snapshot(out) == before
    assert not [p for p in os.listdir(out) if p.startswith(".")]


def test_interrupted_first_export_leaves_nothing(tmp_path):
    out = tmp_path / "vtk"
    with pytest.raises(KeyboardInterrupt):
        write_vtk(interrupted_after([make_frame(2, step=k) for k in range(4)], 2), out)
    assert os.listdir(out) == []


def test_shorter_export_over_a_longer_one_leaves_no_stale_frames(tmp_path):
    out = tmp_path / "vtk"
    write_vtk([make_frame(3, n=20, step=k, seed=k) for k in range(5)], out)
    (out / "notes.txt").write_text("mine")                    # not ours: left alone
    (out / "other_00007.vtp").write_text("another name")      # nor another export's frames
    frames = [make_frame(2, n=8, step=k, seed=50 + k) for k in range(2)]
    pvd = write_vtk(frames, out)
    assert sorted(os.listdir(out)) == ["frame.pvd", "frame_00000.vtp", "frame_00001.vtp",
                                       "notes.txt", "other_00007.vtp"]
    files = [d.get("file") for d in ET.parse(pvd).getroot().findall("Collection/DataSet")]
    assert files == ["frame_00000.vtp", "frame_00001.vtp"]
    for k, frame in enumerate(frames):
        np.testing.assert_array_equal(read_vtp(out / files[k])["id"], frame.ids)


def test_failed_move_into_place_restores_the_earlier_export(tmp_path, monkeypatch):
    """A failure while moving the files into place puts back every file it replaced."""
    out = tmp_path / "vtk"
    write_vtk([make_frame(3, n=20, step=k, seed=k) for k in range(4)], out)
    before = snapshot(out)
    real_replace, calls = os.replace, []

    def flaky_replace(src, dst):
        calls.append(dst)
        if len(calls) == 3:          # after two frames were moved into place
            raise OSError(28, "No space left on device")
        return real_replace(src, dst)

    monkeypatch.setattr(os, "replace", flaky_replace)
    with pytest.raises(InputError, match="cannot write"):
        write_vtk([make_frame(3, n=9, step=k, seed=30 + k) for k in range(2)], out)
    monkeypatch.undo()
    assert snapshot(out) == before
