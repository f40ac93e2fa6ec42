"""maps.kinematics: the one exact unicycle arc (issue 12).

The references below are written from the formula, in the arithmetic each former copy used
(controllers.models.unicycle_step / planner.refine._arc / controllers.reference._arc: numpy sinc;
the simulator's step: complex headings and a sinc series; the tracker plant: Python floats), so
the kernel is pinned to the old results bit for bit (checked equal to the old copies before they
were replaced: 0 mismatches on 20 000 random poses each)."""
import math

import numpy as np
import pytest

from maps import kinematics as K


def _inputs(n=4000, seed=0):
    rng = np.random.default_rng(seed)
    x, y, th = rng.uniform(-5, 5, n), rng.uniform(-5, 5, n), rng.uniform(-4, 4, n)
    v, w = rng.uniform(-0.5, 0.5, n), rng.uniform(-3, 3, n) * (rng.random(n) > 0.2)
    w[:40] = rng.uniform(-1e-9, 1e-9, 40)  # the small-ω branch of the scalar form
    dt = rng.uniform(0.001, 0.2, n)
    return x, y, th, v, w, dt


def ref_numpy_step(poses, v, w, dt):
    """Former controllers.models.unicycle_step."""
    half = 0.5 * w * dt
    mid = poses[:, 2] + half
    dist = v * dt * np.sinc(half / np.pi)
    out = np.empty_like(poses)
    out[:, 0] = poses[:, 0] + dist * np.cos(mid)
    out[:, 1] = poses[:, 1] + dist * np.sin(mid)
    out[:, 2] = np.mod(poses[:, 2] + 2.0 * half + np.pi, 2.0 * np.pi) - np.pi
    return out


def ref_arc(x, y, th, v, w, tau):
    """Former planner.refine._arc / controllers.reference._arc."""
    dth = w * tau
    s = v * tau * np.sinc(dth / (2 * np.pi))
    mid = th + 0.5 * dth
    return x + s * np.cos(mid), y + s * np.sin(mid), th + dth


def ref_scalar(x, y, th, v, w, dt):
    """Former server.tracker.plant.SimulatedUnicycle.apply (after saturation)."""
    half = 0.5 * w * dt
    sinc = math.sin(half) / half if abs(half) > 1e-9 else 1.0 - half * half / 6.0
    dist = v * dt * sinc
    mid = th + half
    return x + dist * math.cos(mid), y + dist * math.sin(mid), math.remainder(th + 2.0 * half, 2.0 * math.pi)


def ref_complex(pc, h, vs, ws, dt, series):
    """Former controllers.simulate.Simulation.step, ground plants (0-d array constants as there)."""
    halfdt, one, c6, c120 = np.array(0.5 * dt), np.array(1.0), np.array(1.0 / 6.0), np.array(1.0 / 120.0)
    half = ws * halfdt
    if series:
        x2 = half * half
        sinc = one - x2 * (c6 - x2 * c120)
    else:
        sinc = np.sinc(half / np.pi)
    rot = np.exp(half * 1j)
    hr = h * rot
    return pc + ((vs * sinc) * np.array(dt)) * hr, hr * rot


@pytest.mark.parametrize("dt", [0.01, 0.02, 0.37])
def test_unicycle_step_is_the_former_models_step_bit_for_bit(dt):
    x, y, th, v, w, _ = _inputs()
    P = np.column_stack([x, y, th])
    assert np.array_equal(K.unicycle_step(P, v, w, dt), ref_numpy_step(P, v, w, dt))


def test_arc_is_the_former_refine_and_reference_arc_bit_for_bit():
    x, y, th, v, w, dt = _inputs(seed=1)
    for a, b in zip(K.arc(x, y, th, v, w, dt), ref_arc(x, y, th, v, w, dt)):
        assert np.array_equal(a, b)
    T = dt[:, None] * np.linspace(0.0, 1.0, 7)  # broadcasting (n, 1) x (n, 7) as refine's dense check
    for a, b in zip(K.arc(x[:, None], y[:, None], th[:, None], v[:, None], w[:, None], T),
                    ref_arc(x[:, None], y[:, None], th[:, None], v[:, None], w[:, None], T)):
        assert np.array_equal(a, b)


def test_arc_scalar_is_the_former_tracker_plant_bit_for_bit():
    x, y, th, v, w, dt = (a.tolist() for a in _inputs(n=2000, seed=2))
    for i in range(len(x)):
        assert K.arc_scalar(x[i], y[i], th[i], v[i], w[i], dt[i]) == ref_scalar(x[i], y[i], th[i], v[i], w[i], dt[i])
    assert K.arc_scalar(0.0, 0.0, 0.0, 1.0, 0.0, 1.0) == (1.0, 0.0, 0.0)  # ω = 0: the straight-line limit


@pytest.mark.parametrize("series", [True, False])
def test_arc_complex_is_the_former_simulator_step_bit_for_bit(series):
    x, y, th, v, w, _ = _inputs(seed=3)
    dt = 0.01
    p, h = x + 1j * y, np.exp(1j * th)
    for _ in range(50):  # a chain of steps, as the simulator runs them
        p1, h1 = K.arc_complex(p, h, v, w, dt, series=series)
        p2, h2 = ref_complex(p, h, v, w, dt, series)
        assert np.array_equal(p1, p2) and np.array_equal(h1, h2)
        p, h = p1, h1
    assert K.series_ok(np.array([3.0, 9.99]), 0.01) and not K.series_ok(np.array([10.0]), 0.01)
    assert K.series_ok(np.array([]), 0.01)


def test_the_forms_agree_with_each_other_and_with_the_circle():
    """All forms are the same arc: 1e-12 m/rad (double rounding of O(1) quantities, a few operations)."""
    x, y, th, v, w, dt = _inputs(seed=4)
    P = np.column_stack([x, y, th])
    d = 0.05
    a = K.unicycle_step(P, v, w, d)
    pc, h = K.arc_complex(x + 1j * y, np.exp(1j * th), v, w, d, series=K.series_ok(w, d))
    np.testing.assert_allclose(a[:, 0], pc.real, atol=1e-12)
    np.testing.assert_allclose(a[:, 1], pc.imag, atol=1e-12)
    np.testing.assert_allclose(np.exp(1j * a[:, 2]), h, atol=1e-12)
    for i in range(0, len(x), 97):
        s = K.arc_scalar(x[i], y[i], th[i], v[i], w[i], d)
        np.testing.assert_allclose(s[:2], a[i, :2], atol=1e-12)
        assert abs(math.remainder(s[2] - a[i, 2], 2 * math.pi)) < 1e-12
    # the arc lies on the circle of radius v/ω about the centre p + (v/ω)(−sin θ, cos θ)
    m = np.abs(w) > 0.1
    r = v[m] / w[m]
    cx, cy = x[m] - r * np.sin(th[m]), y[m] + r * np.cos(th[m])
    np.testing.assert_allclose(np.hypot(a[m, 0] - cx, a[m, 1] - cy), np.abs(r), atol=1e-12)


def test_wrapping_of_each_form():
    P = np.array([[0.0, 0.0, np.pi - 1e-3]])
    assert -np.pi <= K.unicycle_step(P, np.array([1.0]), np.array([1.0]), 0.01)[0, 2] < 0  # wrapped to [-π, π)
    assert K.arc(0.0, 0.0, np.pi - 1e-3, 1.0, 1.0, 0.01)[2] > np.pi  # not wrapped
    assert K.arc_scalar(0.0, 0.0, np.pi - 1e-3, 1.0, 1.0, 0.01)[2] < 0
