"""Running a scenario: the run loop (snapshots, trajectory, log, summary), checkpoints and
``--resume``, and the run directory.

    >>> from siloflow.scenario import load_scenario
    >>> from siloflow.run import run
    >>> summary = run(load_scenario("void-quick"), "runs/quick", force=True)   # doctest: +SKIP
"""

from siloflow.run.loop import (RUN_MARKER, SUMMARY, finished_summary, frames, prepare_out_dir, restore_out_dir, run,
                               run_or_reuse, set_aside_out_dir, snapshot_times, steady_rate)

__all__ = ["RUN_MARKER", "SUMMARY", "finished_summary", "frames", "prepare_out_dir", "restore_out_dir", "run",
           "run_or_reuse", "set_aside_out_dir", "snapshot_times", "steady_rate"]
