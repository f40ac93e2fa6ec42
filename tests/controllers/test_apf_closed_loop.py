"""The APF inside the TSMC tracker, closed loop (SPEC §4.3): head-on escape and Table 4.1's ordering.

Runs at a coarse step (dt = 0.05 s instead of 0.02 s) to stay fast; the full-resolution reproduction is
`tvf bench apf`.  The coarse runs give the same statuses and distances within a few centimetres.
"""
from __future__ import annotations

import math

import numpy as np
import pytest

from controllers.apf import ApfParams, ApfValueError, LidarApf, ObstacleApf, apf_from_scenario, make_apf
from reproductions.apf import (ch4_obstacles, ch4_scenario, check_ordering, run_case, select_classic)

DT = 0.05


def test_head_on_escapes_deterministically_to_the_left():
    # at the scenario's own step (0.02 s): at 0.05 s the TSMC's boundary layer (η/β·dt/(1+λ) = 2.5 > 2)
    # makes the heading flip-flop by ±0.8 mrad, which breaks the exact symmetry this test is about
    rows = [run_case("head_on", "novel") for _ in range(2)]
    a, b = rows
    assert a["status"] == "reached" and a["min_clearance_m"] > 0.05
    np.testing.assert_array_equal(a["_path"], b["_path"])   # bit-identical: no randomness, no order effects
    # obstacle exactly on the line and goal dead ahead: the tie-break turns left (+ω), i.e. passes on the
    # side y > x
    lateral = (a["_path"][:, 1] - a["_path"][:, 0]) / math.sqrt(2)
    assert lateral.max() > 0.3 and lateral.min() > -0.02
    # the classic APF has no lateral force on this exactly symmetric layout: it is trapped in front of it
    c = run_case("head_on", "classic")
    assert c["status"] == "stuck"
    assert c["final_goal_distance_m"] > 4.0


def test_obstacle_based_head_on_escapes_too():
    r = run_case("head_on", "novel", variant="obstacle")
    assert r["status"] == "reached"
    lateral = (r["_path"][:, 1] - r["_path"][:, 0]) / math.sqrt(2)
    assert lateral.max() > 0.3


def test_table_4_1_ordering_fast():
    p = ApfParams()
    novel = [run_case(s, "novel", params=p, dt=DT) for s in (1, 2, 3)]
    sweep = [run_case(s, "classic", params=ApfParams(omega_r=w), dt=DT) for w in (0.03, 0.08, 0.2) for s in (1, 2)]
    w, _ = select_classic(sweep, novel)
    classic = [r for r in sweep if r["omega_r"] == w] + [run_case(3, "classic", params=ApfParams(omega_r=w), dt=DT)]
    checks = check_ordering(novel, classic)
    failed = [s for s, ok in checks if not ok]
    assert not failed, failed
    # and the classic kept at least the novel's clearance (the equal-safety rule really applied)
    floor = min(r["min_clearance_m"] for r in novel[:2])
    assert min(r["min_clearance_m"] for r in classic[:2]) >= floor


def test_lidar_vectorised_over_robots_matches_single_robot_runs(rng):
    """(N, 360) evaluation equals N separate single-robot evaluations (the n = 1 fast path included)."""
    p = ApfParams()
    world = ch4_scenario(3).world
    from maps.raycast import scan

    n = 3
    poses = np.array([[1.0, 0.9, 0.3], [2.3, 2.6, 0.9], [3.0, 2.9, -2.0]])
    goals = np.array([[5.0, 5.0], [5.0, 5.0], [0.0, 0.0]])
    multi = LidarApf(p)
    multi.reset(n)
    singles = [LidarApf(p) for _ in range(n)]
    for s in singles:
        s.reset(1)
    for k in range(8):
        t = 0.2 * k
        poses = poses + np.c_[rng.normal(0, 0.02, (n, 2)), rng.normal(0, 0.05, n)]
        v = np.array([0.1, -0.05, 0.2]) if k % 3 else np.array([0.1, 0.1, -0.1])
        ranges = scan(poses, world)
        dv, dw = multi(t, poses, v, goals, ranges)
        for i, s in enumerate(singles):
            dvi, dwi = s(t, poses[i:i + 1], v[i:i + 1], goals[i:i + 1], ranges[i:i + 1])
            assert dv[i] == pytest.approx(dvi[0], rel=1e-9, abs=1e-12)
            assert dw[i] == pytest.approx(dwi[0], rel=1e-9, abs=1e-12)
    assert np.any(dv != 0)


def test_held_between_scans_and_reprojected_on_the_heading():
    apf = LidarApf(ApfParams(time=False, velocity=False, shift=False))
    apf.reset(1)
    ranges = np.full((1, 360), np.inf)
    ranges[0, 350:360] = 0.4
    ranges[0, 0:11] = 0.4
    g = np.array([[5.0, 0.0]])
    dv0, dw0 = apf(0.0, np.zeros((1, 3)), np.array([0.1]), g, ranges)
    # 0.1 s later (no new scan): same world-frame force, seen from a heading turned by 90°
    dv1, dw1 = apf(0.1, np.array([[0.0, 0.0, math.pi / 2]]), np.array([0.1]), g, np.full((1, 360), np.inf))
    assert dv0[0] < 0
    assert dv1[0] == pytest.approx(0.0, abs=1e-6 * abs(dv0[0]))
    assert dw1[0] == pytest.approx(-dv0[0] / apf.params.k_l * apf.params.k_alpha, rel=1e-9)


def test_factories():
    sc = ch4_scenario(1)
    a = apf_from_scenario(sc, "classic")
    assert isinstance(a, LidarApf) and a.needs_scan and a.scan_period == 0.2 and not a.params.heading
    o = make_apf("novel", variant="obstacle", world=sc.world, overrides={"c": 0.1})
    assert isinstance(o, ObstacleApf) and not o.needs_scan and o.params.c == 0.1
    with pytest.raises(ApfValueError, match="unknown APF parameter"):
        make_apf("novel", overrides={"cc": 1})
    with pytest.raises(ApfValueError, match="variant"):
        make_apf("novel", variant="sonar")
    assert [o["type"] for o in ch4_obstacles(4)] == ["wall", "circle", "circle"]


def test_other_agents_seen_in_the_scan_are_avoided():
    """Two independent robots swapping places head-on: each sees the other in its LiDAR and both pass."""
    from controllers.simulate import simulation_from_scenario
    from maps.scenario import parse_scenario

    doc = {"schema": "tvf.scenario/1", "name": "swap",
           "world": {"bounds": [-1, -2, 5, 2], "resolution": 0.05, "obstacles": []},
           "team": [{"id": "a", "type": "burger", "start": [0, 0, 0], "goals": [[4, 0]]},
                    {"id": "b", "type": "burger", "start": [4, 0.05, math.pi], "goals": [[0, 0.05]]}],
           "topology": {"a": [], "b": []}, "pinned": ["a", "b"],
           "parameters": {"sim": {"dt": 0.02, "t_max": 60, "goal_tolerance": 0.07}}}
    sc = parse_scenario(doc)
    res = simulation_from_scenario(sc, avoidance=make_apf("novel", body_radius=[0.105, 0.105]),
                                   sim_overrides={"stuck_window": 20}).run()
    assert res.status == "goal", res.message
    assert res.metrics.collisions == 0 and res.metrics.min_separation_m > 0.01
    # without avoidance they drive through each other
    bare = simulation_from_scenario(sc, sim_overrides={"stuck_window": 20}).run()
    assert bare.status == "collision"
