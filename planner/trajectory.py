"""Planned trajectory of one agent: support times and states, sampled with the GP interpolation.

:meth:`Trajectory.sample` is the ``Reference`` protocol controllers use
(``sample(t) -> (position, velocity, acceleration)``).  Between support
states it evaluates the GP posterior mean ``x(τ) = Λ(τ) x_k + Ψ(τ) x_{k+1}``
of :mod:`planner.gp` — for the constant-velocity prior this is the cubic
Hermite curve through the two states' positions and velocities — and the
acceleration is its exact τ-derivative (``dΛ/dτ``, ``dΨ/dτ``), piecewise
linear in time and discontinuous at support times (right-continuous; the
last support time uses the last interval).

Outside ``[t_0, t_N]`` the agent holds its end position: before the start
it is at the start position, after the end at the final position, with zero
velocity and acceleration (a robot that has arrived stops).
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from . import gp
from .errors import InvalidProblemError, NonFiniteInputError

__all__ = ["Trajectory", "team_dense_positions"]


@dataclass(frozen=True, kw_only=True)
class Trajectory:
    """Support times and states ``[p; v]`` of one agent."""

    agent_id: str
    """Agent this trajectory belongs to."""
    times: np.ndarray
    """[s] (N+1,) strictly increasing support times."""
    states: np.ndarray
    """[m, m/s] (N+1, 2·dim) support states, positions first."""
    role: str | None = None
    """Role the agent plays (e.g. "L1"), when known."""
    _dts: np.ndarray = field(default=None, init=False, repr=False, compare=False)

    def __post_init__(self):
        t = np.array(self.times, dtype=float).reshape(-1)
        x = np.array(self.states, dtype=float)
        if x.ndim != 2 or x.shape[0] != t.shape[0] or x.shape[1] % 2 or x.shape[1] < 2:
            raise InvalidProblemError(f"trajectory needs (N+1,) times and (N+1, 2·dim) states, got {t.shape} and {x.shape}")
        if t.shape[0] < 2:
            raise InvalidProblemError("a trajectory needs at least two support states")
        if not (np.isfinite(t).all() and np.isfinite(x).all()):  # the methods: a replan makes many of these
            raise NonFiniteInputError(f"trajectory of {self.agent_id!r} has NaN or infinite times/states")
        dts = t[1:] - t[:-1]
        if (dts <= 0).any():
            raise InvalidProblemError("trajectory times must be strictly increasing")
        for a in (t, x, dts):
            a.setflags(write=False)
        object.__setattr__(self, "times", t)
        object.__setattr__(self, "states", x)
        object.__setattr__(self, "_dts", dts)

    # ------------------------------------------------------------ properties
    @property
    def dim(self) -> int:
        return self.states.shape[1] // 2

    @property
    def positions(self) -> np.ndarray:
        return self.states[:, :self.dim]

    @property
    def velocities(self) -> np.ndarray:
        return self.states[:, self.dim:]

    @property
    def start_time(self) -> float:
        return float(self.times[0])

    @property
    def end_time(self) -> float:
        return float(self.times[-1])

    @property
    def duration(self) -> float:
        return self.end_time - self.start_time

    # --------------------------------------------------------------- sample
    def _uniform_dt(self) -> float | None:
        d = self._dts
        m = float(d.mean())
        return m if float(d.max() - d.min()) <= 1e-9 * m else None

    def sample(self, t):
        """``(position, velocity, acceleration)`` at time(s) ``t`` [s].

        Scalar ``t`` gives three ``(dim,)`` arrays, an array of shape ``S``
        gives ``S + (dim,)`` arrays.
        """
        ta = np.asarray(t, dtype=float)
        if not np.all(np.isfinite(ta)):
            raise NonFiniteInputError(f"sample time must be finite, got {t!r}")
        flat = ta.reshape(-1)
        d = self.dim
        n = len(self.times) - 1
        tc = np.clip(flat, self.times[0], self.times[-1])
        k = np.clip(np.searchsorted(self.times, tc, side="right") - 1, 0, n - 1)
        tau = tc - self.times[k]
        p0, v0 = self.states[k, :d], self.states[k, d:]
        p1, v1 = self.states[k + 1, :d], self.states[k + 1, d:]
        M = len(flat)
        lam = np.empty((M, 2, 2))
        psi = np.empty((M, 2, 2))
        dlam = np.empty((M, 2, 2))
        dpsi = np.empty((M, 2, 2))
        u = self._uniform_dt()
        groups = [(u, slice(None))] if u is not None else [(float(dt), self._dts[k] == dt) for dt in np.unique(self._dts[k])]
        for dt, m in groups:
            lam[m], psi[m], dlam[m], dpsi[m] = gp._interpolation_rates(dt, np.minimum(tau[m], dt))
        # blockwise application of kron(·, I): x(τ) = Λ x_k + Ψ x_{k+1}
        def rows(A, B, r):
            return (A[:, r, 0, None] * p0 + A[:, r, 1, None] * v0 + B[:, r, 0, None] * p1 + B[:, r, 1, None] * v1)
        pos, vel, acc = rows(lam, psi, 0), rows(lam, psi, 1), rows(dlam, dpsi, 1)
        outside = (flat < self.times[0]) | (flat > self.times[-1])
        if np.any(outside):
            vel[outside] = 0.0
            acc[outside] = 0.0
        shape = ta.shape + (d,)
        return pos.reshape(shape), vel.reshape(shape), acc.reshape(shape)

    def dense_positions(self, per_interval: int):
        """``(times, positions)`` at :meth:`dense_times` — fast path: one set of interpolation
        coefficients shared by all intervals when the support times are uniform."""
        if self._uniform_dt() is None:
            t = self.dense_times(per_interval)
            return t, self.sample(t)[0]
        t, P = team_dense_positions(self.times, self.states[None], per_interval)
        return t, P[0]

    def sample_uniform(self, step: float):
        """Times ``t_0, t_0+step, …, t_N`` (the end included) and their positions / velocities / accelerations."""
        if not np.isfinite(step) or step <= 0:
            raise InvalidProblemError(f"sample step must be a positive number of seconds, got {step!r}")
        n = int(np.ceil(self.duration / step - 1e-9))
        t = np.linspace(self.start_time, self.end_time, n + 1)
        return (t, *self.sample(t))

    def dense_times(self, per_interval: int) -> np.ndarray:
        """Support times with ``per_interval - 1`` evenly spaced times inserted in every interval."""
        m = max(int(per_interval), 1)
        frac = np.arange(m) / m
        t = (self.times[:-1, None] + frac[None] * self._dts[:, None]).reshape(-1)
        return np.append(t, self.times[-1])

    def to_dict(self) -> dict:
        """Plain-JSON form: support times, positions and velocities per axis."""
        names = "xyz"[: self.dim]
        d = {"t": self.times.tolist()}
        for i, c in enumerate(names):
            d[c] = self.positions[:, i].tolist()
        for i, c in enumerate(names):
            d["v" + c] = self.velocities[:, i].tolist()
        if self.role is not None:
            d["role"] = self.role
        return d

    @classmethod
    def from_dict(cls, agent_id: str, d: dict) -> "Trajectory":
        names = "xyz" if "z" in d else "xy"
        p = np.column_stack([d[c] for c in names])
        v = np.column_stack([d["v" + c] for c in names])
        return cls(agent_id=agent_id, times=d["t"], states=np.hstack([p, v]), role=d.get("role"))


def team_dense_positions(times: np.ndarray, states: np.ndarray, per_interval: int) -> tuple:
    """``(times (M,), positions (A, M, dim))``: :meth:`Trajectory.dense_positions` of a team's trajectories that
    share the support ``times`` (N+1,), their states ``states`` (A, N+1, 2·dim) stacked — uniform times: one set of
    interpolation coefficients for every interval of every agent."""
    times = np.asarray(times, dtype=float)
    m = max(int(per_interval), 1)
    dts = np.diff(times)
    u = float(dts.mean())
    if float(dts.max() - dts.min()) > 1e-9 * u:  # not one uniform step: each agent sampled on its own times
        ts = [Trajectory(agent_id=str(i), times=times, states=x).dense_positions(m) for i, x in enumerate(states)]
        return ts[0][0], np.stack([p for _, p in ts])
    frac = np.arange(m) / m
    t = np.append((times[:-1, None] + frac[None] * dts[:, None]).reshape(-1), times[-1])
    l0, l1, p0, p1 = gp.position_basis(u, m)                                      # (m,) each
    A, N1, D = states.shape
    d = D // 2
    P, V = states[..., :d, None], states[..., d:, None]                          # (A, N1, d, 1)
    # (A, N, d, m): the m samples innermost (numpy's broadcast loops cost per run of the last axis: 2-long runs of
    # an (N, m, d) layout made this 2× slower)
    p = l0 * P[:, :-1] + l1 * V[:, :-1] + p0 * P[:, 1:] + p1 * V[:, 1:]
    return t, np.concatenate([p.transpose(0, 1, 3, 2).reshape(A, -1, d), states[:, -1:, :d]], axis=1)
