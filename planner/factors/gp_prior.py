"""GP prior factor between consecutive support states (GPMP2's ``GaussianProcessPriorLinear``).

Error ``e = Φ(Δt) x_k - x_{k+1}`` (2·dim rows), noise Gaussian with
covariance ``Q(Δt)`` (:mod:`planner.gp`).  Zero exactly when the agent
moves at constant velocity; its cost ``½ eᵀQ⁻¹e`` penalises acceleration.
"""
from __future__ import annotations

import gtsam
import numpy as np

from .. import gp
from .base import custom, linear, whitener

__all__ = ["gp_prior_error", "gp_prior_factor", "gp_prior_blocks", "gp_prior_linear_factor"]


def gp_prior_error(x0, x1, phi, *, jac: bool = True):
    """``(e, [∂e/∂x0, ∂e/∂x1])`` of the GP prior for transition matrix ``phi``."""
    e = phi @ x0 - x1
    if not jac:
        return e, [None, None]
    return e, [phi, -np.eye(len(x1))]


def gp_prior_factor(key0: int, key1: int, dt: float, Qc, dim: int) -> gtsam.CustomFactor:
    """CustomFactor form (Python callback; the naive baseline)."""
    phi = gp.transition(dt, dim)
    noise = gtsam.noiseModel.Gaussian.Covariance(gp.process_covariance(dt, Qc, dim=dim))
    return custom(noise, [key0, key1], lambda x0, x1, jac: gp_prior_error(x0, x1, phi, jac=jac))


def gp_prior_blocks(dt: float, Qc, dim: int):
    """Whitened blocks ``(R Φ, -R, 0)`` of the GP prior (``RᵀR = Q⁻¹``); compute once per Δt, reuse for every interval."""
    phi = gp.transition(dt, dim)
    R = whitener(gp.process_covariance(dt, Qc, dim=dim))
    return R @ phi, -R, np.zeros(2 * dim)


def gp_prior_linear_factor(key0: int, key1: int, dt: float, Qc, dim: int, *, blocks=None) -> gtsam.LinearContainerFactor:
    """Native linear form (same error and whitening, evaluated in C++); pass ``blocks`` from :func:`gp_prior_blocks` to reuse them."""
    A0, A1, b = blocks if blocks is not None else gp_prior_blocks(dt, Qc, dim)
    return linear([key0, key1], [A0, A1], b, whitened=True)
