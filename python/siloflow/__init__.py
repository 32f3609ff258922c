"""siloflow: granular drainage from silos with the void, spot and DEM models, and the
measurements that compare them (mean flow, diffusion, mixing, correlations, packing).

Quick start::

    from siloflow.scenario import load_scenario
    from siloflow.run import run
    summary = run(load_scenario("void-silo"), "runs/void-silo")
"""

__version__ = "0.1.0"
