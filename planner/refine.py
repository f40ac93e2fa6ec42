"""Kinodynamic refinement of a ground leader's GP trajectory with CasADi/IPOPT (SPEC §7.4).

GPMP2 plans a double-integrator path ``p(t)`` that ignores the 2WMR's
non-holonomic constraint and its actual initial heading.  :func:`refine`
turns it into a unicycle trajectory ``(x, y, θ, v, ω)(t)`` on the GP's time
grid ``t_0 < … < t_{K-1}`` (intervals longer than ``max_step_s`` are split, the
new nodes taken from the GP's own interpolant — for the constant-velocity prior
that is the cubic Hermite through the support positions and velocities):

**Dynamics.**  State ``x_k = (x, y, θ)`` at every node, controls ``(v_k, ω_k)``
piecewise constant on ``[t_k, t_{k+1})`` (what a robot driver executes),
``ẋ = v cos θ, ẏ = v sin θ, θ̇ = ω`` discretised by RK4 with
``rk4_substeps`` steps per interval (multiple shooting: ``x_{k+1} = F(x_k, u_k, h_k)``
are equality constraints).  With (v, ω) constant, θ is linear in time and
RK4 integrates it exactly, while its position update reduces to Simpson's rule
on ``v cos θ(t)``: local error ≤ ``v ω⁴ dt⁵ / 2880`` — 6e-8 m for v = 0.22 m/s,
ω = 1.8 rad/s, dt = 0.15 s (default 2 substeps of a 0.3 s interval).
:meth:`RefinedTrajectory.sample` integrates the exact arc between nodes.

**Constraints.**  ``x_0 = (p̄_0, θ_0)`` (the robot's real heading);
``|v| ≤ v_max`` (``0 ≤ v`` if reversing is not allowed), ``|ω| ≤ ω_max``;
optional acceleration limits on consecutive controls; the **tube**
``‖p_k − p̄_k‖ ≤ tube_radius`` at every node — time-synchronised, so leaders
planned jointly with the formation factor stay where the formation expects
them *at that time* (this implies the geometric tube around the path);
**clearance** ``sdf(p) ≥ robot_radius + clearance_margin`` at every node and
at every interval's RK4 half-step point.

**SDF inside CasADi.**  We use a cubic ``casadi.interpolant('bspline')`` of the
map's SDF sampled on the SDF's own lattice (same origin and resolution, so it
interpolates the grid values exactly at the lattice points), cropped to the
trajectory's bounding box grown by the tube radius plus a few cells.  The
lattice is sampled through :meth:`SignedDistanceField.distance`, so a crop that
reaches beyond the map uses the map's documented outside extension.  Unlike
linearising at the GP points, this stays accurate anywhere in the tube and
gives IPOPT smooth first and second derivatives.  The bspline differs from the
bilinear field by ``O(resolution²·curvature)`` (≈1 mm at 5 cm cells near a
0.1 m circle), well inside a typical margin; clearance is re-checked with the
bilinear field after the solve.

**Objective** (``T`` = duration, sums over intervals weighted by ``h_k/T``,
i.e. time averages)::

    w_position · mean ‖p − p̄‖²  +  w_velocity · mean ‖v e(θ_mid) − v̄‖²
    + w_effort · mean (v² + ω²)  +  w_smooth · mean ((Δv/h)² + (Δω/h)²)
    + w_goal · ‖p_{K-1} − p̄_{K-1}‖²

Time warping is not done: the refined trajectory keeps the GP timing.

**Outcome, not exception.**  An IPOPT failure returns a result with
``success=False`` and the solver's status in ``message`` (the last iterate is
still carried).  Only bad input raises (NaN, mismatched shapes, non-positive
limits) — :mod:`planner.errors` types, all ``ValueError``.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field, replace
from functools import partial

import numpy as np

from maps import SignedDistanceField, wrap_angle
from maps.params import params_from_mapping
from maps.kinematics import arc as _arc
from maps.outcome import Outcome, PlanStatus
from maps.validate import positive

from .errors import InvalidParameterError, InvalidProblemError, NonFiniteInputError

__all__ = ["RefineParams", "RefinedTrajectory", "refine", "ROBOT_PRESETS"]

ROBOT_PRESETS = {
    # name: (v_max [m/s], omega_max [rad/s], body radius [m]); SPEC §1.1
    "burger": (0.22, 2.84, 0.105),
    "waffle": (0.26, 1.82, 0.22),
    "mixed": (0.22, 1.8, None),  # the thesis' mixed-team limits; body radius per robot
}

SUCCEEDED, NOT_CONVERGED, IN_COLLISION, TIMED_OUT = (PlanStatus.SUCCEEDED, PlanStatus.NOT_CONVERGED, PlanStatus.IN_COLLISION,
                                                     PlanStatus.TIMED_OUT)
_SNAP_S = 1e-9
"""[s] sampling: a time this close before a node counts as the node (float tick times landing just short)."""


_pos = partial(positive, wording="finite-first", error=InvalidParameterError)


@dataclass(frozen=True, kw_only=True)
class RefineParams:
    """Parameters of :func:`refine` (defaults: the thesis' mixed team, burger body)."""

    v_max: float = 0.22
    """[m/s] speed limit |v| ≤ v_max; burger 0.22, waffle 0.26, mixed team 0.22."""
    omega_max: float = 1.8
    """[rad/s] turn-rate limit |ω| ≤ ω_max; burger 2.84, waffle 1.82, mixed team 1.8."""
    robot_radius: float = 0.105
    """[m] body radius used in the clearance constraint; burger 0.105, waffle 0.22."""
    tube_radius: float = 0.3
    """[m] max distance from the GP position at the same time; 0.1–0.5; small = close tracking of the GP
    timing but may be infeasible when the robot must first turn (a 90° turn at 1.8 rad/s takes 0.9 s)."""
    clearance_margin: float = 0.05
    """[m] required free distance beyond the body; 0–0.3; larger keeps farther from obstacles (within the tube)."""
    allow_reverse: bool = True
    """[-] allow v < 0 (TurtleBots can reverse); False constrains 0 ≤ v ≤ v_max."""
    a_max: float | None = None
    """[m/s²] optional limit on |v_{k+1} − v_k| / h; None = no limit; TurtleBot3 ≈ 1–2.5."""
    alpha_max: float | None = None
    """[rad/s²] optional limit on |ω_{k+1} − ω_k| / h; None = no limit."""
    w_position: float = 1.0
    """[1/m²·m²] weight of the time-mean squared position error to the GP; the main tracking term."""
    w_velocity: float = 0.5
    """[s²/m²·m²] weight of the time-mean squared velocity-vector error; helps align the heading early."""
    w_goal: float = 10.0
    """[1/m²·m²] weight of the squared final position error; pulls the end onto the GP goal."""
    w_effort: float = 1e-3
    """[s²] weight of the time-mean of v² + ω²; small regulariser."""
    w_smooth: float = 1e-3
    """[s⁴] weight of the time-mean squared control rate; small; larger = smoother commands."""
    max_step_s: float | None = 0.3
    """[s] longest refinement interval; longer GP intervals are split evenly, the new nodes taken from the
    GP's own interpolant (cubic Hermite through the support states); None = keep the GP's time grid."""
    control_period_s: float | None = None
    """[s] control period of the tracker that will execute the trajectory (e.g. 0.02); when set, the nodes are
    put on its clock instead: ``t_0 + m·control_period_s`` with intervals of the largest multiple of the period
    that is ≤ max_step_s (the last node at the GP's end time, the last interval one to two periods), the GP
    taken from its own interpolant there.  A sampled-data tracker whose ticks fall on this grid then holds
    each (v, ω) for whole steps and can execute the trajectory exactly (off the grid, a control change inside
    a step costs ≈ Δv·dt of tracking error).  None = split the GP intervals (max_step_s)."""
    rk4_substeps: int = 2
    """[-] RK4 steps per interval; 1–4; more = smaller discretisation error, slower."""
    dense_checks: int = 8
    """[-] exact-arc samples per interval used by the post-solve clearance/tube checks."""
    max_iter: int = 500
    """[-] IPOPT iteration limit."""
    tol: float = 1e-6
    """[-] IPOPT convergence tolerance (dynamics constraints are held to 1e-8)."""
    max_time_s: float = 10.0
    """[s] IPOPT CPU-time budget; TIMED_OUT when exceeded."""

    def __post_init__(self):
        for name in ("v_max", "omega_max", "tube_radius", "tol", "max_time_s"):
            object.__setattr__(self, name, _pos(name, getattr(self, name)))
        for name in ("robot_radius", "clearance_margin", "w_position", "w_velocity", "w_goal", "w_effort",
                     "w_smooth"):
            object.__setattr__(self, name, _pos(name, getattr(self, name), allow_zero=True))
        for name in ("a_max", "alpha_max", "max_step_s", "control_period_s"):
            object.__setattr__(self, name, _pos(name, getattr(self, name), allow_none=True))
        if self.control_period_s is not None and (self.max_step_s is None or self.max_step_s < self.control_period_s):
            raise InvalidParameterError(f"control_period_s = {self.control_period_s} needs max_step_s ≥ it (the "
                                        f"interval is the largest multiple of the period ≤ max_step_s), got "
                                        f"max_step_s = {self.max_step_s}")
        for name in ("rk4_substeps", "dense_checks", "max_iter"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 1:
                raise InvalidParameterError(f"{name} must be a positive integer, got {v!r}")
        object.__setattr__(self, "allow_reverse", bool(self.allow_reverse))

    @classmethod
    def for_robot(cls, preset: str, *, where: str = "", **overrides) -> "RefineParams":
        """Limits and body radius from a SPEC §1.1 preset ("burger", "waffle", "mixed"), then overrides
        (:func:`maps.params.params_from_mapping`: unknown names are errors; ``where`` names them in errors)."""
        if preset not in ROBOT_PRESETS:
            raise InvalidParameterError(f"unknown robot preset {preset!r}; expected one of {sorted(ROBOT_PRESETS)}")
        v, w, r = ROBOT_PRESETS[preset]
        kw = {"v_max": v, "omega_max": w}
        if r is not None:
            kw["robot_radius"] = r
        elif "robot_radius" not in overrides:
            raise InvalidParameterError("the 'mixed' preset needs robot_radius= (body radius of this robot)")
        kw.update(overrides)
        return params_from_mapping(cls, kw, where=where, error=InvalidParameterError, noun="refine parameter")


def _ro(a) -> np.ndarray:
    a = np.array(a, dtype=float)
    a.setflags(write=False)
    return a


@dataclass(frozen=True, kw_only=True)
class RefinedTrajectory(Outcome):
    """A unicycle trajectory on the GP's time grid (arrays read-only); ``succeeded`` is ``success``.

    ``v[k], omega[k]`` are applied on ``[t[k], t[k+1])``; the last entries are 0
    (after ``t[-1]`` the reference holds still).  ``theta`` is wrapped to (-π, π].
    """

    t: np.ndarray
    """[s] (K,) node times."""
    x: np.ndarray
    """[m] (K,) x at the nodes."""
    y: np.ndarray
    """[m] (K,) y at the nodes."""
    theta: np.ndarray
    """[rad] (K,) heading at the nodes, wrapped."""
    v: np.ndarray
    """[m/s] (K,) forward speed on each interval (last entry 0)."""
    omega: np.ndarray
    """[rad/s] (K,) turn rate on each interval (last entry 0)."""
    success: bool
    """IPOPT converged and the dense check found no collision (also :attr:`succeeded`)."""
    status: PlanStatus
    """SUCCEEDED | NOT_CONVERGED | IN_COLLISION | TIMED_OUT (:class:`maps.outcome.PlanStatus`, str-valued)."""
    message: str = ""
    """IPOPT's return status and notes."""
    iterations: int = 0
    """[-] IPOPT iterations."""
    solve_time_s: float = 0.0
    """[s] wall time of build + solve."""
    cost: float = float("nan")
    """[m²] final objective value."""
    min_clearance_m: float = float("inf")
    """[m] min over dense exact-arc samples of sdf − robot_radius (inf without an SDF)."""
    max_tube_deviation_m: float = 0.0
    """[m] max over nodes of ‖p_k − p̄_k‖."""
    max_dynamics_error_m: float = 0.0
    """[m] max over intervals of the gap between the next node and the exact arc from the previous one."""
    gp_positions: np.ndarray = field(default=None, repr=False)
    """[m] (K, 2) the GP positions that were refined (reference for the tube)."""

    def __post_init__(self):
        for name in ("t", "x", "y", "theta", "v", "omega"):
            object.__setattr__(self, name, _ro(getattr(self, name)))
        if self.gp_positions is not None:
            object.__setattr__(self, "gp_positions", _ro(self.gp_positions))
        K = self.t.shape[0]
        if any(getattr(self, n).shape != (K,) for n in ("x", "y", "theta", "v", "omega")):
            raise InvalidProblemError("RefinedTrajectory arrays must all have shape (K,)")

    @property
    def succeeded(self) -> bool:
        """IPOPT converged and the dense check found no collision (the same as ``success``)."""
        return bool(self.success)

    @property
    def positions(self) -> np.ndarray:
        """[m] (K, 2) node positions."""
        return np.column_stack([self.x, self.y])

    @property
    def start_time(self) -> float:
        return float(self.t[0])

    @property
    def end_time(self) -> float:
        return float(self.t[-1])

    @property
    def duration(self) -> float:
        """[s] t[-1] − t[0] (the Reference protocol's time to rest when t[0] = 0)."""
        return float(self.t[-1] - self.t[0])

    def _state(self, t):
        tq = np.asarray(t, dtype=float)
        ts = np.atleast_1d(tq)
        K = self.t.shape[0]
        # a time within _SNAP_S before a node counts as the node (a tracker's accumulated tick times)
        k = np.clip(np.searchsorted(self.t, ts + _SNAP_S, side="right") - 1, 0, K - 2)
        tau = np.clip(ts - self.t[k], 0.0, self.t[k + 1] - self.t[k])
        end = ts + _SNAP_S >= self.t[-1]
        active = (ts >= self.t[0]) & ~end
        v = np.where(active, self.v[k], 0.0)
        w = np.where(active, self.omega[k], 0.0)
        x, y, th = _arc(self.x[k], self.y[k], self.theta[k], v, w, np.where(active, tau, 0.0))
        x = np.where(end, self.x[-1], x)
        y = np.where(end, self.y[-1], y)
        th = np.where(end, self.theta[-1], th)
        return tq.ndim == 0, x, y, th, v, w

    def sample(self, t):
        """Reference protocol: (position, velocity, acceleration) at time(s) t.

        Scalar t -> three (2,) arrays; array t (N,) -> three (N, 2) arrays.  Between
        nodes the exact arc of the interval's (v, ω); before t[0] / after t[-1] the
        robot holds its first / last pose at rest.  The acceleration is the
        centripetal v ω n(θ) (control steps at the nodes are impulses, omitted).
        """
        scalar, x, y, th, v, w = self._state(t)
        c, s = np.cos(th), np.sin(th)
        p = np.column_stack([x, y])
        vel = np.column_stack([v * c, v * s])
        acc = np.column_stack([-v * w * s, v * w * c])
        return (p[0], vel[0], acc[0]) if scalar else (p, vel, acc)

    def sample_many(self, ts):
        """Vectorised :meth:`sample`: (N,) times -> three (N, 2) arrays."""
        return self.sample(np.atleast_1d(np.asarray(ts, dtype=float)))

    def pose(self, t):
        """(x, y, θ) at time(s) t, θ wrapped; scalar t -> floats, array -> (N,) arrays."""
        scalar, x, y, th, _, _ = self._state(t)
        th = np.atleast_1d(wrap_angle(th))
        return (float(x[0]), float(y[0]), float(th[0])) if scalar else (x, y, th)

    def heading(self, t):
        """[rad] heading θ(t), wrapped."""
        return self.pose(t)[2]

    def sample_heading(self, ts):
        """Heading-aware Reference protocol (``controllers.reference.HeadingReference``): ``(θ, ω)`` at the
        (N,) times ``ts`` — heading [rad] (not wrapped) and turn rate [rad/s] (0 outside [t[0], t[-1]))."""
        _, _, _, th, _, w = self._state(np.atleast_1d(np.asarray(ts, dtype=float)))
        return th, w

    def controls(self, t):
        """(v, ω) feed-forward commands at time(s) t (0 outside [t[0], t[-1]))."""
        scalar, _, _, _, v, w = self._state(t)
        return (float(v[0]), float(w[0])) if scalar else (v, w)


# ---------------------------------------------------------------------------- input handling
def _gp_arrays(gp, positions, velocities):
    if positions is None and velocities is None and not isinstance(gp, (np.ndarray, list, tuple)):
        times = getattr(gp, "times", None)
        if times is None:
            times = getattr(gp, "t", None)
        pos = getattr(gp, "positions", None)
        vel = getattr(gp, "velocities", None)
        if (pos is None or vel is None) and getattr(gp, "states", None) is not None:
            S = np.asarray(gp.states, dtype=float)
            if S.ndim != 2 or S.shape[1] != 4:
                raise InvalidProblemError(f"trajectory states must be (K, 4) [x, y, vx, vy] for a ground robot, "
                                          f"got {S.shape}")
            pos, vel = S[:, :2], S[:, 2:]
        if times is None or pos is None or vel is None:
            raise InvalidProblemError("pass a trajectory with .times, .positions and .velocities (or .states), "
                                      "or plain arrays times, positions, velocities")
        return times, pos, vel
    if positions is None or velocities is None:
        raise InvalidProblemError("with plain arrays, pass times, positions and velocities")
    return gp, positions, velocities


def _validate(times, positions, velocities, theta0):
    t = np.asarray(times, dtype=float)
    P = np.asarray(positions, dtype=float)
    V = np.asarray(velocities, dtype=float)
    if t.ndim != 1 or t.shape[0] < 2:
        raise InvalidProblemError(f"times must be a 1-D array of at least 2 nodes, got shape {t.shape}")
    K = t.shape[0]
    if P.shape != (K, 2):
        raise InvalidProblemError(f"positions must have shape ({K}, 2) to match times (ground robots are 2-D), "
                                  f"got {P.shape}")
    if V.shape != (K, 2):
        raise InvalidProblemError(f"velocities must have shape ({K}, 2) to match times, got {V.shape}")
    for name, a in (("times", t), ("positions", P), ("velocities", V)):
        if not np.isfinite(a).all():
            raise NonFiniteInputError(f"{name} must be finite (found NaN or inf)")
    if not (np.diff(t) > 0).all():
        raise InvalidProblemError("times must be strictly increasing")
    try:
        th0 = float(theta0)
    except (TypeError, ValueError):
        raise NonFiniteInputError(f"theta0 must be a number [rad], got {theta0!r}") from None
    if not np.isfinite(th0):
        raise NonFiniteInputError(f"theta0 must be finite, got {theta0!r}")
    return t, P, V, th0


def _hermite(P, V, k, hk, s2):
    """Cubic Hermite positions and velocities on intervals ``k`` (lengths ``hk``) at fractions ``s2`` ((M, 1) each)."""
    h00, h10 = 2 * s2**3 - 3 * s2**2 + 1, s2**3 - 2 * s2**2 + s2
    h01, h11 = -2 * s2**3 + 3 * s2**2, s2**3 - s2**2
    Pn = h00 * P[k] + h10 * hk * V[k] + h01 * P[k + 1] + h11 * hk * V[k + 1]
    d00, d10 = (6 * s2**2 - 6 * s2) / hk, 3 * s2**2 - 4 * s2 + 1
    d01, d11 = (-6 * s2**2 + 6 * s2) / hk, 3 * s2**2 - 2 * s2
    return Pn, d00 * P[k] + d10 * V[k] + d01 * P[k + 1] + d11 * V[k + 1]

def _resample(t, P, V, max_step):
    """Split intervals longer than max_step; positions/velocities from the cubic Hermite through (p, v).

    For GPMP2's constant-velocity prior the GP posterior mean between two support
    states is exactly this cubic Hermite, so the new nodes lie on the GP trajectory.
    """
    h = np.diff(t)
    n_sub = np.maximum(1, np.ceil(h / max_step - 1e-9).astype(int))
    if (n_sub == 1).all():
        return t, P, V
    k = np.repeat(np.arange(len(h)), n_sub)
    s = np.concatenate([np.arange(n) / n for n in n_sub])  # fraction within the interval
    hk = h[k][:, None]
    s2 = s[:, None]
    Pn, Vn = _hermite(P, V, k, hk, s2)
    tn = t[k] + s * h[k]
    return np.append(tn, t[-1]), np.vstack([Pn, P[-1:]]), np.vstack([Vn, V[-1:]])


def _gp_at(t, P, V, tn):
    """GP positions and velocities at times ``tn`` (within [t[0], t[-1]]) from the cubic Hermite through (p, v)."""
    k = np.clip(np.searchsorted(t, tn, side="right") - 1, 0, len(t) - 2)
    hk = (t[k + 1] - t[k])[:, None]
    s2 = ((tn - t[k]) / hk[:, 0])[:, None]
    Pn, Vn = _hermite(P, V, k, hk, s2)
    return Pn, Vn


def _control_grid(t, P, V, max_step, period):
    """Nodes ``t_0 + m·period`` every ``n = ⌊max_step/period⌋`` periods, then ``t[-1]``; GP states there.

    A node that would leave a last interval shorter than one period is moved one period earlier (so every
    interval is at least one period, and at most ``n`` periods except possibly the last, < 2 periods when
    n = 1).  Node times are computed as ``t_0 + (integer)·period``, the way a tracker's ticks are.
    """
    n = max(1, int(np.floor(max_step / period + 1e-9)))
    T = float(t[-1] - t[0])
    m_end = T / period
    ms = np.arange(0, int(np.floor(m_end - 1e-9)) + 1, n)  # grid multiples strictly before the end
    if len(ms) > 1 and m_end - ms[-1] < 1.0 - 1e-9:
        ms[-1] -= 1  # keep the last interval ≥ one period
        if ms[-1] <= ms[-2]:
            ms = ms[:-1]
    tn = t[0] + ms * period
    Pn, Vn = _gp_at(t, P, V, tn)
    return np.append(tn, t[-1]), np.vstack([Pn, P[-1:]]), np.vstack([Vn, V[-1:]])


def _initial_heading_guess(P, V, th0):
    speed = np.hypot(V[:, 0], V[:, 1])
    d = np.diff(P, axis=0)
    raw = np.empty(len(P))
    raw[0] = th0
    last = th0
    for k in range(1, len(P)):
        if speed[k] > 1e-6:
            last = np.arctan2(V[k, 1], V[k, 0])
        elif np.hypot(*d[k - 1]) > 1e-9:
            last = np.arctan2(d[k - 1, 1], d[k - 1, 0])
        raw[k] = last
    return np.unwrap(raw)


def _sdf_interpolant(ca, sdf: SignedDistanceField, P: np.ndarray, pad: float):
    res = sdf.resolution
    lo = P.min(axis=0) - pad
    hi = P.max(axis=0) + pad
    i0 = np.floor((lo - sdf.origin) / res).astype(int) - 2
    i1 = np.ceil((hi - sdf.origin) / res).astype(int) + 2
    xs = sdf.origin[0] + res * np.arange(i0[0], i1[0] + 1)
    ys = sdf.origin[1] + res * np.arange(i0[1], i1[1] + 1)
    XX, YY = np.meshgrid(xs, ys)  # (ny, nx): x varies fastest in C order, as casadi expects for [xs, ys]
    vals = sdf.distance(np.column_stack([XX.ravel(), YY.ravel()]))
    return ca.interpolant("sdf", "bspline", [xs, ys], vals), (xs[0], ys[0], xs[-1], ys[-1])


# ---------------------------------------------------------------------------- main entry
def refine(gp, positions=None, velocities=None, *, theta0: float, params: RefineParams | None = None,
           sdf: SignedDistanceField | None = None, **overrides) -> RefinedTrajectory:
    """Refine a GP trajectory into a unicycle trajectory (see the module docstring).

    ``gp``: an object with ``.times``, ``.positions`` (K, 2), ``.velocities`` (K, 2)
    (or ``.states`` (K, 4) [x, y, vx, vy]), or the times array with ``positions``
    and ``velocities`` given as arrays.  ``theta0`` [rad]: the robot's actual
    heading at ``t[0]`` (its position is taken as the GP's first position).
    ``params``: :class:`RefineParams`; keyword ``overrides`` replace fields of it.
    ``sdf``: the map's :class:`~maps.SignedDistanceField` (None = no clearance constraint).
    """
    t, P, V, th0 = _validate(*_gp_arrays(gp, positions, velocities), theta0)
    prm = params if params is not None else RefineParams()
    if not isinstance(prm, RefineParams):
        raise InvalidParameterError(f"params must be a RefineParams, got {type(prm).__name__}")
    if overrides:
        try:
            prm = replace(prm, **overrides)
        except TypeError as e:
            raise InvalidParameterError(f"unknown refine parameter: {e}") from None
    if sdf is not None and not isinstance(sdf, SignedDistanceField):
        raise InvalidParameterError(f"sdf must be a maps.SignedDistanceField or None, got {type(sdf).__name__}")

    import casadi as ca

    if prm.control_period_s is not None:
        t, P, V = _control_grid(t, P, V, prm.max_step_s, prm.control_period_s)
    elif prm.max_step_s is not None:
        t, P, V = _resample(t, P, V, prm.max_step_s)

    t_start = time.perf_counter()
    K = t.shape[0]
    N = K - 1
    h = np.diff(t)
    T = float(t[-1] - t[0])

    # --- dynamics: RK4 with substeps, mapped over intervals
    xs, us, hs = ca.SX.sym("x", 3), ca.SX.sym("u", 2), ca.SX.sym("h")

    def f(x, u):
        return ca.vertcat(u[0] * ca.cos(x[2]), u[0] * ca.sin(x[2]), u[1])

    def rk4(x, u, hh, m):
        dt = hh / m
        for _ in range(m):
            k1 = f(x, u)
            k2 = f(x + dt / 2 * k1, u)
            k3 = f(x + dt / 2 * k2, u)
            k4 = f(x + dt * k3, u)
            x = x + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
        return x

    F = ca.Function("F", [xs, us, hs], [rk4(xs, us, hs, prm.rk4_substeps)]).map(N)
    Fh = ca.Function("Fh", [xs, us, hs], [rk4(xs, us, hs / 2, prm.rk4_substeps)]).map(N)

    w = ca.MX.sym("w", 3 * K + 2 * N)
    X = ca.reshape(w[: 3 * K], 3, K)
    U = ca.reshape(w[3 * K:], 2, N)
    H = ca.DM(h).T
    Pb = ca.DM(P.T)
    Vb = ca.DM(V.T)

    g, lbg, ubg = [], [], []
    # dynamics (equalities)
    g.append(ca.vec(X[:, 1:] - F(X[:, :-1], U, H)))
    lbg.append(np.zeros(3 * N))
    ubg.append(np.zeros(3 * N))
    # tube
    dev = X[:2, 1:] - Pb[:, 1:]
    g.append(ca.sum1(dev ** 2).T)
    lbg.append(np.full(N, -np.inf))
    ubg.append(np.full(N, prm.tube_radius ** 2))
    # clearance at nodes 1..K-1 and half-step points
    if sdf is not None:
        pad = prm.tube_radius + prm.v_max * float(h.max()) + 3 * sdf.resolution
        interp, _ = _sdf_interpolant(ca, sdf, P, pad)
        Xh = Fh(X[:, :-1], U, H)
        pts = ca.horzcat(X[:2, 1:], Xh[:2, :])
        g.append(interp.map(2 * N)(pts).T)
        lbg.append(np.full(2 * N, prm.robot_radius + prm.clearance_margin))
        ubg.append(np.full(2 * N, np.inf))
    # acceleration limits on consecutive controls
    if N >= 2 and (prm.a_max is not None or prm.alpha_max is not None):
        hm = ca.DM(0.5 * (h[:-1] + h[1:])).T
        for row, lim in ((0, prm.a_max), (1, prm.alpha_max)):
            if lim is not None:
                g.append(((U[row, 1:] - U[row, :-1]) / hm).T)
                lbg.append(np.full(N - 1, -lim))
                ubg.append(np.full(N - 1, lim))

    # objective
    wt = H / T
    th_mid = X[2, :-1] + 0.5 * U[1, :] * H
    vel = ca.vertcat(U[0, :] * ca.cos(th_mid), U[0, :] * ca.sin(th_mid))
    J = prm.w_position * ca.sum2(wt * ca.sum1(dev ** 2))
    J += prm.w_velocity * ca.sum2(wt * ca.sum1((vel - Vb[:, :-1]) ** 2))
    J += prm.w_effort * ca.sum2(wt * ca.sum1(U ** 2))
    if N >= 2:
        hm = ca.DM(0.5 * (h[:-1] + h[1:])).T
        J += prm.w_smooth * ca.sum2((hm / T) * ca.sum1((U[:, 1:] - U[:, :-1]) ** 2) / hm ** 2)
    J += prm.w_goal * ca.sumsqr(X[:2, -1] - Pb[:, -1])

    # bounds and initial guess
    lbx = np.full(3 * K + 2 * N, -np.inf)
    ubx = np.full(3 * K + 2 * N, np.inf)
    x0_state = np.array([P[0, 0], P[0, 1], th0])
    lbx[:3] = ubx[:3] = x0_state
    v_lo = -prm.v_max if prm.allow_reverse else 0.0
    lbx[3 * K::2], ubx[3 * K::2] = v_lo, prm.v_max
    lbx[3 * K + 1::2], ubx[3 * K + 1::2] = -prm.omega_max, prm.omega_max
    th_guess = _initial_heading_guess(P, V, th0)
    Xg = np.vstack([P.T, th_guess])
    Xg[:, 0] = x0_state
    speed = np.hypot(V[:, 0], V[:, 1])[:-1]
    v_g = np.clip(speed * np.cos(th_guess[:-1] - np.arctan2(V[:-1, 1], V[:-1, 0])), v_lo, prm.v_max)
    w_g = np.clip(np.diff(th_guess) / h, -prm.omega_max, prm.omega_max)
    w0 = np.concatenate([Xg.T.ravel(), np.column_stack([v_g, w_g]).ravel()])

    nlp = {"x": w, "f": J, "g": ca.vertcat(*g)}
    opts = {"print_time": False, "error_on_fail": False,
            "ipopt": {"print_level": 0, "sb": "yes", "max_iter": int(prm.max_iter), "tol": prm.tol,
                      "constr_viol_tol": 1e-8, "max_cpu_time": prm.max_time_s}}
    message = ""
    try:
        solver = ca.nlpsol("refine", "ipopt", nlp, opts)
        sol = solver(x0=w0, lbx=lbx, ubx=ubx, lbg=np.concatenate(lbg), ubg=np.concatenate(ubg))
        stats = solver.stats()
        wv = np.asarray(sol["x"]).ravel()
        cost = float(sol["f"])
        ok = bool(stats.get("success", False))
        rs = str(stats.get("return_status", ""))
        iters = int(stats.get("iter_count", 0))
        message = rs
    except RuntimeError as e:  # a CasADi evaluation error is a solver failure, not bad input
        wv, cost, ok, rs, iters, message = w0, float("nan"), False, "error", 0, f"CasADi/IPOPT error: {e}"
    if not np.isfinite(wv).all():
        wv, ok, message = w0, False, message + "; non-finite iterate, returning the initial guess"
    Xs = wv[: 3 * K].reshape(K, 3).T
    Us = wv[3 * K:].reshape(N, 2).T

    # --- post-solve checks with the exact arc and the bilinear SDF
    xn, yn, thn = _arc(Xs[0, :-1], Xs[1, :-1], Xs[2, :-1], Us[0], Us[1], h)
    dyn_err = float(np.max(np.hypot(xn - Xs[0, 1:], yn - Xs[1, 1:]))) if N else 0.0
    tube = float(np.max(np.hypot(Xs[0] - P[:, 0], Xs[1] - P[:, 1])))
    min_clear = float("inf")
    if sdf is not None:
        s = np.linspace(0.0, 1.0, prm.dense_checks + 1)[None, :]
        xd, yd, _ = _arc(Xs[0, :-1, None], Xs[1, :-1, None], Xs[2, :-1, None], Us[0, :, None], Us[1, :, None],
                         h[:, None] * s)
        pts = np.column_stack([np.append(xd.ravel(), Xs[0, -1]), np.append(yd.ravel(), Xs[1, -1])])
        min_clear = float(np.min(sdf.distance(pts))) - prm.robot_radius
    if ok and min_clear < 0:
        status, ok = IN_COLLISION, False
        message += f"; dense check: body penetrates an obstacle by {-min_clear:.3f} m"
    elif ok:
        status = SUCCEEDED
    elif "CpuTime" in rs or "Time" in rs:
        status = TIMED_OUT
    else:
        status = NOT_CONVERGED
    return RefinedTrajectory(
        t=t, x=Xs[0], y=Xs[1], theta=wrap_angle(Xs[2]), v=np.append(Us[0], 0.0), omega=np.append(Us[1], 0.0),
        success=ok, status=status, message=message, iterations=iters,
        solve_time_s=time.perf_counter() - t_start, cost=cost, min_clearance_m=min_clear,
        max_tube_deviation_m=tube, max_dynamics_error_m=dyn_err, gp_positions=P)
