"""The exact unicycle arc, shared by the simulator, the tracker plant, the controllers and the refinement.

A unicycle ``ẋ = v cos θ, ẏ = v sin θ, θ̇ = ω`` with ``(v, ω)`` held over ``τ``
moves on an arc of a circle (a straight line for ``ω = 0``)::

    half = ω τ / 2
    Δp   = v τ · sinc(half) · (cos, sin)(θ + half)      sinc(x) = sin(x) / x
    Δθ   = ω τ

The formula is the same everywhere; the numerics are not, and each caller's
floating-point results are kept bit for bit (issue 12: no behaviour change):

* :func:`arc` / :func:`unicycle_step` — numpy, ``sinc`` by :func:`numpy.sinc`
  (``sin(π x)/(π x)`` at ``x = half/π``, 1 at exactly 0); elementwise with
  broadcasting.  :func:`unicycle_step` wraps θ by ``mod(θ + π, 2π) − π``
  (to [-π, π)); :func:`arc` leaves θ unwrapped.  Used by
  ``controllers.models.unicycle_step``, ``controllers.reference`` and ``planner.refine``.
* :func:`arc_complex` — the simulator's form: positions ``p = x + i y`` and unit
  headings ``h = e^{iθ}`` (complex arrays over agents); ``sinc`` by the series
  ``1 − x²(1/6 − x²/120)`` (``series=True``: |x| < 0.05 keeps it below 1e-13
  relative error) or by :func:`numpy.sinc`.
* :func:`arc_scalar` — one robot on Python floats (:mod:`math`, ~µs per call), the
  tracker's built-in plant: ``sin(half)/half`` for ``|half| > small`` (default
  1e-9), else ``1 − half²/6``; θ wrapped by :func:`math.remainder` (to [-π, π]).

The three agree to ~1e-15 relative; they are not identical in the last bits
(``numpy.sinc`` rounds ``π·(half/π)``; the complex form rotates ``h`` twice).
"""
from __future__ import annotations

import math

import numpy as np

__all__ = ["arc", "unicycle_step", "arc_complex", "series_ok", "arc_scalar", "SERIES_LIMIT", "SCALAR_SMALL"]

SERIES_LIMIT = 0.05
"""[rad] |ω τ / 2| below which the sinc series of :func:`arc_complex` is accurate to < 1e-13."""
SCALAR_SMALL = 1e-9
"""[rad] |ω τ / 2| at or below which :func:`arc_scalar` uses ``1 − half²/6`` instead of ``sin(half)/half``."""

_TWO_PI = 2.0 * np.pi


def arc(x, y, th, v, w, tau):
    """Pose after ``tau`` with ``(v, w)`` held, elementwise (numpy broadcasting); θ not wrapped.

    Returns ``(x', y', θ')`` with ``θ' = θ + w τ``.
    """
    dth = w * tau
    s = v * tau * np.sinc(dth / _TWO_PI)  # chord length v τ sin(ωτ/2) / (ωτ/2)
    mid = th + 0.5 * dth
    return x + s * np.cos(mid), y + s * np.sin(mid), th + dth


def unicycle_step(poses: np.ndarray, v: np.ndarray, w: np.ndarray, dt: float) -> np.ndarray:
    """Exact unicycle integration of (N, 3) poses over ``dt`` with (v, ω) held: :func:`arc`, θ wrapped to [-π, π)."""
    out = np.empty_like(poses)
    out[:, 0], out[:, 1], th = arc(poses[:, 0], poses[:, 1], poses[:, 2], v, w, dt)
    out[:, 2] = np.mod(th + np.pi, 2.0 * np.pi) - np.pi
    return out


def series_ok(w_max, dt: float) -> bool:
    """True when every ``|w_max| dt / 2 < SERIES_LIMIT``: :func:`arc_complex` may use the sinc series."""
    w = np.abs(np.asarray(w_max, dtype=float))
    return bool(w.size == 0 or float(w.max()) * dt * 0.5 < SERIES_LIMIT)


_ONE, _C6, _C120 = np.array(1.0), np.array(1.0 / 6.0), np.array(1.0 / 120.0)


def arc_complex(p, h, v, w, dt, *, series: bool, half_dt=None):
    """Simulator form: complex positions ``p`` and unit headings ``h`` (arrays over agents) after ``dt``.

    ``series``: use ``1 − x²(1/6 − x²/120)`` for sinc (only when :func:`series_ok`), else
    :func:`numpy.sinc`.  ``half_dt`` (default ``0.5 * dt``) may be passed precomputed.
    Returns ``(p', h')``; ``|h'|`` drifts from 1 by ~1e-16 per step (renormalise now and then).
    """
    half = w * (0.5 * dt if half_dt is None else half_dt)
    if series:
        x2 = half * half
        sinc = _ONE - x2 * (_C6 - x2 * _C120)
    else:
        sinc = np.sinc(half / np.pi)
    rot = np.exp(half * 1j)
    hr = h * rot
    return p + ((v * sinc) * dt) * hr, hr * rot


def arc_scalar(x: float, y: float, th: float, v: float, w: float, dt: float, *,
               small: float = SCALAR_SMALL) -> tuple[float, float, float]:
    """One pose on Python floats after ``dt``; θ wrapped by ``math.remainder`` (to [-π, π])."""
    half = 0.5 * w * dt
    sinc = math.sin(half) / half if abs(half) > small else 1.0 - half * half / 6.0
    dist = v * dt * sinc
    mid = th + half
    return x + dist * math.cos(mid), y + dist * math.sin(mid), math.remainder(th + 2.0 * half, 2.0 * math.pi)
