"""planner.gp against the closed forms of SPEC §7.1."""
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from planner import gp
from planner.errors import InvalidParameterError, PlannerError
from tests.tolerances import EXACT, FD_JACOBIAN


def test_transition_blocks():
    phi = gp.transition(0.7, 2)
    I = np.eye(2)
    np.testing.assert_array_equal(phi, np.block([[I, 0.7 * I], [0 * I, I]]))
    assert gp.transition(1.0, 3).shape == (6, 6)


def test_process_covariance_matrix_scalar_and_diagonal():
    dt, Qc = 0.5, np.array([[2.0, 0.3], [0.3, 1.0]])
    Q = gp.process_covariance(dt, Qc)
    expect = np.block([[dt**3 / 3 * Qc, dt**2 / 2 * Qc], [dt**2 / 2 * Qc, dt * Qc]])
    np.testing.assert_allclose(Q, expect, atol=EXACT)
    # scalar: one axis unless dim is given
    np.testing.assert_allclose(gp.process_covariance(dt, 2.0), [[dt**3 / 3 * 2, dt**2], [dt**2, 2 * dt]], atol=EXACT)
    np.testing.assert_allclose(gp.process_covariance(dt, 2.0, dim=2), gp.process_covariance(dt, 2.0 * np.eye(2)), atol=EXACT)
    np.testing.assert_allclose(gp.process_covariance(dt, [2.0, 1.0]), gp.process_covariance(dt, np.diag([2.0, 1.0])), atol=EXACT)
    assert np.linalg.eigvalsh(Q).min() > 0


@pytest.mark.parametrize("bad", [-1.0, np.nan, np.inf, "x"])
def test_bad_dt(bad):
    with pytest.raises(InvalidParameterError):
        gp.transition(bad, 2)
    with pytest.raises(ValueError):  # also a ValueError
        gp.process_covariance(bad, 1.0)
    with pytest.raises(InvalidParameterError):
        gp.interpolation(bad, 0.0, 1.0)


def test_zero_dt():
    np.testing.assert_array_equal(gp.transition(0.0, 2), np.eye(4))
    np.testing.assert_array_equal(gp.process_covariance(0.0, 1.0, dim=2), np.zeros((4, 4)))
    with pytest.raises(InvalidParameterError):  # an interval of zero length cannot be interpolated
        gp.interpolation(0.0, 0.0, 1.0)


@pytest.mark.parametrize("bad", [0.0, -1.0, np.nan, [[1.0, 2.0], [0.0, 1.0]], [[1.0, 2.0], [2.0, 1.0]], np.ones((2, 3))])
def test_bad_qc(bad):
    with pytest.raises(PlannerError):
        gp.process_covariance(1.0, bad)


def test_bad_tau_and_dim():
    with pytest.raises(InvalidParameterError):
        gp.interpolation(1.0, 1.5, 1.0)
    with pytest.raises(InvalidParameterError):
        gp.interpolation(1.0, -0.1, 1.0)
    with pytest.raises(InvalidParameterError):
        gp.transition(1.0, 0)


def test_interpolation_endpoints():
    lam, psi = gp.interpolation(0.8, 0.0, np.eye(2))
    np.testing.assert_allclose(lam, np.eye(4), atol=EXACT)
    np.testing.assert_allclose(psi, 0, atol=EXACT)
    lam, psi = gp.interpolation(0.8, 0.8, np.eye(2))
    np.testing.assert_allclose(lam, 0, atol=EXACT)
    np.testing.assert_allclose(psi, np.eye(4), atol=EXACT)


def test_interpolation_matches_definition_and_ignores_qc():
    dt, tau = 1.3, 0.4
    Qc = np.array([[2.0, 0.5], [0.5, 0.7]])
    Q = lambda t: gp.process_covariance(t, Qc)
    Phi = lambda t: gp.transition(t, 2)
    psi_def = Q(tau) @ Phi(dt - tau).T @ np.linalg.inv(Q(dt))
    lam_def = Phi(tau) - psi_def @ Phi(dt)
    lam, psi = gp.interpolation(dt, tau, Qc)
    np.testing.assert_allclose(psi, psi_def, atol=1e-9)
    np.testing.assert_allclose(lam, lam_def, atol=1e-9)
    lam2, psi2 = gp.interpolation(dt, tau, 5.0, dim=2)
    np.testing.assert_allclose(lam2, lam, atol=1e-9)
    np.testing.assert_allclose(psi2, psi, atol=1e-9)


@settings(max_examples=60, deadline=None)
@given(dt=st.floats(0.05, 5.0), frac=st.floats(0.0, 1.0),
       x=st.lists(st.floats(-3, 3), min_size=4, max_size=4), v1=st.lists(st.floats(-3, 3), min_size=2, max_size=2))
def test_interpolation_is_cubic_hermite_and_exact_for_constant_velocity(dt, frac, x, v1):
    tau = frac * dt
    x0 = np.array(x)
    lam, psi = gp.interpolation(dt, tau, 1.0, dim=2)
    # constant velocity: x1 = Φ x0, then x(τ) = Φ(τ) x0 exactly
    x1 = gp.transition(dt, 2) @ x0
    np.testing.assert_allclose(lam @ x0 + psi @ x1, gp.transition(tau, 2) @ x0, atol=1e-8)
    # any end state: position is the cubic Hermite curve
    x1 = np.concatenate([x0[:2] + 1.0, v1])
    s = tau / dt
    h = [2 * s**3 - 3 * s**2 + 1, s**3 - 2 * s**2 + s, -2 * s**3 + 3 * s**2, s**3 - s**2]
    herm = h[0] * x0[:2] + h[1] * dt * x0[2:] + h[2] * x1[:2] + h[3] * dt * x1[2:]
    np.testing.assert_allclose((lam @ x0 + psi @ x1)[:2], herm, atol=1e-8)


def test_vectorised_tau():
    taus = np.array([0.1, 0.2, 0.35])
    lam, psi = gp.interpolation(0.5, taus, 1.0, dim=3)
    assert lam.shape == (3, 6, 6) and psi.shape == (3, 6, 6)
    l1, p1 = gp.interpolation(0.5, 0.2, 1.0, dim=3)
    np.testing.assert_allclose(lam[1], l1, atol=EXACT)
    np.testing.assert_allclose(psi[1], p1, atol=EXACT)


def test_interpolation_rates_are_derivatives():
    dt, h = 0.9, 1e-6
    taus = np.array([0.1, 0.45, 0.8])
    lam, psi, dlam, dpsi = gp._interpolation_rates(dt, taus)
    lp, pp, _, _ = gp._interpolation_rates(dt, taus + h)
    lm, pm, _, _ = gp._interpolation_rates(dt, taus - h)
    np.testing.assert_allclose(dlam, (lp - lm) / (2 * h), atol=FD_JACOBIAN)
    np.testing.assert_allclose(dpsi, (pp - pm) / (2 * h), atol=FD_JACOBIAN)
    # velocity row is the derivative of the position row
    np.testing.assert_allclose(dlam[:, 0], lam[:, 1], atol=1e-9)
    np.testing.assert_allclose(dpsi[:, 0], psi[:, 1], atol=1e-9)
