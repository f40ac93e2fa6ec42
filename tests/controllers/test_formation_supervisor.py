"""The per-step formation supervisor on ideally tracking teams (no dynamics: agents sit on their slots)."""
import math

import numpy as np
import pytest

from controllers.errors import ControllerValueError
from controllers.formation import (FormationParams, FormationSupervisor, build_topology, rotate_offsets, select_leaders,
                                   square)
from controllers.formation.shapes import formation_from_scenario
from controllers.graph import unreachable_agents
from maps.raycast import LidarSpec, scan, scan_to_points
from maps.scenario import load_scenario
from tests.tolerances import EXACT

SPEC = LidarSpec()
R = 0.105


def _cloud(world, X, heading=0.0):
    poses = np.column_stack([X, np.full(len(X), heading)])
    return scan_to_points(poses, scan(poses, world, SPEC, other_agents=(X, np.full(len(X), R))), SPEC)


def test_three_goals_leaders_reselected_at_every_goal_and_gap_passed():
    sc = load_scenario("ch5_three_goals")
    ids, shape, _ = formation_from_scenario(sc)
    prm = FormationParams.from_section(sc.section("formation"), expand_after_all=True)
    sup = FormationSupervisor(shape, prm, goals=sc.goals, goal_tolerance=0.15)
    c, off, v, dt = np.zeros(2), shape.offsets, 0.25, 0.4
    legs, min_d, scales = {}, np.inf, []
    for _ in range(400):
        X = c + off
        st = sup.step(X, _cloud(sc.world, X), dt=dt)
        assert unreachable_agents(st.adjacency, st.pinning).size == 0
        assert np.all(st.pinning[st.leaders] == 1) and st.pinning.sum() == len(st.leaders)
        if st.done:
            break
        legs.setdefault(st.goal_index, st.leaders.tolist())
        off = st.offsets
        min_d = min(min_d, float(sc.world.distance(c + off).min()))
        scales.append(st.shape.scale_leader)
        d = st.goal - c
        c = c + d / np.hypot(*d) * min(v * dt, np.hypot(*d))
    assert st.done and sup.leader_changes == 3
    # leaders of each leg are those of Table 5.1 seen from where the leg starts
    starts = [np.zeros(2)] + [np.asarray(g) for g in sc.goals[:-1]]
    for k, (s0, g) in enumerate(zip(starts, sc.goals)):
        assert legs[k] == select_leaders(shape.offsets, s0, g).tolist()
    assert [ids[i] for i in legs[0]] == ["r2", "r3"]
    assert min(scales) == pytest.approx((1.2 - prm.clearance - 2 * R) / 1.0, abs=1e-9)  # shrunk for the 1.2 m gap
    assert min_d > R  # with expand_after_all an ideally tracking team never touches the wall


def test_fixed_topology_and_reference_heading():
    sc = load_scenario("ch6_tri_line")
    ids, shape, fs = formation_from_scenario(sc)
    A = np.zeros((3, 3))
    A[1, 0] = A[2, 0] = A[2, 1] = 1  # r2 <- r1, r3 <- r1, r2
    sup = FormationSupervisor(fs.shapes[0], FormationParams.from_section(sc.section("formation")),
                              formation_set=fs, adjacency=A, pinning=[1, 0, 0])
    c = np.zeros(2)
    X = c + fs.shapes[0].offsets
    st = sup.step(X, _cloud(sc.world, X), dt=0.2, centre=c, heading=0.0)
    assert st.leaders.tolist() == [0] and np.array_equal(st.adjacency, A)
    assert st.variable is not None and st.height == pytest.approx(1.0)
    with pytest.raises(ControllerValueError, match="heading"):
        sup.step(X, _cloud(sc.world, X), dt=0.2)  # no goals: the heading must be given


def test_offsets_rotate_with_the_reference():
    sq = square(0.8)
    sup = FormationSupervisor(sq, FormationParams(rotate_with_reference=True))
    X = sq.offsets.copy()
    st0 = sup.step(X, np.zeros((0, 2)), dt=0.1, heading=0.3)
    assert np.allclose(st0.offsets, sq.offsets, atol=EXACT)
    st = sup.step(X, np.zeros((0, 2)), dt=0.1, heading=0.3 + math.pi / 6)
    assert np.allclose(st.offsets, rotate_offsets(sq.offsets, math.pi / 6), atol=EXACT)


def test_supervisor_input_errors():
    sq = square(1.0)
    sup = FormationSupervisor(sq, goals=[(5.0, 0.0)])
    with pytest.raises(ControllerValueError, match="positions"):
        sup.step(np.zeros((3, 2)), np.zeros((0, 2)), dt=0.1)
    with pytest.raises(ControllerValueError, match="goal_tolerance"):
        FormationSupervisor(sq, goal_tolerance=0.0)
    with pytest.raises(ControllerValueError, match="goals"):
        FormationSupervisor(sq, goals=[(np.nan, 0.0)])
    A, b = build_topology(sq.offsets, [0, 3])
    fixed = FormationSupervisor(sq, goals=[(5.0, 0.0)], adjacency=A, pinning=b)
    st = fixed.step(sq.offsets, np.zeros((0, 2)), dt=0.1)
    assert st.leaders.tolist() == [0, 3] and st.leaders_changed
    only = FormationSupervisor(sq, goals=[(0.0, 5.0)], leaders=[0, 1])  # fixed leaders, topology built once
    st = only.step(sq.offsets, np.zeros((0, 2)), dt=0.1)
    assert st.leaders.tolist() == [0, 1] and st.pinning.tolist() == [1, 1, 0, 0]
    with pytest.raises(ControllerValueError, match="fixed team"):
        FormationSupervisor(sq, adjacency=A)  # no pinning, no leaders


def test_decentralised_leader_choice_through_leader_fn():
    from controllers.formation import CentreEstimator, LeaderConsensus, decentralised_choices

    sc = load_scenario("ch5_decentralised")
    ids, shape, _ = formation_from_scenario(sc)
    A = np.ones((4, 4)) - np.eye(4)
    X = np.array([a.start[:2] for a in sc.agents])  # a vertical line, not yet the square
    est = CentreEstimator(shape.offsets, A, dt=0.02, params=FormationParams(delay_max=0.5), rng=1, positions=X)
    for _ in range(200):
        est.step(X)
    cons = LeaderConsensus(A, delay_steps=est.delay_steps, rng=2)

    def agreed(centre, goal):
        masks, C = decentralised_choices(shape.offsets, est.estimates, goal)
        cons.reset(masks, C)
        cons.run(500)
        assert cons.agreed
        return np.flatnonzero(cons.held_choices()[0])

    sup = FormationSupervisor(shape, goals=sc.goals, leader_fn=agreed)
    st = sup.step(X, np.zeros((0, 2)), dt=0.02)
    assert st.leaders.tolist() == select_leaders(shape.offsets, X.mean(axis=0), sc.goals[0]).tolist()
    with pytest.raises(ControllerValueError, match="leader_fn returned"):
        FormationSupervisor(shape, goals=sc.goals, leader_fn=lambda c, g: [9]).step(X, np.zeros((0, 2)), dt=0.02)
