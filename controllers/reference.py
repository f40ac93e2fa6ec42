"""References: what a virtual leader (or a planned trajectory) looks like to the controllers.

The :class:`Reference` protocol is the one interface between planning and
control (DESIGN §1): ``sample(t) -> (position, velocity, acceleration)``, each
a ``(2,)`` array in the world frame.  Planned trajectories (``planner``)
satisfy it without importing this module.  Two optional members are used
when present:

* ``duration`` [s] (or ``end_time``, preferred when present): time after
  which the reference is at rest (``inf`` when it never stops); the
  simulator's goal test waits for it;
* ``sample_many(ts) -> (P, V, A)`` with ``(T, 2)`` arrays, a vectorised
  :meth:`sample` (the simulator samples the whole horizon once up front).

Built-in virtual leaders: :class:`PointReference`, :class:`LineReference`,
:class:`CircleReference`, :class:`SpiralReference`, :class:`WaypointReference`;
:func:`reference_from_dict` builds one from a scenario's ``reference``
mapping.
"""
from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import numpy as np

from .errors import ReferenceValueError

__all__ = [
    "Reference", "PointReference", "LineReference", "CircleReference", "SpiralReference", "WaypointReference",
    "reference_from_dict", "sample_reference", "reference_duration",
]


@runtime_checkable
class Reference(Protocol):
    """Anything with ``sample(t) -> (p, v, a)`` (three (2,) arrays: m, m/s, m/s²)."""

    def sample(self, t: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]: ...


def _vec2(name, v) -> np.ndarray:
    a = np.array(v, dtype=float).reshape(-1)
    if a.shape != (2,) or not np.all(np.isfinite(a)):
        raise ReferenceValueError(f"{name} must be two finite numbers (x, y), got {v!r}")
    a.setflags(write=False)
    return a


def _num(name, v, *, positive=False, nonneg=False) -> float:
    x = float(v)
    if not math.isfinite(x) or (positive and x <= 0) or (nonneg and x < 0):
        kind = "a positive" if positive else "a non-negative" if nonneg else "a"
        raise ReferenceValueError(f"{name} must be {kind} finite number, got {v!r}")
    return x


class _Base:
    duration: float = math.inf

    def sample(self, t: float):
        P, V, A = self.sample_many(np.array([float(t)]))
        return P[0], V[0], A[0]


@dataclass(frozen=True, kw_only=True)
class PointReference(_Base):
    """A fixed point."""

    point: np.ndarray
    """[m] (x, y)."""
    duration: float = 0.0

    def __post_init__(self):
        object.__setattr__(self, "point", _vec2("point", self.point))

    def sample_many(self, ts):
        T = len(ts)
        return np.broadcast_to(self.point, (T, 2)).copy(), np.zeros((T, 2)), np.zeros((T, 2))


@dataclass(frozen=True, kw_only=True)
class LineReference(_Base):
    """Constant-velocity motion ``p(t) = start + velocity · t`` (never stops)."""

    start: np.ndarray
    """[m] position at t = 0."""
    velocity: np.ndarray
    """[m/s] constant velocity (x, y)."""

    def __post_init__(self):
        object.__setattr__(self, "start", _vec2("start", self.start))
        object.__setattr__(self, "velocity", _vec2("velocity", self.velocity))

    @classmethod
    def along(cls, start, heading: float, speed: float) -> "LineReference":
        """Line through ``start`` at angle ``heading`` [rad] travelled at ``speed`` [m/s]."""
        return cls(start=start, velocity=speed * np.array([math.cos(heading), math.sin(heading)]))

    def sample_many(self, ts):
        ts = np.asarray(ts, dtype=float)[:, None]
        T = len(ts)
        return self.start + ts * self.velocity, np.broadcast_to(self.velocity, (T, 2)).copy(), np.zeros((T, 2))


@dataclass(frozen=True, kw_only=True)
class SpiralReference(_Base):
    """Archimedean spiral ``p = c + r(t) (cos φ, sin φ)``, ``r = radius0 + growth t``, ``φ = phase + ω t``."""

    center: np.ndarray
    """[m] spiral centre."""
    growth: float
    """[m/s] radial growth rate ṙ (0 gives a circle)."""
    omega: float
    """[rad/s] angular rate (sign = direction)."""
    phase: float = 0.0
    """[rad] angle at t = 0."""
    radius0: float = 0.0
    """[m] radius at t = 0."""

    def __post_init__(self):
        object.__setattr__(self, "center", _vec2("center", self.center))
        object.__setattr__(self, "growth", _num("growth", self.growth))
        object.__setattr__(self, "omega", _num("omega", self.omega))
        object.__setattr__(self, "phase", _num("phase", self.phase))
        object.__setattr__(self, "radius0", _num("radius0", self.radius0, nonneg=True))

    def sample_many(self, ts):
        t = np.asarray(ts, dtype=float)
        r = self.radius0 + self.growth * t
        ph = self.phase + self.omega * t
        c, s = np.cos(ph), np.sin(ph)
        w, rd = self.omega, self.growth
        P = self.center + np.stack((r * c, r * s), axis=1)
        V = np.stack((rd * c - r * w * s, rd * s + r * w * c), axis=1)
        A = np.stack((-2 * rd * w * s - r * w * w * c, 2 * rd * w * c - r * w * w * s), axis=1)
        return P, V, A


@dataclass(frozen=True, kw_only=True)
class CircleReference(SpiralReference):
    """Circle of ``radius`` about ``center`` at angular rate ``omega``."""

    radius: float
    """[m] circle radius (> 0)."""
    growth: float = 0.0
    radius0: float = 0.0

    def __post_init__(self):
        r = _num("radius", self.radius, positive=True)
        object.__setattr__(self, "radius", r)
        object.__setattr__(self, "growth", 0.0)
        object.__setattr__(self, "radius0", r)
        super().__post_init__()


@dataclass(frozen=True, kw_only=True)
class WaypointReference(_Base):
    """Piecewise-linear path through ``points`` at constant ``speed``; rests at the last point.

    The acceleration is zero on every segment (the velocity steps at corners).
    With ``loop`` the path closes back to the first point and repeats forever.
    """

    points: np.ndarray
    """[m] (K, 2) waypoints, K ≥ 2 (the reference starts at the first)."""
    speed: float
    """[m/s] travel speed (> 0)."""
    loop: bool = False
    """Repeat the closed polygon forever."""

    def __post_init__(self):
        p = np.array(self.points, dtype=float)
        if p.ndim != 2 or p.shape[1] != 2 or len(p) < 2 or not np.all(np.isfinite(p)):
            raise ReferenceValueError(f"waypoints must be at least two finite (x, y) points, got shape {p.shape}")
        if self.loop:
            p = np.vstack([p, p[:1]])
        seg = np.diff(p, axis=0)
        L = np.hypot(seg[:, 0], seg[:, 1])
        keep = np.concatenate([[True], L > 1e-12])
        p = p[keep]
        if len(p) < 2:
            raise ReferenceValueError("waypoints must not all coincide")
        p.setflags(write=False)
        object.__setattr__(self, "points", p)
        object.__setattr__(self, "speed", _num("speed", self.speed, positive=True))
        seg = np.diff(p, axis=0)
        L = np.hypot(seg[:, 0], seg[:, 1])
        object.__setattr__(self, "_cum", np.concatenate([[0.0], np.cumsum(L)]))
        object.__setattr__(self, "_dir", seg / L[:, None])

    @property
    def length(self) -> float:
        return float(self._cum[-1])

    @property
    def duration(self) -> float:  # type: ignore[override]
        return math.inf if self.loop else self.length / self.speed

    def sample_many(self, ts):
        s = self.speed * np.asarray(ts, dtype=float)
        total = self._cum[-1]
        if self.loop:
            s = np.mod(s, total)
        moving = s < total
        s = np.clip(s, 0.0, total)
        k = np.clip(np.searchsorted(self._cum, s, side="right") - 1, 0, len(self._dir) - 1)
        P = self.points[k] + (s - self._cum[k])[:, None] * self._dir[k]
        V = np.where(moving[:, None], self.speed * self._dir[k], 0.0)
        return P, V, np.zeros_like(P)


def reference_from_dict(d: Mapping) -> Reference:
    """Build a built-in reference from a scenario ``reference`` mapping (``type`` + parameters)."""
    if not isinstance(d, Mapping) or "type" not in d:
        raise ReferenceValueError(f"a reference needs a 'type' (point, line, circle, spiral, waypoints), got {d!r}")
    kw = {k: v for k, v in d.items() if k != "type"}
    kinds = {"point": PointReference, "line": LineReference, "circle": CircleReference,
             "spiral": SpiralReference, "waypoints": WaypointReference}
    typ = d["type"]
    if typ not in kinds:
        raise ReferenceValueError(f"unknown reference type {typ!r}; expected one of {', '.join(kinds)}")
    try:
        return kinds[typ](**kw)
    except TypeError as exc:
        raise ReferenceValueError(f"bad parameters for a {typ} reference: {exc}") from exc


def reference_duration(ref) -> float:
    """[s] when ``ref`` comes to rest (``inf`` when unknown or never): its ``end_time`` if it has one
    (a planned trajectory), else its ``duration``."""
    d = getattr(ref, "end_time", None)
    if d is None:
        d = getattr(ref, "duration", math.inf)
    try:
        d = float(d)
    except (TypeError, ValueError):
        return math.inf
    return d if d == d else math.inf


def sample_reference(ref, ts: np.ndarray, *, jerk_step: float | None = None) -> tuple[np.ndarray, ...]:
    """(P, V, A, J) arrays (T, 2) of ``ref`` at times ``ts``.

    Uses ``sample_many`` when available, else calls ``sample`` per time.  The
    jerk J (needed for the quadrotors' θ̇_VL = J / g) is a central difference
    of the acceleration over ``jerk_step`` (default: the spacing of ``ts``).
    """
    ts = np.asarray(ts, dtype=float)

    def many(t):
        if hasattr(ref, "sample_many"):
            P, V, A = ref.sample_many(t)
            return np.asarray(P, float).reshape(-1, 2), np.asarray(V, float).reshape(-1, 2), np.asarray(A, float).reshape(-1, 2)
        try:  # many trajectories (e.g. planner.Trajectory) accept an array of times
            out = ref.sample(t)
            arrs = tuple(np.asarray(o, float) for o in out)
            if len(arrs) == 3 and all(a.ndim == 2 and a.shape[0] == len(t) and a.shape[1] >= 2 for a in arrs):
                return tuple(np.ascontiguousarray(a[:, :2]) for a in arrs)
        except (TypeError, ValueError):
            pass
        out = [ref.sample(float(x)) for x in t]
        return tuple(np.array([np.asarray(o[i], float).reshape(-1)[:2] for o in out]).reshape(-1, 2) for i in range(3))

    P, V, A = many(ts)
    for name, X in (("position", P), ("velocity", V), ("acceleration", A)):
        if not np.all(np.isfinite(X)):
            raise ReferenceValueError(f"reference returned a non-finite {name}; check its parameters")
    h = jerk_step if jerk_step is not None else (float(ts[1] - ts[0]) if len(ts) > 1 else 1e-3)
    if isinstance(ref, (PointReference, LineReference, WaypointReference)):
        J = np.zeros_like(A)
    else:
        _, _, Ap = many(ts + h)
        _, _, Am = many(np.maximum(ts - h, ts[0] if len(ts) else 0.0))
        denom = np.where(ts - h >= (ts[0] if len(ts) else 0.0), 2 * h, h)[:, None]
        J = (Ap - Am) / denom
    return P, V, A, J
