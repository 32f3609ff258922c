"""The scenario schema: every key of a scenario file, its type and its default (docs/physics.md's
values), validated by pydantic. This is the only place a default lives.

A scenario names a model and every parameter of a run. Unknown keys are errors, values are
type-checked strictly (TOML already types them), and cross-key rules (the orifice must fit the
container, the void model is 2D, ...) are checked after the keys themselves. Every problem is
reported at once, each naming its dotted key.

    >>> from siloflow.scenario import load_scenario
    >>> scn = load_scenario("void-silo", overrides=["seed=7", "void.injection_rate=5"])
    >>> scn.seed, scn.void.injection_rate
    (7, 5.0)
"""

from __future__ import annotations

import copy
import datetime
import json
import math
import re
from pathlib import Path
from typing import Annotated, Any, Literal

import tomli_w
from pydantic import BaseModel, ConfigDict, Field, PrivateAttr, ValidationError, field_validator
from pydantic_core import PydanticCustomError

from siloflow.errors import InputError
from siloflow.scenario.limits import RELAX_REACH_RADII, size_problems
from siloflow.theory import particle_volume

Positive = Annotated[float, Field(gt=0)]
NonNegative = Annotated[float, Field(ge=0)]
Fraction = Annotated[float, Field(gt=0, lt=1)]


class _Section(BaseModel):
    # allow_inf_nan=False: TOML has inf and nan, and no key of a silo means either
    model_config = ConfigDict(extra="forbid", strict=True, populate_by_name=True, allow_inf_nan=False)


class Container(_Section):
    """Walls at x = ±width/2 (3D: y = ±depth/2), floor at z = 0; the initial fill height."""

    width: Positive = 66.667  # Choi silo, docs/physics.md §4
    depth: Positive = 8.333
    fill_height: Positive = 264.0


class Orifice(_Section):
    """A slit |x| < width/2 or a circle of diameter `width` centred at x = y = 0; 0 closes it."""

    shape: Literal["slit", "circle"] = "slit"
    width: NonNegative = 5.333


class Run(_Section):
    """How long, how often to snapshot, and what happens to particles that leave."""

    duration: Positive = 200.0
    snapshot_interval: Positive = 2.0
    reinsert: bool = False
    reinsert_height: Positive | None = None  # default: the fill height
    checkpoint_every: Annotated[int, Field(ge=1)] = 10  # snapshots between checkpoints (DEM)


class Void(_Section):
    """Void model, docs/physics.md §2: voids per tau (each drains one particle)."""

    injection_rate: Positive = 20.0


class Spot(_Section):
    """Spot model, docs/physics.md §3."""

    radius: Positive = 2.5
    b_s: Positive = 1.5
    dz: Positive = 0.2
    w: Fraction | None = None  # default: from dphi_over_phi and w_rule
    dphi_over_phi: Fraction = 0.01
    w_rule: Literal["phi", "phi2"] = "phi"
    injection_rate: Positive | None = None  # spots per tau; default from the target discharge
    discharge: Positive | None = None  # target particles per tau; 20 if neither is given
    rule: Literal["midpoint", "start"] = "midpoint"
    relax: bool = False  # elastic relaxation of the packing around the spots (docs/physics.md §7)
    # relax after every k-th step of a spot (and its last), around the steps since the last
    # relaxation; "auto": the k over which the block moves k w dz = 0.04 d, 0.004 d near the
    # floor, at most 4 relax_reach / dz (models/spot.py relax_intervals, docs/physics.md §7.1)
    relax_every: int | str = "auto"
    relax_strength: Annotated[float, Field(gt=0, le=1)] = 0.8  # fraction of each overlap removed per relaxation
    # particles relaxed up to radius + relax_reach from the spot (d); at most RELAX_REACH_RADII
    # spot radii (a cross-key rule)
    relax_reach: NonNegative = 1.0
    # overlaps up to this are left as they are (d): the relaxed packing's own network of small
    # overlaps, which a sweep would only pass from contact to contact (docs/physics.md §7.1)
    relax_tolerance: Annotated[float, Field(ge=0, lt=0.5)] = 0.015

    @field_validator("relax_every", mode="before")
    @classmethod
    def _an_interval(cls, v: Any) -> Any:
        if v == "auto" or (type(v) is int and 1 <= v <= 1000):
            return v
        raise PydanticCustomError("relax_every", 'must be an integer from 1 to 1000, or "auto"')


class Dem(_Section):
    """DEM, docs/physics.md §4, in units of m, d and g."""

    contact: Literal["hertz", "hooke"] = "hertz"
    kn: Positive = 2e5
    kt: Positive | None = None  # default 2/7 kn
    gamma_n: NonNegative = 50.0
    gamma_t: NonNegative | None = None  # default gamma_n (hertz) or 0 (hooke)
    mu: NonNegative = 0.5
    mu_wall: NonNegative = 0.5  # friction with the walls and the floor, unless one of these says:
    mu_wall_x: NonNegative | None = None  # the x walls' (Choi's side walls)
    mu_wall_y: NonNegative | None = None  # the y walls' (front and back, 3D)
    mu_floor: NonNegative | None = None  # the floor's and the orifice rim's
    dt: Positive = 1e-4
    gravity: NonNegative = 1.0
    # Verlet skin (d); the list is rebuilt when a particle moves skin/2. At most 1 d: a wider one
    # lists pairs far beyond contact (1e3 d listed every pair and poured 11 particles a second)
    skin: Annotated[float, Field(gt=0, le=1.0)] = 0.1
    max_overlap: Fraction = 0.1  # stop the run (exit 1) when an overlap exceeds this fraction of d
    pour_low: Positive | None = None  # insertion region (docs/physics.md §4); default 1.25 fill_height
    pour_high: Positive | None = None  # default pour_low + max(10, fill_height / 8)
    pour_fraction: Annotated[float, Field(gt=0, lt=0.3)] = 0.1  # packing fraction of each batch
    settle_ke: Positive = 1e-4  # settled when the kinetic energy per particle is below this (m g d)

    @property
    def kt_value(self) -> float:
        """``kt``, or its default 2/7 kn (docs/physics.md §4)."""
        return self.kt if self.kt is not None else 2.0 / 7.0 * self.kn

    @property
    def mu_walls(self) -> tuple[float, float, float]:
        """The friction of the x walls, the y walls and the floor: each its own, or ``mu_wall``."""
        return tuple(self.mu_wall if mu is None else mu for mu in (self.mu_wall_x, self.mu_wall_y, self.mu_floor))

    @property
    def gamma_t_value(self) -> float:
        """``gamma_t``, or its default: gamma_n for Hertz, 0 for Hooke (docs/physics.md §4)."""
        if self.gamma_t is not None:
            return self.gamma_t
        return self.gamma_n if self.contact == "hertz" else 0.0
    settle_max_time: Positive = 100.0  # tau; open the orifice anyway after this long (reported)


class Particles(_Section):
    """The start state: a file (``from``), or the model's own filling at a packing fraction."""

    from_: str | None = Field(default=None, alias="from")
    count: Annotated[int, Field(ge=1)] | None = None  # DEM: particles poured; default from packing_fraction
    packing_fraction: Fraction | None = None  # generated packings; default 0.58 (3D), 0.80 (2D)


class Bands(_Section):
    """Colour bands by initial height, for mixing pictures."""

    count: Annotated[int, Field(ge=1, le=1000)] = 8


class Units(_Section):
    """Physical scale, for conversions only: d in metres, material density in kg/m³."""

    d: Positive = 0.003
    density: Positive = 2500.0


class Scenario(_Section):
    #: where container.fill_height came from when validation took it from the start state
    _fill_from: str | None = PrivateAttr(default=None)

    name: str = "custom"
    description: str = ""
    model: Literal["void", "spot", "dem"] = "void"
    dimension: Literal[2, 3] | None = None  # default: 2 for void, 3 otherwise
    seed: Annotated[int, Field(ge=0, lt=2**63)] = 1
    container: Container = Container()
    orifice: Orifice = Orifice()
    run: Run = Run()
    void: Void = Void()
    spot: Spot = Spot()
    dem: Dem = Dem()
    particles: Particles = Particles()
    bands: Bands = Bands()
    units: Units = Units()

    # Derived values the models use; the resolved file records them explicitly.
    def resolved(self) -> "Scenario":
        s = self.model_copy(deep=True)
        s.dimension = s.effective_dimension
        if s.run.reinsert_height is None:
            s.run.reinsert_height = s.container.fill_height
        s.dem.kt, s.dem.gamma_t = s.dem.kt_value, s.dem.gamma_t_value
        s.particles.packing_fraction = s.packing_fraction_value
        return s

    @staticmethod
    def forget_derived(data: dict[str, Any], keep: set[str]) -> dict[str, Any]:
        """Parsed scenario ``data`` without the values :meth:`resolved` writes out (``dem.kt``,
        ``dem.gamma_t``, ``run.reinsert_height``, ``particles.packing_fraction``) where they
        equal their derivation from ``data`` itself and ``keep`` (the keys given with ``--set``)
        does not name them: a run's scenario.toml run again with ``--set dem.kn=...`` then takes
        2/7 of the new kn for kt, not the old kn's, as the scenario it came from did.

        >>> Scenario.forget_derived({"dem": {"kn": 2e5, "kt": 2e5 * 2 / 7, "gamma_t": 50.0}}, set())
        {'dem': {'kn': 200000.0}}
        """
        def num(v):
            return isinstance(v, (int, float)) and not isinstance(v, bool)

        def drop(section: str, key: str, derived) -> None:
            table = out.get(section)
            if isinstance(table, dict) and f"{section}.{key}" not in keep and num(table.get(key)) \
                    and num(derived) and math.isclose(table[key], derived, rel_tol=1e-12):
                del table[key]

        out = copy.deepcopy(data)
        dem = out.get("dem") if isinstance(out.get("dem"), dict) else {}
        field = Dem.model_fields
        kn, gamma_n = dem.get("kn", field["kn"].default), dem.get("gamma_n", field["gamma_n"].default)
        hertz = dem.get("contact", field["contact"].default) == "hertz"
        drop("dem", "kt", 2.0 / 7.0 * kn if num(kn) else None)
        drop("dem", "gamma_t", (gamma_n if hertz else 0.0) if num(gamma_n) else None)
        container = out.get("container") if isinstance(out.get("container"), dict) else {}
        drop("run", "reinsert_height", container.get("fill_height"))
        dim = out.get("dimension") or (2 if out.get("model") == "void" else 3)
        drop("particles", "packing_fraction", 0.58 if dim == 3 else 0.80)
        return out

    @property
    def packing_fraction_value(self) -> float:
        """``particles.packing_fraction``, or its default: 0.58 in 3D, 0.80 in 2D."""
        if self.particles.packing_fraction is not None:
            return self.particles.packing_fraction
        return 0.58 if self.effective_dimension == 3 else 0.80

    @property
    def pour_region(self) -> tuple[float, float]:
        """DEM's insertion region (``dem.pour_low``, ``dem.pour_high``), or its default
        (docs/physics.md §4): from 1.25 fill_height, max(10, fill_height / 8) tall."""
        d, h = self.dem, self.container.fill_height
        low = d.pour_low if d.pour_low is not None else 1.25 * h
        high = d.pour_high if d.pour_high is not None else low + max(10.0, h / 8)
        return low, high

    @property
    def effective_dimension(self) -> int:
        """``dimension``, or its default: 2 for the void model (a lattice), 3 otherwise."""
        return self.dimension or (2 if self.model == "void" else 3)

    @property
    def box(self) -> list[list[float]]:
        """Container bounds ``[[lo, hi], ...]`` per axis, vertical last."""
        c, dim = self.container, self.effective_dimension
        top = max(c.fill_height, self.run.reinsert_height or 0.0)
        axes = [[-c.width / 2, c.width / 2]]
        if dim == 3:
            axes.append([-c.depth / 2, c.depth / 2])
        return axes + [[0.0, top]]

    @property
    def tau_seconds(self) -> float:
        return math.sqrt(self.units.d / 9.81)

    @property
    def particle_mass_kg(self) -> float:
        return self.units.density * particle_volume(3) * self.units.d**3

    def to_toml(self) -> str:
        """The resolved scenario as TOML; a relative ``particles.from`` written absolute, so that
        the run folder's scenario.toml runs again from any folder (it was the command line's
        path, relative to where the run was started)."""
        data = self.model_dump(by_alias=True, exclude_none=True)
        start = data.get("particles", {}).get("from")
        if isinstance(start, str):
            path, at, frame = start.partition("@")
            if path and not Path(path).is_absolute():
                data["particles"]["from"] = str(Path(path).absolute()) + at + frame
        return tomli_w.dumps(data)


#: The densest random packings of equal spheres (3D) and disks (2D): what the spot model's generator
#: can approach (it relaxes overlaps; it does not crystallise).
RANDOM_CLOSE_PACKING = {3: 0.64, 2: 0.84}


def _between_steps(key: str, value: float, dt: float, why: str) -> list[str]:
    """The problem of a DEM time ``key`` that is not a whole number of ``dem.dt`` steps, if it is one."""
    k = value / dt
    if k < 1e12 and abs(k - round(k)) > 1e-6 * k:
        return [f"{key}: {value} is not a whole number of dem.dt = {dt} steps ({k:.6g}): {why}"]
    return []


def _consistency(s: Scenario) -> list[str]:
    """Rules that tie keys together; each message names the keys."""
    errors = []
    dim = s.effective_dimension
    if not _is_a_name(s.name):
        errors.append(f"name: {s.name!r} is not a name (it names the run directory: no / or \\, no NUL or "
                      f"control characters, not empty, '.' or '..')")
    if s.model == "void" and dim != 2:
        errors.append(f"dimension: the void model is 2D only (got {dim})")
    if s.model == "dem" and dim != 3:
        errors.append(f"dimension: DEM is 3D only (got {dim})")
    if s.model == "dem" and s.particles.from_ is None and s.dem.gravity == 0:
        errors.append("dem.gravity: pouring needs gravity > 0; give a start state with particles.from")
    if s.model == "dem" and s.dem.pour_low is not None and s.dem.pour_high is not None \
            and s.dem.pour_high <= s.dem.pour_low:
        errors.append(f"dem.pour_high: {s.dem.pour_high} is not above dem.pour_low = {s.dem.pour_low}")
    phi_max = RANDOM_CLOSE_PACKING.get(dim, 1.0)
    if s.model == "spot" and s.particles.from_ is None and s.particles.packing_fraction is not None \
            and s.particles.packing_fraction > phi_max:
        errors.append(f"particles.packing_fraction: {s.particles.packing_fraction} is denser than random close "
                      f"packing in {dim}D ({phi_max}): no random packing of equal "
                      f"{'spheres' if dim == 3 else 'disks'} reaches it")
    if s.orifice.width > s.container.width:
        errors.append(f"orifice.width: {s.orifice.width} is wider than container.width = {s.container.width}")
    if dim == 3 and s.orifice.shape == "circle" and s.orifice.width > s.container.depth:
        errors.append(
            f"orifice.width: a circle of diameter {s.orifice.width} does not fit container.depth = {s.container.depth}")
    if dim == 2 and s.orifice.shape == "circle":
        errors.append("orifice.shape: a circular orifice needs dimension = 3; use \"slit\" in 2D")
    if s.container.width < 1.0:
        errors.append(f"container.width: {s.container.width} is narrower than one particle diameter")
    if dim == 3 and s.container.depth < 1.0:
        errors.append(f"container.depth: {s.container.depth} is shallower than one particle diameter")
    if s.container.fill_height < 1.0:
        errors.append(f"container.fill_height: {s.container.fill_height} is lower than one particle diameter")
    if s.run.snapshot_interval > s.run.duration:
        errors.append(f"run.snapshot_interval: {s.run.snapshot_interval} is longer than run.duration = {s.run.duration}")
    # only when particles come back: a resolved file (scenarios --show) writes the height out
    # either way, and a start state's bed may stand a little above that file's fill height
    if s.run.reinsert and s.run.reinsert_height is not None and s.run.reinsert_height < s.container.fill_height \
            and s.model != "void":
        bed = f", {s._fill_from}" if s._fill_from else ""
        errors.append(f"run.reinsert_height: {s.run.reinsert_height} is below container.fill_height = "
                      f"{s.container.fill_height}{bed}")
    if s.spot.injection_rate is not None and s.spot.discharge is not None:
        errors.append("spot.injection_rate: give it or spot.discharge (the target it is computed from), not both")
    if s.model != "dem" and s.particles.count is not None:
        errors.append(f"particles.count: DEM only (the {s.model} model fills the container up to "
                      f"container.fill_height; got {s.particles.count})")
    if s.model == "dem" and s.run.snapshot_interval < s.dem.dt:
        errors.append(f"run.snapshot_interval: {s.run.snapshot_interval} is shorter than dem.dt = {s.dem.dt} "
                      "(a snapshot needs at least one time step)")
    elif s.model == "dem":
        errors += _between_steps("run.snapshot_interval", s.run.snapshot_interval, s.dem.dt,
                                 "its frames would fall between steps")
    if s.model == "dem" and s.run.duration >= s.dem.dt:
        errors += _between_steps("run.duration", s.run.duration, s.dem.dt,
                                 "the last frame would fall between steps (its time and step would disagree)")
    if s.spot.radius < 0.5:
        errors.append(f"spot.radius: {s.spot.radius} is smaller than a particle radius")
    elif s.model == "spot" and s.spot.relax_reach > RELAX_REACH_RADII * s.spot.radius:
        errors.append(f"spot.relax_reach: {s.spot.relax_reach} is more than {RELAX_REACH_RADII:g} x spot.radius = "
                      f"{s.spot.radius} (the overlaps a spot leaves sit at the edge of its block: the default "
                      f"1 d past it relaxes them)")
    return errors + size_problems(s)


#: An explicit container.fill_height with particles.from must lie within this (d) of the bed
#: below its free surface (the container must hold the bed), and above its top by at most this
#: or half the bed's height, whichever is more (a template's round number over a small bed);
#: further off, the analyses' default places (fractions of the fill height) and a spot run's
#: N_s (sampled up to the fill height) would be taken over empty space.
FILL_SLACK = 1.0


def _start_state(s: Scenario, fill_given: bool) -> list[str]:
    """particles.from's rules. With a start state, container.fill_height is the bed's height:
    taken from the bed (its highest particle's top) unless the scenario gives one for this start
    state (``fill_given``), which must then agree with the bed. Sets ``s.container.fill_height``."""
    from siloflow.io.start_state import bed_summary   # (lazily: siloflow.io.source imports this module)

    spec = s.particles.from_
    if spec is None:
        return []
    if s.model == "void":
        return [f"particles.from: spot and DEM only (the void model starts from its own lattice; got {spec!r})"]
    p = Path(spec.partition("@")[0])  # PATH or PATH@FRAME
    if p.is_dir() and not (p / "trajectory.h5").is_file():
        return [f"particles.from: {p}: a directory but not a run directory (no trajectory.h5 in it)"]
    if not p.exists():
        return [f"particles.from: {p}: no such file (a LAMMPS data file, an H5MD file or a run directory)"]
    bed, frame_problem = bed_summary(spec, s.effective_dimension)
    if frame_problem:
        return [frame_problem.partition("\n")[0]]
    if bed is None:
        return []                    # unreadable: the model names the problem when it loads it
    if s.model == "dem":                 # the run's count, as its scenario.toml records it (not a given one)
        s.particles.count = bed.count
    c, surface = s.container, bed.surface
    where = f"the bed of particles.from = {spec!r}: surface {surface:.4g}, top {bed.top:.4g}"
    if not fill_given:
        c.fill_height = round(bed.top, 3)
        s._fill_from = f"the top of the bed of particles.from = {spec!r}"
        return []
    if c.fill_height < surface - FILL_SLACK:
        return [f"container.fill_height: {c.fill_height} is below {where} (with a start state the fill height "
                f"is the bed's: leave container.fill_height out to take {round(bed.top, 3)})"]
    if c.fill_height > bed.top + max(FILL_SLACK, 0.5 * bed.top):
        return [f"container.fill_height: {c.fill_height} is far above {where} (with a start state the fill "
                f"height is the bed's: leave container.fill_height out to take {round(bed.top, 3)})"]
    return []


def _is_a_name(name: str) -> bool:
    return name not in ("", ".", "..") and not any(ch in "/\\" or ord(ch) < 32 or ord(ch) == 127 for ch in name)


def _describe(err: dict[str, Any]) -> str:
    """One pydantic error as 'dotted.key: what is wrong (got value)'."""
    loc = ".".join("from" if part == "from_" else str(part) for part in err["loc"])
    kind = err["type"]
    if kind == "extra_forbidden":
        return f"{loc}: unknown key"
    if kind == "model_type":   # pydantic's "a valid dictionary or instance of Run"
        return f"{loc}: is a table ([{loc}] and its keys, or {loc}.KEY = VALUE), not a value{got_text(err)}"
    return f"{loc}: {err['msg']}{got_text(err)}"


def got_text(err: dict[str, Any], limit: int = 60) -> str:
    """`` (got VALUE)`` for a pydantic error, as every value error ends: a list or table too
    (shortened past ``limit`` characters); nothing for a missing key, whose input is the table
    around it."""
    got = err.get("input")
    if got is None or err["type"] == "missing":
        return ""
    text = toml_text(got)
    if isinstance(got, (dict, list, tuple)) and len(text) > limit:
        text = text[:limit - 5].rstrip(", ") + ", ..." + text[-1]
    return f" (got {text})"


def toml_text(value: Any) -> str:
    """A value as TOML spells it (true, "text", [1, 2], {a = 1}), as the user wrote it, not
    Python's repr (True, 'text')."""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, str):
        return json.dumps(value, ensure_ascii=False)
    if isinstance(value, (list, tuple)):
        return "[" + ", ".join(toml_text(v) for v in value) + "]"
    if isinstance(value, dict):
        return "{" + ", ".join(f"{_toml_key(str(k))} = {toml_text(v)}" for k, v in value.items()) + "}"
    if isinstance(value, (datetime.date, datetime.time)):    # (a TOML date where a number goes)
        return value.isoformat()
    return repr(value)


def _toml_key(key: str) -> str:
    return key if re.fullmatch(r"[A-Za-z0-9_-]+", key) else json.dumps(key, ensure_ascii=False)


def _section_keys(loc: str) -> str:
    """A hint for an unknown key: the keys its table allows."""
    model: type[BaseModel] = Scenario
    parts = loc.split(".")[:-1]
    for part in parts:
        field = model.model_fields.get(part)
        if field is None or not isinstance(field.annotation, type) or not issubclass(field.annotation, BaseModel):
            return ""
        model = field.annotation
    names = [f.alias or n for n, f in model.model_fields.items()]
    return " (allowed: " + ", ".join(names) + ")"


def validate(data: dict[str, Any], source: str = "scenario", *, fill_height_given: bool | None = None) -> Scenario:
    """Build a resolved :class:`Scenario` from parsed TOML, or raise InputError listing every
    problem: the keys' own and, at the same time, the rules between keys that do not involve a
    key already reported (those are checked on the rest, with defaults in place of bad values).

    ``fill_height_given``: whether ``container.fill_height`` was given for ``particles.from``'s
    start state (default: whether ``data`` has it); if not, the start state's bed sets it."""
    if fill_height_given is None:
        fill_height_given = isinstance(data.get("container"), dict) and "fill_height" in data["container"]
    try:
        scn, lines = Scenario.model_validate(data), []
    except ValidationError as exc:
        lines, bad = [], []
        for err in exc.errors():
            line = _describe(err)
            if err["type"] == "extra_forbidden":
                line += _section_keys(line.split(":")[0])
            lines.append(line)
            bad.append(tuple(err["loc"]))
        scn = _without(data, bad)
    if scn is not None:
        reported = {line.split(":")[0] for line in lines}
        rules = _start_state(scn, fill_height_given) + _consistency(scn)
        lines += [p for p in rules if not reported & _keys_named(p)]
    if lines:
        err = InputError(join_problems(source, lines))
        err.problems = (source, lines)     # for callers that list them among their own (sweep files)
        raise err
    return scn.resolved()


def _without(data: dict[str, Any], locs: list[tuple]) -> Scenario | None:
    """The scenario with the keys at ``locs`` left at their defaults, or None if even that fails."""
    import copy

    data = copy.deepcopy(data)
    for loc in locs:
        table = data
        for part in loc[:-1]:
            table = table.get(part) if isinstance(table, dict) else None
        if isinstance(table, dict):
            table.pop(loc[-1], None)
            table.pop("from" if loc[-1] == "from_" else loc[-1], None)
    try:
        return Scenario.model_validate(data)
    except ValidationError:
        return None


def schema_keys(model: type[BaseModel] = Scenario, prefix: str = "") -> list[str]:
    """Every dotted key of the schema (``container.width``, ``particles.from``, ...)."""
    keys = []
    for name, field in model.model_fields.items():
        key = prefix + (field.alias or name)
        if isinstance(field.annotation, type) and issubclass(field.annotation, BaseModel):
            keys += schema_keys(field.annotation, key + ".")
        else:
            keys.append(key)
    return keys


def _keys_named(message: str) -> set[str]:
    """The dotted keys a message mentions (every rule's message names the keys it uses)."""
    return {k for k in schema_keys() if re.search(rf"(?<![\w.]){re.escape(k)}(?![\w])", message)}


def join_problems(source: str, lines: list[str]) -> str:
    """The problems of `source` as one message: a line, or their count and one a line."""
    if len(lines) == 1:
        return f"{source}: {lines[0]}"
    return f"{source}: {len(lines)} problems:\n" + "\n".join(f"  {line}" for line in lines)
