"""controllers.models: unicycle exactness and limits, hand point, quadrotor discretisation, altitude, disturbances."""
import math

import numpy as np
import pytest

from controllers.errors import ControllerError, ControllerValueError, InvalidCommandError
from controllers.models import (PRESETS, AgentConfig, AltitudePID, Disturbance, QuadrotorModel, altitude_step,
                                hand_point, hand_to_unicycle, hand_velocity, sample_disturbance, saturate_unicycle,
                                unicycle_step)
from tests.tolerances import EXACT, QUAD_ZOH_VS_RK4


def test_presets_match_spec_table():
    assert (PRESETS["burger"].v_max, PRESETS["burger"].omega_max, PRESETS["burger"].radius) == (0.22, 2.84, 0.105)
    assert (PRESETS["waffle"].v_max, PRESETS["waffle"].omega_max, PRESETS["waffle"].radius) == (0.26, 1.82, 0.22)
    assert (PRESETS["mixed"].v_max, PRESETS["mixed"].omega_max) == (0.22, 1.8)


def test_agent_config_defaults_and_validation():
    a = AgentConfig(id="r", type="waffle", start=(1, 2))
    assert a.is_ground and a.v_max == 0.26 and a.radius == 0.22 and a.start[2] == 0.0
    q = AgentConfig(id="q", type="crazyflie", start=(0, 0, 0), z=1.2)
    assert not q.is_ground and q.height_command == 1.2
    with pytest.raises(ControllerValueError, match="unknown type"):
        AgentConfig(id="x", type="tank", start=(0, 0))
    with pytest.raises(ValueError, match="start"):
        AgentConfig(id="x", type="burger", start=(0, float("nan")))
    with pytest.raises(ControllerError):
        AgentConfig(id="x", type="burger", start=(0, 0), v_max=-1)


def test_unicycle_step_is_exact_on_a_circle():
    # constant (v, ω) for 1000 steps of 0.01 s must land on the analytic circle, whatever the step
    v, w, T = 0.2, 0.8, 10.0
    pose = np.array([[1.0, -2.0, 0.3]])
    for _ in range(1000):
        pose = unicycle_step(pose, np.array([v]), np.array([w]), 0.01)
    th0 = 0.3
    R = v / w
    x = 1.0 + R * (math.sin(th0 + w * T) - math.sin(th0))
    y = -2.0 - R * (math.cos(th0 + w * T) - math.cos(th0))
    assert np.allclose(pose[0, :2], [x, y], atol=EXACT)
    assert abs(((pose[0, 2] - (th0 + w * T)) + np.pi) % (2 * np.pi) - np.pi) < EXACT


def test_unicycle_straight_line_and_wrap():
    pose = unicycle_step(np.array([[0.0, 0.0, np.pi - 1e-3]]), np.array([1.0]), np.array([1.0]), 0.01)
    assert -np.pi < pose[0, 2] <= np.pi and pose[0, 2] < 0  # wrapped across ±π
    p = unicycle_step(np.array([[0.0, 0.0, 0.5]]), np.array([0.3]), np.array([0.0]), 2.0)
    assert np.allclose(p[0], [0.6 * math.cos(0.5), 0.6 * math.sin(0.5), 0.5], atol=EXACT)


def test_saturation_clips_and_flags_and_nan_raises():
    v, w, s = saturate_unicycle(np.array([0.5, -0.1]), np.array([0.0, -9.0]), np.array([0.22, 0.22]), np.array([2.84, 2.84]))
    assert np.allclose(v, [0.22, -0.1]) and np.allclose(w, [0.0, -2.84]) and s.tolist() == [True, True]
    with pytest.raises(InvalidCommandError, match="r2"):
        saturate_unicycle(np.array([0.1, np.nan]), np.array([0.0, 0.0]), 0.22, 2.84, ids=["r1", "r2"])
    with pytest.raises(ValueError):  # also a ValueError for callers catching built-ins
        saturate_unicycle(np.array([np.inf]), np.array([0.0]), 0.22, 2.84)


def test_hand_point_mapping_round_trip(rng):
    poses = np.column_stack([rng.normal(size=(20, 2)), rng.uniform(-np.pi, np.pi, 20)])
    u = rng.normal(size=(20, 2))
    v, w = hand_to_unicycle(poses, u, 0.1)
    assert np.allclose(hand_velocity(poses, v, w, 0.1), u, atol=EXACT)
    h = hand_point(poses, 0.1)
    assert np.allclose(np.hypot(*(h - poses[:, :2]).T), 0.1, atol=EXACT)


def _rk4_axis(model, x, u, d, T, h=1e-4):
    A, Bu, Bd = model.matrices()
    f = lambda z: A @ z + Bu * u + Bd * d  # noqa: E731
    for _ in range(int(round(T / h))):
        k1 = f(x); k2 = f(x + h / 2 * k1); k3 = f(x + h / 2 * k2); k4 = f(x + h * k3)
        x = x + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    return x


def test_quadrotor_zoh_matches_rk4():
    m = QuadrotorModel()
    Phi, Gu, Gd = m.discretise(0.01)
    x = np.array([0.3, -0.2, 0.05])
    xd = x.copy()
    for _ in range(200):
        xd = Phi @ xd + Gu * 0.02 + Gd * 0.1
    assert np.allclose(xd, _rk4_axis(m, x, 0.02, 0.1, 2.0), atol=QUAD_ZOH_VS_RK4)
    assert m.g == 9.81 and m.c_A == -5.018 and m.c_B == 5.233


def test_altitude_pid_reaches_command():
    pid = AltitudePID()
    z, zd, i = np.array([0.0, 2.0]), np.zeros(2), np.zeros(2)
    for _ in range(2000):
        z, zd, i = altitude_step(z, zd, i, np.array([1.0, 1.0]), pid, 0.01)
    assert np.allclose(z, 1.0, atol=1e-3) and np.allclose(zd, 0.0, atol=1e-3)


def test_disturbance_sampling_is_seeded_and_shaped():
    ts = np.arange(0, 50, 0.01)
    d = Disturbance(constant=(0.05, 0.0), gust_rate=0.2, gust_amplitude=0.3, gust_duration=0.5, t_start=10.0)
    a = sample_disturbance(d, ts, 3, np.random.default_rng(1))
    b = sample_disturbance(d, ts, 3, np.random.default_rng(1))
    c = sample_disturbance(d, ts, 3, np.random.default_rng(2))
    assert a.shape == (len(ts), 3, 2) and np.array_equal(a, b) and not np.array_equal(a, c)
    assert np.all(a[ts < 10.0] == 0.0)
    # gusts add at most (number of overlapping gusts) x amplitude on top of the constant
    g = a - np.array([0.05, 0.0])
    assert np.all(np.hypot(g[ts >= 10, :, 0], g[ts >= 10, :, 1]) <= 3 * 0.3 + 1e-12)
    assert np.any(np.hypot(g[..., 0], g[..., 1]) > 0.29)  # some gust happened (rate 0.2/s over 40 s)
    assert sample_disturbance(Disturbance(), ts, 3, np.random.default_rng(0)) is None
    with pytest.raises(ControllerValueError):
        Disturbance(constant=(np.nan, 0.0))
