"""Agent models (SPEC §1): unicycle 2WMR with presets and hand point, Crazyflie linear horizontal axes,
altitude PID, disturbances and sensor noise.

Everything is vectorised over agents: ground poses are ``(N, 3)`` arrays
``[x, y, θ]``, quadrotor horizontal states are ``(M, 2, 3)`` arrays
``[axis x|y][p, v, θ]`` (θ = pitch for x, roll for y).

* Unicycle (2.1) integrated exactly for commands held over a step (arc of a
  circle): ``Δp = v dt sinc(ω dt / 2) (cos, sin)(θ + ω dt / 2)``.
* Commands are saturated in the plant (:func:`saturate_unicycle`), never only
  in a controller, and a NaN / infinite command raises
  :class:`~controllers.errors.InvalidCommandError`.
* Quadrotor axis (2.5–2.6) ``ṗ = v, v̇ = g θ + d, θ̇ = c_A θ + c_B u`` is
  integrated exactly (zero-order hold on u and on the disturbance d) by the
  matrix exponential of the augmented system (:meth:`QuadrotorModel.discretise`).
* Altitude: a PID on the commanded height drives a double integrator
  ``z̈ = a`` (Assumption 3.4: z does not interact with the horizontal axes).
* Disturbances: additive accelerations on ``v̇`` of the quadrotors — a
  constant term plus gusts (rectangular pulses of random direction at
  Poisson-distributed times), drawn from a seeded :class:`numpy.random.Generator`.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from functools import partial

import numpy as np

from maps.kinematics import unicycle_step  # noqa: F401  (the shared exact arc; re-exported here)
from maps.validate import finite, positive

from .errors import ControllerValueError, InvalidCommandError

__all__ = [
    "G", "C_A", "C_B", "UnicyclePreset", "PRESETS", "AgentConfig", "QuadrotorModel", "AltitudePID",
    "Disturbance", "SensorNoise", "hand_point", "hand_velocity", "hand_to_unicycle", "unicycle_step",
    "saturate_unicycle", "altitude_step", "sample_disturbance",
]

G = 9.81
"""[m/s²] gravity used by the linear quadrotor model."""
C_A = -5.018
"""[1/s] Crazyflie attitude pole c_A (2.5)."""
C_B = 5.233
"""[1/s] Crazyflie attitude input gain c_B (2.5)."""


_pos = partial(positive, accept="float-raw", error=ControllerValueError)
_finite = partial(finite, accept="float-raw", error=ControllerValueError)


# ----------------------------------------------------------------- unicycle
@dataclass(frozen=True, kw_only=True)
class UnicyclePreset:
    """Limits and body radius of a 2WMR type (SPEC §1.1)."""

    name: str
    """Preset name."""
    v_max: float
    """[m/s] forward speed limit |v| ≤ v_max, enforced by the plant."""
    omega_max: float
    """[rad/s] turn-rate limit |ω| ≤ ω_max, enforced by the plant."""
    radius: float
    """[m] body radius for collisions and ray casting."""

    def __post_init__(self):
        for f in ("v_max", "omega_max", "radius"):
            object.__setattr__(self, f, _pos(f, getattr(self, f)))


PRESETS = {
    "burger": UnicyclePreset(name="burger", v_max=0.22, omega_max=2.84, radius=0.105),
    "waffle": UnicyclePreset(name="waffle", v_max=0.26, omega_max=1.82, radius=0.22),
    "mixed": UnicyclePreset(name="mixed", v_max=0.22, omega_max=1.8, radius=0.105),
}
"""SPEC §1.1 presets; ``mixed`` is the thesis' default for a team of burgers and waffles (per-robot radius)."""

GROUND_TYPES = ("burger", "waffle", "mixed")
QUAD_TYPES = ("crazyflie",)


@dataclass(frozen=True, kw_only=True)
class AgentConfig:
    """One agent of a simulated team."""

    id: str
    """Agent id."""
    type: str
    """``burger`` | ``waffle`` | ``mixed`` (2WMR) or ``crazyflie`` (quadrotor)."""
    start: np.ndarray
    """[m, m, rad] start (x, y, θ); θ is ignored for quadrotors (they start level and at rest)."""
    z: float = 0.0
    """[m] start height and commanded height of a quadrotor (0 for 2WMRs)."""
    z_command: float | None = None
    """[m] commanded height of a quadrotor when different from ``z`` (the altitude PID climbs to it)."""
    v_max: float | None = None
    """[m/s] 2WMR speed limit; None takes the preset's."""
    omega_max: float | None = None
    """[rad/s] 2WMR turn-rate limit; None takes the preset's."""
    radius: float | None = None
    """[m] body radius; None takes the preset's (0.05 m for a Crazyflie)."""

    def __post_init__(self):
        if self.type not in GROUND_TYPES + QUAD_TYPES:
            raise ControllerValueError(f"agent {self.id!r}: unknown type {self.type!r}; expected one of "
                                       f"{', '.join(GROUND_TYPES + QUAD_TYPES)}")
        s = np.array(self.start, dtype=float).reshape(-1)
        if s.shape == (2,):
            s = np.append(s, 0.0)
        if s.shape != (3,) or not np.all(np.isfinite(s)):
            raise ControllerValueError(f"agent {self.id!r}: start must be finite (x, y[, θ]), got {self.start!r}")
        s.setflags(write=False)
        object.__setattr__(self, "start", s)
        object.__setattr__(self, "z", _pos(f"agent {self.id!r} z", self.z, allow_zero=True))
        if self.z_command is not None:
            object.__setattr__(self, "z_command", _pos(f"agent {self.id!r} z_command", self.z_command, allow_zero=True))
        pre = PRESETS.get(self.type)
        defaults = (pre.v_max, pre.omega_max, pre.radius) if pre else (math.inf, math.inf, 0.05)
        for f, d in zip(("v_max", "omega_max", "radius"), defaults):
            v = getattr(self, f)
            object.__setattr__(self, f, d if v is None else _pos(f"agent {self.id!r} {f}", v, allow_inf=f != "radius"))

    @property
    def is_ground(self) -> bool:
        return self.type in GROUND_TYPES

    @property
    def height_command(self) -> float:
        return self.z if self.z_command is None else self.z_command

    @classmethod
    def from_spec(cls, spec) -> "AgentConfig":
        """From a :class:`maps.scenario.AgentSpec` (fields id, type, start, z, v_max, omega_max, radius)."""
        quad = spec.type in QUAD_TYPES
        return cls(id=spec.id, type=spec.type, start=spec.start, z=float(spec.z) if quad else 0.0,
                   v_max=None if quad else spec.v_max, omega_max=None if quad else spec.omega_max,
                   radius=spec.radius)


def hand_point(poses: np.ndarray, L: float) -> np.ndarray:
    """(N, 2) hand points ``h = (x + L cos θ, y + L sin θ)`` of poses (N, 3) (2.2)."""
    th = poses[:, 2]
    return poses[:, :2] + L * np.stack((np.cos(th), np.sin(th)), axis=1)


def hand_velocity(poses: np.ndarray, v: np.ndarray, w: np.ndarray, L: float) -> np.ndarray:
    """(N, 2) hand-point velocities ``ḣ`` for commands (v, ω)."""
    c, s = np.cos(poses[:, 2]), np.sin(poses[:, 2])
    Lw = L * w
    return np.stack((v * c - Lw * s, v * s + Lw * c), axis=1)


def hand_to_unicycle(poses: np.ndarray, u: np.ndarray, L: float) -> tuple[np.ndarray, np.ndarray]:
    """Map hand-point velocity commands u (N, 2) to (v, ω) with (2.2)."""
    c, s = np.cos(poses[:, 2]), np.sin(poses[:, 2])
    return c * u[:, 0] + s * u[:, 1], (-s * u[:, 0] + c * u[:, 1]) / L


def saturate_unicycle(v, w, v_max, omega_max, ids=None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Clip (v, ω) to the limits; return (v, ω, saturated mask).  NaN / inf commands raise."""
    if not (np.all(np.isfinite(v)) and np.all(np.isfinite(w))):
        bad = np.flatnonzero(~(np.isfinite(v) & np.isfinite(w)))
        who = [ids[i] for i in bad] if ids is not None else bad.tolist()
        raise InvalidCommandError(f"non-finite 2WMR command for agent(s) {who}: v={np.asarray(v)[bad].tolist()}, "
                                  f"ω={np.asarray(w)[bad].tolist()}; a controller produced NaN/inf "
                                  "(check the state and parameters)")
    vs = np.clip(v, -v_max, v_max)
    ws = np.clip(w, -omega_max, omega_max)
    return vs, ws, (vs != v) | (ws != w)


# ---------------------------------------------------------------- quadrotor
@dataclass(frozen=True, kw_only=True)
class QuadrotorModel:
    """Linearised Crazyflie horizontal axis (2.5–2.6), the same for x (pitch) and y (roll)."""

    g: float = G
    """[m/s²] gravity; v̇ = g θ."""
    c_A: float = C_A
    """[1/s] attitude pole; θ̇ = c_A θ + c_B u (thesis −5.018)."""
    c_B: float = C_B
    """[1/s] attitude input gain (thesis 5.233); u ≈ commanded angle in rad (steady state θ = −c_B u / c_A)."""
    u_max: float = math.inf
    """[rad] optional command limit |u| ≤ u_max in the plant; inf (thesis: none). ~0.17 keeps the steady tilt < 10°."""
    tilt_limit: float = math.radians(10.0)
    """[rad] validity limit of the linear model; runs report peak |roll|, |pitch| and flag exceeding it."""

    def __post_init__(self):
        object.__setattr__(self, "g", _pos("g", self.g))
        object.__setattr__(self, "c_A", _finite("c_A", self.c_A))
        object.__setattr__(self, "c_B", _finite("c_B", self.c_B))
        if self.c_B == 0:
            raise ControllerValueError("c_B must be non-zero (the input must reach the attitude)")
        object.__setattr__(self, "u_max", _pos("u_max", self.u_max, allow_inf=True))
        object.__setattr__(self, "tilt_limit", _pos("tilt_limit", self.tilt_limit))

    def matrices(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Continuous (A, B_u, B_d) of one axis, state [p, v, θ]."""
        A = np.array([[0.0, 1.0, 0.0], [0.0, 0.0, self.g], [0.0, 0.0, self.c_A]])
        return A, np.array([0.0, 0.0, self.c_B]), np.array([0.0, 1.0, 0.0])

    def discretise(self, dt: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Exact zero-order-hold discretisation: x⁺ = Φ x + Γ_u u + Γ_d d."""
        from scipy.linalg import expm

        dt = _pos("dt", dt)
        A, Bu, Bd = self.matrices()
        aug = np.zeros((5, 5))
        aug[:3, :3] = A
        aug[:3, 3] = Bu
        aug[:3, 4] = Bd
        E = expm(aug * dt)
        return E[:3, :3].copy(), E[:3, 3].copy(), E[:3, 4].copy()


@dataclass(frozen=True, kw_only=True)
class AltitudePID:
    """Altitude hold (Assumption 3.4): PID on the commanded height driving ``z̈ = a``."""

    kp: float = 4.0
    """[1/s²] proportional gain; with kd = 4, ki = 1 the closed-loop poles are -2.62, -1, -0.38 1/s."""
    ki: float = 1.0
    """[1/s³] integral gain (removes a constant vertical bias)."""
    kd: float = 4.0
    """[1/s] derivative gain (on the measured vertical speed, no derivative kick)."""
    a_max: float = 5.0
    """[m/s²] vertical acceleration limit."""

    def __post_init__(self):
        for f in ("kp", "ki", "kd"):
            object.__setattr__(self, f, _pos(f, getattr(self, f), allow_zero=True))
        object.__setattr__(self, "a_max", _pos("a_max", self.a_max))


def altitude_step(z: np.ndarray, zdot: np.ndarray, integ: np.ndarray, z_cmd: np.ndarray, pid: AltitudePID,
                  dt: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """One semi-implicit Euler step of the altitude loop; returns (z, ż, integral)."""
    e = z_cmd - z
    integ = integ + e * dt
    a = np.clip(pid.kp * e + pid.ki * integ - pid.kd * zdot, -pid.a_max, pid.a_max)
    zdot = zdot + a * dt
    return z + zdot * dt, zdot, integ


# ------------------------------------------------------------- disturbances
@dataclass(frozen=True, kw_only=True)
class Disturbance:
    """Additive horizontal acceleration on the quadrotors' v̇ (SPEC §1.2)."""

    constant: tuple[float, float] = (0.0, 0.0)
    """[m/s²] constant acceleration (x, y) on every quadrotor (e.g. a steady wind)."""
    gust_rate: float = 0.0
    """[1/s] mean number of gusts per second per quadrotor (Poisson); 0 = no gusts."""
    gust_amplitude: float = 0.0
    """[m/s²] magnitude of a gust's acceleration (direction uniformly random)."""
    gust_duration: float = 0.5
    """[s] length of each rectangular gust pulse."""
    t_start: float = 0.0
    """[s] time from which the disturbance (constant and gusts) acts."""
    t_end: float = math.inf
    """[s] time after which it stops."""

    def __post_init__(self):
        c = np.array(self.constant, dtype=float).reshape(-1)
        if c.shape != (2,) or not np.all(np.isfinite(c)):
            raise ControllerValueError(f"disturbance constant must be two finite numbers (x, y), got {self.constant!r}")
        object.__setattr__(self, "constant", (float(c[0]), float(c[1])))
        object.__setattr__(self, "gust_rate", _pos("gust_rate", self.gust_rate, allow_zero=True))
        object.__setattr__(self, "gust_amplitude", _pos("gust_amplitude", self.gust_amplitude, allow_zero=True))
        object.__setattr__(self, "gust_duration", _pos("gust_duration", self.gust_duration))
        object.__setattr__(self, "t_start", _pos("t_start", self.t_start, allow_zero=True))
        object.__setattr__(self, "t_end", _pos("t_end", self.t_end, allow_inf=True))
        if self.t_end <= self.t_start:
            raise ControllerValueError(f"disturbance t_end ({self.t_end}) must be after t_start ({self.t_start})")

    @property
    def active(self) -> bool:
        return any(self.constant) or (self.gust_rate > 0 and self.gust_amplitude > 0)


def sample_disturbance(dist: Disturbance | None, times: np.ndarray, m: int, rng: np.random.Generator) -> np.ndarray | None:
    """(T, m, 2) accelerations at ``times`` (held over each step) for m quadrotors; None when inactive."""
    if dist is None or not dist.active or m == 0:
        return None
    T = len(times)
    out = np.zeros((T, m, 2))
    on = (times >= dist.t_start) & (times < dist.t_end)
    out[on] += np.array(dist.constant)
    if dist.gust_rate > 0 and dist.gust_amplitude > 0:
        t0 = max(dist.t_start, float(times[0]))
        t1 = min(dist.t_end, float(times[-1]))
        span = max(t1 - t0, 0.0)
        for j in range(m):  # per-agent draw at setup, not in the loop
            k = rng.poisson(dist.gust_rate * span)
            starts = np.sort(rng.uniform(t0, t1, k))
            ang = rng.uniform(-np.pi, np.pi, k)
            for ts, a in zip(starts, ang):
                sel = (times >= ts) & (times < min(ts + dist.gust_duration, dist.t_end))
                out[sel, j] += dist.gust_amplitude * np.array([np.cos(a), np.sin(a)])
    return out


@dataclass(frozen=True, kw_only=True)
class SensorNoise:
    """Gaussian measurement noise on what agents measure and communicate; off (all zero) by default."""

    position_std: float = 0.0
    """[m] standard deviation on positions."""
    velocity_std: float = 0.0
    """[m/s] standard deviation on velocities."""
    angle_std: float = 0.0
    """[rad] standard deviation on quadrotor roll/pitch and 2WMR heading."""

    def __post_init__(self):
        for f in ("position_std", "velocity_std", "angle_std"):
            object.__setattr__(self, f, _pos(f, getattr(self, f), allow_zero=True))

    @property
    def active(self) -> bool:
        return self.position_std > 0 or self.velocity_std > 0 or self.angle_std > 0
