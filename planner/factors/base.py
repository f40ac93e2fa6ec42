"""Shared plumbing of the factors: the thin ``gtsam.CustomFactor`` wrapper and native linear factors.

Every factor of :mod:`planner.factors` is first a pure numpy function
``f(*states, jac) -> (error, [J_1, ..., J_n])`` (unwhitened error, one
Jacobian per state, ``None`` entries when ``jac`` is false).  :func:`custom`
wraps such a function into a ``gtsam.CustomFactor`` (GTSAM whitens with the
noise model).  Factors that are *linear* in the states (GP prior, priors,
formation) can instead be handed to GTSAM as a whitened
``JacobianFactor`` inside a ``LinearContainerFactor`` (:func:`linear`): the
error and Jacobians are identical, but GTSAM evaluates them in C++ with no
Python callback — this is the default in :mod:`planner.graph`; the
CustomFactor form is kept for the naive benchmark baseline and for tests.
"""
from __future__ import annotations

from typing import Callable, Sequence

import gtsam
import numpy as np

__all__ = ["custom", "linear", "linear_graph", "unit_noise", "zero_values", "whitener"]


def custom(noise, keys: Sequence[int], fn: Callable) -> gtsam.CustomFactor:
    """``gtsam.CustomFactor`` on ``keys`` (vector variables) calling ``fn(*states, jac=bool)``."""
    keys = [int(k) for k in keys]

    def _error(this, values, H):
        xs = [values.atVector(k) for k in keys]
        e, Js = fn(*xs, jac=H is not None)
        if H is not None:
            for i, J in enumerate(Js):
                H[i] = J
        return e

    return gtsam.CustomFactor(noise, keys, _error)


def whitener(cov: np.ndarray) -> np.ndarray:
    """Upper-triangular ``R`` with ``RᵀR = cov⁻¹`` (so ``‖R e‖²`` is the Mahalanobis norm)."""
    info = np.linalg.inv(cov)
    info = 0.5 * (info + info.T)
    return np.linalg.cholesky(info).T


_UNIT = {}


def unit_noise(m: int):
    """``gtsam.noiseModel.Unit`` of dimension ``m`` (made once per dimension: whitened rows share it)."""
    unit = _UNIT.get(m)
    if unit is None:
        unit = _UNIT[m] = gtsam.noiseModel.Unit.Create(m)
    return unit


def linear(keys: Sequence[int], blocks: Sequence[np.ndarray], b: np.ndarray, R: np.ndarray | None = None,
           sigmas: np.ndarray | None = None, *, whitened: bool = False) -> gtsam.LinearContainerFactor:
    """Native factor for the linear error ``e(x) = Σ_i A_i x_i - b``.

    Whitening: either a square-root information matrix ``R`` (full
    covariance) or per-row ``sigmas`` (diagonal); the result has error
    ``½‖W e‖²`` exactly as a CustomFactor with the matching noise model.
    ``whitened=True``: ``blocks`` and ``b`` are already whitened (fast path
    for factors built many times from the same matrices).
    """
    b = np.asarray(b, dtype=float).reshape(-1)
    m = b.shape[0]
    if whitened:
        As, wb = blocks, b
    else:
        if R is not None:
            W = np.asarray(R, dtype=float)
        elif sigmas is not None:
            W = np.diag(1.0 / np.broadcast_to(np.asarray(sigmas, dtype=float), (m,)))
        else:
            W = np.eye(m)
        As = [W @ np.asarray(A, dtype=float) for A in blocks]
        wb = W @ b
    unit = unit_noise(m)
    keys = [int(k) for k in keys]
    if len(keys) == 1:
        jf = gtsam.JacobianFactor(keys[0], As[0], wb, unit)
    elif len(keys) == 2:
        jf = gtsam.JacobianFactor(keys[0], As[0], keys[1], As[1], wb, unit)
    elif len(keys) == 3:
        jf = gtsam.JacobianFactor(keys[0], As[0], keys[1], As[1], keys[2], As[2], wb, unit)
    else:  # pragma: no cover - no planner factor has more than three keys
        raise ValueError("linear factors with more than three keys are not supported")
    lin = gtsam.Values()
    for k, A in zip(keys, As):
        lin.insert(k, np.zeros(A.shape[1]))
    return gtsam.LinearContainerFactor(jf, lin)


def zero_values(keys, dim: int) -> gtsam.Values:
    """``gtsam.Values`` holding a zero vector of size ``dim`` for each of ``keys`` (a linearisation point at 0)."""
    v = gtsam.Values()
    z = np.zeros(int(dim))
    for k in keys:
        v.insert(int(k), z)
    return v


def linear_graph(factors, zero: gtsam.Values) -> gtsam.NonlinearFactorGraph:
    """Native factors of :func:`linear` (``whitened=True``) for many at once: ``factors`` is a sequence of
    ``(keys, blocks, b)``, ``zero`` a :func:`zero_values` holding at least their keys (shared, not copied per
    factor).  One C++ call wraps them all (``LinearContainerFactor.ConvertLinearGraph``): about a quarter of the
    cost of one :func:`linear` call each, what a replan's hundreds of relinearised hinges add up to."""
    gfg = gtsam.GaussianFactorGraph()
    for keys, As, b in factors:
        b = np.asarray(b, dtype=float).reshape(-1)
        unit = unit_noise(b.shape[0])
        if len(keys) == 1:
            gfg.add(gtsam.JacobianFactor(int(keys[0]), As[0], b, unit))
        elif len(keys) == 2:
            gfg.add(gtsam.JacobianFactor(int(keys[0]), As[0], int(keys[1]), As[1], b, unit))
        else:  # pragma: no cover - no hinge has more than two keys
            raise ValueError("linear_graph takes factors of one or two keys")
    return gtsam.LinearContainerFactor.ConvertLinearGraph(gfg, zero)
