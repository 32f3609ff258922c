"""LAMMPS bridge (docs/formats.md, "LAMMPS bridge"): a DEM scenario as a LAMMPS input deck and data file.

``export(scenario, out)`` writes ``out/in.silo`` and ``out/data.silo``; ``mpirun -np N lmp -in
in.silo`` (in ``out``) then runs the same physics as ``siloflow run``: LAMMPS's
``pair gran/hertz/history`` (or ``gran/hooke/history``), ``fix wall/gran`` for the side walls and
the floor (``fix wall/gran/region`` for a floor with a slit), ``fix gravity`` and ``fix
nve/sphere``, with docs/physics.md §4's constants mapped so that both codes compute the same forces
(tests/test_lammps_parity.py and tests/test_lammps_orifice.py check this to round-off).

The mapping (docs/physics.md §4, "LAMMPS mapping"), for spheres of diameter d = 1 (radius R = 1/2):

* Hooke: identical constants (``ccel = kn delta / r - meff gamma_n vn / r²`` in both codes).
* Hertz pairs: LAMMPS multiplies by ``sqrt(delta R_i R_j / (R_i + R_j)) = sqrt(delta d / 4)``,
  siloflow by ``sqrt(delta / d)``: kn, kt, gamma_n and gamma_t are multiplied by ``2 / d`` = 2.
  Multiplying by 2 is exact in floating point, so pair forces agree bit for bit.
* Hertz walls: LAMMPS multiplies by ``sqrt(delta R) = sqrt(delta d / 2)``, siloflow by
  ``sqrt(delta / d)``: the wall constants are multiplied by ``sqrt(2) / d`` = sqrt(2).
* Damping: both codes multiply gamma by the effective mass (``m/2`` for pairs, ``m`` for walls),
  in the normal and the tangential force; LAMMPS's ``dampflag`` is 1 where gamma_t > 0.
* Units lj with m = d = g = 1: gravity ``fix gravity 1.0 vector 0 0 -1``; the data file gives
  diameter 1 and density 6/pi, and the deck sets every mass to exactly 1 (``set ... mass``),
  so that LAMMPS's ``4/3 pi R³ rho`` rounding does not enter.

The floor (``floor_commands``): a closed floor (``orifice.width = 0``) is a ``fix wall/gran``
plane. An open slit (``orifice.shape = "slit"``) is two plates of zero thickness, ``region
block`` x from the edge outwards, z = 0..0, ``side out``, each a ``fix wall/gran/region``: a
closed block has one contact, with its nearest point, so a particle over a plate meets the plane
(vector (0, 0, z)) and a particle over the slit (or below the floor) the plate's edge, as
siloflow's ``Container::from_floor``, with one wall id from plate to edge (the tangential history
carries over, as siloflow's one floor slot). Measured (tests/test_lammps_orifice.py): step-0
forces of single spheres at and around the edges 5e-16 relative (Hertz), bit for bit (Hooke);
400 steps of a draining packing agree as the closed floor does; an exported deck drains 60
poured spheres for 10,000 steps with the same ones removed, positions equal to 12 digits. Drained particles (centre below
``Z_REMOVE`` = -1) are deleted every step by ``fix evaporate 1`` (pre_exchange: after the drift,
before the forces, where siloflow removes them; it makes LAMMPS rebuild its neighbour list every
step); the box then starts at z = -2.

Refused (``check_exportable``, exit 2):

* a circular orifice: siloflow's rim contact (nearest point of the rim circle, for particles over
  the hole only) needs a region that selects particles with x² + y² <= r² without contacts of
  its own. A zero-height cylinder with open caps gives the rim contact, but for every particle
  (doubling the floor force over the plate within 0.5 d of the rim: measured |dF| 6.0e4 of
  7.1e4 at (2, 0, 0.05) for width 4); a closed cylinder that selects the hole adds its own wall
  contacts (intersect/union keep a contact by where its contact point lies, never by where the
  particle is); open regions match every particle (Region::match); ``fix wall/gran`` and
  ``wall/gran/region`` refuse dynamic groups. (LAMMPS 29 Sep 2021 update 2, Debian 20220106.)
* a slit narrower than one diameter: a particle can touch both edges; siloflow takes the nearer.
* ``run.reinsert`` with an open orifice: siloflow moves a drained particle to ``run.reinsert_height``
  keeping x, y and its velocity and lifts it clear of the particles there; a periodic z box would
  wrap it but also couple the bottom and the top of the box, and nothing in LAMMPS does the lift.
  A closed floor (``orifice.width = 0``) drains nothing, so reinsertion exports there.
"""

from __future__ import annotations

import math
import os
import shutil
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from siloflow import __version__
from siloflow.errors import InputError
from siloflow.io.atomic import check_out_dir, make_out_dir
from siloflow.scenario import Scenario
from siloflow.scenario.schema import join_problems

#: Names the Debian/Ubuntu, conda and source builds give the LAMMPS binary.
LMP_NAMES = ("lmp", "lmp_serial", "lmp_stable", "lmp_mpi", "lmp_openmpi")

#: The canonical dump columns (formats/lammps.py reads them; docs/formats.md, "Trajectory").
DUMP_COLUMNS = ("id", "type", "x", "y", "z", "vx", "vy", "vz", "radius")

DIAMETER = 1.0
#: LAMMPS "density" of a sphere of diameter 1 and mass 1.
DENSITY = 6.0 / math.pi


def find_lmp() -> str | None:
    """Path of the LAMMPS binary: ``$SILOFLOW_LMP`` if set, else the first of LMP_NAMES on PATH."""
    env = os.environ.get("SILOFLOW_LMP")
    if env:
        return shutil.which(env) or (env if os.access(env, os.X_OK) else None)
    for name in LMP_NAMES:
        path = shutil.which(name)
        if path:
            return path
    return None


@dataclass(frozen=True, kw_only=True)
class GranCoeffs:
    """The six arguments of a LAMMPS gran style: ``Kn Kt gamma_n gamma_t xmu dampflag``."""

    kn: float
    kt: float
    gamma_n: float
    gamma_t: float
    mu: float
    dampflag: int

    def args(self) -> str:
        return f"{self.kn!r} {self.kt!r} {self.gamma_n!r} {self.gamma_t!r} {self.mu!r} {self.dampflag}"


def mapped_coefficients(scn: Scenario) -> tuple[str, GranCoeffs, tuple[GranCoeffs, GranCoeffs, GranCoeffs]]:
    """LAMMPS style name, the pair coefficients and the x walls', the y walls' and the floor's
    (each with its own friction, ``dem.mu_walls``) that reproduce docs/physics.md's forces."""
    d = scn.dem
    kt, gamma_t = d.kt_value, d.gamma_t_value
    if d.contact == "hertz":
        style, pair_f, wall_f = "hertz/history", 2.0 / DIAMETER, math.sqrt(2.0) / DIAMETER
    else:
        style, pair_f, wall_f = "hooke/history", 1.0, 1.0
    damp = 1 if gamma_t > 0 else 0

    def coeffs(f: float, mu: float) -> GranCoeffs:
        return GranCoeffs(kn=f * d.kn, kt=f * kt, gamma_n=f * d.gamma_n, gamma_t=f * gamma_t, mu=mu, dampflag=damp)

    return style, coeffs(pair_f, d.mu), tuple(coeffs(wall_f, mu) for mu in d.mu_walls)


@dataclass
class BedState:
    """What the data file holds: positions, velocities and spins, ids 1..N (LAMMPS's)."""

    positions: np.ndarray
    velocities: np.ndarray
    omegas: np.ndarray
    source: str


def check_exportable(scn: Scenario) -> None:
    """InputError naming every key the export cannot reproduce (all of them at once)."""
    # named by the scenario, in validation's format (one line, or a count and one a line)
    if scn.model != "dem":
        raise InputError(join_problems(scn.name, [f"model: the LAMMPS export is for DEM scenarios (got {scn.model!r}); "
                                                  "use --set model=\"dem\""]))
    o, problems = scn.orifice, []
    if o.width > 0 and o.shape == "circle":
        problems.append(
            f"orifice.shape: the LAMMPS export cannot reproduce a circular orifice (width {o.width}): siloflow's "
            "rim contact (the nearest point of the rim circle, for particles over the hole only) needs a LAMMPS "
            "region that selects the particles over the hole without adding contacts of its own, and this "
            "LAMMPS has none (open regions match every particle; fixes wall/gran refuse dynamic groups); "
            "export a slit (--set orifice.shape=\"slit\") or a closed floor (--set orifice.width=0)")
    elif 0 < o.width < DIAMETER:
        problems.append(
            f"orifice.width: a slit narrower than one diameter (got {o.width}) lets a particle touch both edges, "
            "where siloflow takes the nearer edge only and LAMMPS both; export orifice.width >= 1 or 0 (closed)")
    if o.width > 0 and scn.run.reinsert:
        problems.append("run.reinsert: the LAMMPS export removes drained particles only; siloflow's reinsertion "
                        "(at run.reinsert_height, lifted clear of the particles there) has no LAMMPS equivalent; "
                        "export with --set run.reinsert=false")
    problems += snapshot_problems(scn)
    if problems:
        raise InputError(join_problems(scn.name, problems))


#: siloflow's removal height (src/dem/mod.rs, Z_REMOVE): particles whose centre falls below it leave.
Z_REMOVE = -1.0


def floor_commands(scn: Scenario, style: str, wall: GranCoeffs, group: str = "all") -> str:
    """The floor (``wall``: its coefficients, the last of :func:`mapped_coefficients`'s walls):
    a plane, or the plane less the orifice with siloflow's rim contacts (acting on ``group``)."""
    o = scn.orifice
    if o.width <= 0:
        return f"fix             floor all wall/gran {style} {wall.args()} zplane 0.0 NULL\n"
    r = 0.5 * o.width
    # a circle is refused by check_exportable (see there); this is the slit
    return f"""\
# the floor z = 0 less the slit |x| < {r!r}: two plates of zero thickness (blocks z = 0..0),
# particles outside them (side out). A closed block's one contact is with its nearest point:
# straight down over a plate, the plate's edge x = +-{r!r}, z = 0 over the slit (below the floor
# too), as siloflow's Container::from_floor; its wall id stays 0 from plate to edge, so the
# tangential history carries over as siloflow's one floor contact does. With orifice.width >= 1
# no particle reaches both edges, so at most one of the two fixes acts on a particle.
region          floorlo block INF {-r!r} INF INF 0.0 0.0 side out units box
region          floorhi block {r!r} INF INF INF 0.0 0.0 side out units box
fix             floorlo {group} wall/gran/region {style} {wall.args()} region floorlo
fix             floorhi {group} wall/gran/region {style} {wall.args()} region floorhi
"""


def drain_commands(scn: Scenario) -> str:
    if scn.orifice.width <= 0:
        return ""
    return f"""\
# drainage: every step, delete the particles whose centre fell below z = {Z_REMOVE!r} (siloflow: after
# the drift, before the forces; here pre_exchange, the same place in the step)
region          below block INF INF INF INF INF {Z_REMOVE!r} units box
fix             drain all evaporate 1 1000000000 below 12345
"""


def bed_state(scn: Scenario, threads: int | None = None) -> BedState:
    """The start state: ``particles.from`` (a data file, H5MD or run directory), else a bed
    poured and settled by siloflow's own DEM (docs/physics.md §4, orifice closed)."""
    if scn.particles.from_:
        from siloflow.io.start_state import check_start_state, load_start_state

        st = load_start_state(scn.particles.from_, 3)
        check_start_state(st, scn)
        pos = np.asarray(st.positions, dtype=np.float64)
        vel = np.zeros_like(pos) if st.velocities is None else np.asarray(st.velocities, dtype=np.float64)
        om = np.zeros_like(pos) if st.omegas is None else np.asarray(st.omegas, dtype=np.float64)
        return BedState(pos, vel, om, st.source)
    from siloflow.models.dem import DemModel

    model = DemModel(scn, threads=threads)
    model.prepare()
    eng = model.engine
    pos, vel, om = eng.positions(), eng.velocities(), eng.omegas()
    ok = ~np.isnan(pos[:, 0])
    return BedState(pos[ok], vel[ok], om[ok], f"siloflow DEM pour of {scn.name} ({int(ok.sum())} particles)")


def box_bounds(scn: Scenario, positions: np.ndarray, top: float = 0.0,
               bottom: float | None = None) -> list[tuple[float, float]]:
    """Simulation box: the container plus one d of margin (walls are fixes, not the box); the top
    is shrink-wrapped (``boundary f f fm``) above the highest particle (and at least ``top``);
    the bottom at most ``bottom`` (lower for a deck that removes particles only now and then)."""
    c = scn.container
    top = max(c.fill_height, top, float(np.max(positions[:, 2])) + 1.0 if len(positions) else 0.0)
    lowest = Z_REMOVE - 1.0 if scn.orifice.width > 0 else -1.0  # room to fall below Z_REMOVE
    bottom = lowest if bottom is None else min(lowest, bottom)
    return [(-c.width / 2 - 1.0, c.width / 2 + 1.0), (-c.depth / 2 - 1.0, c.depth / 2 + 1.0), (bottom, top + 1.0)]


def data_file(scn: Scenario, state: BedState, top: float = 0.0, bottom: float | None = None) -> str:
    """LAMMPS data file, atom style sphere (``id type diameter density x y z``) with Velocities
    (``id vx vy vz wx wy wz``); ids 1..N in the order of ``state``; no sections when empty (a box
    to pour into, reaching at least ``top``)."""
    n = len(state.positions)
    lines = [f"siloflow {__version__}: {scn.name}, from {state.source}", "", f"{n} atoms", "1 atom types", ""]
    lines += [f"{lo!r} {hi!r} {a}lo {a}hi" for (lo, hi), a in zip(box_bounds(scn, state.positions, top, bottom), "xyz")]
    if n == 0:
        return "\n".join(lines) + "\n"
    lines += ["", "Atoms # sphere", ""]
    lines += [f"{i + 1} 1 {DIAMETER!r} {DENSITY!r} {x!r} {y!r} {z!r}" for i, (x, y, z) in
              enumerate(state.positions.tolist())]
    lines += ["", "Velocities", ""]
    lines += [f"{i + 1} {v[0]!r} {v[1]!r} {v[2]!r} {w[0]!r} {w[1]!r} {w[2]!r}" for i, (v, w) in
              enumerate(zip(state.velocities.tolist(), state.omegas.tolist()))]
    return "\n".join(lines) + "\n"


def setup_commands(scn: Scenario, data: str = "data.silo", set_mass: bool = True, restart: str | None = None) -> str:
    """The deck up to the floor: units, the data file, the contact law, integration, gravity and
    the side walls (shared by the export and by ``siloflow run --engine lammps``; ``set_mass``
    False for an empty box, where LAMMPS refuses ``set``). With ``restart`` (a restart file) the
    box, atoms and groups come from ``read_restart``; the rest is issued again, the pair style
    included: a restart keeps granular pair coefficients but not the ghost cut-off they set."""
    d, c = scn.dem, scn.container
    style, pair, (xwall, ywall, _) = mapped_coefficients(scn)
    hw, hd = c.width / 2, c.depth / 2
    kt, gamma_t = d.kt_value, d.gamma_t_value
    if restart is None:
        start = f"""\
units           lj
atom_style      sphere
dimension       3
boundary        f f fm
newton          off
comm_modify     vel yes
read_data       {data}
{"set             group all mass 1.0" if set_mass else "# (the masses are set after the pour)"}
"""
    else:
        start = f"read_restart    {restart}\ncomm_modify     vel yes\n"
    return f"""\
# siloflow {__version__}: scenario {scn.name!r} for LAMMPS (docs/physics.md section 4, "LAMMPS mapping")
# run: mpirun -np 2 lmp -in in.silo   (as root add --allow-run-as-root)
# units of m, d, g: every sphere has diameter 1 and mass 1; tau = sqrt(d/g)
{start}
# contacts: siloflow's {d.contact} with kn = {d.kn!r}, kt = {kt!r}, gamma_n = {d.gamma_n!r}, gamma_t = {gamma_t!r},
# mu = {d.mu!r}, the walls' mu (x, y, floor) = {", ".join(repr(m) for m in d.mu_walls)};
# LAMMPS's Hertz factor sqrt(delta R_i R_j/(R_i+R_j)) (pairs) and sqrt(delta R) (walls) vs siloflow's
# sqrt(delta/d): constants x {pair.kn / d.kn!r} for pairs, x {xwall.kn / d.kn!r} for walls
pair_style      gran/{style} {pair.args()}
pair_coeff      * *
neighbor        {d.skin!r} bin
neigh_modify    delay 0 every 1 check yes
timestep        {d.dt!r}

fix             integrate all nve/sphere
# gravity before the walls: the order siloflow adds forces in
fix             gravity all gravity {d.gravity!r} vector 0 0 -1
fix             xwalls all wall/gran {style} {xwall.args()} xplane {-hw!r} {hw!r}
fix             ywalls all wall/gran {style} {ywall.args()} yplane {-hd!r} {hd!r}
"""


def thermo_commands(thermo_every: int) -> str:
    """Thermo: step, atoms, kinetic energies per particle (translation, rotation). A lost atom
    (one that left the box: a blow-up) stops the run: with ``lost warn`` it went on, and the
    missing atom counted as discharged, even through a closed floor."""
    return f"""\
compute         rke all erotate/sphere
thermo_style    custom step atoms ke c_rke
thermo          {thermo_every}
thermo_modify   lost error
"""


def dump_commands(dump_every: int, dump_file: str = "dump.silo.*", dump_columns: tuple[str, ...] = DUMP_COLUMNS,
                  float_format: str = "%.12g") -> str:
    """The canonical dump."""
    return f"""\
dump            silo all custom {dump_every} {dump_file} {' '.join(dump_columns)}
dump_modify     silo sort id format float {float_format}
"""


def output_commands(*, dump_every: int, thermo_every: int, dump_file: str = "dump.silo.*",
                    dump_columns: tuple[str, ...] = DUMP_COLUMNS, float_format: str = "%.12g") -> str:
    """Thermo and the canonical dump."""
    return thermo_commands(thermo_every) + dump_commands(dump_every, dump_file, dump_columns, float_format)


def snapshot_problems(scn: Scenario) -> list[str]:
    """A duration between snapshots: siloflow ends such a run with a shorter last interval
    (run.loop.snapshot_times), the deck's dump fires every interval only."""
    all_steps, every = snapshot_steps(scn)
    if not all_steps % every:
        return []
    return [f"run.duration: {scn.run.duration} is not a whole number of run.snapshot_interval = "
            f"{scn.run.snapshot_interval}: LAMMPS dumps every interval only, so its last frame would not be the "
            "duration's; give a duration that is a multiple of the interval"]


def snapshot_steps(scn: Scenario) -> tuple[int, int]:
    """Steps of ``run.duration`` and between snapshots (``run.snapshot_interval``)."""
    d, r = scn.dem, scn.run
    return int(round(r.duration / d.dt)), max(1, int(round(r.snapshot_interval / d.dt)))


def input_deck(scn: Scenario, *, data: str = "data.silo", steps: int | None = None, dump_every: int | None = None,
               dump_file: str = "dump.silo.*", dump_columns: tuple[str, ...] = DUMP_COLUMNS,
               float_format: str = "%.12g", thermo_every: int | None = None, open_first: bool = False) -> str:
    """The LAMMPS input deck (text). Defaults: ``run.duration / dem.dt`` steps, a canonical dump
    every ``run.snapshot_interval``. An open orifice opens after the forces of step 0, as in
    ``siloflow run``; ``open_first`` opens it before them (the rim's forces at step 0, for tests
    of the contact law)."""
    check_exportable(scn)
    style, _, (_, _, wall) = mapped_coefficients(scn)
    all_steps, every = snapshot_steps(scn)
    steps = all_steps if steps is None else steps
    dump_every = every if dump_every is None else dump_every
    thermo_every = max(1, dump_every) if thermo_every is None else thermo_every
    output = output_commands(dump_every=dump_every, thermo_every=thermo_every, dump_file=dump_file,
                             dump_columns=dump_columns, float_format=float_format)
    if scn.orifice.width <= 0 or open_first:
        return (setup_commands(scn, data) + floor_commands(scn, style, wall) + drain_commands(scn) + "\n" + output
                + f"run             {steps}\n")
    # siloflow opens the orifice after the forces of the closed bed are computed (its first half
    # kick feels the closed floor): a run 0 computes them with a closed floor on group closed
    # (every particle) while the open floor acts on nobody, then the groups swap and the run goes
    # on with pre no, keeping those forces (as siloflow run --engine lammps does)
    return (setup_commands(scn, data) + f"""\
# the bed as it was before the orifice opened: the forces of step 0 with the floor closed
group           closed type 1
group           opened empty
fix             closed closed wall/gran {style} {wall.args()} zplane 0.0 NULL
""" + floor_commands(scn, style, wall, "opened") + drain_commands(scn) + "\n" + output
            + "run             0 post no\n# the orifice opens\ngroup           closed clear\ngroup           opened type 1\n"
            + f"run             {steps} pre no\n")


def export(scn: Scenario, out: str | os.PathLike, threads: int | None = None) -> tuple[Path, Path, BedState]:
    """Write ``out/in.silo`` and ``out/data.silo``; returns their paths and the state written."""
    check_exportable(scn)
    deck = input_deck(scn)  # validates before anything is poured or written
    out = check_out_dir(out)
    state = bed_state(scn, threads)
    try:
        make_out_dir(out)
        data_path, deck_path = out / "data.silo", out / "in.silo"
        data_path.write_text(data_file(scn, state), encoding="ascii")
        deck_path.write_text(deck, encoding="ascii")
    except OSError as exc:
        raise InputError(f"--out: {out}: cannot write: {exc.strerror or exc}") from None
    top = float(np.max(state.positions[:, 2])) + 0.5 if len(state.positions) else scn.container.fill_height
    write_dumps_sidecar(scn, out / "dump.silo", fill_height=top)
    return deck_path, data_path, state


def write_dumps_sidecar(scn: Scenario, stem: Path, fill_height: float | None = None) -> Path:
    """Beside a deck, the sidecar of the dumps ``STEM.STEP`` it will write
    (io.lammps_dump.write_family_sidecar), so that ``siloflow analyze`` reads them with the
    scenario's container, not the deck's box (1 d wider round the walls, reaching below the
    floor), and their times as steps of ``dem.dt``. Ids stay LAMMPS's (id_offset 0: 1..N are the
    data file's rows). ``fill_height``: the bed's (a poured bed's top need not be the scenario's)."""
    from siloflow.io.lammps_dump import write_family_sidecar

    box = np.array(scn.box, dtype=np.float64)
    return Path(write_family_sidecar(stem, timestep=scn.dem.dt, dimension=3, id_offset=0, floor_z=float(box[-1, 0]),
                                     box=box, run=sidecar_record(scn, fill_height)))


def sidecar_record(scn: Scenario, fill_height: float | None = None) -> dict:
    """What a dump sidecar records of the run beyond its frames (io.lammps_dump.write_sidecar's
    ``run``), as an export of a native run's H5MD has it: the container (``geometry``, the 3D
    deck's; ``fill_height`` as :func:`write_dumps_sidecar`'s) and the scale (``units``)."""
    from dataclasses import asdict

    from siloflow.io.source import scenario_geometry

    return {"geometry": asdict(scenario_geometry(scn, 3, fill_height)),
            "units": {"d_m": scn.units.d, "density_kg_m3": scn.units.density, "tau_s": scn.tau_seconds}}
