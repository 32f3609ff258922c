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
        else:
            self.sums.append(np.array(sums, dtype=np.float64))
            self.counts.append(np.array(counts, dtype=np.float64))
            self.filled = 1
        # Checked whenever the last chunk fills, not only when a chunk is opened: once chunks hold
        # two samples a new chunk is never full on opening, and the list grew without bound.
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
    """Standard error of the mean of per-block estimates (axis 0). Blocks whose estimate is NaN
    (no sample there) are left out; NaN where fewer than two blocks remain."""
    estimates = np.asarray(estimates, dtype=np.float64)
    finite = np.isfinite(estimates)
    n = finite.sum(axis=0)
    if estimates.shape[0] < 2:
        return np.full(estimates.shape[1:], np.nan)
    if finite.all():
        return np.std(estimates, axis=0, ddof=1) / np.sqrt(estimates.shape[0])
    with np.errstate(invalid="ignore", divide="ignore"):
        mean = np.where(finite, estimates, 0.0).sum(axis=0) / n
        sq = np.where(finite, (estimates - mean) ** 2, 0.0).sum(axis=0)
        err = np.sqrt(sq / (n - 1) / n)
    return np.where(n >= 2, err, np.nan)


class KeyedBlocks:
    """Like :class:`Blocks`, for binned samples that belong to an earlier moment than the one
    they arrive at: each sample carries an integer *key* >= 0 (e.g. the frame at which a
    particle's track began) and is added to the chunk of its key, so that blocks group whole
    tracks. Chunks hold ``per_chunk`` consecutive keys; when a key would need more than
    ``16 * blocks`` chunks, neighbours merge and ``per_chunk`` doubles. Storage is one dense
    ``(chunks, bins, *item)`` array; fill it with :func:`add_keyed`.
    """

    def __init__(self, blocks: int = 10):
        self.blocks = max(1, blocks)
        self.per_chunk = 1
        self.capacity = 16 * self.blocks
        self.sums = None      # (capacity, n_bins, width)
        self.counts = None    # (capacity, n_bins)
        self.item = None      # shape of one bin's sums
        self.n_chunks = 0     # chunks in use: 0 .. n_chunks - 1
        self.n_samples = 0

    @staticmethod
    def nbytes(blocks: int, n_bins: int, width: int) -> float:
        """The bytes of the sums and counts of ``n_bins`` bins of ``width`` numbers each."""
        return 16.0 * max(1, blocks) * n_bins * (width + 1) * 8

    def _setup(self, n_bins: int, item: tuple[int, ...]) -> None:
        self.item = tuple(item)
        self.sums = np.zeros((self.capacity, n_bins, int(np.prod(item))))
        self.counts = np.zeros((self.capacity, n_bins))

    def _merge(self) -> None:
        half = self.capacity // 2
        self.sums[:half] = self.sums[0::2] + self.sums[1::2]
        self.sums[half:] = 0.0
        self.counts[:half] = self.counts[0::2] + self.counts[1::2]
        self.counts[half:] = 0.0
        self.per_chunk *= 2
        self.n_chunks = (self.n_chunks + 1) // 2

    def _shaped(self, sums: np.ndarray) -> np.ndarray:
        return sums.reshape(sums.shape[:-1] + self.item)

    def total(self) -> tuple[np.ndarray, np.ndarray]:
        """Sums ``(n_bins, *item)`` and counts ``(n_bins,)`` over every chunk."""
        if self.sums is None:
            raise ValueError("no samples")
        return self._shaped(self.sums[:self.n_chunks].sum(axis=0)), self.counts[:self.n_chunks].sum(axis=0)

    def grouped(self) -> tuple[np.ndarray, np.ndarray]:
        """Sums and counts of (up to) ``blocks`` blocks of consecutive chunks, on axis 0."""
        if self.sums is None:
            raise ValueError("no samples")
        n = max(self.n_chunks, 1)
        groups = np.array_split(np.arange(n), min(self.blocks, n))
        s = np.array([self.sums[g].sum(axis=0) for g in groups])
        c = np.array([self.counts[g].sum(axis=0) for g in groups])
        return self._shaped(s), c


def add_keyed(acc: KeyedBlocks, keys: np.ndarray, bins: np.ndarray, n_bins: int, values: np.ndarray,
              *, item=None, count=None) -> None:
    """Add the rows of ``values`` (one per sample) to bin ``bins`` of the chunk of ``keys``.

    ``item`` is the shape of one row (default: flat); the count a row adds is ``count(row
    sums)`` over rows summed per (chunk, bin) if given (e.g. a moment matrix's [0, 0]), else 1.
    """
    width = int(np.prod(values.shape[1:])) if values.ndim > 1 else 1
    values = values.reshape(values.shape[0], width)
    if acc.sums is None:
        acc._setup(n_bins, item if item is not None else (width,))
    acc.n_samples += 1
    acc.n_chunks = max(acc.n_chunks, 1)
    if not len(values):
        return
    keys = np.asarray(keys, dtype=np.int64)
    while int(keys.max()) // acc.per_chunk >= acc.capacity:
        acc._merge()
    chunk = keys // acc.per_chunk
    comp = chunk * n_bins + np.asarray(bins, dtype=np.int64)
    order = np.argsort(comp, kind="stable")
    comp = comp[order]
    starts = np.flatnonzero(np.r_[True, comp[1:] != comp[:-1]])
    sums = np.add.reduceat(values[order], starts, axis=0)
    where = comp[starts]
    flat = acc.sums.reshape(acc.capacity * n_bins, width)
    flat[where] += sums
    counts = count(sums) if count else np.diff(np.r_[starts, len(comp)]).astype(np.float64)
    acc.counts.reshape(-1)[where] += counts
    acc.n_chunks = max(acc.n_chunks, int(chunk.max()) + 1)
