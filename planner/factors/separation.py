"""Inter-agent separation: hinge on the distance between two agents' centres.

At each check point (the same support and GP-interpolated times as the
obstacle cost, see :mod:`planner.factors.obstacle`)

    d = ‖p_a - p_b‖ - R,     R = r_a + r_b  (2r for equal bodies),
    h = ε_sep - d  if d < ε_sep,  else 0,

isotropic Gaussian noise ``σ_sep``.  The full position (3-D included) is
used.  With ``u = (p_a - p_b)/‖p_a - p_b‖``, ``∂h/∂p_a = -u`` and
``∂h/∂p_b = +u``, spread to the four end states with the check
coefficients.  When the two centres coincide (``‖·‖ < 1e-12``) ``u`` is
taken as +x so the Jacobian is defined (a deterministic push apart).
"""
from __future__ import annotations

import numpy as np

from .obstacle import interpolate_positions

__all__ = ["separation_error", "separation_hinge"]

_TINY = 1e-12


def separation_hinge(diff, radius_sum, eps: float):
    """Errors ``e (...)`` and ``G = ∂e/∂p_a (..., dim)`` from centre differences ``diff = p_a - p_b``."""
    n = np.sqrt((diff * diff).sum(axis=-1))
    dist = n - radius_sum
    active = dist < eps
    e = np.where(active, eps - dist, 0.0)
    small = n < _TINY
    u = diff / np.where(small, 1.0, n)[..., None]
    if np.any(small):
        u[small] = 0.0
        u[small, 0] = 1.0
    G = u * np.where(active, -1.0, 0.0)[..., None]
    return e, G


def separation_error(xa0, xa1, xb0, xb1, coef, radius_sum, eps: float, *, jac: bool = True):
    """Hinge errors ``e (..., C)`` and Jacobians ``[Ja0, Ja1, Jb0, Jb1]`` each ``(..., C, D)``.

    ``xa0`` … ``xb1``: states of agents a and b at the interval ends,
    ``(..., 1 or C, D)`` or ``(D,)``; ``coef (C, 4)``; ``radius_sum`` scalar
    or broadcastable to ``(..., C)``.
    """
    xa0 = np.asarray(xa0, dtype=float)
    D = xa0.shape[-1]
    dim = D // 2
    diff = interpolate_positions(xa0 - np.asarray(xb0, dtype=float), np.asarray(xa1, dtype=float) - xb1, coef)
    e, G = separation_hinge(diff, radius_sum, eps)
    if not jac:
        return e, [None, None, None, None]
    c = coef[:, None, :]                                 # (C, 1, 4)
    Ja0 = np.concatenate([c[..., 0] * G, c[..., 1] * G], axis=-1)
    Ja1 = np.concatenate([c[..., 2] * G, c[..., 3] * G], axis=-1)
    return e, [Ja0, Ja1, -Ja0, -Ja1]
