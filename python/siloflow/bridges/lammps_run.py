"""``siloflow run SCENARIO --engine lammps``: the whole drainage in LAMMPS, our files after it.

From a start state (``particles.from``: a data file, H5MD or run directory; without one LAMMPS
pours the bed, :func:`pour_commands`) the run writes
``in.silo`` and ``data.silo`` into the run directory, launches ``mpirun -np N lmp -in in.silo``
there (``--launcher`` replaces ``mpirun -np N``, e.g. ``srun``), shows LAMMPS's thermo output as
siloflow's progress, and afterwards converts the dumps (``dumps/dump.silo.STEP``) into the same
``trajectory.h5`` (H5MD), ``summary.json`` and ``log.txt`` as our engine writes, so ``siloflow
analyze DIR`` and ``siloflow compare --dem DIR`` take it unchanged. Beside each dump it writes
a sidecar (``dump.silo.STEP.siloflow.json``, io/lammps_dump.py) with the frame's time and the
container's box, so that ``siloflow analyze "DIR/dumps/dump.silo.*"`` measures the container,
not the deck's wider box; before LAMMPS starts, the deck's sidecar for all of them
(``dumps/siloflow-dump.silo.json``: times as steps of ``dem.dt``), so that the dumps of a run
stopped or failed analyse too. LAMMPS's own log is ``log.lammps``.

What the deck does beyond ``siloflow lammps export`` (exact for closed floors and slits;
docs/physics.md §4.3):

* **Opening** as siloflow's: the forces of step 0 with the floor closed (a ``run 0`` with a
  closed plane on every particle and the open floor on nobody), then ``pre no`` runs.
* **Circular orifice** (no LAMMPS region gives a rim contact for the particles over the hole
  only, see bridges/lammps.py): ``fix wall/gran`` (the plane) on the group ``plate`` of
  particles whose centre lies outside the rim circle, ``fix wall/gran/region`` with a cylinder
  of zero height and open caps (the circle itself: its nearest point is siloflow's rim point)
  on the others (group ``hole``), both with the floor's friction; the groups are reassigned
  every :data:`CHUNK` steps (``group clear`` + ``group region`` between runs; fixes wall/gran
  refuse dynamic groups). Step-0 forces agree with siloflow's to round-off; a particle that
  crosses the rim while touching the floor keeps the old contact until the next reassignment.
* **Reinsertion** (``run.reinsert``): every CHUNK steps the particles below z = -1 move up by
  ``reinsert_height + 1`` (``displace_atoms``), siloflow's ``reinsert_height + (z + 1)``
  keeping x, y and velocity, and on up clear of any particle they overlap, as siloflow lifts
  them (:func:`lift_commands`). A lone particle falls freely before and after, so the delay
  changes nothing. Each refresh prints ``siloflow-reinsert STEP COUNT``, from which the
  discharge comes. A snapshot between a crossing and its refresh (up to CHUNK steps) would show
  the particle below z = -1: :func:`convert` shows it where the refresh puts it and counts it out.
* **Restarts**: after the opening, ``write_restart`` between two runs writes
  ``restarts/restart.STEP`` every :func:`restart_every` steps (not ``restart N``, whose files hold
  the contact histories one tangential increment behind, :func:`run_deck`); ``--resume`` runs the
  deck of :func:`run_deck` with ``restart`` from the newest complete one. Only the newest two are
  kept (:func:`prune_restarts`: each holds the whole state). The pair style is
  issued again after ``read_restart``: without it the resumed run parts from the whole one
  (measured: 1.9e-7 d 3,000 steps later, exact with it).
* **Pouring** without ``particles.from``: ``fix pour`` in siloflow's pour region, settling to
  ``dem.settle_ke``, then ``reset_timestep 0`` (:func:`pour_commands`); the random bed is
  LAMMPS's, so it is not siloflow's bed of the same seed. Such a run resumes from its dump of
  step 0 (the bed) and the ``siloflow-open`` line in ``lammps.screen`` (the pour's facts); it
  matches the whole run digit for digit for thousands of steps, then parts by one ulp in one
  force (from the same bed as a data file it does not: some state the pour leaves is not in a
  restart file), which chaos grows (1e-12 d 8,000 steps after the restart, 300 spheres).
"""

from __future__ import annotations

import math
import os
import re
import shlex
import shutil
import subprocess
import time
from pathlib import Path

import numpy as np

from siloflow import __version__
from siloflow.bridges.lammps import (DENSITY, DIAMETER, LMP_NAMES, Z_REMOVE, BedState, box_bounds, data_file,
                                     drain_commands, dump_commands, find_lmp, floor_commands, mapped_coefficients,
                                     setup_commands, sidecar_record, snapshot_problems, snapshot_steps,
                                     thermo_commands, write_dumps_sidecar)
from siloflow.errors import InputError, RunError
from siloflow.scenario.schema import join_problems
from siloflow.io.atomic import write_json, write_text
from siloflow.io.h5md import H5MDWriter
from siloflow.io.lammps_dump import SIDECAR, LammpsDump, write_sidecar
from siloflow.models.bands import assign_bands
from siloflow.models.dem import particle_count, pour_region
from siloflow.io.start_state import check_start_state, load_start_state
from siloflow.progress import Progress
from siloflow.run.loop import drop_stale_analysis, replace_run, snapshot_times, staging_dir, summarize
from siloflow.scenario import Scenario
from siloflow.theory import particle_volume

#: Steps between refreshes of the floor groups (circle) and reinsertions: short against the
#: time a particle needs to cross the rim zone (0.02 tau at dt = 1e-4), long against a run's setup.
CHUNK = 200
DUMP_DIR = "dumps"
RESTART_DIR = "restarts"
DECK, DATA, LOG = "in.silo", "data.silo", "log.lammps"
RESUME_DECK, RESUME_LOG = "in.resume", "log.resume.lammps"
#: Steps between the checks of a pour (siloflow's DemEngine.POUR_CHECK_EVERY).
POUR_CHECK = 100
#: Printed when the orifice opens after a pour in LAMMPS: step, particles, kinetic energy.
OPEN_MARK = "siloflow-open"
#: An atom type no particle has (the data file has type 1 only): ``group NAME type 2`` is empty.
EMPTY_TYPE = 2

INSTALL_HINT = ("install LAMMPS with the GRANULAR package and MPI, e.g. `apt-get install lammps openmpi-bin` "
                "(Debian/Ubuntu) or `conda install -c conda-forge lammps`, or point $SILOFLOW_LMP at the binary "
                f"(looked for {', '.join(LMP_NAMES)} on PATH)")


def check_runnable(scn: Scenario) -> None:
    """InputError naming every key this engine cannot run (all of them at once)."""
    if scn.model != "dem":
        raise InputError(f"--engine lammps: runs DEM scenarios only (model is {scn.model!r}); use --set model=\"dem\"")
    o, problems = scn.orifice, []
    if not scn.particles.from_ and scn.dem.gravity <= 0:
        problems.append("dem.gravity: pouring needs gravity > 0; give a start state with particles.from")
    if not scn.particles.from_ and o.width > 0 and scn.run.reinsert \
            and scn.run.reinsert_height < scn.container.fill_height + DIAMETER:
        problems.append(f"run.reinsert_height: {scn.run.reinsert_height} is within one diameter of container.fill_height "
                        f"({scn.container.fill_height}); the LAMMPS deck lifts a reinserted particle over one overlap per pass, "
                        "a climb through the whole bed, so "
                        f"--engine lammps needs run.reinsert_height >= {scn.container.fill_height + DIAMETER}")
    if not scn.particles.from_ and not 1 <= scn.seed < 2**31:
        problems.append(f"seed: LAMMPS's fix pour, which pours the bed, takes a seed from 1 to 2^31 - 1 "
                        f"(got {scn.seed}); give another, or a start state with particles.from")
    if 0 < o.width < DIAMETER:
        problems.append(f"orifice.width: an orifice narrower than one diameter (got {o.width}) lets a particle "
                        "touch the rim twice, where siloflow takes the nearer point only; use orifice.width >= 1")
    problems += snapshot_problems(scn)
    if problems:
        raise InputError(join_problems(scn.name, problems))


def check_reinsert_height(scn: Scenario, positions: np.ndarray) -> None:
    """The deck lifts a reinserted particle clear of those already there one overlap per pass of
    a loop between runs (:func:`lift_commands`): dropped into the bed it would climb the whole
    column, so the reinsertion height must clear the start bed by one diameter (reinserted
    particles land at ``reinsert_height`` and above; the bed only sinks as it drains, up to its
    dilation while flowing)."""
    if not (scn.orifice.width > 0 and scn.run.reinsert and len(positions)):
        return
    need = float(np.max(positions[:, 2])) + DIAMETER
    if scn.run.reinsert_height < need:
        raise InputError(f"run.reinsert_height: {scn.run.reinsert_height} is within one diameter of the top of the "
                         f"start bed ({need - DIAMETER:.4g}, from {scn.particles.from_}); the LAMMPS deck lifts a "
                         "reinserted particle over one overlap per pass, a climb through the whole bed, so --engine "
                         "lammps needs run.reinsert_height >= "
                         f"{need:.4g} (e.g. --set run.reinsert_height={math.ceil(need + 1)})")


def refresh_bottom(scn: Scenario, top: float) -> float | None:
    """The deck's box bottom with an open floor: a particle below z = -1 waits up to CHUNK steps
    for its refresh (reinserted or deleted), falling on; one that fell out of the box (2 d below
    the floor by default) was lost (LAMMPS's "Lost atoms", which stop the run: with dem.dt =
    2e-3, 14 of 200 in 6 tau). Room for a fall from ``top`` (the box's top, or the reinsertion
    height) to z = -1 and on for CHUNK steps, plus 0.5 d; None (the default box) where that fits."""
    if not scn.orifice.width > 0:
        return None
    g, wait = scn.dem.gravity, CHUNK * scn.dem.dt
    high = max(top, scn.run.reinsert_height) if scn.run.reinsert else top
    speed = math.sqrt(2.0 * g * max(0.0, high + 1.0 - Z_REMOVE))
    return Z_REMOVE - speed * wait - 0.5 * g * wait ** 2 - 0.5


def circle_floor_commands(scn: Scenario, style: str, wall) -> str:
    """The floor less a circular hole: the plane for the particles whose centre lies outside
    the rim, the rim circle for the others (groups assigned by :func:`refresh_commands`)."""
    r = 0.5 * scn.orifice.width
    return f"""\
# the floor z = 0 less the circle x^2 + y^2 < {r!r}^2 (see siloflow/bridges/lammps_run.py):
# particles whose centre lies outside the rim (group plate) meet the plane, the others (group
# hole) the rim: a cylinder of zero height with open caps is the circle itself, whose nearest
# point is siloflow's rim contact (Container::from_floor). Both with the floor's friction; the
# groups are assigned every {CHUNK} steps (wall/gran fixes refuse dynamic groups).
region          plate cylinder z 0.0 0.0 {r!r} INF INF side out units box
region          hole cylinder z 0.0 0.0 {r!r} INF INF side in units box
region          rim cylinder z 0.0 0.0 {r!r} 0.0 0.0 side out open 1 open 2 units box
group           plate type {EMPTY_TYPE}
group           hole type {EMPTY_TYPE}
fix             floor plate wall/gran {style} {wall.args()} zplane 0.0 NULL
fix             rim hole wall/gran/region {style} {wall.args()} region rim
"""


def refresh_commands(scn: Scenario, tag: str = "") -> str:
    """Between two runs of CHUNK steps: the floor groups, and the reinsertion (``tag`` makes its
    loop's labels unique in the deck: ``jump SELF`` finds a label's first occurrence)."""
    text = ""
    if scn.orifice.width > 0 and scn.orifice.shape == "circle":
        text += ("group           plate clear\ngroup           plate region plate\n"
                 "group           hole clear\ngroup           hole region hole\n")
    if scn.orifice.width > 0 and scn.run.reinsert:
        text += lift_commands(scn.run.reinsert_height - Z_REMOVE, tag)
    return text


def lift_commands(lift: float, tag: str) -> str:
    """siloflow's reinsertion (DemEngine's drain): each particle below z = -1, the lowest first,
    moves up by ``lift``, then on above the highest particle it overlaps until it overlaps none.
    A particle lifted from the jet under the orifice left its contacts there: its partner, no
    longer held off, falls into the lifted copy's place before its own lift (on the 20,000 bed,
    lifted by ``lift`` alone, by up to 0.02 d in 22 of 49 sampled refreshes, whose repulsion shot
    particles out at 100 d/tau). Between runs only group functions can reduce over atoms (a
    compute there is "not current"), so the particle and its highest overlap are one-atom groups
    (``xcm`` their position)."""
    return f"""\
group           gone clear
group           gone region below
print           "siloflow-reinsert $(step) $(count(gone))" screen yes
label           lift{tag}
if              "$(count(gone)) == 0" then "jump SELF lifted{tag}"
variable        pick atom gmask(gone)*(z<=$(bound(gone,zmin)))
group           one clear
group           one variable pick
displace_atoms  one move 0.0 0.0 {lift!r} units box
label           clear{tag}
variable        hit atom (1-gmask(one))*(((x-$(xcm(one,x)))^2+(y-$(xcm(one,y)))^2+(z-$(xcm(one,z)))^2)<1.0)
group           hit clear
group           hit variable hit
if              "$(count(hit)) == 0" then "jump SELF next{tag}"
variable        top atom gmask(hit)*(z>=$(bound(hit,zmax)))
group           top clear
group           top variable top
displace_atoms  one move 0.0 0.0 $(xcm(top,z)+sqrt(abs(1.0-(xcm(top,x)-xcm(one,x))^2-(xcm(top,y)-xcm(one,y))^2))-xcm(one,z)+1e-9) units box
jump            SELF clear{tag}
label           next{tag}
group           gone clear
group           gone region below
jump            SELF lift{tag}
label           lifted{tag}
"""


def reinsert_commands(scn: Scenario) -> str:
    return f"""\
# reinsertion: every {CHUNK} steps the particles below z = {Z_REMOVE!r} move up by {scn.run.reinsert_height - Z_REMOVE!r}
region          below block INF INF INF INF INF {Z_REMOVE!r} units box
group           gone type {EMPTY_TYPE}
group           one type {EMPTY_TYPE}
group           hit type {EMPTY_TYPE}
group           top type {EMPTY_TYPE}
"""


def pour_commands(scn: Scenario) -> str:
    """docs/physics.md §4.5 with LAMMPS's ``fix pour``: batches at ``dem.pour_fraction`` in the
    pour region, each particle with v_z = -sqrt(2 g (z_high - z)) (fix pour's "fallen from the top
    of the region"), the next batch once the last has fallen through the region; then settling,
    checked every 100 steps, until the kinetic energy per particle (translation + rotation) is
    below ``dem.settle_ke`` or ``dem.settle_max_time`` has passed; then the clock is reset: t = 0
    is the opening. The random positions are LAMMPS's, not siloflow's."""
    d, c = scn.dem, scn.container
    n, (low, high) = particle_count(scn), pour_region(scn)
    hw, hd, r = c.width / 2, c.depth / 2, 0.5 * DIAMETER
    fall = (2 * high / d.gravity) ** 0.5
    batch = d.pour_fraction * c.width * c.depth * (high - low) / (np.pi / 6)
    # as siloflow's safeguard allows: at most one batch per 2 fall times, plus the last fall
    pour_chunks = int(np.ceil((np.ceil(n / batch) + 1) * 2 * fall / (POUR_CHECK * d.dt)))
    settle_chunks = int(np.ceil(d.settle_max_time / (POUR_CHECK * d.dt)))
    return f"""\
# pouring (docs/physics.md section 4.5) with fix pour, the floor closed; {n} particles
# ke counts the degrees of freedom at a run's setup: without dynamic/dof, a batch poured into
# the empty box during the run has ke 0 after it, and the bed would "settle" in mid-air
compute_modify  thermo_temp dynamic/dof yes
region          pour block {-hw + r!r} {hw - r!r} {-hd + r!r} {hd - r!r} {low!r} {high!r} units box
fix             pour closed pour {n} 1 {scn.seed} region pour vol {d.pour_fraction!r} 200 diam one {DIAMETER!r} dens {DENSITY!r} {DENSITY!r} vel 0.0 0.0 0.0 0.0 0.0 id next
variable        pourchunk loop {pour_chunks}
label           pouring
run             {POUR_CHECK} post no
if              "$(atoms) >= {n}" then "jump SELF poured"
next            pourchunk
jump            SELF pouring
label           poured
variable        settlechunk loop {settle_chunks}
label           settling
if              "$(ke+c_rke/atoms) < {d.settle_ke!r}" then "jump SELF settled"
run             {POUR_CHECK} post no
next            settlechunk
jump            SELF settling
label           settled
unfix           pour
print           "{OPEN_MARK} $(step) $(atoms) $(ke+c_rke/atoms)" screen yes
reset_timestep  0
set             group all mass 1.0
"""


def restart_every(scn: Scenario) -> int:
    """Steps between restart files: every ``run.checkpoint_every`` snapshots, rounded up to whole
    refresh chunks where the deck runs in chunks (restart files are written between two runs,
    :func:`run_deck`)."""
    _, every = snapshot_steps(scn)
    steps = every * max(1, scn.run.checkpoint_every)
    return -(-steps // CHUNK) * CHUNK if _chunked(scn) else steps


def _chunked(scn: Scenario) -> bool:
    o = scn.orifice
    return o.width > 0 and (o.shape == "circle" or scn.run.reinsert)


def run_deck(scn: Scenario, restart: tuple[str, int] | None = None) -> str:
    """The deck of a whole run. siloflow opens the orifice after the forces of the closed bed are
    computed, so its first half kick feels the closed floor: here a ``run 0`` computes them with
    a closed floor on group ``closed`` (every particle) while the open floor acts on nobody, then
    the groups swap and the runs go on with ``pre no`` (keeping those forces). One run where
    nothing needs refreshing, else a loop of runs of CHUNK steps with the refresh before each
    (group changes and ``displace_atoms`` need no setup: the displaced particles' move exceeds
    the skin, which rebuilds the neighbour lists before the next forces); runs of
    :func:`restart_every` steps where nothing needs refreshing.

    Restart files (``RESTART_DIR/restart.STEP``) every :func:`restart_every` steps after the
    opening, written between two runs with ``write_restart``, not by ``restart N`` during a run:
    LAMMPS packs the contact histories into a restart file at the step's reneighbouring, before
    that step's forces add their tangential increment, so a periodic restart file is one
    increment behind its positions (a resumed poured bed parted by 2e-7 in the velocities at the
    next dump); between runs the packed histories are the current ones. A ``run 0`` follows
    each restart file, as it follows ``read_restart``: both runs then sort the atoms, build the
    neighbour lists and compute the restart step's forces from the same state, so the resumed
    run is the whole one digit for digit.

    ``restart`` = (file, step): the deck that goes on from that restart file: ``read_restart``
    restores atoms, groups and the walls' contact histories; the rest is issued again (pair
    style, fixes with their IDs, regions, thermo, dump), then that ``run 0`` (before the refresh,
    as the whole run; LAMMPS also refuses ``displace_atoms`` before a run has taken the restart's
    per-atom data) and the remaining steps as in the whole deck."""
    style, _, (_, _, wall) = mapped_coefficients(scn)  # the floor's
    o = scn.orifice
    steps, every = snapshot_steps(scn)
    circle = o.width > 0 and o.shape == "circle"
    reinsert = o.width > 0 and scn.run.reinsert
    floor = circle_floor_commands(scn, style, wall) if circle else floor_commands(scn, style, wall, "opened")
    drain = reinsert_commands(scn) if reinsert else drain_commands(scn)
    first = 0 if restart is None else restart[1]
    # groups closed/opened: in a restart file they are as the opening left them
    groups = ("" if restart else f"group           closed type 1\ngroup           opened type {EMPTY_TYPE}\n")
    deck = (setup_commands(scn, DATA, set_mass=bool(scn.particles.from_), restart=restart and restart[0])
            + f"""\
# the bed as it was before the orifice opened: the forces of step 0 with the floor closed
{groups}fix             closed closed wall/gran {style} {wall.args()} zplane 0.0 NULL
"""
            + floor + "\n"
            + thermo_commands(min(every, CHUNK * max(1, every // (10 * CHUNK)))) + "thermo_modify   flush yes\n"
            + ("" if scn.particles.from_ or restart else pour_commands(scn))
            # after the pour: fix evaporate schedules its first step when defined, and the
            # pour's reset_timestep 0 would leave that step far ahead (nothing would drain)
            + drain + "\n"
            + dump_commands(every, f"{DUMP_DIR}/dump.silo.*"))
    deck += "run             0 post no\n"
    if restart is None:
        deck += "# the orifice opens\ngroup           closed clear\ngroup           opened type 1\n"
    every_restart = restart_every(scn)
    piece = CHUNK if circle or reinsert else every_restart
    # between two runs, at the restart steps: the restart file, then a run 0 as the resumed deck's
    write = (f'if              "$(step) > {first} && $(step%{every_restart}) == 0" then '
             f'"write_restart {RESTART_DIR}/restart.*" "run 0 post no"\n')

    def body(n: int, tag: str) -> str:
        return f"{write}{refresh_commands(scn, tag)}run             {n} pre no post no\n"

    chunks, rest = divmod(steps - first, piece)
    if chunks:  # a loop variable of 0 is an error in LAMMPS
        deck += f"""\
# {chunks} runs of {piece} steps{f' and one of {rest}' if rest else ''}{', each after the refresh' if refresh_commands(scn) else ''}
variable        chunk loop {chunks}
label           chunks
{body(piece, "_chunk")}next            chunk
jump            SELF chunks
"""
    if rest:
        deck += body(rest, "_rest")
    return deck


def launch_command(lmp: str, np_: int, launcher: str | None, deck: str = DECK, log: str = LOG) -> list[str]:
    """``mpirun -np N lmp -in in.silo ...``; ``launcher`` (a command line) replaces ``mpirun -np N``."""
    args = [lmp, "-in", deck, "-log", log]
    if launcher is not None:
        try:
            words = shlex.split(launcher)
        except ValueError as exc:   # an unbalanced quote
            raise InputError(f"--launcher {launcher!r}: not a command line ({exc})") from None
        if not words:
            raise InputError("--launcher: empty; give a command line such as \"srun\" or \"mpirun -np 4\"")
        return words + args
    if np_ == 1 and shutil.which("mpirun") is None:
        return args
    mpirun = shutil.which("mpirun")
    if mpirun is None:
        raise InputError(f"--np {np_}: mpirun is not on PATH; install an MPI (e.g. `apt-get install openmpi-bin`), "
                         "use --np 1, or give the launcher with --launcher (e.g. --launcher \"srun\")")
    return [mpirun, "-np", str(np_), *args]


class ThermoProgress:
    """LAMMPS's screen output, line by line: thermo rows move the bar (time = step x dt; the
    atoms column is the particles inside), ERROR lines are kept for the message."""

    def __init__(self, bar: Progress, dt: float, n0: int, pouring: bool = False):
        self.bar, self.dt, self.n0, self.pouring = bar, dt, n0, pouring
        self.columns: list[str] | None = None
        self.shown, self.atoms, self.reinserted = 0.0, n0, 0
        self.errors: list[str] = []
        self.t0 = time.perf_counter()
        #: (step, wall seconds since the start) of every thermo row: the log's wall_s column
        self.walls: list[tuple[int, float]] = [(0, 0.0)]
        #: facts of a pour in LAMMPS (from the OPEN_MARK line)
        self.pour: dict | None = None

    def feed(self, line: str) -> None:
        words = line.split()
        if not words:
            return
        if words[0] == "Step":
            self.columns = [w.lower() for w in words]
            return
        if words[0] == OPEN_MARK and len(words) >= 4:  # the pour is over, t = 0 starts
            self.pouring, self.n0, self.atoms = False, int(float(words[2])), int(float(words[2]))
            now = time.perf_counter()
            self.pour = {"source": "LAMMPS fix pour", "particles": self.n0, "pour_and_settle_steps": int(float(words[1])),
                         "kinetic_energy_per_particle": float(words[3]), "pour_wall_s": now - self.t0}
            self.t0 = now  # wall times count from the opening, as siloflow's run loop does
            return
        if words[0] == "siloflow-reinsert" and len(words) == 3:
            self.reinserted += int(float(words[2]))
            return
        if "ERROR" in line:
            self.errors.append(line.rstrip())
        if self.columns and len(words) == len(self.columns) and _numbers(words) and not self.pouring:
            row = dict(zip(self.columns, words))
            step = int(float(row["step"]))
            self.walls.append((step, time.perf_counter() - self.t0))
            t = step * self.dt
            self.atoms = int(float(row.get("atoms", self.atoms)))
            if t > self.shown:
                out = self.n0 - self.atoms + self.reinserted
                self.bar.update(t - self.shown, out=out)
                self.shown = t


def _numbers(words: list[str]) -> bool:
    try:
        [float(w) for w in words]
    except ValueError:
        return False
    return True


def _how_to_go_on(out: Path) -> str:
    """What a failed LAMMPS run can do next: resume only where a complete restart file exists."""
    try:
        latest_restart(out)
    except InputError:
        return "(it wrote no complete restart file: fix the cause and start it afresh with --force)"
    return "(continue from its last restart file with --resume)"


#: Restart files kept (the newest may still be being written; the one before it is complete), and
#: how often a running deck's older ones are deleted (each holds the whole state: ~40 MB at 174k
#: spheres, one every run.checkpoint_every snapshots).
KEEP_RESTARTS = 2
PRUNE_EVERY_S = 10.0


def prune_restarts(out: Path, keep: int = KEEP_RESTARTS) -> None:
    """Delete all but the ``keep`` newest restart files of the run in ``out``: ``--resume`` needs the
    newest complete one only, and LAMMPS writes them one after another, so all but the newest are
    complete."""
    files = sorted((int(p.name.rsplit(".", 1)[1]), p) for p in (out / RESTART_DIR).glob("restart.*")
                   if p.name.rsplit(".", 1)[1].isdigit())
    for _, old in files[:-keep] if keep > 0 else files:
        old.unlink(missing_ok=True)


def latest_restart(out: Path) -> tuple[Path, int]:
    """The newest complete restart file: one with a dump after it (LAMMPS writes a step's dump,
    then its restart file; a later dump means the restart file was closed)."""
    last_dump = max((int(p.name.rsplit(".", 1)[1]) for p in dump_paths(out)), default=-1)
    done = sorted((int(p.name.rsplit(".", 1)[1]), p) for p in (out / RESTART_DIR).glob("restart.*")
                  if p.name.rsplit(".", 1)[1].isdigit() and int(p.name.rsplit(".", 1)[1]) < last_dump)
    if not done:
        raise InputError(f"--resume: no complete LAMMPS restart file in {out / RESTART_DIR} (the run stopped before "
                         f"its first, written every run.checkpoint_every snapshots); start it afresh with --force")
    return done[-1][1], done[-1][0]


def resume_point(scn: Scenario, out: Path, toml_text: str, force: bool) -> tuple[Path, int]:
    """Check that ``out`` is this scenario's LAMMPS run; its newest complete restart file."""
    from siloflow.run.checkpoint import scenario_differences

    if force:
        raise InputError("--resume: cannot be combined with --force (which starts the run afresh)")
    saved = out / "scenario.toml"
    if not (saved.is_file() and (out / DECK).is_file()):
        raise InputError(f"--resume: {out} is not a run directory of --engine lammps (no {saved.name} and {DECK})")
    diff = scenario_differences(saved.read_text(encoding="utf-8"), toml_text, str(saved))
    if diff:
        raise InputError(f"--resume: the scenario differs from the one in {saved}: " + "; ".join(diff))
    return latest_restart(out)


def run_lammps(scn: Scenario, out: str | os.PathLike, *, np_: int = 1, launcher: str | None = None,
               force: bool = False, progress: bool = True, resume: bool = False) -> dict:
    """Run ``scn`` in LAMMPS into the run directory ``out``; returns the summary (as :func:`siloflow.run.run`).
    ``resume``: go on from the newest complete restart file in ``out`` (``in.resume``, ``log.resume.lammps``);
    the dumps from its step on are written again."""
    check_runnable(scn)
    lmp = find_lmp()
    if lmp is None:
        env = os.environ.get("SILOFLOW_LMP")
        if env:
            raise InputError(f"--engine lammps: $SILOFLOW_LMP={env}: no such command, or not executable; {INSTALL_HINT}")
        raise InputError(f"--engine lammps: no LAMMPS binary found; {INSTALL_HINT}")
    if np_ < 1:
        raise InputError(f"--np: must be at least 1 (got {np_})")
    out = Path(out)
    toml_text = scn.to_toml()
    restart = resume_point(scn, out, toml_text, force) if resume else None
    command = (launch_command(lmp, np_, launcher) if restart is None
               else launch_command(lmp, np_, launcher, RESUME_DECK, RESUME_LOG))
    if shutil.which(command[0]) is None:  # before the run directory is touched
        raise InputError(f"--launcher: cannot start {shlex.join(command)}: {command[0]}: no such command")
    start = None
    if scn.particles.from_:
        start = load_start_state(scn.particles.from_, 3)
        check_start_state(start, scn)   # as siloflow's engine checks it: atoms inside the walls, apart
        pos = np.asarray(start.positions, dtype=np.float64)
        vel = np.zeros_like(pos) if start.velocities is None else np.asarray(start.velocities, dtype=np.float64)
        om = np.zeros_like(pos) if start.omegas is None else np.asarray(start.omegas, dtype=np.float64)
        state, top = BedState(pos, vel, om, start.source), 0.0
        check_reinsert_height(scn, pos)
    else:  # poured by LAMMPS: the start state is the first dump, ids 0..N-1 as siloflow's pour
        pos = np.zeros((0, 3))
        state, top = BedState(pos, pos, pos, "an empty box (fix pour)"), pour_region(scn)[1] + DIAMETER
        if restart is not None:  # the pour is over: its bed is the dump of step 0 (kept by a resumption)
            pos = first_dump(out, dt=scn.dem.dt).positions
    old_screen: list[str] = []
    final = out   # a --force replacement runs beside the old run, which goes only once it has dumps
    if restart is None:
        deck = run_deck(scn)
        out = staging_dir(final, force)
        write_text(out / "scenario.toml", toml_text)
        box_top = box_bounds(scn, state.positions, top)[2][1]      # (the fall starts at most there)
        write_text(out / DATA, data_file(scn, state, top, refresh_bottom(scn, box_top)))
        write_text(out / DECK, deck)
        (out / DUMP_DIR).mkdir()
        # the dumps' times and container before the run ends (each dump's own sidecar, written
        # at the end, wins): the dumps of a run stopped or failed analyse without --timestep
        write_dumps_sidecar(scn, out / DUMP_DIR / "dump.silo")
        (out / RESTART_DIR).mkdir()
    else:
        path, first = restart
        drop_stale_analysis(out)
        for dump in dump_paths(out):  # written again from the restart on
            if int(dump.name.rsplit(".", 1)[1]) >= first:
                dump.unlink()
                dump.with_name(dump.name + SIDECAR).unlink(missing_ok=True)
        # the reinsertions before the restart step (those at it are done again), and the facts
        # of a pour in LAMMPS (its OPEN_MARK line)
        screen_file = out / "lammps.screen"
        old = screen_file.read_text(errors="replace").splitlines(keepends=True) if screen_file.exists() else []
        old_screen = [ln for ln in old if ln.startswith(OPEN_MARK + " ") or (
            re.match(r"siloflow-reinsert \S+ \S+\s*$", ln) and int(float(ln.split()[1])) < first)]
        write_text(out / RESUME_DECK, run_deck(scn, (f"{RESTART_DIR}/{path.name}", first)))

    launch = dict(command=command, toml_text=toml_text, restart=restart, old_screen=old_screen, pos=pos,
                  start=start, progress=progress)
    if out == final:
        return _launch(scn, out, **launch)
    try:
        summary = _launch(scn, out, **launch)
    except BaseException as exc:
        if not dump_paths(out):  # nothing to show: the old run stays (a failed deck beside it, for a look)
            if isinstance(exc, RunError):
                raise RunError(f"{exc}\n(the previous run in {final} is kept)") from None
            shutil.rmtree(out, ignore_errors=True)
            raise
        # LAMMPS wrote dumps (a failure, Ctrl-C, or one converting them): kept where asked for,
        # to --resume or look at, and the message names them there
        replace_run(final, out)
        if isinstance(exc, (RunError, InputError)):
            raise type(exc)(str(exc).replace(str(out), str(final))) from None
        raise
    replace_run(final, out)
    return summary


def _launch(scn: Scenario, out: Path, *, command: list[str], toml_text: str, restart: tuple[Path, int] | None,
            old_screen: list[str], pos: np.ndarray, start, progress: bool) -> dict:
    """Run the deck written in ``out`` and convert its dumps (``start``: the start state read
    from particles.from, None for a bed LAMMPS pours)."""
    dt = scn.dem.dt
    times = snapshot_times(scn)
    env = dict(os.environ, OMPI_ALLOW_RUN_AS_ROOT="1", OMPI_ALLOW_RUN_AS_ROOT_CONFIRM="1")
    wall0 = time.perf_counter()
    with Progress(float(times[-1]), f"{scn.name} (LAMMPS)", unit="tau", enabled=progress) as bar:
        thermo = ThermoProgress(bar, dt, len(pos), pouring=not scn.particles.from_ and restart is None)
        if restart is not None:  # wall times count from the resumption
            for line in old_screen:  # the pour's facts, the discharge before the restart
                thermo.feed(line)
            thermo.walls = [(restart[1], 0.0)]
            if thermo.pour:  # its wall time was the interrupted run's, not known here
                del thermo.pour["pour_wall_s"]
        try:
            proc = subprocess.Popen(command, cwd=out, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                                    stdin=subprocess.DEVNULL, text=True, env=env, bufsize=1)
        except OSError as exc:
            raise InputError(f"--launcher: cannot start {shlex.join(command)}: {exc.strerror or exc}") from None
        screen = list(old_screen)
        assert proc.stdout is not None
        # written as it comes, so that a run killed with siloflow keeps its reinsertions for --resume
        with open(out / "lammps.screen", "w", encoding="utf-8") as keep:
            keep.writelines(screen)
            pruned = time.perf_counter()
            try:
                for line in proc.stdout:
                    screen.append(line)
                    keep.write(line)
                    keep.flush()
                    thermo.feed(line)
                    if time.perf_counter() - pruned > PRUNE_EVERY_S:
                        prune_restarts(out)
                        pruned = time.perf_counter()
            except BaseException:  # Ctrl-C, or a failure here (a full disk): stop LAMMPS too, not
                proc.terminate()   # leave it running on its own (mpirun passes SIGTERM to its ranks)
                proc.wait()
                raise
        rc = proc.wait()
    prune_restarts(out)
    wall = time.perf_counter() - wall0 - (thermo.pour or {}).get("pour_wall_s", 0.0)
    if thermo.pour is not None:  # the loop also ends at dem.settle_max_time: say which, as our engine's fill does
        thermo.pour["settled"] = thermo.pour["kinetic_energy_per_particle"] < scn.dem.settle_ke
    if rc != 0:
        raise RunError(failure_message(out, command, rc, thermo.errors, screen, LOG if restart is None else RESUME_LOG)
                       + "\n" + _how_to_go_on(out))
    if start is not None:
        ids = np.asarray(start.ids, dtype=np.int64)
    else:
        bed = first_dump(out, dt)
        pos, ids = bed.positions, np.arange(len(bed.ids), dtype=np.int64)
    return convert(scn, out, toml_text, ids, pos, wall, command, reinserted_by_step(screen), thermo.walls,
                   thermo.pour, resumed_step=None if restart is None else restart[1])


def dump_paths(out: Path) -> list[Path]:
    """The deck's dumps, ``dumps/dump.silo.STEP``, by step (not their sidecars, :func:`convert`)."""
    return sorted((p for p in (out / DUMP_DIR).glob("dump.silo.*") if p.name.rsplit(".", 1)[1].isdigit()),
                  key=lambda p: int(p.name.rsplit(".", 1)[1]))


def write_dump_sidecars(scn: Scenario, out: Path, steps: list[int], times: np.ndarray,
                        discharge: list[int] | None = None, fill_height: float | None = None) -> None:
    """Beside each dump ``dumps/dump.silo.STEP``, the sidecar ``dump.silo.STEP.siloflow.json``
    (io/lammps_dump.py) that ``siloflow analyze`` reads: the frame's time and the container's
    box (the deck's box has a margin of 1 d round the walls and reaches below the floor, so
    the dumps alone would give a container 2 d wider and deeper with its floor at the box's
    bottom), and, as a native run's export has them, the container (``geometry``: orifice,
    model, ``fill_height``: the bed's, as the deck's export has it), the scale (``units``) and
    the frame's cumulative ``discharge`` (with reinsertion the dumps' atom count says nothing
    of it). LAMMPS's ids stay as the dump has them (id_offset 0: 1..N are the start state's
    rows, not siloflow's ids minus one)."""
    box = np.array(scn.box, dtype=np.float64)  # the container, vertical last; the deck is 3D
    record = sidecar_record(scn, fill_height)
    for k, (step, t) in enumerate(zip(steps, times)):
        if discharge is not None:
            record["discharge"] = {"steps": [int(step)], "times": [float(t)], "values": [int(discharge[k])]}
        write_sidecar(out / DUMP_DIR / f"dump.silo.{step}", [step], [float(t)], dimension=3, id_offset=0,
                      floor_z=float(box[-1, 0]), box=box, run=record)


def first_dump(out: Path, dt: float):
    """The dump of step 0: the bed as the orifice opens (for a pour in LAMMPS, the start state)."""
    return LammpsDump(dump_paths(out)[:1], timestep=dt, dimension=3)[0]


def failure_message(out: Path, command: list[str], rc: int, errors: list[str], screen: list[str],
                    log_name: str = LOG) -> str:
    """What went wrong: LAMMPS's ERROR lines, else the last lines of its output."""
    log = out / log_name
    lines = log.read_text(errors="replace").splitlines() if log.exists() else []
    lines = lines or [s.rstrip() for s in screen]
    relevant = errors or [ln for ln in lines if "ERROR" in ln] or lines[-15:]
    if any("Lost atoms" in ln for ln in relevant):  # thermo_modify lost error (bridges/lammps.py)
        relevant = [*relevant, "a particle left the deck's box (through a wall or the floor): the run blew up; "
                               "lower dem.dt or raise dem.kn (the dumps so far are kept in dumps/)"]
    return (f"LAMMPS exited with status {rc} ({shlex.join(command)} in {out}); "
            f"see {log if log.exists() else out / 'lammps.screen'}:\n  " + "\n  ".join(relevant))


def reinserted_by_step(screen: list[str]) -> tuple[np.ndarray, np.ndarray]:
    """Steps of the refreshes and the particles reinserted at each."""
    rows = [ln.split()[1:3] for ln in screen if re.match(r"siloflow-reinsert \S+ \S+\s*$", ln)]
    steps = np.array([int(float(a)) for a, _ in rows], dtype=np.int64)
    counts = np.array([int(float(b)) for _, b in rows], dtype=np.int64)
    return steps, counts


class _Counts:
    """What :func:`siloflow.run.loop.summarize` reads of a model, from the converted frames."""

    def __init__(self, ids, inside: int, discharged: int, work: int, stats: dict):
        self.ids, self.n_inside, self.discharged, self.work, self._stats = ids, inside, discharged, work, stats

    def stats(self) -> dict:
        return self._stats


def convert(scn: Scenario, out: Path, toml_text: str, ids: np.ndarray, start: np.ndarray, wall: float,
            command: list[str], reinserted: tuple[np.ndarray, np.ndarray],
            walls: list[tuple[int, float]], pour: dict | None = None, resumed_step: int | None = None) -> dict:
    """LAMMPS's dumps -> trajectory.h5, log.txt and summary.json, as our engine writes them."""
    if not dump_paths(out):   # (a launcher or binary that ran something else, and succeeded)
        raise RunError(f"{shlex.join(command)} ended without writing a dump into {out / DUMP_DIR}: is it LAMMPS? "
                       f"see {out / LOG}; {_how_to_go_on(out)}")
    dumps = LammpsDump(dump_paths(out), timestep=scn.dem.dt, dimension=3)
    times = snapshot_times(scn)
    n0, dt = len(start), scn.dem.dt
    if len(dumps) != len(times):
        raise RunError(f"LAMMPS wrote {len(dumps)} snapshots into {out / DUMP_DIR}, expected {len(times)}; "
                       f"see {out / LOG}; {_how_to_go_on(out)}")
    c = scn.container
    top = float(np.max(start[:, 2])) + 0.5 if n0 else c.fill_height
    species = assign_bands(start[:, 2], top, scn.bands.count)
    params = {"d_m": scn.units.d, "density_kg_m3": scn.units.density, "tau_s": scn.tau_seconds,
              "model": scn.model, "engine": "lammps"}
    re_steps, re_counts = reinserted
    # reinsertion waits for the next refresh: a frame between shows a particle that crossed
    # z = -1 since the last one below it, where siloflow would have lifted it already. The lift
    # is a shift and the particle falls freely before and after it, so the frame shows it where
    # the refresh will put it, reinsert_height + (z + 1), and counts it as out (the refresh of
    # the frame's own step, printed after the dump, lifts exactly those)
    lift = scn.run.reinsert_height - Z_REMOVE if scn.orifice.width > 0 and scn.run.reinsert else None
    wall_steps, wall_s = np.array(walls, dtype=np.float64).T
    discharge, work, last_step, inside, steps = [], 0, 0, n0, []
    with open(out / "log.txt", "w", encoding="utf-8") as log, \
            H5MDWriter(out / "trajectory.h5", ids=ids, species=species, box=np.array(scn.box),
                       scenario_text=toml_text, parameters=params, velocities=True) as traj:
        log.write(f"# siloflow {__version__} dem model in LAMMPS ({shlex.join(command)}), scenario {scn.name}, "
                  f"seed {scn.seed}, {n0} particles\n")
        log.write(f"# {'step':>10} {'time':>10} {'inside':>9} {'discharged':>10} {'wall_s':>9}\n")
        for k, frame in enumerate(dumps):
            rows = frame.ids - 1  # LAMMPS ids are 1..N in the order of the start state
            positions = np.full((n0, 3), np.nan)
            velocities = np.full((n0, 3), np.nan)
            positions[rows] = frame.positions
            velocities[rows] = frame.velocities if frame.velocities is not None else 0.0
            pending = positions[:, 2] < Z_REMOVE if lift is not None else np.zeros(n0, dtype=bool)
            positions[pending, 2] += lift or 0.0
            work += inside * (frame.step - last_step)  # particle-steps, counted as our engine does
            inside, last_step = len(rows), frame.step
            steps.append(frame.step)
            out_count = n0 - inside + int(re_counts[re_steps < frame.step].sum()) + int(pending.sum())
            discharge.append(out_count)
            traj.write(step=frame.step, time=float(times[k]), positions=positions, velocities=velocities,
                       discharge=out_count)
            log.write(f"  {frame.step:>10} {times[k]:>10.4g} {inside:>9} {out_count:>10} "
                      f"{float(np.interp(frame.step, wall_steps, wall_s)):>9.3f}\n")
    fill = {**(pour or {"source": scn.particles.from_}), "bed_height": top,
            "packing_fraction": n0 * particle_volume(3) / (c.width * c.depth * top) if n0 else 0.0}
    stats = {"engine": "lammps", "command": shlex.join(command), "steps": last_step, "dt": dt,
             "refresh_every_steps": CHUNK, "restart_every_steps": restart_every(scn), "fill": fill}
    if resumed_step is not None:  # wall_s of the frames before it are not known (0)
        stats["resumed_from_step"] = resumed_step
    write_dump_sidecars(scn, out, steps, times, discharge, fill_height=top)
    summary = summarize(scn, _Counts(ids, inside, discharge[-1], work, stats), times, np.array(discharge), wall)
    write_json(out / "summary.json", summary)
    return summary
