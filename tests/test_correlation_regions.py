"""VelocityCorrelation over the test regions of Fig. 2-7 / 2-8 (docs/measurements.md §5.3).

The combined spot-model curve is one fit to the regions' inverse-variance averaged C(r), with
failed, overlapping and outlying regions left out and named, so that one odd region cannot move
it (the plain mean of the regions' fits can). The chapter's 16 d test squares are fitted to the
container, moved clear or shrunk, so that distinct regions hold distinct particles.
"""

from __future__ import annotations

import warnings

import numpy as np
import pytest

from siloflow.analysis import VelocityCorrelation
from siloflow.analysis.correlation import (MIN_SIDE, combined_spot_fit, fit_test_squares, shared_fraction,
                                          squares_overlap)
from analysis_synthetic import frame, spot_field


R = 2.5


def zoned_frames(n_frames=24, seed=7):
    """2D frames in a wide box whose velocity field is a spot field of radius 2.5 d for x < 4
    and of radius 7 d for x >= 14 (the outlier's zone): C(r) of a test square is the spot
    formula of its zone's radius (analysis_synthetic.spot_field)."""
    rng = np.random.default_rng(seed)
    lo, hi = np.array([-60.0, 0.0]), np.array([60.0, 20.0])
    box = np.array([[-61.0, 61.0], [0.0, 40.0]])
    frames = []
    for k in range(n_frames):
        pos = rng.uniform(lo, hi, size=(rng.poisson(2.0 * np.prod(hi - lo)), 2))
        vel = np.zeros_like(pos)
        near, far = pos[:, 0] < 4.0, pos[:, 0] >= 14.0
        vel[near, 0] = spot_field(pos[near], R, 6.0 / (np.pi * R * R), rng, [-60.0, 0.0], [4.0, 20.0])
        vel[far, 0] = spot_field(pos[far], 7.0, 6.0 / (np.pi * 49.0), rng, [14.0, 0.0], [60.0, 20.0])
        vel[:, 1] = rng.normal(size=len(pos))
        frames.append(frame(k, float(k), pos, box, velocities=vel))
    return frames


@pytest.fixture(scope="module")
def regions():
    frames = zoned_frames()
    centres = [(-48.0, 10.0), (-28.0, 10.0), (-8.0, 10.0), (36.0, 10.0), (-28.0, 10.0), (0.0, 30.0)]
    # the last two: the second one again (the same particles), and a square with no particle
    vcs = [VelocityCorrelation(c, side=16.0, subtract="none", blocks=24) for c in centres]
    from siloflow.analysis.base import compute_all
    compute_all(vcs, frames)
    return vcs


def test_one_outlier_does_not_move_the_combined_curve(regions):
    """Three squares in the 2.5 d field, one in the 7 d field: the plain mean of the four fits
    sits far from 2.5 d; the combined fit leaves the outlier out, says so, and
    lands on 2.5 d. A square repeating another and an empty one are left out with their reasons."""
    fits = [vc.fit_spot_radius(2) for vc in regions[:4]]
    for f in fits[:3]:
        assert abs(f.radius - R) < 4 * f.radius_err, f
    assert fits[3].radius > 5.0, fits[3]
    plain = np.mean([f.radius for f in fits])
    combined = combined_spot_fit(regions, 2)
    assert combined.used == (0, 1, 2)
    assert "outlier" in combined.left_out[3]
    assert "shares 100 % of its particles" in combined.left_out[4] and "(-28, 10)" in combined.left_out[4]
    assert "failed" in combined.left_out[5]
    assert np.isfinite(combined.radius_err) and 0 < combined.radius_err < 0.1
    assert abs(combined.radius - R) < 4 * combined.radius_err, combined
    assert abs(combined.amplitude - 1.0) < 4 * combined.amplitude_err, combined
    assert abs(plain - R) > 10 * combined.radius_err            # the plain mean is off
    # the combined data are the inverse-variance mean of the three regions' C(r)
    w = np.array([1 / vc.C_err ** 2 for vc in regions[:3]])
    c = np.sum(w * np.array([vc.C for vc in regions[:3]]), axis=0) / w.sum(axis=0)
    ok = np.isfinite(c)
    np.testing.assert_allclose(combined.C[ok], c[ok], rtol=1e-12)
    # Without the outlier test the outlier's small errors would pull the fit off 2.5 d.
    pulled = combined_spot_fit(regions[:4], 2, outlier_sigmas=np.inf)
    assert pulled.used == (0, 1, 2, 3) and abs(pulled.radius - R) > 4 * combined.radius_err


def test_the_figure_names_the_combined_fit_and_what_it_left_out(regions, tmp_path):
    from siloflow.plot.analyses import correlation_figure, draw_correlation
    from siloflow.plot.style import pyplot

    items = [(f"square {k}", vc) for k, vc in enumerate(regions[:4])]
    plt = pyplot()
    fig, ax = plt.subplots()
    draw_correlation(ax, items, 2)
    labels = [t.get_text() for t in ax.get_legend().get_texts()]
    plt.close(fig)
    fit = next(t for t in labels if t.startswith("A C_spot"))
    assert "one fit to the 3 regions' C(r)" in fit and "mean of" not in fit
    assert any(t.startswith("left out of the fit:\nsquare 3: an outlier") for t in labels), labels
    path = correlation_figure([("2D", items)], tmp_path / "c.png", dimension=2, notes=["a note on the squares"])
    assert path.exists() and path.stat().st_size > 0


def _disjoint_inside(sq, x_range, z_range):
    h = sq.side / 2
    for k, (x, z) in enumerate(sq.centres):
        assert x_range[0] - 1e-9 <= x - h and x + h <= x_range[1] + 1e-9, (x, sq)
        assert z_range[0] - 1e-9 <= z - h and z + h <= z_range[1] + 1e-9, (z, sq)
        for x2, z2 in sq.centres[k + 1:]:
            assert max(abs(x - x2), abs(z - z2)) >= sq.side - 1e-9, sq


def chapter_places(width, fill):
    """The chapter's test squares scaled to a container (x_c = 0, floor at 0), before fitting."""
    return [(0.0, round(0.8 * fill, 1)), (round(0.28 * width, 1), round(0.8 * fill, 1)), (0.0, round(0.29 * fill, 1))]


def resolved_squares(width, fill):
    from siloflow.analysis import Options
    from siloflow.io.source import Geometry

    geo = Geometry(dimension=3, width=width, fill_height=fill, depth=8.0, x_centre=0.0, y_centre=0.0, z_floor=0.0)
    o = Options().resolved(geo)
    return o.regions, o.side, o.region_notes


def test_the_analysis_defaults_fit_squares_apart_only_where_they_mostly_share_particles():
    """The chapter's own silo keeps the chapter's squares (they share a 2 d strip); demo-silo's
    26 x 30 d gets three 8.5 d squares apart, and says so in the notes."""
    assert resolved_squares(50.0, 110.0) == ([(0.0, 88.0), (14.0, 88.0), (0.0, 31.9)], 16.0, [])
    regions, side, notes = resolved_squares(26.0, 30.0)
    sq = fit_test_squares(chapter_places(26.0, 30.0), 16.0, (-13.0, 13.0), (0.0, 30.0))
    assert side == sq.side == 8.5 and regions == [(round(x, 1), round(z, 1)) for x, z in sq.centres] and notes == sq.notes
    assert any("test squares of 8.5 d, not 16 d" in n for n in notes)


def test_chapter_silo_keeps_16_d_squares_moved_clear():
    places = chapter_places(50.0, 110.0)
    assert places == [(0.0, 88.0), (14.0, 88.0), (0.0, 31.9)]
    sq = fit_test_squares(places, 16.0, (-25.0, 25.0), (0.0, 110.0))
    assert sq.side == 16.0 and sq.kept == (0, 1, 2)
    assert sq.centres == [(0.0, 88.0), (16.0, 88.0), (0.0, 31.9)]
    assert sq.notes == ["the test square at (14, 88) moved to (16, 88): inside the container and clear of the others"]
    _disjoint_inside(sq, (-25.0, 25.0), (0.0, 110.0))


@pytest.mark.parametrize("width, fill, side, kept", [(26.0, 30.0, 8.5, 3), (10.0, 16.0, 8.0, 2), (30.0, 40.0, 10.0, 3),
                                                     (12.0, 100.0, 4.0, 3)])
def test_narrow_silo_gets_scaled_squares_with_distinct_particles(width, fill, side, kept):
    """demo-silo, dem-quick, void-quick's and a tall thin silo: the 16 d squares shrink (and a
    third is left out where none of 4 d fits beside the others: all three are kept while they
    fit at 4 d) until no two overlap; then no particle of a filled silo lies in two regions."""
    places = chapter_places(width, fill)
    xr, zr = (-width / 2, width / 2), (0.0, fill)
    sq = fit_test_squares(places, 16.0, xr, zr)
    assert sq.side == side and len(sq.centres) == kept, sq
    assert any(f"test squares of {side:g} d, not 16 d" in n for n in sq.notes)
    assert (kept < 3) == any(n.startswith("left out the test square") for n in sq.notes)
    _disjoint_inside(sq, xr, zr)
    rng = np.random.default_rng(3)
    pos = rng.uniform([xr[0], zr[0]], [xr[1], zr[1]], size=(int(2 * width * fill), 2))
    masks = [VelocityCorrelation(c, side=sq.side).region_mask(pos) for c in sq.centres]
    assert all(m.sum() > 0.5 * 2 * sq.side ** 2 for m in masks)
    assert np.all(np.sum(masks, axis=0) <= 1)
    for i, a in enumerate(sq.centres):
        for b in sq.centres[i + 1:]:
            assert not squares_overlap(VelocityCorrelation(a, side=sq.side), VelocityCorrelation(b, side=sq.side))
    # The squares asked for, unfitted, share particles, and the combined fit would keep only
    # one of a pair sharing most of them.
    old = [VelocityCorrelation(c, side=16.0).region_mask(pos) for c in places]
    assert np.any(np.sum(old, axis=0) > 1)
    shared = [shared_fraction(VelocityCorrelation(a, side=16.0), VelocityCorrelation(b, side=16.0))
              for i, a in enumerate(places) for b in places[i + 1:]]
    assert max(shared) > (0.5 if width <= 26 else 0.4)


def test_silo_too_small_for_one_square_says_so():
    sq = fit_test_squares(chapter_places(3.0, 50.0), 16.0, (-1.5, 1.5), (0.0, 50.0))
    assert sq.side == 3.0 and len(sq.centres) == 1 and sq.side < MIN_SIDE
    assert "too small for even one test square of 4 d" in sq.notes[0]
    _disjoint_inside(sq, (-1.5, 1.5), (0.0, 50.0))


def test_chapter_figure_of_a_narrow_silo(tmp_path, capsys):
    """`siloflow figures --only fig2-7` on a 10 d wide void run: two 8 d squares, the note
    under the figure, the third square's absence warned about on the terminal."""
    from siloflow.cli import main
    from siloflow.plot.chapter import chapter_figures

    run = tmp_path / "narrow"
    assert main(["run", "void-quick", "--out", str(run), "--quiet", "--no-figures", "--set", "container.width=10",
                 "--set", "container.fill_height=16", "--set", "run.duration=20"]) == 0
    capsys.readouterr()
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        files = chapter_figures([run], tmp_path / "figs", only=["fig2-7"])
    assert list(files) == ["fig2-7"] and files["fig2-7"].exists()
    err = capsys.readouterr().err
    assert "siloflow: warning:" in err and "left out the test square" in err
