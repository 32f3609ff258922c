"""Session 20: API defaults an independent check would trip over."""

import numpy as np

from siloflow.analysis.diffusion import Diffusion
from siloflow.io.h5md import H5MDTrajectory
from siloflow.run import run
from siloflow.scenario import load_scenario


def test_diffusion_chooses_the_detrend_of_the_model_that_wrote_the_trajectory(tmp_path):
    """``Diffusion()`` on a void run's trajectory detrends as the analysis suite does ("linear":
    the "flow" fit puts the lattice's b_p at ~1.5 b, docs/measurements.md §5.4), and keeps "flow"
    where the model is not known (frames without a file, dumps)."""
    out = tmp_path / "void"
    run(load_scenario("void-quick", ["run.duration=20"]), out, progress=False)
    traj = H5MDTrajectory(out / "trajectory.h5")
    assert traj.model == "void"
    auto = Diffusion((5.0, 15.0)).compute(traj)
    linear = Diffusion((5.0, 15.0), detrend="linear").compute(traj)
    assert auto.detrend == "linear" and auto.b_p == linear.b_p
    assert Diffusion((5.0, 15.0)).compute(list(traj)).detrend == "flow"
    # the lattice's b = 0.144 d (docs/physics.md §2.3), within the measurement's error
    assert abs(auto.b_p - 0.144) < 4 * auto.b_p_err + 0.02, (auto.b_p, auto.b_p_err)
    assert np.isfinite(auto.b_p_err)
