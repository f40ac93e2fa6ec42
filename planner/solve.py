"""Optimiser loop: Levenberg–Marquardt / Gauss–Newton iterated in Python on GTSAM's linear algebra, or GTSAM's Dogleg.

Iterating by hand (instead of ``optimize()``) is what gives the planner a
time budget, cancellation and a per-iteration progress callback.  Both are
checked *between* iterations (one iteration is milliseconds for the problems
tvf plans), so a cancel takes effect within one iteration.

**Why LM and GN are not GTSAM's optimizer objects.**  GTSAM's Python
binding hands a ``CustomFactor`` callback the ``Values`` by reference only
when that ``Values`` is owned by Python; the ones a C++ optimiser evaluates
internally (its state, every trial point) are *copied* into every callback
(measured: ~0.2–0.3 µs per stored state per callback, so an iteration costs
O(callbacks × states), quadratic in the problem size).  :class:`_LM` is
GTSAM's ``LevenbergMarquardtOptimizer::iterate`` step for step (damped system
with the Hessian diagonal or the identity, the same λ policy, model fidelity
and stopping rules, COLAMD ordering, multifrontal Cholesky) with every
``Values`` owned by Python: ``graph.linearize`` / ``graph.error`` /
``retract`` are still GTSAM's, only the loop is Python.  Gauss–Newton is its
undamped step.  Dogleg keeps GTSAM's optimiser (and the copies).

Convergence uses GTSAM's own rule (``gtsam.checkConvergence``: relative or
absolute decrease of the error below the tolerances, or the error below
``error_tolerance``).  Gauss–Newton and Dogleg may increase the error on a
step; the loop keeps the best values seen.  LM that cannot find a
decreasing step leaves the error unchanged, which counts as converged (a
local minimum at its damping limit).

**Changing factor sets** (``rebuild``): a graph whose factor set depends on
the current values (the culled separation factors of
:class:`planner.graph.BuiltGraph`) passes ``rebuild(values) -> new graph or
None``; it is called before the first iteration and after every iteration.
When it returns a graph, the optimiser continues on it from the current
values, keeping LM's current λ (Dogleg: its trust radius).  If the new
graph's error at the current values differs from the old one's (the change
added a factor with non-zero cost), that iteration's accept/convergence
test was made on an incomplete cost: the best values restart from the
current ones and the iteration cannot end the solve.  :func:`optimize_built`
wires a ``BuiltGraph`` in.
"""
from __future__ import annotations

import threading
import time
from dataclasses import dataclass
from typing import Callable

import gtsam
import numpy as np

from . import keys as K

__all__ = ["OPTIMIZERS", "Progress", "SolveOutcome", "optimize", "optimize_built", "is_cancelled"]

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
    """error after each iteration (on the graph in use after that iteration's rebuild, if any)."""
    rebuilds: int = 0
    """times ``rebuild`` swapped the graph."""


def is_cancelled(cancel) -> bool:
    """``cancel`` may be None, a ``threading.Event`` (or anything with ``is_set``) or a callable."""
    if cancel is None:
        return False
    if isinstance(cancel, threading.Event) or hasattr(cancel, "is_set"):
        return bool(cancel.is_set())
    return bool(cancel())


_EPS = float(np.finfo(float).eps)


class _LM:
    """GTSAM's Levenberg–Marquardt (or, ``gauss_newton``, Gauss–Newton) iteration on Python-owned ``Values``.

    Mirrors ``LevenbergMarquardtOptimizer::iterate`` / ``tryLambda`` and
    ``LevenbergMarquardtState`` of GTSAM 4.3 with its default parameters
    (fixed λ factor 10, λ ∈ [0, 1e5], minimum model fidelity 1e-3, Hessian
    diagonal clamped to [1e-6, 1e32]).  Interface of the GTSAM optimisers
    that :func:`optimize` uses: ``iterate()``, ``error()``, ``values()``,
    ``lambda_()``; plus :meth:`set_graph`.
    """

    lambda_factor = 10.0
    lambda_upper = 1e5
    lambda_lower = 0.0
    min_model_fidelity = 1e-3
    min_diagonal, max_diagonal = 1e-6, 1e32

    def __init__(self, graph, initial, *, lambda_initial: float, diagonal_damping: bool, relative_tolerance: float,
                 gauss_newton: bool = False, prepare: Callable | None = None):
        self._lambda = float(lambda_initial)
        self.diagonal = bool(diagonal_damping)
        self.rel = float(relative_tolerance)
        self.gn = bool(gauss_newton)
        self._prepare = prepare if prepare is not None else (lambda values: None)
        self._values = initial
        keys = np.array(list(initial.keys()), dtype=np.int64)          # sorted, the column order of sparseJacobian_
        dims = initial.dims()
        self._keys = [int(k) for k in keys]
        self._dims = np.array([dims[k] for k in self._keys], dtype=np.int64)
        self._col_var = np.repeat(np.arange(len(keys)), self._dims)
        self._uniform = bool(len(self._dims) and np.all(self._dims == self._dims[0]))
        self._unit = {}
        self._damping_layout()
        self.set_graph(graph)

    def _unit_model(self, m: int):
        u = self._unit.get(m)
        if u is None:
            u = self._unit[m] = gtsam.noiseModel.Unit.Create(m)
        return u

    def _damping_layout(self) -> None:
        """Pair sorted keys (i, i+1) that are consecutive support states of one agent (planner.keys)."""
        ids = []
        for k in self._keys:
            try:
                ids.append(K.decode_state_key(k))
            except ValueError:
                ids.append(None)
        first, i, n = [], 0, len(ids)
        while i < n:
            if i + 1 < n and ids[i] is not None and ids[i + 1] is not None and ids[i][0] == ids[i + 1][0] \
                    and ids[i + 1][1] == ids[i][1] + 1:
                first.append(i)
                i += 2
            else:
                i += 1
        self._pair_first = np.array(first, dtype=np.int64)
        paired = np.zeros(n, dtype=bool)
        paired[self._pair_first] = True
        paired[self._pair_first + 1] = True
        self._single = np.flatnonzero(~paired)
        self._pair_k1 = [self._keys[i] for i in first]
        self._pair_k2 = [self._keys[i + 1] for i in first]
        self._single_k = [self._keys[i] for i in self._single]

    def set_graph(self, graph) -> None:
        """Continue on ``graph`` from the current values (λ kept)."""
        self.graph = graph
        self.ordering = graph.orderingCOLAMD()
        self._prepare(self._values)
        self._err = float(graph.error(self._values))

    def values(self):
        return self._values

    def error(self) -> float:
        return self._err

    def lambda_(self) -> float:
        return self._lambda

    def _sqrt_hessian_diagonal(self, lin) -> np.ndarray:
        if not self.diagonal:
            return np.ones(len(self._col_var))
        ijs = lin.sparseJacobian_()
        ncol = len(self._col_var)
        j = ijs[1].astype(np.int64) - 1                                  # 1-based; the last column is b
        keep = j < ncol
        d = np.bincount(j[keep], weights=ijs[2][keep] ** 2, minlength=ncol)
        return np.sqrt(np.clip(d, self.min_diagonal, self.max_diagonal))

    def _damping(self, s: np.ndarray) -> gtsam.GaussianFactorGraph:
        """GTSAM's damping priors ``√λ·diag(s)`` per variable; consecutive support states of one agent (which a GP
        prior couples anyway, so no fill) share one two-key factor with a block-diagonal A (the same Hessian
        contribution, ~30 % less Python-side construction)."""
        a = s * np.sqrt(self._lambda)
        g = gtsam.GaussianFactorGraph()
        if self._uniform:
            D = int(self._dims[0])
            a = a.reshape(-1, D)
            r = np.arange(D)
            f, k1, k2 = self._pair_first, self._pair_k1, self._pair_k2
            if len(f):
                A2 = np.zeros((len(f), 2, 2 * D, D))
                A2[:, 0, r, r] = a[f]
                A2[:, 1, D + r, r] = a[f + 1]
                u2, z2 = self._unit_model(2 * D), np.zeros(2 * D)
                for i, j, A in zip(k1, k2, A2):
                    g.push_back(gtsam.JacobianFactor(i, A[0], j, A[1], z2, u2))
            if len(self._single):
                A1 = np.zeros((len(self._single), D, D))
                A1[:, r, r] = a[self._single]
                u1, z1 = self._unit_model(D), np.zeros(D)
                for k, A in zip(self._single_k, A1):
                    g.push_back(gtsam.JacobianFactor(k, A, z1, u1))
            return g
        o = 0
        for k, D in zip(self._keys, self._dims):  # pragma: no cover - the planner's variables share one size
            g.push_back(gtsam.JacobianFactor(k, np.diag(a[o:o + D]), np.zeros(D), gtsam.noiseModel.Unit.Create(int(D))))
            o += D
        return g

    def iterate(self) -> None:
        self._prepare(self._values)
        lin = self.graph.linearize(self._values)
        if self.gn:
            delta = lin.optimize(self.ordering)
            self._values = self._values.retract(delta)
            self._prepare(self._values)
            self._err = float(self.graph.error(self._values))
            return
        s = self._sqrt_hessian_diagonal(lin)
        while not self._try_lambda(lin, s):
            pass

    def _try_lambda(self, lin, s) -> bool:
        success = stop = False
        damped = gtsam.GaussianFactorGraph()
        damped.push_back(lin)
        damped.push_back(self._damping(s))
        try:
            delta = damped.optimize(self.ordering)
            solved = True
        except RuntimeError:  # gtsam.IndeterminateSystemException
            solved = False
        if solved:
            old_lin = float(lin.error(gtsam.VectorValues.Zero(delta)))
            d_lin = old_lin - float(lin.error(delta))
            if d_lin >= 0:
                new_values = self._values.retract(delta)
                self._prepare(new_values)
                new_err = float(self.graph.error(new_values))
                d_cost = self._err - new_err
                if d_lin > _EPS * old_lin:
                    success = d_cost / d_lin > self.min_model_fidelity
                if abs(d_cost) < self.rel * self._err:
                    stop = True
        if success:
            self._lambda = max(self.lambda_lower, self._lambda / self.lambda_factor)
            self._values, self._err = new_values, new_err
            return True
        if not stop:
            self._lambda *= self.lambda_factor
            return self._lambda >= self.lambda_upper
        return True


class _Dogleg:
    """GTSAM's Dogleg optimiser behind the same interface (its trial points are copied into Python callbacks)."""

    def __init__(self, graph, initial, params):
        self.p = params
        self._opt = gtsam.DoglegOptimizer(graph, initial, params)

    def set_graph(self, graph) -> None:
        vals = gtsam.Values(self._opt.values())
        self.p.setDeltaInitial(float(self._opt.getDelta()))
        self._opt = gtsam.DoglegOptimizer(graph, vals, self.p)

    def iterate(self) -> None:
        self._opt.iterate()

    def error(self) -> float:
        return float(self._opt.error())

    def values(self):
        return self._opt.values()

    def lambda_(self):  # pragma: no cover - not an LM
        return None


def _make(graph, initial, name: str, max_iterations: int, rel: float, abs_: float, err_tol: float,
          lm_lambda_initial: float, lm_diagonal_damping: bool, prepare=None):
    if name in ("levenberg_marquardt", "gauss_newton"):
        return _LM(graph, initial, lambda_initial=lm_lambda_initial, diagonal_damping=lm_diagonal_damping,
                   relative_tolerance=rel, gauss_newton=name == "gauss_newton", prepare=prepare)
    if name != "dogleg":
        raise ValueError(f"optimizer must be one of {OPTIMIZERS}, got {name!r}")
    p = gtsam.DoglegParams()
    p.setMaxIterations(max_iterations)
    p.setRelativeErrorTol(rel)
    p.setAbsoluteErrorTol(abs_)
    p.setErrorTol(err_tol)
    return _Dogleg(graph, initial, p)


def optimize(graph, initial, *, optimizer: str = "levenberg_marquardt", max_iterations: int = 100,
             relative_tolerance: float = 1e-5, absolute_tolerance: float = 1e-5, error_tolerance: float = 0.0,
             time_budget_s: float | None = None, cancel=None,
             progress: Callable[[Progress], object] | None = None, lm_lambda_initial: float = 1e-3,
             lm_diagonal_damping: bool = True, max_stalls: int = 3,
             rebuild: Callable[[gtsam.Values], object] | None = None,
             prepare: Callable[[gtsam.Values], object] | None = None) -> SolveOutcome:
    """Run the optimiser; never raises for an unsuccessful solve (see :class:`SolveOutcome`.stop).

    An iteration that does not lower the error is a *stall*: LM and Dogleg
    raise their damping / shrink their trust region internally and try again;
    after ``max_stalls`` consecutive stalls (or LM at its damping limit) the
    point is a local minimum and counts as converged.  For Gauss–Newton an
    increase ends the solve as "diverged" (best values kept).  ``rebuild``:
    see the module doc (None: the graph is fixed).  ``prepare(values)``:
    called (LM, Gauss–Newton) before the graph is evaluated at an iterate the
    optimiser owns and will not mutate (:meth:`planner.graph.BuiltGraph.prepare`
    evaluates the batched factors there once).
    """
    t0 = time.perf_counter()
    is_lm = optimizer == "levenberg_marquardt"
    rebuilds = 0
    if rebuild is not None:
        g2 = rebuild(initial)
        if g2 is not None:
            graph, rebuilds = g2, 1
    opt = _make(graph, initial, optimizer, max_iterations, relative_tolerance, absolute_tolerance, error_tolerance,
                lm_lambda_initial, lm_diagonal_damping, prepare)
    err0 = float(opt.error())
    best_err, best_vals = err0, initial
    prev = err0
    errors = []
    stop = "max_iterations"
    converged = False
    if err0 <= error_tolerance:
        stop, converged = "converged", True
    it = 0
    stalls = 0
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
        cost_changed = False
        if rebuild is not None:
            g2 = rebuild(opt.values())
            if g2 is not None:
                rebuilds += 1
                opt.set_graph(g2)
                new = float(opt.error())
                cost_changed = abs(new - cur) > 1e-12 * max(1.0, abs(cur))
                cur = new
        errors.append(cur)
        if cost_changed:  # the last step was judged on an incomplete cost: restart the bookkeeping here
            best_err, best_vals = cur, gtsam.Values(opt.values())
            prev, stalls = cur, 0
        elif cur < best_err:
            best_err, best_vals = cur, gtsam.Values(opt.values())  # a copy: the optimiser may reuse its values
        if progress is not None:
            progress(Progress(iteration=it, error=cur, elapsed_s=time.perf_counter() - t0,
                              lambda_=float(opt.lambda_()) if is_lm else None))
        if cost_changed:
            continue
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
        if stalls >= max_stalls or (is_lm and opt.lambda_() >= _LM.lambda_upper):
            stop, converged = "converged", True  # no descent step left: a local minimum
            break
    return SolveOutcome(values=best_vals, iterations=it, initial_error=err0, final_error=best_err,
                        converged=converged, stop=stop, solve_time_s=time.perf_counter() - t0, errors=tuple(errors),
                        rebuilds=rebuilds)


def optimize_built(built, **kw) -> SolveOutcome:
    """:func:`optimize` on a :class:`planner.graph.BuiltGraph`, keeping its culled separation factors up to date.

    Same keywords as :func:`optimize` (except ``rebuild`` and ``prepare``);
    ``built.graph`` is the final graph afterwards.  Equivalent to
    ``optimize(built.graph, built.initial, rebuild=built.rebuild, prepare=built.prepare, **kw)``.
    """
    try:  # a private copy: the optimiser trusts the Values it iterates on not to change under it
        return optimize(built.graph, gtsam.Values(built.initial), rebuild=built.rebuild, prepare=built.prepare, **kw)
    finally:
        built.prepare(None)
