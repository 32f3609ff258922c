"""The void model (SPEC.md §2) as a siloflow model: the Rust lattice plus its clock.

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

from . import _engine
from .bands import assign_bands
from .models import EventClock
from .scenario import Scenario

#: Lattice constants of touching unit disks and the diffusion length b = d_x^2 / (2 h).
DX, H, B = _engine.LATTICE_DX, _engine.LATTICE_H, _engine.LATTICE_B


class VoidModel:
    name = "void"
    dimension = 2
    has_velocities = False

    def __init__(self, scenario: Scenario):
        c, o = scenario.container, scenario.orifice
        self.scenario = scenario
        self.lattice = _engine.VoidLattice(
            width=c.width, fill_height=c.fill_height, orifice_width=o.width,
            orifice_shape=o.shape, reinsert=scenario.run.reinsert, seed=scenario.seed)
        self.clock = EventClock(scenario.void.injection_rate)
        start = self.lattice.positions()
        self.ids = np.arange(len(start), dtype=np.int64)
        self.species = assign_bands(start[:, 1], c.fill_height, scenario.bands.count)
        self.box = np.array(scenario.box)

    @property
    def n_particles(self) -> int:
        return self.lattice.n_particles

    def advance_to(self, t: float) -> None:
        """Inject every void due by time t (GIL released inside)."""
        self.lattice.inject(self.clock.due(t))

    def positions(self) -> np.ndarray:
        return self.lattice.positions()

    def velocities(self):
        return None

    @property
    def step(self) -> int:
        """Voids injected so far: the model's event counter, used as the H5MD step."""
        return self.clock.count

    @property
    def discharged(self) -> int:
        return self.lattice.voids

    @property
    def n_inside(self) -> int:
        return self.lattice.n_inside

    @property
    def work(self) -> int:
        """Particle moves so far (the throughput unit of the void model)."""
        return self.lattice.moves

    def stats(self) -> dict:
        return {"voids": self.lattice.voids, "void_moves": self.lattice.moves,
                "starved_injections": self.lattice.starved, "b": B,
                "lattice_dx": DX, "lattice_h": H, "orifice_sites": self.lattice.orifice_sites}
