"""siloflow's DEM against LAMMPS on the identical dense bed (issue 3 §7; target: at least
2x LAMMPS's throughput at equal core count).

One random dense packing (``_engine.random_packing``, phi = 0.58, seed 1) of the correlation
silo's cross-section (50 x 8 d, fill 124 d: ~55,000 spheres) and the same packing cut at 45 d
(~20,000), closed floor, gravity on, Hertz with history (docs/physics.md §4 constants of
``dem-correlation-silo``, mapped to LAMMPS by ``siloflow.lammps``). Both codes start from the same
data file (written by ``siloflow.lammps.data_file``) and run the same steps at dt = 1e-4; the
bed compresses into contact. Each run is its own process:

* siloflow: ``DemEngine`` + ``add_particles`` + ``setup()`` untimed, then the wall time of
  ``run(steps)``; threads = 1 or 2 (the engine's rayon pool).
* LAMMPS: ``mpirun --allow-run-as-root -np 1|2 lmp`` on the exported deck without the dump,
  OMP_NUM_THREADS=1; the time is its "Loop time of" line.

Prints particle-steps per second, the ratio siloflow/LAMMPS, and peak memory per particle:
the process's peak RSS (``os.wait4``; for LAMMPS with 2 ranks, the sum of the two ranks'
peaks is estimated as ranks x the largest), and each code's own arrays (siloflow: peak RSS
minus the RSS after imports; LAMMPS: its "Per MPI rank memory allocation" max x ranks).

    .venv/bin/python benchmarks/dem_vs_lammps.py [--steps 2000] [--sizes 20000,55000] [--threads 1,2]
    .venv/bin/python benchmarks/dem_vs_lammps.py --quick      # 5,000 particles, 500 steps
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import re
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from siloflow import _engine
from siloflow.bridges import lammps
from siloflow.scenario import load_scenario

WIDTH, DEPTH, PHI = 50.0, 8.0, 0.58


def fill_for(n: int, width: float, depth: float) -> float:
    return n * (math.pi / 6) / (PHI * width * depth)


def scenario(width: float, depth: float, fill: float, dt: float):
    return load_scenario("dem-correlation-silo", [
        "orifice.width=0", "run.reinsert=false", f"container.width={width!r}", f"container.depth={depth!r}",
        f"container.fill_height={fill!r}", f"dem.dt={dt!r}", "particles.count=1"])


def deck_without_dump(scn, steps: int) -> str:
    deck = lammps.input_deck(scn, data="data.silo", steps=steps, thermo_every=steps)
    return "".join(line + "\n" for line in deck.splitlines() if not line.startswith(("dump ", "dump_modify")))


def child_siloflow(args) -> None:
    """Runs in its own process: reads the data file, sets up (untimed), times run(steps)."""
    from siloflow.models.start_state import load_start_state

    rss0 = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    scn = scenario(args.width, args.depth, args.fill, args.dt)
    d, c = scn.dem, scn.container
    st = load_start_state(args.data, 3)
    eng = _engine.DemEngine(
        width=c.width, depth=c.depth, orifice_width=0.0, orifice_shape=scn.orifice.shape, contact=d.contact,
        kn=d.kn, kt=d.kt, gamma_n=d.gamma_n, gamma_t=d.gamma_t, mu=d.mu, mu_wall=d.mu_wall, dt=d.dt,
        gravity=d.gravity, skin=d.skin, max_overlap=d.max_overlap, reinsert_height=None,
        threads=args.threads, seed=1)
    pos = np.ascontiguousarray(st.positions, dtype=np.float64)
    eng.add_particles(pos, ids=np.arange(len(pos), dtype=np.int64))
    eng.setup()
    ps0 = eng.particle_steps
    t0 = time.perf_counter()
    eng.run(args.steps)
    wall = time.perf_counter() - t0
    print(json.dumps({"wall": wall, "particle_steps": eng.particle_steps - ps0, "n": eng.n_inside,
                      "threads": eng.threads, "rebuilds": eng.rebuilds, "contacts": eng.contacts,
                      "max_overlap": eng.max_overlap, "ke": eng.kinetic_energy, "rss0_kb": rss0}))


def waited(cmd, cwd, env=None) -> tuple[str, int]:
    """Run cmd, return (stdout+stderr, peak RSS in kB of the process and its descendants)."""
    with tempfile.TemporaryFile(mode="w+") as out:
        proc = subprocess.Popen(cmd, cwd=cwd, env=env, stdout=out, stderr=subprocess.STDOUT)
        _, status, ru = os.wait4(proc.pid, 0)
        proc.returncode = os.waitstatus_to_exitcode(status)
        out.seek(0)
        text = out.read()
    if proc.returncode != 0:
        sys.exit(f"{' '.join(map(str, cmd))} failed ({proc.returncode}):\n{text[-3000:]}")
    return text, ru.ru_maxrss


def run_siloflow(work: Path, geo, steps: int, threads: int) -> dict:
    width, depth, fill, dt = geo
    cmd = [sys.executable, __file__, "--child", "--data", str(work / "data.silo"), "--steps", str(steps),
           "--threads", str(threads), "--width", repr(width), "--depth", repr(depth), "--fill", repr(fill),
           "--dt", repr(dt)]
    text, rss = waited(cmd, work)
    r = json.loads(text.strip().splitlines()[-1])
    r["rate"] = r["particle_steps"] / r["wall"]
    r["rss_kb"], r["own_kb"] = rss, rss - r["rss0_kb"]
    return r


def run_lammps(work: Path, lmp: str, n: int, ranks: int) -> dict:
    env = dict(os.environ, OMP_NUM_THREADS="1")
    text, rss = waited(["mpirun", "--allow-run-as-root", "-np", str(ranks), lmp, "-in", "in.silo", "-log", "none"],
                       work, env)
    m = re.search(r"Loop time of ([0-9.eE+-]+) on (\d+) procs for (\d+) steps with (\d+) atoms", text)
    if not m:
        sys.exit(f"no 'Loop time of' line in LAMMPS's output:\n{text[-3000:]}")
    loop, steps, atoms = float(m.group(1)), int(m.group(3)), int(m.group(4))
    mem = re.search(r"Per MPI rank memory allocation \(min/avg/max\) = ([0-9.]+) \| ([0-9.]+) \| ([0-9.]+) Mbytes", text)
    own_mb = float(mem.group(3)) * ranks if mem else float("nan")
    nb = re.search(r"Neighbor list builds = (\d+)", text)
    th = re.search(rf"^\s*{steps}\s+{atoms}\s+(\S+)\s+(\S+)\s*$", text, re.M)
    # mpirun's wait4 rusage reports the largest single rank's peak: x ranks for the job
    return {"wall": loop, "rate": n * steps / loop, "atoms": atoms, "rss_kb": rss * ranks,
            "own_kb": own_mb * 1024, "rebuilds": int(nb.group(1)) if nb else -1,
            "ke": float(th.group(1)) + float(th.group(2)) if th else float("nan")}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--steps", type=int, default=2000)
    p.add_argument("--sizes", default="20000,55000", help="particle counts, the largest fills 50 x 8 d")
    p.add_argument("--threads", default="1,2", help="siloflow threads = LAMMPS MPI ranks")
    p.add_argument("--dt", type=float, default=1e-4)
    p.add_argument("--quick", action="store_true", help="5,000 particles (20 x 8 d), 500 steps")
    p.add_argument("--repeat", type=int, default=1, help="runs of each code per row; the fastest is shown")
    p.add_argument("--keep", help="write the beds and decks here (default: a temporary folder)")
    # the timed child process
    p.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    p.add_argument("--data", help=argparse.SUPPRESS)
    p.add_argument("--width", type=float, help=argparse.SUPPRESS)
    p.add_argument("--depth", type=float, help=argparse.SUPPRESS)
    p.add_argument("--fill", type=float, help=argparse.SUPPRESS)
    args = p.parse_args()
    if args.child:
        args.threads = int(args.threads)
        return child_siloflow(args)

    width, depth = (20.0, 8.0) if args.quick else (WIDTH, DEPTH)
    sizes = [5000] if args.quick else sorted(int(float(s)) for s in args.sizes.split(","))
    steps = 500 if args.quick else args.steps
    threads = [int(t) for t in args.threads.split(",")]
    lmp = lammps.find_lmp()
    if lmp is None:
        sys.exit("no LAMMPS binary (apt-get install --no-install-recommends lammps, or SILOFLOW_LMP)")
    ver = subprocess.run([lmp, "-h"], capture_output=True, text=True).stdout
    ver = re.search(r"Large-scale Atomic/Molecular Massively Parallel Simulator - (.+?)\n", ver)
    print(f"machine: {platform.machine()}, {os.cpu_count()} cores, python {platform.python_version()}, "
          f"load {os.getloadavg()[0]:.2f}; LAMMPS {lmp} ({ver.group(1).strip() if ver else '?'})")

    fill = fill_for(max(sizes), width, depth)
    t0 = time.perf_counter()
    base = Path(args.keep) if args.keep else Path(tempfile.mkdtemp(prefix="dem-vs-lammps-"))
    cache = base / f"packing-{width:g}x{depth:g}x{fill:.3f}.npz"
    if cache.is_file():  # a --keep folder from an earlier run: the same seeded packing, not regenerated
        z = np.load(cache)
        pos, (sweeps, overlap, phi) = z["pos"], (int(z["sweeps"]), float(z["overlap"]), float(z["phi"]))
    else:
        pos, (sweeps, overlap, phi) = _engine.random_packing(dimension=3, width=width, depth=depth,
                                                             fill_height=fill, packing_fraction=PHI,
                                                             tolerance=0.01, max_sweeps=4000, seed=1)
        base.mkdir(parents=True, exist_ok=True)
        np.savez(cache, pos=pos, sweeps=sweeps, overlap=overlap, phi=phi)
    pos = pos[np.argsort(pos[:, 2], kind="stable")]
    print(f"packing: {len(pos)} spheres in {width:g} x {depth:g} d to {fill:.1f} d, phi {phi:.3f}, "
          f"max overlap {overlap:.4f} d, {sweeps} sweeps, {time.perf_counter() - t0:.0f} s")
    print(f"run: Hertz with history (dem-correlation-silo constants), closed floor, gravity, "
          f"{steps} steps at dt = {args.dt:g}; times exclude setup")
    print()
    hdr = (f"{'particles':>9} {'thr':>3} | {'siloflow Mps/s':>14} {'LAMMPS Mps/s':>12} {'ratio':>6} | "
           f"{'RSS B/particle silo / lmp':>26} | {'own arrays B/part. silo / lmp':>30} | rebuilds s/l")
    print(hdr)
    print("-" * len(hdr))
    rows = []
    for n in sizes:
        bed = pos[:n]
        top = float(bed[:, 2].max()) + 0.5
        geo = (width, depth, top, args.dt)
        scn = scenario(*geo)
        work = base / f"n{n}"
        work.mkdir(parents=True, exist_ok=True)
        state = lammps.BedState(bed, np.zeros_like(bed), np.zeros_like(bed),
                                f"random_packing phi {PHI}, seed 1, lowest {n}")
        (work / "data.silo").write_text(lammps.data_file(scn, state), encoding="ascii")
        (work / "in.silo").write_text(deck_without_dump(scn, steps), encoding="ascii")
        for t in threads:
            # alternate the two codes, keep each one's fastest of --repeat runs (the machine is shared)
            runs = [(run_siloflow(work, geo, steps, t), run_lammps(work, lmp, n, t)) for _ in range(args.repeat)]
            s = max((r[0] for r in runs), key=lambda r: r["rate"])
            lm = max((r[1] for r in runs), key=lambda r: r["rate"])
            assert s["threads"] == t, (s["threads"], t)
            assert s["n"] == n == lm["atoms"], (s["n"], n, lm["atoms"])
            row = {"n": n, "threads": t, "siloflow": s, "lammps": lm, "ratio": s["rate"] / lm["rate"],
                   "load": os.getloadavg()[0]}
            rows.append(row)
            all_s = " ".join(f"{r[0]['rate'] / 1e6:.2f}" for r in runs)
            all_l = " ".join(f"{r[1]['rate'] / 1e6:.2f}" for r in runs)
            print(f"{n:>9} {t:>3} | {s['rate'] / 1e6:>14.2f} {lm['rate'] / 1e6:>12.2f} {row['ratio']:>6.2f} | "
                  f"{s['rss_kb'] * 1024 / n:>12.0f} / {lm['rss_kb'] * 1024 / n:<11.0f} | "
                  f"{s['own_kb'] * 1024 / n:>14.0f} / {lm['own_kb'] * 1024 / n:<13.0f} | "
                  f"{s['rebuilds']}/{lm['rebuilds']}   (load {row['load']:.2f}; all runs: siloflow {all_s}, "
                  f"LAMMPS {all_l})", flush=True)
    print()
    print("siloflow after the run: " + "; ".join(
        f"{r['n']}/{r['threads']}t: {r['siloflow']['contacts']} contacts, max overlap "
        f"{r['siloflow']['max_overlap']:.4f} d, KE/particle {r['siloflow']['ke']:.4e} (LAMMPS ke + c_rke "
        f"{r['lammps']['ke']:.4e})" for r in rows))
    print(f"beds and decks in {base}")


if __name__ == "__main__":
    main()
