"""Scenario sources: built-in names or TOML paths, read, overridden and validated.

    >>> from siloflow.scenario import builtin_names, load_scenario
    >>> "void-silo" in builtin_names()
    True
    >>> load_scenario("void-silo", ["seed=7"]).seed
    7
"""

from __future__ import annotations

import tomllib
from importlib import resources
from pathlib import Path
from typing import Any

from siloflow.errors import InputError
from siloflow.scenario.overrides import apply_overrides, parse_override
from siloflow.scenario.schema import Scenario, validate


def builtin_dir():
    return resources.files("siloflow.scenario") / "builtin"


def builtin_names() -> list[str]:
    return sorted(p.name[:-5] for p in builtin_dir().iterdir() if p.name.endswith(".toml"))


def read_toml(text: str, source: str) -> dict[str, Any]:
    # Windows editors (Notepad) start UTF-8 files with a byte-order mark, which TOML forbids
    # but which says nothing: read past it
    text = text.removeprefix("\ufeff")
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise InputError(f"{source}: malformed TOML: {exc}") from None


def builtin_over_folder(name_or_path: str, path: Path | None = None) -> bool:
    """Whether ``name_or_path`` is a built-in's name and ``path`` (default: it, here) a folder:
    a folder of that name (a run's --out, say) is no scenario, so the built-in is meant."""
    path = Path(name_or_path) if path is None else path
    return path.is_dir() and "/" not in name_or_path and (builtin_dir() / f"{name_or_path}.toml").is_file()


def _read_source(name_or_path: str) -> tuple[str, str]:
    """Text and display name of a scenario given by built-in name or path."""
    path = Path(name_or_path)
    builtin = builtin_dir() / f"{name_or_path}.toml"
    if builtin_over_folder(name_or_path):
        return builtin.read_text(encoding="utf-8"), f"{name_or_path} (built-in)"
    if path.is_dir():
        raise InputError(f"{path}: is a directory, not a scenario file")
    if path.suffix == ".toml" or path.exists() or "/" in name_or_path:
        try:
            return path.read_text(encoding="utf-8"), str(path)
        except FileNotFoundError:
            raise InputError(f"{path}: no such scenario file") from None
        except (OSError, UnicodeDecodeError) as exc:
            raise InputError(f"{path}: cannot read: {exc}") from None
    if builtin.is_file():
        return builtin.read_text(encoding="utf-8"), f"{name_or_path} (built-in)"
    raise InputError(
        f"{name_or_path!r} is neither a scenario file nor a built-in scenario "
        f"(built-ins: {', '.join(builtin_names())})")


def load_scenario(name_or_path: str, overrides: list[str] | tuple[str, ...] = ()) -> Scenario:
    """Read, override and validate a scenario; raises InputError naming the source and keys."""
    text, source = _read_source(name_or_path)
    data = read_toml(text, source)
    file_fill = isinstance(data.get("container"), dict) and "fill_height" in data["container"]
    set_keys = {".".join(parse_override(o)[0]) for o in overrides}
    if overrides:
        data = Scenario.forget_derived(data, set_keys)
    data = apply_overrides(data, list(overrides), source)
    if "name" not in data:
        data["name"] = Path(name_or_path).stem
    start = data.get("particles", {}).get("from") if isinstance(data.get("particles"), dict) else None
    start_set = "particles.from" in set_keys
    if isinstance(start, str) and not start_set and not Path(start).is_absolute() and Path(name_or_path).is_file():
        # Paths inside a scenario file are relative to the file, as in LAMMPS include files;
        # a --set path is the command line's, relative to the current folder.
        data["particles"]["from"] = str(Path(name_or_path).parent / start)
    # A fill height counts for a start state given with it: both in the file, or on the command
    # line. A file's fill height with a --set particles.from was written for the file's own
    # packing or pour (every built-in's), not for this bed, whose height it then takes.
    fill_given = "container.fill_height" in set_keys or (file_fill and not start_set)
    return validate(data, source, fill_height_given=fill_given)
