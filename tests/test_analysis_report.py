"""``siloflow analyze`` and ``siloflow figures`` end to end: the report, its units and errors,
LAMMPS dumps in shuffled order giving the same report as the H5MD run, edge cases, bad input.
A g(r) that rests on few centres or none says so in the report's notes (a narrow silo's bulk
region holds a handful); figures of runs named alike get names of their own."""

import json
from types import SimpleNamespace

import numpy as np
import pytest

from siloflow.analysis import Options
from siloflow.report.analyze import FEW_G_CENTRES, analyze, few_g_centres
from siloflow.cli import main
from siloflow.io.h5md import H5MDWriter
from siloflow.io.lammps_dump import write_dump
from siloflow.io.trajectory import Frame, open_trajectory


@pytest.fixture(scope="module")
def void_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("runs") / "void"
    assert main(["run", "void-quick", "--out", str(out), "--quiet", "--no-figures"]) == 0
    return out


def quantities(node, path=""):
    """Every {"value", "error", "unit"} in a report, with where it is."""
    if isinstance(node, dict):
        if "value" in node and "unit" in node:
            yield path, node
        for k, v in node.items():
            yield from quantities(v, f"{path}/{k}")
    elif isinstance(node, list):
        for k, v in enumerate(node):
            yield from quantities(v, f"{path}[{k}]")


def test_analyze_writes_the_report_with_units_and_errors(void_run, capsys):
    assert main(["analyze", str(void_run), "--quiet"]) == 0
    out = capsys.readouterr().out
    assert "discharge" in out and "b_p" in out and "wrote" in out
    data = json.loads((void_run / "analysis.json").read_text())
    for key in ("discharge", "velocity_profiles", "mean_field", "correlations", "diffusion",
                "neighbours", "packing", "figures"):
        assert key in data, key
    # Every measured number has a unit, and an error wherever it is a measurement.
    found = dict(quantities(data))
    assert len(found) > 20
    assert all(isinstance(q["unit"], str) for q in found.values())
    for name in ("/discharge/rate", "/discharge/rate_kg_s", "/diffusion/b_p", "/diffusion/Pe",
                 "/packing/mean_packing_fraction", "/velocity_profiles/heights[0]/variance",
                 "/velocity_profiles/heights[0]/peak_v_down_mm_s"):
        assert found[name]["value"] is not None and found[name]["error"] is not None, name
    # The void model: 10 voids per tau, one particle out per void; a valid lattice packing.
    assert data["discharge"]["rate"]["value"] == pytest.approx(10.0)
    assert data["packing"]["mean_overlap_fraction"]["value"] == 0.0
    assert data["velocity_profiles"]["heights"][0]["v_down_mm_s"]["unit"] == "mm/s"
    assert data["units"]["d_m"] == 0.003
    assert len(data["correlations"]) == 3 and data["correlations"][0]["slice"] == "plane"
    for name in data["figures"].values():
        assert (void_run / name).stat().st_size > 10_000
    npz = np.load(void_run / "analysis.npz")
    assert npz["mean_velocity"].shape[-1] == 2 and "overlap_map" in npz


def shuffled_dump(run_dir, path, seed=0):
    """The run as a LAMMPS dump with the atoms of every frame in a random order."""
    rng = np.random.default_rng(seed)
    frames = []
    for f in open_trajectory(run_dir):
        order = rng.permutation(len(f.ids))
        frames.append(Frame(f.step, f.time, f.positions[order], f.ids[order], f.species[order], f.box))
    write_dump(frames, path)
    return path


def test_a_shuffled_lammps_dump_gives_the_same_report(void_run, tmp_path):
    dump = shuffled_dump(void_run, tmp_path / "dump.silo.lammpstrj")
    # A dump has no scenario: its fill height is estimated from the particles, so the default
    # places differ a little, and it has no model, which sets the diffusion's default detrend.
    # Given the same places and detrend, the numbers are the same.
    opts = Options(heights=[4.0, 12.0], regions=[(0.0, 32.0), (8.4, 32.0), (0.0, 11.6)],
                   window=(16.1, 29.3), detrend="linear")
    h5 = analyze(void_run, options=opts, out=tmp_path / "h5", figures=False).data
    # The void run's step counts voids, 10 per tau: --timestep 0.1 gives time in tau.
    lmp = analyze(dump, options=opts, out=tmp_path / "lmp", figures=False, d=0.003, density=2500.0,
                  timestep=0.1).data
    want, got = dict(quantities(h5)), dict(quantities(lmp))
    compared = 0
    for name in ("/discharge/rate", "/discharge/rate_kg_s", "/diffusion/b_p", "/diffusion/D_t",
                 "/neighbours/kept", "/packing/mean_packing_fraction", "/packing/nearest_neighbour_mean",
                 "/velocity_profiles/heights[1]/variance", "/velocity_profiles/heights[1]/peak_v_down_mm_s",
                 "/correlations[2]/u_variance", "/mean_field/fastest_downward"):
        for part in ("value", "error"):
            a, b = want[name][part], got[name][part]
            assert (a is None and b is None) or a == pytest.approx(b, rel=1e-6, abs=1e-12), (name, part, a, b)
            compared += 1
    assert compared == 22
    for a, b in zip(h5["correlations"], lmp["correlations"]):
        np.testing.assert_allclose(np.array(a["C"]["values"], float), np.array(b["C"]["values"], float),
                                   rtol=1e-6, atol=1e-9)
    # The geometry comes from the box and the particles, not a scenario.
    assert lmp["model"] is None and lmp["geometry"]["width"] == pytest.approx(30.0)
    assert lmp["geometry"]["fill_height"] == pytest.approx(h5["geometry"]["fill_height"], abs=1.0)


def test_a_liggghts_dump_in_si_units_gives_the_same_report(void_run, tmp_path):
    # LIGGGHTS 'units si': lengths in m (d = 3 mm), times in s. The report is in d and tau.
    d, tau = 0.003, np.sqrt(0.003 / 9.81)
    frames = [Frame(f.step, f.time, f.positions * d, f.ids, f.species, np.asarray(f.box) * d,
                    radius=np.full(len(f.ids), d / 2)) for f in open_trajectory(void_run)]
    dump = tmp_path / "dump.si"
    write_dump(frames, dump)
    opts = Options(heights=[4.0, 12.0], regions=[(0.0, 32.0)], window=(16.1, 29.3), detrend="linear")
    h5 = analyze(void_run, options=opts, out=tmp_path / "h5", figures=False).data
    rep = analyze(dump, options=opts, out=tmp_path / "si", figures=False, density=2500.0,
                  timestep=0.1 * tau)
    si = rep.data
    assert any("rescaled by the particle diameter 0.003" in n for n in si["notes"])
    assert si["units"]["d_m"] == pytest.approx(0.003)
    want, got = dict(quantities(h5)), dict(quantities(si))
    for name in ("/discharge/rate", "/discharge/rate_kg_s", "/diffusion/b_p",
                 "/velocity_profiles/heights[0]/peak_v_down_mm_s", "/packing/nearest_neighbour_mean"):
        assert got[name]["value"] == pytest.approx(want[name]["value"], rel=1e-6), name
    # the rescaled trajectory slices as the others do, in d and tau
    from siloflow.io.source import open_source

    scaled = open_source(str(dump), density=2500.0, timestep=0.1 * tau).trajectory
    part = scaled[1:3]
    assert len(part) == 2 and part[0].time == pytest.approx(scaled[1].time)
    np.testing.assert_array_equal(part[1].positions, scaled[2].positions)
    assert np.nanmax(np.abs(part[1].positions)) < 40.0          # in d, not metres


def test_defaults_follow_a_dump_box_that_is_not_centred(void_run, tmp_path):
    # A LAMMPS box from 0 to 30 in x with the floor at z = 10: the default heights, squares and
    # window move with it, so the report is the one of the centred dump.
    shift = np.array([15.0, 10.0])
    frames = list(open_trajectory(void_run))
    moved = [Frame(f.step, f.time, f.positions + shift, f.ids, f.species, np.asarray(f.box) + shift[:, None])
             for f in frames]
    write_dump(frames, tmp_path / "centred.dump")
    write_dump(moved, tmp_path / "moved.dump")
    a = analyze(tmp_path / "centred.dump", figures=False, timestep=0.1).data
    b = analyze(tmp_path / "moved.dump", figures=False, timestep=0.1).data
    assert b["settings"]["regions"][0] == pytest.approx([a["settings"]["regions"][0][0] + 15,
                                                         a["settings"]["regions"][0][1] + 10])
    qa, qb = dict(quantities(a)), dict(quantities(b))
    for name in ("/diffusion/b_p", "/velocity_profiles/heights[1]/variance", "/packing/mean_packing_fraction",
                 "/correlations[0]/u_variance", "/neighbours/kept", "/mean_field/fastest_downward"):
        assert qb[name]["value"] == pytest.approx(qa[name]["value"], rel=1e-6), name


def test_single_frame_and_empty_window(void_run, tmp_path):
    traj = open_trajectory(void_run)
    f = traj[0]
    path = tmp_path / "one.h5"
    with H5MDWriter(path, ids=f.ids, species=f.species, box=f.box) as w:
        w.write(step=0, time=0.0, positions=f.positions, discharge=0)
    rep = analyze(path, options=Options(window=(500.0, 600.0)), figures=False)
    data = rep.data
    assert data["frames"] == 1
    for name in ("profile", "mean_field", "correlation"):
        assert name in data["skipped"]
    assert data["packing"]["mean_overlap_fraction"]["value"] == 0.0
    assert data["diffusion"]["tracks"] == 0 and data["diffusion"]["b_p"]["value"] is None
    assert any("skipped" in line for line in rep.summary)


def test_3d_run_with_velocities_has_wall_and_bulk_slices(tmp_path):
    rng = np.random.default_rng(0)
    box = np.array([[-10.0, 10.0], [-4.0, 4.0], [0.0, 30.0]])
    n = 3000
    ids = np.arange(n)
    path = tmp_path / "dem.h5"
    with H5MDWriter(path, ids=ids, species=np.zeros(n, np.int32), box=box, velocities=True,
                    parameters={"d_m": 0.002, "density_kg_m3": 2600.0, "tau_s": np.sqrt(0.002 / 9.81)}) as w:
        for k in range(6):
            pos = rng.uniform(box[:, 0], box[:, 1], size=(n, 3))
            vel = rng.normal(size=(n, 3)) * [0.1, 0.1, 0.1] - [0, 0, 1.0]
            w.write(step=k, time=float(k), positions=pos, velocities=vel, discharge=0)
    data = analyze(path, figures=False).data
    assert data["dimension"] == 3
    assert {c["slice"] for c in data["correlations"]} == {"wall", "bulk"}
    wall = [c for c in data["correlations"] if c["slice"] == "wall"][0]
    assert wall["y_range"] == [3.2, None]   # y > depth/2 - 0.8 (open above)
    prof = data["velocity_profiles"]["heights"][0]
    # Stored velocities: v_down = 1 d/tau everywhere.
    assert np.nanmean(prof["v_down"]["values"]) == pytest.approx(1.0, abs=0.02)
    assert data["units"]["d_m"] == 0.002
    # Beside the stored velocities, C(r) of the displacements between frames (the same squares);
    # random positions each frame: no peaks in g(r) beyond noise, so no second peak.
    disp = data["displacement_correlations"]
    assert [(c["slice"], c["centre"]) for c in disp] == [(c["slice"], c["centre"]) for c in data["correlations"]]
    assert {c["velocity"] for c in disp} == {"displacement"} and {c["velocity"] for c in data["correlations"]} == {"stored"}
    assert all(c["spot_fit"]["r_min"] == 1.0 for c in disp)
    assert data["packing"]["g"]["peaks"][1]["position"]["value"] is None


def test_several_inputs_check_the_collapse(void_run, tmp_path, capsys):
    other = tmp_path / "fast"
    assert main(["run", "void-quick", "--out", str(other), "--quiet", "--no-figures",
                 "--set", "void.injection_rate=20"]) == 0
    assert main(["analyze", str(void_run), str(other), "--out", str(tmp_path / "both"), "--quiet",
                 "--no-figures", "--window", "10:30", "--window-x=-10:10"]) == 0
    check = json.loads((tmp_path / "both" / "diffusion_collapse.json").read_text())
    assert len(check["runs"]) == 2 and "collapses_on_distance" in check
    assert "collapse check over 2 runs" in capsys.readouterr().out


def test_several_inputs_are_all_checked_before_any_is_analysed(tmp_path, capsys):
    """One good run among bad inputs: exit 2 listing every bad one, and nothing written (the
    good run was analysed, its analysis.json written, before the bad one was even opened)."""
    good = tmp_path / "good"
    assert main(["run", "void-quick", "--out", str(good), "--quiet", "--no-figures", "--set", "run.duration=5"]) == 0
    for f in good.glob("analysis*"):
        f.unlink()
    (tmp_path / "cut.h5").write_bytes(b"\x89HDF\r\n\x1a\n")
    capsys.readouterr()
    assert main(["analyze", str(good), str(tmp_path / "nonexist"), str(tmp_path / "cut.h5"), "--quiet",
                 "--no-figures"]) == 2
    err = capsys.readouterr().err
    assert "analyze: 2 of 3 inputs have problems:" in err and "nonexist" in err and "cut.h5" in err, err
    assert not list(good.glob("analysis*")) and "Traceback" not in err


def test_figures_from_theory_and_from_a_run(void_run, tmp_path, capsys):
    assert main(["figures", "--out", str(tmp_path / "theory"), "--quiet"]) == 0
    assert sorted(p.name for p in (tmp_path / "theory").iterdir()) == [
        "fig2-2_tracer_density.png", "fig2-4_spot_correlation.png"]
    assert main(["figures", str(void_run), "--out", str(tmp_path / "run"), "--quiet",
                 "--only", "fig2-6,fig2-9,fig2-10"]) == 0
    names = sorted(p.name for p in (tmp_path / "run").iterdir())
    assert names == ["fig2-10_overlap_closeups.png", "fig2-6_velocity_profiles.png", "fig2-9_snapshots.png"]


@pytest.mark.parametrize("args, message", [
    (["analyze", "/no/such/run"], "/no/such/run: no such file"),
    (["analyze", "/no/such/dump.*"], "no file matches"),
    (["analyze", "RUN", "--cutoff", "-1"], "--cutoff: must be a positive finite number"),
    (["analyze", "RUN", "--d", "0"], "--d: must be a positive finite number"),
    (["analyze", "RUN", "--start", "5", "--stop", "1"], "--start 5.0 is after --stop 1.0"),
    (["analyze", "RUN", "--window", "30:10"], "argument --window: needs LO < HI"),
    (["analyze", "RUN", "--regions", "0:1,2"], "argument --regions: expected X:Z"),
    (["figures", "--only", "fig9"], "--only: unknown figure fig9"),
    (["figures", "RUN", "--only", "fig2-6,"], "--only: an empty figure name in 'fig2-6,'"),
])
def test_bad_input_exits_2_naming_the_option(void_run, args, message, capsys):
    args = [str(void_run) if a == "RUN" else a for a in args]
    try:
        status = main(args)
    except SystemExit as exc:     # argparse's own errors
        status = exc.code
    assert status == 2
    assert message in capsys.readouterr().err


def test_options_the_trajectory_cannot_serve_are_refused(void_run, tmp_path, capsys):
    assert main(["analyze", str(void_run), "--out", str(tmp_path / "a"), "--no-figures", "--quiet",
                 "--start", "1e6", "--heights", "1e4"]) == 2
    err = capsys.readouterr().err
    assert "--start/--stop" in err and "--heights: 10000 outside the bed" in err and "Traceback" not in err
    assert not (tmp_path / "a" / "analysis.json").exists()


def _packing(per_frame, frames=10):
    """Results whose g(r) sampled ``per_frame`` centres a frame over ``frames`` frames."""
    return SimpleNamespace(packing=SimpleNamespace(g_centres_per_frame=per_frame, g_edges=np.array([0.025, 2.975]),
                                                   times=np.arange(frames)))


def test_g_of_r_with_few_or_no_centres_says_so(tmp_path, capsys):
    assert few_g_centres(_packing(float(FEW_G_CENTRES))) == [] and few_g_centres(SimpleNamespace(packing=None)) == []
    assert "rests on 12 centres a frame" in few_g_centres(_packing(12.0))[0]
    assert few_g_centres(_packing(1.0, 5))[0].startswith("g(r)'s peaks not given: 5 centres in all frames")
    # a void silo 5 d wide: no particle is 3 d from both ends of the bulk region in x
    out = tmp_path / "v"
    assert main(["run", "void-quick", "--set", "container.width=5", "--set", "orifice.width=2", "--out", str(out),
                 "--quiet", "--no-figures"]) == 0
    assert main(["analyze", str(out), "--quiet", "--no-figures"]) == 0
    notes = json.loads((out / "analysis.json").read_text())["notes"]
    assert any(n.startswith("g(r) not measured: no particle lies at least r_max") for n in notes), notes
    assert "g(r) not measured" in capsys.readouterr().out


def test_figures_of_runs_named_alike_do_not_overwrite_each_other(tmp_path, capsys):
    """Two runs' trajectory.h5 (or two folders named alike) get a set of figures each, not one
    the second writes over; --only fig2-9 with no run is refused (it would write nothing)."""
    from siloflow.plot.chapter import run_names

    assert run_names(["a/void/trajectory.h5", "b/void", "c/x.h5", "d/x.h5"]) == ["void", "void_2", "x", "x_2"]
    for d in ("a/void", "b/void"):
        assert main(["run", "void-quick", "--set", "run.duration=2", "--out", str(tmp_path / d), "--quiet",
                     "--no-figures"]) == 0
    out = tmp_path / "figs"
    assert main(["figures", str(tmp_path / "a/void/trajectory.h5"), str(tmp_path / "b/void"), "--out", str(out),
                 "--only", "fig2-6", "--quiet"]) == 0
    assert sorted(p.name for p in out.iterdir()) == ["fig2-6_velocity_profiles_void.png",
                                                      "fig2-6_velocity_profiles_void_2.png"]
    assert main(["figures", "--only", "fig2-9", "--out", str(tmp_path / "none")]) == 2
    assert "give at least one run" in capsys.readouterr().err and not (tmp_path / "none").exists()


@pytest.mark.parametrize("second", ["RUN/", "RUN/trajectory.h5"])
def test_a_run_given_twice_is_refused(void_run, second, tmp_path, capsys):
    for f in void_run.glob("diffusion_collapse*"):
        f.unlink()
    assert main(["analyze", str(void_run), second.replace("RUN", str(void_run)), "--quiet"]) == 2
    err = capsys.readouterr().err
    assert f"the same run as {void_run} (both analyses would go to {void_run})" in err, err
    assert not list(void_run.glob("diffusion_collapse*"))


def test_a_flow_that_stopped_in_the_window_is_said(tmp_path, capsys):
    """void-quick at 1000 voids per tau empties by t = 2 of 5: the discharge over the window is a
    mean over flow and standstill, and analyze says when the flow stopped (as summary.json does)."""
    out = tmp_path / "fast"
    assert main(["run", "void-quick", "--out", str(out), "--quiet", "--no-figures", "--set", "run.duration=5",
                 "--set", "void.injection_rate=1000"]) == 0
    capsys.readouterr()
    assert main(["analyze", str(out), "--quiet", "--no-figures"]) == 0
    assert "the flow stopped at t = 2 tau" in capsys.readouterr().out
    d = json.loads((out / "analysis.json").read_text())["discharge"]
    assert d["flow_stopped"]["value"] == 2.0 and d["particles"] == 22
    # a steady flow: no such note
    assert main(["analyze", str(out), "--quiet", "--no-figures", "--stop", "2"]) == 0
    assert "flow stopped" not in capsys.readouterr().out
    # nothing flowing at all (after the silo emptied): no flow to have stopped
    assert main(["analyze", str(out), "--quiet", "--no-figures", "--start", "3"]) == 0
    assert "flow stopped" not in capsys.readouterr().out
    assert "flow_stopped" not in json.loads((out / "analysis.json").read_text())["discharge"]
