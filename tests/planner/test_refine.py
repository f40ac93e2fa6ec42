"""CasADi/IPOPT kinodynamic refinement: dynamics, limits, initial heading, tube, clearance, failures, bad input."""
from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest

from maps import Circle, World
from planner.errors import InvalidParameterError, InvalidProblemError, NonFiniteInputError, PlannerError
from planner.refine import RefinedTrajectory, RefineParams, refine
from tests.tolerances import EXACT, FD_JACOBIAN, SDF_BSPLINE_VS_BILINEAR, UNICYCLE_RK4

# IPOPT returns the final iterate projected into the original variable bounds (honor_original_bounds),
# and inequality constraints hold to its constr_viol_tol 1e-8
BOUND_TOL = 1e-8


def gp_line(p0, p1, T, K):
    """A GP-like path: smooth-step from p0 to p1 (rest to rest), positions and velocities at K nodes."""
    t = np.linspace(0.0, T, K)
    s = t / T
    sm = 3 * s**2 - 2 * s**3
    dsm = (6 * s - 6 * s**2) / T
    p0, p1 = np.asarray(p0, float), np.asarray(p1, float)
    return t, p0 + (p1 - p0) * sm[:, None], (p1 - p0) * dsm[:, None]


def chain_integrate(r: RefinedTrajectory):
    """Exact unicycle arcs from the first state with the refined piecewise-constant controls."""
    x, y, th = [r.x[0]], [r.y[0]], [r.theta[0]]
    for k in range(len(r.t) - 1):
        h = r.t[k + 1] - r.t[k]
        v, w = r.v[k], r.omega[k]
        # fine explicit sub-stepping of the exact arc formula (independent of the module's helper)
        n = 50
        dt = h / n
        xi, yi, ti = x[-1], y[-1], th[-1]
        for _ in range(n):
            if abs(w) > 1e-12:
                xi += v / w * (np.sin(ti + w * dt) - np.sin(ti))
                yi += -v / w * (np.cos(ti + w * dt) - np.cos(ti))
            else:
                xi += v * dt * np.cos(ti)
                yi += v * dt * np.sin(ti)
            ti += w * dt
        x.append(xi), y.append(yi), th.append(ti)
    return np.array(x), np.array(y), np.array(th)


def ang_diff(a, b):
    return np.abs(np.angle(np.exp(1j * (np.asarray(a) - np.asarray(b)))))


@pytest.fixture(scope="module")
def turn_case():
    """GP path along +x while the robot faces +y (orthogonal start)."""
    t, P, V = gp_line([0, 0], [2, 0], 15.0, 50)
    prm = RefineParams.for_robot("mixed", robot_radius=0.105)
    return t, P, V, prm, refine(t, P, V, theta0=np.pi / 2, params=prm)


def test_dynamics_limits_initial_state_and_tube(turn_case):
    t, P, V, prm, r = turn_case
    assert r.success and r.status == "SUCCEEDED", r.message
    # starts at the robot's real pose
    assert r.x[0] == P[0, 0] and r.y[0] == P[0, 1] and r.theta[0] == pytest.approx(np.pi / 2, abs=EXACT)
    # limits
    assert np.abs(r.v).max() <= prm.v_max + BOUND_TOL
    assert np.abs(r.omega).max() <= prm.omega_max + BOUND_TOL
    # tube at every node
    G = r.gp_positions  # the GP on the refinement grid (intervals > max_step_s split)
    dev = np.hypot(r.x - G[:, 0], r.y - G[:, 1])
    assert dev.max() <= prm.tube_radius + BOUND_TOL and r.max_tube_deviation_m == pytest.approx(dev.max())
    # dynamics: integrating the controls reproduces the states
    x, y, th = chain_integrate(r)
    assert np.abs(x - r.x).max() <= UNICYCLE_RK4 and np.abs(y - r.y).max() <= UNICYCLE_RK4
    assert ang_diff(th, r.theta).max() <= UNICYCLE_RK4
    assert r.max_dynamics_error_m <= UNICYCLE_RK4


def test_orthogonal_start_turns_then_reaches_goal(turn_case):
    t, P, V, prm, r = turn_case
    # turns clockwise towards +x first at a real turn rate, barely moving meanwhile
    assert r.omega[0] < -0.5
    early = r.t <= 2.0
    assert np.all(np.diff(r.theta[early]) < 0)
    assert r.theta[early][-1] < 0.2
    assert np.hypot(r.x[early] - P[0, 0], r.y[early] - P[0, 1]).max() < 0.1
    # and still ends at the GP goal with the GP's heading
    assert np.hypot(r.x[-1] - P[-1, 0], r.y[-1] - P[-1, 1]) < 0.01
    assert ang_diff(r.theta[-1], 0.0) < 0.05


def test_backwards_start_without_reverse_turns_around():
    t, P, V = gp_line([0, 0], [2, 1], 16.0, 40)
    r = refine(t, P, V, theta0=np.pi + 0.46, params=RefineParams.for_robot("burger", allow_reverse=False))
    assert r.success, r.message
    assert r.v.min() >= -BOUND_TOL
    assert np.hypot(r.x[-1] - 2, r.y[-1] - 1) < 0.01
    assert np.abs(r.omega).max() <= 2.84 + BOUND_TOL


def test_sample_is_consistent_with_nodes_and_velocity(turn_case):
    _, _, _, _, r = turn_case
    p, v, a = r.sample(r.t[:-1])
    np.testing.assert_allclose(p, r.positions[:-1], atol=EXACT)
    np.testing.assert_allclose(v, np.column_stack([r.v[:-1] * np.cos(r.theta[:-1]),
                                                   r.v[:-1] * np.sin(r.theta[:-1])]), atol=EXACT)
    # velocity is the time derivative of the sampled position inside an interval
    tm = 0.5 * (r.t[3] + r.t[4])
    hfd = 1e-6
    fd = (r.sample(tm + hfd)[0] - r.sample(tm - hfd)[0]) / (2 * hfd)
    np.testing.assert_allclose(fd, r.sample(tm)[1], atol=FD_JACOBIAN)
    fd_a = (r.sample(tm + 1e-4)[1] - r.sample(tm - 1e-4)[1]) / 2e-4
    np.testing.assert_allclose(fd_a, r.sample(tm)[2], atol=1e-4)  # h=1e-4 on a smooth arc: error ~ h^2
    # end of an interval meets the next node (exact arc vs RK4 node)
    np.testing.assert_allclose(r.sample(r.t[5] - 1e-12)[0], r.positions[5], atol=UNICYCLE_RK4)
    # after the end: hold still; pose and controls helpers
    P3, V3, A3 = r.sample_many([r.t[3], r.t[4]])
    assert P3.shape == (2, 2) and np.allclose(P3, r.positions[3:5], atol=EXACT)
    p_end, v_end, a_end = r.sample(r.t[-1] + 5.0)
    np.testing.assert_allclose(p_end, r.positions[-1], atol=EXACT)
    assert not v_end.any() and not a_end.any()
    x, y, th = r.pose(r.t[2])
    assert (x, y) == pytest.approx(tuple(r.positions[2]), abs=EXACT) and th == pytest.approx(r.theta[2], abs=EXACT)
    assert r.controls(r.t[2]) == pytest.approx((r.v[2], r.omega[2]), abs=EXACT)
    assert r.controls(r.t[-1] + 1.0) == (0.0, 0.0)
    assert -np.pi < r.heading(r.t[10]) <= np.pi


def test_clearance_kept_around_obstacle_near_the_gp_path():
    t, P, V = gp_line([0, 0], [2, 0], 15.0, 50)
    world = World(bounds=(-1.0, -1.0, 3.0, 1.0), primitives=(Circle(center=(1.0, 0.3), radius=0.1),))
    sdf = world.sdf(0.05)
    prm = RefineParams(robot_radius=0.105, clearance_margin=0.15)
    gp_clear = sdf.distance(P).min() - prm.robot_radius
    assert gp_clear < prm.clearance_margin - 0.03  # the GP path itself violates the margin
    r = refine(t, P, V, theta0=0.0, params=prm, sdf=sdf)
    assert r.success, r.message
    assert r.min_clearance_m >= prm.clearance_margin - SDF_BSPLINE_VS_BILINEAR
    # the dense check agrees with an independent exact-distance evaluation of the sampled path
    ts = np.linspace(t[0], t[-1], 600)
    p, _, _ = r.sample(ts)
    exact = world.distance(p).min() - prm.robot_radius
    assert exact >= prm.clearance_margin - SDF_BSPLINE_VS_BILINEAR - 0.01  # + grid error of the SDF (<< 1 cell)
    # it swerves away from the obstacle (down) but stays in the tube
    assert r.y.min() < -0.02 and r.max_tube_deviation_m <= prm.tube_radius + BOUND_TOL
    assert np.hypot(r.x[-1] - 2.0, r.y[-1]) < 0.01


def test_acceleration_limits():
    t, P, V = gp_line([0, 0], [2, 0], 15.0, 50)
    r = refine(t, P, V, theta0=np.pi / 2, a_max=0.3, alpha_max=1.0)
    assert r.success, r.message
    h = np.diff(r.t)[:-1]
    hm = 0.5 * (np.diff(r.t)[:-1] + np.diff(r.t)[1:])
    assert (np.abs(np.diff(r.v[:-1])) / hm).max() <= 0.3 + 1e-6
    assert (np.abs(np.diff(r.omega[:-1])) / hm).max() <= 1.0 + 1e-6
    assert h.size == len(r.t) - 2


def test_solver_failure_is_a_result_not_an_exception():
    # constant 0.2 m/s along +x from t = 0 while facing +y: a 90° turn takes ≥ 0.87 s, so the robot
    # lags ~0.17 m behind — a 1 cm time-synchronised tube is infeasible
    t = np.linspace(0.0, 5.0, 30)
    P = np.column_stack([0.2 * t, np.zeros_like(t)])
    V = np.tile([0.2, 0.0], (30, 1))
    r = refine(t, P, V, theta0=np.pi / 2, tube_radius=0.01, max_iter=200)
    assert not r.success and r.status in ("NOT_CONVERGED", "TIMED_OUT")
    assert r.message and r.x.shape == (30,) and np.isfinite(r.x).all()


def test_coarse_gp_grid_is_resampled_on_the_gp_interpolant():
    from planner.gp import interpolation

    t, P, V = gp_line([0, 0], [2, 1], 14.0, 8)  # 2 s between support states
    r = refine(t, P, V, theta0=0.0, max_step_s=0.25)
    assert r.success, r.message
    assert np.diff(r.t).max() <= 0.25 + EXACT and len(r.t) == 7 * 8 + 1
    # the original supports are kept, and the new nodes are the GP's own interpolation
    idx = np.searchsorted(r.t, t)
    np.testing.assert_allclose(r.t[idx], t, atol=EXACT)
    np.testing.assert_allclose(r.gp_positions[idx], P, atol=EXACT)
    dt = t[1] - t[0]
    tau = r.t[3] - t[0]
    Lam, Psi = interpolation(dt, tau, np.eye(2))
    x = np.asarray(Lam).reshape(4, 4) @ np.r_[P[0], V[0]] + np.asarray(Psi).reshape(4, 4) @ np.r_[P[1], V[1]]
    np.testing.assert_allclose(r.gp_positions[3], x[:2], atol=1e-9)
    same = refine(t, P, V, theta0=0.0, max_step_s=None)
    assert len(same.t) == len(t)


def test_accepts_trajectory_like_objects():
    t, P, V = gp_line([0, 0], [1, 1], 10.0, 30)
    a = refine(SimpleNamespace(times=t, positions=P, velocities=V), theta0=0.3)
    b = refine(SimpleNamespace(times=t, states=np.hstack([P, V])), theta0=0.3)
    assert a.success and b.success
    np.testing.assert_allclose(a.positions, b.positions, atol=EXACT)


@pytest.mark.parametrize("mutate,err,msg", [
    (lambda t, P, V: (t, np.where(np.arange(P.size).reshape(P.shape) == 3, np.nan, P), V), NonFiniteInputError,
     "finite"),
    (lambda t, P, V: (t, P[:-1], V), InvalidProblemError, "positions must have shape"),
    (lambda t, P, V: (t, P, V[:, :1]), InvalidProblemError, "velocities must have shape"),
    (lambda t, P, V: (t[::-1], P, V), InvalidProblemError, "strictly increasing"),
    (lambda t, P, V: (t[:1], P[:1], V[:1]), InvalidProblemError, "at least 2"),
])
def test_bad_trajectory_input(mutate, err, msg):
    t, P, V = gp_line([0, 0], [1, 0], 5.0, 10)
    with pytest.raises(err, match=msg):
        refine(*mutate(t, P, V), theta0=0.0)


def test_bad_parameters():
    t, P, V = gp_line([0, 0], [1, 0], 5.0, 10)
    with pytest.raises(NonFiniteInputError, match="theta0"):
        refine(t, P, V, theta0=float("nan"))
    for kw in (dict(v_max=0.0), dict(omega_max=-1.0), dict(tube_radius=0.0), dict(v_max=float("nan")),
               dict(a_max=0.0), dict(rk4_substeps=0)):
        with pytest.raises(InvalidParameterError):
            RefineParams(**kw)
    with pytest.raises(InvalidParameterError, match="unknown refine parameter"):
        refine(t, P, V, theta0=0.0, vmax=0.2)
    with pytest.raises(InvalidParameterError, match="robot_radius"):
        RefineParams.for_robot("mixed")
    with pytest.raises(InvalidParameterError, match="preset"):
        RefineParams.for_robot("quadrotor")
    with pytest.raises(InvalidParameterError, match="SignedDistanceField"):
        refine(t, P, V, theta0=0.0, sdf=np.zeros((3, 3)))
    with pytest.raises(ValueError):  # all input errors are ValueErrors and PlannerErrors
        refine(t, P[:3], V, theta0=0.0)
    assert issubclass(InvalidProblemError, PlannerError)


def test_presets_follow_spec_table():
    b, w = RefineParams.for_robot("burger"), RefineParams.for_robot("waffle")
    assert (b.v_max, b.omega_max, b.robot_radius) == (0.22, 2.84, 0.105)
    assert (w.v_max, w.omega_max, w.robot_radius) == (0.26, 1.82, 0.22)
    m = RefineParams.for_robot("mixed", robot_radius=0.2)
    assert (m.v_max, m.omega_max, m.robot_radius) == (0.22, 1.8, 0.2)
