"""DEM (SPEC.md §4) as a siloflow model: the Rust engine, its pouring and the run clock.

Without ``particles.from`` the model pours ``particles.count`` spheres (default: the packing
fraction ``particles.packing_fraction`` times the container volume up to ``fill_height``) from
the region ``dem.pour_low < z < dem.pour_high`` with the orifice closed, lets the bed settle
until its kinetic energy per particle is below ``dem.settle_ke``, and then opens the orifice:
that moment is t = 0 of the trajectory. With ``particles.from`` the run starts from that state
at t = 0 with the orifice as configured.

    >>> from siloflow.scenario import load_scenario
    >>> model = DemModel(load_scenario("dem-quick"))          # doctest: +SKIP
    >>> model.advance_to(1.0); model.discharged                 # doctest: +SKIP
"""

from __future__ import annotations

import math

import numpy as np

from . import _engine
from .bands import assign_bands
from .errors import InputError, RunError
from .scenario import Scenario
from .start_state import load_start_state

#: Steps per engine call while pouring (the GIL is released inside each).
POUR_CHUNK = 20_000


def particle_count(scenario: Scenario) -> int:
    """``particles.count``, else ``phi W D H / (pi/6)`` for the fill height H."""
    if scenario.particles.count is not None:
        return scenario.particles.count
    c = scenario.container
    return int(round(scenario.particles.packing_fraction * c.width * c.depth * c.fill_height / (math.pi / 6)))


def pour_region(scenario: Scenario) -> tuple[float, float]:
    d, h = scenario.dem, scenario.container.fill_height
    low = d.pour_low if d.pour_low is not None else 1.25 * h
    high = d.pour_high if d.pour_high is not None else low + max(10.0, h / 8)
    return low, high


class DemModel:
    name = "dem"
    dimension = 3
    has_velocities = True

    def __init__(self, scenario: Scenario, threads: int | None = None, checkpoint: dict | None = None):
        self.scenario = scn = scenario
        c, o, d, r = scn.container, scn.orifice, scn.dem, scn.run
        self.dt = d.dt
        self.engine = _engine.DemEngine(
            width=c.width, depth=c.depth, orifice_width=o.width, orifice_shape=o.shape,
            contact=d.contact, kn=d.kn, kt=d.kt, gamma_n=d.gamma_n, gamma_t=d.gamma_t, mu=d.mu,
            mu_wall=d.mu_wall, dt=d.dt, gravity=d.gravity, skin=d.skin, max_overlap=d.max_overlap,
            reinsert_height=r.reinsert_height if r.reinsert else None, threads=threads or 0,
            seed=scn.seed)
        self.fill = {}
        if checkpoint is not None:
            self._restore(checkpoint)
            return
        if scn.particles.from_:
            state = load_start_state(scn.particles.from_, 3)
            self.engine.add_particles(np.ascontiguousarray(state.positions, dtype=np.float64),
                                      velocities=None if state.velocities is None
                                      else np.ascontiguousarray(state.velocities, dtype=np.float64),
                                      ids=np.arange(len(state.positions), dtype=np.int64))
            self.engine.setup()
            self.fill = {"source": state.source}
            file_ids = state.ids
        else:
            self._pour(scn)
            file_ids = None
        self.engine.open_orifice()
        start = self.engine.positions()
        # the engine numbers particles 0..N-1; a start state keeps the ids of its file
        self.ids = np.arange(len(start), dtype=np.int64) if file_ids is None else np.asarray(file_ids, dtype=np.int64)
        top = float(np.nanmax(start[:, 2])) + 0.5 if len(start) else c.fill_height
        self.fill["bed_height"] = top
        self.fill["packing_fraction"] = len(start) * math.pi / 6 / (c.width * c.depth * top) if len(start) else 0.0
        self.species = assign_bands(start[:, 2], top, scn.bands.count)
        self.box = np.array(scn.box)
        self.work0 = self.engine.particle_steps

    def checkpoint_state(self) -> tuple[dict, dict]:
        """Arrays and JSON-able facts that :meth:`_restore` (``checkpoint=``) continues from
        bit for bit: the engine's whole state plus what the model derived at the start."""
        arrays = {f"engine_{k}": v for k, v in self.engine.state().items()}
        arrays["ids"], arrays["species"] = self.ids, np.asarray(self.species)
        return arrays, {"fill": self.fill, "work0": int(self.work0)}

    def _restore(self, checkpoint: dict) -> None:
        arrays, meta = checkpoint["arrays"], checkpoint["meta"]
        try:
            self.engine.set_state({k[len("engine_"):]: v for k, v in arrays.items() if k.startswith("engine_")})
        except (ValueError, TypeError) as exc:
            raise InputError(f"{checkpoint['path']}: not a usable DEM checkpoint ({exc})") from None
        self.ids = np.asarray(arrays["ids"], dtype=np.int64)
        self.species = np.asarray(arrays["species"])
        self.fill = meta["fill"]
        self.box = np.array(self.scenario.box)
        self.work0 = int(meta["work0"])

    def _pour(self, scn: Scenario) -> None:
        d = scn.dem
        if d.gravity <= 0:
            raise InputError("dem.gravity: pouring needs gravity > 0; give a start state with particles.from")
        n = particle_count(scn)
        low, high = pour_region(scn)
        self.engine.start_pour(n=n, z_low=low, z_high=high, fraction=d.pour_fraction,
                               settle_ke=d.settle_ke, settle_max_time=d.settle_max_time)
        try:
            while self.engine.pour(POUR_CHUNK) != "done":
                pass
        except RuntimeError as exc:
            raise RunError(f"pouring failed: {exc}") from None
        batches, pour_steps, settle_steps, settled, short, inserted = self.engine.pour_stats()
        self.fill = {"particles": inserted, "batches": batches, "pour_region": [low, high],
                     "pour_time_tau": pour_steps * d.dt, "settle_time_tau": settle_steps * d.dt,
                     "settled": settled, "kinetic_energy_per_particle": self.engine.kinetic_energy,
                     "short_batches": short}

    @property
    def n_particles(self) -> int:
        return len(self.ids)

    def advance_to(self, t: float) -> None:
        """Run every step due by time t; a blow-up raises RunError (the trajectory so far stays)."""
        target = int(round(t / self.dt))
        if target > self.engine.step:
            try:
                self.engine.run(target - self.engine.step)
            except RuntimeError as exc:
                raise RunError(f"DEM stopped at t = {self.engine.step * self.dt:.6g}: {exc}") from None

    def positions(self) -> np.ndarray:
        return self.engine.positions()

    def velocities(self) -> np.ndarray:
        return self.engine.velocities()

    @property
    def step(self) -> int:
        return self.engine.step

    @property
    def discharged(self) -> int:
        return self.engine.discharged

    @property
    def n_inside(self) -> int:
        return self.engine.n_inside

    @property
    def work(self) -> int:
        """Particle-steps since the orifice opened (the throughput unit of DEM)."""
        return self.engine.particle_steps - self.work0

    def stats(self) -> dict:
        e = self.engine
        return {"steps": e.step, "dt": self.dt, "threads": e.threads, "neighbour_rebuilds": e.rebuilds,
                "pairs_listed": e.pairs, "contacts": e.contacts, "max_overlap": e.max_overlap,
                "kinetic_energy_per_particle": e.kinetic_energy, "fill": self.fill}
