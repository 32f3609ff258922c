"""How much one spot run's b and b_p scatter between seeds: the pass-1 spot run of a finished
comparison (``DIR/spot``), rerun unchanged over seeds 1..N as one sweep (report.refine.seed_sweep)
and measured with the comparison's options. docs/calibration.md §6.7 cites it for the demo.

    .venv/bin/python benchmarks/spot_seed_scatter.py runs/demo --seeds 4 --out /tmp/scatter
"""

import argparse
import json
import math
from pathlib import Path

from siloflow.io import open_source
from siloflow.report.compare import comparison_options, measure_run
from siloflow.report.refine import seed_mean, seed_sweep
from siloflow.report.table import run_figures
from siloflow.scenario import load_scenario


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    ap.add_argument("compare_dir", type=Path)
    ap.add_argument("--seeds", type=int, default=4)
    ap.add_argument("--out", type=Path, required=True)
    a = ap.parse_args()
    d = json.loads((a.compare_dir / "compare.json").read_text())
    g = d["geometry"]
    probe = open_source(d["reference"])
    opts = comparison_options(g["fill_height"], g["width"], g["orifice_width"]).resolved(
        probe.geometry, len(probe.trajectory))
    base = a.compare_dir / "spot" / "scenario.toml"
    settings = {}
    start = load_scenario(str(base)).particles.from_
    if start:
        path, at, frame = start.partition("@")
        settings["particles.from"] = str(Path(path).resolve()) + at + frame
    res = seed_sweep(base, settings, a.out, a.seeds)
    figs = [run_figures(measure_run(n, a.out / "variants" / n, opts, False), None) for n in res.table["variant"]]
    for key in ("b", "b_p"):
        values = [f[key] for f in figs]
        m = seed_mean(values)
        print(f"{key}: per seed {', '.join(v.text() for v in values)}; mean {m.text()} "
              f"(reference {d['models']['dem'][key]['value']:.3g}, pass 1 {d['models']['spot'][key]['value']:.3g}); "
              f"seed std {m.error * math.sqrt(len(values)):.2g}")


if __name__ == "__main__":
    main()
