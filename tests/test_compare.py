"""siloflow compare (docs/calibration.md §6): calibration of the void and spot models to a reference run,
and the three-model report.

Fast tests only. The reference of the reduced comparison is a small 3D *spot* run passed as
``--dem`` (a DEM run takes minutes: pouring alone is most of ``siloflow demo``); compare treats
any trajectory as the reference, so the whole path — calibration, the two 2D runs, analyses,
figures, report — is the one a DEM reference takes. The DEM path itself is ``siloflow demo``,
tested by ``test_demo_end_to_end`` (slow).
"""

from __future__ import annotations

import base64
import json
import math
import re
from pathlib import Path

import numpy as np
import pytest

from siloflow import theory
from siloflow.report.calibrate import Value, discharge_2d, fit_profile_width, number_density, w_from_diffusion
from siloflow.cli import main
from siloflow.errors import InputError
from siloflow.report.compare import calibrate_from, compare, comparison_options, measure_run
from siloflow.report.table import MODELS, ROWS
from siloflow.run.loop import run
from siloflow.scenario import load_scenario, validate


def test_profile_width_fit_on_an_exact_line_and_with_noise():
    z = np.array([4.0, 8.0, 12.0, 16.0, 20.0])
    fit = fit_profile_width(z, 2 * 1.3 * z + 2.0, np.full(5, 0.1))
    assert fit.value == pytest.approx(1.3)
    rng = np.random.default_rng(1)
    hits = 0
    for _ in range(200):
        err = 0.05 * z + 0.2
        f = fit_profile_width(z, 2 * 0.8 * z + 1.0 + rng.normal(0, err), err)
        hits += abs(f.value - 0.8) < f.error
    assert 0.55 < hits / 200 < 0.8          # a one-sigma error: about 68 % of fits within it


def test_discharge_mapping_matches_bulk_flux_per_unit_depth():
    q3, depth, phi3, phi2 = 100.0, 5.0, 0.58, 0.8
    q2 = discharge_2d(q3, 3, depth=depth, phi_ref=phi3, phi_model=phi2, q_ref_err=4.0)
    # the same bulk (d^2 per tau per d of depth) leaves both silos: Q_2 / n_2 = Q_3 / (n_3 D)
    assert q2.value / number_density(phi2, 2) == pytest.approx(q3 / (number_density(phi3, 3) * depth))
    assert q2.value == pytest.approx(100 / 5 * (0.8 / (math.pi / 4)) / (0.58 / (math.pi / 6)))
    assert q2.error / q2.value == pytest.approx(0.04)
    # void lattice: n_2 = 1/h; a 2D reference maps by the density ratio alone
    void = discharge_2d(q3, 3, depth=depth, phi_ref=phi3, phi_model=math.pi / 4 / theory.LATTICE_H)
    assert void.value == pytest.approx(q3 / depth / theory.LATTICE_H / number_density(phi3, 3))
    assert discharge_2d(10.0, 2, depth=None, phi_ref=0.8, phi_model=0.8).value == pytest.approx(10.0)
    with pytest.raises(ValueError):
        discharge_2d(10.0, 3, depth=None, phi_ref=0.6, phi_model=0.8)


def test_3d_spot_calibration_takes_the_discharge_unmapped_and_the_3d_kappa():
    from siloflow.report.calibrate import calibrate

    z = np.array([4.0, 8.0, 12.0, 16.0])
    kw = dict(discharge=Value(70.0, 3.0), depth=8.0, phi_ref=0.58, phi_void=0.907, phi_spot=0.8,
              heights=z, variance=2 * 3.0 * z + 3.0, variance_err=np.full(4, 0.2), b_p=Value(0.01, 0.001),
              spot_radius=2.5, spot_dz=0.2, kappa_spots=60_000)
    c3 = calibrate(reference_dimension=3, spot_dimension=3, **kw)
    c2 = calibrate(reference_dimension=3, spot_dimension=2, **kw)
    assert c3.spot_discharge.value == 70.0 and c3.spot_discharge.error == 3.0
    assert c2.spot_discharge.value == pytest.approx(discharge_2d(70.0, 3, depth=8.0, phi_ref=0.58, phi_model=0.8).value)
    assert c3.void_rate.value == pytest.approx(c2.void_rate.value)          # the void run stays 2D
    k3, _ = theory.spot_kappa(2.5, 3.0, 0.2, 3, n_spots=60_000)
    assert c3.kappa.value == pytest.approx(k3) and c3.w.value == pytest.approx(0.01 / (k3 * 3.0))
    # docs/physics.md §3.4 at b_s = 3: kappa 0.67 in 3D, 0.53 in 2D
    assert abs(c3.kappa.value - 0.67) < 4 * c3.kappa.error and abs(c2.kappa.value - 0.53) < 4 * c2.kappa.error
    with pytest.raises(ValueError, match="3D reference"):
        calibrate(reference_dimension=2, spot_dimension=3, **kw)


def test_comparison_scenarios_in_2d_and_3d(tmp_path):
    """The 3D spot run takes the reference's own geometry; the 2D runs its (x, z) plane with a
    slit of the orifice's width (--spot-dimension 2, and the void run always)."""
    from siloflow.report.calibrate import calibrate
    from siloflow.report.compare import RunGeometry, model_scenario

    z = np.array([4.0, 8.0, 12.0])
    cal = calibrate(discharge=Value(70.0, 3.0), reference_dimension=3, depth=8.0, phi_ref=0.58, phi_void=0.907,
                    phi_spot=0.8, heights=z, variance=2 * z + 1.0, variance_err=np.full(3, 0.1),
                    b_p=Value(0.01, 0.001), spot_radius=2.5, spot_dz=0.2, kappa_spots=2_000, spot_dimension=3)
    (tmp_path / "trajectory.h5").write_bytes(b"")         # validation checks that the file exists
    start = f"{tmp_path / 'trajectory.h5'}@0"
    where = RunGeometry(50.0, 45.9, 8.0, depth=8.0, orifice_shape="circle", reinsert=True, reinsert_height=50.0,
                        start=start)
    scn = validate({"model": "dem"})
    kw = dict(name="t", geometry=where, duration=3.0, interval=0.5, seed=1, bands=8, units=scn.units,
              spot=scn.spot, calibration=cal)
    s3 = model_scenario("spot", dimension=3, **kw)
    assert (s3.dimension, s3.container.depth, s3.orifice.shape, s3.orifice.width) == (3, 8.0, "circle", 8.0)
    assert s3.run.reinsert and s3.run.reinsert_height == 50.0 and s3.particles.from_ == start
    assert s3.spot.relax and s3.spot.discharge == pytest.approx(70.0) and s3.spot.relax_every == "auto"
    own = validate({"model": "dem", "spot": {"relax_every": 3, "relax_reach": 0.5}}).spot
    s3own = model_scenario("spot", dimension=3, **{**kw, "spot": own})
    assert (s3own.spot.relax_every, s3own.spot.relax_reach) == (3, 0.5)       # the scenario's relaxation
    s2 = model_scenario("spot", dimension=2, **kw)
    assert (s2.dimension, s2.orifice.shape, s2.orifice.width) == (2, "slit", 8.0)
    assert not s2.run.reinsert and s2.particles.from_ is None and not s2.spot.relax
    void = model_scenario("void", **kw)
    assert void.dimension == 2 and void.orifice.shape == "slit" and void.void.injection_rate == pytest.approx(cal.void_rate.value)


def test_the_spot_runs_start_state_is_an_absolute_path(tmp_path, monkeypatch):
    """A relative --dem (or particles.from) names a file from the current folder; the spot run's
    scenario.toml lives in DIR/spot, which would resolve it from there (found by `siloflow compare
    demo-silo --dem runs/demo/dem --out /elsewhere`: "no such file")."""
    from siloflow.report.compare import absolute_source, start_frame

    (tmp_path / "ref").mkdir()
    (tmp_path / "ref" / "trajectory.h5").write_bytes(b"")
    monkeypatch.chdir(tmp_path)
    assert start_frame("ref") == f"{tmp_path / 'ref' / 'trajectory.h5'}@0"
    assert start_frame(Path("ref") / "trajectory.h5") == f"{tmp_path / 'ref' / 'trajectory.h5'}@0"
    assert absolute_source("bed.data") == str(tmp_path / "bed.data")
    assert absolute_source("ref/trajectory.h5@3") == f"{tmp_path / 'ref' / 'trajectory.h5'}@3"
    assert absolute_source(None) is None


def test_spot_relaxation_of_the_comparison_run():
    """3D spot runs relax unless the scenario turns spot.relax off explicitly; 2D ones follow it."""
    from siloflow.report.compare import spot_relax

    plain = validate({"model": "dem"}).spot
    off = validate({"model": "dem", "spot": {"relax": False}}).spot
    on = load_scenario("demo-silo").spot
    assert spot_relax(plain, 3) and not spot_relax(off, 3) and spot_relax(on, 3)
    assert not spot_relax(plain, 2) and not spot_relax(off, 2) and spot_relax(on, 2)
    # the scenario as compare gets it from the command line keeps the distinction
    assert not spot_relax(load_scenario("demo-silo", ["spot.relax=false"]).spot, 3)


def test_a_3d_comparison_whose_scenario_turns_relaxation_off_says_so(tmp_path, capsys, monkeypatch):
    """A run's resolved scenario.toml writes spot.relax = false (a default written out): the
    3D spot run is then the basic model, which compare says (it ran it silently)."""
    import siloflow.report.compare as cmp

    _, ref_dir = _spot_reference(tmp_path, dimension=3, width=12.0, depth=6.0, fill_height=12.0,
                                 orifice=4.0, duration=4.0, discharge=20.0)

    def stop(*args, **kwargs):
        raise InputError("stopped after the warning")
    monkeypatch.setattr(cmp, "measure_run", stop)
    resolved = validate({"model": "dem", "spot": {"relax": False}})
    for scn, warned in ((resolved, True), (validate({"model": "dem"}), False)):
        with pytest.raises(InputError, match="stopped after the warning"):
            compare(scn, tmp_path / f"cmp{warned}", dem=ref_dir, progress=False)
        err = capsys.readouterr().err
        assert ("spot.relax = false, so the 3D spot run is the basic model" in err) == warned, err


def test_w_from_diffusion_propagates_errors():
    w = w_from_diffusion(Value(0.02, 0.002), Value(1.0, 0.03), Value(0.7, 0.007))
    assert w.value == pytest.approx(0.02 / 0.7)
    assert w.error == pytest.approx(w.value * math.sqrt(0.1 ** 2 + 0.03 ** 2 + 0.01 ** 2))


def _spot_reference(tmp_path, *, dimension=2, b_s=1.0, w=0.03, seed=3, discharge=10.0, **geometry):
    g = {"width": 40.0, "fill_height": 50.0, "orifice": 4.0, "duration": 40.0} | geometry
    container = {"width": g["width"], "fill_height": g["fill_height"]}
    if dimension == 3:
        container["depth"] = g["depth"]
    scn = validate({"name": "reference", "model": "spot", "dimension": dimension, "seed": seed,
                    "container": container, "orifice": {"width": g["orifice"]},
                    "run": {"duration": g["duration"], "snapshot_interval": 0.5},
                    "spot": {"b_s": b_s, "w": w, "discharge": discharge}})
    out = tmp_path / f"reference{dimension}d"
    run(scn, out, progress=False)
    return scn, out


#: The 2D calibration reference of the tests below (_spot_reference: b_s = 1, w = 0.03, 40 tau,
#: 10 d x 25 d diffusion window), calibrated over seeds 3-34 (32 seeds; /tmp/cmpfix/seeds.py of
#: the fix): w scatters by 0.158 w between seeds (quoted errors: median 0.14 w, rms 0.15 w, so
#: honest on average, but 0.09-0.31 w from seed to seed); b_s scatters by 0.066 d over seeds
#: 15-34, 1.20 times the rms of its quoted errors (0.055 d, the fit's made block by block: the
#: fit's own error, taking the heights as independent, was 0.038 d, 1.75 times too small).
W_SEED_SD = 0.16


def test_calibration_recovers_b_s_and_w_of_a_spot_run(tmp_path):
    """A 2D spot run with known b_s and w as the reference: the profile-width fit gives back
    b_s and the diffusion through the window, divided by kappa b_s, gives back w. One seed
    checks the plumbing exactly; the physics (bias, precision, honest errors) is the slow
    multi-seed test's below."""
    from siloflow.io import open_source
    from siloflow.report.calibrate import fit_profile_width

    b_s, w, kappa_spots = 1.0, 0.03, 100_000
    scn, ref_dir = _spot_reference(tmp_path, b_s=b_s, w=w)
    opts = comparison_options(50.0, 40.0, 4.0).resolved(open_source(ref_dir).geometry, 81)
    ref = measure_run("dem", ref_dir, opts, False)
    cal = calibrate_from(ref, scn, kappa_spots=kappa_spots)
    # Plumbing, to round-off: b_s is the fit of the reference's own profiles, b_p its own
    # diffusion, kappa spot_kappa's for the spot run's radius, step and rule in 2D at that b_s
    # (seeded: the same number), and w = b_p / (kappa b_s) with the three relative errors added
    # in quadrature.
    vp, dif = ref.results.profile, ref.results.diffusion
    fit = fit_profile_width(vp.heights, vp.variance, vp.variance_err, vp.block_variance)
    assert (cal.b_s.value, cal.b_s.error) == (fit.value, fit.error)
    assert fit.error > fit_profile_width(vp.heights, vp.variance, vp.variance_err).error   # the blocks' is the larger
    assert (cal.b_p_ref.value, cal.b_p_ref.error) == (dif.b_p, dif.b_p_err)
    kappa, kappa_err = theory.spot_kappa(scn.spot.radius, cal.b_s.value, scn.spot.dz, 2, scn.spot.rule,
                                         n_spots=kappa_spots)
    assert (cal.kappa.value, cal.kappa.error) == (kappa, kappa_err)
    assert cal.w.value == pytest.approx(dif.b_p / (kappa * cal.b_s.value), rel=1e-12)
    rel = [dif.b_p_err / dif.b_p, fit.error / fit.value, kappa_err / kappa]
    assert cal.w.error == pytest.approx(cal.w.value * math.sqrt(sum(r * r for r in rel)), rel=1e-12)
    # Physics, loosely (one seed): within 4 of the seeds' standard deviations, from the spread
    # over seeds 3-34 (W_SEED_SD: |w / w_set - 1| < 0.64; this seed: w = 0.94 w_set) and the
    # quoted b_s error (this seed: 0.88 +- 0.064 d). A w 2x too high fails here already; half,
    # 3.1 seed sd low, is the slow test's to catch.
    assert abs(cal.b_s.value - b_s) < 4 * cal.b_s.error, cal.b_s
    assert cal.b_s.error < 0.1 * b_s
    assert abs(cal.w.value - w) < 4 * W_SEED_SD * w, cal.w
    # the quoted error of one seed ranges over 0.09-0.31 w (seeds 3-34; this seed 0.31)
    assert cal.w.error < 0.35 * w
    # a 2D reference at the spot packing's density: the spot run is asked for its discharge
    assert cal.spot_discharge.value == pytest.approx(ref.results.discharge.rate * 0.80 / ref.phi, rel=1e-9)
    assert cal.b_void == pytest.approx(theory.lattice_b())


#: Seeds of the slow multi-seed calibration test (disjoint from the single-seed test's 3).
W_SEEDS = range(15, 35)


def calibration_over_seeds(ws, w_errors, bs, b_errors, *, w_set: float, b_set: float) -> list[str]:
    """The physics checks of the multi-seed calibration (what failed; empty when all pass).

    * Unbiased: the mean w, and the mean b_s, within 4 standard errors of the set value, the
      standard error from the seeds' spread (sd / sqrt(n)), not from the quoted errors.
    * Precise: the seeds' spread of w under 0.2 w, and their median quoted error too.
    * Honest errors: the seeds' spread over the rms quoted error, for w and for b_s, is 1
      within what n seeds can tell: a sample sd
      over n - 1 = 19 degrees of freedom lies within 0.42-1.69 of the true one with the
      probability of 4 sigma (chi-squared quantiles at 3.2e-5 either side).
    * At most one seed's w beyond 3 of its quoted sigma (the quoted errors come from 10 blocks,
      so the pulls have t-like tails: about 0.3 of 20 expected).
    """
    from scipy.stats import chi2, norm

    ws, w_errors, bs, b_errors = (np.asarray(x, dtype=np.float64) for x in (ws, w_errors, bs, b_errors))
    n = len(ws)
    p = norm.sf(4.0)
    lo, hi = (math.sqrt(chi2.ppf(q, n - 1) / (n - 1)) for q in (p, 1.0 - p))
    failed = []
    for name, x, set_ in (("w", ws, w_set), ("b_s", bs, b_set)):
        se = x.std(ddof=1) / math.sqrt(n)
        if not abs(x.mean() - set_) < 4 * se:
            failed.append(f"mean {name} {x.mean():.4g} is {(x.mean() - set_) / se:.1f} SE from {set_}")
    if not ws.std(ddof=1) < 0.2 * w_set:
        failed.append(f"w scatters by {ws.std(ddof=1) / w_set:.3f} w between seeds")
    if not np.median(w_errors / ws) < 0.2:
        failed.append(f"median quoted w error {np.median(w_errors / ws):.3f} w")
    for name, x, err in (("w", ws, w_errors), ("b_s", bs, b_errors)):
        ratio = x.std(ddof=1) / math.sqrt(np.mean(err ** 2))
        if not lo < ratio < hi:
            failed.append(f"{name}: seed spread / rms error = {ratio:.2f}, outside {lo:.2f}-{hi:.2f}")
    beyond = int(np.sum(np.abs(ws - w_set) > 3 * w_errors))
    if beyond > 1:
        failed.append(f"{beyond} seeds' w beyond 3 sigma")
    return failed


@pytest.mark.slow
def test_calibrated_w_over_seeds_is_unbiased_within_its_errors(tmp_path):
    """The single-seed test above as physics, over 20 other seeds (calibration_over_seeds: the
    mean w and b_s within 4 standard errors of the set ones, the seeds' spread of w under 0.2 w,
    and the quoted errors consistent with the spread). Measured (seeds 15-34): w 0.0270, 2.8 SE
    (0.0011) low, of which about 4 % is the midpoint rule's physics kappa leaves out
    (docs/calibration.md §6.3); spread 0.163 w; median quoted error 0.145 w; spread over rms
    error 1.20 (b_s, its errors from block-by-block fits; the fit's own errors gave 1.75 and
    failed the 1.69 bound);
    b_s 0.971, 2.0 SE low; one seed beyond 3 sigma (-4.6).
    With the old per-bin detrend of the diffusion, w came out 27 % low and most seeds beyond
    3 sigma. A seed's quoted w error is 0.09-0.31 w: 5 of these 20 are above 0.2 w, so the
    precision claim is the spread's and the median's, not each seed's."""
    from siloflow.io import open_source

    w_set, b_set = 0.03, 1.0
    cals = []
    for seed in W_SEEDS:
        scn, ref_dir = _spot_reference(tmp_path / f"s{seed}", b_s=b_set, w=w_set, seed=seed)
        opts = comparison_options(50.0, 40.0, 4.0).resolved(open_source(ref_dir).geometry, 81)
        cals.append(calibrate_from(measure_run("dem", ref_dir, opts, False), scn, kappa_spots=40_000))
    values = [[getattr(c, k).value for c in cals] for k in ("w", "b_s")]
    errors = [[getattr(c, k).error for c in cals] for k in ("w", "b_s")]
    failed = calibration_over_seeds(values[0], errors[0], values[1], errors[1], w_set=w_set, b_set=b_set)
    assert not failed, (failed, np.round(values, 4).tolist(), np.round(errors, 4).tolist())


#: Table rows that may be n/a: a packing without a second shell, a C(r) without spot-like decay.
MAY_BE_MISSING = {"g2", "spot_R", "spot_A"}


@pytest.mark.slow
def test_3d_calibration_recovers_b_s_and_w_of_a_3d_spot_run(tmp_path):
    """The 3D path of the calibration: a 3D spot run with known b_s and w as the reference; the
    profile-width fit gives back b_s, and b_p through the window divided by the 3D kappa b_s
    gives back w (with the 2D kappa it would come out (k_2D / k_3D) too high)."""
    from siloflow.io import open_source

    # As wide as the 2D test's silo: at 0.5 of the fill the profile's sigma = sqrt(2 b_s z) is
    # 7 d, well inside the walls (a narrower silo truncates the profile and b comes out low).
    b_s, w = 1.0, 0.03
    scn, ref_dir = _spot_reference(tmp_path, dimension=3, b_s=b_s, w=w, width=40.0, depth=8.0,
                                   fill_height=50.0, orifice=4.0, duration=40.0, discharge=40.0)
    opts = comparison_options(50.0, 40.0, 4.0).resolved(open_source(ref_dir).geometry, 81)
    ref = measure_run("dem", ref_dir, opts, False)
    cal = calibrate_from(ref, scn, spot_dimension=3)
    assert abs(cal.b_s.value - b_s) < 3 * cal.b_s.error, cal.b_s
    assert abs(cal.w.value - w) < 3 * cal.w.error, cal.w
    # w from b_p through this 10 d x 25 d window over 40 tau scatters by 17 % between seeds
    # (seeds 3-22, median quoted error 13 %, range 10-31 %): the precision claim sits above that.
    assert cal.w.error < 0.35 * w
    assert cal.spot_discharge.value == pytest.approx(ref.results.discharge.rate)


def test_reduced_compare_writes_a_complete_report(tmp_path):
    ref_scn, ref_dir = _spot_reference(tmp_path, dimension=3, width=16.0, depth=4.0, fill_height=24.0,
                                       orifice=4.0, duration=24.0, w=0.04, discharge=40.0)
    out = tmp_path / "cmp"
    res = compare(load_scenario("demo-silo"), out, dem=ref_dir, progress=False, kappa_spots=20_000,
                  refine_seeds=2, refine_processes=False)
    data = json.loads((out / "compare.json").read_text())
    for key in (*MODELS, "spot_refined"):
        row = data["models"][key]
        for name, _, _ in ROWS:
            assert name in row, (key, name)
            if name not in MAY_BE_MISSING:
                assert row[name]["value"] is not None and math.isfinite(row[name]["value"]), (key, name)
    # The spot run is 3D on the reference's own geometry, from its first frame; the void run 2D.
    assert data["dimensions"] == {"dem": 3, "spot": 3, "void": 2}
    assert [data["models"][k]["dimension"]["value"] for k in MODELS] == [3, 3, 2]
    spot = load_scenario(str(out / "spot" / "scenario.toml"))
    assert spot.dimension == 3 and spot.container.depth == pytest.approx(4.0)
    assert spot.container.width == pytest.approx(16.0) and spot.orifice.shape == ref_scn.orifice.shape
    assert spot.orifice.width == pytest.approx(4.0)
    assert spot.particles.from_ == f"{ref_dir / 'trajectory.h5'}@0"
    # No discharge mapping in 3D: the spot run is asked for the reference's own discharge, and
    # w comes through the 3D kappa.
    assert res.calibration.spot_dimension == 3
    assert res.calibration.spot_discharge.value == pytest.approx(res.runs["dem"].results.discharge.rate)
    k3, k3_err = theory.spot_kappa(spot.spot.radius, res.calibration.b_s.value, spot.spot.dz, 3, n_spots=20_000)
    assert res.calibration.kappa.value == pytest.approx(k3, abs=4 * max(k3_err, res.calibration.kappa.error))
    md_text = (out / "report.md").read_text()
    assert "spot run is **3D**" in md_text and "void run is **2D**" in md_text
    assert "| spot size the reference implies (bulk slice) | R_s = " in md_text
    assert [s["velocity"] for s in data["reference_spot_size"]] == ["stored", "stored"]   # no velocities stored
    for k in ("void_rate", "spot_discharge", "b_s", "w", "kappa", "b_p_ref"):
        q = data["calibration"][k]
        assert q["value"] is not None and q["error"] is not None, k
    # the calibrated runs ran with the calibrated values
    spot = load_scenario(str(out / "spot" / "scenario.toml"))
    assert spot.spot.b_s == pytest.approx(res.calibration.b_s.value)
    assert spot.spot.w == pytest.approx(res.calibration.w.value)
    assert spot.spot.relax and data["spot_relax"]["on"]     # demo-silo relaxes its spot run
    # the report names the interval the run used ("auto" resolves it from the calibrated w)
    from siloflow.models.spot import relax_intervals
    k, k_floor = relax_intervals(spot, spot.spot.w)
    assert data["spot_relax"]["every"] == k and data["spot_relax"]["every_floor"] == k_floor
    assert data["spot_relax"]["setting"] == "auto" and k_floor < k
    assert (f'| spot relaxation | on: after every {k} spot steps ({k_floor} near the floor; spot.relax_every = "auto"), '
            'strength 0.8' in (out / "report.md").read_text())
    assert load_scenario(str(out / "void" / "scenario.toml")).void.injection_rate == \
        pytest.approx(res.calibration.void_rate.value)
    assert data["models"]["dem"]["speedup"]["value"] == pytest.approx(1.0)

    md = (out / "report.md").read_text()
    table = md[md.index("## The three models"):md.index("Errors are")]
    optional = tuple(what for key, what, _ in ROWS if key in MAY_BE_MISSING)
    strict = "\n".join(line for line in table.splitlines() if not line.startswith(tuple("| " + o for o in optional)))
    assert not re.search(r"n/a|nan|None|not recorded", strict), strict
    assert len([line for line in table.splitlines() if line.startswith("|")]) == 2 + len(ROWS)
    assert "| spot (pass 2, 2 seeds) |" in table
    # the second pass: two seeds of the rescaled spot run, both passes in the report
    ref_b = data["models"]["dem"]["b"]["value"]
    pass1_b = data["models"]["spot"]["b"]["value"]
    r = data["refinement"]
    assert r["seeds"] == [1, 2] and r["b"]["pass1"]["value"] == pytest.approx(pass1_b)
    for seed in r["seeds"]:
        s2 = load_scenario(str(out / "spot-refined" / "variants" / f"seed={seed}" / "scenario.toml"))
        assert s2.seed == seed
        assert s2.spot.b_s == pytest.approx(res.calibration.b_s.value * ref_b / pass1_b)
        assert s2.spot.w == pytest.approx(r["w"]["pass2"]["value"]) and s2.dimension == 3
        assert s2.particles.from_ == spot.particles.from_ and s2.spot.relax
    per_seed = [x["value"] for x in r["b"]["per_seed"]]
    assert r["b"]["pass2"]["value"] == pytest.approx(np.mean(per_seed))
    assert r["b"]["pass2"]["error"] == pytest.approx(np.std(per_seed, ddof=1) / math.sqrt(2))
    assert data["models"]["spot_refined"]["b"] == r["b"]["pass2"]
    assert "## Second calibration pass" in md and "pass 2 (mean of 2 seeds)" in md
    page = (out / "report.html").read_text()
    images = re.findall(r'src="data:image/png;base64,([A-Za-z0-9+/=]+)"', page)
    assert len(images) == 6
    assert all(base64.b64decode(b).startswith(b"\x89PNG") for b in images)
    assert "src=\"compare_" not in page                    # self-contained: nothing linked
    for name in ("mixing", "profiles", "diffusion", "packing", "correlation", "g"):
        assert (out / f"compare_{name}.png").stat().st_size > 10_000


def test_compare_cli_errors_exit_2_and_write_nothing(tmp_path, capsys):
    busy = tmp_path / "busy"
    busy.mkdir()
    (busy / "keep.txt").write_text("x")
    assert main(["compare", "demo-silo", "--out", str(busy), "--dem", str(tmp_path / "missing")]) == 2
    assert "missing" in capsys.readouterr().err
    assert main(["compare", "void-quick", "--out", str(tmp_path / "a")]) == 2
    assert "DEM" in capsys.readouterr().err
    assert not (tmp_path / "a").exists()
    _, ref_dir = _spot_reference(tmp_path, duration=4.0, fill_height=20.0)
    assert main(["compare", "demo-silo", "--out", str(busy), "--dem", str(ref_dir), "--quiet"]) == 2
    assert "not empty" in capsys.readouterr().err
    assert main(["compare", "demo-silo", "--out", str(tmp_path / "c"), "--dem", str(ref_dir), "--quiet",
                 "--spot-dimension", "3"]) == 2
    assert "needs a 3D reference" in capsys.readouterr().err and not (tmp_path / "c").exists()
    assert (busy / "keep.txt").exists()
    assert main(["compare", "demo-silo", "--out", str(tmp_path / "d"), "--dem", str(ref_dir), "--quiet",
                 "--refine-seeds", "-1"]) == 2
    assert "--refine-seeds" in capsys.readouterr().err and not (tmp_path / "d").exists()
    assert main(["compare", "demo-silo", "--out", str(tmp_path / "b"), "--set", "spot.relax_strength=2"]) == 2
    assert "spot.relax_strength" in capsys.readouterr().err and not (tmp_path / "b").exists()


def test_a_reference_that_drained_nothing_exits_2_naming_it(tmp_path, capsys):
    """No discharge, no target for the void and spot runs: refused naming the reference (not the
    spot.discharge it would have set), before anything is written."""
    closed = validate({"name": "closed", "model": "void", "container": {"width": 20.0, "fill_height": 20.0},
                       "orifice": {"width": 0.0}, "run": {"duration": 1.0, "snapshot_interval": 0.5}})
    ref_dir = tmp_path / "closed"
    run(closed, ref_dir, progress=False)
    out = tmp_path / "cmp"
    assert main(["compare", "dem-quick", "--dem", str(ref_dir), "--out", str(out), "--refine-seeds", "0",
                 "--quiet"]) == 2
    err = capsys.readouterr().err
    assert err == (f"siloflow: error: --dem {ref_dir}: the DEM reference drained no particles in its 1 tau, so "
                   "there is no discharge to calibrate the void and spot models to; give a reference run whose "
                   "orifice is open and that runs long enough to drain\n")
    assert not out.exists()
    # and at the calibration, before the void and spot runs (where dumps, which record no count, are refused)
    from siloflow.io.source import open_source

    ref = measure_run("dem", ref_dir, comparison_options(20.0, 20.0, 4.0).resolved(open_source(ref_dir).geometry, 3),
                      False)
    with pytest.raises(InputError, match=f"^{re.escape(str(ref_dir))}: the DEM reference drained no particles"):
        calibrate_from(ref, load_scenario("dem-quick"))
    # a DEM scenario with a closed orifice: refused before its DEM run
    assert main(["compare", "dem-quick", "--set", "orifice.width=0", "--out", str(out), "--quiet"]) == 2
    assert "dem-quick: orifice.width = 0 closes the orifice" in capsys.readouterr().err
    assert not out.exists()


@pytest.mark.slow
def test_demo_end_to_end(tmp_path, capsys):
    """``siloflow demo``: DEM on the built-in demo silo (a few minutes on 2 cores), calibration
    and the report."""
    out = tmp_path / "demo"
    assert main(["demo", "--out", str(out), "--threads", "2", "--quiet"]) == 0
    printed = capsys.readouterr().out
    assert f"report: {out / 'report.html'}" in printed
    data = json.loads((out / "compare.json").read_text())
    assert data["calibration"]["w"]["value"] > 0
    for key in MODELS:
        assert data["models"][key]["discharge"]["value"] > 0


def test_demo_replaces_an_old_run_directory_but_nothing_else(tmp_path, monkeypatch):
    """A run directory in runs/demo (what an old ``make demo`` left there): ``siloflow demo``
    replaces it (as ``run --force`` would); a run directory elsewhere (``demo --out MYRUN``) is
    refused and kept, as is any other non-empty folder."""
    import siloflow.report.compare as cmp

    calls = []
    monkeypatch.setattr(cmp, "compare", lambda name, out, **kw: calls.append((name, out, kw)) or "done")
    monkeypatch.chdir(tmp_path)
    for old in (tmp_path / "runs" / "demo", tmp_path / "myrun"):
        old.mkdir(parents=True)
        (old / "scenario.toml").write_text("name = 'void-silo'\n")
        (old / "trajectory.h5").write_bytes(b"x")
    with pytest.raises(InputError, match="myrun: holds a siloflow run, not a comparison"):
        cmp.demo(tmp_path / "myrun", progress=False)
    assert (tmp_path / "myrun" / "trajectory.h5").exists() and not calls
    assert cmp.demo("runs/demo", progress=False) == "done"
    assert calls[0][0].name == "demo-silo" and list((tmp_path / "runs" / "demo").iterdir()) == []
    other = tmp_path / "mine"
    other.mkdir()
    (other / "notes.txt").write_text("keep")
    cmp.demo(other, progress=False)               # compare itself refuses this folder (stubbed here)
    assert (other / "notes.txt").exists()


def test_reference_from_a_folder_of_lammps_dumps(tmp_path):
    """--dem on a folder of LAMMPS dumps (here a small 3D spot run exported by siloflow export):
    the same calibration as from the run directory; its wall time is not recorded."""
    from siloflow.report.compare import reference_path
    from siloflow.io.lammps_dump import write_dump
    from siloflow.io.source import run_record
    from siloflow.io.trajectory import open_trajectory

    _, ref_dir = _spot_reference(tmp_path, dimension=3, width=16.0, depth=4.0, fill_height=24.0,
                                 orifice=4.0, duration=24.0, w=0.04, discharge=40.0)
    dumps = tmp_path / "dumps"
    dumps.mkdir()
    traj = open_trajectory(ref_dir)
    write_dump(iter(traj), dumps / "dump.silo.lammpstrj", run=run_record(traj))
    assert reference_path(dumps) == str(dumps / "dump.*")
    (tmp_path / "empty").mkdir()
    with pytest.raises(InputError, match="neither trajectory.h5 nor LAMMPS dumps"):
        reference_path(tmp_path / "empty")
    # The 2D spot run of --spot-dimension 2 here (the 3D one is the reduced compare's): faster,
    # and the mapped discharge of docs/calibration.md §6.1.
    a = compare(load_scenario("demo-silo"), tmp_path / "a", dem=ref_dir, progress=False, figures=False,
                kappa_spots=20_000, spot_dimension=2, refine_seeds=0)
    spot = load_scenario(str(tmp_path / "a" / "spot" / "scenario.toml"))
    assert spot.dimension == 2 and spot.orifice.shape == "slit" and a.data["dimensions"]["spot"] == 2
    ref = a.runs["dem"]
    assert a.calibration.spot_dimension == 2 and a.calibration.spot_discharge.value == pytest.approx(
        discharge_2d(ref.results.discharge.rate, 3, depth=ref.depth, phi_ref=ref.phi, phi_model=0.80).value)
    # the dump's steps are the spot run's spot count: --timestep gives tau per step
    rate = json.loads((ref_dir / "summary.json").read_text())["model_figures"]["injection_rate"]
    b = compare(load_scenario("demo-silo"), tmp_path / "b", dem=dumps, progress=False, figures=False,
                kappa_spots=20_000, source_options={"timestep": 1.0 / rate}, spot_dimension=2, refine_seeds=0)
    # dumps hold positions to 6 digits and a box of their own: the same values, nearly
    assert b.calibration.b_s.value == pytest.approx(a.calibration.b_s.value, rel=0.01)
    for k in ("w", "void_rate", "spot_discharge"):
        qa, qb = getattr(a.calibration, k), getattr(b.calibration, k)
        assert abs(qb.value - qa.value) < 2 * qa.error, (k, qa, qb)
    assert b.data["models"]["dem"]["wall"]["value"] is None
    assert "not recorded" in (tmp_path / "b" / "report.md").read_text()


def test_refined_parameters_rescale_by_target_over_measured():
    from siloflow.report.refine import refined_parameters, seed_mean

    b, w, notes = refined_parameters(b_s=0.8, w=0.02, b_target=Value(0.82, 0.02), b_measured=Value(0.76, 0.03),
                                     bp_target=Value(0.011, 0.0011), bp_measured=Value(0.008, 0.001),
                                     kappa_ratio=Value(1.01, 0.01))
    assert b.value == pytest.approx(0.8 * 0.82 / 0.76) and not notes
    assert b.error == pytest.approx(b.value * math.hypot(0.02 / 0.82, 0.03 / 0.76))
    # b_p = kappa w b_s: the new b_s and kappa change b_p by themselves, and w takes the rest
    assert w.value * b.value / 1.01 == pytest.approx(0.02 * 0.8 * 0.011 / 0.008)
    kept, _, notes = refined_parameters(b_s=0.8, w=0.02, b_target=Value(0.82), b_measured=Value(float("nan")),
                                        bp_target=Value(0.011), bp_measured=Value(-0.001))
    assert (kept.value, _.value) == (0.8, 0.02) and len(notes) == 2
    clipped = refined_parameters(b_s=0.8, w=0.3, b_target=Value(0.82), b_measured=Value(0.82),
                                 bp_target=Value(0.02), bp_measured=Value(0.01))
    assert clipped[1].value == 0.5 and "clipped" in clipped[2][0]
    m = seed_mean([Value(1.0), Value(2.0), Value(float("nan")), Value(4.0)])
    assert m.value == pytest.approx(7 / 3) and m.error == pytest.approx(np.std([1, 2, 4], ddof=1) / math.sqrt(3))


def test_second_pass_moves_b_and_b_p_toward_the_reference(tmp_path):
    """A 2D spot reference with b_s = 1 and a first pass that misses it by a known factor (b_s
    halved, w kept: b and b_p come out about half the reference's); the second pass, two seeds
    as one sweep, rescales b_s and w and lands closer to both, within its statistical errors."""
    import dataclasses

    from siloflow.io import open_source
    from siloflow.report.compare import RunGeometry, model_scenario, second_pass
    from siloflow.report.table import run_figures

    scn, ref_dir = _spot_reference(tmp_path, b_s=1.0, w=0.03, duration=30.0)
    opts = comparison_options(50.0, 40.0, 4.0).resolved(open_source(ref_dir).geometry, 61)
    ref = measure_run("dem", ref_dir, opts, False)
    good = calibrate_from(ref, scn, kappa_spots=20_000)
    cal = dataclasses.replace(good, b_s=Value(0.5 * good.b_s.value, good.b_s.error, "d"))   # the miss
    out = tmp_path / "cmp"
    first = model_scenario("spot", name="t", geometry=RunGeometry(40.0, 50.0, 4.0), duration=30.0, interval=0.5,
                           seed=7, bands=8, units=scn.units, spot=scn.spot, calibration=cal, dimension=2)
    run(first, out / "spot", progress=False)
    runs = {"dem": ref, "spot": measure_run("spot", out / "spot", opts, False)}
    r = second_pass(out, runs, good, opts, 2, kappa_spots=20_000, processes=False)
    target = run_figures(ref, None)
    for key in ("b", "b_p"):
        t, v1, v2 = target[key], r["pass1"][key], r["pass2"][key]
        assert v1.value < 0.75 * t.value, (key, v1, t)                  # pass 1 missed low
        assert abs(v2.value - t.value) < abs(v1.value - t.value), (key, v1, v2, t)
        # within 3 sigma: the target's error and the pass's, the larger of the spread across the
        # seeds (noisy from two) and their block errors over sqrt(2) (blind to seed-to-seed scatter)
        runs_err = math.sqrt(sum(f[key].error ** 2 for f in r["per_seed"])) / 2
        assert abs(v2.value - t.value) < 3 * math.hypot(t.error, max(v2.error, runs_err)), (key, v2, t)
        assert math.isfinite(v2.error) and v2.error > 0
    assert r["b_s"][1].value == pytest.approx(cal.b_s.value * good.b_ref.value / r["pass1"]["b"].value)
    assert (out / "spot-refined" / "results.csv").is_file()


def test_mixing_frames_at_equal_drained_amount_with_reinsertion():
    """With periodic reinsertion no particle is ever missing: the drained amount comes from
    the run's recorded count (or the frame-to-frame count), so the mixing panels show the runs
    after the same drainage, not all at t = 0 as when the missing particles were counted."""
    from types import SimpleNamespace

    from siloflow.plot.comparison import equal_drained_frames
    from analysis_synthetic import frame

    box = np.array([[-5.0, 5.0], [0.0, 10.0]])
    pos = np.zeros((100, 2))

    def run_of(rate, counts=True, frames=11):
        traj = [frame(k, float(k), pos, box) for k in range(frames)]
        times = np.arange(frames, dtype=float)
        src = SimpleNamespace(trajectory=traj, discharge_counts=(times, 7.0 + rate * times) if counts else None)
        res = SimpleNamespace(discharge=SimpleNamespace(times=times, cumulative=rate * times))
        return SimpleNamespace(source=src, results=res)

    target, picks = equal_drained_frames({"fast": run_of(10.0), "slow": run_of(4.0), "frames": run_of(5.0, False)})
    assert target == pytest.approx(0.4)                  # the slow run: 40 of 100 by its last frame
    assert picks["slow"][:2] == (10, pytest.approx(0.4))
    assert picks["fast"][:2] == (4, pytest.approx(0.4))
    assert picks["frames"][:2] == (8, pytest.approx(0.4))  # from the counted events


def test_compare_force_loses_nothing_when_the_new_comparison_fails(tmp_path, monkeypatch):
    """--force moves the old comparison aside and puts it back when the new one fails or is
    interrupted (here: Ctrl-C in the spot run, after the new one had written files); a finished
    one replaces it and leaves nothing aside. A --dem inside the folder --force would replace is
    refused before anything moves."""
    import siloflow.report.compare as cmp

    _, ref_dir = _spot_reference(tmp_path, duration=6.0)
    out = tmp_path / "cmp"
    out.mkdir()
    (out / "compare.json").write_text('{"old": true}')
    (out / "report.md").write_text("old report")

    def interrupted(scenario, where, **kw):
        (Path(where) / "partial").mkdir(parents=True)
        raise KeyboardInterrupt

    monkeypatch.setattr(cmp, "run", interrupted)
    with pytest.raises(KeyboardInterrupt):
        compare(load_scenario("demo-silo"), out, dem=ref_dir, force=True, progress=False, refine_seeds=0)
    assert sorted(p.name for p in out.iterdir()) == ["compare.json", "report.md"]
    assert (out / "report.md").read_text() == "old report"
    assert not (tmp_path / ".cmp.old").exists()

    inside = out / "dem"
    inside.mkdir()
    with pytest.raises(InputError, match="lies inside --out"):
        compare(load_scenario("demo-silo"), out, dem=inside, force=True, progress=False)
    assert (out / "report.md").read_text() == "old report"

    def finished(scenario, where, **kw):
        (Path(where) / "compare.json").write_text('{"new": true}')
        return "done"

    monkeypatch.setattr(cmp, "compare_into", finished)
    assert compare("demo-silo", out, dem=ref_dir, force=True) == "done"
    assert json.loads((out / "compare.json").read_text()) == {"new": True}
    assert not (out / "report.md").exists() and not (tmp_path / ".cmp.old").exists()


def test_an_interrupted_comparison_resumes_reusing_its_finished_runs(tmp_path, monkeypatch, capsys):
    """Ctrl-C in the void run (the spot run finished): the folder keeps what it had, and says so;
    ``--resume`` with the same inputs reuses the spot run as it is, runs the void run and writes
    the report. Other inputs, a finished comparison, a folder that is none, and --force with
    --resume are refused naming why; --force replaces an unfinished comparison; ``siloflow demo``
    goes on with an unfinished demo of its own."""
    import siloflow.report.compare as cmp

    _, ref_dir = _spot_reference(tmp_path, duration=6.0)
    out = tmp_path / "cmp"
    args = ["compare", "demo-silo", "--out", str(out), "--dem", str(ref_dir), "--quiet", "--refine-seeds", "0"]
    real_run = cmp.run

    def stopped_in_void(scenario, where, **kw):
        if Path(where).name == "void":
            raise KeyboardInterrupt
        return real_run(scenario, where, **kw)

    monkeypatch.setattr(cmp, "run", stopped_in_void)
    assert main(args) == 130
    assert (f"siloflow: the comparison so far is kept in {out}; the same command with --resume goes on from it"
            in capsys.readouterr().err)
    monkeypatch.setattr(cmp, "run", real_run)
    assert cmp.unfinished(out) and (out / "spot" / "summary.json").is_file() and not (out / "void").exists()
    spot_file = out / "spot" / "trajectory.h5"
    before = spot_file.stat().st_mtime_ns

    # refused, with the folder left as it was
    assert main(args) == 2
    assert "not empty (use --force" in capsys.readouterr().err
    assert main(args[:-1] + ["1", "--resume"]) == 2
    assert "was started with other inputs: refine_seeds: 0 then, 1 now" in capsys.readouterr().err
    assert main(args + ["--resume", "--set", "spot.relax_strength=0.7"]) == 2
    assert "spot.relax_strength" in capsys.readouterr().err
    assert main(args + ["--resume", "--force"]) == 2
    assert "cannot be combined with --force" in capsys.readouterr().err
    assert main(["compare", "demo-silo", "--out", str(ref_dir), "--dem", str(ref_dir), "--resume", "--quiet"]) == 2
    assert "holds no unfinished comparison" in capsys.readouterr().err
    assert cmp.unfinished(out) and spot_file.stat().st_mtime_ns == before

    assert main(args + ["--resume"]) == 0
    assert spot_file.stat().st_mtime_ns == before                # reused, not run again
    data = json.loads((out / "compare.json").read_text())
    assert data["models"]["void"]["discharge"]["value"] > 0 and not cmp.unfinished(out)
    spot = load_scenario(str(out / "spot" / "scenario.toml"))
    assert spot.spot.w == pytest.approx(data["calibration"]["w"]["value"])
    assert main(args + ["--resume"]) == 2
    assert "holds a finished comparison" in capsys.readouterr().err

    # --force replaces an unfinished comparison (not refused as "not a comparison directory")
    (out / "compare.json").unlink()
    calls = []
    monkeypatch.setattr(cmp, "compare_into", lambda scn, where, **kw: calls.append(kw) or "done")
    assert compare(load_scenario("demo-silo"), out, dem=ref_dir, force=True, refine_seeds=0) == "done"
    assert "resume" not in calls[-1] and sorted(p.name for p in out.iterdir()) == ["compare.inputs.json"]
    # and the demo resumes an unfinished demo of its own, replaces another
    (tmp_path / "demo").mkdir()
    inputs = cmp.comparison_inputs(load_scenario("demo-silo"), None, {"refine_seeds": 0})
    (tmp_path / "demo" / "compare.inputs.json").write_text(json.dumps(inputs))
    assert cmp.demo(tmp_path / "demo", progress=False) == "done" and calls[-1]["resume"] is True
    assert cmp.demo(tmp_path / "demo", progress=False, refine_seeds=1) == "done" and "resume" not in calls[-1]


@pytest.mark.parametrize("setting,words", [
    ("spot.relax_reach=6", "spot.relax_reach: 6.0 is more than 2 x spot.radius"),
    ("spot.dz=100", "spot.dz: 100.0 is longer than container.fill_height"),
    ("spot.dz=1e-9", "spot.dz: 1e-09 takes"),
    ("spot.radius=100", "spot.radius: 100.0 is larger than the container")])
def test_compare_refuses_spot_settings_before_the_reference_runs(tmp_path, capsys, setting, words):
    """Settings the comparison's spot run cannot take are refused before the reference runs (17 s
    for dem-quick, hours for the chapter's silo): found after it, they would leave a half-written
    folder --resume cannot finish, or a traceback (dz = 100: a ValueError in spot_kappa;
    dz = 1e-9: a 52 GiB allocation)."""
    out = tmp_path / "c"
    assert main(["compare", "dem-quick", "--out", str(out), "--set", setting, "--refine-seeds", "0", "--quiet"]) == 2
    err = capsys.readouterr().err
    assert words in err and "spot run of the comparison" in err and "Traceback" not in err
    assert not out.exists()


def test_the_comparison_table_names_a_reference_that_is_not_dem(tmp_path):
    """--dem takes any trajectory: a void run as the reference is "void (reference)", not
    "DEM (reference)"."""
    from types import SimpleNamespace

    from siloflow.report import table

    runs = {k: SimpleNamespace(source=SimpleNamespace(geometry=SimpleNamespace(model=m)), dimension=2, path=k,
                               wall_s=1.0) for k, m in (("dem", "void"), ("spot", "spot"), ("void", "void"))}
    table.run_figures, real = (lambda r, wall: {}), table.run_figures
    try:
        labels = [t["label"] for t in table.comparison_table(runs)]
        runs["dem"].source.geometry.model = "dem"
        assert [t["label"] for t in table.comparison_table(runs)][0] == "DEM (reference)"
    finally:
        table.run_figures = real
    assert labels == ["void (reference)", "spot (calibrated)", "void (calibrated)"]


def test_a_missing_comparison_figure_says_why():
    """A figure compare.json has no value for says why beside its null ("kept": no track dropped
    far enough)."""
    from siloflow.report.calibrate import Value

    assert Value(float("nan"), why="no track dropped").as_dict()["why"] == "no track dropped"
    assert "why" not in Value(1.0, 0.1, "%", why="unused").as_dict()


def test_compare_without_a_scenario_takes_the_demo_silo():
    """DESIGN's `compare [SCENARIO] --out DIR`: SCENARIO may be left out."""
    from siloflow.cli import _parser
    assert _parser().parse_args(["compare", "--out", "x"]).scenario == "demo-silo"


def test_a_missing_value_read_back_from_json_is_missing_again():
    """A fit that gives no number (a spot-size fit at its bound) is written as null: read back
    for the report it is NaN again, "n/a", where ``text()`` raised TypeError on None and the
    comparison stopped with a traceback after its finished marker was written."""
    missing = Value(float("nan"), float("nan"), "d", why="at the fit's bound")
    d = json.loads(json.dumps(missing.as_dict()))
    assert d["value"] is None and d["error"] is None
    assert Value(**d).text() == "n/a" and math.isnan(Value(**d).value)
    partly = Value(**json.loads(json.dumps(Value(2.5, float("nan"), "d").as_dict())))
    assert partly.text() == "2.5" and math.isnan(partly.error)


def test_a_reference_of_dumps_that_record_no_orifice_takes_the_scenarios_or_says_so(tmp_path, capsys):
    """Dumps whose sidecar has times only: the runs take the scenario's orifice width; with
    orifice.width = 0 there is none, refused naming both before anything is written (the check
    took 1 d in its place, the runs 0)."""
    from siloflow.io.lammps_dump import write_dump
    from siloflow.io.trajectory import open_trajectory

    _, ref_dir = _spot_reference(tmp_path, duration=4.0, fill_height=20.0)
    dumps = tmp_path / "dumps"
    dumps.mkdir()
    write_dump(iter(open_trajectory(ref_dir)), dumps / "dump.silo.lammpstrj")     # (no run record)
    out = tmp_path / "cmp"
    assert main(["compare", "demo-silo", "--dem", str(dumps), "--set", "orifice.width=0", "--out", str(out),
                 "--quiet"]) == 2
    err = capsys.readouterr().err
    assert "the reference does not record its orifice" in err and "--set orifice.width=W" in err
    assert "Traceback" not in err and not out.exists()


def test_a_reference_without_a_particle_diffusion_says_why_and_what_to_do(tmp_path):
    """b_p not measured (too little drop through compare's window): the calibration names the
    window's reason and asks for a longer reference, not a window compare has no option for."""
    from siloflow.io.source import open_source
    from siloflow.report.calibrate import CalibrationError

    _, ref_dir = _spot_reference(tmp_path, duration=4.0, fill_height=20.0)
    ref = measure_run("dem", ref_dir, comparison_options(20.0, 40.0, 4.0).resolved(open_source(ref_dir).geometry, 5),
                      False)
    dif = ref.results.diffusion
    assert dif.b_p > 0 and dif.b_p_why == ""
    dif.b_p, dif.b_p_why = float("nan"), "no bin of distance dropped holds 20 samples (z 8-18 d)"
    with pytest.raises(CalibrationError, match=r"b_p = nan is not positive \(no bin of distance dropped holds 20 "
                                               r"samples \(z 8-18 d\)\); w cannot be set: give a reference run that "
                                               r"drains longer$"):
        calibrate_from(ref, load_scenario("demo-silo"))
