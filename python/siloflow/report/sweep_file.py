"""Sweep files: a base scenario and what to vary, expanded into named variants.

A sweep file is TOML, checked as strictly as a scenario (unknown keys and wrong types are
errors naming the key)::

    scenario = "dem-quick"        # a built-in name, or a path relative to this file
    mode = "product"              # every combination of the [vary] lists; "zip": element-wise
    seeds = 2                     # seeds 1..2 (or a list, [4, 7]): replicates of every point
    analyze = false               # also run `siloflow analyze` (no figures) on every variant

    [set]                         # fixed overrides for every variant, as with --set
    "run.duration" = 4.0

    [vary]                        # dotted scenario keys; a list, or a range {start, stop, num}
    "orifice.width" = [3.0, 4.0, 5.0]
    "dem.mu" = {start = 0.3, stop = 0.7, num = 3}    # inclusive, like numpy.linspace

Keys may be quoted dotted keys or TOML tables (``[vary.orifice] width = [...]``). Each variant
is the base scenario with ``--set``-style overrides: the fixed ones, then its own values. A sweep
has at most :data:`MAX_VARIANTS` variants (the product of the lists' lengths, or their common
length for "zip", times the seeds), counted before any is made.

    >>> spec = parse_sweep('scenario = "void-quick"\\nseeds = 2\\n[vary]\\n"orifice.width" = [2.0, 4]')
    >>> [v.name for v in variants(spec)]
    ['orifice.width=2_seed=1', 'orifice.width=2_seed=2', 'orifice.width=4_seed=1', 'orifice.width=4_seed=2']
"""

from __future__ import annotations

import hashlib
import itertools
import math
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Any, Literal, Union

import numpy as np
import tomli_w
from pydantic import BaseModel, ConfigDict, Field, ValidationError

from siloflow.errors import InputError
from siloflow.scenario import load_scenario, read_toml
from siloflow.scenario.files import builtin_over_folder
from siloflow.scenario.overrides import is_value_key
from siloflow.scenario.schema import toml_text

Scalar = Union[bool, int, float, str]  # bool first: pydantic's strict union keeps TOML's types

#: Variants a sweep may have: beyond, listing them alone takes minutes and gigabytes (three ranges of
#: 10,000, 10,000 and 1,000 values are 1e11), and running them a lifetime.
MAX_VARIANTS = 100_000


class Range(BaseModel):
    """``{start, stop, num}``: ``num`` values from start to stop inclusive (``log``: geometric)."""

    model_config = ConfigDict(extra="forbid", strict=True)
    start: float
    stop: float
    num: Annotated[int, Field(ge=1, le=10_000)]
    log: bool = False

    def values(self) -> list:
        if self.log and not (self.start > 0 and self.stop > 0):
            raise ValueError("log ranges need start > 0 and stop > 0")
        xs = (np.geomspace if self.log else np.linspace)(self.start, self.stop, self.num)
        # whole numbers stay integers, but only where a float holds them exactly (|x| < 2**53):
        # beyond, they would be ints too large for the table's int64 columns (parquet fails)
        ints = (all(float(v).is_integer() for v in (self.start, self.stop)) and np.all(xs == np.round(xs))
                and np.all(np.abs(xs) < 2.0 ** 53))
        # 12 significant digits: 0.1 steps stay 0.3, not 0.30000000000000004, in names and files
        return [int(round(x)) for x in xs] if ints else [float(f"{x:.12g}") for x in xs]


class SweepSpec(BaseModel):
    """A parsed sweep file (:func:`read_sweep`); ``vary`` and ``set`` flattened to dotted keys."""

    model_config = ConfigDict(extra="forbid", strict=True)
    name: str = "sweep"
    description: str = ""
    scenario: str
    mode: Literal["product", "zip"] = "product"
    seeds: Annotated[int, Field(ge=1, le=100_000)] | list[Annotated[int, Field(ge=0, lt=2**63)]] | None = None
    analyze: bool = False
    set: dict[str, Scalar | list[Scalar]] = {}
    vary: dict[str, Annotated[list[Scalar], Field(min_length=1)] | Range] = {}
    base_dir: str = Field(default=".", exclude=True)  # where relative scenario paths start

    @property
    def seed_list(self) -> list[int] | None:
        if self.seeds is None:
            return None
        return list(range(1, self.seeds + 1)) if isinstance(self.seeds, int) else list(self.seeds)

    @property
    def base(self) -> str:
        """The base scenario: a path (relative to the sweep file) where one exists or the name looks
        like one, else the name as given (a built-in, or load_scenario's message listing them)."""
        return base_scenario(self.scenario, self.base_dir)

    def axes(self) -> dict[str, list]:
        """Every varied key and its values, ranges expanded."""
        return {k: (v.values() if isinstance(v, Range) else list(v)) for k, v in self.vary.items()}

    def axis_lengths(self) -> dict[str, int]:
        """How many values every varied key has (ranges not expanded)."""
        return {k: (v.num if isinstance(v, Range) else len(v)) for k, v in self.vary.items()}

    def seed_count(self) -> int:
        """How many seeds every point runs with (1 without seeds)."""
        return 1 if self.seeds is None else (self.seeds if isinstance(self.seeds, int) else len(self.seeds))

    def variant_count(self) -> int | None:
        """How many variants the sweep has, from the lengths alone (nothing is built); None for a
        "zip" of lists of different lengths (refused on its own)."""
        lengths = list(self.axis_lengths().values())
        if self.mode == "zip":
            if len(set(lengths)) > 1:
                return None
            points = lengths[0] if lengths else 1
        else:
            points = math.prod(lengths)
        return points * self.seed_count()

    def count_problem(self) -> str | None:
        """Why a sweep of more than :data:`MAX_VARIANTS` variants is refused, or None."""
        n = self.variant_count()
        if n is None or n <= MAX_VARIANTS:
            return None
        counts = [f"{k}: {m:,}" for k, m in self.axis_lengths().items()]
        how = " x ".join(counts) if self.mode == "product" else f"zipped {', '.join(counts)}"
        if self.seeds is not None:
            how += f" x seeds: {self.seed_count():,}"
        return (f"vary: {n:,} variants ({how}), more than the {MAX_VARIANTS:,} a sweep may have; "
                "vary fewer values, or split the sweep into several files")

    def record(self) -> dict:
        """The sweep as the manifest records it."""
        return {"name": self.name, "scenario": self.base, "mode": self.mode, "seeds": self.seed_list,
                "analyze": self.analyze, "set": self.set, "vary": self.axes()}


def base_scenario(scenario: str, base_dir: str | Path = ".") -> str:
    """:attr:`SweepSpec.base` of a sweep file's ``scenario`` in ``base_dir``."""
    path = Path(scenario)
    if not path.is_absolute():
        path = (Path(base_dir) / path).resolve()
    if builtin_over_folder(scenario, path):    # as siloflow run takes it: a run's --out is no scenario
        return scenario
    if path.exists() or path.suffix == ".toml" or "/" in scenario:
        return str(path)
    return scenario


def base_problems(scenario: str, overrides: list[str] | tuple[str, ...]) -> list[str]:
    """What is wrong with the base scenario under the ``[set]`` overrides, one line per problem
    (the scenario's own lines: every one of them at once), or nothing."""
    try:
        load_scenario(scenario, overrides)
    except InputError as exc:
        source, lines = getattr(exc, "problems", (None, None))
        if lines is None:                  # not the scenario's values: no such file, malformed TOML, ...
            return [f"{BASE}: {exc}"]
        return [f"{BASE}: {source}: {line}" for line in lines]
    return []


#: How a problem of the base scenario under ``[set]`` starts, in a sweep file's message.
BASE = "the base scenario with [set]"


@dataclass(frozen=True)
class Variant:
    """One point of the sweep: its values of the varied keys, its name and its overrides."""

    name: str
    values: dict            # dotted key -> value, in the sweep file's order; "seed" last if seeded
    overrides: tuple[str, ...]


def flatten(table: dict, leaf=lambda v: not isinstance(v, dict)) -> dict[str, Any]:
    """``{"orifice": {"width": [1]}}`` -> ``{"orifice.width": [1]}``; ``leaf`` says where to stop."""
    out: dict[str, Any] = {}
    for key, value in table.items():
        if not leaf(value):
            for sub, v in flatten(value, leaf).items():
                out[f"{key}.{sub}"] = v
        else:
            out[key] = value
    return out


def _is_range(value) -> bool:
    return isinstance(value, dict) and "start" in value


UNION_MEMBERS = ("Range", "int", "float", "str", "bool", "constrained-int")


def _key_path(err: dict) -> tuple:
    """An error's location as the file's keys: pydantic also names union members ('list[...]', 'Range')."""
    return tuple(p for p in err["loc"] if not (isinstance(p, str) and ("[" in p or p in UNION_MEMBERS)))


def _first_error(errors: list[dict], data: dict) -> dict:
    """The error to report: a value that fails every member of a union fails each of them; report
    the member the user meant (a range for a table, a list otherwise) and the deepest key."""
    def meant(err):
        loc = err["loc"]
        if len(loc) > 2 and loc[0] == "vary":
            as_table = isinstance((data.get("vary") or {}).get(loc[1]), dict)
            return 0 if ("Range" in loc) == as_table else 1
        return 0
    return min(errors, key=lambda e: (meant(e), -len(_key_path(e))))


def _describe(err: dict, errors: list[dict]) -> str:
    loc = ".".join(map(str, _key_path(err)))
    if err["type"] == "extra_forbidden":
        return f"{loc}: unknown key"
    got = err.get("input")
    shown = "" if isinstance(got, (dict, list)) or got is None else f" (got {toml_text(got)})"
    if len(_key_path(err)) == 2 and loc.startswith("vary."):
        return f"{loc}: expected a list of values or a range {{start, stop, num}}{shown}"
    if sum(_key_path(e) == _key_path(err) for e in errors) > 1 and loc.split(".")[0] in ("vary", "set"):
        return f"{loc}: expected a number, string or boolean{shown}"
    return f"{loc}: {err['msg']}{shown}"


def _problems(errors: list[dict], data: dict) -> list[str]:
    """One line per bad key (a value failing every member of a union is one problem), in order.
    A key whose table is bad is not reported again for what lies inside it."""
    groups: dict[tuple, list[dict]] = {}
    for err in errors:
        path = _key_path(err)
        key = path[:2] if path[:1] in (("vary",), ("set",)) else path   # vary.KEY, set.KEY: one problem each
        groups.setdefault(key, []).append(err)
    return [_describe(_first_error(group, data), group) for group in groups.values()]


def refuse(source: str, problems: list[str]) -> None:
    """Raise one InputError for every problem found (the scenario's format: a count, one a line)."""
    if len(problems) == 1:
        raise InputError(f"{source}: {problems[0]}")
    raise InputError(f"{source}: {len(problems)} problems:\n" + "\n".join(f"  {p}" for p in problems))


def parse_sweep(text: str, source: str = "sweep", base_dir: str | Path = ".") -> SweepSpec:
    """Validate a sweep file's text; raises InputError naming the file and every bad key."""
    data = read_toml(text, source)
    for section in ("vary", "set"):
        if isinstance(data.get(section), dict):
            data[section] = flatten(data[section], leaf=lambda v: not isinstance(v, dict) or
                                    (section == "vary" and _is_range(v)))
    data.setdefault("name", Path(source).stem if source != "sweep" else "sweep")
    problems = ["base_dir: unknown key"] if "base_dir" in data else []
    for section in ("vary", "set"):
        for key in data.get(section) if isinstance(data.get(section), dict) else ():
            parts = key.split(".")
            if key in ("name", "description"):
                problems.append(f"{section}.{key}: set by the sweep (each variant is named for its values)")
            elif not is_value_key(parts) or is_value_key(parts[:-1]):  # exactly a value, not inside one
                problems.append(f"{section}.{key}: not a scenario key (a dotted key such as "
                                f"orifice.width; see `siloflow scenarios --show NAME`)")
    bad_set = {p.split(":")[0][len("set."):] for p in problems if p.startswith("set.")}
    spec = None
    try:
        spec = SweepSpec.model_validate({**data, "base_dir": str(base_dir)})
    except ValidationError as exc:
        problems += _problems(exc.errors(), data)
        bad_set |= {str(e["loc"][1]) for e in exc.errors() if e["loc"][:1] == ("set",) and len(e["loc"]) > 1}
    if spec is not None:
        problems += _spec_problems(spec)
    if isinstance(data.get("scenario"), str):
        # the base with the [set] values that are themselves sound: its problems join the file's
        fixed = data.get("set") if isinstance(data.get("set"), dict) else {}
        problems += base_problems(base_scenario(data["scenario"], base_dir),
                                  [f"{k}={toml_value(v)}" for k, v in fixed.items() if k not in bad_set])
    if problems:
        refuse(source, problems)
    try:
        variants(spec)
    except InputError as exc:
        raise InputError(f"{source}: {exc}") from None
    return spec


def _spec_problems(spec: SweepSpec) -> list[str]:
    """The rules between a valid sweep's keys: its ranges, seeds and zipped lists."""
    problems = []
    for key, rng in spec.vary.items():
        if isinstance(rng, Range):
            try:
                rng.values()
            except ValueError as exc:
                problems.append(f"vary.{key}: {exc}")
    ranges_ok = not problems
    if "seed" in spec.vary and spec.seeds is not None:
        problems.append("seeds: give it or vary.seed, not both")
    if not spec.vary and spec.seeds is None:
        problems.append("vary: nothing to vary (give [vary] keys or seeds)")
    if spec.mode == "zip" and ranges_ok:
        lengths = {k: len(v) for k, v in spec.axes().items()}
        if len(set(lengths.values())) > 1:
            problems.append("vary: mode = \"zip\" needs lists of one length (got "
                            + ", ".join(f"{k}: {n}" for k, n in lengths.items()) + ")")
    if spec.seed_list == []:  # the product with no seed has no variant: nothing would run
        problems.append("seeds: an empty list gives no variants; give at least one seed, or leave seeds out")
    if spec.seed_list is not None and len(set(spec.seed_list)) != len(spec.seed_list):
        problems.append("seeds: repeats a seed")
    if spec.count_problem():       # counted from the lengths: nothing the size of the sweep is built
        problems.append(spec.count_problem())
    return problems


def read_sweep(path: str | Path) -> SweepSpec:
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise InputError(f"{path}: no such sweep file") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise InputError(f"{path}: cannot read: {exc}") from None
    return parse_sweep(text, str(path), base_dir=path.parent)


def toml_value(value) -> str:
    """A value as TOML text, for a ``KEY=VALUE`` override."""
    return tomli_w.dumps({"v": value})[len("v = "):].strip()


def _label(value) -> str:
    if isinstance(value, float) and value.is_integer():
        value = int(value)  # 4.0 and 4 name the same directory
    text = toml_value(value).strip('"')
    return re.sub(r"[^A-Za-z0-9.+-]+", "-", text).strip("-") or "-"


def variant_name(values: dict) -> str:
    """A directory name from the values: ``orifice.width=4_seed=2``; long ones are shortened with
    a hash of the whole, so that names stay unique and below file-system limits."""
    name = "_".join(f"{k}={_label(v)}" for k, v in values.items())
    if len(name) > 120:
        digest = hashlib.sha1(name.encode()).hexdigest()[:10]
        name = f"{name[:100]}~{digest}"
    return name


def fixed_overrides(spec: SweepSpec) -> tuple[str, ...]:
    """The ``[set]`` table as ``KEY=VALUE`` overrides."""
    return tuple(f"{k}={toml_value(v)}" for k, v in spec.set.items())


def variants(spec: SweepSpec) -> list[Variant]:
    """Every variant of the sweep, in a fixed order (the product in the file's key order, or the
    zipped points), each point repeated for every seed. InputError for more than
    :data:`MAX_VARIANTS`, before any is made."""
    if spec.count_problem():
        raise InputError(spec.count_problem())
    axes = spec.axes()
    keys = list(axes)
    if not keys:
        points = [()]
    elif spec.mode == "zip":
        points = list(zip(*axes.values()))
    else:
        points = list(itertools.product(*axes.values()))
    seeds = spec.seed_list
    fixed = fixed_overrides(spec)
    out, seen = [], {}
    for point in points:
        for seed in (seeds if seeds is not None else [None]):
            values = dict(zip(keys, point))
            if seed is not None:
                values["seed"] = seed
            name = variant_name(values)
            if name in seen:
                raise InputError(f"vary: two variants have the same values ({name}); remove the repeat")
            seen[name] = True
            own = tuple(f"{k}={toml_value(v)}" for k, v in values.items())
            out.append(Variant(name, values, fixed + own + (f"name={toml_value(name)}",)))
    return out
