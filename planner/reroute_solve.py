"""The reroute's own solver: Gauss–Newton on the plan from the switch, each step one banded least-squares solve.

A reroute (:meth:`planner.replan.IncrementalPlanner._reroute`) starts a new homotopy class from the switch: every
hinge is linearised anew at the route's seed and nothing of the old plan's factorisation can be reused.  iSAM2 then
only adds cost: its graph must be built (or grown) factor object by factor object through pybind, and each update
goes through GTSAM's factor and ``Values`` machinery.  Here the same problem is solved in numpy:

* the variables are the states of the supports after the switch (the switch state is fixed: the graph's switch
  prior holds it to 0.1 mm), ordered support-major, so the normal equations ``JᵀJ δ = Jᵀr`` are banded with
  half-bandwidth ``2·A·D - 1`` (every term couples the states of at most two consecutive supports: GP prior,
  obstacle and separation hinges per interval, formation and speed per support) — LAPACK's banded Cholesky
  (``scipy.linalg.solveh_banded``) solves a step in O(supports);
* the rows are the factors' own whitened rows: the GP prior's blocks, :func:`planner.graph.formation_blocks`,
  the goal prior's :func:`planner.factors.priors.state_prior_rows`, the hinges of
  :class:`planner.hinge_terms.HingeTerms` (``obstacle_blocks``, ``end_block``, ``speed_blocks``) and
  :func:`planner.graph.separation_errors`, the separation windows culled at the seed as
  :func:`planner.graph.build_graph` culls them;
* each step linearises every hinge at the current estimate: the active ones, and those that had rows at the step
  before while within the sticky band beyond ε (the band of :meth:`HingeTerms.relinearise`, which also keeps a
  linearisation until its states move more than its threshold: here every row is made anew, so the iterates
  differ from iSAM2's by millimetres — 1.2 mm on the closed-gap test, 2 mm with three agents and a mover);
  then the same backtracking line search on the true cost and the same settle and stuck rules as the iSAM2
  updates.

The graph :meth:`IncrementalPlanner.prepare` builds is made at the solution (its check points and separation
windows chosen there, as every graph is made at the plan it holds); until then the planner's trajectories are
the new plan's, its graph and states the old plan's, as after a batch fallback.

"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy import linalg

from .factors.obstacle import check_coefficients
from .factors.priors import state_prior_rows
from .graph import (_edge_deltas, auto_pair_group, check_positions, formation_blocks, make_layout,
                    pair_window_distances, separation_errors, windows)
from .hinge_terms import HingeTerms

__all__ = ["Rows", "RerouteSolve", "banded_step", "normal_equations"]


@dataclass(frozen=True)
class Rows:
    """Whitened linear rows ``Σ_j B_j x_j - b`` of R terms on K states each: ``ak`` (R, K, 2) the (agent, support)
    of every state, ``B`` (R, K, m, D), ``b`` (R, m)."""

    ak: np.ndarray
    B: np.ndarray
    b: np.ndarray

    def residual(self, X: np.ndarray) -> np.ndarray:
        """(R, m) the rows at the states ``X`` (A, n, D)."""
        return np.einsum("rkmd,rkd->rm", self.B, X[self.ak[..., 0], self.ak[..., 1]]) - self.b

    def cost(self, X: np.ndarray) -> float:
        r = self.residual(X)
        return 0.5 * float(np.sum(r * r))

    @staticmethod
    def stack(kinds: list) -> "Rows":
        """One :class:`Rows` of several: blocks padded with zero rows and zero blocks on (agent 0, support 0) to the
        most keys and rows of any (they add nothing to a cost or to normal equations; one numpy pass instead of one
        per kind)."""
        kinds = [R for R in kinds if R.B.shape[0]]
        K = max(R.B.shape[1] for R in kinds)
        m = max(R.B.shape[2] for R in kinds)
        D = kinds[0].B.shape[3]
        ak = np.zeros((sum(R.B.shape[0] for R in kinds), K, 2), dtype=np.int64)
        B = np.zeros((len(ak), K, m, D))
        b = np.zeros((len(ak), m))
        r = 0
        for R in kinds:
            n, k, mm, _ = R.B.shape
            ak[r:r + n, :k], B[r:r + n, :k, :mm], b[r:r + n, :mm] = R.ak, R.B, R.b
            r += n
        return Rows(ak, B, b)


def _pairs_of(ak0: np.ndarray, ak1: np.ndarray, B0: np.ndarray, B1: np.ndarray, b: np.ndarray) -> Rows:
    """Rows on two states each, from (R, 2) index arrays and (R, m, D) blocks."""
    return Rows(np.stack([ak0, ak1], axis=1), np.stack([B0, B1], axis=1), b)


def normal_equations(kinds: list, X: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(ab, g)``: the normal equations ``H x = g`` of ``Σ ‖rows‖²`` over ``kinds`` (:class:`Rows`) in the states of
    the supports ≥ 1 (support 0 fixed at ``X[:, 0]``: its part of a row moves to the right-hand side), ordered
    support-major, ``H`` in LAPACK's banded storage of both triangles (``ab[u + i - j, j] = H[i, j]``,
    ``u = 2·A·D - 1``: every row couples states of at most two consecutive supports; rows ``0 … u`` are the upper
    band ``scipy.linalg.solveh_banded`` takes).  Summed per row block (``Bᵢᵀ Bⱼ``) with ``numpy.bincount``, no
    sparse matrix and no masks (a fixed state's blocks are zeroed and indexed as a free state of its row): normal
    equations add, so those of fixed rows are made once."""
    A, n, D = X.shape
    nu, u = (n - 1) * A * D, 2 * A * D - 1
    ab = np.zeros((2 * u + 1) * nu)
    g = np.zeros(nu)
    dd = np.arange(D)
    for R in kinds:
        Rn, K, m, _ = R.B.shape
        if Rn == 0:
            continue
        a, k = R.ak[..., 0], R.ak[..., 1]
        free = k >= 1
        y = R.b
        if not free.all():
            y = y - np.einsum("rkmd,rkd->rm", R.B * (~free)[..., None, None], X[a, k])
        Bf = R.B * free[..., None, None]
        # a fixed state's zero blocks go to a free state's place of the same row: indices in the band, weights 0
        colf = ((k - 1) * A + a) * D                                            # (R, K)
        first = np.maximum(colf[np.arange(Rn), np.argmax(free, axis=1)], 0)
        col = np.where(free, colf, first[:, None])
        if K > 1:
            span = np.where(free, col, -nu).max(axis=1) - np.where(free, col, nu).min(axis=1)
            if int(span.max()) + D - 1 > u:
                raise ValueError("a row couples states more than one support apart: the normal equations are not "
                                 "banded")
        c = col[:, :, None] + dd                                                # (R, K, D)
        idx = (u + c[:, :, None, :, None] - c[:, None, :, None, :]) * nu + c[:, None, :, None, :]
        ab += np.bincount(idx.reshape(-1), weights=np.einsum("rkmd,rlme->rklde", Bf, Bf).reshape(-1),
                          minlength=ab.size)
        g += np.bincount(c.reshape(-1), weights=np.einsum("rkmd,rm->rkd", Bf, y).reshape(-1), minlength=nu)
    return ab.reshape(2 * u + 1, nu), g


def banded_step(normal: tuple, X: np.ndarray) -> np.ndarray:
    """The states solving the normal equations ``normal`` (:func:`normal_equations`, summed over every row): support
    0 as in ``X``, the others from one banded Cholesky solve.  Raises ``numpy.linalg.LinAlgError`` when they are
    not positive definite (a state no row fixes)."""
    A, n, D = X.shape
    u = 2 * A * D - 1
    x = linalg.solveh_banded(normal[0][:u + 1], normal[1], check_finite=False)
    out = X.copy()
    out[:, 1:] = x.reshape(n - 1, A, D).transpose(1, 0, 2)
    return out


class RerouteSolve:
    """The plan from the switch on a reroute's seed (module docstring).

    ``seed`` (A, n, D): the states at the graph's support spacing ``dt``, the first the switch states; ``problem``:
    the plan's problem from the switch (its agents, formation and parameters: those
    :meth:`IncrementalPlanner._start` will build the graph of); ``spheres``: ``(offsets, radii, n_spheres)`` of
    :func:`planner.graph._spheres`; ``gp_blocks``: :func:`planner.factors.gp_prior.gp_prior_blocks` at ``dt``;
    ``pairs``, ``radius_sum``, ``cull_margin``: the separation pairs (:func:`planner.graph.separation_pairs`) and
    the culling margin; ``movers`` (plan clock) with ``t0`` the switch time on it.
    """

    def __init__(self, problem, seed: np.ndarray, dt: float, sdf, *, spheres, gp_blocks, pairs, radius_sum,
                 cull_margin: float, threshold: float, check_inter: int, movers=(), t0: float = 0.0):
        p = problem.params
        A, n, D = seed.shape
        dim = D // 2
        self.p, self.sdf, self.A, self.n, self.D = p, sdf, A, n, D
        self.layout = L = make_layout(A, n, dim, dt, check_inter)
        self.coef = check_coefficients(dt, check_inter)[1]
        vmax = [ag.v_max if (p.velocity_limit and ag.v_max is not None) else np.inf for ag in problem.agents]
        self.terms = HingeTerms(L, *spheres, self.coef, eps=p.epsilon, sigma_obs=p.sigma_obs, v_max=vmax,
                                sigma_velocity=p.sigma_velocity, threshold=threshold)
        self.terms.set_movers(tuple(movers), t0)
        # ---- the fixed rows: GP prior of every interval, formation of the interior supports, goal prior
        A0, A1, b0 = gp_blocks
        a_i, k_i = np.repeat(np.arange(A), n - 1), np.tile(np.arange(n - 1), A)
        R = len(a_i)
        fixed = [_pairs_of(np.column_stack([a_i, k_i]), np.column_stack([a_i, k_i + 1]),
                                np.broadcast_to(A0, (R,) + A0.shape), np.broadcast_to(A1, (R,) + A1.shape),
                                np.broadcast_to(b0, (R, len(b0))))]
        if p.use_formation and n > 2:
            ids = {ag.id: i for i, ag in enumerate(problem.agents)}
            for e in problem.formation:
                a, b = ids[e.a], ids[e.b]
                delta = _edge_deltas(e, n, dim)
                wt = np.ones(n) if getattr(e, "weight", None) is None else np.asarray(e.weight, dtype=float)
                ks = np.array([k for k in range(1, n - 1) if wt[k] >= 1e-3], dtype=np.int64)  # build_graph's rule
                if not len(ks):
                    continue
                S, rhs = formation_blocks(dim, np.asarray(delta, dtype=float)[ks], p.sigma_formation, wt[ks])
                fixed.append(_pairs_of(np.column_stack([np.full(len(ks), a), ks]),
                                       np.column_stack([np.full(len(ks), b), ks]), S, -S, rhs))
        goal = [state_prior_rows(0, ag.goal, ag.goal_velocity, p.sigma_goal, p.sigma_goal_velocity, dim)
                for ag in problem.agents]
        fixed.append(Rows(np.column_stack([np.arange(A), np.full(A, n - 1)])[:, None],
                          np.stack([g[1][0] for g in goal])[:, None], np.stack([g[2] for g in goal])))
        # ---- separation hinges: the pair windows within reach of the seed (build_graph's culling rule)
        self.sep_ak = np.zeros((0, 4, 2), dtype=np.int64)
        self.sep_rsum = np.zeros(0)
        if len(pairs):
            pw = windows(n - 1, auto_pair_group(n - 1))
            Pc, Pe = check_positions(seed, self.coef)
            add = np.asarray(radius_sum, dtype=float) + p.separation_epsilon + cull_margin
            d = pair_window_distances(Pc, Pe, pairs, pw, add + cull_margin)
            items = [(int(pairs[q][0]), int(pairs[q][1]), k, float(radius_sum[q]))
                     for q, w in np.argwhere(d < add[:, None]) for k in range(int(pw[w][0]), int(pw[w][1]))]
            if items:
                it = np.array([(a, b, k) for a, b, k, _ in items], dtype=np.int64)
                a, b, k = it[:, 0], it[:, 1], it[:, 2]
                self.sep_ak = np.stack([np.column_stack([a, k]), np.column_stack([a, k + 1]),
                                        np.column_stack([b, k]), np.column_stack([b, k + 1])], axis=1)
                self.sep_rsum = np.array([r for *_, r in items])
        self._sep_last = self.sep_ak[:, 0, 1] == n - 2
        self.fixed = Rows.stack(fixed)                            # one pass for the cost and the normal equations
        self._fixed_normal = normal_equations([self.fixed], seed)  # the switch states (support 0) are the seed's

    # ------------------------------------------------------------------ terms
    def _separation(self, X: np.ndarray, *, jac: bool):
        """Per kind of interval (the last one checks t_N too): ``(indices, e (r, C), [J (r, C, D)] × 4)``."""
        S = X[self.sep_ak[..., 0], self.sep_ak[..., 1]]                      # (r, 4, D)
        yield from separation_errors(self.layout, S, self.sep_rsum, self._sep_last, np.arange(len(S)),
                                     self.p.separation_epsilon, jac=jac)

    def cost(self, X: np.ndarray, ev) -> float:
        """The true cost at ``X`` (``ev``: the hinges there): fixed rows, obstacle and speed hinges, separation."""
        c = self.fixed.cost(X) + ev.cost(0)
        for _, e, _ in self._separation(X, jac=False):
            c += 0.5 * float(np.sum(e * e)) / self.p.sigma_separation ** 2
        return c

    def _hinge_rows(self, ev, obstacle: np.ndarray, speed: np.ndarray) -> list:
        """:class:`Rows` of the obstacle hinges of the (A, N) mask ``obstacle``, the speed hinges of the (A, n) mask
        ``speed`` and every separation hinge, linearised at ``ev``."""
        out, terms, N = [], self.terms, self.n - 1
        mk = np.argwhere(obstacle)
        if len(mk):
            for a, ks, J0, J1, B in terms.obstacle_blocks(ev, mk):
                aa = np.full(len(ks), a)
                out.append(_pairs_of(np.column_stack([aa, ks]), np.column_stack([aa, ks + 1]), J0, J1, B))
                if ks[-1] == N - 1:  # the last interval's t_N rows
                    Je, be = terms.end_block(ev, a)
                    out.append(Rows(np.array([[[a, N]]]), Je[None, None], be[None]))
        vk = np.argwhere(speed)
        if len(vk):
            J, b = terms.speed_blocks(ev, vk)
            out.append(Rows(vk[:, None, :], J[:, None, None, :], b[:, None]))
        sig = self.p.sigma_separation
        for j, e, Js in self._separation(ev.X, jac=True):
            Bj = np.stack(Js, axis=1) / sig                                       # (r, 4, C, D)
            x = ev.X[self.sep_ak[j, :, 0], self.sep_ak[j, :, 1]]                # (r, 4, D)
            out.append(Rows(self.sep_ak[j], Bj, np.einsum("rkcd,rkd->rc", Bj, x) - e / sig))
        return out

    # ------------------------------------------------------------------ solve
    def solve(self, X: np.ndarray, *, max_updates: int, tol: float, settle: float, stuck_updates: int,
              stuck_progress: float, line_search_min: float, cancel=None) -> tuple[np.ndarray, dict]:
        """Gauss–Newton steps from ``X`` until settled (the rules of :meth:`IncrementalPlanner._iterate`):
        ``(X, {"updates", "terms"})``, ``terms`` the hinge terms linearised in all."""
        A, n = self.A, self.n
        terms = self.terms
        ev = terms.evaluate(X, self.sdf)
        f_cur = self.cost(X, ev)
        had_o = np.zeros((A, n - 1), dtype=bool)
        had_v = np.zeros((A, n), dtype=bool)
        updates = made = 0
        moved = f_drop = math.inf
        depth: list[float] = []
        while True:
            act = ev.obstacle_active()
            vact = ev.ev > 0 if ev.ev is not None else np.zeros((A, n), dtype=bool)
            depth.append(float(ev.clear.min()))
            fresh = int((act & ~had_o).sum()) + int((vact & ~had_v).sum())
            settled = updates and not fresh and (moved < tol or f_drop <= settle * f_cur)
            if (settled or updates >= max_updates
                    or (len(depth) > stuck_updates and depth[-1] < 0
                        and depth[-1] <= depth[-1 - stuck_updates] + stuck_progress)
                    or (cancel is not None and (cancel() if callable(cancel) else cancel.is_set()))):
                break
            banded = ev.banded
            had_o = act | (had_o & banded)   # a hinge that had rows keeps them within the sticky band (HingeTerms)
            had_v = vact
            made += int(had_o.sum()) + int(had_v.sum())
            ab, g = normal_equations(self._hinge_rows(ev, had_o, had_v), X)
            Xn = banded_step((ab + self._fixed_normal[0], g + self._fixed_normal[1]), X)
            updates += 1
            d = Xn - X
            step = 1.0
            while True:
                Xt = X + step * d
                ev_t = terms.evaluate(Xt, self.sdf)
                f_t = self.cost(Xt, ev_t)
                if f_t <= f_cur or step <= line_search_min:
                    break
                step *= 0.5
            moved = float(np.max(np.abs(Xt - X)))
            f_drop = f_cur - f_t
            X, f_cur, ev = Xt, f_t, ev_t
        return X, {"updates": updates, "terms": made}
