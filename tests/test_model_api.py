"""The models' Python API (VoidModel, SpotModel, DemModel) checks its inputs as the command
line does, each refusal naming what is wrong: a scenario of another model, a thread count, a time
to advance to; a scenario's name is loaded. The calibration's profile-width fit needs two heights."""

import numpy as np
import pytest


def test_the_model_api_checks_its_inputs():
    """Unchecked, VoidModel would run a 3D DEM scenario as a lattice and SpotModel a void one;
    threads = 10,000 would start 10,000 threads and -1 raise OverflowError; advance_to(nan) and
    (inf) numpy and overflow errors; one height's profile width a raw LinAlgError."""
    from siloflow.errors import InputError
    from siloflow.models.dem import DemModel
    from siloflow.models.spot import SpotModel
    from siloflow.models.void import VoidModel
    from siloflow.report.calibrate import CalibrationError, fit_profile_width
    from siloflow.scenario import load_scenario

    with pytest.raises(InputError, match="a dem scenario, not a void one"):
        VoidModel(load_scenario("dem-quick"))
    with pytest.raises(InputError, match="a void scenario, not a spot one"):
        SpotModel(load_scenario("void-quick"))
    with pytest.raises(InputError, match="a spot scenario, not a dem one"):
        DemModel(load_scenario("spot-quick"))
    for bad in (-1, 10_000, 1.5, True):
        with pytest.raises(ValueError, match="threads must be None or a whole number"):
            SpotModel(load_scenario("spot-quick"), threads=bad)
    with pytest.raises(TypeError, match="scenario must be a Scenario"):
        VoidModel(42)
    m = VoidModel("void-quick")                            # a name is loaded
    for t in (float("nan"), float("inf")):
        with pytest.raises(ValueError, match="t must be a finite time"):
            m.advance_to(t)
    m.advance_to(1.0)
    assert m.step > 0
    with pytest.raises(CalibrationError, match="two different heights"):
        fit_profile_width([5, 5, 5], [1.0, 1.1, 0.9])


def test_a_dem_model_drains_only_once_prepared():
    """Before prepare() (the pour) the bed does not exist: advance_to ran the empty engine
    silently and positions/n_particles raised AttributeError ('ids'); each now says to pour first,
    and works once prepared."""
    from siloflow.errors import RunError
    from siloflow.models.dem import DemModel

    m = DemModel("dem-quick")
    for use in (lambda: m.advance_to(0.1), m.positions, m.velocities, lambda: m.n_particles, lambda: m.work):
        with pytest.raises(RunError, match=r"not poured yet: call prepare\(\) first"):
            use()
    m.prepare()
    assert m.step == 0                       # t = 0: the orifice has just opened
    before = m.positions().copy()
    m.advance_to(0.01)
    assert m.positions().shape == (m.n_particles, 3) and m.step == round(0.01 / m.dt)
    assert np.abs(m.positions() - before).max() > 0    # the bed moved (it settled to 1e-4 ke, not to rest)


def test_a_scenario_built_or_changed_in_code_is_checked_as_a_file_is():
    """A Scenario's fields take any value once it exists: a silo of 1e12 lattice sites aborted the
    interpreter and spot.dz = 0 divided by zero, where load_scenario names the keys."""
    from siloflow.errors import InputError
    from siloflow.models.base import build_model
    from siloflow.scenario import load_scenario
    from siloflow.scenario.schema import Scenario

    with pytest.raises(InputError, match="container.width, container.fill_height: this silo needs about"):
        build_model(Scenario(model="void", name="x", container=dict(width=1e6, fill_height=1e6)))
    s = load_scenario("spot-quick")
    s.spot.dz = 0.0
    with pytest.raises(InputError, match="spot.dz: Input should be greater than 0"):
        build_model(s)
    assert type(build_model("void-quick")).__name__ == "VoidModel"   # a name, as the models take


@pytest.mark.parametrize("engine, bad, message", [
    ("void", dict(width=float("inf")), "width: must be a finite number above 0 (got inf)"),
    ("void", dict(fill_height=float("nan")), "fill_height: must be a finite number above 0 (got NaN)"),
    ("spot", dict(dz=0.0), "dz: must be a finite number above 0 (got 0)"),
    ("spot", dict(w=-0.1), "w: must be a finite number at least 0 (got -0.1)"),
])
def test_the_engines_refuse_sizes_they_cannot_take(engine, bad, message):
    """The compiled engines check their own numbers too (an infinite lattice width panicked, a
    spot of dz = 0 climbed for ever)."""
    import numpy as np
    from siloflow import _engine
    if engine == "void":
        args = dict(width=20.0, fill_height=10.0, orifice_width=2.0, orifice_shape="slit", reinsert=False, seed=1)
        make = _engine.VoidLattice
    else:
        args = dict(positions=np.array([[0.0, 0.0, 0.5]]), width=10.0, depth=4.0, orifice_width=2.0,
                    orifice_shape="slit", radius=2.5, b_s=1.5, dz=0.2, w=0.01, rule="midpoint", reinsert=False,
                    relax=None, relax_every=1, relax_every_floor=1, relax_tolerance=0.0, ceiling=20.0, seed=1,
                    threads=1)
        make = _engine.SpotModel
    with pytest.raises(ValueError, match=message.replace("(", r"\(").replace(")", r"\)")):
        make(**{**args, **bad})


def test_the_spot_packing_shows_its_progress(capsys):
    """A generated packing takes minutes for a tall 3D silo (spot-silo-3d printed nothing for
    them): with progress its sweeps are reported (a bar at a terminal, lines elsewhere), the
    packing the same as without."""
    from siloflow.models.spot import SpotModel

    quiet = SpotModel("spot-quick")
    assert capsys.readouterr().err == ""
    shown = SpotModel("spot-quick", progress=True)
    err = capsys.readouterr().err
    assert "packing" in err and "sweep" in err, err
    assert (shown.positions() == quiet.positions()).all()
