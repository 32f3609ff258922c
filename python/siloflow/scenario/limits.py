"""What a run may ask of this machine: sizes estimated from the keys before anything is
allocated, so that a silo too big for the memory, or a run that could never end, is refused
(exit 2) naming its keys instead of crashing the engine or hanging it.

The estimates are deliberately generous (bytes per particle rounded up); they only have to
tell a silo this machine can hold from one it cannot.

    >>> from siloflow.scenario import load_scenario
    >>> size_problems(load_scenario("void-quick"))
    []
"""

from __future__ import annotations

import math
import os
from typing import TYPE_CHECKING

from siloflow.theory import LATTICE_DX, LATTICE_H, particle_volume

if TYPE_CHECKING:  # pragma: no cover
    from siloflow.scenario.schema import Scenario

#: Memory per particle (per lattice site for the void model), bytes, rounded up: 3 to 5 times
#: what the engines were measured to use (benchmarks/memory_per_particle.py: 12, 303 and 570 B;
#: the spot model's cells keep a block of slots each, 64 for ~17 particles).
BYTES_PER_PARTICLE = {"void": 64, "spot": 1024, "dem": 2048}
#: Memory per cell of a neighbour grid of unit (d) cells, bytes.
BYTES_PER_CELL = 16
#: Share of this machine's memory a run may plan to use.
MEMORY_SHARE = 0.5
#: Snapshots per run: each is a frame of the trajectory file.
MAX_FRAMES = 1_000_000
#: Events (voids, spots) or DEM steps (pour, settling and drainage) per run: more is weeks of
#: work, or a typo.
MAX_EVENTS = 1e12
#: Work per run, in each engine's unit: void moves (a void's climb is a move per row), spot steps
#: (a spot's climb is fill_height / dz steps) and DEM particle-steps (pour, settling and drainage,
#: as benchmarks/lammps_engine.py counts dem-choi-silo's). Each is days of one machine, far beyond
#: the model's largest built-in, benchmark or test run, so that long research runs still go (with
#: a progress bar and its ETA) and only a typo's is refused: void 1e14, 2e4 times
#: tests/test_interrupt.py's minute-long 4.6e9 (void-silo: 1.2e6), about 12 days at the measured
#: 100 M moves/s; spot 1e11, 4,000 times spot-silo-2d's 2.6e7, 2-6 days at the measured
#: 0.2-0.5 M steps/s (relaxed or not); DEM 1e13, 11 times dem-choi-silo's 8.8e11, about a month
#: at 4.4 M particle-steps/s (benchmarks/RESULTS.md). spot.discharge = 1e9 on spot-quick (1e12
#: spot steps) is refused.
MAX_WORK = {"void": 1e14, "spot": 1e11, "dem": 1e13}
WORK_UNIT = {"void": "void moves", "spot": "spot steps", "dem": "particle-steps"}
#: spot.relax_reach's bound, in spot radii (a rule of scenario/schema.py). A spot moves only the
#: particles within its radius; the overlaps it leaves sit at the edge of that block, and
#: relaxing a layer past it (the default 1 d) removes them. A reach of two radii (a ball of three,
#: 27 times the spot's volume in 3D) is already far beyond what the relaxation needs, and the
#: relaxer's scratch grid grows as (radius + reach)^dimension: 1e6 d asked the engine for 14 TB.
RELAX_REACH_RADII = 2.0
#: Target discharge of the spot model without spot.injection_rate or spot.discharge (particles per tau).
DEFAULT_DISCHARGE = 20.0
#: Spot steps per climb through the container.
MAX_STEPS_PER_SPOT = 1e7


def memory_bytes() -> float:
    """This machine's physical memory (8 GiB where the OS does not say)."""
    try:
        return float(os.sysconf("SC_PHYS_PAGES") * os.sysconf("SC_PAGE_SIZE"))
    except (ValueError, OSError, AttributeError):
        return 8.0 * 2**30


def _gib(n: float) -> str:
    return f"{n / 2**30:.3g} GiB"


def particles_needed(s: "Scenario") -> float:
    """Particles (void: lattice sites) the model will make, or read from its start state (0
    where that cannot be read: the model then refuses it)."""
    c, dim = s.container, s.effective_dimension
    if s.model == "void":
        return (c.width / LATTICE_DX) * (c.fill_height / LATTICE_H)
    if s.particles.from_ is not None:
        from siloflow.io.start_state import bed_summary   # (lazily: siloflow.io.source imports the scenario)
        bed, _ = bed_summary(s.particles.from_, dim)
        return float(bed.count) if bed is not None else 0.0
    if s.model == "dem" and s.particles.count is not None:
        return float(s.particles.count)
    area = c.width * (c.depth if dim == 3 else 1.0)
    return s.packing_fraction_value * area * c.fill_height / particle_volume(dim)


def _height(s: "Scenario") -> tuple[float, list[str]]:
    """The tallest place the engine grids cover, and the keys that set it."""
    c = s.container
    top, keys = c.fill_height, ["container.fill_height"]
    if s.run.reinsert_height is not None and s.model != "void" and s.run.reinsert_height > top:
        top, keys = s.run.reinsert_height, ["run.reinsert_height"]
    if s.model == "dem" and s.particles.from_ is None:
        high = s.pour_region[1]
        if high > top:
            top, keys = high, ["dem.pour_high" if s.dem.pour_high is not None else "container.fill_height"]
    if s.model == "spot":  # the spots' ceiling (models/spot.py)
        keys += ["spot.radius"] if 4.0 * s.spot.radius > top else []
        top = 2.0 * top + 4.0 * s.spot.radius
    return top, keys


def size_problems(s: "Scenario") -> list[str]:
    """Sizes this machine cannot hold and runs that could not end, each naming its keys."""
    problems = []
    c, r, dim = s.container, s.run, s.effective_dimension
    area = c.width * (c.depth if dim == 3 else 1.0)
    top, top_keys = _height(s)
    particles = particles_needed(s)
    particle_bytes = particles * BYTES_PER_PARTICLE[s.model]
    grid_bytes = area * top * BYTES_PER_CELL
    have = MEMORY_SHARE * memory_bytes()
    if not particle_bytes + grid_bytes <= have:
        keys = ["container.width"] + (["container.depth"] if dim == 3 else [])
        if not particle_bytes <= grid_bytes:
            keys += ["particles.count"] if s.model == "dem" and s.particles.count is not None \
                else ["container.fill_height"]
        else:
            keys += top_keys
        what = "lattice sites" if s.model == "void" else "particles"
        problems.append(f"{', '.join(dict.fromkeys(keys))}: this silo needs about {particles:.3g} {what} and a "
                        f"{top:.3g} d tall grid, {_gib(particle_bytes + grid_bytes)} of memory, more than "
                        f"{MEMORY_SHARE:.0%} of this machine's {_gib(memory_bytes())}")
    problems += _relax_grid(s, have)
    frames = r.duration / r.snapshot_interval
    if not frames <= MAX_FRAMES:
        problems.append(f"run.duration: {r.duration} / run.snapshot_interval = {r.snapshot_interval} is "
                        f"{frames:.3g} snapshots, more than {MAX_FRAMES:.0e}")
    events = None
    if s.model == "void":
        events = ("void.injection_rate", s.void.injection_rate * r.duration, "voids")
    elif s.model == "spot" and s.spot.injection_rate is not None:
        events = ("spot.injection_rate", s.spot.injection_rate * r.duration, "spots")
    elif s.model == "spot":
        # rate = Q / (N_s w) (models/spot.py), N_s = phi (2 R_s)^dim in bulk
        w = s.spot.w if s.spot.w is not None else s.spot.dphi_over_phi / (
            1.0 if s.spot.w_rule == "phi" else s.packing_fraction_value)
        per_spot = s.packing_fraction_value * (2.0 * s.spot.radius) ** dim * w
        q = s.spot.discharge if s.spot.discharge is not None else DEFAULT_DISCHARGE
        key = "spot.w" if s.spot.w is not None else "spot.dphi_over_phi"
        key += ", particles.packing_fraction" if s.particles.packing_fraction is not None else ""
        if per_spot > 0:  # (a radius that small is refused on its own)
            events = (f"{key}, spot.discharge", q * r.duration / per_spot, "spots")
    elif s.model == "dem":
        pour = pour_estimate(s, particles)
        settle = 0.0 if s.particles.from_ is not None else s.dem.settle_max_time
        pour_tau = pour["tau"] if pour else 0.0
        steps = (pour_tau + settle + r.duration) / s.dem.dt
        keys = ["dem.dt"] + (["dem.settle_max_time"] if settle else []) \
            + (["dem.pour_fraction", "dem.gravity"] if pour_tau > settle + r.duration else [])
        events = (", ".join(keys), steps, "steps")
    busy = events is not None and not events[1] <= MAX_EVENTS
    if busy:
        key, n, what = events
        span = " (with the pour and settling)" if s.model == "dem" and s.particles.from_ is None else ""
        problems.append(f"{key}: {n:.3g} {what} in run.duration = {r.duration}{span}, more than {MAX_EVENTS:.0e}")
    if s.model == "spot":
        step_problems = _spot_step(s)
        problems += step_problems
        busy = busy or bool(step_problems)
    if s.model == "dem":
        problems += _dem_step(s)
        if s.particles.from_ is None and pour is not None and pour["per_batch"] < 1.0:
            problems.append(_pour_problem(s, particles, pour))
            busy = True
    if events is not None and not busy:
        problems += _work(s, particles, events[1])
    u = s.units
    if not math.isfinite(u.density * u.d * u.d * u.d):  # (d**3 would raise rather than overflow)
        problems.append(f"units.d: {s.units.d} m with units.density = {s.units.density} kg/m^3 "
                        f"gives a particle mass that overflows")
    return problems


def pour_estimate(s: "Scenario", particles: float) -> dict | None:
    """DEM's pour as the engine runs it (src/dem/pour.rs): batches of ``dem.pour_fraction`` of
    the pour region (at least one particle), each dropped from rest at its top, the next when
    the last one's top has fallen through the region: ``sqrt(2 (high - low) / g)`` apart. None
    without a pour (a start state) or where the pour cannot run (no gravity, an empty region)."""
    low, high = s.pour_region
    if s.particles.from_ is not None or s.dem.gravity <= 0 or particles <= 0 or not high > low:
        return None                                  # (pour_high <= pour_low is refused on its own)
    c, d = s.container, s.dem
    volume = c.width * c.depth * (high - low)
    per_batch = d.pour_fraction * volume / particle_volume(3)
    batches = math.ceil(particles / max(1.0, math.floor(per_batch))) if math.isfinite(per_batch) else 1
    tau = batches * math.sqrt(2.0 * (high - low) / d.gravity)
    # the bed grows from nothing to `particles` while it pours: half of them, on average
    return {"volume": volume, "per_batch": per_batch, "batches": batches, "tau": tau,
            "particle_steps": 0.5 * particles * tau / d.dt}


def _pour_problem(s: "Scenario", particles: float, pour: dict) -> str:
    """A batch of less than one particle: the engine pours one at a time, each a fall through
    the pour region apart, so that dem-quick's 1,000 spheres at dem.pour_fraction = 1e-6 take
    7,000 tau."""
    return (f"dem.pour_fraction: a batch of {s.dem.pour_fraction:g} of the pour region ({pour['volume']:.3g} d^3) "
            f"holds {pour['per_batch']:.2g} particles, less than one: the pour would drop its {particles:.0f} "
            f"particles one at a time, {pour['batches']} batches over about {pour['tau']:.2g} tau "
            f"({pour['particle_steps']:.2g} particle-steps); raise dem.pour_fraction (the default 0.1 is "
            f"{0.1 * pour['volume'] / particle_volume(3):.3g} particles a batch)")


def _work(s: "Scenario", particles: float, events: float) -> list[str]:
    """The run's work in its engine's unit (MAX_WORK), and the keys that set it."""
    c, r = s.container, s.run
    if s.model == "void":
        work = events * c.fill_height / LATTICE_H
        keys = "void.injection_rate, run.duration"
        detail = (f"{events:.3g} voids of {c.fill_height / LATTICE_H:.3g} rows each "
                  f"(container.fill_height / {LATTICE_H:.3g})")
    elif s.model == "spot":
        climb = c.fill_height / s.spot.dz
        work = events * climb
        rate = "spot.injection_rate" if s.spot.injection_rate is not None else "spot.discharge"
        keys = f"{rate}, run.duration"
        detail = f"{events:.3g} spots of {climb:.3g} steps each (container.fill_height / spot.dz)"
    else:
        pour = pour_estimate(s, particles)
        settle = particles * s.dem.settle_max_time / s.dem.dt if pour is not None else 0.0
        drain = particles * r.duration / s.dem.dt
        work = (pour["particle_steps"] if pour else 0.0) + settle + drain
        size = "particles.from" if s.particles.from_ is not None else \
            "particles.count" if s.particles.count is not None else "container.fill_height"
        keys = f"{size}, run.duration, dem.dt"
        detail = f"{particles:.3g} particles" + (f" (pour {pour['particle_steps']:.2g}, settling up to {settle:.2g}, "
                                                 f"drainage {drain:.2g})" if pour else "")
    if work <= MAX_WORK[s.model]:
        return []
    lower = " or ".join(k for k in keys.split(", ") if k not in ("dem.dt", "particles.from"))
    return [f"{keys}: about {detail}, {work:.2g} {WORK_UNIT[s.model]} of work, more than {MAX_WORK[s.model]:.0e} "
            f"(far beyond any sensible run); lower {lower}"]


def _relax_grid(s: "Scenario", have: float) -> list[str]:
    """The relaxation's scratch grid (src/spot/relax.rs): cells of ~1.05 d over a cube of side
    2 (radius + relax_reach + 1.05) around each step, whatever the container."""
    if s.model != "spot" or not s.spot.relax or s.spot.relax_reach > RELAX_REACH_RADII * s.spot.radius:
        return []                                    # (too long a reach is refused on its own)
    halo = s.spot.radius + s.spot.relax_reach + 1.05
    cells = max(1.0, math.floor(2.0 * halo / 1.05)) ** s.effective_dimension
    if cells * BYTES_PER_CELL <= have:
        return []
    return [f"spot.radius, spot.relax_reach: the relaxation's local grid of {cells:.3g} cells needs "
            f"{_gib(cells * BYTES_PER_CELL)} of memory, more than {MEMORY_SHARE:.0%} of this machine's "
            f"{_gib(memory_bytes())}"]


def _spot_step(s: "Scenario") -> list[str]:
    """A spot step must be shorter than the container, and a climb finite."""
    problems, sp, c = [], s.spot, s.container
    lateral = math.sqrt(2.0 * sp.b_s * sp.dz)
    if not lateral <= c.width:
        problems.append(f"spot.b_s: the sideways step sqrt(2 spot.b_s spot.dz) = {lateral:.3g} is longer than "
                        f"container.width = {c.width}")
    if not sp.dz <= c.fill_height:
        problems.append(f"spot.dz: {sp.dz} is longer than container.fill_height = {c.fill_height}")
    elif not c.fill_height / sp.dz <= MAX_STEPS_PER_SPOT:
        problems.append(f"spot.dz: {sp.dz} takes {c.fill_height / sp.dz:.3g} steps to climb "
                        f"container.fill_height = {c.fill_height}, more than {MAX_STEPS_PER_SPOT:.0e}")
    if not sp.radius <= max(c.width, c.fill_height):
        problems.append(f"spot.radius: {sp.radius} is larger than the container "
                        f"(container.width = {c.width}, container.fill_height = {c.fill_height})")
    return problems


def _dem_step(s: "Scenario") -> list[str]:
    """Velocity Verlet is unstable for a contact spring when omega dt > 2 (omega = sqrt(2 kn)
    for two unit masses); and a particle that falls through more than the overlap limit in one
    step would blow the run up at its first contact."""
    problems, d = [], s.dem
    limit = 2.0 / math.sqrt(2.0 * d.kn)
    if not d.dt < limit:
        problems.append(f"dem.dt: {d.dt} is beyond the integrator's stability limit 2/sqrt(2 dem.kn) = "
                        f"{limit:.3g} for dem.kn = {d.kn}")
    # The damping alone: a wall contact (m_eff = m) takes gamma f dt of a velocity each step, which
    # overshoots past 2 (f: the law's factor, at most sqrt(max_overlap) for Hertz); the blow-up it
    # makes would otherwise be blamed on the springs.
    f = math.sqrt(d.max_overlap) if d.contact == "hertz" else 1.0
    for key, gamma in (("dem.gamma_n", d.gamma_n), ("dem.gamma_t", d.gamma_t)):
        if gamma is not None and not gamma * f * d.dt < 2.0:
            problems.append(f"{key}: {gamma:g} is beyond the integrator's stability limit 2/(f dem.dt) = "
                            f"{2.0 / (f * d.dt):.3g} (f = {f:.3g} for the {d.contact} law at dem.max_overlap)")
    top, _ = _height(s)
    step = math.sqrt(2.0 * d.gravity * top) * d.dt
    if not step <= d.max_overlap:
        problems.append(f"dem.gravity: a particle falling {top:.3g} d at dem.gravity = {d.gravity} moves "
                        f"{step:.3g} d per dem.dt = {d.dt} step, more than dem.max_overlap = {d.max_overlap}")
    return problems
