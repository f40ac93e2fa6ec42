"""Formation factor between two leaders at the same support time (SPEC §7.2, the thesis' 5.3.1).

**Error (our design).**  Displacement error

    e = (p_a - p_b) - δ_ab          (dim rows)

where ``δ_ab = δ_a - δ_b`` is the desired displacement of leader a from
leader b in the world frame (the formation's offsets, unrotated).  Linear in
the two states, so it is cheap and its Jacobians are constant
(``[I 0]`` and ``[-I 0]``).

**Noise.**  Isotropic Gaussian with ``σ_formation`` [m] on every axis: the
cost ``½‖e‖²/σ²`` is rotation-invariant, so shrinking the formation, skewing
it or rotating the leader pair cost the same per metre of deviation.
Compared with the obstacle hinge (``σ_obs``, typically 0.02–0.1 m) a
``σ_formation`` several times larger lets the optimiser squeeze or skew the
pair through a gap when it must and pulls it back to ``δ_ab`` in open space
(SPEC: "softly").  Applied at every support state (interpolated times follow
through the GP prior).  Velocity consistency is implied: if both leaders keep
the displacement, their velocities agree, so no extra velocity term is used.
"""
from __future__ import annotations

import gtsam
import numpy as np

from .base import custom, linear

__all__ = ["formation_error", "formation_factor", "formation_linear_factor"]


def _sel(dim: int) -> np.ndarray:
    return np.eye(dim, 2 * dim)


def formation_error(xa, xb, delta, *, jac: bool = True):
    """``(e, [∂e/∂xa, ∂e/∂xb])`` of ``e = p_a - p_b - δ_ab``."""
    d = len(delta)
    e = xa[:d] - xb[:d] - delta
    if not jac:
        return e, [None, None]
    S = _sel(d)
    return e, [S, -S]


def formation_factor(key_a: int, key_b: int, delta, sigma: float) -> gtsam.CustomFactor:
    """CustomFactor form."""
    delta = np.asarray(delta, dtype=float).reshape(-1)
    noise = gtsam.noiseModel.Isotropic.Sigma(len(delta), float(sigma))
    return custom(noise, [key_a, key_b], lambda xa, xb, jac: formation_error(xa, xb, delta, jac=jac))


def formation_linear_factor(key_a: int, key_b: int, delta, sigma: float):
    """Native linear form."""
    delta = np.asarray(delta, dtype=float).reshape(-1)
    S = _sel(len(delta))
    return linear([key_a, key_b], [S, -S], delta, sigmas=np.full(len(delta), float(sigma)))
