"""Trajectory.sample: the GP interpolation of planner.gp, its derivative, holding outside the horizon."""
import numpy as np
import pytest

from planner import Trajectory, gp
from planner.errors import InvalidProblemError, NonFiniteInputError
from tests.tolerances import EXACT, FD_JACOBIAN


@pytest.fixture
def traj(rng):
    t = np.arange(6) * 0.8
    X = rng.normal(size=(6, 4))
    return Trajectory(agent_id="L1", times=t, states=X, role="L1")


def test_sample_at_support_times_returns_states(traj):
    p, v, a = traj.sample(traj.times)
    np.testing.assert_allclose(p, traj.positions, atol=1e-12)
    np.testing.assert_allclose(v, traj.velocities, atol=1e-12)
    assert a.shape == (6, 2)


def test_sample_between_is_gp_interpolation(traj):
    t = 0.8 * 2 + 0.3
    lam, psi = gp.interpolation(0.8, 0.3, 1.0, dim=2)
    x = lam @ traj.states[2] + psi @ traj.states[3]
    p, v, _ = traj.sample(t)
    assert p.shape == (2,)
    np.testing.assert_allclose(p, x[:2], atol=EXACT)
    np.testing.assert_allclose(v, x[2:], atol=EXACT)


def test_acceleration_is_derivative_of_velocity(traj):
    t = np.array([0.1, 0.9, 2.5, 3.9])
    h = 1e-6
    _, v1, _ = traj.sample(t + h)
    _, v0, _ = traj.sample(t - h)
    _, _, a = traj.sample(t)
    np.testing.assert_allclose(a, (v1 - v0) / (2 * h), atol=FD_JACOBIAN)
    p1, _, _ = traj.sample(t + h)
    p0, _, _ = traj.sample(t - h)
    np.testing.assert_allclose(traj.sample(t)[1], (p1 - p0) / (2 * h), atol=FD_JACOBIAN)


def test_holds_end_positions_outside_horizon(traj):
    p, v, a = traj.sample(np.array([-1.0, 10.0]))
    np.testing.assert_allclose(p, [traj.positions[0], traj.positions[-1]])
    np.testing.assert_array_equal(v, 0)
    np.testing.assert_array_equal(a, 0)


def test_non_uniform_times_and_shapes(rng):
    t = np.array([0.0, 0.5, 1.7, 2.0])
    X = rng.normal(size=(4, 6))
    tr = Trajectory(agent_id="q", times=t, states=X)
    assert tr.dim == 3
    lam, psi = gp.interpolation(1.2, 0.4, 1.0, dim=3)
    np.testing.assert_allclose(tr.sample(0.9)[0], (lam @ X[1] + psi @ X[2])[:3], atol=EXACT)
    p, v, a = tr.sample(np.zeros((2, 3)) + 1.0)
    assert p.shape == (2, 3, 3)
    t_d, p_d = tr.dense_positions(4)
    np.testing.assert_allclose(p_d, tr.sample(t_d)[0], atol=1e-12)


def test_dense_positions_fast_path_matches_sample(traj):
    t, p = traj.dense_positions(7)
    assert t[0] == traj.times[0] and t[-1] == traj.times[-1] and len(t) == 5 * 7 + 1
    np.testing.assert_allclose(p, traj.sample(t)[0], atol=1e-12)


def test_team_dense_positions_are_each_agents_own(rng):
    """A team sampled at once (shared uniform times) gives each agent's own dense positions, bit for bit (the
    same element-wise products and sums), in 2-D and 3-D; on non-uniform times, each agent's own GP interpolation
    (1e-12: the same formula)."""
    from planner.trajectory import team_dense_positions

    for dim in (2, 3):
        t = 1.5 + np.arange(7) * 0.4
        X = rng.normal(size=(3, 7, 2 * dim))
        tt, P = team_dense_positions(t, X, 5)
        assert P.shape == (3, 6 * 5 + 1, dim)
        for a in range(3):
            ta, pa = Trajectory(agent_id=f"a{a}", times=t, states=X[a]).dense_positions(5)
            np.testing.assert_array_equal(tt, ta)
            np.testing.assert_array_equal(P[a], pa)
            np.testing.assert_allclose(pa, Trajectory(agent_id="x", times=t, states=X[a]).sample(ta)[0], atol=1e-12)
    # times that are not one uniform step: each agent sampled on its own (GP interpolation at the dense times)
    t = np.array([0.0, 1.0, 3.0, 4.0])
    X = rng.normal(size=(2, 4, 4))
    tt, P = team_dense_positions(t, X, 3)
    for a in range(2):
        tr = Trajectory(agent_id="a", times=t, states=X[a])
        np.testing.assert_allclose(P[a], tr.sample(tt)[0], atol=1e-12)


def test_dict_roundtrip(traj):
    d = traj.to_dict()
    assert set(d) == {"t", "x", "y", "vx", "vy", "role"}
    back = Trajectory.from_dict("L1", d)
    np.testing.assert_allclose(back.states, traj.states)
    assert back.role == "L1"


def test_bad_trajectories():
    with pytest.raises(InvalidProblemError):
        Trajectory(agent_id="a", times=[0.0, 1.0], states=np.zeros((3, 4)))
    with pytest.raises(InvalidProblemError):
        Trajectory(agent_id="a", times=[0.0, 0.0], states=np.zeros((2, 4)))
    with pytest.raises(NonFiniteInputError):
        Trajectory(agent_id="a", times=[0.0, 1.0], states=np.full((2, 4), np.nan))
    tr = Trajectory(agent_id="a", times=[0.0, 1.0], states=np.zeros((2, 4)))
    with pytest.raises(NonFiniteInputError):
        tr.sample(np.nan)
