"""Start-up of `siloflow run` on the LAMMPS-settled 20,000-sphere bed (issue 12: under 1 s from
the command to the first step): the run's own `startup_s` (process start to the first step, from
/proc) and the process's CPU time, for a run of two steps. CPU time is what start-up costs on an
idle core; the wall time also holds the wait for a core on a loaded machine.

    .venv/bin/python benchmarks/startup.py [--bed PATH] [--repeats 5]
"""

import argparse
import json
import lzma
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from machine import describe  # benchmarks/machine.py

BED = Path(__file__).resolve().parents[1] / "beds" / "settled_20k.data.xz"
SCENARIO = """name = "startup"
model = "dem"
[container]
width = 50.0
depth = 8.0
fill_height = 45.0
[orifice]
shape = "circle"
width = 8.0
[run]
duration = 0.0002
snapshot_interval = 0.0001
reinsert = true
reinsert_height = 60.0
[particles]
from = "{bed}"
"""


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("--bed", default=str(BED))
    p.add_argument("--repeats", type=int, default=5)
    args = p.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        bed = Path(tmp) / "bed.data"
        bed.write_bytes(lzma.open(args.bed).read() if args.bed.endswith(".xz") else Path(args.bed).read_bytes())
        scn = Path(tmp) / "startup.toml"
        scn.write_text(SCENARIO.format(bed=bed))
        exe = Path(sys.executable).with_name("siloflow")
        print(f"machine: {describe()}, load {os.getloadavg()[0]:.1f}")
        for k in range(args.repeats):
            before = resource.getrusage(resource.RUSAGE_CHILDREN)
            t0 = time.perf_counter()
            subprocess.run([str(exe), "run", str(scn), "--out", f"{tmp}/run", "--force", "--quiet",
                            "--no-figures", "--threads", "1"], check=True, stdout=subprocess.DEVNULL)
            wall = time.perf_counter() - t0
            after = resource.getrusage(resource.RUSAGE_CHILDREN)
            cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
            startup = json.loads(Path(f"{tmp}/run/summary.json").read_text())["startup_s"]
            print(f"run {k + 1}: startup_s {startup:.2f} (to the first step), whole process: "
                  f"{cpu:.2f} s CPU, {wall:.2f} s wall")


if __name__ == "__main__":
    main()
