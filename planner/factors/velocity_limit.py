"""Optional speed limit at support states: hinge on the speed.

``e = ‖v‖ - v_max`` if ``‖v‖ > v_max`` else 0 (one row), isotropic noise
``σ_vel`` [m/s].  A soft limit: the GP interpolation between support states
may exceed it slightly; the refinement stage (planner/refine.py) enforces
hard limits for ground robots.  At ``v = 0`` the Jacobian is 0 (the hinge is
inactive there anyway for ``v_max > 0``).
"""
from __future__ import annotations

import numpy as np

__all__ = ["velocity_limit_error"]


def velocity_limit_error(x, v_max: float, *, jac: bool = True):
    """``(e (1,), [J (1, D)])`` for the state ``x = [p; v]``."""
    x = np.asarray(x, dtype=float)
    dim = x.shape[-1] // 2
    v = x[dim:]
    s = float(np.sqrt(v @ v))
    active = s > v_max
    e = np.array([s - v_max if active else 0.0])
    if not jac:
        return e, [None]
    J = np.zeros((1, x.shape[-1]))
    if active:
        J[0, dim:] = v / s
    return e, [J]
