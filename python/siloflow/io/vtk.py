"""VTK XML PolyData for ParaView: one ``.vtp`` per frame plus a ``.pvd`` collection of them.

ParaView and OVITO do not read H5MD, so runs export this on request. Data arrays are ASCII so
the files need no binary encoding and stay inspectable; each particle is a vertex cell, which
ParaView needs to draw points, and ``radius`` lets its Point Gaussian view size them.

    >>> pvd = write_vtk(traj, "runs/void-silo/vtk")   # doctest: +SKIP
"""

from __future__ import annotations

import os
import xml.etree.ElementTree as ET
from typing import Iterable
from xml.sax.saxutils import quoteattr

import numpy as np

from siloflow.errors import InputError
from siloflow.io.trajectory import Frame
from siloflow.io.lammps_dump import format_rows

_FLOAT = "%.12g"
_XML_HEADER = '<?xml version="1.0"?>\n'
_DTYPES = {"Int32": np.int32, "Int64": np.int64, "Float32": np.float32, "Float64": np.float64}


def write_vtk(frames: Iterable[Frame], directory: str | os.PathLike, name: str = "frame") -> str:
    """Write ``{name}_{k:05d}.vtp`` per frame and ``{name}.pvd`` listing them; returns the pvd path.

    Only present (non-NaN) particles are written. 2D frames ``(x, z)`` become points
    ``(x, 0, z)`` so the vertical axis is z in both dimensions. The collection gives each
    dataset ``timestep = frame.time``, which drives ParaView's time controls.
    """
    directory = os.fspath(directory)
    try:
        os.makedirs(directory, exist_ok=True)
    except OSError as exc:
        raise InputError(f"{directory}: cannot write: {exc.strerror or exc}") from None
    datasets = []
    for k, frame in enumerate(frames):
        file = f"{name}_{k:05d}.vtp"
        _write_vtp(os.path.join(directory, file), frame)
        datasets.append((float(frame.time), file))
    pvd = os.path.join(directory, f"{name}.pvd")
    _write_pvd(pvd, datasets)
    return pvd


def _pad3(values: np.ndarray) -> np.ndarray:
    """``(x, z)`` rows as ``(x, 0, z)``; 3D rows unchanged."""
    if values.shape[1] == 3:
        return values
    padded = np.zeros((len(values), 3))
    padded[:, [0, 2]] = values
    return padded


def _write_vtp(path: str, frame: Frame) -> None:
    keep = frame.present
    n = int(keep.sum())
    point_data = [("id", "Int64", np.asarray(frame.ids)[keep]),
                  ("species", "Int32", np.asarray(frame.species)[keep]),
                  ("radius", "Float64", frame.radii()[keep])]
    if frame.velocities is not None:
        point_data.append(("velocity", "Float64", _pad3(frame.velocities[keep])))
    try:
        fh = open(path, "w", encoding="ascii")
    except OSError as exc:
        raise InputError(f"{path}: cannot write: {exc.strerror or exc}") from None
    with fh:
        fh.write(_XML_HEADER)
        fh.write('<VTKFile type="PolyData" version="0.1" byte_order="LittleEndian">\n'
                 "<PolyData>\n<FieldData>\n")
        _write_array(fh, np.array([float(frame.time)]), "Float64", "TimeValue",
                     extra=' NumberOfTuples="1"')
        fh.write(f'</FieldData>\n<Piece NumberOfPoints="{n}" NumberOfVerts="{n}" '
                 'NumberOfLines="0" NumberOfStrips="0" NumberOfPolys="0">\n')
        fh.write('<PointData Scalars="species">\n')
        for array_name, vtk_type, values in point_data:
            _write_array(fh, values, vtk_type, array_name)
        fh.write("</PointData>\n<Points>\n")
        _write_array(fh, _pad3(frame.positions[keep]), "Float64", "Points")
        fh.write("</Points>\n<Verts>\n")
        _write_array(fh, np.arange(n, dtype=np.int64), "Int64", "connectivity")
        _write_array(fh, np.arange(1, n + 1, dtype=np.int64), "Int64", "offsets")
        fh.write("</Verts>\n</Piece>\n</PolyData>\n</VTKFile>\n")


def _write_array(fh, values: np.ndarray, vtk_type: str, name: str, extra: str = "") -> None:
    values = np.asarray(values)
    table = values.reshape(-1, 1) if values.ndim == 1 else values
    components = table.shape[1]
    if components > 1:
        extra += f' NumberOfComponents="{components}"'
    fh.write(f'<DataArray type="{vtk_type}" Name={quoteattr(name)}{extra} format="ascii">\n')
    value_format = "%d" if vtk_type.startswith("Int") else _FLOAT
    for text in format_rows(table, " ".join([value_format] * components) + "\n"):
        fh.write(text)
    fh.write("</DataArray>\n")


def _write_pvd(path: str, datasets: list[tuple[float, str]]) -> None:
    rows = "".join(f'<DataSet timestep="{time!r}" group="" part="0" file={quoteattr(file)}/>\n'
                   for time, file in datasets)
    try:
        with open(path, "w", encoding="utf-8") as fh:
            fh.write(_XML_HEADER + '<VTKFile type="Collection" version="0.1" '
                     'byte_order="LittleEndian">\n<Collection>\n' + rows
                     + "</Collection>\n</VTKFile>\n")
    except OSError as exc:
        raise InputError(f"{path}: cannot write: {exc.strerror or exc}") from None


def read_vtp(path: str | os.PathLike) -> dict[str, np.ndarray | float]:
    """Read back a ``.vtp`` written by :func:`write_vtk`, for round-trip checks.

    Returns ``positions`` ``(N, 3)``, every point-data array by name (``id``, ``species``,
    ``radius`` and, when written, ``velocity`` ``(N, 3)``) and ``time`` when the file has a
    ``TimeValue``. Only ASCII data arrays are understood.
    """
    path = os.fspath(path)
    try:
        root = ET.parse(path).getroot()
    except OSError as exc:
        raise InputError(f"{path}: cannot read: {exc.strerror or exc}") from None
    except ET.ParseError as exc:
        raise InputError(f"{path}:{exc.position[0]}: malformed XML ({exc})") from None
    piece = root.find("PolyData/Piece")
    if root.tag != "VTKFile" or root.get("type") != "PolyData" or piece is None:
        raise InputError(f"{path}: not a VTK PolyData file (no VTKFile/PolyData/Piece)")
    try:
        n = int(piece.get("NumberOfPoints", ""))
    except ValueError:
        raise InputError(f"{path}: Piece has no valid NumberOfPoints") from None
    points = piece.find("Points/DataArray")
    if points is None:
        raise InputError(f"{path}: Piece has no Points DataArray")
    result: dict[str, np.ndarray | float] = {"positions": _read_array(path, points, n)}
    for element in piece.findall("PointData/DataArray"):
        result[element.get("Name", "")] = _read_array(path, element, n)
    time = root.find("PolyData/FieldData/DataArray[@Name='TimeValue']")
    if time is not None:
        result["time"] = float(_read_array(path, time, 1)[0])
    return result


def _read_array(path: str, element: ET.Element, n_tuples: int) -> np.ndarray:
    """An ASCII DataArray as ``(n_tuples,)`` or ``(n_tuples, components)``, checking its size."""
    name = element.get("Name", "(unnamed)")
    if element.get("format") != "ascii":
        raise InputError(f"{path}: DataArray {name}: only format=\"ascii\" is read, "
                         f"found {element.get('format')!r}")
    dtype = _DTYPES.get(element.get("type", ""))
    if dtype is None:
        raise InputError(f"{path}: DataArray {name}: unsupported type {element.get('type')!r}")
    try:
        components = int(element.get("NumberOfComponents", "1"))
    except ValueError:
        raise InputError(f"{path}: DataArray {name}: invalid NumberOfComponents") from None
    tokens = (element.text or "").split()
    if len(tokens) != n_tuples * components:
        raise InputError(f"{path}: DataArray {name} has {len(tokens)} values, "
                         f"expected {n_tuples} x {components}")
    try:
        values = np.array(tokens, dtype=dtype)
    except ValueError:
        raise InputError(f"{path}: DataArray {name}: non-numeric value") from None
    return values.reshape(n_tuples, components) if components > 1 else values
