"""Error bars from consecutive blocks of samples, in bounded memory.

Samples (per-frame sums of some quantity, and the counts they came from) arrive one by one from
a trajectory of unknown length. ``Blocks`` keeps at most ``2 * 8 * blocks`` partial sums: when
it has too many it merges neighbours pairwise and doubles the samples per chunk, so the chunks
stay consecutive and equally sized (but the last), ready to be grouped into ``blocks`` blocks.
"""

from __future__ import annotations

import numpy as np


class Blocks:
    def __init__(self, blocks: int = 10):
        self.blocks = max(1, blocks)
        self.sums: list[np.ndarray] = []
        self.counts: list[np.ndarray] = []
        self.per_chunk = 1   # samples per full chunk
        self.filled = 0      # samples in the last chunk
        self.n_samples = 0

    def add(self, sums: np.ndarray, counts: np.ndarray) -> None:
        self.n_samples += 1
        if self.sums and self.filled < self.per_chunk:
            self.sums[-1] = self.sums[-1] + sums
            self.counts[-1] = self.counts[-1] + counts
            self.filled += 1
            return
        self.sums.append(np.array(sums, dtype=np.float64))
        self.counts.append(np.array(counts, dtype=np.float64))
        self.filled = 1
        if len(self.sums) > 16 * self.blocks and self.filled == self.per_chunk:
            self._merge()

    def _merge(self) -> None:
        pairs = range(0, len(self.sums) - 1, 2)
        self.sums = [self.sums[i] + self.sums[i + 1] for i in pairs] + self.sums[len(pairs) * 2:]
        self.counts = [self.counts[i] + self.counts[i + 1] for i in pairs] + self.counts[len(pairs) * 2:]
        self.per_chunk *= 2
        self.filled = self.per_chunk if len(self.sums) * self.per_chunk <= self.n_samples else \
            self.n_samples - (len(self.sums) - 1) * self.per_chunk

    def total(self) -> tuple[np.ndarray, np.ndarray]:
        return np.sum(self.sums, axis=0), np.sum(self.counts, axis=0)

    def grouped(self) -> tuple[np.ndarray, np.ndarray]:
        """Sums and counts of (up to) ``blocks`` consecutive blocks, stacked on axis 0."""
        if not self.sums:
            raise ValueError("no samples")
        groups = np.array_split(np.arange(len(self.sums)), min(self.blocks, len(self.sums)))
        s = np.array([np.sum([self.sums[i] for i in g], axis=0) for g in groups])
        c = np.array([np.sum([self.counts[i] for i in g], axis=0) for g in groups])
        return s, c


def block_error(estimates: np.ndarray) -> np.ndarray:
    """Standard error of the mean of per-block estimates (axis 0); NaN with one block."""
    n = estimates.shape[0]
    if n < 2:
        return np.full(estimates.shape[1:], np.nan)
    return np.std(estimates, axis=0, ddof=1) / np.sqrt(n)
