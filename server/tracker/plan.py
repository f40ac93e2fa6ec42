"""A published trajectory as a cheap per-step reference (pure Python floats).

:class:`PlanTrack` evaluates the GP posterior mean of the constant-velocity prior between support states,
i.e. per axis the cubic Hermite curve through ``(x_k, v_k)`` and ``(x_{k+1}, v_{k+1})`` (docs/trajectory.md),
with its first and second derivatives.  It gives the same values as
``AgentTrajectory.to_planner_trajectory().sample(t)`` (tested) at ~3 µs per call instead of ~200 µs, which
matters in a 50 Hz–400 Hz control loop.  Before the first support time it holds the start at rest, after
the last one the end at rest (as :class:`planner.Trajectory` does).

Time origin: the trajectory's support times are relative to its ``t0`` on the team clock.  A trajectory
published without ``t0`` starts at its publication ``stamp`` converted to team time — every tracker gets
the same origin from the same message (also a tracker that restarts later).
"""
from __future__ import annotations

from bisect import bisect_right
from dataclasses import dataclass

from ..schema import AgentTrajectory

__all__ = ["PlanTrack"]


@dataclass(frozen=True)
class PlanTrack:
    """One agent's planned trajectory on the team clock."""

    traj: AgentTrajectory
    t0: float
    """[s] team time of the trajectory's time 0."""

    @classmethod
    def of(cls, traj: AgentTrajectory, clock) -> "PlanTrack":
        t0 = traj.t0 if traj.t0 is not None else clock.team_of_wall(traj.stamp)
        return cls(traj, float(t0))

    @property
    def role(self) -> str | None:
        return self.traj.role

    @property
    def plan_id(self) -> str:
        return self.traj.plan_id

    @property
    def t_end(self) -> float:
        """[s] team time at which the trajectory comes to rest (its last support time)."""
        return self.t0 + self.traj.t[-1]

    @property
    def end(self) -> tuple[float, float]:
        return self.traj.x[-1], self.traj.y[-1]

    def position(self, t: float) -> tuple[float, float]:
        s = self.sample(t)
        return s[0], s[1]

    def sample(self, t: float) -> tuple[float, float, float, float, float, float]:
        """``(px, py, vx, vy, ax, ay)`` at team time ``t``."""
        tr = self.traj
        ts = tr.t
        tau = t - self.t0
        if tau <= ts[0]:
            return tr.x[0], tr.y[0], 0.0, 0.0, 0.0, 0.0
        if tau >= ts[-1]:
            return tr.x[-1], tr.y[-1], 0.0, 0.0, 0.0, 0.0
        k = bisect_right(ts, tau) - 1
        if k >= len(ts) - 1:
            k = len(ts) - 2
        dt = ts[k + 1] - ts[k]
        s = (tau - ts[k]) / dt
        s2 = s * s
        s3 = s2 * s
        h00, h10, h01, h11 = 2 * s3 - 3 * s2 + 1, s3 - 2 * s2 + s, -2 * s3 + 3 * s2, s3 - s2
        d00, d10, d01, d11 = 6 * s2 - 6 * s, 3 * s2 - 4 * s + 1, -6 * s2 + 6 * s, 3 * s2 - 2 * s
        e00, e10, e01, e11 = 12 * s - 6, 6 * s - 4, -12 * s + 6, 6 * s - 2
        out = []
        for P, V in ((tr.x, tr.vx), (tr.y, tr.vy)):
            p0, p1, v0, v1 = P[k], P[k + 1], V[k], V[k + 1]
            out.append((h00 * p0 + h01 * p1 + dt * (h10 * v0 + h11 * v1),
                        (d00 * p0 + d01 * p1) / dt + d10 * v0 + d11 * v1,
                        (e00 * p0 + e01 * p1) / (dt * dt) + (e10 * v0 + e11 * v1) / dt))
        (px, vx, ax), (py, vy, ay) = out
        return px, py, vx, vy, ax, ay
