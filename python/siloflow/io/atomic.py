"""Whole files or none: every output is written to a temporary file beside its target and
moved into place, so a reader (or a crash) never sees half of one.

    >>> import tempfile, pathlib
    >>> out = pathlib.Path(tempfile.mkdtemp()) / "summary.json"
    >>> write_json(out, {"discharge": 1.5, "bad": float("nan")})
    >>> out.read_text()
    '{\\n "discharge": 1.5,\\n "bad": null\\n}\\n'
"""

from __future__ import annotations

import json
import math
import os
from pathlib import Path

import numpy as np


def _tmp(path: Path) -> Path:
    return path.with_name(f".{path.name}.tmp")


def write_bytes(path: str | os.PathLike, data: bytes) -> None:
    path = Path(path)
    tmp = _tmp(path)
    try:
        tmp.write_bytes(data)
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


def write_text(path: str | os.PathLike, text: str) -> None:
    write_bytes(path, text.encode("utf-8"))


def json_safe(value):
    """``value`` with non-finite floats as None and numpy scalars/arrays as plain Python, so
    that the JSON is valid (bare NaN and Infinity are not JSON)."""
    if isinstance(value, dict):
        return {str(k): json_safe(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [json_safe(v) for v in value]
    if isinstance(value, np.ndarray):
        return json_safe(value.tolist())
    if isinstance(value, (np.integer, np.bool_)):
        return value.item()
    if isinstance(value, (float, np.floating)):
        value = float(value)
        return value if math.isfinite(value) else None
    if isinstance(value, Path):
        return str(value)
    return value


def json_text(data) -> str:
    """``data`` as JSON text (non-finite floats as null), for writing later."""
    return json.dumps(json_safe(data), indent=1, allow_nan=False) + "\n"


def write_json(path: str | os.PathLike, data) -> None:
    write_text(path, json_text(data))


def write_npz(path: str | os.PathLike, arrays: dict) -> None:
    path = Path(path)
    tmp = path.with_name(f".{path.stem}.tmp.npz")
    try:
        np.savez_compressed(tmp, **arrays)
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


def room(path: str | os.PathLike) -> float:
    """Bytes that can still be written to the file ``path`` (existing or not): the smaller of
    the free space of its file system and what the file-size limit (``ulimit -f``) leaves."""
    import resource

    path = Path(path)
    st = os.statvfs(path.parent)
    free = float(st.f_bavail) * st.f_frsize
    limit = resource.getrlimit(resource.RLIMIT_FSIZE)[0]
    if limit != resource.RLIM_INFINITY:
        size = path.stat().st_size if path.exists() else 0
        free = min(free, float(limit - size))
    return free
