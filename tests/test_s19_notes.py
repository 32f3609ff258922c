"""Session 19, notes earlier audits asked for: g(r) with few or no centres says so (a narrow silo's
g(r) rested on a handful of particles, or none, with nothing in the report); a void or spot run
through an orifice narrower than a particle warns that it drains all the same."""

import json
from types import SimpleNamespace

import numpy as np

from siloflow.cli import main
from siloflow.report.analyze import FEW_G_CENTRES, few_g_centres


def _packing(per_frame, frames=10):
    return SimpleNamespace(packing=SimpleNamespace(g_centres_per_frame=per_frame, g_edges=np.array([0.025, 2.975]),
                                                   times=np.arange(frames)))


def test_g_of_r_with_few_or_no_centres_says_so(tmp_path, capsys):
    assert few_g_centres(_packing(float(FEW_G_CENTRES))) == [] and few_g_centres(SimpleNamespace(packing=None)) == []
    assert "rests on 12 centres a frame" in few_g_centres(_packing(12.0))[0]
    assert few_g_centres(_packing(1.0, 5))[0].startswith("g(r)'s peaks not given: 5 centres in all frames")
    # a void silo 5 d wide: no particle is 3 d from both ends of the bulk region in x
    out = tmp_path / "v"
    assert main(["run", "void-quick", "--set", "container.width=5", "--set", "orifice.width=2", "--out", str(out),
                 "--quiet", "--no-figures"]) == 0
    assert main(["analyze", str(out), "--quiet", "--no-figures"]) == 0
    notes = json.loads((out / "analysis.json").read_text())["notes"]
    assert any(n.startswith("g(r) not measured: no particle lies at least r_max") for n in notes), notes
    assert "g(r) not measured" in capsys.readouterr().out


def test_a_void_orifice_narrower_than_a_particle_warns(tmp_path, capsys):
    assert main(["run", "void-quick", "--set", "orifice.width=0.5", "--out", str(tmp_path / "v"), "--quiet",
                 "--no-figures"]) == 0
    err = capsys.readouterr().err
    assert "orifice.width = 0.5 d is narrower than a particle" in err and "void model drains" in err
    assert main(["run", "void-quick", "--out", str(tmp_path / "w"), "--quiet", "--no-figures"]) == 0
    assert "narrower" not in capsys.readouterr().err
