"""Obstacle cost on the signed distance field, at support states and GP-interpolated points.

For one agent, a *check point* is a time ``τ`` in an interval ``[t_k, t_{k+1}]``
whose position is a fixed linear function of the interval's two support
states (GP interpolation, :mod:`planner.gp`).  Because Λ and Ψ are
Kronecker products with the identity, the position rows need only four
numbers per ``τ`` (the *coefficients* ``c = (λ_pp, λ_pv, ψ_pp, ψ_pv)``, the
position rows of the one-axis Λ(τ), Ψ(τ)):

    p(τ) = λ_pp p_k + λ_pv v_k + ψ_pp p_{k+1} + ψ_pv v_{k+1}

(``τ = 0`` is the support state itself: ``c = (1, 0, 0, 0)``).  For each body
sphere ``s`` (centre offset ``o_s`` in the world frame — the state has no
heading — and radius ``r_s``) the clearance is ``d = sdf(p_xy + o_s) - r_s``
and the hinge error (GPMP2)

    h = ε - d   if d < ε,   else 0

with isotropic Gaussian noise ``σ_obs``.  Only the horizontal components
``(x, y)`` of ``p`` reach the 2-D SDF (a 3-D agent sees obstacles as
infinitely tall prisms).  The Jacobian of the hinge w.r.t. ``p_xy`` is
``-∇sdf`` (the exact gradient of the bilinear SDF); w.r.t. the states it is
that times the coefficients: ``∂h/∂x_k = [λ_pp (-∇sdf), λ_pv (-∇sdf)]`` (zero
on z components), ``∂h/∂x_{k+1} = [ψ_pp (-∇sdf), ψ_pv (-∇sdf)]``.  At ``d = ε``
exactly the one-sided value 0 is used.

:func:`obstacle_error` evaluates any number of check points and spheres at
once, with optional leading batch axes, so the planner can put all checks of
one interval into one factor, all intervals of all agents into one numpy
pass (``batched`` mode), or, as the slow baseline, one factor per check
point (``naive``).  Everything is elementwise broadcasting (no small batched
matrix products, which numpy runs slowly).
"""
from __future__ import annotations

import functools

import numpy as np

from .. import gp

__all__ = ["check_coefficients", "check_times", "interpolate_positions", "hinge", "obstacle_error"]


def check_coefficients(dt: float, check_inter: int, *, include_end: bool = False):
    """``(tau, coef)`` for one interval: ``τ = 0, Δt/(m+1), …, mΔt/(m+1)`` (``m = check_inter``),
    plus ``Δt`` when ``include_end``; ``coef (T, 4) = (λ_pp, λ_pv, ψ_pp, ψ_pv)`` from :func:`planner.gp.interpolation`.
    Read-only arrays, cached per (Δt, m, include_end): a graph, its layout and its replans ask for the same ones."""
    return _check_coefficients(float(dt), int(check_inter), bool(include_end))


@functools.lru_cache(maxsize=256)
def _check_coefficients(dt: float, check_inter: int, include_end: bool):
    m = check_inter
    tau = np.arange(m + 1) * (dt / (m + 1))
    if include_end:
        tau = np.append(tau, dt)
    lam, psi = gp.interpolation(dt, tau, 1.0)          # one axis: (T, 2, 2)
    coef = np.stack([lam[:, 0, 0], lam[:, 0, 1], psi[:, 0, 0], psi[:, 0, 1]], axis=1)
    coef.setflags(write=False)
    tau.setflags(write=False)
    return tau, coef


def check_times(t0: float, dt: float, k0: int, n: int, T: int) -> np.ndarray:
    """(n, T) [s] times of the check points of intervals ``k0 … k0 + n - 1`` of a graph whose support k is at
    ``t0 + k·dt``: check point j at ``τ_j = jΔt/T`` into its interval (:func:`check_coefficients`, T = m + 1)."""
    return (t0 + (k0 + np.arange(n)) * dt)[:, None] + np.arange(T)[None, :] * (dt / T)


def interpolate_positions(x0, x1, coef):
    """Positions ``(..., C, dim)`` at check points from end states ``x0, x1`` (``(..., 1 or C, D)`` or ``(D,)``)."""
    x0 = np.asarray(x0, dtype=float)
    x1 = np.asarray(x1, dtype=float)
    dim = x0.shape[-1] // 2
    if x0.ndim == 1:
        x0, x1 = x0[None], x1[None]
    if x0.shape[-2] == 1 and x1.shape[-2] == 1:
        # one state pair per interval: the check points innermost, (..., dim, C), returned as a (..., C, dim) view —
        # numpy's broadcast loops cost per run of the last axis, and a (..., C, dim) layout has runs of dim (2× slower)
        a, b = x0[..., 0, :, None], x1[..., 0, :, None]                  # (..., D, 1)
        q = coef[:, 0] * a[..., :dim, :] + coef[:, 1] * a[..., dim:, :] + coef[:, 2] * b[..., :dim, :] \
            + coef[:, 3] * b[..., dim:, :]
        return np.swapaxes(q, -1, -2)
    c = coef[:, :, None]                                 # (C, 4, 1)
    return (c[:, 0] * x0[..., :dim] + c[:, 1] * x0[..., dim:]
            + c[:, 2] * x1[..., :dim] + c[:, 3] * x1[..., dim:])


def hinge(points_xy, sdf, offsets, radii, eps: float, *, times=None, movers=()):
    """Sphere hinge errors ``e (..., S)`` and ``G = ∂e/∂p (..., S, 2)`` at centre positions ``(..., 2)``.

    ``offsets (..., S, 2)`` and ``radii (..., S)`` broadcast against the points' leading axes.  ``movers``
    (:class:`maps.moving.PredictedDisc`): space-time obstacles too, each point against them at its ``times``
    (broadcasting against the points' leading axes) — the nearer of the field and the discs counts.
    """
    centres = points_xy[..., None, :] + offsets
    shp = centres.shape
    d, g = sdf.distance_and_gradient(centres.reshape(-1, 2))
    if movers:
        from maps.moving import with_discs

        tt = np.broadcast_to(np.asarray(times, dtype=float)[..., None], shp[:-1]).reshape(-1)
        d, g = with_discs(d, g, centres.reshape(-1, 2), tt, movers)
    dist = d.reshape(shp[:-1]) - radii
    active = dist < eps
    e = np.where(active, eps - dist, 0.0)
    G = g.reshape(shp)
    G *= np.where(active, -1.0, 0.0)[..., None]
    return e, G


def _state_jacobians(G, coef, D: int):
    """Spread ``G (..., C, S, 2)`` into ``J0, J1 (..., C, S, D)`` with the check coefficients."""
    dim = D // 2
    c = coef[:, None, None, :]                           # (C, 1, 1, 4)
    J0 = np.zeros(G.shape[:-1] + (D,))
    J1 = np.zeros_like(J0)
    J0[..., 0:2] = c[..., 0] * G
    J0[..., dim:dim + 2] = c[..., 1] * G
    J1[..., 0:2] = c[..., 2] * G
    J1[..., dim:dim + 2] = c[..., 3] * G
    return J0, J1


def obstacle_error(x0, x1, coef, sdf, offsets, radii, eps: float, *, jac: bool = True):
    """Hinge errors and Jacobians at check points.

    Shapes (``...`` = optional batch axes, ``C`` check points, ``S`` spheres,
    ``D = 2·dim``): ``x0, x1`` ``(..., 1 or C, D)`` or ``(D,)`` (one
    interval); ``coef (C, 4)`` (:func:`check_coefficients`); ``offsets``
    ``(S, 2)`` or broadcastable ``(..., 1, S, 2)``; ``radii`` ``(S,)`` or
    ``(..., 1, S)``.  Returns ``e (..., C, S)`` and, when ``jac``,
    ``J0, J1 (..., C, S, D)`` (derivatives w.r.t. ``x0`` and ``x1``;
    ``None`` otherwise).
    """
    x0 = np.asarray(x0, dtype=float)
    D = x0.shape[-1]
    p = interpolate_positions(x0, x1, coef)
    e, G = hinge(p[..., :2], sdf, offsets, radii, eps)
    if not jac:
        return e, None, None
    J0, J1 = _state_jacobians(G, coef, D)
    return e, J0, J1
