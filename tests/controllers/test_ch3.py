"""SPEC §3.5 acceptance: Chapter 3's behaviours reproduced (server.experiments.ch3 cases, thesis gains)."""
import math

import numpy as np
import pytest

from maps.scenario import load_scenario
from reproductions import ch3
from tests.tolerances import GOAL_STOP_M, LINE_LATERAL_M, TILT_LIMIT_DEG


def test_cases_match_the_bundled_scenario():
    sc = load_scenario("ch3_six_agents")
    assert sc.ids == ch3.IDS and tuple(sc.pinned) == ch3.PINNED
    assert {k: list(v) for k, v in sc.topology.items()} == ch3.TOPOLOGY
    for a in sc.agents:
        assert np.allclose(a.start, ch3.STARTS[a.id])
        assert np.allclose(sc.formation.offsets[a.id], ch3.TRIANGLE["q" + a.id[1]])
    assert np.allclose(sc.reference["point"], ch3.Q1_GOAL)


def test_spiral_tsmc_more_precise_than_smc():
    rows = {c: ch3.run_case("spiral", c)[1] for c in ("smc", "tsmc")}
    assert rows["tsmc"]["rms_after_transient_m"] < rows["smc"]["rms_after_transient_m"]
    for r in rows.values():
        assert r["converged"] and r["rms_after_transient_m"] < 0.05 and r["peak_tilt_deg"] < TILT_LIMIT_DEG


@pytest.mark.parametrize("ctrl", ["smc", "tsmc"])
def test_point_goal_stops_without_circling(ctrl):
    res, row = ch3.run_case("point", ctrl)
    assert res.status == "goal"
    assert row["final_goal_distance_m"] < GOAL_STOP_M  # SMC: hand point, TSMC: centre
    assert row["total_turn_rad"] < math.pi  # a circle around the goal would turn ≥ 2π; it turns ~π/2
    assert row["final_speed_mps"] < 0.01
    d = np.hypot(*res.formation_errors[:, 0].T)  # controlled point (SMC hand point, TSMC centre) to the goal
    assert np.all(np.diff(d) < 1e-9)  # the distance never grows: a direct approach


@pytest.mark.parametrize("ctrl", ["smc", "tsmc"])
def test_line_tracking_lateral_error(ctrl):
    _, row = ch3.run_case("line", ctrl)
    assert row["lateral_error_max_after_transient_m"] < LINE_LATERAL_M


@pytest.mark.parametrize("case", ["consensus", "formation", "moving", "moving_disturbed"])
@pytest.mark.parametrize("ctrl", ["smc", "tsmc"])
def test_six_agent_cases_converge_with_bounded_error_and_small_tilt(case, ctrl):
    res, row = ch3.run_case(case, ctrl)
    assert row["converged"], row
    assert row["peak_tilt_deg"] < TILT_LIMIT_DEG and not row["tilt_exceeded"]
    tol = ch3.TOL_DISTURBED if case == "moving_disturbed" else ch3.TOL
    assert row["max_error_after_convergence_m"] <= tol  # stays bounded once formed
    if case == "formation":
        assert np.hypot(*(res.positions[-1, 0] - ch3.Q1_GOAL)) < ch3.TOL  # quadrotor 1 at (-5, -10)
    if case.startswith("moving"):
        p = res.positions[-1, 0]
        assert abs(p[0] - p[1] / 2) < tol  # q1 on x = y/2
    # the reaching-time bound |s(0)|/η explains the convergence time: it is a lower bound for the quadrotors
    assert row["convergence_time_s"] >= 0.9 * row["reaching_bound_s"]


def test_tsmc_rejects_the_constant_disturbance_better_than_smc():
    """Holding against a constant push needs a steady tilt; SMC pays e_p = d/λ0, TSMC ~ (d/g)^(7/5)."""
    rows = {c: ch3.run_case("moving_disturbed", c, variant="tuned")[1] for c in ("smc", "tsmc")}
    assert rows["tsmc"]["steady_error_quad_m"] < 0.1 * rows["smc"]["steady_error_quad_m"]
    assert abs(rows["smc"]["steady_error_quad_m"] - 0.05) < 0.01  # d / λ0 = 0.05 m/s² / 1 s⁻²
