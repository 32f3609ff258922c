"""Type stubs of the compiled engine (src/python/*.rs). Every constructor argument is required
and keyword-only: the defaults live in the scenario schema (siloflow.scenario.schema), and the
model classes in siloflow.models pass them all from a resolved scenario."""

from typing import Callable, Literal

import numpy as np
from numpy.typing import NDArray

LATTICE_B: float
LATTICE_DX: float
LATTICE_H: float

Shape = Literal["slit", "circle"]
F64 = NDArray[np.float64]

def random_packing(*, dimension: int, width: float, depth: float, fill_height: float,
                   packing_fraction: float, tolerance: float, max_sweeps: int, seed: int,
                   progress: Callable[[int, float], object] | None) -> tuple[F64, tuple[int, float, float]]:
    """Random dense packing: ``(positions, (sweeps, max_overlap, packing_fraction))``;
    ``progress(sweeps, max_overlap)`` before every sweep."""

def pair_sums(positions: F64, u: F64, *, inv_width: float, nbins: int) -> tuple[F64, F64]:
    """Sums of u_i u_j, u_i², u_j² and pair counts binned by distance (the C(r) kernel)."""

class VoidLattice:
    def __init__(self, *, width: float, fill_height: float, orifice_width: float, orifice_shape: Shape,
                 reinsert: bool, seed: int) -> None: ...
    discharged: int
    n_inside: int
    n_particles: int
    orifice_sites: int
    particle_moves: int
    starved: int
    def inject(self, n: int) -> int: ...
    def positions(self) -> F64: ...
    def state(self) -> tuple: ...
    def set_state(self, site_of, counters, rng) -> None: ...

class SpotModel:
    def __init__(self, *, positions: F64, width: float, depth: float, orifice_width: float,
                 orifice_shape: Shape, radius: float, b_s: float, dz: float, w: float,
                 rule: Literal["midpoint", "start"], reinsert: bool,
                 relax: tuple[float, float] | None, relax_every: int, relax_every_floor: int,
                 relax_tolerance: float, ceiling: float, seed: int, threads: int) -> None: ...
    discharged: int
    n_inside: int
    n_particles: int
    particle_moves: int
    relax_moves: int
    spot_steps: int
    spots: int
    threads: int
    def inject(self, n: int, *, rain_back: bool = True) -> int: ...
    def positions(self) -> F64: ...
    def state(self) -> tuple: ...
    def set_state(self, positions, cell_order, departed, counters, rng) -> None: ...

class DemEngine:
    POUR_CHECK_EVERY: int
    def __init__(self, *, width: float, depth: float, orifice_width: float, orifice_shape: Shape,
                 contact: Literal["hertz", "hooke"], kn: float, kt: float, gamma_n: float, gamma_t: float,
                 mu: float, mu_walls: tuple[float, float, float], dt: float, gravity: float, skin: float,
                 max_overlap: float,
                 reinsert_height: float | None, threads: int, seed: int) -> None: ...
    contacts: int
    discharged: int
    kinetic_energy: float
    max_overlap: float
    n_ids: int
    n_inside: int
    pairs: int
    particle_steps: int
    pour_phase: str
    rebuilds: int
    step: int
    threads: int
    def add_particles(self, positions: F64, *, velocities: F64 | None = None, omegas: F64 | None = None,
                      radii: F64 | None = None, masses: F64 | None = None,
                      ids: NDArray[np.int64] | None = None) -> None: ...
    def setup(self) -> None: ...
    def start_pour(self, *, n: int, z_low: float, z_high: float, fraction: float, settle_ke: float,
                   settle_max_time: float) -> None: ...
    def pour(self, max_steps: int) -> str: ...
    def pour_state(self) -> dict | None: ...
    def set_pour_state(self, state: dict) -> None: ...
    def pour_stats(self) -> tuple[int, int, int, bool, int, int] | None:
        """(batches, pour steps, settle steps, settled, short batches, inserted); None before a pour."""
    def open_orifice(self) -> None: ...
    def run(self, n: int) -> None: ...
    def positions(self) -> F64: ...
    def velocities(self) -> F64: ...
    def omegas(self) -> F64: ...
    def forces(self) -> F64: ...
    def torques(self) -> F64: ...
    def state(self) -> dict: ...
    def set_state(self, state: dict) -> None: ...
