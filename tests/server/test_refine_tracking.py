"""GP vs refined leader trajectories under the TSMC (server/experiments/refine.py, SPEC §7.4).

One case (ch5_gp_case1), its first leader, headings 0 and +90°: ~5 s.
"""
import json
import math

import numpy as np
import pytest

from server.experiments import refine as exp

# With a 90° misaligned start the refined reference must cut the first-5-s tracking error clearly, not by
# noise: we require refined ≤ 0.85 × GP.  Observed 0.64–0.68 on every ch5_gp case and leader (the rest of
# the gap is the TSMC's own transient: it reads the heading from the reference velocity); 0.85 leaves margin
# for IPOPT / platform differences while still failing if the refinement stopped helping.
REFINED_OVER_GP_90 = 0.85
# Aligned start: both references are tracked within 1 mm over the first 5 s (observed ≤ 0.13 mm max; the
# GP starts at rest along the start heading, so there is nothing for the refinement to fix there).
ALIGNED_TRACK_M = 1e-3
# Ratios are stored rounded to 4 decimals and the errors to 1 µm: a recomputed ratio agrees to 1e-3.
RATIO_ROUNDING = 1e-3


@pytest.fixture(scope="module")
def case():
    return exp.prepare_case("ch5_gp_case1")


@pytest.fixture(scope="module")
def runs(case):
    aid = case.outcome.setup.leaders[0]
    out = {}
    for h in ("0", "+90"):
        rows, traces = exp.run_heading(case, aid, h)
        out[h] = ({r["variant"]: r for r in rows}, traces)
    return out


def test_plan_succeeded(case):
    assert str(case.outcome.result.status) == "SUCCEEDED"
    assert len(case.outcome.setup.leaders) == 2


def test_misaligned_start_refined_tracks_better(runs):
    rows, _ = runs["+90"]
    gp, ref = rows["gp"], rows["refined"]
    assert gp["track_rms_5s_m"] > 0.01  # the misalignment does show up with the GP reference (observed 27 mm)
    assert ref["track_rms_5s_m"] <= REFINED_OVER_GP_90 * gp["track_rms_5s_m"]
    assert ref["track_max_5s_m"] < gp["track_max_5s_m"]
    assert ref["ratio_rms_5s"] <= REFINED_OVER_GP_90


def test_refined_run_collision_free_and_at_goal(runs):
    for h in ("0", "+90"):
        rows, _ = runs[h]
        for v in ("refined", "refined_ff"):
            r = rows[v]
            assert r["refine_success"] is True and r["refine_status"] == "SUCCEEDED"
            assert r["collisions"] == 0
            assert r["min_clearance_m"] > 0
            assert r["status"] == "goal" and r["converged"] is True


def test_aligned_start_both_track_closely(runs):
    rows, _ = runs["0"]
    for v in ("gp", "refined"):
        assert rows[v]["track_max_5s_m"] < ALIGNED_TRACK_M


def test_rows_have_documented_fields(runs):
    for h in ("0", "+90"):
        rows, _ = runs[h]
        assert set(rows) == set(exp.VARIANTS)
        for r in rows.values():
            assert tuple(r) == exp.ROW_FIELDS
            json.dumps(r, allow_nan=False)
            assert r["heading"] == h and r["case"] == "ch5_gp_case1"
        gp = rows["gp"]
        assert gp["ratio_rms_5s"] is None and gp["refine_status"] is None
        for v in ("refined", "refined_ff"):
            r = rows[v]
            assert r["ratio_rms_5s"] == pytest.approx(r["track_rms_5s_m"] / gp["track_rms_5s_m"], abs=RATIO_ROUNDING)
            assert r["refine_solve_time_s"] > 0 and r["refine_iterations"] > 0
    assert runs["+90"][0]["gp"]["theta0_rad"] == pytest.approx(math.pi / 2)


def test_heading_feed_forward_only_changes_the_initial_turn(runs, case):
    from planner.refine import refine, RefineParams

    gp = case.outcome.result.trajectories[case.outcome.setup.leaders[0]]
    r = refine(gp, theta0=math.pi / 2, params=RefineParams.for_robot("burger", omega_max=1.8, allow_reverse=False),
               sdf=case.outcome.setup.problem.sdf)
    ff = exp.HeadingFeedForward(r, 0.02)
    assert ff.t_go > 0.0  # the refined trajectory turns on the spot first
    ts = np.linspace(0.0, r.end_time + 2.0, 801)
    P0, V0, _ = r.sample(ts)
    P1, V1, _ = ff.sample(ts)
    np.testing.assert_array_equal(P1, P0)  # positions untouched
    late = ts >= ff.t_go
    np.testing.assert_array_equal(V1[late], V0[late])
    _, w = r.controls(ts)
    turn = (~late) & (np.abs(w) >= exp.FF_OMEGA)
    assert turn.any()
    th = r.heading(ts[turn])
    np.testing.assert_allclose(np.arctan2(V1[turn, 1], V1[turn, 0]), th, atol=1e-12)
    np.testing.assert_allclose(np.hypot(*V1[turn].T), 0.02, rtol=1e-12)
    p, v, a = ff.sample(0.5)
    assert p.shape == v.shape == a.shape == (2,)


def test_bad_inputs(case):
    with pytest.raises(ValueError, match="unknown refine case"):
        exp.run_suite(cases=["ch5_gap"])
    with pytest.raises(ValueError, match="unknown heading"):
        exp.run_heading(case, "r1", "45")
    with pytest.raises(ValueError, match="unknown refine bench override"):
        exp.run_suite(cases=["ch5_gp_case1"], overrides={"no_such": 1})
    with pytest.raises(ValueError, match="ff_speed"):
        exp.HeadingFeedForward(object(), 0.0)


def test_suite_registered():
    from server.commands.bench import load_suite

    assert load_suite("refine") is exp.bench


def test_markdown_and_figure(runs, case, tmp_path):
    rows = [r for h in ("0", "+90") for r in runs[h][0].values()]
    md = exp.markdown(rows)
    assert md.count("\n| case1 |") == 2 and "ratio" in md
    traces = {(case.outcome.setup.leaders[0], h): runs[h][1] for h in ("0", "+90")}
    out = exp.plot_case(case, traces, tmp_path / "fig.png")
    assert out.exists() and out.stat().st_size > 10_000
