"""Every measurement of docs/measurements.md §5 on one trajectory in one call: :func:`measure`.

Window positions, heights, test regions and slices default to places taken from the container
(the chapter's, scaled to it) and can be set in :class:`Options`. Two passes over the frames:
the first computes the velocity profiles, discharge, mean field, diffusion, neighbour
persistence and packing together; the second the velocity correlations, which subtract the
first pass's mean field.

    >>> from siloflow.analysis import Options, measure
    >>> from siloflow.io import open_source
    >>> res = measure(src := open_source("runs/void-silo"),                 # doctest: +SKIP
    ...               Options(heights=[20.0, 60.0]).resolved(src.geometry))
    >>> res.diffusion.b_p                                                    # doctest: +SKIP
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field
from typing import Sequence

from siloflow.analysis import checks
from siloflow.analysis.base import compute_all
from siloflow.analysis.checks import MAX_BINS  # noqa: F401  (siloflow.analysis.suite.MAX_BINS)
from siloflow.analysis.correlation import VelocityCorrelation, fit_test_squares, shared_squares
from siloflow.analysis.diffusion import Diffusion, default_detrend
from siloflow.analysis.discharge import Discharge, discharge_from_counts
from siloflow.analysis.mean_field import MeanField
from siloflow.analysis.neighbours import NeighbourPersistence
from siloflow.analysis.packing import Packing
from siloflow.analysis.velocity_profile import VelocityProfile
from siloflow.analysis.window import Window
from siloflow.errors import InputError
from siloflow.io.source import Geometry, Source
from siloflow.io.trajectory import frame_times


@dataclass(kw_only=True)
class Options:
    """Where and how to measure; None means the default taken from the container.

    Lengths in d, times in tau. ``regions`` are ``(x, z)`` centres of square test regions of side
    ``side``; ``wall_slice``/``bulk_slice`` are ``(lo, hi)`` ranges of y (3D). ``window`` is the
    ``(z_lo, z_hi)`` of the observation window for diffusion and neighbour persistence, with
    ``window_x``/``window_y`` its horizontal extent. ``packing_every`` (default: enough to use
    at most 50 frames) thins the frames of the packing analysis, whose neighbour search over
    every particle is the costliest per frame. ``displacement_correlations``: for trajectories
    with stored velocities, C(r) also of the velocities averaged over one snapshot interval
    (``VelocityCorrelation(velocity="displacement")``, in ``Results.displacement_correlations``).
    ``detrend``: the diffusion's (:class:`~siloflow.analysis.diffusion.Diffusion`); None: each
    source's model's (``default_detrend``: "linear" for void runs, else "flow"; a dump has no
    model), also when one resolved ``Options`` measures several models (``compare``).
    """

    heights: Sequence[float] | None = None
    slab: float = 2.0
    profile_bin: float = 1.0
    regions: Sequence[tuple[float, float]] | None = None
    side: float = 16.0
    wall_slice: tuple[float, float] | None = None
    bulk_slice: tuple[float, float] | None = None
    r_max: float = 8.0
    r_bin: float = 0.25
    window: tuple[float, float] | None = None
    window_x: tuple[float, float] | None = None
    window_y: tuple[float, float] | None = None
    cutoff: float = 1.2
    overlap: float = 0.1
    start: float = -math.inf
    stop: float = math.inf
    blocks: int = 10
    packing_every: int | None = None
    mixing_view: str = "slice"
    cell: float = 1.0
    #: where frames carry velocities (DEM), also C(r) of the displacements between frames
    displacement_correlations: bool = True
    detrend: str | None = None
    #: what fitting the default test squares into the container changed (set by ``resolved``)
    region_notes: list = field(default_factory=list)

    def resolved(self, geo: Geometry, frames: int | None = None) -> "Options":
        """A copy with every default filled in from the geometry (and the number of frames)."""
        o = Options(**asdict(self))
        if o.packing_every is None:
            o.packing_every = max(1, -(-(frames or 1) // 50))
        F, W, xc, yc, z0 = geo.fill_height, geo.width, geo.x_centre, geo.y_centre, geo.z_floor
        if o.heights is None:
            o.heights = [round(z0 + 0.1 * F, 1), round(z0 + 0.3 * F, 1)]
        if o.regions is None:
            # The chapter's test squares in its 50 d wide silo filled to 110 d: (0, 88), (14, 88)
            # and (0, 32), scaled to this container; where they then mostly cover the same
            # particles (a narrow silo: one C(r) three times), fitted into it apart
            o.regions = [(xc, round(z0 + 0.8 * F, 1)), (round(xc + 0.28 * W, 1), round(z0 + 0.8 * F, 1)),
                         (xc, round(z0 + 0.29 * F, 1))]
            inside = ((xc - 0.5 * W, xc + 0.5 * W), (z0, z0 + F))
            if shared_squares(o.regions, o.side, *inside):
                squares = fit_test_squares(o.regions, o.side, *inside)
                o.regions = [(round(x, 1), round(z, 1)) for x, z in squares.centres]
                o.side, o.region_notes = squares.side, list(squares.notes)
        if geo.dimension == 3 and geo.depth:
            half = geo.depth / 2
            if o.wall_slice is None:
                o.wall_slice = (round(yc + half - 0.8, 3), math.inf)      # y > 3.2 d for depth 8 d
            if o.bulk_slice is None:
                o.bulk_slice = (round(yc - half / 2, 3), round(yc + half / 2, 3))  # |y| < 2 d for depth 8 d
        if o.window is None:
            # Choi's 17 d x 87 d window centred 150 d above the slit of a silo filled to 264 d.
            centre, height = z0 + 0.568 * F, 0.33 * F
            o.window = (round(centre - height / 2, 1), round(centre + height / 2, 1))
        if o.window_x is None:
            half = min(8.5, W / 2)
            o.window_x = (xc - half, xc + half)
        return o

    def slices(self, dimension: int) -> list[tuple[str, tuple[float, float] | None]]:
        if dimension == 2:
            return [("plane", None)]
        return [("wall", tuple(self.wall_slice)), ("bulk", tuple(self.bulk_slice))]


#: Bins of C(r) at most (``r_max / r_bin``: :data:`siloflow.analysis.checks.MAX_BINS`), and the
#: largest neighbour cut-off (d): beyond it every particle has hundreds of neighbours and the pair
#: lists outgrow the memory.
MAX_CUTOFF = 10.0


def check_options(o: Options) -> None:
    """Raise :class:`InputError` naming the option for values no analysis can use, every
    problem at once: like scenario keys, numbers must be finite (ranges may be open at an end
    where an open end means something: the slices and the window's y extent)."""
    problems = []

    def opt(name):
        # r_bin, C(r)'s bin width, is no option of the command line: it is named as Options' field
        return "Options.r_bin" if name == "r_bin" else f"--{name.replace('_', '-')}"

    def check(name, problem):
        if problem:
            problems.append(f"{opt(name)}: {problem}")
    positive = {"slab": o.slab, "profile_bin": o.profile_bin, "side": o.side, "r_max": o.r_max,
                "r_bin": o.r_bin, "cutoff": o.cutoff, "cell": o.cell}
    for name, value in positive.items():
        check(name, checks.positive(value))
    check("overlap", checks.at_least_zero(o.overlap))
    bins = checks.too_many_bins(o.r_max, o.r_bin, about=f"of {o.r_bin:g} d (C(r)'s bin width)")
    check("r_max", bins and f"{o.r_max} {bins}")
    if math.isfinite(o.cutoff) and o.cutoff > MAX_CUTOFF:
        problems.append(f"--cutoff: {o.cutoff} d is beyond {MAX_CUTOFF} d (neighbours are particles in contact)")
    check("blocks", checks.too_many_blocks(o.blocks, 2))
    if o.packing_every is not None:
        check("packing_every", checks.whole(o.packing_every, 1))
    for name, value in (("start", o.start), ("stop", o.stop)):
        if math.isnan(value) or value == (math.inf if name == "start" else -math.inf):
            problems.append(f"{opt(name)}: must be a finite time (got {value})")
    if o.start > o.stop:
        problems.append(f"--start {o.start} is after --stop {o.stop}")
    if o.heights is not None:
        check("heights", checks.finite_numbers(o.heights, "heights"))
    for c in o.regions or ():
        if not all(math.isfinite(v) for v in c):
            problems.append(f"--regions: must be finite centres (got {c[0]}:{c[1]})")
    for name in ("window", "window_x", "window_y", "wall_slice", "bulk_slice"):
        r = getattr(o, name)
        if r is None:
            continue
        if not r[0] < r[1]:
            problems.append(f"{opt(name)}: needs LO < HI (got {r[0]}:{r[1]})")
        elif name in ("window", "window_x") and not (math.isfinite(r[0]) and math.isfinite(r[1])):
            problems.append(f"{opt(name)}: needs finite ends, the window's size enters every measure of it "
                            f"(got {r[0]}:{r[1]})")
    if problems:
        raise InputError(problems[0] if len(problems) == 1 else
                         f"{len(problems)} problems:\n" + "\n".join(f"  {p}" for p in problems))
    if o.mixing_view not in ("slice", "projection"):
        raise InputError(f"--mixing-view: must be 'slice' or 'projection' (got {o.mixing_view!r})")


@dataclass
class Results:
    """The computed analyses of one trajectory (None where skipped, with the reason)."""

    options: Options
    profile: VelocityProfile | None = None
    discharge: object | None = None
    discharge_source: str = ""
    mean_field: MeanField | None = None
    correlations: list[tuple[str, tuple, VelocityCorrelation]] = field(default_factory=list)
    displacement_correlations: list[tuple[str, tuple, VelocityCorrelation]] = field(default_factory=list)
    diffusion: Diffusion | None = None
    neighbours: NeighbourPersistence | None = None
    packing: Packing | None = None
    skipped: dict[str, str] = field(default_factory=dict)


ALL = ("profile", "discharge", "mean_field", "correlation", "diffusion", "neighbours", "packing")


def measure(src: Source, options: Options | None = None, *, only: Sequence[str] = ALL,
            progress: bool = False) -> Results:
    """Run the analyses named in ``only`` on the source (two passes over its frames):
    ``src`` a :class:`~siloflow.io.Source` (:func:`~siloflow.io.open_source`) or what
    ``open_source`` opens (a run directory, an H5MD file, dumps); ``options`` default
    ``Options()``, its unset defaults filled in from the source's geometry."""
    if not isinstance(src, Source):
        from siloflow.io import open_source
        src = open_source(src)
    unknown = sorted(set(only) - set(ALL))
    if unknown:
        raise ValueError(f"only: no analysis named {', '.join(map(repr, unknown))} (the analyses: {', '.join(ALL)})")
    o = (options or Options()).resolved(src.geometry, len(src.trajectory))
    res = Results(o)
    traj, geo = src.trajectory, src.geometry
    kw = dict(start=o.start, stop=o.stop)
    first_pass: dict[str, object] = {}
    if "profile" in only:
        first_pass["profile"] = VelocityProfile(o.heights, thickness=o.slab, bin_width=o.profile_bin,
                                                x_range=profile_x_range(geo, o.profile_bin), blocks=o.blocks, **kw)
    if "discharge" in only:
        dkw, after = discharge_window(src, o)
        if src.discharge_counts is not None:
            try:
                res.discharge = discharge_from_counts(*src.discharge_counts, blocks=o.blocks, **dkw)
                res.discharge_source = "recorded by the run (/observables/discharge)" + after
            except ValueError as exc:
                res.skipped["discharge"] = str(exc)
        else:
            first_pass["discharge"] = Discharge(blocks=o.blocks, **dkw)
    if "mean_field" in only or "correlation" in only:
        first_pass["mean_field"] = MeanField(cell=o.cell, **kw)
    # C(r) of displacements subtracts the mean displacement field, not the mean of the stored
    # (instantaneous) velocities: in the converging flow over the orifice the two differ
    displaced_field = None
    if "correlation" in only and o.displacement_correlations and traj[0].velocities is not None and len(traj) > 1:
        displaced_field = first_pass["mean_field_displacement"] = MeanField(cell=o.cell, velocity="displacement", **kw)
    window = Window(z=tuple(o.window), x=tuple(o.window_x) if o.window_x else None,
                    y=tuple(o.window_y) if o.window_y else None)
    if "diffusion" in only:
        first_pass["diffusion"] = Diffusion(window, blocks=o.blocks,
                                            detrend=o.detrend or default_detrend(geo.model), **kw)
    if "neighbours" in only:
        first_pass["neighbours"] = NeighbourPersistence(window, cutoff=o.cutoff, blocks=o.blocks, **kw)
    if "packing" in only:
        first_pass["packing"] = Packing(threshold=o.overlap, every=o.packing_every, blocks=o.blocks,
                                        regions={"near_orifice": near_orifice(geo)}, **kw)
    _run(first_pass, traj, res, progress, "analysis, pass 1")
    if "discharge" in first_pass and "discharge" not in res.skipped:
        res.discharge_source = "particles that left or were reinserted, counted frame to frame" + after
    for name in ("profile", "discharge", "mean_field", "diffusion", "neighbours", "packing"):
        if name in first_pass and name not in res.skipped:
            setattr(res, name, first_pass[name])

    if "correlation" in only:
        if res.mean_field is None:
            res.skipped["correlation"] = "needs the mean field: " + res.skipped.get("mean_field", "not computed")
        else:
            second = {}
            fields = {"stored": res.mean_field}
            if displaced_field is not None and "mean_field_displacement" not in res.skipped:
                fields["displacement"] = displaced_field
            for mode, field in fields.items():
                for name, y in o.slices(geo.dimension):
                    for centre in o.regions:
                        key = f"{name} ({centre[0]:g}, {centre[1]:g})" + (" displacement" if mode != "stored" else "")
                        second[key] = VelocityCorrelation(centre, side=o.side, y_range=y, r_max=o.r_max,
                                                          bin_width=o.r_bin, mean_field=field,
                                                          blocks=o.blocks, velocity=mode, **kw)
            _run(second, traj, res, progress, "analysis, pass 2 (correlations)")
            done = [(k.split(" ")[0], vc.centre, vc) for k, vc in second.items() if k not in res.skipped]
            res.correlations = [c for c in done if c[2].velocity == "stored"]
            res.displacement_correlations = [c for c in done if c[2].velocity == "displacement"]
    return res


#: Every figure ``siloflow analyze`` writes into its output folder (siloflow.plot.analyses).
FIGURES = ("analysis_mixing.png", "analysis_velocity_profile.png", "analysis_mean_field.png",
           "analysis_correlation.png", "analysis_diffusion.png", "analysis_neighbours.png",
           "analysis_packing.png", "analysis_packing_maps.png")
#: Every file it writes there: analysis.json, its curves and figures, and the collapse check of
#: several runs (in the first one's folder unless --out); a resumed run removes them (siloflow.run.loop).
OUTPUT_FILES = ("analysis.json", "analysis.npz", *FIGURES, "diffusion_collapse.json", "diffusion_collapse.png")


def discharge_window(src: Source, o: Options) -> tuple[dict, str]:
    """The discharge's time window, and what the report says of it: the options' (``--start``,
    ``--stop``), except that without ``--start`` a void or spot run's own start-up transient
    (``src.transient``) is left out, where that leaves at least the second half of the frames'
    time: until then the bed gives up fewer particles than the steady rate (a spot run's
    first-frame rate read 4.2 particles/tau against a steady 5.04 on spot-quick)."""
    kw = dict(start=o.start, stop=o.stop)
    if o.start != -math.inf or src.transient is None:
        return kw, ""
    times = frame_times(src.trajectory)
    t0, t1 = float(times[0]), float(min(times[-1], o.stop))
    if not t0 < src.transient <= 0.5 * (t0 + t1):
        return kw, ""
    kw["start"] = src.transient
    return kw, (f", from t = {src.transient:.3g} tau: the run's start-up transient (2 / (w x injection rate), "
                "summary.json) left out; --start sets the window")


def profile_x_range(geo: Geometry, bin_width: float) -> tuple[float, float] | None:
    """The velocity profile's x range: the box's (None), except for a void run's lattice, whose
    bins (of whole sites, 0.5 d) are put half a site off its sites (``theory.lattice_x_range``): with the
    box's edges every other row's sites lie on them, and the profile read a quarter of a site
    to the right."""
    from siloflow import theory

    if geo.model != "void" or geo.dimension != 2 or (bin_width / theory.LATTICE_DX) % 1:
        return None
    lo, hi = theory.lattice_x_range(geo.width)
    return (geo.x_centre + lo, geo.x_centre + hi)


def near_orifice(geo: Geometry) -> list[tuple[float, float]]:
    """The region where the spot model's packings go wrong first: above the orifice, as wide as
    twice the orifice (at least 10 d) and 10 d tall, through the whole depth."""
    half = max(5.0, geo.orifice_width or 0.0)
    box = [(geo.x_centre - half, geo.x_centre + half)]
    if geo.dimension == 3:
        box.append((-math.inf, math.inf))
    return box + [(geo.z_floor, geo.z_floor + 10.0)]


def _run(analyses: dict, traj, res: Results, progress: bool, desc: str) -> None:
    """compute_all, but an analysis that has nothing to measure is skipped, not fatal."""
    if not analyses:
        return
    names = list(analyses)
    failures: dict[int, str] = {}
    compute_all([analyses[n] for n in names], traj, progress=progress, desc=desc, failures=failures)
    for k, why in failures.items():
        res.skipped[names[k]] = why
