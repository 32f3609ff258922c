"""``--set KEY=VALUE`` overrides: dotted keys of the scenario file, values read as TOML (an
inline table sets the keys it names, as their dotted keys would)."""

from __future__ import annotations

import tomllib
from typing import Any

from pydantic import BaseModel

from siloflow.errors import InputError
from siloflow.scenario.schema import Scenario


def parse_override(text: str) -> tuple[list[str], Any]:
    """``'spot.radius=2.5'`` -> (['spot', 'radius'], 2.5); the value is read as a TOML value,
    and as a plain string if it is not one (so ``model=spot`` needs no quotes)."""
    key, sep, raw = text.partition("=")
    key = key.strip()
    if not sep or not key:
        raise InputError(f"--set {text!r}: expected KEY=VALUE, e.g. --set container.width=40")
    try:
        value = tomllib.loads(f"v = {raw.strip()}")["v"]
    except tomllib.TOMLDecodeError:
        value = raw.strip()
    parts = key.split(".")
    if any(not p for p in parts):
        raise InputError(f"--set {text!r}: {key!r} is not a dotted key")
    return parts, value


def is_value_key(parts: list[str]) -> bool:
    """Whether a dotted prefix names a plain value (not a table) of the schema."""
    model: type[BaseModel] = Scenario
    for part in parts:
        field = model.model_fields.get("from_" if part == "from" else part)
        if field is None:
            return False  # unknown keys are reported by validation, with the allowed ones
        if not (isinstance(field.annotation, type) and issubclass(field.annotation, BaseModel)):
            return True
        model = field.annotation
    return False


def apply_overrides(data: dict[str, Any], overrides: list[str], source: str = "the scenario") -> dict[str, Any]:
    """Set each ``KEY=VALUE`` in ``data`` (parsed TOML of ``source``, named in messages)."""
    for text in overrides:
        parts, value = parse_override(text)
        table = data
        for depth, part in enumerate(parts[:-1]):
            prefix = ".".join(parts[:depth + 1])
            if is_value_key(parts[:depth + 1]):
                raise InputError(f"--set {text!r}: {prefix} is a value, not a table")
            got = table.setdefault(part, {})
            # a table of the schema that the file gave as something else: that is the file's error
            if isinstance(got, list) and all(isinstance(t, dict) for t in got):
                raise InputError(f"--set {text!r}: {source} gives {prefix} as an array of tables ([[{prefix}]]); "
                                 f"it is one table, [{prefix}]")
            if not isinstance(got, dict):
                raise InputError(f"--set {text!r}: {source} gives {prefix} as a value ({got!r}), not a table")
            table = got
        old = table.get(parts[-1])
        if isinstance(value, dict) and isinstance(old, dict):
            _merge(old, value)   # {width=3} sets container.width: the table's other keys stay
        else:
            table[parts[-1]] = value
    return data


def _merge(table: dict[str, Any], value: dict[str, Any]) -> None:
    """Set the keys of the inline table ``value`` in ``table``, nested tables key by key."""
    for k, v in value.items():
        if isinstance(v, dict) and isinstance(table.get(k), dict):
            _merge(table[k], v)
        else:
            table[k] = v
