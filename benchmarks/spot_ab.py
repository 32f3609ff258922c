"""Two builds of the spot engine against each other, in one process, interleaved: the way to
tell a few per cent on a VM whose clock wanders by ±10-20 % from one run to the next.

Both builds (two copies of ``_engine.abi3.so``) are loaded side by side and given the same
model (``spot-silo-3d`` on a bed, the scenario's own engine arguments); they inject the same
spots a chunk at a time, alternately (A then B, then B then A), so that each pair of chunks
runs under the same clock. Printed: each build's engine seconds, drained particles and ms per
drained particle, the overlap and column packing fraction of its last state, a hash of its
positions (the same for builds that must give the same bits), and the median and quartiles
of the pairs' time ratios B/A. Two copies of one build give a median of 1.000 with quartiles
±1.5 % (150 pairs of 20 spots, the 20k bed).

    # a build of another commit, beside the current one:
    git worktree add /tmp/old <commit> && (cd /tmp/old && maturin build --release -o /tmp/old/wheel)
    unzip -p /tmp/old/wheel/*.whl siloflow/_engine.abi3.so > /tmp/old.so
    .venv/bin/python benchmarks/spot_ab.py /tmp/old.so python/siloflow/_engine.abi3.so --bed BED.data
    # an engine argument changed for B only (here the bulk relaxation interval):
    .venv/bin/python benchmarks/spot_ab.py X.so X.so --bed BED.data --b-arg relax_every=25
"""

from __future__ import annotations

import argparse
import ast
import hashlib
import importlib.machinery
import importlib.util
import shutil
import tempfile
import time
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

from siloflow.models import spot as spot_model
from siloflow.scenario import load_scenario


def load_engine(path: str, tag: str):
    """The engine module built at `path`, under a name of its own."""
    copy = Path(tempfile.mkdtemp()) / "_engine.abi3.so"
    shutil.copy(path, copy)
    loader = importlib.machinery.ExtensionFileLoader(f"{tag}._engine", str(copy))
    spec = importlib.util.spec_from_file_location(f"{tag}._engine", copy, loader=loader)
    module = importlib.util.module_from_spec(spec)
    loader.exec_module(module)
    return module


def engine_arguments(sets: list[str], threads: int) -> dict:
    """The keyword arguments siloflow's SpotModel gives the engine for this scenario."""
    captured = {}

    class Capture:
        def __init__(self, **kw):
            captured.update(kw)

    real = spot_model._engine.SpotModel
    spot_model._engine.SpotModel = Capture
    try:
        spot_model.SpotModel(load_scenario("spot-silo-3d", sets), threads=threads)
    finally:
        spot_model._engine.SpotModel = real
    return captured


def validity(positions: np.ndarray, top: float) -> tuple[float, float]:
    """Fraction overlapping a neighbour by > 0.1 d; packing fraction over the orifice (|x| < 4,
    3 d above the floor to 8 d below the top, the 8 d deep correlation silo)."""
    p = positions[np.isfinite(positions[:, 0])]
    d, _ = cKDTree(p).query(p, k=2)
    sel = (np.abs(p[:, 0]) < 4) & (p[:, 2] > 3) & (p[:, 2] < top - 8)
    return float(np.mean(d[:, 1] < 0.9)), float(sel.sum() * np.pi / 6 / (8 * 8 * (top - 11)))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("a", help="build A: a _engine.abi3.so")
    ap.add_argument("b", help="build B")
    ap.add_argument("--bed", required=True, help="LAMMPS data file of the bed (particles.from)")
    ap.add_argument("--top", type=float, default=None, help="bed top (default: highest centre + 0.5)")
    ap.add_argument("--spots", type=int, default=3000, help="spots each build injects (default 3000)")
    ap.add_argument("--chunk", type=int, default=20, help="spots a turn (default 20)")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--basic", action="store_true", help="the basic model (no relaxation)")
    ap.add_argument("--set", action="append", default=[], help="scenario key=value, for both")
    ap.add_argument("--b-arg", action="append", default=[], help="engine argument key=value for B only")
    args = ap.parse_args()

    top = args.top
    if top is None:
        from siloflow.io.start_state import load_start_state  # noqa: PLC0415 (only for the default)
        top = float(np.max(load_start_state(args.bed, 3).positions[:, 2])) + 0.5
    sets = [f"particles.from={args.bed}", f"container.fill_height={top!r}",
            f"spot.relax={'false' if args.basic else 'true'}", *args.set]
    kw_a = engine_arguments(sets, args.threads)
    kw_b = dict(kw_a)
    for item in args.b_arg:
        key, value = item.split("=", 1)
        try:  # a number, a bool, a tuple ("(0.8, 0.5)"), None; else the string itself
            kw_b[key] = ast.literal_eval(value)
        except (ValueError, SyntaxError):
            kw_b[key] = value
    engines = [load_engine(args.a, "build_a").SpotModel(**kw_a), load_engine(args.b, "build_b").SpotModel(**kw_b)]
    seconds, ratios, done = [0.0, 0.0], [], 0
    while done < args.spots:
        k = min(args.chunk, args.spots - done)
        dt = [0.0, 0.0]
        for i in ((0, 1) if (done // args.chunk) % 2 == 0 else (1, 0)):
            t0 = time.perf_counter()
            engines[i].inject(k, rain_back=True)
            dt[i] = time.perf_counter() - t0
        seconds = [s + d for s, d in zip(seconds, dt)]
        ratios.append(dt[1] / dt[0])
        done += k
    for name, e, s in zip("AB", engines, seconds):
        pos = e.positions()
        overlap, phi = validity(pos, top)
        digest = hashlib.sha1(pos.tobytes()).hexdigest()[:10]
        print(f"{name}: {s:.3f} s, drained {e.discharged}, {1e3 * s / max(1, e.discharged):.3f} ms/drained, "
              f"relaxed per drained {e.relax_moves / max(1, e.discharged):.0f}, overlapping > 0.1 d "
              f"{100 * overlap:.3f} %, phi column {phi:.4f}, hash {digest}")
    q = np.percentile(ratios, [25, 50, 75])
    print(f"B/A: total {seconds[1] / seconds[0]:.3f}, per pair median {q[1]:.3f} "
          f"(quartiles {q[0]:.3f}-{q[2]:.3f}, {len(ratios)} pairs)")


if __name__ == "__main__":
    main()
