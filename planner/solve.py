"""Optimiser loop: GTSAM's LM / Gauss–Newton / Dogleg iterated by hand.

Iterating with ``optimizer.iterate()`` (instead of ``optimize()``) is what
gives the planner a time budget, cancellation and a per-iteration progress
callback.  Both are checked *between* iterations (one iteration is
milliseconds for the problems tvf plans), so a cancel takes effect within
one iteration.

Convergence uses GTSAM's own rule (``gtsam.checkConvergence``: relative or
absolute decrease of the error below the tolerances, or the error below
``error_tolerance``).  Gauss–Newton and Dogleg may increase the error on a
step; the loop keeps the best values seen.  LM that cannot find a
decreasing step leaves the error unchanged, which counts as converged (a
local minimum at its damping limit).
"""
from __future__ import annotations

import threading
import time
from dataclasses import dataclass
from typing import Callable

import gtsam

__all__ = ["OPTIMIZERS", "Progress", "SolveOutcome", "optimize", "is_cancelled"]

OPTIMIZERS = ("levenberg_marquardt", "gauss_newton", "dogleg")


@dataclass(frozen=True, kw_only=True)
class Progress:
    """What the progress callback receives after each iteration."""

    iteration: int
    """[-] iterations done so far (1-based)."""
    error: float
    """[-] current total factor-graph error ½Σ‖whitened residual‖²."""
    elapsed_s: float
    """[s] wall time since the solve started."""
    lambda_: float | None = None
    """[-] LM damping after this iteration (None for other optimisers)."""


@dataclass(frozen=True, kw_only=True)
class SolveOutcome:
    values: gtsam.Values
    iterations: int
    initial_error: float
    final_error: float
    converged: bool
    stop: str
    """"converged", "max_iterations", "diverged" (Gauss–Newton step increased the error), "timed_out" or "cancelled"."""
    solve_time_s: float
    errors: tuple
    """error after each iteration."""


def is_cancelled(cancel) -> bool:
    """``cancel`` may be None, a ``threading.Event`` (or anything with ``is_set``) or a callable."""
    if cancel is None:
        return False
    if isinstance(cancel, threading.Event) or hasattr(cancel, "is_set"):
        return bool(cancel.is_set())
    return bool(cancel())


def _make(graph, initial, name: str, max_iterations: int, rel: float, abs_: float, err_tol: float,
          lm_lambda_initial: float, lm_diagonal_damping: bool):
    if name == "levenberg_marquardt":
        p = gtsam.LevenbergMarquardtParams()
        p.setlambdaInitial(lm_lambda_initial)
        p.setDiagonalDamping(lm_diagonal_damping)
        opt_cls = gtsam.LevenbergMarquardtOptimizer
    elif name == "gauss_newton":
        p = gtsam.GaussNewtonParams()
        opt_cls = gtsam.GaussNewtonOptimizer
    elif name == "dogleg":
        p = gtsam.DoglegParams()
        opt_cls = gtsam.DoglegOptimizer
    else:
        raise ValueError(f"optimizer must be one of {OPTIMIZERS}, got {name!r}")
    p.setMaxIterations(max_iterations)
    p.setRelativeErrorTol(rel)
    p.setAbsoluteErrorTol(abs_)
    p.setErrorTol(err_tol)
    return opt_cls(graph, initial, p), p


def optimize(graph, initial, *, optimizer: str = "levenberg_marquardt", max_iterations: int = 100,
             relative_tolerance: float = 1e-5, absolute_tolerance: float = 1e-5, error_tolerance: float = 0.0,
             time_budget_s: float | None = None, cancel=None,
             progress: Callable[[Progress], object] | None = None, lm_lambda_initial: float = 1e-3,
             lm_diagonal_damping: bool = True, max_stalls: int = 3) -> SolveOutcome:
    """Run the optimiser; never raises for an unsuccessful solve (see :class:`SolveOutcome`.stop).

    An iteration that does not lower the error is a *stall*: LM and Dogleg
    raise their damping / shrink their trust region internally and try again;
    after ``max_stalls`` consecutive stalls (or LM at its damping limit) the
    point is a local minimum and counts as converged.  For Gauss–Newton an
    increase ends the solve as "diverged" (best values kept).
    """
    t0 = time.perf_counter()
    opt, p = _make(graph, initial, optimizer, max_iterations, relative_tolerance, absolute_tolerance, error_tolerance,
                   lm_lambda_initial, lm_diagonal_damping)
    err0 = float(graph.error(initial))
    best_err, best_vals = err0, initial
    prev = err0
    errors = []
    stop = "max_iterations"
    converged = False
    if err0 <= error_tolerance:
        stop, converged = "converged", True
    it = 0
    stalls = 0
    is_lm = optimizer == "levenberg_marquardt"
    while not converged and it < max_iterations:
        if is_cancelled(cancel):
            stop = "cancelled"
            break
        if time_budget_s is not None and time.perf_counter() - t0 >= time_budget_s:
            stop = "timed_out"
            break
        opt.iterate()
        it += 1
        cur = float(opt.error())
        errors.append(cur)
        if cur < best_err:
            best_err, best_vals = cur, gtsam.Values(opt.values())  # a copy: values() refers into the optimiser
        if progress is not None:
            progress(Progress(iteration=it, error=cur, elapsed_s=time.perf_counter() - t0,
                              lambda_=float(opt.lambda_()) if is_lm else None))
        if cur < prev:
            stalls = 0
            if gtsam.checkConvergence(relative_tolerance, absolute_tolerance, error_tolerance, prev, cur):
                stop, converged = "converged", True
                break
            prev = cur
            continue
        if optimizer == "gauss_newton":
            stop, converged = ("converged", True) if cur == prev else ("diverged", False)
            break
        stalls += 1
        if stalls >= max_stalls or (is_lm and opt.lambda_() >= p.getlambdaUpperBound()):
            stop, converged = "converged", True  # no descent step left: a local minimum
            break
    return SolveOutcome(values=best_vals, iterations=it, initial_error=err0, final_error=best_err,
                        converged=converged, stop=stop, solve_time_s=time.perf_counter() - t0, errors=tuple(errors))
