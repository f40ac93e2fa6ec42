"""The team clock: simulated time shared by every process of a run.

``team_time = (wall_time - epoch) * scale``: every tracker (and the demo) of one run is started with the
same ``--epoch`` (a Unix time) and ``--time-scale``, so their simulated clocks agree to the wall-clock
synchronisation of one machine (loopback: the same clock).  ``scale > 1`` runs the simulation faster than
real time (the demo uses ×8); real robots use ``scale = 1``.
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass

from ..errors import ConfigError

__all__ = ["TeamClock"]


@dataclass(frozen=True, kw_only=True)
class TeamClock:
    """Wall time ↔ team (simulated) time."""

    epoch: float
    """[s, Unix] wall time at which the team clock reads 0."""
    scale: float = 1.0
    """[1] simulated seconds per wall second; 1 = real time, 5–10 for sped-up demos; at most 100."""

    def __post_init__(self):
        for name in ("epoch", "scale"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
                raise ConfigError(f"TeamClock.{name} must be a finite number, got {v!r}")
            object.__setattr__(self, name, float(v))
        if not 0.0 < self.scale <= 100.0:
            raise ConfigError(f"time scale must be in (0, 100], got {self.scale!r}")
        if self.epoch < 0:
            raise ConfigError(f"epoch must be a Unix time >= 0, got {self.epoch!r}")

    @classmethod
    def starting_now(cls, scale: float = 1.0) -> "TeamClock":
        return cls(epoch=time.time(), scale=scale)

    def now(self) -> float:
        """[s] current team time."""
        return (time.time() - self.epoch) * self.scale

    def team_of_wall(self, wall: float) -> float:
        """[s] team time at Unix time ``wall``."""
        return (wall - self.epoch) * self.scale

    def wall_of_team(self, t: float) -> float:
        """[s, Unix] wall time at which the team clock reads ``t``."""
        return self.epoch + t / self.scale
