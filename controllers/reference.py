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
  :meth:`sample` (the simulator samples the whole horizon once up front);
* ``sample_heading(ts) -> (θ, ω)`` with ``(T,)`` arrays [rad, rad/s]: the
  reference's own heading and turn rate (:class:`HeadingReference`), e.g. a
  unicycle trajectory ``(x, y, θ, v, ω)(t)`` from the kinodynamic refinement.
  The 2WMR TSMC then takes ``θ_d, ω_d`` from it instead of deriving them from
  the direction of ``v`` and ``v × a`` (which loses a turn on the spot, where
  ``v = 0``); see :func:`controllers.sliding_mode.ground_tsmc_complex`.
  The built-in virtual leaders do not provide it (their heading is the
  direction of their velocity, so nothing would change).

Built-in virtual leaders: :class:`PointReference`, :class:`LineReference`,
:class:`CircleReference`, :class:`SpiralReference`, :class:`WaypointReference`;
:func:`reference_from_dict` builds one from a scenario's ``reference``
mapping.  :class:`UnicycleReference` is a unicycle trajectory given by its
nodes (the ``refined`` entries of a trajectory document), with a heading.
"""
from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import numpy as np

from maps.kinematics import arc as _arc
from maps.validate import number

from .errors import ReferenceValueError

__all__ = [
    "Reference", "HeadingReference", "PointReference", "LineReference", "CircleReference", "SpiralReference",
    "WaypointReference", "UnicycleReference", "reference_from_dict", "sample_reference", "sample_heading",
    "reference_duration",
]


@runtime_checkable
class Reference(Protocol):
    """Anything with ``sample(t) -> (p, v, a)`` (three (2,) arrays: m, m/s, m/s²)."""

    def sample(self, t: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]: ...


@runtime_checkable
class HeadingReference(Protocol):
    """A reference that also knows its heading: ``sample_heading(ts) -> (θ, ω)``, two ``(T,)`` arrays.

    ``θ`` [rad] is the heading the robot should have at each time (any branch;
    it is wrapped where used), ``ω`` [rad/s] its rate.  For a unicycle
    trajectory the velocity of :meth:`Reference.sample` is ``v (cos θ, sin θ)``.
    """

    def sample(self, t: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]: ...

    def sample_heading(self, ts) -> tuple[np.ndarray, np.ndarray]: ...


def _vec2(name, v) -> np.ndarray:
    a = np.array(v, dtype=float).reshape(-1)
    if a.shape != (2,) or not np.all(np.isfinite(a)):
        raise ReferenceValueError(f"{name} must be two finite numbers (x, y), got {v!r}")
    a.setflags(write=False)
    return a


def _num(name, v, *, positive=False, nonneg=False) -> float:
    sign = "positive" if positive else "nonneg" if nonneg else None
    return number(name, v, sign=sign, accept="float-raw", error=ReferenceValueError)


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


_SNAP_S = 1e-9
"""[s] :class:`UnicycleReference`: a time this close before a node counts as the node (tick times that land
just short of it by rounding)."""


@dataclass(frozen=True, kw_only=True)
class UnicycleReference(_Base):
    """A unicycle trajectory ``(x, y, θ, v, ω)(t)`` given at nodes ``t_0 < … < t_{K-1}``.

    The controls ``v[k], omega[k]`` hold on ``[t_k, t_{k+1})`` and the reference
    follows their exact arc from node k (the form of ``planner.refine`` and of a
    trajectory document's ``refined`` entries, docs/trajectory.md).  Before ``t_0``
    it holds the first pose at rest, from ``t_{K-1}`` on the last pose (a time within 1 ns before a node counts
    as the node).  Velocity
    ``v (cos θ, sin θ)``, acceleration the centripetal ``v ω (−sin θ, cos θ)`` (the
    control steps at the nodes are impulses, omitted); :meth:`sample_heading`
    gives ``(θ, ω)``.  The nodes are taken as given (``x[k+1]`` is not checked to
    lie on the arc from node k; within an interval the arc from node k is used).
    """

    t: np.ndarray
    """[s] (K,) node times, strictly increasing, K ≥ 2."""
    x: np.ndarray
    """[m] (K,) x at the nodes."""
    y: np.ndarray
    """[m] (K,) y at the nodes."""
    theta: np.ndarray
    """[rad] (K,) heading at the nodes (any branch)."""
    v: np.ndarray
    """[m/s] (K,) forward speed held on [t_k, t_{k+1}) (the last entry is not used)."""
    omega: np.ndarray
    """[rad/s] (K,) turn rate held on [t_k, t_{k+1}) (the last entry is not used)."""

    def __post_init__(self):
        t = np.array(self.t, dtype=float).reshape(-1)
        K = t.shape[0]
        if K < 2 or not np.all(np.isfinite(t)) or not np.all(np.diff(t) > 0):
            raise ReferenceValueError(f"a unicycle reference needs at least two finite, strictly increasing node "
                                      f"times t, got {self.t!r}")
        t.setflags(write=False)
        object.__setattr__(self, "t", t)
        for name in ("x", "y", "theta", "v", "omega"):
            a = np.array(getattr(self, name), dtype=float).reshape(-1)
            if a.shape != (K,) or not np.all(np.isfinite(a)):
                raise ReferenceValueError(f"{name} must be {K} finite numbers (one per node time), got shape "
                                          f"{a.shape}")
            a.setflags(write=False)
            object.__setattr__(self, name, a)

    @classmethod
    def from_dict(cls, d: Mapping) -> "UnicycleReference":
        """From a mapping with ``t, x, y, theta, v, omega`` (a document's ``refined.<id>`` entry; other keys are
        ignored)."""
        try:
            return cls(**{k: d[k] for k in ("t", "x", "y", "theta", "v", "omega")})
        except KeyError as exc:
            raise ReferenceValueError(f"a unicycle reference needs t, x, y, theta, v and omega; missing {exc}") from None

    @property
    def end_time(self) -> float:
        """[s] time from which the reference rests at its last pose."""
        return float(self.t[-1])

    @property
    def duration(self) -> float:  # type: ignore[override]
        return float(self.t[-1])

    def _state(self, ts):
        ts = np.asarray(ts, dtype=float).reshape(-1)
        t = self.t
        k = np.clip(np.searchsorted(t, ts + _SNAP_S, side="right") - 1, 0, len(t) - 2)
        end = ts + _SNAP_S >= t[-1]
        active = (ts >= t[0]) & ~end
        tau = np.where(active, np.maximum(ts - t[k], 0.0), 0.0)
        v = np.where(active, self.v[k], 0.0)
        w = np.where(active, self.omega[k], 0.0)
        x, y, th = _arc(self.x[k], self.y[k], self.theta[k], v, w, tau)
        return (np.where(end, self.x[-1], x), np.where(end, self.y[-1], y), np.where(end, self.theta[-1], th), v, w)

    def sample_many(self, ts):
        x, y, th, v, w = self._state(ts)
        c, s = np.cos(th), np.sin(th)
        return (np.column_stack([x, y]), np.column_stack([v * c, v * s]), np.column_stack([-v * w * s, v * w * c]))

    def sample_heading(self, ts):
        """(θ, ω) at times ``ts``: two (T,) arrays [rad, rad/s] (θ not wrapped)."""
        _, _, th, _, w = self._state(ts)
        return th, w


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


def sample_heading(ref, ts: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
    """``(θ, ω)`` (two (T,) arrays) of a :class:`HeadingReference` at times ``ts``, or ``None`` when ``ref`` has no
    ``sample_heading`` (its heading is the direction of its velocity)."""
    fn = getattr(ref, "sample_heading", None)
    if not callable(fn):
        return None
    ts = np.asarray(ts, dtype=float)
    th, w = fn(ts)
    th = np.asarray(th, dtype=float).reshape(-1)
    w = np.asarray(w, dtype=float).reshape(-1)
    if th.shape != ts.shape or w.shape != ts.shape:
        raise ReferenceValueError(f"sample_heading must return two arrays of shape {ts.shape} (θ, ω), got "
                                  f"{th.shape} and {w.shape}")
    if not (np.all(np.isfinite(th)) and np.all(np.isfinite(w))):
        raise ReferenceValueError("reference returned a non-finite heading or turn rate; check its parameters")
    return th, w
