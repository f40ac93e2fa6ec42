"""planner.hinge_terms: the vectorised hinge evaluation and the linear factors it hands to iSAM2."""
from __future__ import annotations

import gtsam
import numpy as np

from maps import Circle, World
from planner.factors.obstacle import check_coefficients, obstacle_error
from planner.graph import _spheres, make_layout
from planner.hinge_terms import STICKY_BAND_M, HingeTerms
from planner.planner import PlanAgent

EPS, SIG = 0.2, 0.02


def _setup(v_max=np.inf):
    sdf = World(bounds=(0, 0, 6, 4), primitives=(Circle(center=[3.0, 2.0], radius=0.5),)).sdf(0.05)
    agents = (PlanAgent(id="a", start=[0.5, 2.0], goal=[5.5, 2.0], radius=0.2),
              PlanAgent(id="b", start=[0.5, 1.0], goal=[5.5, 1.0], radius=0.2))
    L = make_layout(2, 11, 2, 1.0, 3)
    off, rad, nS = _spheres(agents, 2)
    coef = check_coefficients(L.dt, 3)[1]
    terms = HingeTerms(L, off, rad, nS, coef, eps=EPS, sigma_obs=SIG, v_max=[v_max, v_max], sigma_velocity=0.01,
                       threshold=0.01)
    t = np.linspace(0, 1, 11)
    X = np.zeros((2, 11, 4))
    X[0, :, 0], X[0, :, 1], X[0, :, 2] = 0.5 + 5 * t, 2.0 + 0.45, 0.5     # grazes the disc from above
    X[1, :, 0], X[1, :, 1], X[1, :, 2] = 0.5 + 5 * t, 1.0, 0.5           # far from it
    return sdf, L, off, rad, coef, terms, X


def test_evaluation_equals_the_obstacle_factor_rows():
    """Errors and Jacobians of every (agent, interval) equal planner.factors.obstacle.obstacle_error's, whitened
    (tolerance 1e-12: the same arithmetic, vectorised over agents and intervals)."""
    sdf, L, off, rad, coef, terms, X = _setup()
    ev = terms.evaluate(X, sdf)
    for a in range(2):
        for k in range(L.n_support - 1):
            e, J0, J1 = obstacle_error(X[a, k], X[a, k + 1], coef, sdf, off[a, :1], rad[a, :1], EPS)
            np.testing.assert_allclose(ev.e[a, k, :, :1], e / SIG, atol=1e-12)
            act = (e > 0)[..., None]
            np.testing.assert_allclose(np.where(act, ev.J0[a, k, :, :1], 0), J0 / SIG, atol=1e-12)
            np.testing.assert_allclose(np.where(act, ev.J1[a, k, :, :1], 0), J1 / SIG, atol=1e-12)
    assert ev.obstacle_active()[0].any() and not ev.obstacle_active()[1].any()
    cheap = terms.evaluate(X, sdf, jac=False)
    np.testing.assert_array_equal(cheap.e, ev.e)
    assert cheap.cost() == ev.cost() > 0
    assert cheap.J0 is None and cheap.J1 is None  # errors only: no Jacobians


def test_linear_factor_is_the_first_order_model_of_the_hinge():
    """The factor made for an active interval has error ½‖r(x̄) + J δ‖² at x̄ + δ: its rows are ε - d for every
    sphere closer than ε + STICKY_BAND_M (the hinge inside ε, continued linearly a band beyond), J their gradient
    (tolerance 1e-9 relative: round-off of the whitened products).  Only active intervals get a factor."""
    sdf, L, off, rad, coef, terms, X = _setup()
    ev = terms.evaluate(X, sdf)
    near = ev.clear <= EPS + 0.3
    g, tags, remove, made = terms.relinearise(ev, near, k_from=0)
    assert not remove and made == len(tags) == int(ev.obstacle_active().sum()) > 0
    assert all(t[1] == 0 for t in tags)  # agent b is far from the disc: no factor
    rng = np.random.default_rng(3)
    band = EPS + STICKY_BAND_M
    for i, (_, a, k) in enumerate(tags):
        assert k < L.n_support - 2  # the disc is mid-route: the last interval (with its t_N row) is not involved
        f = g.at(i)
        d0, d1 = rng.normal(0, 0.01, 4), rng.normal(0, 0.01, 4)
        v = gtsam.Values()
        v.insert(int(L.keys[a, k]), X[a, k] + d0)
        v.insert(int(L.keys[a, k + 1]), X[a, k + 1] + d1)
        eb, J0, J1 = obstacle_error(X[a, k], X[a, k + 1], coef, sdf, off[a, :1], rad[a, :1], band)
        eb = eb.reshape(-1)
        rows = (np.where(eb > 0, eb - STICKY_BAND_M, 0.0) + J0.reshape(-1, 4) @ d0 + J1.reshape(-1, 4) @ d1) / SIG
        want = 0.5 * float(rows @ rows)
        assert abs(f.error(v) - want) <= 1e-9 * want


def test_relinearise_only_what_moved_and_keep_a_hinge_that_just_left():
    """Nothing moved: nothing relinearised.  One state moved beyond the threshold: only its two intervals.
    A hinge pushed just beyond ε (within the sticky band) keeps a factor; pushed far out, it loses it."""
    sdf, L, off, rad, coef, terms, X = _setup()
    ev = terms.evaluate(X, sdf)
    near = np.ones((2, L.n_support - 1), dtype=bool)
    g, tags, _, _ = terms.relinearise(ev, near, k_from=0)
    terms.placed(tags, range(100, 100 + len(tags)))
    g2, tags2, rem2, _ = terms.relinearise(terms.evaluate(X, sdf), near, k_from=0)
    assert not tags2 and not rem2
    k = tags[0][2]
    Y = X.copy()
    Y[0, k + 1, 1] += 0.6                                   # far out: the hinge of intervals k, k+1 goes inactive
    ev3 = terms.evaluate(Y, sdf)
    g3, tags3, rem3, _ = terms.relinearise(ev3, near, k_from=0)
    touched = {(t[1], t[2]) for t in tags3}
    assert touched <= {(0, k), (0, k + 1)} and len(rem3) >= 1
    assert all(not ev3.obstacle_active()[0, kk] or (0, kk) in touched for kk in (k, k + 1))


def test_speed_term_kept_when_only_its_speed_changes():
    """An active speed hinge's linear model is exact for a change of speed along its linearised direction: a
    term whose velocity only grew or shrank along it (by far more than the threshold) keeps its factor; a turn
    of the velocity whose linearisation error ‖v‖ − v̂₀·v exceeds thr² / 2‖v‖ (a move of thr across it) gets a
    new one; a term that went inactive loses its factor."""
    sdf, L, off, rad, coef, terms, X = _setup(v_max=0.4)  # X moves at 0.5 m/s: every speed term active
    ev = terms.evaluate(X, sdf)
    near = np.ones((2, L.n_support - 1), dtype=bool)
    g, tags, _, _ = terms.relinearise(ev, near, k_from=0)
    speed = [t for t in tags if t[0] == "speed"]
    assert len(speed) == 2 * L.n_support  # both agents, every state
    terms.placed(tags, range(100, 100 + len(tags)))
    Y = X.copy()
    Y[1, 3, 2] = 0.45                                    # b at state 3: slower along its direction (Δ 5 cm/s)
    Y[1, 5, 2:4] = 0.5 * np.array([np.cos(0.1), np.sin(0.1)])  # b at state 5: turned by 0.1 rad at 0.5 m/s
    Y[1, 7, 2] = 0.3                                     # b at state 7: below the limit
    g2, tags2, rem2, _ = terms.relinearise(terms.evaluate(Y, sdf), near, k_from=0)
    # the turn: ‖v‖(1 − cos 0.1) = 2.5e-3 m/s > thr² / 2‖v‖ = 1e-4 m/s; the speed change: off by 0 (round-off)
    assert {(t[1], t[2]) for t in tags2 if t[0] == "speed"} == {(1, 5)}
    assert terms.v_idx[1, 3] >= 0 and terms.v_idx[1, 7] == -1 and len(rem2) == 2


def test_evaluation_from_a_support_on_equals_the_full_one_there():
    """evaluate(k_from=k) is the full evaluation from interval / state k on (bit for bit: the same arithmetic on
    a slice) and free before it (no error, infinite clearance): a replan's updates evaluate only its horizon."""
    sdf, L, off, rad, coef, terms, X = _setup(v_max=0.4)
    full = terms.evaluate(X, sdf)
    k = 4
    part = terms.evaluate(X, sdf, k_from=k)
    for name in ("e", "J0", "J1", "clear", "ev", "Jv", "eb"):
        a, b = getattr(full, name), getattr(part, name)
        assert a.shape == b.shape, name
        np.testing.assert_array_equal(b[:, k:], a[:, k:], err_msg=name)
    for name in ("e_end", "J_end", "eb_end"):
        np.testing.assert_array_equal(getattr(part, name), getattr(full, name), err_msg=name)
    assert not part.e[:, :k].any() and not part.ev[:, :k].any() and np.isinf(part.clear[:, :k]).all()
    assert full.obstacle_active()[:, k:].any()  # the grazing agent is active after k too: the check bites
    assert part.cost(k) == full.cost(k) > 0
    cheap = terms.evaluate(X, sdf, jac=False, k_from=k)
    assert cheap.cost(k) == full.cost(k)


def test_rows_and_banded_are_the_full_arrays_read_for_them():
    """Evaluation.rows (the factors' rows of a few intervals, made for them alone) and Evaluation.banded (which
    intervals have a non-zero factor row, without making the rows) equal G / eb read at those rows and
    (eb != 0).any() with the t_N rows, bit for bit, for evaluations from interval 0 and from k on (rows before k
    read zero there)."""
    sdf, L, off, rad, coef, terms, X = _setup(v_max=0.4)
    X = X.copy()
    X[1, :, 1] = 2.0 - 0.5 - 0.21  # b grazes the disc from below too, within the sticky band at some supports
    for k in (0, 3):
        ev = terms.evaluate(X, sdf, k_from=k)
        ref = (ev.eb != 0).any(axis=(2, 3))
        ref[:, -1] |= (ev.eb_end != 0).any(axis=1)
        np.testing.assert_array_equal(ev.banded, ref)
        assert ev.banded.any() and not ev.banded[:, :k].any()
        for a in range(2):
            ks = np.flatnonzero(ref[a])
            ks = np.concatenate([[0], ks]) if k else ks  # a row before k: the zeros of the padded arrays
            G, eb = terms.evaluate(X, sdf, k_from=k).rows(a, ks, 1)
            np.testing.assert_array_equal(G, ev.G[a, ks, :, :1])
            np.testing.assert_array_equal(eb, ev.eb[a, ks, :, :1])
            assert eb.any()


def test_obstacle_blocks_take_rows_in_any_order():
    """obstacle_blocks groups the (agent, interval) rows per agent (agent-major, as np.argwhere gives them); rows
    asked for in another order give the same blocks as the sorted ones (each agent's own intervals)."""
    sdf, L, off, rad, coef, terms, X = _setup()
    ev = terms.evaluate(X, sdf)
    ak = np.array([[0, 3], [1, 4], [0, 5], [1, 6]])
    got = {a: (ks.tolist(), B) for a, ks, _, _, B in terms.obstacle_blocks(ev, ak)}
    ref = {a: (ks.tolist(), B) for a, ks, _, _, B in terms.obstacle_blocks(ev, ak[np.lexsort((ak[:, 1], ak[:, 0]))])}
    assert {a: v[0] for a, v in got.items()} == {0: [3, 5], 1: [4, 6]}
    for a in ref:
        np.testing.assert_array_equal(got[a][1], ref[a][1])
