"""Measurements shared by every model (docs/measurements.md §5), each a class in the freud style:
configure in the constructor, ``compute(trajectory)`` (frames one at a time, bounded memory),
then read properties; every number comes with a block-average error.

==========================  ============================================  =========
class                       measures                                      docs/physics.md
==========================  ============================================  =========
``VelocityProfile``         downward velocity against x at heights        §5.1
``Discharge``               particles out per tau                         §5.1
``MeanField``               mean velocity on a 1 d grid, mirror-folded,   §5.2
                            interpolated anywhere (``at``)
``VelocityCorrelation``     C(r) of the velocity fluctuation in a test    §5.3
                            square, wall or bulk slice
``Diffusion``               lateral variance against distance dropped,    §5.4
                            b_p and Pe; ``collapse`` across flow rates
``NeighbourPersistence``    fraction of initial neighbours kept           §5.5
``Packing``                 nearest neighbours, overlaps, packing         §5.6
                            fraction, g(r), by time and region
==========================  ============================================  =========

``compute_all(analyses, trajectory)`` runs several in one pass over the frames;
``measure(source, Options())`` runs all of them on one trajectory (what ``siloflow analyze`` does).
Each class checks its parameters when constructed: a value it cannot use raises
``ParameterError`` (a ``ValueError``) naming the class, the parameter and the value
(:mod:`siloflow.analysis.checks`, shared with ``siloflow analyze``'s option checks).
"""

from siloflow.analysis.base import FrameAnalysis, compute_all
from siloflow.analysis.checks import ParameterError
from siloflow.analysis.correlation import VelocityCorrelation
from siloflow.analysis.diffusion import Diffusion, collapse
from siloflow.analysis.discharge import Discharge, discharge_from_counts
from siloflow.analysis.mean_field import MeanField
from siloflow.analysis.neighbours import NeighbourPersistence
from siloflow.analysis.packing import Packing
from siloflow.analysis.suite import ALL, Options, Results, check_options, measure
from siloflow.analysis.velocity_profile import VelocityProfile
from siloflow.analysis.window import Window

__all__ = ["FrameAnalysis", "compute_all", "VelocityProfile", "Discharge", "discharge_from_counts",
           "MeanField", "VelocityCorrelation", "Diffusion", "collapse", "NeighbourPersistence",
           "Packing", "Window", "ALL", "Options", "Results", "check_options", "measure", "ParameterError"]
