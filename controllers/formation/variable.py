"""Continuously variable formation (SPEC §6, thesis (6.1)–(6.3), Alg 6.1–6.2).

Formations F_1 … F_n (widest first) with minimum passable widths
M_1 > … > M_n.  For a measured passage width W:

* ``W >= M_1``: F_1 (ζ = 1 on segment 1);
* ``M_{i+1} <= W < M_i``: ``ζ = (W - M_{i+1}) / (M_i - M_{i+1})``, offsets
  ``ζ F_i + (1 - ζ) F_{i+1}``;
* ``W < M_n``: impassable (reported), offsets F_n.

The segment i is found directly (``searchsorted``), not by Algorithm 6.2's
loop (which never terminates as printed).

Progress.  ζ alone is discontinuous in *meaning* at the segment boundaries
(ζ = 0 on segment i is ζ = 1 on segment i+1), so the state that is
rate-limited is the **progress** ``τ = i + (1 - ζ)`` ∈ [0, n-1] (0-based
segment i): τ = 0 is F_1, τ = n-1 is F_n, and it is continuous and
non-increasing in W.  ``VariableFormation.update(W, dt)`` moves τ towards
its target by at most ``zeta_rate·dt``.

Quadrotor height (heterogeneous case, Figs 6.5–6.9): with the *total*
widening ``ζ_total = 1 - τ/(n-1)`` (1 in the widest formation, 0 in the
narrowest; equal to ζ for a two-formation set), the commanded height is
``z = height_min + ζ_total·(height_max - height_min)``, so the quadrotor
over the ground team's centre comes down as the team narrows.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..errors import ControllerValueError
from .params import FormationParams
from .shapes import FormationSet

_SNAP = 1e-9  # [1] relative: widths this close to an M_i are snapped to it (float noise of measured widths)

__all__ = ["zeta_from_width", "progress_from_width", "blend_offsets", "height_from_zeta", "VariableCommand",
           "VariableFormation"]


def _widths(min_widths) -> np.ndarray:
    m = np.asarray(min_widths, dtype=float).reshape(-1)
    if m.size < 2 or not np.all(np.isfinite(m)) or np.any(np.diff(m) >= 0) or np.any(m <= 0):
        raise ControllerValueError(f"min_widths must be >= 2 positive values strictly decreasing (widest first), got {m.tolist()}")
    return m


def _W(W) -> np.ndarray:
    w = np.asarray(W, dtype=float)
    if np.any(np.isnan(w)) or np.any(w < 0):
        raise ControllerValueError(f"W must be a passage width >= 0 m (inf for none), got {W!r}")
    return w


def zeta_from_width(W, min_widths):
    """``(i, ζ, impassable)`` for width(s) W [m] and M (n,) strictly decreasing.

    ``i`` is the 0-based segment (blend of F_{i+1} and F_{i+2} in the thesis'
    1-based numbering, i.e. ``shapes[i]`` and ``shapes[i+1]``), ``ζ`` ∈ [0, 1]
    the weight of ``shapes[i]``.  ``W >= M_1`` gives (0, 1, False); ``W < M_n``
    gives (n-2, 0, True).  W within 1e-9 (relative) of an M_i counts as M_i.
    Vectorised over W (returns arrays for array W).
    """
    m = _widths(min_widths)
    w = _W(W)
    # a width within float noise of some M_i (e.g. a gap measured as 0.4999999999999999 m) is that M_i
    near = np.abs(w[..., None] - m) <= _SNAP * m
    w = np.where(near.any(axis=-1), np.where(near, m, 0.0).max(axis=-1, initial=0.0), w)
    nseg = len(m) - 1
    # segment i has M[i+1] <= W < M[i]; count of M entries > W, minus one
    k = np.sum(w[..., None] < m, axis=-1)  # number of M_j with W < M_j (0..n)
    i = np.clip(k - 1, 0, nseg - 1)
    hi, lo = m[i], m[i + 1]
    z = np.clip((w - lo) / (hi - lo), 0.0, 1.0)
    z = np.where(k == 0, 1.0, z)
    imp = w < m[-1]
    if np.ndim(w) == 0:
        return int(i), float(z), bool(imp)
    return i, z, imp


def progress_from_width(W, min_widths):
    """``(τ, impassable)``: progress τ = i + (1 - ζ) ∈ [0, n-1] for width(s) W (see module docstring)."""
    i, z, imp = zeta_from_width(W, min_widths)
    tau = np.asarray(i) + 1.0 - np.asarray(z)
    return (float(tau), imp) if np.ndim(tau) == 0 else (tau, imp)


def _split_progress(tau: float, n_formations: int) -> tuple[int, float]:
    nseg = n_formations - 1
    t = min(max(float(tau), 0.0), float(nseg))
    i = min(int(math.floor(t)), nseg - 1)
    return i, 1.0 - (t - i)


def blend_offsets(stack, tau: float) -> np.ndarray:
    """Offsets (n_agents, 2) at progress τ of a formation stack (n_formations, n_agents, 2): (6.2)–(6.3)."""
    S = np.asarray(stack, dtype=float)
    if S.ndim != 3 or S.shape[0] < 2 or S.shape[2] != 2:
        raise ControllerValueError(f"stack must be (n_formations >= 2, n_agents, 2), got shape {S.shape}")
    t = float(tau)
    if math.isnan(t):
        raise ControllerValueError("progress τ must be a number, got NaN")
    i, z = _split_progress(t, S.shape[0])
    return z * S[i] + (1.0 - z) * S[i + 1]


def height_from_zeta(zeta_total, params: FormationParams = FormationParams()):
    """[m] quadrotor commanded height ``height_min + ζ_total·(height_max - height_min)`` (ζ_total clipped to [0, 1])."""
    z = np.clip(np.asarray(zeta_total, dtype=float), 0.0, 1.0)
    h = params.height_min + z * (params.height_max - params.height_min)
    return float(h) if np.ndim(h) == 0 else h


@dataclass(frozen=True, kw_only=True)
class VariableCommand:
    """Output of :meth:`VariableFormation.update`."""

    offsets: np.ndarray
    """[m] (n, 2) desired offsets to track now (blended, rate-limited)."""
    zeta: float
    """[1] ζ of the current segment (weight of ``shapes[index]``)."""
    index: int
    """0-based segment: the blend of ``shapes[index]`` and ``shapes[index + 1]``."""
    progress: float
    """[1] τ ∈ [0, n-1], 0 = widest formation, n-1 = narrowest (rate-limited)."""
    target_progress: float
    """[1] τ that W asks for (the rate limiter moves towards it)."""
    zeta_total: float
    """[1] 1 - τ/(n-1): 1 in the widest formation, 0 in the narrowest (= ζ for two formations)."""
    height: float
    """[m] quadrotor commanded height for this ζ_total (:func:`height_from_zeta`)."""
    impassable: bool
    """True when W < M_n: the narrowest formation does not fit, another route is needed."""
    W: float
    """[m] the width this command responds to."""
    settled: bool
    """True when the progress has reached its target."""


class VariableFormation:
    """Rate-limited continuously variable formation over a :class:`FormationSet` (SPEC §6)."""

    def __init__(self, formation_set: FormationSet, params: FormationParams = FormationParams()):
        if not isinstance(formation_set, FormationSet):
            raise ControllerValueError(f"formation_set must be a FormationSet, got {type(formation_set).__name__}")
        if not isinstance(params, FormationParams):
            raise ControllerValueError(f"params must be a FormationParams, got {type(params).__name__}")
        self.set = formation_set
        self.params = params
        self._stack = formation_set.stack
        self.reset()

    def reset(self, W: float = math.inf) -> None:
        """Jump (no rate limit) to the formation for width ``W`` (default: the widest)."""
        self.progress, _ = progress_from_width(W, self.set.min_widths)

    def command(self, W: float = math.inf, target: float | None = None, impassable: bool = False) -> VariableCommand:
        """The command for the current progress (no state change)."""
        nf = self.set.n_formations
        i, z = _split_progress(self.progress, nf)
        zt = 1.0 - self.progress / (nf - 1)
        tgt = self.progress if target is None else target
        off = blend_offsets(self._stack, self.progress)
        off.setflags(write=False)
        return VariableCommand(offsets=off, zeta=z, index=i,
                               progress=self.progress, target_progress=tgt, zeta_total=zt,
                               height=height_from_zeta(zt, self.params), impassable=impassable, W=float(W),
                               settled=abs(tgt - self.progress) <= 1e-12)

    def update(self, W: float, dt: float) -> VariableCommand:
        """Respond to the passage width ``W`` [m] (inf: no passage) after ``dt`` [s]."""
        step = float(dt)
        if not (math.isfinite(step) and step >= 0):
            raise ControllerValueError(f"dt must be a finite time >= 0 s, got {dt!r}")
        target, imp = progress_from_width(W, self.set.min_widths)
        rate = self.params.zeta_rate
        if math.isfinite(rate):
            self.progress += float(np.clip(target - self.progress, -rate * step, rate * step))
        else:
            self.progress = target
        return self.command(W, target, imp)
