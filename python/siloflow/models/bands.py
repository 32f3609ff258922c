"""Colour bands by initial height: the species every model writes, for mixing pictures."""

import numpy as np


def assign_bands(z: np.ndarray, top: float, count: int) -> np.ndarray:
    """Band index 0..count-1 of each initial height, in equal slices of ``[0, top]``."""
    band = np.floor(np.asarray(z) / top * count).astype(np.int64)
    return np.clip(band, 0, count - 1).astype(np.int32)
