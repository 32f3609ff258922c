"""The void model (docs/physics.md §2) as a siloflow model: the Rust lattice plus its clock.

Voids have no speed of their own: a run injects them at ``void.injection_rate`` per tau, evenly
spaced in time (void k at t = k / rate), and each climbs instantaneously. The particle count
drained equals the voids injected, so the discharge is set by the rate.

    >>> from siloflow.scenario import load_scenario
    >>> model = VoidModel(load_scenario("void-quick"))
    >>> model.advance_to(2.0); model.discharged
    20
"""

from __future__ import annotations

import numpy as np

from siloflow import _engine
from siloflow.models.bands import assign_bands
from siloflow.models.base import EventClock, EventModel, model_inputs
from siloflow.scenario import Scenario

#: Lattice constants of touching unit disks and the diffusion length b = d_x^2 / (2 h).
DX, H, B = _engine.LATTICE_DX, _engine.LATTICE_H, _engine.LATTICE_B


class VoidModel(EventModel):
    name = "void"
    dimension = 2
    events_per_call = 20_000  # ~0.2 s of voids (benchmarks/RESULTS.md: 94,600 voids/s)

    def __init__(self, scenario: Scenario, checkpoint: dict | None = None):
        scenario = model_inputs("void", scenario)
        c, o = scenario.container, scenario.orifice
        self.scenario = scenario
        self.engine = _engine.VoidLattice(
            width=c.width, fill_height=c.fill_height, orifice_width=o.width,
            orifice_shape=o.shape, reinsert=scenario.run.reinsert, seed=scenario.seed)
        self.clock = EventClock(scenario.void.injection_rate)
        start = self.engine.positions()
        self.ids = np.arange(len(start), dtype=np.int64)
        self.species = assign_bands(start[:, 1], c.fill_height, scenario.bands.count)
        self.box = np.array(scenario.box)
        if checkpoint is not None:
            self._restore(checkpoint)

    #: Names of the arrays the engine's state() returns and set_state() takes, in order: the
    #: lattice (where each particle is), its counters and random stream.
    state_names = ("site_of", "counters", "rng")

    @property
    def n_particles(self) -> int:
        return self.engine.n_particles

    def stats(self) -> dict:
        return {"voids": self.engine.discharged, "void_moves": self.engine.particle_moves,
                "starved_injections": self.engine.starved, "b": B,
                "lattice_dx": DX, "lattice_h": H, "orifice_sites": self.engine.orifice_sites}
