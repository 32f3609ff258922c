"""Reading and writing particles: the trajectory protocol and its formats (H5MD, LAMMPS text
dumps, VTK), opening any source for analysis, and whole-or-nothing file writes.

    >>> from siloflow.io import Frame
    >>> import numpy as np
    >>> f = Frame(step=0, time=0.0, positions=np.array([[0.0, 1.0], [np.nan, np.nan]]),
    ...           ids=np.array([1, 2]), species=np.array([0, 0]), box=np.array([[-5, 5], [0, 10]]))
    >>> f.dimension, int(f.present.sum())
    (2, 1)
"""

from siloflow.io.source import Geometry, Source, Units, open_source
from siloflow.io.trajectory import Frame, Trajectory, frame_times, open_trajectory

__all__ = ["Frame", "Geometry", "Source", "Trajectory", "Units", "frame_times", "open_source",
           "open_trajectory"]
