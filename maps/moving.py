"""Moving obstacles: discs that walk along a polyline at a constant speed (a person crossing the team's path).

They are part of the world the robots and their LiDARs are in, never of a map given to the planner
(``world.moving`` in a scenario, docs/scenarios.md).  Units: metres, seconds.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .errors import MapValueError

__all__ = ["MovingDisc", "discs_at"]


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
