"""Sliding-mode formation controllers (SPEC §3), vectorised over agents (and axes).

Every law uses the smoothing function ``sat(s) = s / (|s| + β)`` in place of
``sign(s)`` and the reaching law ``ṡ = -η sat(s) - k s`` (``k = 0`` is the
thesis' pure constant-rate law; ``k > 0`` adds the usual proportional
"exponential reaching" term).

Quadrotor (per horizontal axis, local errors ``e_p, e_v, e_θ`` of SPEC §2,
``ff = Σ_j a_ij θ̇_j + b_i θ̇_VL``):

* :func:`quad_smc` (3.1, consistent form): ``s = λ0 e_p + λ1 e_v + g e_θ``,
  ``u = [(-η sat(s) - k s - λ1 g e_θ - λ0 e_v)/g + ff] / (γ c_B) - c_A θ / c_B``.
* :func:`quad_tsmc` (3.3, sign fixed): ``s = c1 e_p + c2 e_v + e_θ + c3 σ(e_p)``
  with the fast-terminal term ``σ(e) = sig(e)^{q/p}``,
  ``u = [-η sat(s) - k s - c1 e_v - c2 g e_θ - c3 σ'(e_p) e_v + ff] / (γ c_B) - c_A θ / c_B``.
  **Regularisation**: the terminal term is ``σ(e) = e (e² + ε²)^{(r-1)/2}``
  (r = q/p), a smooth (C^∞) odd function equal to sig(e)^r to within 0.15 %
  for |e| ≥ 10 ε, whose slope ``σ'(e) = (e² + ε²)^{(r-3)/2} (r e² + ε²)`` is
  largest, ε^{r-1}, at e = 0 (no singularity, and no kink that would kick u
  when e_p crosses zero); σ' is the exact derivative of that surface, so the
  reaching law holds everywhere and u is finite and bounded for every input.

  Both use ``ė_v = g e_θ``: the neighbours' accelerations are taken as
  ``g θ_j``.  A 2WMR neighbour has no θ; its θ-equivalent (horizontal
  acceleration / g) and θ̇ terms are **dropped** (a kinematic unicycle's
  acceleration is an impulse train at every velocity step), so a 2WMR
  neighbour's acceleration acts as a bounded matched disturbance.

2WMR:

* :func:`ground_smc` (3.2, corrected): hand point ``h``, ``s = e_h``,
  ``u = (Σ_j a_ij ḣ_j + b_i ṗ_VL - η sat(s) - k s) / γ``, mapped to (v, ω) by (2.2).
* :func:`ground_tsmc` (3.4): tracks a desired point ``p_d`` with velocity
  ``v_d`` and acceleration ``a_d`` (a trajectory, or the neighbours' consensus
  point ``p_i - e_i/γ_i``).  Angular surface ``s_α = μ θ_e + w (1 - μ + λ) α_p``:

  - ``θ_e = wrap(θ_d - θ)``, ``θ_d`` the heading of ``v_d``, ``ω_d = (v_d × a_d)/|v_d|²``;
    ``μ = |v_d|² / (|v_d|² + v_0²)`` fades the heading requirement out when the
    reference stops (a goal point has no heading: then θ_d is the bearing
    itself, which is what the ``(1 - μ)`` share of the bearing term means);
  - ``α_p = wrap(atan2(c - p) - θ)`` the bearing to the carrot, taken on the
    branch within π of θ_e while μ > 1/2 (with the target behind the robot and
    moving away, θ_e ≈ +π and α_p ≈ -π would otherwise cancel in s_α and
    freeze the robot);
    the carrot ``c = p_d + τ v_d`` (a lookahead of τ seconds keeps the bearing well
    defined on a moving reference; the bearing term is what corrects lateral
    error on rectilinear references, where ω_d = 0);
  - ``w = d² / (d² + r_g²)`` (d = distance to the carrot) switches the bearing
    term off smoothly inside the goal radius r_g, so the robot stops at a goal
    point instead of circling it.

  ``ω = (μ ω_d + w (1 - μ + λ) ω_b + η sat(s_α) + k_α s_α) / (1 + λ)`` gives
  ``ṡ_α = -η sat(s_α) - k_α s_α`` (μ, w slowly varying), ω_b the bearing rate.
  Linear speed: ``v = |v_d| cos θ_e + k1 x_e + k2 sig(x_e)^{q/p}`` on the
  along-track error x_e (robot frame) to ``p_d``; clamped at 0 unless
  ``allow_reverse``.  The thesis' ``z = y_e - x_e`` surface (3.47–3.51) does
  not define a stable law (SPEC §3.4) and is not used.

  **Heading-aware reference** (``heading_d = e^{iθ_d}`` and ``omega_d`` given,
  e.g. a refined unicycle trajectory, :class:`controllers.reference.HeadingReference`):
  SPEC §3.4's ``θ_d, ω_d`` are taken as given instead of from ``v_d, a_d``, and
  the heading requirement holds at every speed (μ = 1: a turn on the spot,
  ``v_d = 0, ω_d ≠ 0``, is a reference to follow, and the reference's final pose
  includes its heading).  ``s_α = θ_e + w λ α_p`` (α_p on the branch within π of
  θ_e), and with ``ṡ_α = ω_d + w λ ω_b − (1 + w λ) ω`` the exact reaching law is
  ``ω = (ω_d + w λ ω_b + η sat(s_α) + k_α s_α) / (1 + w λ)``: on the reference
  point (w → 0) the robot turns at ω_d, away from it the bearing term steers as
  before.  ``v`` is the same law, with ``|v_d| cos θ_e`` read as the reference
  velocity along the robot's heading.  Without ``heading_d`` the law above runs
  unchanged (bit for bit).

Parameter dataclasses carry the thesis defaults (η = 0.1, β = 0.001, c = 1).
"""
from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, fields

import numpy as np

from maps.params import field_path, known_names, params_from_mapping
from maps.validate import check_fields

from .errors import ControllerValueError
from .models import QuadrotorModel

__all__ = [
    "sat", "sig", "QuadSMCParams", "QuadTSMCParams", "GroundSMCParams", "GroundTSMCParams", "ControllerConfig",
    "make_controller", "quad_smc", "quad_tsmc", "ground_smc", "ground_tsmc", "ground_smc_complex",
    "ground_tsmc_complex", "CONTROLLER_KINDS",
]

CONTROLLER_KINDS = ("smc", "tsmc")
_TWO_PI = 2.0 * np.pi


def sat(s, beta: float):
    """Smoothing function ``s / (|s| + β)`` (SPEC §3; (1.3) with the absolute value)."""
    return s / (np.abs(s) + beta)


def sig(x, r: float):
    """``|x|^r sign(x)``."""
    return np.sign(x) * np.abs(x) ** r


def _check(obj, positive=(), nonneg=()):
    check_fields(obj, positive=positive, nonneg=nonneg, accept="float-raw", error=ControllerValueError)


def _check_ratio(obj):
    q, p = getattr(obj, "q"), getattr(obj, "p")
    if int(q) != q or int(p) != p or q <= 0 or p <= 0 or q % 2 == 0 or p % 2 == 0 or not q < p:
        raise ControllerValueError(f"{type(obj).__name__}: q and p must be odd positive integers with q < p "
                                   f"(0 < q/p < 1, e.g. 5/7), got q={q!r}, p={p!r}")
    object.__setattr__(obj, "q", int(q))
    object.__setattr__(obj, "p", int(p))


# ---------------------------------------------------------------- parameters
@dataclass(frozen=True, kw_only=True)
class QuadSMCParams:
    """Classical SMC for the quadrotor (SPEC §3.1)."""

    eta: float = 0.1
    """[m/s³] reaching gain η (thesis 0.1); ṡ = -η sat(s). Larger: faster reaching, larger tilt and chattering."""
    beta: float = 0.001
    """[m/s²] boundary-layer width β of sat(s) (thesis 0.001); larger for slower update rates, less chattering."""
    lambda0: float = 1.0
    """[1/s²] surface weight on the position error (thesis c1 = 1); with lambda1 sets the sliding dynamics."""
    lambda1: float = 1.0
    """[1/s] surface weight on the velocity error (thesis c2 = 1); e_p'' + λ1 e_p' + λ0 e_p = 0 on s = 0."""
    k: float = 0.0
    """[1/s] proportional reaching gain (0 = thesis' constant-rate law); shortens reaching from large errors."""

    def __post_init__(self):
        _check(self, positive=("eta", "beta", "lambda0", "lambda1"), nonneg=("k",))


@dataclass(frozen=True, kw_only=True)
class QuadTSMCParams:
    """Fast terminal SMC for the quadrotor (SPEC §3.3)."""

    eta: float = 0.1
    """[1/s] reaching gain η (thesis 0.1); s is in rad (attitude-error units)."""
    beta: float = 0.001
    """[rad] boundary-layer width β of sat(s) (thesis δ = 0.001)."""
    c1: float = 1.0
    """[rad/m] surface weight on the position error (thesis 1)."""
    c2: float = 1.0
    """[rad·s/m] surface weight on the velocity error (thesis 1)."""
    c3: float = 1.0
    """[rad/m^(q/p)] weight of the terminal term sig(e_p)^(q/p) (thesis 1); larger: faster final convergence."""
    q: int = 5
    """[1] odd numerator of the terminal exponent q/p (0 < q/p < 1)."""
    p: int = 7
    """[1] odd denominator of the terminal exponent q/p."""
    eps: float = 1e-3
    """[m] regularisation ε of the terminal term e (e² + ε²)^((q/p-1)/2): bounds its slope by ε^(q/p-1) (7.2 here)."""
    k: float = 0.0
    """[1/s] proportional reaching gain (0 = thesis)."""

    def __post_init__(self):
        _check(self, positive=("eta", "beta", "c1", "c2", "eps"), nonneg=("c3", "k"))
        _check_ratio(self)


@dataclass(frozen=True, kw_only=True)
class GroundSMCParams:
    """Classical SMC on the 2WMR hand point (SPEC §3.2)."""

    eta: float = 0.1
    """[m/s] reaching gain η (thesis 0.1): the hand point closes the local error at up to η/γ per axis."""
    beta: float = 0.001
    """[m] boundary-layer width β of sat(s) (thesis 0.001)."""
    L: float = 0.1
    """[m] hand-point distance ahead of the wheel axle (SPEC default 0.1); smaller: larger ω for lateral motion."""
    k: float = 0.0
    """[1/s] proportional reaching gain (0 = thesis)."""

    def __post_init__(self):
        _check(self, positive=("eta", "beta", "L"), nonneg=("k",))


@dataclass(frozen=True, kw_only=True)
class GroundTSMCParams:
    """TSMC for the 2WMR with the bearing term (SPEC §3.4)."""

    eta: float = 0.1
    """[rad/s] reaching gain η of the angular surface (thesis 0.1)."""
    beta: float = 0.001
    """[rad] boundary-layer width β of sat(s_α) (thesis 0.001)."""
    lam: float = 1.0
    """[1] weight λ of the bearing term λ α_p (corrects lateral error on straight references); 0.5–3."""
    k_alpha: float = 1.0
    """[1/s] proportional reaching gain on s_α (0 = thesis' pure η law, which turns at only ~η/(1+λ) rad/s)."""
    k1: float = 0.5
    """[1/s] linear along-track gain on x_e."""
    k2: float = 0.2
    """[m^(1-q/p)/s] fast-terminal along-track gain on sig(x_e)^(q/p) (finite-time final approach)."""
    q: int = 5
    """[1] odd numerator of q/p."""
    p: int = 7
    """[1] odd denominator of q/p."""
    lookahead: float = 2.0
    """[s] carrot lookahead τ along the reference velocity; larger: smoother, slower lateral convergence."""
    goal_radius: float = 0.05
    """[m] radius r_g inside which the bearing term fades out (stop at a goal point without circling)."""
    v0: float = 0.01
    """[m/s] reference speed scale below which the heading requirement θ_d fades out (goal point)."""
    allow_reverse: bool = False
    """Allow v < 0 (the along-track law backs up when the point is behind); off: v ≥ 0."""

    def __post_init__(self):
        _check(self, positive=("eta", "beta", "goal_radius", "v0"), nonneg=("lam", "k_alpha", "k1", "k2", "lookahead"))
        _check_ratio(self)
        object.__setattr__(self, "allow_reverse", bool(self.allow_reverse))


@dataclass(frozen=True, kw_only=True)
class ControllerConfig:
    """A formation controller for a heterogeneous team: one law per agent kind."""

    kind: str
    """``smc`` or ``tsmc``."""
    quad: QuadSMCParams | QuadTSMCParams
    """Parameters of the quadrotor law."""
    ground: GroundSMCParams | GroundTSMCParams
    """Parameters of the 2WMR law."""

    def __post_init__(self):
        if self.kind not in CONTROLLER_KINDS:
            raise ControllerValueError(f"controller kind must be one of {', '.join(CONTROLLER_KINDS)}, got {self.kind!r}")
        want = (QuadSMCParams, GroundSMCParams) if self.kind == "smc" else (QuadTSMCParams, GroundTSMCParams)
        if not isinstance(self.quad, want[0]) or not isinstance(self.ground, want[1]):
            raise ControllerValueError(f"{self.kind} needs {want[0].__name__} and {want[1].__name__} parameters")

    def to_dict(self) -> dict:
        return {"kind": self.kind,
                "quad": {f.name: getattr(self.quad, f.name) for f in fields(self.quad)},
                "ground": {f.name: getattr(self.ground, f.name) for f in fields(self.ground)}}


def make_controller(kind: str = "tsmc", overrides: Mapping | None = None, *, where: str = "") -> ControllerConfig:
    """Default controller of ``kind`` with flat overrides.

    A plain name (``eta``) sets that field in every law that has it; a
    prefixed name (``quad_eta``, ``ground_k1``) only in that law.  Unknown
    names raise, listing the valid ones; each law's values go through
    :func:`maps.params.params_from_mapping` (``where`` names the section in errors).
    """
    if kind not in CONTROLLER_KINDS:
        raise ControllerValueError(f"controller kind must be one of {', '.join(CONTROLLER_KINDS)}, got {kind!r}")
    quad, ground = (QuadSMCParams(), GroundSMCParams()) if kind == "smc" else (QuadTSMCParams(), GroundTSMCParams())
    qn, gn = set(known_names(type(quad))), set(known_names(type(ground)))
    qkw, gkw = {}, {}
    if overrides is not None and not isinstance(overrides, Mapping):
        raise ControllerValueError(f"{where + ': ' if where else ''}expected a mapping name -> value, "
                                   f"got {type(overrides).__name__}")
    for name, val in (overrides or {}).items():
        if not isinstance(name, str):
            name = repr(name)
        if name.startswith("quad_") and name[5:] in qn:
            qkw[name[5:]] = val
        elif name.startswith("ground_") and name[7:] in gn:
            gkw[name[7:]] = val
        elif name in qn or name in gn:
            if name in qn:
                qkw[name] = val
            if name in gn:
                gkw[name] = val
        else:
            valid = sorted(qn | gn | {f"quad_{x}" for x in qn} | {f"ground_{x}" for x in gn})
            at = f"{field_path(where, name)}: " if where else ""
            raise ControllerValueError(f"{at}unknown {kind} controller parameter {name!r}; valid: {', '.join(valid)}")
    kw = dict(where=where, error=ControllerValueError, noun="controller parameter")
    return ControllerConfig(kind=kind, quad=params_from_mapping(type(quad), qkw, base=quad, **kw),
                            ground=params_from_mapping(type(ground), gkw, base=ground, **kw))


# ---------------------------------------------------------------- quadrotor
# The laws below are written to minimise the number of numpy calls: a step of a
# six-agent team is a few dozen tiny-array operations, so call overhead, not
# arithmetic, is the cost.  Scalar parameters are cached on the (frozen)
# parameter object as 0-d arrays (a 0-d array operand is ~40 % cheaper than a
# Python float), and 2WMR vectors are complex numbers x + i y (rotation into
# the robot frame = one multiplication by conj(e^{iθ}), bearing = one arctan2).

def _f(*xs):
    return tuple(np.array(float(x)) for x in xs)


def _cached(prm, key, build):
    c = prm.__dict__.get("_consts")
    if c is None or c[0] is not key:
        c = (key, build())
        object.__setattr__(prm, "_consts", c)
    return c[1]


def _inv_gain(gamma, c_B):
    return 1.0 / (np.asarray(gamma, dtype=float).reshape(-1, 1) * c_B)


def quad_smc(ep, ev, eth, theta, gamma, ff, prm: QuadSMCParams, model: QuadrotorModel, *, inv_gain=None):
    """Classical SMC, all quadrotors and both axes at once.

    ``ep, ev, eth, theta, ff``: (m, 2) local errors, own attitude and
    ``Σ a_ij θ̇_j + b θ̇_VL``; ``gamma``: (m,) (or pass ``inv_gain`` =
    1/(γ c_B) as (m, 1)).  Returns (u, s), both (m, 2).
    """
    l0, l1, g, eta, beta, k, l1g, inv_g, cacb = _cached(prm, model, lambda: _f(
        prm.lambda0, prm.lambda1, model.g, prm.eta, prm.beta, prm.k, prm.lambda1 * model.g, 1.0 / model.g,
        model.c_A / model.c_B))
    if inv_gain is None:
        inv_gain = _inv_gain(gamma, model.c_B)
    ge = g * eth
    if prm.lambda0 == 1.0 and prm.lambda1 == 1.0:  # thesis gains: skip the unit multiplications
        s = ep + ev + ge
        reach = s * (eta / (np.abs(s) + beta) + k)
        u = (ff - (reach + ge + ev) * inv_g) * inv_gain - cacb * theta
        return u, s
    s = l0 * ep + l1 * ev + ge
    reach = s * (eta / (np.abs(s) + beta) + k)
    u = (ff - (reach + l1 * ge + l0 * ev) * inv_g) * inv_gain - cacb * theta
    return u, s


def quad_tsmc(ep, ev, eth, theta, gamma, ff, prm: QuadTSMCParams, model: QuadrotorModel, *, inv_gain=None):
    """Fast terminal SMC (sign-corrected, regularised), all quadrotors and both axes; returns (u, s)."""
    r = prm.q / prm.p
    c1, c2, c3, eta, beta, k, eps2, hrm1, rr, c2g, cacb, one = _cached(prm, model, lambda: _f(
        prm.c1, prm.c2, prm.c3, prm.eta, prm.beta, prm.k, prm.eps ** 2, 0.5 * (r - 1.0), r, prm.c2 * model.g,
        model.c_A / model.c_B, 1.0))
    if inv_gain is None:
        inv_gain = _inv_gain(gamma, model.c_B)
    ee = ep * ep
    a2 = ee + eps2
    pw = a2 ** hrm1  # (e² + ε²)^((r-1)/2)
    sigma = ep * pw  # smooth sig(e)^r
    dsigma = pw * (rr * ee + eps2) / a2  # its exact derivative, largest (ε^(r-1)) at e = 0
    if prm.c1 == 1.0 and prm.c2 == 1.0 and prm.c3 == 1.0:  # thesis gains: skip the unit multiplications
        s = ep + ev + eth + sigma
        reach = s * (eta / (np.abs(s) + beta) + k) if prm.k else s * (eta / (np.abs(s) + beta))  # x + 0.0 == x
        u = (ff - reach - (one + dsigma) * ev - c2g * eth) * inv_gain - cacb * theta
        return u, s
    s = c1 * ep + c2 * ev + eth + c3 * sigma
    reach = s * (eta / (np.abs(s) + beta) + k)
    u = (ff - reach - (c1 + c3 * dsigma) * ev - c2g * eth) * inv_gain - cacb * theta
    return u, s


# ---------------------------------------------------------------- 2WMR
def ground_smc_complex(ep, ff_vel, inv_gamma, heading, prm: GroundSMCParams):
    """Hand-point SMC on complex headings: ``ep, ff_vel`` real (k, 2), ``inv_gamma`` (k, 1), ``heading`` e^{iθ} (k,).

    Returns (v, ω, s) with s = ep (the hand-point local error).
    """
    eta, beta, k, inv_L = _cached(prm, None, lambda: _f(prm.eta, prm.beta, prm.k, 1.0 / prm.L))
    reach = ep * (eta / (np.abs(ep) + beta) + k)
    u = ((ff_vel - reach) * inv_gamma).view(complex)[:, 0]
    body = u * heading.conj()  # (v, L ω) in the robot frame
    return body.real, body.imag * inv_L, ep


def ground_smc(ep, ff_vel, gamma, poses, prm: GroundSMCParams):
    """Hand-point SMC for k robots: ``ep`` (k, 2) local hand errors, ``ff_vel`` (k, 2) = Σ a ḣ_j + b ṗ_VL.

    Returns (v, ω, s, u) with s = ep and u the hand-point velocity command (k, 2).
    """
    ep = np.asarray(ep, dtype=float)
    inv = 1.0 / np.asarray(gamma, dtype=float).reshape(-1, 1)
    reach = prm.eta * ep / (np.abs(ep) + prm.beta) + prm.k * ep
    u = (np.asarray(ff_vel, dtype=float) - reach) * inv
    v, w, _ = ground_smc_complex(ep, ff_vel, inv, np.exp(1j * poses[:, 2]), prm)
    return v, w, ep, u


def ground_tsmc_complex(pos, heading, v_now, p_d, v_d, a_d, prm: GroundTSMCParams, *, heading_d=None, omega_d=None):
    """TSMC for k robots, complex form: ``pos, heading (e^{iθ}), p_d, v_d, a_d`` complex (k,), ``v_now`` (k,).

    ``heading_d`` (complex e^{iθ_d}, (k,) or a scalar) and ``omega_d`` [rad/s] ((k,) or a scalar): the
    reference's own heading and turn rate (module docstring, "heading-aware reference"); both or neither.
    Returns (v, ω, s_α, x_e).
    """
    (tau, r2, v02, onel, inv1l, eta, beta, ka, k1, k2, rm1, zero, half, two_pi, inv_2pi, tiny) = _cached(
        prm, None, lambda: (np.array(complex(prm.lookahead)),) + _f(prm.goal_radius ** 2, prm.v0 ** 2, 1.0 + prm.lam, 1.0 / (1.0 + prm.lam),
                              prm.eta, prm.beta, prm.k_alpha, prm.k1, prm.k2, prm.q / prm.p - 1.0, 0.0, 0.5,
                              2 * np.pi, 0.5 / np.pi, 1e-300))
    if heading_d is not None or omega_d is not None:
        if heading_d is None or omega_d is None:
            raise ControllerValueError("give both heading_d (e^{iθ_d}) and omega_d [rad/s], or neither")
        return _ground_tsmc_heading(pos, heading, v_now, p_d, v_d, a_d, heading_d, omega_d, prm)
    hc = heading.conj()
    e_r = (p_d - pos) * hc  # desired point in the robot frame: x_e + i y_e
    vd_r = v_d * hc
    ad_r = a_d * hc
    q_r = e_r + tau * vd_r  # carrot (τ a complex 0-d array: no real -> complex cast per call, same values)
    rv_r = vd_r + tau * ad_r - v_now  # carrot velocity relative to the robot
    vre, vim = vd_r.real, vd_r.imag
    th_e = np.arctan2(vim, vre)  # θ_d - θ (wrapped); arbitrary (0 or ±π) for a reference at rest, where μ = 0
    spd2 = np.square(np.abs(vd_r))
    den = spd2 + v02
    mu = spd2 / den
    qre, qim = q_r.real, q_r.imag
    alpha = np.arctan2(qim, qre)  # bearing α_p; while the heading term dominates (μ > 1/2) take it on the branch
    alpha = alpha + two_pi * np.rint((th_e * np.heaviside(mu - half, zero) - alpha) * inv_2pi)  # within π of θ_e
    # (no cancelling at ±π); heaviside(μ - 1/2, 0) is the float (μ > 1/2): no bool -> float cast
    d2 = np.square(np.abs(q_r))
    d2r = d2 + r2
    mu_wd = (vd_r.conj() * ad_r).imag / den  # μ ω_d = (v_d × a_d) / (|v_d|² + v0²), rotation-invariant
    w_wb = (q_r.conj() * rv_r).imag / d2r  # w ω_b
    one_m = onel - mu
    s = mu * th_e + one_m * (d2 / d2r) * alpha
    reach = s * (eta / (np.abs(s) + beta) + ka) if prm.k_alpha else s * (eta / (np.abs(s) + beta))
    omega = (mu_wd + one_m * w_wb + reach) * inv1l
    xe = e_r.real
    v = vre + k1 * xe + k2 * xe * (np.abs(xe) + tiny) ** rm1  # |v_d| cos θ_e + k1 x_e + k2 sig(x_e)^{q/p}
    if not prm.allow_reverse:
        v = np.maximum(v, zero)
    return v, omega, s, xe


def _ground_tsmc_heading(pos, heading, v_now, p_d, v_d, a_d, heading_d, omega_d, prm: GroundTSMCParams):
    """The heading-aware branch of :func:`ground_tsmc_complex` (θ_d, ω_d given; μ = 1)."""
    tau, r2, lam, eta, beta, ka, k1, k2, rm1, zero, one, two_pi, inv_2pi, tiny = _cached_heading(prm)
    hc = heading.conj()
    e_r = (p_d - pos) * hc
    vd_r = v_d * hc
    q_r = e_r + tau * vd_r  # carrot c = p_d + τ v_d in the robot frame
    rv_r = vd_r + tau * (a_d * hc) - v_now  # carrot velocity relative to the robot
    hd_r = heading_d * hc
    th_e = np.arctan2(hd_r.imag, hd_r.real)  # θ_e = wrap(θ_d - θ)
    alpha = np.arctan2(q_r.imag, q_r.real)
    alpha = alpha + two_pi * np.rint((th_e - alpha) * inv_2pi)  # bearing on the branch within π of θ_e
    d2 = np.square(np.abs(q_r))
    d2r = d2 + r2
    lw = lam * (d2 / d2r)  # w λ
    w_wb = (q_r.conj() * rv_r).imag / d2r  # w ω_b
    s = th_e + lw * alpha
    reach = s * (eta / (np.abs(s) + beta) + ka)
    omega = (omega_d + lam * w_wb + reach) / (one + lw)
    xe = e_r.real
    v = vd_r.real + k1 * xe + k2 * xe * (np.abs(xe) + tiny) ** rm1
    if not prm.allow_reverse:
        v = np.maximum(v, zero)
    return v, omega, s, xe


def _cached_heading(prm: GroundTSMCParams):
    c = prm.__dict__.get("_consts_heading")
    if c is None:
        c = (np.array(complex(prm.lookahead)),) + _f(prm.goal_radius ** 2, prm.lam, prm.eta, prm.beta, prm.k_alpha,
                                                     prm.k1, prm.k2, prm.q / prm.p - 1.0, 0.0, 1.0, 2 * np.pi,
                                                     0.5 / np.pi, 1e-300)
        object.__setattr__(prm, "_consts_heading", c)
    return c


def ground_tsmc(poses, v_now, p_d, v_d, a_d, prm: GroundTSMCParams, *, theta_d=None, omega_d=None):
    """TSMC for k robots tracking desired points.

    ``poses`` (k, 3); ``v_now`` (k,) current forward speeds; ``p_d, v_d, a_d``
    (k, 2) desired position, velocity, acceleration; optional ``theta_d`` [rad]
    and ``omega_d`` [rad/s] ((k,) or scalars): the reference's own heading and
    turn rate (heading-aware law, module docstring).  Returns
    (v, ω, s_α, x_e, y_e), each (k,).
    """
    poses = np.asarray(poses, dtype=float)
    c = lambda a: np.asarray(a, dtype=float)[:, 0] + 1j * np.asarray(a, dtype=float)[:, 1]  # noqa: E731
    pos = poses[:, 0] + 1j * poses[:, 1]
    h = np.exp(1j * poses[:, 2])
    hk = {}
    if theta_d is not None or omega_d is not None:
        if theta_d is None or omega_d is None:
            raise ControllerValueError("give both theta_d [rad] and omega_d [rad/s], or neither")
        hk = {"heading_d": np.exp(1j * np.asarray(theta_d, dtype=float)), "omega_d": np.asarray(omega_d, dtype=float)}
    v, w, s, xe = ground_tsmc_complex(pos, h, np.asarray(v_now, dtype=float), c(p_d), c(v_d), c(a_d), prm, **hk)
    ye = ((c(p_d) - pos) * h.conj()).imag
    return v, w, s, xe, ye
