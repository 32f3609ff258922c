"""Which class runs each ``model =`` of a scenario, and what they share.

Every model offers the same small surface to the run loop: ``ids``, ``species``, ``box``,
``dimension``, ``has_velocities``, ``advance_to(t)``, ``positions()``, ``velocities()``,
``step``, ``discharged``, ``n_inside``, ``work`` and ``stats()``.
"""

from __future__ import annotations

import math

from .errors import InputError
from .scenario import Scenario


class EventClock:
    """Events (voids, spots) at a steady rate per tau, evenly spaced: event k at t = k / rate.

    The event models have no time of their own; this turns a time into a count of events due.
    """

    def __init__(self, rate: float):
        self.rate = rate
        self.count = 0

    def due(self, t: float) -> int:
        """How many more events are due by time t (and count them as done)."""
        target = math.floor(self.rate * t + 1e-9)
        n = max(0, target - self.count)
        self.count += n
        return n


def build_model(scenario: Scenario, threads: int | None = None):
    """The model of a scenario; ``threads`` is for the models that use them (DEM)."""
    if scenario.model == "void":
        from .void import VoidModel
        return VoidModel(scenario)
    if scenario.model == "spot":
        from .spot import SpotModel
        return SpotModel(scenario)
    if scenario.model == "dem":
        from .dem import DemModel
        return DemModel(scenario, threads=threads)
    raise InputError(f"model: {scenario.model!r} is not available in this version yet "
                     f"(available: void, spot, dem)")
