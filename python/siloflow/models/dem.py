"""DEM (docs/physics.md §4) as a siloflow model: the Rust engine, its pouring and the run clock.

Without ``particles.from`` the model pours ``particles.count`` spheres (default: the packing
fraction ``particles.packing_fraction`` times the container volume up to ``fill_height``) from
the region ``dem.pour_low < z < dem.pour_high`` with the orifice closed, lets the bed settle
until its kinetic energy per particle is below ``dem.settle_ke``, and then opens the orifice:
that moment is t = 0 of the trajectory. With ``particles.from`` the run starts from that state
at t = 0 with the orifice as configured.

Pouring and settling a big silo takes hours, so it checkpoints too: the constructor only sets
the pour up, and :meth:`DemModel.prepare` pours, calling ``save()`` every
:func:`pour_checkpoint_steps` steps of the pour (``run.checkpoint_every`` x
``run.snapshot_interval`` of simulated time, rounded up to whole pour checks of 100 steps;
counted from the start of the pour, so the same steps whatever the interruptions) and once when
the bed has settled. :meth:`DemModel.checkpoint_state` then holds the engine's state and the
pour's (``DemEngine.pour_state``: phase, counts, last batch, step counters, the random stream
as seed + draws) and no trajectory facts (frames start when the orifice opens); a model built
from such a checkpoint continues the pour bit for bit. It shows progress (inserted of total
particles, then settling time with the kinetic energy against ``dem.settle_ke``) when asked.

    >>> from siloflow.scenario import load_scenario
    >>> model = DemModel(load_scenario("dem-quick"))          # doctest: +SKIP
    >>> model.prepare()                                         # pour and settle  # doctest: +SKIP
    >>> model.advance_to(1.0); model.discharged                 # doctest: +SKIP
"""

from __future__ import annotations

import math

import numpy as np

from siloflow import _engine
from siloflow.theory import particle_volume
from siloflow.models.bands import assign_bands
from siloflow.errors import InputError, RunError
from siloflow.interrupt import check_requested
from siloflow.models.base import EngineModel, finite_time, model_inputs
from siloflow.progress import Progress
from siloflow.scenario import Scenario
from siloflow.scenario.limits import particles_needed, pour_estimate
from siloflow.io.start_state import check_start_state, load_start_state

#: Steps per engine call while pouring (the GIL is released inside each); a multiple of
#: ``DemEngine.POUR_CHECK_EVERY``, as every call's length must be for a resumable pour.
POUR_CHUNK = 20_000
#: Particle-steps per engine call while draining (about a second on one core).
PARTICLE_STEPS_PER_CALL = 2_000_000


def particle_count(scenario: Scenario) -> int:
    """``particles.count``, else ``phi W D H / (pi/6)`` for the fill height H."""
    return int(round(particles_needed(scenario)))


def pour_checkpoint_steps(scenario: Scenario) -> int:
    """Steps of the pour between its checkpoints: ``run.checkpoint_every`` snapshots' worth of
    simulated time, rounded up to a multiple of the engine's pour check (100 steps)."""
    check = _engine.DemEngine.POUR_CHECK_EVERY
    steps = scenario.run.checkpoint_every * scenario.run.snapshot_interval / scenario.dem.dt
    return max(1, math.ceil(steps / check - 1e-9)) * check


def pour_region(scenario: Scenario) -> tuple[float, float]:
    return scenario.pour_region


class DemModel(EngineModel):
    name = "dem"
    dimension = 3
    has_velocities = True

    def __init__(self, scenario: Scenario, threads: int | None = None, checkpoint: dict | None = None):
        self.scenario = scn = model_inputs("dem", scenario, threads)
        c, o, d, r = scn.container, scn.orifice, scn.dem, scn.run
        self.dt = d.dt
        self.engine = _engine.DemEngine(
            width=c.width, depth=c.depth, orifice_width=o.width, orifice_shape=o.shape,
            contact=d.contact, kn=d.kn, kt=d.kt, gamma_n=d.gamma_n, gamma_t=d.gamma_t, mu=d.mu,
            mu_walls=d.mu_walls, dt=d.dt, gravity=d.gravity, skin=d.skin, max_overlap=d.max_overlap,
            reinsert_height=r.reinsert_height if r.reinsert else None, threads=threads or 0,
            seed=scn.seed)
        self.fill = {}
        #: True until the bed is poured and settled (see :meth:`prepare`)
        self.pouring = False
        if checkpoint is not None and "pour" not in checkpoint["meta"]:
            self._restore(checkpoint)
            return
        if checkpoint is None and scn.particles.from_:
            state = load_start_state(scn.particles.from_, 3)
            check_start_state(state, scn)
            self.engine.add_particles(np.ascontiguousarray(state.positions, dtype=np.float64),
                                      velocities=None if state.velocities is None
                                      else np.ascontiguousarray(state.velocities, dtype=np.float64),
                                      omegas=None if state.omegas is None
                                      else np.ascontiguousarray(state.omegas, dtype=np.float64),
                                      ids=np.arange(len(state.positions), dtype=np.int64))
            self.engine.setup()
            self.fill = {"source": state.source}
            self._open(state.ids)
            return
        self._start_pour(checkpoint)

    def _open(self, file_ids) -> None:
        """Open the orifice: t = 0 of the trajectory (ids, colour bands and bed figures)."""
        c = self.scenario.container
        self.engine.open_orifice()
        start = self.engine.positions()
        # the engine numbers particles 0..N-1; a start state keeps the ids of its file
        self.ids = np.arange(len(start), dtype=np.int64) if file_ids is None else np.asarray(file_ids, dtype=np.int64)
        top = float(np.nanmax(start[:, 2])) + 0.5 if len(start) else c.fill_height
        self.fill["bed_height"] = top
        self.fill["packing_fraction"] = len(start) * particle_volume(3) / (c.width * c.depth * top) if len(start) else 0.0
        self.species = assign_bands(start[:, 2], top, self.scenario.bands.count)
        self.box = np.array(self.scenario.box)
        self.work0 = self.engine.particle_steps

    def checkpoint_state(self) -> tuple[dict, dict]:
        """Arrays and JSON-able facts that :meth:`_restore` (``checkpoint=``) continues from
        bit for bit: the engine's whole state plus what the model derived at the start, or,
        while pouring, plus the pour's state (meta ``pour``: phase, inserted, step)."""
        arrays = {f"engine_{k}": v for k, v in self.engine.state().items()}
        if self.pouring:
            arrays["pour_scalars"] = self.engine.pour_state()["scalars"]
            stats = self.engine.pour_stats()
            return arrays, {"pour": {"phase": self.engine.pour_phase, "inserted": stats[5],
                                     "batches": stats[0], "step": int(self.engine.step)},
                            "fill": {}, "work0": 0}
        arrays["ids"], arrays["species"] = self.ids, np.asarray(self.species)
        return arrays, {"fill": self.fill, "work0": int(self.work0)}

    def _set_engine_state(self, checkpoint: dict) -> None:
        arrays = checkpoint["arrays"]
        try:
            self.engine.set_state({k[len("engine_"):]: v for k, v in arrays.items() if k.startswith("engine_")})
            if self.pouring:
                self.engine.set_pour_state({"scalars": arrays["pour_scalars"]})
        except (ValueError, TypeError, KeyError) as exc:
            raise InputError(f"{checkpoint['path']}: not a usable DEM checkpoint ({exc})") from None

    def _restore(self, checkpoint: dict) -> None:
        arrays, meta = checkpoint["arrays"], checkpoint["meta"]
        self._set_engine_state(checkpoint)
        self.ids = np.asarray(arrays["ids"], dtype=np.int64)
        self.species = np.asarray(arrays["species"])
        self.fill = meta["fill"]
        self.box = np.array(self.scenario.box)
        self.work0 = int(meta["work0"])

    def _start_pour(self, checkpoint: dict | None) -> None:
        """Set the pour up, afresh or from a checkpoint taken during it."""
        scn, d = self.scenario, self.scenario.dem
        if d.gravity <= 0:
            raise InputError("dem.gravity: pouring needs gravity > 0; give a start state with particles.from")
        low, high = pour_region(scn)
        self.engine.start_pour(n=particle_count(scn), z_low=low, z_high=high, fraction=d.pour_fraction,
                               settle_ke=d.settle_ke, settle_max_time=d.settle_max_time)
        self.pouring = True
        if checkpoint is not None:
            self._set_engine_state(checkpoint)

    def _pour_chunk(self, steps: int) -> str:
        """One engine call of the pour (a seam for tests that interrupt it)."""
        return self.engine.pour(steps)

    def prepare(self, *, save=None, progress: bool = False) -> None:
        """Pour and settle the bed (or what is left of it), then open the orifice.

        ``save()``, when given, is called every :func:`pour_checkpoint_steps` steps of the pour
        and when it is done (the caller writes the checkpoint, e.g. with
        :func:`siloflow.checkpoint.save_checkpoint`); ``progress`` shows a bar or log lines."""
        if not self.pouring:
            return
        e, d = self.engine, self.scenario.dem
        every = pour_checkpoint_steps(self.scenario)
        with _PourReport(self.scenario, e, enabled=progress) as report:
            phase = e.pour_phase
            try:
                while phase != "done":
                    check_requested()
                    phase = self._pour_chunk(min(POUR_CHUNK, every - e.step % every))
                    report.update(phase)
                    if save is not None and (phase == "done" or e.step % every == 0):
                        save()
            except RuntimeError as exc:
                raise RunError(f"{'settling' if e.pour_phase == 'settling' else 'pouring'} failed: {exc}") from None
        batches, pour_steps, settle_steps, settled, short, inserted = e.pour_stats()
        self.fill = {"particles": inserted, "batches": batches, "pour_region": list(pour_region(self.scenario)),
                     "pour_time_tau": pour_steps * d.dt, "settle_time_tau": settle_steps * d.dt,
                     "settled": settled, "kinetic_energy_per_particle": e.kinetic_energy,
                     "short_batches": short}
        self.pouring = False
        self._open(None)

    def _poured(self) -> None:
        """The drainage's methods need the bed: a pour not yet run says so (not an AttributeError)."""
        if self.pouring:
            raise RunError("DEM: the bed is not poured yet: call prepare() first (it pours and settles "
                           "the bed, then opens the orifice)")

    @property
    def n_particles(self) -> int:
        self._poured()
        return len(self.ids)

    def positions(self) -> np.ndarray:
        self._poured()
        return self.engine.positions()

    def advance_to(self, t: float) -> None:
        """Run every step due by time t; a blow-up raises RunError (the trajectory so far stays).
        Steps go in calls of about PARTICLE_STEPS_PER_CALL particle-steps, between which Python
        answers Ctrl-C (a step does not depend on how the steps are split into calls)."""
        self._poured()
        target = int(round(finite_time(t) / self.dt))
        chunk = max(1, PARTICLE_STEPS_PER_CALL // max(1, self.engine.n_inside))
        try:
            while target > self.engine.step:
                check_requested()
                self.engine.run(min(chunk, target - self.engine.step))
        except RuntimeError as exc:
            raise RunError(f"DEM stopped at t = {self.engine.step * self.dt:.6g}: {exc}") from None

    def velocities(self) -> np.ndarray:
        self._poured()
        return self.engine.velocities()

    @property
    def step(self) -> int:
        return self.engine.step

    @property
    def work(self) -> int:
        """Particle-steps since the orifice opened (the throughput unit of DEM)."""
        self._poured()
        return self.engine.particle_steps - self.work0

    def stats(self) -> dict:
        e = self.engine
        return {"steps": e.step, "dt": self.dt, "threads": e.threads, "neighbour_rebuilds": e.rebuilds,
                "pairs_listed": e.pairs, "contacts": e.contacts, "max_overlap": e.max_overlap,
                "kinetic_energy_per_particle": e.kinetic_energy, "fill": self.fill}


class _PourReport:
    """Progress of a pour: its time against the time its batches take to fall
    (:func:`~siloflow.scenario.limits.pour_estimate`; counted in particles, the estimate grew
    between batches, seconds claimed for days of a pour with little gravity), then settling
    time (of at most ``dem.settle_max_time``) with the kinetic energy per particle against
    ``dem.settle_ke``."""

    def __init__(self, scenario: Scenario, engine, *, enabled: bool):
        self.name, self.engine, self.enabled = scenario.name, engine, enabled
        self.dt, self.ke_target = scenario.dem.dt, scenario.dem.settle_ke
        self.total_particles, self.max_time = particle_count(scenario), scenario.dem.settle_max_time
        pour = pour_estimate(scenario, self.total_particles)
        # the pour ends as its last batch goes in: one fall before the estimate's end
        self.pour_tau = pour["tau"] * max(pour["batches"] - 1, 1) / pour["batches"] if pour else None
        self.bar, self.settling, self.shown = None, False, 0.0

    def update(self, phase: str) -> None:
        if not self.enabled:
            return
        batches, pour_steps, settle_steps, _, _, inserted = self.engine.pour_stats()
        if self.bar is None and phase == "pouring":
            self.bar = Progress(self.pour_tau or self.total_particles, f"{self.name} pouring",
                                unit="tau" if self.pour_tau else "particles")
        if not self.settling:
            if self.bar is not None:
                done = pour_steps * self.dt if self.pour_tau else inserted
                self.bar.update(done - self.shown, particles=f"{inserted}/{self.total_particles}", batches=batches)
                self.shown = done
            if phase == "pouring":
                return
            self.close()
            self.settling, self.shown = True, 0.0
            self.bar = Progress(self.max_time, f"{self.name} settling", unit="tau")
        now = settle_steps * self.dt
        self.bar.update(now - self.shown, ke=f"{self.engine.kinetic_energy:.3g}", target=f"{self.ke_target:.3g}")
        self.shown = now

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()
            self.bar = None

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
