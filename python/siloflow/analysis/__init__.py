"""Measurements shared by every model (SPEC.md §5), each a class in the freud style:
configure in the constructor, ``compute(trajectory)`` (frames one at a time, bounded memory),
then read properties; every number comes with a block-average error.

==========================  ============================================  =========
class                       measures                                      SPEC.md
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

``compute_all(analyses, trajectory)`` runs several in one pass over the frames.
"""

from .base import FrameAnalysis, compute_all
from .correlation import VelocityCorrelation
from .diffusion import Diffusion, collapse
from .discharge import Discharge, discharge_from_counts
from .mean_field import MeanField
from .neighbours import NeighbourPersistence
from .packing import Packing
from .velocity_profile import VelocityProfile
from .window import Window

__all__ = ["FrameAnalysis", "compute_all", "VelocityProfile", "Discharge", "discharge_from_counts",
           "MeanField", "VelocityCorrelation", "Diffusion", "collapse", "NeighbourPersistence",
           "Packing", "Window"]
