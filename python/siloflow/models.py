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


class EngineModel:
    """What every model shares: a Rust ``engine`` (with ``positions()``, ``discharged`` and
    ``n_inside``), read through the same names by the run loop."""

    def prepare(self, *, save=None, progress: bool = False) -> None:
        """Work before the first frame that checkpoints of its own (DEM's pour); none here."""

    def positions(self):
        return self.engine.positions()

    @property
    def discharged(self) -> int:
        return self.engine.discharged

    @property
    def n_inside(self) -> int:
        return self.engine.n_inside


class EventModel(EngineModel):
    """What the void and spot models share: a Rust engine driven by injected events (voids,
    spots) on an :class:`EventClock`, without velocities. Subclasses set ``engine`` (with
    ``inject(n)``, ``positions()``, ``discharged``, ``n_inside``, ``particle_moves``),
    ``clock``, ``ids``, ``species`` and ``box``."""

    has_velocities = False
    state_names: tuple[str, ...] = ()

    def checkpoint_state(self) -> tuple[dict, dict]:
        """The engine's state arrays (named by ``state_names``) and the clock, for a checkpoint."""
        return dict(zip(self.state_names, self.engine.state())), {"clock_count": int(self.clock.count)}

    def _restore(self, checkpoint: dict) -> None:
        a = checkpoint["arrays"]
        try:
            self.engine.set_state(*(a[k] for k in self.state_names))
        except (ValueError, TypeError, KeyError) as exc:
            raise InputError(f"{checkpoint['path']}: not a usable {self.name} checkpoint ({exc})") from None
        self.clock.count = int(checkpoint["meta"]["clock_count"])

    def advance_to(self, t: float) -> None:
        """Inject every event due by time t (the engine releases the GIL)."""
        self.engine.inject(self.clock.due(t))

    def velocities(self):
        return None

    @property
    def step(self) -> int:
        """Events injected so far: the model's counter, used as the H5MD step."""
        return self.clock.count

    @property
    def work(self) -> int:
        """Particle moves so far: the throughput unit of event models."""
        return self.engine.particle_moves


#: Models whose state can be checkpointed and resumed (``siloflow run --resume``).
CHECKPOINTED = ("void", "spot", "dem")


def build_model(scenario: Scenario, threads: int | None = None, checkpoint: dict | None = None):
    """The model of a scenario; ``threads`` is for the models that use them (DEM);
    ``checkpoint`` (from :func:`siloflow.checkpoint.load_checkpoint`) restores a saved state.
    Call its ``prepare()`` before the first frame (DEM pours and settles its bed there)."""
    if checkpoint is not None and scenario.model not in CHECKPOINTED:
        raise InputError(f"--resume: the {scenario.model} model has no checkpoints yet "
                         f"(resumable: {', '.join(CHECKPOINTED)})")
    if scenario.model == "void":
        from .void import VoidModel
        return VoidModel(scenario, checkpoint=checkpoint)
    if scenario.model == "spot":
        from .spot import SpotModel
        return SpotModel(scenario, checkpoint=checkpoint)
    if scenario.model == "dem":
        from .dem import DemModel
        return DemModel(scenario, threads=threads, checkpoint=checkpoint)
    raise InputError(f"model: {scenario.model!r} is not available in this version yet "
                     f"(available: void, spot, dem)")
