"""Start and goal priors on a support state (GPMP2 fixes them with tight isotropic sigmas).

Error ``e = S x - μ`` where ``S`` selects the position (``[I 0]``) or the
whole state (``I``), noise diagonal with ``σ_p`` on positions and ``σ_v`` on
velocities.  With ``σ_v = None`` only the position is constrained.
"""
from __future__ import annotations

import gtsam
import numpy as np

from .base import custom, linear

__all__ = ["state_prior_error", "prior_selector", "state_prior_factor", "state_prior_linear_factor", "state_prior_rows"]


def prior_selector(dim: int, with_velocity: bool) -> np.ndarray:
    """``[I 0]`` (position only) or ``I`` (position and velocity)."""
    return np.eye(2 * dim) if with_velocity else np.eye(dim, 2 * dim)


def state_prior_error(x, mean, selector, *, jac: bool = True):
    """``(e, [∂e/∂x])`` of ``e = S x - μ``."""
    e = selector @ x - mean
    return e, [selector if jac else None]


def _mean_sigmas(position, velocity, sigma_p, sigma_v, dim):
    p = np.asarray(position, dtype=float).reshape(dim)
    if sigma_v is None:
        return p, np.full(dim, float(sigma_p))
    v = np.asarray(velocity, dtype=float).reshape(dim)
    return np.concatenate([p, v]), np.concatenate([np.full(dim, float(sigma_p)), np.full(dim, float(sigma_v))])


def state_prior_factor(key: int, position, velocity, sigma_p: float, sigma_v: float | None, dim: int):
    """CustomFactor form."""
    mean, sig = _mean_sigmas(position, velocity, sigma_p, sigma_v, dim)
    S = prior_selector(dim, sigma_v is not None)
    noise = gtsam.noiseModel.Diagonal.Sigmas(sig)
    return custom(noise, [key], lambda x, jac: state_prior_error(x, mean, S, jac=jac))


def state_prior_rows(key: int, position, velocity, sigma_p: float, sigma_v: float | None, dim: int):
    """``(keys, [A], b)``: the prior's whitened rows ``A x - b`` (:func:`planner.factors.base.linear_graph`'s
    input)."""
    mean, sig = _mean_sigmas(position, velocity, sigma_p, sigma_v, dim)
    S = prior_selector(dim, sigma_v is not None)
    return [int(key)], [S / sig[:, None]], mean / sig


def state_prior_linear_factor(key: int, position, velocity, sigma_p: float, sigma_v: float | None, dim: int):
    """Native linear form."""
    keys, As, b = state_prior_rows(key, position, velocity, sigma_p, sigma_v, dim)
    return linear(keys, As, b, whitened=True)
