"""The three models of one silo behind one protocol (:class:`~siloflow.models.base.Model`):
the void lattice, the spot model and DEM, each a thin Python shell around its engine in Rust,
plus the start states they share (a packing made by the engine, or read from a LAMMPS data
file, an H5MD frame or a run directory).

    >>> from siloflow.scenario import load_scenario
    >>> from siloflow.models import build_model
    >>> model = build_model(load_scenario("void-quick"))
    >>> model.advance_to(1.0); model.discharged > 0
    True
"""

from siloflow.models.base import CHECKPOINTED, EventClock, Model, build_model

__all__ = ["CHECKPOINTED", "EventClock", "Model", "build_model"]
