"""The spot model (docs/physics.md §3) as a siloflow model: a packing, the Rust engine and its clock.

Spots enter at ``spot.injection_rate`` per tau, evenly spaced in time, each climbing the whole
packing at once (spots do not interact). Without an explicit rate the rate follows from the
target discharge Q: each spot drains ``N_s w`` particles, N_s the particles in a spot's reach
(``phi (2 R_s)^dim`` in bulk; measured on the packing, walls included), so
``rate = Q / (N_s w)``. With ``spot.relax`` every k-th spot step (:func:`relax_intervals`) is
followed by an elastic relaxation of the particles around it (docs/physics.md §7;
src/spot/relax.rs), which keeps the packing valid.

    >>> from siloflow.scenario import load_scenario
    >>> model = SpotModel(load_scenario("spot-quick"))          # doctest: +SKIP
    >>> model.advance_to(5.0); model.discharged                   # doctest: +SKIP
"""

from __future__ import annotations

import numpy as np

from siloflow import _engine
from siloflow.theory import particle_volume
from siloflow.models.bands import assign_bands
from siloflow.errors import InputError
from siloflow.models.base import EventClock, EventModel, model_inputs
from siloflow.scenario import Scenario
from siloflow.scenario.limits import DEFAULT_DISCHARGE
from siloflow.io.start_state import check_start_state, load_start_state
from siloflow.progress import Progress

#: Largest overlap (in d) left in a generated packing (docs/physics.md: below 1 % of d).
PACKING_TOLERANCE = 0.01
PACKING_MAX_SWEEPS = 4000          # the packing generator gives up (and says so) after this many


def spot_w(scenario: Scenario, phi: float) -> float:
    """``w`` from ``spot.w``, else ``dphi/phi`` (rule "phi") or ``dphi/phi^2`` (rule "phi2")."""
    s = scenario.spot
    if s.w is not None:
        return s.w
    return s.dphi_over_phi if s.w_rule == "phi" else s.dphi_over_phi / phi


#: How far (d) a spot's block may move between two relaxations with ``spot.relax_every =
#: "auto"`` (docs/physics.md §7.1): in the bulk, and while the spot is near the floor, where the
#: floor stops the block and what it pushes down piles up beside the orifice. Measured on the
#: 20k reference bed (benchmarks/RESULTS.md): 0.04 d in the bulk leaves 0.03-0.04 % of the
#: particles overlapping by more than 0.1 d (0.064 d: 0.3 %); by the floor 0.004 d leaves
#: 0-0.02 %, 0.008 d 0.16-0.2 %.
RELAX_TRAVEL = 0.04
RELAX_TRAVEL_FLOOR = 0.004
#: The longest path (in units of ``relax_reach``) a batch of steps may take: beyond it the block
#: reaches too far out of the ball relaxed around the path's middle (4: 0.01-0.04 %; 6: 0.3 %;
#: 8: 2-7 % overlapping by more than 0.1 d, whatever the travel).
RELAX_PATH = 4.0


def relax_intervals(scenario: Scenario, w: float) -> tuple[int, int]:
    """The spot steps between relaxations, in the bulk and near the floor: ``spot.relax_every``
    for both, or for ``"auto"`` the k with ``k w dz`` nearest ``RELAX_TRAVEL`` (and
    ``RELAX_TRAVEL_FLOOR`` near the floor), at most ``RELAX_PATH relax_reach / dz`` (beyond
    it the batch's path outgrows the relaxed ball).

    >>> from siloflow.scenario import load_scenario
    >>> scn = load_scenario("spot-silo-3d", ["spot.relax=true"])
    >>> relax_intervals(scn, 0.01), relax_intervals(scn, 0.0053), relax_intervals(scn, 0.05)
    ((20, 2), (20, 4), (4, 1))
    """
    s = scenario.spot
    if s.relax_every != "auto":
        return s.relax_every, s.relax_every
    longest = int(min(1000.0, max(1.0, RELAX_PATH * s.relax_reach / s.dz)))  # 1000: relax_every's own bound

    def steps(travel: float) -> int:
        k = travel / (w * s.dz)  # huge (or inf) for a tiny w
        return longest if k >= longest else max(1, round(k))
    return steps(RELAX_TRAVEL), steps(RELAX_TRAVEL_FLOOR)


def particles_per_spot(phi: float, radius: float, dimension: int) -> float:
    """``N_s = phi (D/d)^dim``: the particles inside one spot's reach (D = 2 R_s), in bulk."""
    return phi * (2.0 * radius) ** dimension


def measured_particles_per_spot(positions: np.ndarray, box: np.ndarray, radius: float,
                                fill_height: float, seed: int, samples: int = 4000) -> float:
    """Mean number of particle centres within ``radius`` of random points of the packing
    (uniform across the container, between one spot radius above the floor and below the
    fill height): N_s as the spots will meet it, walls and their looser layers included."""
    from scipy.spatial import cKDTree

    rng = np.random.default_rng(seed)
    lo, hi = box[:, 0].copy(), box[:, 1].copy()
    lo[-1], hi[-1] = radius, max(radius + 1e-9, fill_height - radius)
    points = rng.uniform(lo, hi, size=(samples, len(lo)))
    ok = positions[np.isfinite(positions[:, -1])]
    return float(cKDTree(ok).query_ball_point(points, radius, return_length=True).mean())


class SpotModel(EventModel):
    name = "spot"
    # two epochs of spots (src/spot/mod.rs: EPOCH = 16, the spots that climb at once): a few ms
    # to ~0.1 s a call
    events_per_call = 32

    def __init__(self, scenario: Scenario, threads: int | None = None, checkpoint: dict | None = None, *,
                 progress: bool = False):
        self.scenario = scn = scenario = model_inputs("spot", scenario, threads)
        c, o, sp = scn.container, scn.orifice, scn.spot
        self.dimension = dim = scn.dimension
        if scn.particles.from_:
            state = load_start_state(scn.particles.from_, dim)
            check_start_state(state, scn)
            positions = np.ascontiguousarray(state.positions, dtype=np.float64)
            area = c.width * (c.depth if dim == 3 else 1.0)
            # the bed's own top: container.fill_height may lie up to half the bed above it
            # (scenario/schema.py), and the empty space there is no packing a spot meets
            bed_top = float(np.nanmax(positions[:, -1])) + 0.5
            fill = min(c.fill_height, bed_top)
            self.packing = {"source": state.source,
                            "packing_fraction": len(positions) * particle_volume(dim) / (area * bed_top)}
        else:
            # minutes for the 10^5 spheres of a tall 3D silo: a bar (at most PACKING_MAX_SWEEPS;
            # it stops once every overlap is below the tolerance, past the growth's first 40 %)
            n = scn.particles.packing_fraction * c.width * (c.depth if dim == 3 else 1.0) * c.fill_height \
                / particle_volume(dim)
            with Progress(PACKING_MAX_SWEEPS, f"packing {n:,.0f} particles", unit="sweep",
                          enabled=progress) as bar:
                def show(sweeps: int, overlap: float) -> None:
                    bar.update(sweeps - bar.done, max_overlap=f"{overlap:.3g}")
                positions, (sweeps, overlap, phi) = _engine.random_packing(
                    dimension=dim, width=c.width, depth=c.depth, fill_height=c.fill_height,
                    packing_fraction=scn.particles.packing_fraction, tolerance=PACKING_TOLERANCE,
                    max_sweeps=PACKING_MAX_SWEEPS, seed=scn.seed, progress=show if progress else None)
            fill = c.fill_height
            self.packing = {"source": "generated", "packing_fraction": phi, "sweeps": sweeps,
                            "max_overlap": overlap, "relaxed": bool(overlap <= PACKING_TOLERANCE)}
        if len(positions) == 0:
            raise InputError("particles: the packing is empty (container too small?)")
        phi = self.packing["packing_fraction"]
        self.w = spot_w(scn, phi)
        self.relax_every, self.relax_every_floor = relax_intervals(scn, self.w)
        self.box = np.array(scn.box)
        # Each spot drains N_s w particles; N_s as the spots meet it in this container (walls
        # cut spots short: 64 rather than 72 particles in the 8 d deep correlation silo).
        self.n_s = measured_particles_per_spot(positions, self.box, sp.radius, fill, scn.seed)
        self.n_s_bulk = particles_per_spot(phi, sp.radius, dim)
        rate = sp.injection_rate if sp.injection_rate is not None else \
            (sp.discharge or DEFAULT_DISCHARGE) / (self.n_s * self.w)
        self.clock = EventClock(rate)
        top = max(c.fill_height, scn.run.reinsert_height or 0.0, float(np.nanmax(positions[:, -1])))
        self.engine = _engine.SpotModel(
            positions=positions, width=c.width, depth=c.depth, orifice_width=o.width,
            orifice_shape=o.shape, radius=sp.radius, b_s=sp.b_s, dz=sp.dz, w=self.w, rule=sp.rule,
            reinsert=scn.run.reinsert, relax=(sp.relax_strength, sp.relax_reach) if sp.relax else None,
            relax_every=self.relax_every, relax_every_floor=self.relax_every_floor,
            relax_tolerance=sp.relax_tolerance, ceiling=2.0 * top + 4.0 * sp.radius, seed=scn.seed, threads=threads or 0)
        self.ids = np.arange(len(positions), dtype=np.int64)
        self.species = assign_bands(positions[:, -1], fill, scn.bands.count)
        if checkpoint is not None:
            self._restore(checkpoint)

    #: Arrays of the engine's state(): positions, their order in the cells, the particles waiting
    #: to rain back, counters and the reinsertion's random stream (the start packing and what it
    #: sets, N_s and the rate, come again from the scenario).
    state_names = ("positions", "cell_order", "departed", "counters", "rng")

    def inject(self, n: int, last: bool) -> None:
        """The particles that left rain back after the last call of a snapshot interval
        (src/spot/mod.rs: epochs), so that a frame holds every particle; how the spots are
        split into calls changes nothing."""
        self.engine.inject(n, rain_back=last)

    @property
    def injection_rate(self) -> float:
        return self.clock.rate

    def stats(self) -> dict:
        return {"spots": self.engine.spots, "spot_steps": self.engine.spot_steps, "threads": self.engine.threads,
                "particle_moves": self.engine.particle_moves, "relax_moves": self.engine.relax_moves,
                "relax": self.scenario.spot.relax, "relax_every": self.relax_every if self.scenario.spot.relax else None,
                "relax_every_floor": self.relax_every_floor if self.scenario.spot.relax else None,
                "w": self.w, "N_s": self.n_s, "N_s_formula": self.n_s_bulk,
                "injection_rate": self.clock.rate, "b_s": self.scenario.spot.b_s,
                "rule": self.scenario.spot.rule, "packing": self.packing}
