"""The model protocol, which class runs each ``model =`` of a scenario, and what they share.

Every model offers the run loop the same small surface, :class:`Model`; the run loop never
asks which model it drives.
"""

from __future__ import annotations

import math
from typing import Protocol, runtime_checkable

import numpy as np

from siloflow.errors import InputError
from siloflow.interrupt import check_requested
from siloflow.scenario import Scenario


@runtime_checkable
class Model(Protocol):
    """What the run loop needs of a model (void, spot and DEM all provide it).

    ``ids``/``species`` are per particle (stable ids, colour bands), ``box`` the container's
    ``(dim, 2)`` bounds; ``step`` counts the model's own steps or events and ``work`` its unit
    of throughput (particle moves or particle-steps).
    """

    name: str
    dimension: int
    has_velocities: bool
    ids: np.ndarray
    species: np.ndarray
    box: np.ndarray

    def prepare(self, *, save=None, progress: bool = False) -> None: ...
    def advance_to(self, t: float) -> None: ...
    def positions(self) -> np.ndarray: ...
    def velocities(self) -> np.ndarray | None: ...
    def checkpoint_state(self) -> tuple[dict, dict]: ...
    def stats(self) -> dict: ...

    @property
    def step(self) -> int: ...
    @property
    def discharged(self) -> int: ...
    @property
    def n_inside(self) -> int: ...
    @property
    def work(self) -> int: ...


#: More worker threads than this per core cannot help and may not start (each has its own stack).
MAX_THREADS_PER_CORE = 8


def max_threads() -> int:
    """The most worker threads a model takes on this machine (the command line's limit too)."""
    import os

    return MAX_THREADS_PER_CORE * (os.cpu_count() or 1)


def model_inputs(name: str, scenario, threads: int | None = None) -> Scenario:
    """A model's constructor arguments, checked (the Python API's; the command line checks its
    own): ``scenario`` a :class:`Scenario` of this model (or a scenario's name or file, loaded),
    ``threads`` None or a whole number from 0 (one per core) to MAX_THREADS_PER_CORE per core."""
    if isinstance(scenario, str):
        from siloflow.scenario import load_scenario
        scenario = load_scenario(scenario)
    if not isinstance(scenario, Scenario):
        raise TypeError(f"{name} model: scenario must be a Scenario (siloflow.scenario.load_scenario) or a "
                        f"scenario's name, not {type(scenario).__name__}")
    if scenario.model != name:
        raise InputError(f"{scenario.name}: a {scenario.model} scenario, not a {name} one (build_model picks "
                         "the model a scenario names)")
    most = max_threads()
    if threads is not None and (isinstance(threads, bool) or not isinstance(threads, int)
                                or not 0 <= threads <= most):
        raise ValueError(f"threads must be None or a whole number from 0 (one per core) to {most} "
                         f"({MAX_THREADS_PER_CORE} per core), not {threads!r}")
    # checked again as load_scenario checks a file: a Scenario built directly or changed since
    # (its fields take any value) would reach the engines unchecked (a lattice of 1e12 sites
    # aborted the interpreter; spot.dz = 0 divided by zero)
    from siloflow.scenario.schema import validate
    return validate(scenario.model_dump(by_alias=True, exclude_none=True), f"{name} model: scenario {scenario.name!r}",
                    fill_height_given=True)


def finite_time(t) -> float:
    """``advance_to``'s time, checked: a finite number (NaN and infinity gave numpy and
    overflow errors)."""
    try:
        t = float(t)
    except (TypeError, ValueError):
        raise TypeError(f"t must be a time in tau, not {t!r}") from None
    if not math.isfinite(t):
        raise ValueError(f"t must be a finite time in tau, not {t}")
    return t


class EventClock:
    """Events (voids, spots) at a steady rate per tau, evenly spaced: event k at t = k / rate.

    The event models have no time of their own; this turns a time into a count of events due.
    """

    def __init__(self, rate: float):
        self.rate = rate
        self.count = 0

    def due(self, t: float) -> int:
        """How many more events are due by time t (and count them as done)."""
        target = math.floor(self.rate * finite_time(t) + 1e-9)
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
    #: Events per engine call: Python answers Ctrl-C between calls (the engine runs without the
    #: GIL), so a call should last well under a second. Events are independent of how they are
    #: split into calls, so this changes no result.
    events_per_call = 1000

    def checkpoint_state(self) -> tuple[dict, dict]:
        """The engine's state arrays (named by ``state_names``) and the clock, for a checkpoint."""
        return dict(zip(self.state_names, self.engine.state())), {"clock_count": int(self.clock.count)}

    def _restore(self, checkpoint: dict) -> None:
        a = checkpoint["arrays"]
        missing = [k for k in self.state_names if k not in a]
        if missing:
            raise InputError(f"{checkpoint['path']}: not a usable {self.name} checkpoint: no "
                             f"{', '.join(missing)} (written by another siloflow version?)")
        try:
            self.engine.set_state(*(a[k] for k in self.state_names))
        except (ValueError, TypeError, KeyError) as exc:
            raise InputError(f"{checkpoint['path']}: not a usable {self.name} checkpoint ({exc})") from None
        self.clock.count = int(checkpoint["meta"]["clock_count"])

    def advance_to(self, t: float) -> None:
        """Inject every event due by time t (the engine releases the GIL), in calls of at most
        ``events_per_call`` so that Ctrl-C is answered during a long snapshot interval."""
        n = self.clock.due(t)
        while n > 0:
            check_requested()
            k = min(n, self.events_per_call)
            n -= k
            self.inject(k, last=n == 0)

    def inject(self, n: int, last: bool) -> None:
        """``n`` events; ``last``: the last call before time t."""
        self.engine.inject(n)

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


def build_model(scenario: Scenario, threads: int | None = None, checkpoint: dict | None = None, *,
                progress: bool = False) -> Model:
    """The model of a scenario; ``threads`` is for the models that use them (DEM, spot; None or
    0: one per core);
    ``checkpoint`` (from :func:`siloflow.run.checkpoint.load_checkpoint`) restores a saved state;
    ``progress``: a bar for the spot model's packing, which takes minutes for a tall 3D silo.
    Call its ``prepare()`` before the first frame (DEM pours and settles its bed there)."""
    if isinstance(scenario, str):
        from siloflow.scenario import load_scenario
        scenario = load_scenario(scenario)
    if checkpoint is not None and scenario.model not in CHECKPOINTED:
        raise InputError(f"--resume: the {scenario.model} model has no checkpoints yet "
                         f"(resumable: {', '.join(CHECKPOINTED)})")
    if scenario.model == "void":
        from siloflow.models.void import VoidModel
        return VoidModel(scenario, checkpoint=checkpoint)
    if scenario.model == "spot":
        from siloflow.models.spot import SpotModel
        return SpotModel(scenario, threads=threads, checkpoint=checkpoint, progress=progress)
    if scenario.model == "dem":
        from siloflow.models.dem import DemModel
        return DemModel(scenario, threads=threads, checkpoint=checkpoint)
    raise InputError(f"model: {scenario.model!r} is not available in this version yet "
                     f"(available: void, spot, dem)")
