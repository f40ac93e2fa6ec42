"""controllers.reference: derivatives consistent with positions, scenario dicts, duck-typed references."""
import math

import numpy as np
import pytest

from controllers.errors import ReferenceValueError
from controllers.reference import (CircleReference, LineReference, PointReference, Reference, SpiralReference,
                                   WaypointReference, reference_duration, reference_from_dict, sample_reference)
from maps.scenario import REFERENCE_TYPES
from tests.tolerances import EXACT, FD_JACOBIAN

REFS = [
    PointReference(point=(1.0, -2.0)),
    LineReference.along((0.0, 0.0), math.atan2(2, 1), 0.2),
    CircleReference(center=(1.0, 1.0), radius=2.0, omega=0.3, phase=0.5),
    SpiralReference(center=(0.0, 0.0), growth=0.05, omega=0.2, radius0=0.5),
]


@pytest.mark.parametrize("ref", REFS, ids=lambda r: type(r).__name__)
def test_velocity_and_acceleration_are_derivatives(ref):
    h = 1e-5
    for t in (0.3, 7.0, 31.0):
        p0, v0, a0 = ref.sample(t)
        pp, vp, _ = ref.sample(t + h)
        pm, vm, _ = ref.sample(t - h)
        assert np.allclose((pp - pm) / (2 * h), v0, atol=FD_JACOBIAN)
        assert np.allclose((vp - vm) / (2 * h), a0, atol=FD_JACOBIAN)
    assert isinstance(ref, Reference)


def test_line_speed_and_direction():
    p, v, a = LineReference.along((-5, -10), math.atan2(2, 1), 0.2).sample(10.0)
    assert abs(np.hypot(*v) - 0.2) < EXACT and abs(p[0] - p[1] / 2) < EXACT  # stays on x = y/2
    assert np.all(a == 0)


def test_waypoints_constant_speed_then_rest():
    w = WaypointReference(points=[(0, 0), (3, 0), (3, 4)], speed=0.5)
    assert w.length == 7.0 and w.duration == 14.0
    p, v, _ = w.sample(7.0)
    assert np.allclose(p, [3.0, 0.5]) and np.allclose(v, [0.0, 0.5])
    p, v, _ = w.sample(100.0)
    assert np.allclose(p, [3.0, 4.0]) and np.all(v == 0)
    loop = WaypointReference(points=[(0, 0), (1, 0), (1, 1)], speed=1.0, loop=True)
    assert math.isinf(loop.duration) and np.allclose(loop.sample(2 + math.sqrt(2))[0], [0.0, 0.0])
    with pytest.raises(ReferenceValueError):
        WaypointReference(points=[(0, 0), (0, 0)], speed=1.0)


def test_every_scenario_reference_type_builds():
    """maps.scenario validates these keys; every type must construct here with exactly those keys."""
    values = {"point": (1.0, 2.0), "start": (0.0, 0.0), "velocity": (0.1, 0.2), "center": (0.0, 0.0), "radius": 2.0,
              "omega": 0.1, "phase": 0.2, "growth": 0.05, "radius0": 0.3, "points": ((0, 0), (1, 1)), "speed": 0.3,
              "loop": False}
    for typ, spec in REFERENCE_TYPES.items():
        d = {"type": typ, **{k: values[k] for k in spec["required"] + spec["optional"]}}
        ref = reference_from_dict(d)
        p, v, a = ref.sample(1.0)
        assert p.shape == v.shape == a.shape == (2,)
    with pytest.raises(ReferenceValueError, match="unknown reference type"):
        reference_from_dict({"type": "lemniscate"})
    with pytest.raises(ReferenceValueError, match="bad parameters"):
        reference_from_dict({"type": "point", "pt": (0, 0)})


def test_sample_reference_duck_typed_and_jerk():
    class Custom:  # only sample(), like a planned trajectory
        def sample(self, t):
            return np.array([t ** 3, 0.0]), np.array([3 * t ** 2, 0.0]), np.array([6 * t, 0.0])

    ts = np.linspace(0, 2, 201)
    P, V, A, J = sample_reference(Custom(), ts)
    assert np.allclose(P[:, 0], ts ** 3) and np.allclose(J[1:-1, 0], 6.0, atol=1e-6)
    assert math.isinf(reference_duration(Custom()))
    s = SpiralReference(center=(0, 0), growth=0.05, omega=0.2, radius0=0.5)
    _, _, A1, J1 = sample_reference(s, ts)
    assert np.allclose(J1[1:-1], np.gradient(A1, ts, axis=0)[1:-1], atol=1e-6)
    assert reference_duration(PointReference(point=(0, 0))) == 0.0


def test_array_sampling_references_are_sampled_in_one_call():
    """A planned trajectory's sample() takes an array of times (planner.Trajectory does): one call per time grid
    (the grid and its ±h shifts for the jerk), and its end_time (not its duration) is when it comes to rest."""
    class Planned:
        calls = 0
        start_time, end_time, duration = 5.0, 15.0, 10.0

        def sample(self, t):
            Planned.calls += 1
            t = np.asarray(t, dtype=float)
            p = np.stack([t, 2 * t, np.zeros_like(t)], axis=-1)  # a third column (e.g. heading) is ignored
            return p, np.ones_like(p), np.zeros_like(p)

    ts = np.linspace(0, 20, 2001)
    P, V, A, J = sample_reference(Planned(), ts)
    assert Planned.calls == 3 and P.shape == (2001, 2) and np.allclose(P[:, 1], 2 * ts)
    assert reference_duration(Planned()) == 15.0
