"""E-CARGO Group Role Assignment: optimality (brute force, Hungarian), integrality, errors, reassignment."""
from __future__ import annotations

import itertools

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.optimize import linear_sum_assignment

from planner.errors import PlannerError
from planner.roles import (Assignment, RoleAssignmentError, RoleInputError, assign_roles, assign_slots,
                           qualification, reassign)
from tests.tolerances import EXACT

# The OSQP path is accepted only with a duality-gap certificate ≤ 1e-7·max(1, |obj|) and the
# Hungarian path is exact, so objectives agree with exact methods to float summation error.
OBJ_TOL = 1e-6


def brute_force(Q, L):
    """Best objective over every way to fill the slots (role j repeated L[j] times) with distinct agents."""
    n = Q.shape[0]
    slots = np.repeat(np.arange(len(L)), L)
    best = -np.inf
    for agents in itertools.permutations(range(n), len(slots)):
        q = Q[list(agents), slots]
        if (q > 0).all():
            best = max(best, float(q.sum()))
    return best


def hungarian(Q, L):
    cols = np.repeat(np.arange(len(L)), L)
    C = np.where(Q[:, cols] > 0, -Q[:, cols], np.inf)
    r, k = linear_sum_assignment(C)
    return float(Q[r, cols[k]].sum())


def check_constraints(a: Assignment, Q, L):
    T = a.T
    assert T.dtype.kind == "i" and np.isin(T, (0, 1)).all()
    np.testing.assert_array_equal(T.sum(axis=0), L)
    assert (T.sum(axis=1) <= 1).all()
    assert not (T.astype(bool) & (np.asarray(Q) <= 0)).any(), "an unqualified pair was assigned"
    assert a.feasible and a.optimal
    assert abs(a.objective - float((np.asarray(Q) * T).sum())) <= EXACT
    for i, j in a.mapping.items():
        assert T[i, j] == 1 and a.roles[i] == j


@st.composite
def small_instance(draw):
    n = draw(st.integers(1, 6))
    m = draw(st.integers(1, 4))
    seed = draw(st.integers(0, 2**32 - 1))
    rng = np.random.default_rng(seed)
    Q = rng.random((n, m))
    Q[rng.random((n, m)) < draw(st.sampled_from([0.0, 0.3]))] = 0.0
    L = np.array(draw(st.lists(st.integers(0, 2), min_size=m, max_size=m)))
    return Q, L


@settings(max_examples=150, deadline=None)
@given(small_instance())
def test_matches_brute_force_on_small_instances(inst):
    Q, L = inst
    best = brute_force(Q, L)
    if best == -np.inf:  # no feasible assignment: must be reported, naming roles
        with pytest.raises(RoleAssignmentError) as ei:
            assign_roles(Q, L)
        assert ei.value.roles and all(L[j] > 0 for j in ei.value.roles)
        return
    a = assign_roles(Q, L)
    check_constraints(a, Q, L)
    assert a.objective == pytest.approx(best, abs=OBJ_TOL)


@pytest.mark.parametrize("seed,n,m", [(0, 50, 20), (1, 80, 30), (2, 100, 40), (3, 60, 25)])
def test_matches_hungarian_on_large_instances(seed, n, m):
    rng = np.random.default_rng(seed)
    Q = rng.random((n, m))
    Q[rng.random((n, m)) < 0.2] = 0.0
    L = rng.integers(1, 4, m)
    while L.sum() > n:
        L[rng.integers(m)] -= 1
        L = np.maximum(L, 0)
    a = assign_roles(Q, L)
    check_constraints(a, Q, L)
    assert a.objective == pytest.approx(hungarian(Q, L), abs=OBJ_TOL)
    # random continuous Q: unique optimum, so the OSQP path must succeed without the fallback
    assert a.solver in ("osqp", "osqp-tight") and a.integral and a.gap <= 1e-7 * max(1, a.objective)


def test_distance_based_instance_uses_osqp_and_is_integral():
    rng = np.random.default_rng(7)
    P = rng.uniform(0, 10, (30, 2))
    S = rng.uniform(0, 10, (12, 2))
    Q = qualification(P, ["2wmr"] * 30, np.ones(30), S, [None] * 12, distance_scale=3.0)
    a = assign_roles(Q, np.ones(12, int))
    assert a.solver.startswith("osqp") and a.integral
    assert np.isfinite(a.lp_objective) and a.lp_objective == pytest.approx(a.objective, abs=1e-3)


def test_exact_ties_fall_back_to_hungarian_and_stay_integral():
    Q = np.full((4, 2), 0.5)  # every assignment ties: OSQP returns the face centre (0.25 each)
    a = assign_roles(Q, [1, 1])
    check_constraints(a, Q, [1, 1])
    assert a.solver == "hungarian" and not a.integral and "fallback" in a.message
    assert a.objective == pytest.approx(1.0, abs=EXACT)


def test_zero_qualification_is_never_assigned_even_when_it_would_pay():
    # agent 0 is best for role 1 by far but unqualified for role 0; role 0 only fits agent 0 and 1
    Q = np.array([[0.0, 1.0], [0.1, 0.0], [0.0, 0.9]])
    a = assign_roles(Q, [1, 1])
    assert a.mapping == {0: 1, 1: 0}
    Q2 = np.array([[0.0, 1.0], [0.0, 0.2]])
    with pytest.raises(RoleAssignmentError, match="role 0 needs 1 but only 0"):
        assign_roles(Q2, [1, 0])


def test_infeasible_requirements_name_the_roles():
    Q = np.ones((3, 3))
    with pytest.raises(RoleAssignmentError, match="4 agents in total but the team has only 3"):
        assign_roles(Q, [2, 1, 1])
    Q = np.array([[1, 1, 0], [1, 1, 0], [1, 1, 0], [0, 0, 1.0]])
    # roles 0 and 1 each have 3 qualified agents for 2 places, but together they need 4 of those 3
    with pytest.raises(RoleAssignmentError, match="Hall") as ei:
        assign_roles(Q, [2, 2, 0])
    assert set(ei.value.roles) == {0, 1}
    Q = np.array([[1, 0, 0], [1, 0, 0], [1, 1, 1.0]])
    with pytest.raises(RoleAssignmentError) as ei:
        assign_roles(Q, [1, 1, 1], role_names=["L1", "L2", "F1"])
    assert set(ei.value.roles) == {1, 2} and "'L2'" in str(ei.value) and "'F1'" in str(ei.value)
    assert isinstance(ei.value, ValueError) and isinstance(ei.value, PlannerError)


@pytest.mark.parametrize("Q,L,msg", [
    (np.array([[0.5, np.nan]]), [1, 0], "finite"),
    (np.array([[1.5, 0.2]]), [1, 0], r"\[0, 1\]"),
    (np.array([0.5, 0.2]), [1], "matrix"),
    (np.array([[0.5, 0.2]]), [1], "one requirement per role"),
    (np.array([[0.5, 0.2]]), [0.5, 0], "integers"),
    (np.array([[0.5, 0.2]]), [-1, 0], "non-negative"),
])
def test_bad_input_raises(Q, L, msg):
    with pytest.raises(RoleInputError, match=msg):
        assign_roles(Q, L)


def test_zero_requirements_give_empty_assignment():
    a = assign_roles(np.ones((3, 2)), [0, 0])
    assert a.solver == "none" and a.mapping == {} and a.objective == 0.0


def test_reassignment_after_removal():
    rng = np.random.default_rng(3)
    Q = rng.random((8, 3))
    L = np.array([2, 1, 1])
    before = assign_roles(Q, L)
    gone = int(np.flatnonzero(before.roles == 0)[0])
    after = reassign(Q, L, [gone], previous=before)
    Q2 = Q.copy()
    Q2[gone] = 0
    check_constraints(after, Q2, L)
    assert after.roles[gone] == -1
    # optimal for the reduced team (keep-bonus 1e-6 per previous pair bounds the loss)
    assert after.objective == pytest.approx(brute_force(Q2, L), abs=1e-6 * L.sum() + OBJ_TOL)


def test_reassignment_keeps_unaffected_agents_on_ties():
    # agents 0..3 identical: any two of them may fill role 0 at equal objective
    Q = np.array([[0.5, 0.0], [0.5, 0.0], [0.5, 0.0], [0.5, 0.0], [0.0, 0.7]])
    L = [2, 1]
    before = assign_roles(Q, L)
    on0 = np.flatnonzero(before.roles == 0)
    stay, gone = int(on0[0]), int(on0[1])
    after = reassign(Q, L, [gone], previous=before)
    assert after.roles[stay] == 0 and after.roles[4] == 1 and after.roles[gone] == -1
    assert after.objective == pytest.approx(1.7, abs=OBJ_TOL)
    assert "2 of 2 unaffected agents kept" in after.message


def test_reassignment_infeasible_after_removal_names_role():
    Q = np.array([[1.0, 0.0], [0.0, 1.0], [0.3, 0.0]])
    with pytest.raises(RoleAssignmentError) as ei:
        reassign(Q, [1, 1], [1])
    assert ei.value.roles == (1,)
    with pytest.raises(RoleInputError, match="agent indices"):
        reassign(Q, [1, 1], [7])


def test_qualification_formula():
    P = np.array([[0.0, 0.0], [3.0, 4.0], [0.0, 1.0]])
    S = np.array([[0.0, 0.0], [0.0, 1.0]])
    Q = qualification(P, ["2wmr", "2wmr", "quad"], [1.0, 0.5, 1.0], S,
                      [{"2wmr": 1.0, "quad": 0.5}, "2wmr"], distance_scale=2.0)
    expect = np.array([
        [1.0, np.exp(-0.5)],
        [0.5 * np.exp(-2.5), 0.5 * np.exp(-np.hypot(3, 3) / 2)],
        [0.5 * np.exp(-0.5), 0.0],  # quad may not take role 1
    ])
    np.testing.assert_allclose(Q, expect, rtol=EXACT, atol=0)
    Q = qualification(P, ["a"] * 3, [1.0, 0.0, 1.0], S, [None, ("a", "b")], distance_scale=1.0, max_distance=2.0)
    assert Q[1].max() == 0.0  # health 0
    assert Q[0, 0] == 1.0 and Q[2, 1] == 1.0
    far = qualification([[1e4, 0]], ["a"], [1.0], [[0, 0]], [None], distance_scale=1.0)
    assert far[0, 0] > 0  # distance alone never forbids


@pytest.mark.parametrize("kw,msg", [
    (dict(agent_health=[1.2]), r"\[0, 1\]"),
    (dict(agent_positions=[[np.nan, 0]]), "finite"),
    (dict(distance_scale=0.0), "positive"),
    (dict(role_types=[{"a": 2.0}]), "fitness"),
    (dict(agent_types=["a", "b"]), "one label per agent"),
])
def test_qualification_bad_input(kw, msg):
    args = dict(agent_positions=[[0, 0]], agent_types=["a"], agent_health=[1.0], role_starts=[[1, 1]],
                role_types=[None], distance_scale=1.0)
    args.update(kw)
    with pytest.raises(RoleInputError, match=msg):
        qualification(**args)


def test_assign_slots_by_id():
    ids = ["tb1", "tb2", "cf1", "tb3"]
    pos = [[0, 0], [5, 0], [0, 5], [10, 10]]
    types = ["2wmr", "2wmr", "quadrotor", "2wmr"]
    out = assign_slots(ids, pos, types, [1, 1, 1, 1], ["lead", "left", "air"], [[5, 1], [0, 1], [1, 5]],
                       ["2wmr", "2wmr", "quadrotor"], {"lead": 1, "left": 1, "air": 1})
    assert out == {"tb2": "lead", "tb1": "left", "cf1": "air"}
    with pytest.raises(RoleAssignmentError, match="'air'"):
        assign_slots(ids, pos, types, [1, 1, 0, 1], ["lead", "air"], [[5, 1], [1, 5]],
                     ["2wmr", "quadrotor"], [1, 1])
    with pytest.raises(RoleInputError, match="unknown slots"):
        assign_slots(ids, pos, types, [1] * 4, ["a"], [[0, 0]], [None], {"b": 1})
