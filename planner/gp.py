"""Gaussian-process motion prior of GPMP2 (constant velocity / white noise on acceleration).

Pure numpy.  State layout (GPMP2's convention): ``x = [p; v]`` with ``p, v``
in R^dim, so a state has ``2·dim`` entries, positions first.

The prior is the linear time-invariant SDE ``ẍ = w(t)``, ``w ~ GP(0, Qc δ(t-t'))``
with power-spectral density ``Qc`` (a ``dim × dim`` symmetric positive
definite matrix, units m²/s³).  Between two times ``Δt`` apart:

* :func:`transition`  ``Φ(Δt) = [[I, Δt I], [0, I]]``,
* :func:`process_covariance`
  ``Q(Δt) = [[Δt³/3 Qc, Δt²/2 Qc], [Δt²/2 Qc, Δt Qc]]``,
* :func:`interpolation` at ``τ ∈ [0, Δt]``:
  ``x(τ) = Λ(τ) x_k + Ψ(τ) x_{k+1}`` with
  ``Ψ = Q(τ) Φ(Δt-τ)ᵀ Q(Δt)⁻¹`` and ``Λ = Φ(τ) - Ψ Φ(Δt)``.

**How ``Qc`` is given** (the same for every function here):

* a ``(dim, dim)`` matrix: used as is (must be symmetric positive definite);
* a ``(dim,)`` vector: the diagonal of ``Qc``;
* a scalar ``q``: ``q · I``; the dimension is ``dim`` if the keyword is given,
  else 1 (so ``process_covariance(dt, 2.0)`` is the 2×2 one-axis matrix and
  ``process_covariance(dt, 2.0, dim=2)`` the 4×4 planar one).

Λ and Ψ do not depend on Qc at all (Qc cancels in ``Q(τ) … Q(Δt)⁻¹`` because
every block of Q is a scalar multiple of Qc), so :func:`interpolation` only
uses ``Qc`` for its dimension and validation; the posterior mean between two
support states is the cubic Hermite curve through their positions and
velocities.  ``τ`` may be an array: the results are then stacked along a
leading axis.
"""
from __future__ import annotations

import functools
import numbers

import numpy as np

from maps.validate import positive

from .errors import InvalidParameterError

__all__ = ["transition", "process_covariance", "interpolation"]


def _check_dt(dt, name: str = "dt", *, allow_zero: bool = False) -> float:
    return positive(name, dt, allow_zero=allow_zero, unit=" of seconds", error=InvalidParameterError)


def _qc_matrix(Qc, dim: int | None) -> np.ndarray:
    """Normalise Qc (scalar / diagonal / matrix) to a validated (dim, dim) SPD matrix."""
    if isinstance(Qc, numbers.Number) or np.ndim(Qc) == 0:
        q = float(Qc)
        if not np.isfinite(q) or q <= 0:
            raise InvalidParameterError(f"Qc must be a positive finite power spectral density [m²/s³], got {Qc!r}")
        d = 1 if dim is None else int(dim)
        return q * np.eye(d)
    a = np.asarray(Qc, dtype=float)
    if a.ndim == 1:
        a = np.diag(a)
    if a.ndim != 2 or a.shape[0] != a.shape[1] or a.shape[0] < 1:
        raise InvalidParameterError(f"Qc must be a scalar, a (dim,) diagonal or a (dim, dim) matrix, got shape {a.shape}")
    if dim is not None and a.shape[0] != int(dim):
        raise InvalidParameterError(f"Qc has dimension {a.shape[0]} but dim={dim} was requested")
    if not np.all(np.isfinite(a)):
        raise InvalidParameterError("Qc must be finite (found NaN or inf)")
    if not np.allclose(a, a.T, rtol=1e-12, atol=1e-12 * max(1.0, float(np.abs(a).max()))):
        raise InvalidParameterError("Qc must be symmetric")
    if np.linalg.eigvalsh(a).min() <= 0:
        raise InvalidParameterError("Qc must be positive definite (all eigenvalues > 0)")
    return a


def _check_dim(dim) -> int:
    if isinstance(dim, bool) or not isinstance(dim, numbers.Integral) or dim < 1:
        raise InvalidParameterError(f"dim must be a positive integer (2 planar, 3 spatial), got {dim!r}")
    return int(dim)


def transition(dt, dim) -> np.ndarray:
    """State transition ``Φ(Δt) = [[I, Δt I], [0, I]]``, shape ``(2·dim, 2·dim)``.

    ``dt`` [s] ≥ 0 is the time step (Φ(0) = I); ``dim`` the position dimension.
    """
    d = _check_dim(dim)
    t = _check_dt(dt, allow_zero=True)
    phi = np.eye(2 * d)
    phi[:d, d:] = t * np.eye(d)
    return phi


def process_covariance(dt, Qc, *, dim: int | None = None) -> np.ndarray:
    """Process noise covariance ``Q(Δt)`` of the constant-velocity prior, ``(2·dim, 2·dim)``.

    ``Q = [[Δt³/3 Qc, Δt²/2 Qc], [Δt²/2 Qc, Δt Qc]]`` for ``dt`` [s] ≥ 0 (Q(0) = 0);
    see the module doc for how ``Qc`` [m²/s³] and ``dim`` are given.
    """
    t = _check_dt(dt, allow_zero=True)
    qc = _qc_matrix(Qc, None if dim is None else _check_dim(dim))
    q1 = np.array([[t**3 / 3.0, t**2 / 2.0], [t**2 / 2.0, t]])
    return np.kron(q1, qc)


def _interp_1d(dt: float, tau: np.ndarray):
    """One-axis Λ(τ), Ψ(τ) and their τ-derivatives for an array of τ: four (M, 2, 2) arrays.

    Ψ(τ) = Q1(τ) Φ1(Δt-τ)ᵀ Q1(Δt)⁻¹ and Λ(τ) = Φ1(τ) - Ψ(τ) Φ1(Δt) multiply out to the cubic Hermite basis in
    s = τ/Δt (position row) and its τ-derivative (velocity row); written element by element, as the matrix
    products cost ~10× more for the few τ a trajectory is sampled at (``tests/planner/test_gp.py`` checks them
    against the definition)."""
    s, s2, s3, h, l01, p01 = _hermite(dt, tau)
    M = s.shape[0]
    lam, psi = np.empty((M, 2, 2)), np.empty((M, 2, 2))
    dlam, dpsi = np.empty((M, 2, 2)), np.empty((M, 2, 2))
    dh = (6.0 * s - 6.0 * s2) / dt                # its τ-derivative
    ddh = (6.0 - 12.0 * s) / (dt * dt)
    psi[:, 0, 0] = h
    psi[:, 0, 1] = p01
    psi[:, 1, 0] = dh
    psi[:, 1, 1] = 3.0 * s2 - 2.0 * s
    lam[:, 0, 0] = 1.0 - h
    lam[:, 0, 1] = l01
    lam[:, 1, 0] = -dh
    lam[:, 1, 1] = 1.0 - 4.0 * s + 3.0 * s2
    dpsi[:, 0, :] = psi[:, 1, :]
    dpsi[:, 1, 0] = ddh
    dpsi[:, 1, 1] = (6.0 * s - 2.0) / dt
    dlam[:, 0, :] = lam[:, 1, :]
    dlam[:, 1, 0] = -ddh
    dlam[:, 1, 1] = (6.0 * s - 4.0) / dt
    return lam, psi, dlam, dpsi


def _hermite(dt: float, tau) -> tuple:
    """``(s, s², s³, h01, h10·Δt, h11·Δt)`` at ``s = τ/Δt``: the position row of Λ(τ) is ``[1 - h01, h10·Δt]``, of Ψ(τ)
    ``[h01, h11·Δt]`` (:func:`_interp_1d`)."""
    s = np.asarray(tau, dtype=float) / dt
    s2 = s * s
    s3 = s2 * s
    h = 3.0 * s2 - 2.0 * s3                       # Hermite h01 (position of x_{k+1})
    return s, s2, s3, h, (s - 2.0 * s2 + s3) * dt, (s3 - s2) * dt   # h10·Δt, h11·Δt (velocities of x_k, x_{k+1})


@functools.lru_cache(maxsize=64)
def position_basis(dt: float, m: int) -> tuple:
    """``(λ0, λ1, ψ0, ψ1)`` (m,) each: the position row of Λ(τ) and Ψ(τ) at ``τ = j·Δt/m``, j = 0 … m-1 — a
    position there is ``λ0 p_k + λ1 v_k + ψ0 p_{k+1} + ψ1 v_{k+1}`` (dense sampling: no velocity rows, and the τ
    valid by construction).  Made once per (Δt, m) — a replan's checks sample the same plan again and again —
    and read-only."""
    _, _, _, h, l01, p01 = _hermite(dt, np.arange(m) * (dt / m))
    out = (1.0 - h, l01, h, p01)
    for a in out:
        a.setflags(write=False)
    return out


def _check_tau(dt: float, tau) -> np.ndarray:
    a = np.asarray(tau, dtype=float)
    if not np.all(np.isfinite(a)):
        raise InvalidParameterError(f"tau must be finite, got {tau!r}")
    tol = 1e-12 * dt
    if np.any(a < -tol) or np.any(a > dt + tol):
        raise InvalidParameterError(f"tau must lie in [0, dt] = [0, {dt}] s, got {tau!r}")
    return np.clip(a, 0.0, dt)


def interpolation(dt, tau, Qc, *, dim: int | None = None) -> tuple[np.ndarray, np.ndarray]:
    """GP interpolation matrices ``(Λ(τ), Ψ(τ))`` so that ``x(τ) = Λ x_k + Ψ x_{k+1}``.

    ``dt`` [s] interval length, ``tau`` [s] in ``[0, dt]`` (scalar, or an
    array: results get a leading axis of the same shape), ``Qc`` as in the
    module doc (it fixes ``dim``).  Each matrix is ``(2·dim, 2·dim)``.
    Endpoints: ``Λ(0) = I, Ψ(0) = 0`` and ``Λ(Δt) = 0, Ψ(Δt) = I``.
    """
    t = _check_dt(dt)
    qc = _qc_matrix(Qc, None if dim is None else _check_dim(dim))
    d = qc.shape[0]
    a = _check_tau(t, tau)
    lam1, psi1, _, _ = _interp_1d(t, a.reshape(-1))
    eye = np.eye(d)
    lam = np.einsum("mij,kl->mikjl", lam1, eye).reshape(-1, 2 * d, 2 * d)
    psi = np.einsum("mij,kl->mikjl", psi1, eye).reshape(-1, 2 * d, 2 * d)
    shape = a.shape + (2 * d, 2 * d)
    return lam.reshape(shape), psi.reshape(shape)


def _interpolation_rates(dt: float, tau):
    """One-axis (Λ, Ψ, dΛ/dτ, dΨ/dτ) for an array of τ, each (M, 2, 2).  Internal (trajectory sampling).

    The full matrices are ``kron(·, I_dim)`` of these, so callers apply them
    blockwise to ``[p; v]`` without building the ``2·dim`` matrices."""
    t = _check_dt(dt)
    a = _check_tau(t, tau).reshape(-1)
    return _interp_1d(t, a)
