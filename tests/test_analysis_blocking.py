"""The block accumulator behind the analyses' error bars (analysis/blocking.py): the samples of a
trajectory of unknown length go into at most 2 x 8 x blocks partial sums (neighbours merge
pairwise when there would be more), so memory stays bounded while the sums stay exact and each
block is a run of consecutive samples."""

import numpy as np

from siloflow.analysis.blocking import Blocks


def test_blocks_memory_stays_bounded_and_sums_exact():
    # Neighbours merge whenever the sums outgrow the bound, not only the first time: otherwise
    # 5000 samples would keep 2500 partial sums instead of at most 16 x blocks.
    acc = Blocks(10)
    n = 5000
    for i in range(n):
        acc.add(np.array([float(i)]), np.array([1.0]))
        assert len(acc.sums) <= 16 * 10 + 1
    sums, counts = acc.total()
    assert sums[0] == n * (n - 1) / 2 and counts[0] == n
    s, c = acc.grouped()
    assert c.sum() == n and len(c) == 10
    # blocks stay consecutive: each block's samples are one run of indices
    starts = np.concatenate([[0], np.cumsum(c[:, 0])[:-1]])
    for (bs,), (bc,), a in zip(s, c, starts):
        assert bs == sum(range(int(a), int(a + bc)))
