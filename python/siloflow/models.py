"""Which class runs each ``model =`` of a scenario. Every model offers the same small surface:
``ids``, ``species``, ``box``, ``dimension``, ``advance_to(t)``, ``positions()``,
``velocities()``, ``step``, ``discharged``, ``n_inside``, ``work`` and ``stats()``."""

from __future__ import annotations

from .errors import InputError
from .scenario import Scenario


def build_model(scenario: Scenario):
    if scenario.model == "void":
        from .void import VoidModel
        return VoidModel(scenario)
    raise InputError(f"model: {scenario.model!r} is not available in this version yet "
                     f"(available: void)")
