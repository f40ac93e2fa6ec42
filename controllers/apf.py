"""Artificial potential fields: the classic APF and the thesis' novel APF (SPEC §4).

Two formulations share one factor pipeline:

* :class:`LidarApf` — angle-based (4.11–4.18): every one of the 360 LiDAR
  beams is its own obstacle, re-evaluated on every new scan.  Vectorised over
  beams *and* robots (``(N, 360)`` arrays, no Python loop over either).
* :class:`ObstacleApf` — obstacle-based (4.3–4.10): one term per known
  primitive of a :class:`maps.World` (circles, and polygons/walls through
  their exact nearest point) plus one term per *other* agent (a circle of its
  body radius), evaluated on every control step by default.

Both implement the avoidance protocol the simulator calls::

    scan_period: float      # [s] period of new scans (0.2 for 5 Hz); 0 -> every call
    needs_scan: bool        # True for the LiDAR variant
    reset(n)                # forget all per-term state, prepare for n robots
    __call__(t, poses (N,3), v (N,), goals (N,2), ranges (N,360) | None) -> (dv (N,), dw (N,))

and the returned ``(dv, dw)`` are *added* to the TSMC law; the plant
saturates the sum.

Repulsion form (SPEC §4.1 leaves the choice to us)
--------------------------------------------------
We use the **potential form as the force magnitude**, exactly as the thesis
builds its vector (4.3)/(4.12)::

    U_j = ω_R (1/d_j − 1/P_r)²      if d_j ≤ P_r, else 0,

directed from the obstacle point to the robot.  ``d_j`` is the distance from
the robot's *body surface* to the obstacle surface (LiDAR: range − body
radius), floored at ``d_min`` so that the term stays finite in contact.  The
magnitude and its slope are both zero at the field edge, so entering the
field is smooth.  The same form is used for classic and novel (fair
comparison); the novel APF multiplies each term by its factors (4.1)::

    U_new,j = k_T,j · k_H,j · k_D,j · U_j

Factors (each switchable; "off" means the factor is 1)
------------------------------------------------------
* time ``k_T = min(a·t_in, 1)`` with ``t_in`` the time since the term entered
  the field (reset when it leaves).  The first sample inside the field has
  ``t_in = 0``.
* heading ``k_H = max(H cos(α_o − α) + c, c)`` (4.15, used for both variants
  as SPEC says), α the direction of *motion*: θ when v ≥ 0, θ + π when
  reversing (4.14).  Range ``[c, H + c]``; it amplifies head-on terms by up
  to ``H + c`` (kept, as tuned in the thesis).
* velocity ``k_D = max(1 + D·d/dt(closing speed), 1)`` with closing speed
  ``−d(d_j)/dt``; both derivatives are backward differences over the
  sensor's own sample period (the time between scans; for the obstacle
  variant, between calls).  Nothing else is filtered (Assumption 4.2).  A
  term has no derivative (``k_D = 1``) until it has two (resp. three)
  consecutive valid samples.  *Data association*: a LiDAR beam whose range
  jumps faster than ``max_range_rate`` between two scans has hit a different
  surface (an obstacle edge swept past it); it is treated as a new obstacle
  for the derivative (its history restarts) — this is not a filter of the
  signal, it is what "each beam is its own obstacle" means when the beam's
  obstacle changes.
* shift ``F_S`` (acts on ω only).  SPEC §4.2 corrects (4.10)/(4.18): we
  implement the stated purpose — an early turn *away* from the side the
  obstacle is on, largest when the obstacle is dead ahead::

      g_j = max((cos φ_j − cos φ_S) / (1 − cos φ_S), 0)   ∈ [0, 1]   (φ_j = α_o,j − α)
      p_j = max(1 − d_j / P_r, 0)                          ∈ [0, 1]   (proximity)
      A   = max_j g_j p_j,     B = Σ_j g_j p_j sin φ_j
      F_S = K_S · A · σ,       σ = −sign(B)

  ``g`` is 1 dead ahead and falls continuously to 0 at the cut-off cone
  ``|φ| = φ_S`` (so F_S is continuous at the cut-off and at the field edge);
  the side ``σ`` is away from the obstacle's side (B > 0: obstacle mass on
  the left → turn right).  Tie-break when ``|B|`` is zero to rounding (an
  obstacle exactly dead ahead, or a symmetric scan): turn towards the side
  of the goal; if the goal is also dead ahead, turn left (``+ω``), always.
  ``K_S`` [rad/s] is the gain (the thesis sweeps it over 0–1).

Angle bookkeeping of the LiDAR variant
--------------------------------------
Beam ``k`` points at ``θ + k·1°``.  Per-beam state (time of entry, last
range, last closing speed) is kept in **world-fixed 1° bins**: when the robot
has turned by ``Δs`` whole degrees since the previous scan, the stored state
is re-aligned by ``Δs`` bins before differencing, so turning on the spot does
not masquerade as a closing speed.  Beams outside the sensor's range
interval ``[range_min, range_max]`` (and ``inf`` = no return) are ignored:
they contribute nothing, are never "in the field" and carry no usable
closing speed.  (Implementation: when ``P_r + body radius < range_max`` a
return beyond ``range_max`` is clamped to ``range_max`` — outside every field,
and a later return from it is a jump, i.e. a new obstacle — otherwise such
beams are marked invalid; both give the same output.)  Entry times are stored
as ``a·t_enter`` with a huge finite marker for "not in the field", so
``k_T·U`` is an exact 0 there without an extra mask.

Conversion to unicycle commands (SPEC §4.2)
-------------------------------------------
``F = Σ_j U_new,j û_j`` (``û_j`` from obstacle to robot, world frame), then
``Δv = k_l F·ĥ`` and ``Δω = k_α F·n̂ + F_S`` with ``ĥ = (cos θ, sin θ)``,
``n̂ = (−sin θ, cos θ)``.  For the LiDAR variant every beam term is also
weighted by ``beam_weight`` (a 1 m cylinder at 1 m covers ~60 beams), so one
:class:`ApfParams` gives comparable strength in both formulations.
Between scans the last world-frame ``F`` and ``F_S`` are held and re-projected
on the current heading at every call.
"""
from __future__ import annotations

import cmath
import math
from dataclasses import dataclass, replace

import numpy as np

from maps.params import params_from_mapping

from .errors import ControllerError, ControllerValueError


class ApfError(ControllerError):
    """Base of the APF's errors."""


class ApfValueError(ApfError, ControllerValueError):
    """A parameter or input of the APF is invalid (NaN, out of range, wrong shape)."""


__all__ = [
    "ApfParams", "ApfError", "ApfValueError", "LidarApf", "ObstacleApf", "METHODS",
    "heading_factor", "time_factor", "velocity_factor", "repulsion_magnitude", "shift_term",
    "evaluate_terms", "TermEval", "make_apf", "apf_from_scenario", "ApfRecorder", "VARIANTS",
]

METHODS = ("novel", "classic")
N_BEAMS = 360
_DEG = math.pi / 180.0
_BIG = 1e300  # "not in the field" marker of the per-beam entry times (finite: 0 · _BIG = 0)


# --------------------------------------------------------------------------- parameters
@dataclass(frozen=True, kw_only=True)
class ApfParams:
    """Gains of the classic and novel APF (SPEC §4).  Thesis defaults where it gives them."""

    field_radius: float = 0.8
    """[m] field radius P_r, measured from the body surface to the obstacle surface; 0.3–1.5. Same for
    classic and novel in every comparison.  Larger reacts earlier but detours more (U falls off as
    (1/d − 1/P_r)², so most of the push acts within ~0.3 m whatever P_r)."""
    omega_r: float = 0.03
    """[m²] repulsion weight ω_R of one obstacle term, U = ω_R (1/d − 1/P_r)² [dimensionless]; 0.005–0.3.
    Larger keeps the robot farther from obstacles (and makes the classic APF detour more).  Tuned so the
    novel APF passes ~10 cm from the obstacle of Table 4.1's simulation 1 (thesis: 9.6 cm)."""
    k_l: float = 0.5
    """[m/s] conversion gain of the repulsion onto the linear speed, Δv = k_l F·ĥ; 0.1–2."""
    k_alpha: float = 3.0
    """[rad/s] conversion gain of the repulsion onto the turn rate, Δω = k_α F·n̂; 0.5–8.
    Larger turns away from side obstacles harder (and can chatter)."""
    d_min: float = 0.01
    """[m] floor on the surface distance used in 1/d (contact keeps the term finite); 0.001–0.05."""
    beam_weight: float = 0.02
    """[–] weight of one LiDAR beam term relative to one obstacle term (LiDAR variant only); 0.005–1.
    A 1 m cylinder covers 30–90 beams at the ranges that matter, so the LiDAR sum is scaled down to about
    the strength of one obstacle term (0.02 gives paths within ~1 cm of the obstacle-based variant's)."""
    # -- heading factor
    heading: bool = True
    """[–] use the heading factor k_H (4.15)."""
    h_gain: float = 1.0
    """[–] heading gain H of k_H = max(H cos(α_o − α) + c, c); thesis 1; 0–2."""
    c: float = 0.25
    """[–] heading offset c ≥ 0 (minimum of k_H); thesis 0.25; 0–1.  Smaller passes closer to obstacles
    (shorter paths) but chatters more at c = 0."""
    # -- time factor
    time: bool = True
    """[–] use the time factor k_T (4.4/4.13)."""
    a: float = 1.0
    """[1/s] ramp rate a of k_T = min(a t_in, 1); thesis sweeps 0.5–100 (ramp time 1/a); 0.5–100."""
    # -- velocity factor
    velocity: bool = True
    """[–] use the velocity factor k_D (4.8/4.16)."""
    D: float = 1.0
    """[s²/m] velocity gain D of k_D = max(1 + D d/dt(closing speed), 1); thesis 1 in the final tests; 0–20."""
    max_range_rate: float = 1.5
    """[m/s] a beam whose range changes faster than this between scans has hit a new surface; its
    derivative history restarts (k_D = 1 until it has history again); 0.5–5."""
    k_d_max: float = math.inf
    """[–] optional ceiling on k_D (inf = none, as the thesis); ≥ 1."""
    # -- shift factor
    shift: bool = True
    """[–] use the shift term F_S on ω (4.10/4.18, as corrected in SPEC §4.2)."""
    k_s: float = 0.6
    """[rad/s] shift gain K_S; the thesis sweeps 0–1.  Larger starts the turn away earlier and harder."""
    shift_half_angle: float = 0.7
    """[rad] half-angle φ_S of the cone ahead of the motion in which obstacles cause a shift; 0.2–1.5.
    The shift fades continuously to 0 at the cone's edge."""

    def __post_init__(self):
        def pos(name, lo=0.0, strict=True, allow_inf=False):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float, np.floating, np.integer)):
                raise ApfValueError(f"ApfParams.{name} must be a number, got {v!r}")
            v = float(v)
            ok = (not math.isnan(v)) and (allow_inf or math.isfinite(v)) and (v > lo if strict else v >= lo)
            if not ok:
                rel = ">" if strict else "≥"
                raise ApfValueError(f"ApfParams.{name} must be a finite number {rel} {lo}, got {v!r}")
            object.__setattr__(self, name, v)

        for n in ("field_radius", "omega_r", "d_min", "beam_weight", "a", "max_range_rate"):
            pos(n)
        for n in ("k_l", "k_alpha", "h_gain", "c", "D", "k_s"):
            pos(n, strict=False)
        pos("k_d_max", lo=1.0, strict=False, allow_inf=True)
        if not 0.0 < self.shift_half_angle < math.pi:
            raise ApfValueError(f"ApfParams.shift_half_angle must be in (0, π) rad, got {self.shift_half_angle!r}")
        object.__setattr__(self, "shift_half_angle", float(self.shift_half_angle))
        if self.d_min >= self.field_radius:
            raise ApfValueError(f"ApfParams.d_min ({self.d_min}) must be smaller than field_radius ({self.field_radius})")
        for n in ("heading", "time", "velocity", "shift"):
            if not isinstance(getattr(self, n), bool):
                raise ApfValueError(f"ApfParams.{n} must be True or False, got {getattr(self, n)!r}")

    # ------------------------------------------------------------------ helpers
    def classic(self) -> "ApfParams":
        """The same gains with every novel factor switched off (the classic APF)."""
        return replace(self, heading=False, time=False, velocity=False, shift=False)

    def for_method(self, method: str) -> "ApfParams":
        """``"novel"`` → self; ``"classic"`` → :meth:`classic`."""
        if method not in METHODS:
            raise ApfValueError(f"unknown APF method {method!r}; expected one of {', '.join(METHODS)}")
        return self if method == "novel" else self.classic()

    @classmethod
    def from_mapping(cls, values, *, where: str = "", base: "ApfParams | None" = None) -> "ApfParams":
        """Build from a scenario's ``parameters.apf`` mapping (updating ``base``, default the defaults);
        unknown names are errors (:func:`maps.params.params_from_mapping`; ``where`` names the mapping)."""
        return params_from_mapping(cls, values, where=where, base=base, error=ApfValueError, noun="APF parameter")


# --------------------------------------------------------------------------- factor functions
def repulsion_magnitude(d, field_radius: float, omega_r: float, d_min: float) -> np.ndarray:
    """Classic repulsion U = ω_R (1/d − 1/P_r)² inside the field, 0 outside (NaN/inf distance → 0)."""
    d = np.maximum(np.asarray(d, dtype=float), d_min)
    with np.errstate(divide="ignore", invalid="ignore"):
        q = np.fmax(1.0 / d - 1.0 / field_radius, 0.0)
    return omega_r * q * q


def heading_factor(rel_angle, h_gain: float = 1.0, c: float = 0.25) -> np.ndarray:
    """k_H = max(H cos(rel) + c, c) (4.15); rel = bearing of the obstacle relative to the direction of motion."""
    return np.fmax(h_gain * np.cos(rel_angle) + c, c)


def time_factor(t_in, a: float = 1.0) -> np.ndarray:
    """k_T = min(a t_in, 1) (4.4), clipped at 0 for t_in < 0 and 0 for NaN (not in the field)."""
    return np.fmax(np.minimum(a * np.asarray(t_in, dtype=float), 1.0), 0.0)


def velocity_factor(closing_accel, D: float = 1.0, k_max: float = math.inf) -> np.ndarray:
    """k_D = max(1 + D d/dt(closing speed), 1) (4.8); NaN (no history) → 1; optional ceiling."""
    k = np.fmax(1.0 + D * np.asarray(closing_accel, dtype=float), 1.0)
    return np.minimum(k, k_max) if math.isfinite(k_max) else k


def shift_term(d, cos_rel, sin_rel, goal_side, p: ApfParams) -> np.ndarray:
    """Shift F_S [rad/s] per robot from terms ``(N, T)`` (see the module docstring).

    ``cos_rel, sin_rel``: cosine/sine of each term's bearing relative to the direction of motion;
    ``goal_side`` (N,): sine of the goal's bearing relative to the direction of motion (tie-break).
    """
    d = np.asarray(d, dtype=float)
    cs = math.cos(p.shift_half_angle)
    g = np.fmax((cos_rel - cs) / (1.0 - cs), 0.0)
    prox = np.fmax(1.0 - d / p.field_radius, 0.0)  # NaN -> 0
    w = g * prox
    A = w.max(axis=-1, initial=0.0)
    B = np.einsum("...t,...t->...", w, sin_rel)
    return p.k_s * A * _shift_side(B, np.sum(w, axis=-1), goal_side)


def _shift_side(B, total, goal_side):
    """σ = −sign(B); on a tie (|B| < 1e-9·Σw) the goal's side; if that is a tie too, +1 (left)."""
    tie = np.abs(B) < 1e-9 * total
    gs = np.where(np.abs(goal_side) <= 1e-9, 1.0, np.sign(goal_side))
    return np.where(tie, gs, -np.sign(B))


@dataclass(frozen=True, kw_only=True)
class TermEval:
    """Result of :func:`evaluate_terms` (per robot and term)."""

    f_h: np.ndarray
    """[–] (N,) repulsion component along the heading, F·ĥ."""
    f_n: np.ndarray
    """[–] (N,) repulsion component along the left normal, F·n̂."""
    shift: np.ndarray
    """[rad/s] (N,) shift term F_S."""
    u: np.ndarray
    """[–] (N, T) classic magnitudes U_j (0 outside the field)."""
    k_t: np.ndarray
    """[–] (N, T) time factors (1 when off)."""
    k_h: np.ndarray
    """[–] (N, T) heading factors (1 when off)."""
    k_d: np.ndarray
    """[–] (N, T) velocity factors (1 when off)."""


def evaluate_terms(p: ApfParams, d, cos_b, sin_b, *, reversing=None, t_in=None, closing_accel=None,
                   goal_sin=None, weight: float = 1.0) -> TermEval:
    """Stateless evaluation of the (novel or classic, per ``p``'s switches) APF on a set of terms.

    ``d`` (N, T): surface distances [m] (NaN = no obstacle); ``cos_b, sin_b`` (N, T): bearing of each
    term's obstacle point relative to the robot's *heading* θ; ``reversing`` (N,) bool (motion direction
    θ + π); ``t_in`` (N, T) time in the field [s]; ``closing_accel`` (N, T) [m/s²] (NaN = unknown);
    ``goal_sin`` (N,) sine of the goal bearing relative to the motion direction.  The result does not
    depend on the order of the terms.  This is the reference the stateful classes are tested against.
    """
    d = np.atleast_2d(np.asarray(d, dtype=float))
    cos_b = np.broadcast_to(np.asarray(cos_b, dtype=float), d.shape)
    sin_b = np.broadcast_to(np.asarray(sin_b, dtype=float), d.shape)
    n = d.shape[0]
    rev = np.zeros(n, bool) if reversing is None else np.asarray(reversing, bool).reshape(n)
    sdir = np.where(rev, -1.0, 1.0)[:, None]
    cos_rel, sin_rel = cos_b * sdir, sin_b * sdir
    u = repulsion_magnitude(d, p.field_radius, p.omega_r, p.d_min)
    ones = np.ones_like(u)
    k_h = np.fmax(p.h_gain * cos_rel + p.c, p.c) if p.heading else ones
    k_t = time_factor(np.zeros_like(u) if t_in is None else t_in, p.a) if p.time else ones
    if p.velocity:
        acc = np.full_like(u, np.nan) if closing_accel is None else np.asarray(closing_accel, float)
        k_d = velocity_factor(acc, p.D, p.k_d_max)
    else:
        k_d = ones
    w = u * k_t * k_h * k_d * weight
    f_h = -np.sum(w * cos_b, axis=-1)
    f_n = -np.sum(w * sin_b, axis=-1)
    if p.shift:
        gs = np.zeros(n) if goal_sin is None else np.asarray(goal_sin, float).reshape(n)
        dd = np.where(u > 0, d, np.nan)
        shift = shift_term(dd, cos_rel, sin_rel, gs, p)
    else:
        shift = np.zeros(n)
    return TermEval(f_h=f_h, f_n=f_n, shift=shift, u=u, k_t=k_t, k_h=k_h, k_d=k_d)


# --------------------------------------------------------------------------- shared machinery
def _check_inputs(t, poses, v, goals, n, check_goals=True):
    if not math.isfinite(t):
        raise ApfValueError(f"time must be finite, got {t!r}")
    poses = np.asarray(poses, dtype=float)
    v = np.asarray(v, dtype=float)
    goals = np.asarray(goals, dtype=float)
    if poses.shape != (n, 3) or v.shape != (n,) or goals.shape != (n, 2):
        v = v.reshape(-1)
        if poses.shape != (n, 3) or v.shape != (n,) or goals.shape != (n, 2):
            raise ApfValueError(f"expected poses (N, 3), v (N,), goals (N, 2) with N = {n} (call reset(n) first); "
                                f"got {poses.shape}, {v.shape}, {goals.shape}")
    # a sum of finite numbers is finite unless it overflows (then the inputs are absurd anyway)
    if not math.isfinite(poses.sum() + v.sum() + (goals.sum() if check_goals else 0.0)):
        raise ApfValueError("poses, v and goals must be finite (a NaN/inf state reached the APF)")
    return poses, v, goals


def _goal_sin(poses, goals, rev):
    """Sine of the goal's bearing relative to the direction of motion (θ, or θ + π when reversing)."""
    if not np.isfinite(goals).all():
        raise ApfValueError("goals must be finite (x, y) points")
    dx, dy = goals[:, 0] - poses[:, 0], goals[:, 1] - poses[:, 1]
    c, s = np.cos(poses[:, 2]), np.sin(poses[:, 2])
    nrm = np.hypot(dx, dy)
    gs = (c * dy - s * dx) / np.where(nrm > 0, nrm, 1.0)
    return np.where(rev, -gs, gs)


class _ApfBase:
    """Holding, re-projection and bookkeeping shared by both variants."""

    needs_scan = False

    def __init__(self, params: ApfParams, method: str, body_radius, scan_period: float):
        if not isinstance(params, ApfParams):
            raise ApfValueError(f"params must be an ApfParams, got {type(params).__name__}")
        self.method = method
        self.params = params.for_method(method)
        sp = float(scan_period)
        if not math.isfinite(sp) or sp < 0:
            raise ApfValueError(f"scan_period must be ≥ 0 s, got {scan_period!r}")
        self.scan_period = sp
        br = np.asarray(body_radius, dtype=float).reshape(-1)
        if br.size == 0 or not np.all(np.isfinite(br)) or np.any(br < 0):
            raise ApfValueError(f"body_radius must be ≥ 0 m (one value or one per robot), got {body_radius!r}")
        self._body_radius_in = br
        self.record = False
        self.last: dict | None = None
        self.n = 0

    def _body_radius(self, n):
        br = self._body_radius_in
        if br.size == 1:
            return np.full(n, br[0])
        if br.size != n:
            raise ApfValueError(f"body_radius has {br.size} values but reset was called with n = {n}")
        return br.copy()

    def reset(self, n: int) -> None:
        n = int(n)
        if n < 1:
            raise ApfValueError(f"reset needs n ≥ 1 robots, got {n}")
        self.n = n
        self.rb = self._body_radius(n)
        self._t_last = None
        self._zw = np.zeros(n, complex)  # held world-frame repulsion F as fx + i fy
        self._fs = np.zeros(n)           # held shift term
        self.last = None

    def _project(self, poses):
        """(Δv, Δω) from the held world-frame F and F_S, on the current heading."""
        zr = self._zw * np.exp(-1j * poses[:, 2])      # F in the robot frame: F·ĥ + i F·n̂
        p = self.params
        dw = zr.imag * p.k_alpha
        dw += self._fs
        return zr.real * p.k_l, dw

    @property
    def f_world(self) -> np.ndarray:
        """(N, 2) the held world-frame repulsion F (before the conversion gains)."""
        return np.stack([self._zw.real, self._zw.imag], axis=1)

    def _is_new_sample(self, t):
        if self._t_last is None:
            return True
        return (t - self._t_last) >= self.scan_period * (1.0 - 1e-6) and t > self._t_last


# --------------------------------------------------------------------------- LiDAR variant
class LidarApf(_ApfBase):
    """Angle-based APF on 360-beam scans (SPEC §4.2, thesis 4.11–4.18), vectorised over (robots, beams).

    ``LidarApf(params, method="novel"|"classic", body_radius=0.105, scan_period=0.2,
    range_min=0.12, range_max=3.5)``.  Call :meth:`reset` with the number of robots, then call once per
    control step with the latest scan ``ranges`` (N, 360) [m] (beam k at θ + k°; ``inf`` = no return).
    A new scan is processed when ``scan_period`` has elapsed since the previous one (so passing the
    held scan on every control step is fine); in between the last repulsion is held (world frame) and
    re-projected on the current heading.
    """

    needs_scan = True

    def __init__(self, params: ApfParams | None = None, method: str = "novel", *, body_radius=0.105,
                 scan_period: float = 0.2, range_min: float = 0.12, range_max: float = 3.5, sensor=None):
        if sensor is not None:  # any object with range_min / range_max (/ period or scan_period)
            nb = getattr(sensor, "n_beams", N_BEAMS)
            inc = getattr(sensor, "angle_increment", 2 * math.pi / N_BEAMS)
            if int(nb) != N_BEAMS or not math.isclose(float(inc), 2 * math.pi / N_BEAMS, rel_tol=1e-9):
                raise ApfValueError(f"the LiDAR APF works on a {N_BEAMS}-beam scan, one beam per degree (LDS-01); "
                                    f"the LiDAR given has n_beams={nb}, angle_increment={inc!r} rad — use a "
                                    f"{N_BEAMS}-beam scanner or the obstacle variant (--avoid-variant obstacle)")
            range_min = float(getattr(sensor, "range_min", range_min))
            range_max = float(getattr(sensor, "range_max", range_max))
            scan_period = float(getattr(sensor, "period", getattr(sensor, "scan_period", scan_period)))
        super().__init__(params if params is not None else ApfParams(), method, body_radius, scan_period)
        if not (0 <= range_min < range_max) or math.isnan(range_max):
            raise ApfValueError(f"need 0 ≤ range_min < range_max, got {range_min!r}, {range_max!r}")
        self.range_min, self.range_max = float(range_min), float(range_max)
        p = self.params
        k = np.arange(N_BEAMS)
        ang = k * _DEG
        self._cos = np.cos(ang)
        self._sin = np.sin(ang)
        # heading-factor and shift-cone tables: forward motion (rel = k°) and reversing (rel = k° + π)
        cs = math.cos(p.shift_half_angle)
        self._kh_tab = np.stack([np.fmax(p.h_gain * self._cos + p.c, p.c), np.fmax(-p.h_gain * self._cos + p.c, p.c)])
        self._g_tab = np.stack([np.fmax((self._cos - cs) / (1 - cs), 0.0), np.fmax((-self._cos - cs) / (1 - cs), 0.0)])
        self._cs = np.ascontiguousarray(np.stack([self._cos, self._sin], axis=1))   # (360, 2)
        self._s1 = np.ascontiguousarray(np.stack([self._sin, np.ones(N_BEAMS)], axis=1))
        self._roll = (k[None, :] + k[:, None]) % N_BEAMS  # _roll[s] = (k + s) mod 360
        self._inv_pr = 1.0 / p.field_radius
        self._wscale = p.omega_r * p.beam_weight

    def reset(self, n: int) -> None:
        super().reset(n)
        shape = (n, N_BEAMS)
        self._d_prev = np.full(shape, np.nan)   # last surface distance per beam (NaN = no valid sample)
        self._c_prev = np.full(shape, np.nan)   # last closing speed per beam (NaN = unknown)
        self._ate = np.full(shape, _BIG)        # a · (time the beam entered the field); _BIG = not in field
        self._s_prev = np.zeros(n, dtype=np.int64)
        self._rows = np.arange(n)[:, None] * N_BEAMS
        # beams beyond range_max (and inf) may be clamped to range_max instead of being marked invalid when
        # that is outside every robot's field (then they can never contribute): one op instead of three
        self._clamp_ok = self.params.field_radius + float(self.rb.max()) < self.range_max
        self._rb_col = self.rb[:, None].copy()
        self._d = np.empty(shape)
        self._q = np.empty(shape)
        self._tmp = np.empty(shape)
        self._w = np.empty(shape)

    def __call__(self, t, poses, v, goals, ranges):
        t = float(t)
        n = self.n
        poses, v, goals = _check_inputs(t, poses, v, goals, n, check_goals=False)
        if not self._is_new_sample(t) or ranges is None:
            if self._t_last is None:
                raise ApfValueError("LidarApf needs a scan (ranges (N, 360)) on its first call")
            return self._project(poses)
        ranges = np.asarray(ranges, dtype=float)
        if ranges.shape != (n, N_BEAMS):
            raise ApfValueError(f"ranges must have shape ({n}, {N_BEAMS}), got {ranges.shape}")
        d = self._d
        mn = ranges.min()  # NaN if any NaN
        if self._clamp_ok and mn >= self.range_min:
            np.minimum(ranges, self.range_max, out=d)
            d -= self._rb_col
        else:
            if math.isnan(mn):
                raise ApfValueError("ranges contain NaN; a beam without a return must be inf")
            np.subtract(ranges, self._rb_col, out=d)
            bad = ranges < self.range_min
            bad |= ranges > self.range_max
            np.copyto(d, np.nan, where=bad)      # outside the sensor's interval: ignored, no history
        return self._scan(t, poses, v, goals, d, ranges)

    def _scan(self, t, poses, v, goals, d, ranges):
        p = self.params
        n = self.n
        T = None if self._t_last is None else t - self._t_last
        if T is not None and not T > 0:
            T = None
        self._t_last = t
        q, tmp, w = self._q, self._tmp, self._w
        # classic magnitude without ω_R: q = max(1/max(d, d_min) − 1/P_r, 0) (NaN d -> 0); U = q²
        np.maximum(d, p.d_min, out=q)
        np.reciprocal(q, out=q)
        q -= self._inv_pr
        np.fmax(q, 0.0, out=q)
        np.multiply(q, q, out=w)
        outside = q <= 0.0
        # re-align per-beam state from the previous scan's world bins to this scan's beams
        if n == 1:  # scalar fast path (same arithmetic)
            ri = 1 if v[0] < 0.0 else 0
            rev = None
            th = float(poses[0, 2])
            s = int(round(th * (1.0 / _DEG)))
            ds = (s - int(self._s_prev[0])) % N_BEAMS
            self._s_prev[0] = s
            if ds:
                idx = self._roll[ds]
                d_prev = self._d_prev.take(idx, axis=1)
                c_prev = self._c_prev.take(idx, axis=1)
                ate = self._ate.take(idx, axis=1)
            else:
                d_prev, c_prev, ate = self._d_prev, self._c_prev, self._ate
        else:
            rev = v < 0.0
            ri = rev.view(np.int8)
            s = np.rint(poses[:, 2] * (1.0 / _DEG)).astype(np.int64)
            ds = (s - self._s_prev) % N_BEAMS
            self._s_prev = s
            if ds.any():
                idx = (self._roll[ds] + self._rows).ravel()
                d_prev = self._d_prev.ravel()[idx].reshape(n, N_BEAMS)
                c_prev = self._c_prev.ravel()[idx].reshape(n, N_BEAMS)
                ate = self._ate.ravel()[idx].reshape(n, N_BEAMS)
            else:
                d_prev, c_prev, ate = self._d_prev, self._c_prev, self._ate
        rec = {} if self.record else None
        # closing speed over the scan period (NaN = no history, or the beam jumped to another surface)
        if T is not None:
            c_new = d_prev                                  # consumed: becomes the closing speed
            np.subtract(d_prev, d, out=c_new)
            np.copyto(c_new, np.nan, where=np.abs(c_new) > p.max_range_rate * T)
            c_new *= 1.0 / T
        else:
            c_new = np.full((n, N_BEAMS), np.nan)
        if rec is None and outside.all():   # nothing in the field: keep the history, output zero
            ate.fill(_BIG)
            self._store(d, c_new, ate)
            self._zw[:] = 0.0
            self._fs[:] = 0.0
            return np.zeros(n), np.zeros(n)
        # time factor k_T = min(a (t − t_enter), 1), with a·t_enter stored (outside: _BIG -> k_T·U = 0)
        at = p.a * t
        np.fmin(ate, at, out=ate)
        np.copyto(ate, _BIG, where=outside)
        if p.time:
            np.subtract(at, ate, out=tmp)
            np.minimum(tmp, 1.0, out=tmp)
            w *= tmp
            if rec is not None:
                rec["k_t"] = np.fmax(tmp, 0.0)
        # velocity factor k_D = 1 + max(D d/dt(closing speed), 0) (NaN -> 1)
        if p.velocity and T is not None:
            np.subtract(c_new, c_prev, out=tmp)
            tmp *= p.D / T
            np.fmax(tmp, 0.0, out=tmp)
            if math.isfinite(p.k_d_max):
                np.minimum(tmp, p.k_d_max - 1.0, out=tmp)
            tmp += 1.0
            w *= tmp
            if rec is not None:
                rec["k_d"] = tmp.copy()
        # heading factor (table lookup: forward or reversing)
        if p.heading:
            kh = self._kh_tab[ri]
            w *= kh
            if rec is not None:
                rec["k_h"] = np.broadcast_to(kh, (n, N_BEAMS)).copy()
        # repulsion in the robot frame: beam k's unit vector (cos k°, sin k°) points at the obstacle, so
        # F·ĥ = −Σ w cos k°, F·n̂ = −Σ w sin k°
        f = w @ self._cs
        # shift: proximity 1 − d/P_r == q / (q + 1/P_r) inside the field (0 outside, also for NaN d)
        if p.shift:
            np.add(q, self._inv_pr, out=tmp)
            np.divide(q, tmp, out=tmp)
            tmp *= self._g_tab[ri]
            A = tmp.max(axis=1)
            bs = tmp @ self._s1                           # (n, 2): Σ g p sin k°, Σ g p
        if n == 1:
            fh = -self._wscale * float(f[0, 0])
            fn = -self._wscale * float(f[0, 1])
            self._zw[0] = complex(fh, fn) * cmath.exp(1j * th)
            fs = 0.0
            if p.shift:
                B, tot = float(bs[0, 0]), float(bs[0, 1])
                if ri:
                    B = -B
                a0 = float(A[0])
                if abs(B) < 1e-9 * tot:               # a tie: the goal's side decides
                    fs = p.k_s * a0 * float(_shift_side(B, tot, _goal_sin(poses, goals, v < 0.0))[0])
                else:
                    fs = p.k_s * math.copysign(a0, -B)
            self._fs[0] = fs
            dv, dw = np.array([p.k_l * fh]), np.array([p.k_alpha * fn + fs])
        else:
            zr = f.view(complex)[:, 0] * -self._wscale      # F·ĥ + i F·n̂
            np.multiply(zr, np.exp(1j * poses[:, 2]), out=self._zw)
            if p.shift:
                B = np.where(rev, -bs[:, 0], bs[:, 0])
                if (np.abs(B) < 1e-9 * bs[:, 1]).any():
                    side = _shift_side(B, bs[:, 1], _goal_sin(poses, goals, rev))
                    np.multiply(A, side, out=self._fs)
                else:
                    np.copysign(A, -B, out=self._fs)
                self._fs *= p.k_s
            dv = zr.real * p.k_l
            dw = zr.imag * p.k_alpha
            dw += self._fs
        self._store(d, c_new, ate)
        if rec is not None:
            for key in ("k_t", "k_d", "k_h"):
                rec.setdefault(key, np.ones((n, N_BEAMS)))
            rec.update(t=t, u=np.multiply(q, q) * p.omega_r, in_field=~outside, shift=self._fs.copy(),
                       f_world=self.f_world, ranges=ranges.copy(), d=d.copy())
            self.last = rec
        return dv, dw

    def _store(self, d, c_new, ate):
        """Keep this scan's per-beam state; recycle the buffers that are no longer referenced."""
        free = self._c_prev
        self._d_prev, self._c_prev, self._ate = d, c_new, ate
        self._d = free if free is not c_new else np.empty_like(d)


# --------------------------------------------------------------------------- obstacle variant
class ObstacleApf(_ApfBase):
    """Obstacle-based APF on a known :class:`maps.World` (SPEC §4.2, thesis 4.3–4.10).

    One term per circle, one per polygon (wall, rectangle) through its exact nearest point, and one per
    other robot (a circle of its body radius, from ``poses``).  Evaluated on every call by default
    (``scan_period = 0``); the velocity factor differentiates over the time between evaluations.
    ``ObstacleApf(params, world, method="novel"|"classic", body_radius=0.105, agents=True)``.
    """

    needs_scan = False

    def __init__(self, params: ApfParams | None = None, world=None, method: str = "novel", *,
                 body_radius=0.105, scan_period: float = 0.0, agents: bool = True):
        super().__init__(params if params is not None else ApfParams(), method, body_radius, scan_period)
        if world is None:
            raise ApfValueError("ObstacleApf needs a maps.World (its obstacles are the terms)")
        self.world = world
        self.agents = bool(agents)
        cen, rad = world.circles
        self._cc = np.asarray(cen, float).reshape(-1, 2)
        self._cr = np.asarray(rad, float).reshape(-1)
        polys = list(world.polygons)
        self.n_polygons = len(polys)
        if polys:
            kmax = max(len(pl.vertices) for pl in polys)
            A = np.empty((len(polys), kmax, 2))
            B = np.empty((len(polys), kmax, 2))
            for i, pl in enumerate(polys):
                a, b = pl.edges
                m = len(a)
                A[i, :m], B[i, :m] = a, b
                A[i, m:], B[i, m:] = a[-1], b[-1]  # pad by repeating the last edge
            self._pa, self._pb = A, B
            self._pverts = [pl.vertices for pl in polys]
        self.n_static = len(self._cr) + len(polys)
        if world.grid is not None and self.n_static == 0:
            raise ApfValueError("ObstacleApf needs primitives; this world has only an occupancy grid (use LidarApf)")

    def reset(self, n: int) -> None:
        super().reset(n)
        nt = self.n_static + (n if self.agents else 0)
        self._d_prev = np.full((n, nt), np.nan)
        self._c_prev = np.full((n, nt), np.nan)
        self._te = np.full((n, nt), np.nan)

    def term_names(self) -> list[str]:
        """Names of the terms, in column order: circles, polygons, then agents."""
        names = [f"circle{i}" for i in range(len(self._cr))] + [f"polygon{i}" for i in range(self.n_polygons)]
        return names + ([f"agent{i}" for i in range(self.n)] if self.agents else [])

    def geometry(self, poses) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Per robot and term: surface distance d [m] (NaN for the robot itself) and the unit vector
        (ux, uy) from the obstacle's nearest point to the robot centre (world frame)."""
        poses = np.asarray(poses, float)
        P = poses[:, :2]
        n = len(P)
        ds, uxs, uys = [], [], []
        if len(self._cr):
            diff = P[:, None, :] - self._cc[None]
            dist = np.hypot(diff[..., 0], diff[..., 1])
            safe = np.where(dist > 0, dist, 1.0)
            ds.append(dist - self._cr[None] - self.rb[:, None])
            uxs.append(np.where(dist > 0, diff[..., 0] / safe, 1.0))
            uys.append(np.where(dist > 0, diff[..., 1] / safe, 0.0))
        if self.n_polygons:
            e = self._pb - self._pa                                  # (P, K, 2)
            L2 = np.maximum(np.einsum("pkj,pkj->pk", e, e), 1e-300)
            rel = P[:, None, None, :] - self._pa[None]               # (N, P, K, 2)
            tt = np.clip(np.einsum("npkj,pkj->npk", rel, e) / L2, 0.0, 1.0)
            near = self._pa[None] + tt[..., None] * e[None]          # (N, P, K, 2)
            diff = P[:, None, None, :] - near
            dist = np.hypot(diff[..., 0], diff[..., 1])
            j = dist.argmin(axis=2)                                  # (N, P)
            dsel = np.take_along_axis(dist, j[..., None], 2)[..., 0]
            dx = np.take_along_axis(diff[..., 0], j[..., None], 2)[..., 0]
            dy = np.take_along_axis(diff[..., 1], j[..., None], 2)[..., 0]
            inside = np.stack([_inside(P, vv) for vv in self._pverts], axis=1)  # (N, P)
            sgn = np.where(inside, -1.0, 1.0)
            safe = np.where(dsel > 0, dsel, 1.0)
            ds.append(sgn * dsel - self.rb[:, None])
            uxs.append(np.where(dsel > 0, sgn * dx / safe, 1.0))
            uys.append(np.where(dsel > 0, sgn * dy / safe, 0.0))
        if self.agents:
            diff = P[:, None, :] - P[None]
            dist = np.hypot(diff[..., 0], diff[..., 1])
            safe = np.where(dist > 0, dist, 1.0)
            da = dist - self.rb[None, :] - self.rb[:, None]
            da[np.arange(n), np.arange(n)] = np.nan
            ds.append(da)
            # coincident robots: a fixed, deterministic direction
            uxs.append(np.where(dist > 0, diff[..., 0] / safe, 1.0))
            uys.append(np.where(dist > 0, diff[..., 1] / safe, 0.0))
        if not ds:
            z = np.zeros((n, 0))
            return z, z, z
        return np.concatenate(ds, 1), np.concatenate(uxs, 1), np.concatenate(uys, 1)

    def __call__(self, t, poses, v, goals, ranges=None):
        t = float(t)
        poses, v, goals = _check_inputs(t, poses, v, goals, self.n)
        if not self._is_new_sample(t):
            return self._project(poses)
        p = self.params
        T = None if self._t_last is None else t - self._t_last
        self._t_last = t
        d, ux, uy = self.geometry(poses)
        c, s = np.cos(poses[:, 2])[:, None], np.sin(poses[:, 2])[:, None]
        # bearing of the obstacle point relative to the heading: b = −û in the robot frame
        cos_b = -(ux * c + uy * s)
        sin_b = -(uy * c - ux * s)
        rev = v < 0.0
        u = repulsion_magnitude(d, p.field_radius, 1.0, p.d_min)
        infield = u > 0
        te = np.where(infield, np.fmin(self._te, t), np.nan)
        dd = np.where(np.isfinite(d), d, np.nan)
        if T is not None and T > 0:
            c_new = (self._d_prev - dd) / T
            acc = (c_new - self._c_prev) / T
        else:
            c_new = np.full_like(dd, np.nan)
            acc = c_new
        ev = evaluate_terms(p, np.where(infield, dd, np.nan), cos_b, sin_b, reversing=rev, t_in=t - te,
                            closing_accel=acc, goal_sin=_goal_sin(poses, goals, rev))
        self._d_prev, self._c_prev, self._te = dd, c_new, te
        self._zw = (ev.f_h + 1j * ev.f_n) * np.exp(1j * poses[:, 2])
        self._fs[:] = ev.shift
        if self.record:
            self.last = dict(t=t, d=dd, u=ev.u, k_t=ev.k_t, k_h=ev.k_h, k_d=ev.k_d, in_field=infield,
                             shift=ev.shift.copy(), f_world=self.f_world)
        return self._project(poses)


def _inside(P, verts):
    """Even-odd point-in-polygon for (N, 2) points."""
    x, y = P[:, 0:1], P[:, 1:2]
    x0, y0 = verts[:, 0][None], verts[:, 1][None]
    x1, y1 = np.roll(verts[:, 0], -1)[None], np.roll(verts[:, 1], -1)[None]
    crosses = (y0 > y) != (y1 > y)
    with np.errstate(divide="ignore", invalid="ignore"):
        xint = x0 + (y - y0) * (x1 - x0) / (y1 - y0)
    return (np.count_nonzero(crosses & (x < xint), axis=1) % 2) == 1


# --------------------------------------------------------------------------- factories and recording
VARIANTS = ("lidar", "obstacle")


def make_apf(method: str = "novel", *, variant: str = "lidar", world=None, params: ApfParams | None = None,
             overrides=None, body_radius=0.105, lidar=None):
    """An avoidance hook for :class:`controllers.simulate.Simulation` (or any caller of the protocol).

    ``method`` ``"novel"`` | ``"classic"``; ``variant`` ``"lidar"`` (angle-based, needs scans) |
    ``"obstacle"`` (known primitives of ``world``); ``params`` a base :class:`ApfParams` (default: the
    defaults) updated by the mapping ``overrides`` (e.g. a scenario's ``parameters.apf`` section; unknown
    names raise); ``lidar`` an object with ``range_min``/``range_max``/``period`` (a
    :class:`maps.raycast.LidarSpec`) for the LiDAR variant.
    """
    if method not in METHODS:
        raise ApfValueError(f"unknown APF method {method!r}; expected one of {', '.join(METHODS)}")
    if variant not in VARIANTS:
        raise ApfValueError(f"unknown APF variant {variant!r}; expected one of {', '.join(VARIANTS)}")
    p = params if params is not None else ApfParams()
    if overrides:
        p = ApfParams.from_mapping(overrides, base=p)
    if variant == "lidar":
        return LidarApf(p, method, body_radius=body_radius, sensor=lidar)
    return ObstacleApf(p, world, method, body_radius=body_radius)


def apf_from_scenario(scenario, method: str = "novel", *, variant: str = "lidar", overrides=None, lidar=None,
                      params: ApfParams | None = None):
    """:func:`make_apf` for a :class:`maps.scenario.Scenario`: its ``apf`` parameter section, the ground
    robots' body radii (file order) and world.  ``overrides`` apply after the scenario's section.

    ``params``: the scenario's APF parameters composed already (``server.compose.Composed.apf``); the
    section is then not read again (``overrides`` still apply on top).  ``lidar``: the LiDAR spec of the
    LiDAR variant (``Composed.lidar``; None = the LDS-01 defaults of :class:`LidarApf`)."""
    radii = [a.radius for a in scenario.agents if getattr(a, "is_ground", True)]
    body = radii if radii else 0.105
    if params is not None:
        if not isinstance(params, ApfParams):
            raise ApfValueError(f"params must be an ApfParams, got {type(params).__name__}")
        return make_apf(method, variant=variant, world=scenario.world, params=params, overrides=overrides,
                        body_radius=body, lidar=lidar)
    over = dict(scenario.section("apf")) if hasattr(scenario, "section") else {}
    over.update(overrides or {})
    return make_apf(method, variant=variant, world=scenario.world, overrides=over, body_radius=body, lidar=lidar)


class ApfRecorder:
    """Wraps an APF hook and keeps a copy of its per-sample internals (``.samples``: one dict per new
    scan/evaluation with ``t``, ``k_t``, ``k_h``, ``k_d``, ``u``, ``in_field``, ``shift``, ``f_world``...).
    Forwards the avoidance protocol unchanged; for plots of the factors over a run (thesis Fig 4.13)."""

    def __init__(self, apf):
        self.apf = apf
        apf.record = True
        self.samples: list[dict] = []

    @property
    def scan_period(self) -> float:
        return self.apf.scan_period

    @property
    def needs_scan(self) -> bool:
        return self.apf.needs_scan

    def reset(self, n: int) -> None:
        self.apf.reset(n)
        self.samples = []

    def __call__(self, t, poses, v, goals, ranges):
        out = self.apf(t, poses, v, goals, ranges)
        last = self.apf.last
        if last is not None and (not self.samples or self.samples[-1] is not last):
            self.samples.append(last)
        return out
