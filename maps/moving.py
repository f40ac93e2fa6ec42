"""Moving obstacles: discs that walk along a polyline at a constant speed (a person crossing the team's path).

They are part of the world the robots and their LiDARs are in, never of a map given to the planner
(``world.moving`` in a scenario, docs/scenarios.md).  Units: metres, seconds.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .errors import MapValueError

__all__ = ["MovingDisc", "discs_at", "PredictedDisc", "predicted_distance", "with_discs"]


@dataclass(frozen=True)
class MovingDisc:
    """A disc of ``radius`` that stands at ``path[0]`` until ``t_start``, then walks the polyline ``path`` (K, 2)
    at ``speed`` and stays at its last point."""

    radius: float
    path: np.ndarray
    speed: float
    t_start: float = 0.0

    def __post_init__(self):
        P = np.array(self.path, dtype=float)
        if P.ndim != 2 or P.shape[1] != 2 or len(P) < 2 or not np.all(np.isfinite(P)):
            raise MapValueError(f"a moving disc's path must be at least two finite [x, y] points, got shape {P.shape}")
        for name in ("radius", "speed"):
            v = float(getattr(self, name))
            if not (np.isfinite(v) and v > 0):
                raise MapValueError(f"a moving disc's {name} must be a positive number, got {getattr(self, name)!r}")
        if not np.isfinite(float(self.t_start)):
            raise MapValueError(f"a moving disc's start time must be finite, got {self.t_start!r}")
        seg = np.hypot(*np.diff(P, axis=0).T)
        s = np.concatenate([[0.0], np.cumsum(seg)])
        P.setflags(write=False)
        s.setflags(write=False)
        object.__setattr__(self, "path", P)
        object.__setattr__(self, "radius", float(self.radius))
        object.__setattr__(self, "speed", float(self.speed))
        object.__setattr__(self, "t_start", float(self.t_start))
        object.__setattr__(self, "_s", s)

    def position(self, t: float) -> np.ndarray:
        """(2,) centre at time ``t`` [s]."""
        d = min(max((float(t) - self.t_start) * self.speed, 0.0), float(self._s[-1]))
        return np.array([np.interp(d, self._s, self.path[:, 0]), np.interp(d, self._s, self.path[:, 1])])

    def velocity(self, t: float) -> np.ndarray:
        """(2,) velocity at time ``t`` (0 before the start and after the end)."""
        d = (float(t) - self.t_start) * self.speed
        if d <= 0.0 or d >= float(self._s[-1]):
            return np.zeros(2)
        k = min(int(np.searchsorted(self._s, d, side="right")) - 1, len(self.path) - 2)
        u = self.path[k + 1] - self.path[k]
        return self.speed * u / max(float(np.hypot(*u)), 1e-12)


def discs_at(discs, t: float) -> tuple[np.ndarray, np.ndarray]:
    """``(centres (M, 2), radii (M,))`` of ``discs`` at time ``t`` (the ``other_agents`` of maps.raycast.scan)."""
    if not discs:
        return np.zeros((0, 2)), np.zeros(0)
    return np.array([d.position(t) for d in discs]), np.array([d.radius for d in discs])


@dataclass(frozen=True)
class PredictedDisc:
    """A moving obstacle as a planner sees it: a disc predicted at constant velocity from an observation.

    At time ``t`` in ``[t0, t_end]`` its centre is ``centre + velocity·(t - t0)`` and its radius
    ``radius + growth·(t - t0)`` (the prediction's uncertainty grown into the disc); outside that window it is
    not there (the planner does not avoid a prediction it no longer trusts, nor the past).  Units: m, m/s, s, on
    the plan's clock."""

    centre: np.ndarray
    velocity: np.ndarray
    radius: float
    t0: float
    t_end: float
    growth: float = 0.0

    def __post_init__(self):
        for name in ("centre", "velocity"):
            v = np.array(getattr(self, name), dtype=float).reshape(-1)
            if v.shape != (2,) or not np.all(np.isfinite(v)):
                raise MapValueError(f"a predicted disc's {name} must be two finite numbers, got {getattr(self, name)!r}")
            v.setflags(write=False)
            object.__setattr__(self, name, v)
        for name in ("radius", "t0", "t_end", "growth"):
            v = float(getattr(self, name))
            if not np.isfinite(v):
                raise MapValueError(f"a predicted disc's {name} must be finite, got {getattr(self, name)!r}")
            object.__setattr__(self, name, v)
        if self.radius <= 0 or self.growth < 0:
            raise MapValueError(f"a predicted disc needs radius > 0 and growth >= 0, got {self.radius}, {self.growth}")
        if self.t_end < self.t0:
            raise MapValueError(f"a predicted disc's t_end {self.t_end} is before its t0 {self.t0}")

    def shifted(self, dt: float) -> "PredictedDisc":
        """The same prediction on a clock ``dt`` [s] later (a problem whose t = 0 is this clock's ``dt``)."""
        return PredictedDisc(centre=self.centre, velocity=self.velocity, radius=self.radius, t0=self.t0 - dt,
                             t_end=self.t_end - dt, growth=self.growth)

    def at(self, t) -> tuple[np.ndarray, np.ndarray]:
        """``(centres (n, 2), radii (n,))`` at times ``t`` (n,); radius NaN outside ``[t0, t_end]``."""
        t = np.asarray(t, dtype=float).reshape(-1)
        s = t - self.t0
        c = self.centre + s[:, None] * self.velocity
        r = np.where((s >= 0) & (t <= self.t_end), self.radius + self.growth * s, np.nan)
        return c, r


def predicted_distance(points, times, discs) -> tuple[np.ndarray, np.ndarray]:
    """``(d (n,), g (n, 2))``: signed distance [m] from ``points`` (n, 2) at ``times`` (n,) [s] to the nearest of
    ``discs`` (:class:`PredictedDisc`) there and then, and its gradient in the point (unit, away from the disc);
    ``d = inf, g = 0`` where no disc is (outside every window)."""
    P = np.asarray(points, dtype=float).reshape(-1, 2)
    t = np.asarray(times, dtype=float).reshape(-1)
    n = len(P)
    d, g = np.full(n, np.inf), np.zeros((n, 2))
    for disc in discs:
        c, r = disc.at(t)
        u = P - c
        nu = np.hypot(u[:, 0], u[:, 1])
        dd = nu - r
        closer = dd < d  # NaN radius (no disc): False
        if not closer.any():
            continue
        d[closer] = dd[closer]
        un = np.where(nu[closer, None] > 1e-12, u[closer] / np.maximum(nu[closer, None], 1e-12), np.array([1.0, 0.0]))
        g[closer] = un
    return d, g


def with_discs(d, g, points, times, discs):
    """``(d, g)`` of a field at ``points`` (n, 2) with the predicted ``discs`` at ``times`` (n,) taken in: the
    smaller distance wins, with its gradient (``g`` None: distances only).  New arrays; ``d``, ``g`` unchanged."""
    dm, gm = predicted_distance(points, times, discs)
    m = dm < d
    d = np.where(m, dm, d)
    if g is not None:
        g = np.where(m[:, None], gm, g)
    return d, g
