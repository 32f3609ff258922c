"""NeighbourPersistence on crystals whose neighbours are known."""

import numpy as np
import pytest

from siloflow.analysis import NeighbourPersistence, Window
from analysis_synthetic import fcc_lattice, frame, hex_lattice

WINDOW = (10.0, 30.0)


def sliding(lattice, speed, n_frames, shear=0.0, boundary=0.25, dimension=2):
    """A crystal falling ``speed`` d per frame; below the window's top, particles right of
    ``x = boundary`` fall ``1 + shear`` times faster (a slip plane inside the window only, so
    the crystal is intact where particles enter, and at the first frame)."""
    box = np.array([[-20.0, 20.0]] + ([[-10.0, 10.0]] if dimension == 3 else []) + [[0.0, 80.0]])
    top = WINDOW[1]
    right = lattice[:, 0] > boundary
    frames = []
    for k in range(n_frames):
        t = float(k)
        z = lattice[:, -1] - speed * t
        # Time spent below the top of the window since the first frame, for the faster side.
        below = np.clip(np.minimum(top, lattice[:, -1]) - z, 0.0, None) / speed
        z = np.where(right, z - shear * speed * below, z)
        pos = lattice.copy()
        pos[:, -1] = z
        frames.append(frame(k, t, pos, box))
    return frames


@pytest.mark.parametrize("dimension", [2, 3])
def test_a_crystal_falling_as_a_block_keeps_every_neighbour(dimension):
    if dimension == 2:
        lattice = hex_lattice(30.0, 110.0) + [0.0, -19.0]
        want = 6
    else:
        lattice = fcc_lattice(12, 12, 60) - [8.0, 8.0, 19.0]
        lattice = lattice[(np.abs(lattice[:, 0]) < 6) & (np.abs(lattice[:, 1]) < 6)]
        want = 12
    # The crystal extends beyond the window on every side for the whole run, so every particle
    # that enters it has a full shell of neighbours.
    frames = sliding(lattice, 0.3, 150 if dimension == 2 else 100, dimension=dimension)
    x = (-4.0, 4.0)
    y = (-3.0, 3.0) if dimension == 3 else None
    nb = NeighbourPersistence(WINDOW, x_range=x, y_range=y).compute(frames)
    assert nb.initial_neighbours == pytest.approx(want)
    assert nb.kept == 1.0 and nb.crossings > 50
    assert np.all(nb.fraction[nb.samples > 0] == 1.0)


def test_a_slip_plane_loses_the_neighbours_across_it():
    # Rows of the triangular lattice are horizontal; a vertical slip plane at x = 0.25 inside the
    # window separates x <= 0 from x >= 0.5. A particle at x = 0 or 0.5 has three of its six
    # neighbours across the plane, one at x = -0.5 or 1 has one; every other particle none.
    lattice = hex_lattice(30.0, 120.0) + [0.0, -19.0]
    frames = sliding(lattice, 0.1, 400, shear=0.15)
    nb = NeighbourPersistence(WINDOW, x_range=(-3.2, 3.2)).compute(frames)
    # Expected kept fraction, by row parity, of the particles in the window's x range.
    kept = []
    for xs in (np.arange(-3.0, 3.01, 1.0), np.arange(-2.5, 3.01, 1.0)):
        f = np.ones(len(xs))
        f[np.isclose(xs, 0.0) | np.isclose(xs, 0.5)] = 0.5
        f[np.isclose(xs, -0.5) | np.isclose(xs, 1.0)] = 5 / 6
        kept.append(f)
    want = np.mean(np.concatenate(kept))   # both parities cross in equal numbers
    assert nb.kept == pytest.approx(want, abs=0.02)
    assert nb.initial_neighbours == pytest.approx(6.0)
    # The loss grows with the distance dropped, to the crossing value at the bottom.
    assert nb.fraction[0] > 0.99 and np.all(np.diff(nb.fraction) < 0.005)
    assert nb.fraction[-1] == pytest.approx(want, abs=0.02)


def test_lost_particles_shuffled_rows_and_empty_window():
    lattice = hex_lattice(20.0, 80.0) + [0.0, -19.0]
    frames = sliding(lattice, 0.3, 60)
    rng = np.random.default_rng(0)
    for f in frames:       # rows in a different order every frame, as in LAMMPS dumps
        order = rng.permutation(len(f.ids))
        f.positions, f.ids, f.species = f.positions[order], f.ids[order], f.species[order]
    # Particles that leave the container (NaN) count as lost neighbours.
    p40 = frames[40].positions
    gone = frames[40].ids[(np.abs(p40[:, 0]) < 5) & (np.abs(p40[:, 1] - 15) < 3)][:5]
    for f in frames[40:]:
        f.positions[np.isin(f.ids, gone)] = np.nan
    nb = NeighbourPersistence(Window(z=WINDOW, x=(-6.0, 6.0)), min_drop=5.0).compute(frames)
    assert 5.9 < nb.initial_neighbours <= 6.0   # fewer where a neighbour had already left
    assert 0.95 < nb.kept < 1.0
    empty = NeighbourPersistence((200.0, 300.0)).compute(frames)
    assert empty.tracks == 0 and np.isnan(empty.kept) and empty.crossings == 0
