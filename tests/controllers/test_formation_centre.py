"""Decentralised centre estimation under random bounded delays and leader consensus (SPEC §5.3)."""
import math

import numpy as np
import pytest

from controllers.errors import ControllerValueError
from controllers.formation import (CentreEstimator, FormationParams, LeaderConsensus, decentralised_choices, hexagon,
                                   leader_confidence, select_leaders, share_weights, square)
from tests.tolerances import EXACT


def _ring(n):
    A = np.zeros((n, n))
    for i in range(n):
        A[i, (i + 1) % n] = A[i, (i - 1) % n] = 1
    return A


def _path(n):  # directed chain i <- i+1 plus back-edges: connected, not complete
    A = np.zeros((n, n))
    for i in range(n - 1):
        A[i, i + 1] = A[i + 1, i] = 1
    return A


@pytest.mark.parametrize("graph", [_ring, _path])
def test_estimate_converges_to_true_centre_under_random_delays(graph):
    off = hexagon(1.0).offsets
    n = len(off)
    A = graph(n)
    dt = 0.05
    prm = FormationParams(delay_max=0.25)  # D = 5 steps
    centre = np.array([3.0, -2.0])
    pos = centre + off
    rng = np.random.default_rng(7)
    est = CentreEstimator(off, A, dt=dt, params=prm, rng=rng, positions=pos,
                          initial=rng.uniform(-10, 10, size=(n, 2)))  # arbitrary initial beliefs
    assert est.delay_steps == 5
    e0 = np.abs(est.estimates - centre).max()
    # contraction: factor d/(d+1) = 2/3 per window of D steps -> after 400 steps <= (2/3)^80 · e0 ~ 1e-14 · e0
    for _ in range(400):
        est.step(pos)
    err = np.abs(est.estimates - centre).max()
    assert err <= (2 / 3) ** 80 * e0 + EXACT


def test_static_agents_off_formation_converge_to_the_fixed_point_within_the_spread():
    off = square(1.5).offsets
    A = _ring(4)
    rng = np.random.default_rng(11)
    pos = np.array([[0.0, 1.2], [0.0, 0.4], [0.0, -0.4], [0.0, -1.2]])  # a vertical line, not the square
    est = CentreEstimator(off, A, dt=0.02, params=FormationParams(delay_max=0.1), rng=rng, positions=pos)
    for _ in range(600):
        est.step(pos)
    fp = est.fixed_point(pos)
    assert np.abs(est.estimates - fp).max() <= 1e-9
    z = pos - off
    assert np.all(est.estimates >= z.min(axis=0) - EXACT) and np.all(est.estimates <= z.max(axis=0) + EXACT)


def test_moving_formation_lags_at_most_the_delay_bound():
    off = square(1.0).offsets
    A = _ring(4)
    dt, v = 0.02, np.array([0.2, 0.1])
    prm = FormationParams(delay_max=0.2)
    est = CentreEstimator(off, A, dt=dt, params=prm, rng=3, positions=off)
    c = np.zeros(2)
    worst = 0.0
    for k in range(1500):
        c = c + v * dt
        est.step(c + off)
        if k > 500:
            worst = max(worst, np.hypot(*(est.estimates - c).T).max())
    bound = (A.sum(1).max() + 1) * np.hypot(*v) * est.delay_steps * dt
    assert 0 < worst <= bound


def test_estimator_is_reproducible_with_a_seed():
    off = hexagon(1.0).offsets
    pos = off + np.random.default_rng(0).normal(scale=0.2, size=off.shape)
    runs = []
    for _ in range(2):
        est = CentreEstimator(off, _ring(6), dt=0.05, rng=42, positions=pos)
        for _ in range(30):
            est.step(pos)
        runs.append(est.estimates)
    assert np.array_equal(runs[0], runs[1])


def test_share_weights_5_8():
    off = square(1.0).offsets  # (+,+) (-,+) (-,-) (+,-)
    A = np.zeros((4, 4))
    A[0, 1] = A[0, 3] = 1  # agent 0 hears 1 and 3
    F = share_weights(off, A)
    # x-offsets in N*_0 = {0, 1, 3}: +0.5 (agents 0, 3), -0.5 (agent 1)
    assert np.allclose(F[0, :, 0], [0.5, 1.0, 0.0, 0.5])
    # y-offsets: +0.5 (agents 0, 1), -0.5 (agent 3)
    assert np.allclose(F[0, :, 1], [0.5, 0.5, 0.0, 1.0])
    assert np.all(F[1:, 0, :][A[1:, 0] == 0] == 0)  # no weight without an edge


def test_estimator_input_errors():
    off = square(1.0).offsets
    with pytest.raises(ControllerValueError, match="adjacency"):
        CentreEstimator(off, np.ones((4, 4)), dt=0.1)  # non-zero diagonal
    with pytest.raises(ControllerValueError, match="dt"):
        CentreEstimator(off, _ring(4), dt=0.0)
    est = CentreEstimator(off, _ring(4), dt=0.1)
    with pytest.raises(ControllerValueError, match="positions"):
        est.step(np.full((4, 2), np.nan))


def test_confidence_is_largest_straight_through_the_leading_side():
    sq = square(1.0).offsets
    lead = np.zeros(4, bool)
    lead[[0, 3]] = True  # right side
    C, D = leader_confidence(sq, lead[None], np.zeros((1, 2)), (5.0, 0.0))
    assert C[0] == pytest.approx(1.0, abs=EXACT) and D[0] == pytest.approx(0.0, abs=EXACT)
    # at the sector boundary (45°) the choice is least certain: D = π/n for the n = 4 square
    C, D = leader_confidence(sq, lead[None], np.zeros((1, 2)), (1.0, 1.0))
    assert D[0] == pytest.approx(math.pi / 4, abs=EXACT) and C[0] == pytest.approx(math.exp(-math.pi / 4), abs=EXACT)
    # deeper into the region -> larger C
    angles = np.radians([40, 30, 20, 10, 0])
    goals = np.column_stack([np.cos(angles), np.sin(angles)]) * 3
    Cs = [leader_confidence(sq, lead[None], np.zeros((1, 2)), g)[0][0] for g in goals]
    assert np.all(np.diff(Cs) > 0)


def test_consensus_agrees_on_the_most_confident_choice_under_delays():
    off = square(1.5).offsets
    goal = np.array([2.5, -1.0])
    true_c = np.array([0.0, 0.0])
    rng = np.random.default_rng(5)
    estimates = true_c + rng.normal(scale=0.6, size=(4, 2))  # agents disagree about the centre
    masks, C = decentralised_choices(off, estimates, goal)
    for i in range(4):
        assert np.flatnonzero(masks[i]).tolist() == select_leaders(off, estimates[i], goal).tolist()
    cons = LeaderConsensus(_ring(4), delay_steps=3, rng=rng)
    cons.reset(masks, C)
    steps = cons.run(200)
    assert cons.agreed and steps < 200
    best = int(np.argmax(C))
    assert np.all(cons.origin == best)
    assert np.all(cons.held_choices() == masks[best])
    # reset at the next goal starts over with the new own choices
    masks2, C2 = decentralised_choices(off, estimates, (-3.0, 2.0))
    cons.reset(masks2, C2)
    assert np.array_equal(cons.origin, np.arange(4))
    cons.run(200)
    assert np.all(cons.origin == int(np.argmax(C2)))


def test_consensus_never_adopts_its_own_echo():
    A = _path(3)  # 0 - 1 - 2
    cons = LeaderConsensus(A, delay_steps=2, rng=0)
    cons.reset(np.eye(3, dtype=bool), np.array([0.9, 0.2, 0.1]))
    cons.run(100)
    assert np.all(cons.origin == 0)
    # agent 0 re-rates its own choice lower; its old 0.9 message is still held by 1 and 2 and comes back
    cons.update_own(np.array([0.05, 0.2, 0.1]))
    for _ in range(20):
        cons.step()
        assert cons.origin[0] == 0 and cons.conf[0] == pytest.approx(0.05)  # the echo is ignored
    assert np.all(cons.origin[1:] == 0)
    with pytest.raises(ControllerValueError):
        LeaderConsensus(A).step()  # reset first
