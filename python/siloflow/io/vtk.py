"""VTK XML PolyData for ParaView and OVITO: one ``.vtp`` per frame plus a ``.pvd`` collection.

ParaView and OVITO do not read H5MD, so runs export this on request. Each particle is a
vertex cell (ParaView needs one to draw points); ``Radius`` sizes the particles in ParaView's
Point Gaussian view and OVITO, and ``Velocity`` is the name OVITO maps to its velocity
property. The frame's time is in the ``.pvd`` (``timestep``), not in a ``<FieldData>`` block:
OVITO 3.17 reads such a file as empty. ``binary=True`` writes the arrays as base64-encoded
binary (little-endian, UInt64 size headers; OVITO does not read raw appended data): exact to
the last bit and about four times faster to write, at about the size of the ASCII files, whose
12 significant digits stay inspectable (the default).

    >>> pvd = write_vtk(traj, "runs/void-silo/vtk")   # doctest: +SKIP
"""

from __future__ import annotations

import base64
import contextlib
import os
import re
import shutil
import tempfile
import xml.etree.ElementTree as ET
from typing import Iterable
from xml.sax.saxutils import quoteattr

import numpy as np

from siloflow.errors import InputError
from siloflow.interrupt import check_requested, deferred_interrupt
from siloflow.io.lammps_dump import format_rows
from siloflow.io.trajectory import Frame

_FLOAT = "%.12g"
_XML_HEADER = '<?xml version="1.0"?>\n'
_DTYPES = {"Int32": np.int32, "Int64": np.int64, "Float32": np.float32, "Float64": np.float64}


def write_vtk(frames: Iterable[Frame], directory: str | os.PathLike, name: str = "frame", *,
              binary: bool = False) -> str:
    """Write ``{name}_{k:05d}.vtp`` per frame and ``{name}.pvd`` listing them; returns the pvd path.

    Only present (non-NaN) particles are written. 2D frames ``(x, z)`` become points
    ``(x, 0, z)`` so the vertical axis is z in both dimensions. The collection gives each
    dataset ``timestep = frame.time``, which drives ParaView's and OVITO's time controls.

    Whole export or none: the files are written into a hidden staging folder inside
    ``directory`` and moved into place only once every frame is written (the ``.vtp`` files
    first, the ``.pvd`` last), then the ``{name}_*.vtp`` of an earlier, longer export are
    removed. An error or Ctrl-C before that leaves ``directory`` as it was.

        >>> import tempfile
        >>> out = tempfile.mkdtemp()
        >>> def frames():
        ...     yield Frame(step=0, time=0.0, positions=np.zeros((1, 2)), ids=np.array([1]),
        ...                 species=np.array([0]), box=np.tile([0.0, 1.0], (2, 1)))
        ...     raise RuntimeError("source gone")
        >>> write_vtk(frames(), out)
        Traceback (most recent call last):
        RuntimeError: source gone
        >>> os.listdir(out)
        []
    """
    directory = os.fspath(directory)
    try:
        os.makedirs(directory, exist_ok=True)
        staging = tempfile.mkdtemp(prefix=".siloflow-vtk-", dir=directory)
    except OSError as exc:
        raise InputError(f"{directory}: cannot write: {exc.strerror or exc}") from None
    try:
        datasets = []
        for k, frame in enumerate(frames):
            check_requested()                # (h5py's reads may swallow the KeyboardInterrupt itself)
            file = f"{name}_{k:05d}.vtp"
            _write_vtp(os.path.join(staging, file), frame, binary)
            datasets.append((float(frame.time), file))
        _write_pvd(os.path.join(staging, f"{name}.pvd"), datasets)
        _commit(staging, directory, [file for _, file in datasets] + [f"{name}.pvd"],
                _stale_frames(directory, name, {file for _, file in datasets}))
    finally:
        shutil.rmtree(staging, ignore_errors=True)
    return os.path.join(directory, f"{name}.pvd")


def _stale_frames(directory: str, name: str, keep: set[str]) -> list[str]:
    """The ``{name}_NNNNN.vtp`` files in ``directory`` that are not in ``keep``."""
    pattern = re.compile(re.escape(name) + r"_\d{5,}\.vtp")
    return sorted(entry.name for entry in os.scandir(directory)
                  if pattern.fullmatch(entry.name) and entry.name not in keep
                  and entry.is_file(follow_symlinks=False))


def _commit(staging: str, directory: str, files: list[str], stale: list[str]) -> None:
    """Move ``files`` from ``staging`` into ``directory`` in order, then remove ``stale``;
    on any failure put back what was there before, so that ``directory`` is unchanged."""
    backup = os.path.join(staging, ".previous")
    saved: list[str] = []    # files of directory kept in backup, to put back on failure
    placed: list[str] = []   # files moved into directory that were not there before
    with deferred_interrupt():      # quick, and one stopped half-way would leave a mix of two exports
        try:
            os.mkdir(backup)
            for file in files:
                target = os.path.join(directory, file)
                if os.path.lexists(target):
                    try:
                        os.link(target, os.path.join(backup, file), follow_symlinks=False)
                    except OSError:   # no hard links on this file system
                        shutil.copy2(target, os.path.join(backup, file), follow_symlinks=False)
                    saved.append(file)
                else:
                    placed.append(file)
                os.replace(os.path.join(staging, file), target)
            for file in stale:
                os.replace(os.path.join(directory, file), os.path.join(backup, file))
                saved.append(file)
        except BaseException as exc:
            for file in placed:
                with contextlib.suppress(OSError):
                    os.unlink(os.path.join(directory, file))
            for file in saved:
                with contextlib.suppress(OSError):
                    os.replace(os.path.join(backup, file), os.path.join(directory, file))
            if isinstance(exc, OSError):
                raise InputError(f"{directory}: cannot write: {exc.strerror or exc}") from None
            raise


def _pad3(values: np.ndarray) -> np.ndarray:
    """``(x, z)`` rows as ``(x, 0, z)``; 3D rows unchanged."""
    if values.shape[1] == 3:
        return values
    padded = np.zeros((len(values), 3))
    padded[:, [0, 2]] = values
    return padded


def _write_vtp(path: str, frame: Frame, binary: bool) -> None:
    keep = frame.present
    n = int(keep.sum())
    arrays = [("PointData", "id", "Int64", np.asarray(frame.ids)[keep]),
              ("PointData", "species", "Int32", np.asarray(frame.species)[keep]),
              ("PointData", "Radius", "Float64", frame.radii()[keep])]
    if frame.velocities is not None:
        arrays.append(("PointData", "Velocity", "Float64", _pad3(frame.velocities[keep])))
    arrays += [("Points", "Points", "Float64", _pad3(frame.positions[keep])),
               ("Verts", "connectivity", "Int64", np.arange(n, dtype=np.int64)),
               ("Verts", "offsets", "Int64", np.arange(1, n + 1, dtype=np.int64))]
    try:
        fh = open(path, "wb")
    except OSError as exc:
        raise InputError(f"{path}: cannot write: {exc.strerror or exc}") from None
    section = None
    with fh:
        header = ' header_type="UInt64"' if binary else ""
        fh.write((_XML_HEADER + f'<VTKFile type="PolyData" version="1.0" byte_order="LittleEndian"{header}>\n'
                  f'<PolyData>\n<Piece NumberOfPoints="{n}" NumberOfVerts="{n}" '
                  'NumberOfLines="0" NumberOfStrips="0" NumberOfPolys="0">\n').encode())
        for where, array_name, vtk_type, values in arrays:
            if where != section:
                if section is not None:
                    fh.write(f"</{section}>\n".encode())
                fh.write(('<PointData Scalars="species">\n' if where == "PointData" else f"<{where}>\n").encode())
                section = where
            values = np.ascontiguousarray(values, dtype=np.dtype(_DTYPES[vtk_type]).newbyteorder("<"))
            components = 1 if values.ndim == 1 else values.shape[1]
            attrs = f'type="{vtk_type}" Name={quoteattr(array_name)}'
            if components > 1:
                attrs += f' NumberOfComponents="{components}"'
            if binary:
                raw = values.tobytes()
                fh.write(f'<DataArray {attrs} format="binary">'.encode()
                         + base64.b64encode(np.array([len(raw)], dtype="<u8").tobytes() + raw) + b"</DataArray>\n")
            else:
                fh.write(f'<DataArray {attrs} format="ascii">\n'.encode())
                table = values.reshape(-1, 1) if values.ndim == 1 else values
                row = " ".join(["%d" if vtk_type.startswith("Int") else _FLOAT] * components) + "\n"
                for text in format_rows(table, row):
                    fh.write(text.encode("ascii"))
                fh.write(b"</DataArray>\n")
        fh.write(f"</{section}>\n</Piece>\n</PolyData>\n</VTKFile>\n".encode())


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

    Returns ``positions`` ``(N, 3)`` and every point-data array by name (``id``, ``species``,
    ``Radius`` and, when written, ``Velocity`` ``(N, 3)``), from ASCII or base64 binary arrays.
    """
    path = os.fspath(path)
    try:
        root = ET.parse(path).getroot()
    except OSError as exc:
        raise InputError(f"{path}: cannot read: {exc.strerror or exc}") from None
    except ET.ParseError as exc:
        raise InputError(f"{path}:{exc.position[0]}: malformed XML ({exc})") from None
    header = np.dtype("<u8") if root.get("header_type") == "UInt64" else np.dtype("<u4")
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
    result: dict[str, np.ndarray | float] = {"positions": _read_array(path, points, n, header)}
    for element in piece.findall("PointData/DataArray"):
        result[element.get("Name", "")] = _read_array(path, element, n, header)
    return result


def _read_array(path: str, element: ET.Element, n_tuples: int, header=np.dtype("<u4")) -> np.ndarray:
    """A DataArray as ``(n_tuples,)`` or ``(n_tuples, components)``, checking its size."""
    name = element.get("Name", "(unnamed)")
    if element.get("format") not in ("ascii", "binary"):
        raise InputError(f"{path}: DataArray {name}: only ascii and binary (base64) arrays are read, "
                         f"found {element.get('format')!r}")
    dtype = _DTYPES.get(element.get("type", ""))
    if dtype is None:
        raise InputError(f"{path}: DataArray {name}: unsupported type {element.get('type')!r}")
    try:
        components = int(element.get("NumberOfComponents", "1"))
    except ValueError:
        raise InputError(f"{path}: DataArray {name}: invalid NumberOfComponents") from None
    if element.get("format") == "binary":
        try:
            raw = base64.b64decode((element.text or "").strip(), validate=True)
        except ValueError:
            raise InputError(f"{path}: DataArray {name}: invalid base64") from None
        size = int(np.frombuffer(raw[:header.itemsize], header)[0]) if len(raw) >= header.itemsize else -1
        values = np.frombuffer(raw[header.itemsize:header.itemsize + max(size, 0)], np.dtype(dtype).newbyteorder("<"))
        if size < 0 or values.size != n_tuples * components:
            raise InputError(f"{path}: DataArray {name}: binary data does not hold {n_tuples} x {components} values")
        return values.reshape(n_tuples, components) if components > 1 else values
    tokens = (element.text or "").split()
    if len(tokens) != n_tuples * components:
        raise InputError(f"{path}: DataArray {name} has {len(tokens)} values, "
                         f"expected {n_tuples} x {components}")
    try:
        values = np.array(tokens, dtype=dtype)
    except ValueError:
        raise InputError(f"{path}: DataArray {name}: non-numeric value") from None
    return values.reshape(n_tuples, components) if components > 1 else values
