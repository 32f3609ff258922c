"""Whole files or none: every output is written to a temporary file beside its target and
moved into place, so a reader (or a crash) never sees half of one. And output folders checked
before any work (:func:`check_out_dir`, :func:`make_out_dir`), so that one that cannot be made
is an input error naming the option, not a traceback after the work.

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
import tempfile
from contextlib import contextmanager
from pathlib import Path

import numpy as np


@contextmanager
def atomic_path(path: str | os.PathLike, suffix: str = ""):
    """A temporary path beside ``path`` (hidden, ending in ``suffix`` for writers that insist on
    theirs) to write the file to: moved onto ``path`` when the block ends without an error, and
    gone in any case (an error, Ctrl-C)."""
    path = Path(path)
    tmp = path.with_name(f".{path.name}.tmp{suffix}")
    try:
        yield tmp
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


def write_bytes(path: str | os.PathLike, data: bytes) -> None:
    with atomic_path(path) as tmp:
        tmp.write_bytes(data)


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
    with atomic_path(path, ".npz") as tmp:          # (numpy adds .npz to a name without it)
        np.savez_compressed(tmp, **arrays)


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


def check_out_dir(path: str | os.PathLike, option: str = "--out") -> Path:
    """Refuse, before any work, an output folder that cannot be made: a file in its place or
    on its path, or a nearest existing folder we may not write in. Returns it as a Path."""
    from siloflow.errors import InputError

    path = Path(path)
    try:
        return _checked_out_dir(path, option)
    except OSError as exc:          # a name too long for the file system, an unreadable parent, ...
        raise InputError(f"{option} {path}: cannot use it ({exc.strerror or exc})") from None


def _checked_out_dir(path: Path, option: str) -> Path:
    from siloflow.errors import InputError

    if path.exists():
        if not path.is_dir():
            raise InputError(f"{option} {path}: exists and is not a directory")
        if not os.access(path, os.W_OK | os.X_OK):
            raise InputError(f"{option} {path}: cannot write in this directory (permission denied)")
        why = _unwritable(path)
        if why:
            raise InputError(f"{option} {path}: cannot write a file in this directory ({why})")
        return path
    parent = path.absolute().parent
    while not parent.exists():
        parent = parent.parent
    if not parent.is_dir():
        raise InputError(f"{option} {path}: cannot create it: {parent} is a file, not a directory")
    if not os.access(parent, os.W_OK | os.X_OK):
        raise InputError(f"{option} {path}: cannot create it: no permission to write in {parent}")
    why = _unwritable(parent)
    if why:
        raise InputError(f"{option} {path}: cannot create it: cannot write a file in {parent} ({why})")
    return path


def _unwritable(folder: Path) -> str | None:
    """Why no file can be written in ``folder``, or None. Permissions say yes to root everywhere:
    a file made and dropped at once (unnamed where the file system allows) finds what they do
    not (/proc, a read-only file system, one out of inodes; a full disk is check_room's)."""
    try:
        tempfile.TemporaryFile(dir=folder).close()
    except OSError as exc:
        return exc.strerror or str(exc)
    return None


def make_out_dir(path: str | os.PathLike, option: str = "--out") -> Path:
    """``mkdir -p`` of an output folder, with what stops it (see :func:`check_out_dir`, or a
    read-only file system) as an InputError naming ``option`` instead of a traceback."""
    from siloflow.errors import InputError

    path = check_out_dir(path, option)
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise InputError(f"{option} {path}: cannot create it ({exc.strerror or exc})") from None
    return path


def check_out_file(path: str | os.PathLike, option: str = "--out") -> Path:
    """As :func:`check_out_dir`, for an output file: its folder must be one we can make."""
    from siloflow.errors import InputError

    path = Path(path)
    if path.is_dir():
        raise InputError(f"{option} {path}: is a directory; give a file name")
    try:
        check_out_dir(path.parent, option)
    except InputError as exc:       # what is wrong with its folder, named after the file
        raise InputError(f"{option} {path}: cannot write it: {str(exc).removeprefix(option + ' ')}") from None
    return path
