"""E-CARGO Group Role Assignment (GRA), SPEC §7.3.

Roles are formation slots / planned leader trajectories; agents are the team.
Given a qualification matrix ``Q[i, j] ∈ [0, 1]`` (agent i for role j) and a
requirement vector ``L[j]`` (agents needed by role j), GRA is

    maximise   Σ_ij Q[i, j] T[i, j]
    subject to Σ_i T[i, j] = L[j]        (every role gets exactly L[j] agents)
               Σ_j T[i, j] ≤ 1           (an agent takes at most one role)
               T[i, j] = 0 where Q[i, j] = 0   (unqualified pairs are forbidden)
               0 ≤ T ≤ 1.

The constraint matrix is the incidence matrix of a bipartite graph, hence
totally unimodular: the LP's vertices are integral.  We solve the LP with
OSQP through :mod:`qpsolvers` (``P = 0``), round, and then *verify* instead of
trusting the first-order solver:

* **integral** — every LP entry lies within ``int_tol`` of 0 or 1;
* **feasible** — the rounded ``T`` meets every constraint exactly (integers)
  and uses no forbidden pair;
* **optimal** — a rigorous LP-duality certificate.  For any role prices
  ``u`` (OSQP's equality multipliers), the dual of the LP gives the upper
  bound ``B(u) = Σ_j L[j] u[j] + Σ_i max(0, max_{j allowed} (c[i, j] - u[j]))``
  on every feasible objective (``c`` = the solved objective, see tie-breaking
  below), so ``gap = B(u) - Σ Q T`` bounds how far ``T`` can be from the optimum.
  ``optimal`` means ``gap ≤ gap_tol · max(1, |objective|)``.

Solve path (recorded in :attr:`Assignment.solver`): ``"osqp"`` (``eps`` 1e-5),
else ``"osqp-tight"`` (warm-started re-solve with ``eps`` 1e-9), else
``"hungarian"``: :func:`scipy.optimize.linear_sum_assignment` on the
column-expanded matrix (role j repeated ``L[j]`` times, forbidden pairs at
``inf``), which is exact.  The fallback is taken when the LP optimum is not
unique (exact ties: an interior-point-like/ADMM method then returns the centre
of the optimal face, e.g. 0.5/0.5) or OSQP did not converge.
``"none"`` is used when ``Σ L = 0``.

Infeasible requirements raise :class:`RoleAssignmentError` naming the roles:
``Σ L > n``, a role with fewer qualified agents than ``L[j]``, or a Hall's
condition failure — a set S of roles whose qualified agents are fewer than
``Σ_{j∈S} L[j]`` (found as the source side of a minimum cut of the max-flow
source → roles (cap L) → agents (cap 1) → sink).

Qualification (:func:`qualification`)::

    Q[i, j] = health[i] · fitness(type[i], role j) · max(exp(-d_ij / distance_scale), tiny)

with ``d_ij`` the Euclidean distance of agent i to role j's start.  The
distance term lies in (0, 1]: 1 at the start, 1/e at ``distance_scale``; it
is floored at the smallest positive float so that distance alone never makes
an agent unqualified (use ``max_distance`` for a hard cut-off).  ``fitness``
is 0 where the type may not take the role (forbidden), and health 0 (a
failed agent) also forbids.

Reassignment (:func:`reassign`): removed agents get a zero row (forbidden
everywhere) and GRA is solved again with a keep-bonus ``keep_bonus`` added to
``Q`` on the previous agent→role pairs.  The result is therefore optimal for
``Q`` within ``keep_bonus × (number of previous pairs)`` and, among exactly
tied optima, keeps as many unaffected agents on their roles as possible.
"""
from __future__ import annotations

import warnings
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np
import scipy.sparse as sp
from scipy.optimize import linear_sum_assignment
from scipy.sparse.csgraph import breadth_first_order, maximum_flow

from maps.outcome import AssignmentStatus, Outcome
from maps.params import params_from_mapping
from maps.validate import positive

from .errors import PlannerValueError

__all__ = [
    "Assignment", "RoleAssignmentError", "RoleInputError", "RoleParams", "assign_roles", "assign_slots",
    "qualification", "reassign",
]

_TINY = np.finfo(float).tiny
_EPS_FIRST = 1e-5
_EPS_TIGHT = 1e-9


class RoleInputError(PlannerValueError):
    """Malformed role-assignment input (shape, NaN, out-of-range values)."""


class RoleAssignmentError(PlannerValueError):
    """The requirements cannot be met; ``roles`` holds the indices of the roles that cannot be filled."""

    def __init__(self, message: str, *, roles=()):
        self.roles = tuple(int(r) for r in roles)
        super().__init__(message)


# ---------------------------------------------------------------------------- types
@dataclass(frozen=True, kw_only=True)
class RoleParams:
    """Role reassignment parameters of a scenario (``parameters.roles``; composed by ``server.compose``)."""

    distance_scale: float = 2.0
    """[m] distance at which the qualification's distance term is 1/e; 0.5–10; larger lets a far agent take a
    role almost as readily as a near one."""

    def __post_init__(self):
        object.__setattr__(self, "distance_scale", positive("RoleParams.distance_scale", self.distance_scale,
                                                            error=RoleInputError, unit=" of metres"))

    @classmethod
    def from_mapping(cls, values, *, where: str = "", base: "RoleParams | None" = None) -> "RoleParams":
        """From a scenario's ``parameters.roles`` mapping (updating ``base``, default the defaults); unknown names
        are errors (:func:`maps.params.params_from_mapping`; ``where`` names the mapping)."""
        return params_from_mapping(cls, values, where=where, base=base, error=RoleInputError, noun="roles parameter")


@dataclass(frozen=True, kw_only=True)
class Assignment(Outcome):
    """Result of Group Role Assignment (arrays are read-only); ``succeeded`` is ``feasible``."""

    T: np.ndarray
    """[-] (n, m) int assignment matrix, T[i, j] = 1 when agent i takes role j."""
    roles: np.ndarray = field(init=False)
    """[-] (n,) role index per agent, -1 when the agent has no role (derived from T)."""
    objective: float
    """[-] Σ Q T with the caller's Q (keep-bonus not included)."""
    solver: str
    """Path taken: "osqp", "osqp-tight", "hungarian" (exact fallback) or "none" (Σ L = 0)."""
    integral: bool
    """True when the LP solution was within int_tol of 0/1 everywhere (False on the hungarian path)."""
    feasible: bool
    """True when T meets Σ_i T = L, Σ_j T ≤ 1 exactly and uses no forbidden pair (always checked)."""
    optimal: bool
    """True when certified optimal: duality gap ≤ gap_tol (osqp paths) or exact method (hungarian, none)."""
    gap: float
    """[-] rigorous upper bound on (optimum − objective) for the solved objective (0 for exact paths)."""
    lp_objective: float = float("nan")
    """[-] objective of the raw (unrounded) LP solution of the accepted OSQP solve; NaN otherwise."""
    message: str = ""
    """Human-readable notes: why a fallback was taken, how many agents kept their roles."""

    def __post_init__(self):
        T = np.array(self.T, dtype=np.int64)
        if T.ndim != 2 or not np.isin(T, (0, 1)).all() or (T.sum(axis=1) > 1).any():
            raise RoleInputError("Assignment.T must be an (n, m) 0/1 matrix with at most one role per agent")
        roles = np.where(T.any(axis=1), T.argmax(axis=1), -1)
        T.setflags(write=False)
        roles.setflags(write=False)
        object.__setattr__(self, "T", T)
        object.__setattr__(self, "roles", roles)
        object.__setattr__(self, "objective", float(self.objective))
        object.__setattr__(self, "gap", float(self.gap))

    @property
    def status(self) -> AssignmentStatus:
        """FEASIBLE when :attr:`feasible`, else INFEASIBLE (:class:`maps.outcome.AssignmentStatus`)."""
        return AssignmentStatus.FEASIBLE if self.feasible else AssignmentStatus.INFEASIBLE

    @property
    def succeeded(self) -> bool:
        """The assignment meets every constraint (the same as ``feasible``)."""
        return bool(self.feasible)

    @property
    def mapping(self) -> dict[int, int]:
        """agent index -> role index, for the agents that have a role."""
        return {int(i): int(j) for i, j in enumerate(self.roles) if j >= 0}

    @property
    def verified(self) -> bool:
        """feasible and optimal."""
        return self.feasible and self.optimal


# ---------------------------------------------------------------------------- qualification
def _as_labels(x, name: str) -> np.ndarray:
    a = np.asarray(x, dtype=object).reshape(-1)
    return a


def _fitness(agent_types: np.ndarray, role_types: Sequence) -> np.ndarray:
    n, m = len(agent_types), len(role_types)
    F = np.zeros((n, m))
    for j, rt in enumerate(role_types):
        if rt is None:
            F[:, j] = 1.0
            continue
        if isinstance(rt, Mapping):
            table = {k: float(v) for k, v in rt.items()}
        elif isinstance(rt, (str, bytes, int, np.integer)):
            table = {rt: 1.0}
        else:
            table = {k: 1.0 for k in rt}
        for k, v in table.items():
            if not np.isfinite(v) or not 0.0 <= v <= 1.0:
                raise RoleInputError(f"role {j}: fitness of type {k!r} must be in [0, 1], got {v!r}")
        F[:, j] = [table.get(t, 0.0) for t in agent_types]
    return F


def qualification(agent_positions, agent_types, agent_health, role_starts, role_types, *,
                  distance_scale: float, max_distance: float | None = None) -> np.ndarray:
    """Qualification matrix ``Q`` (n, m) in [0, 1] (formula in the module docstring).

    agent_positions: (n, 2) [m]; agent_types: (n,) labels (e.g. "2wmr", "quadrotor");
    agent_health: (n,) in [0, 1] (0 = failed); role_starts: (m, 2) [m];
    role_types: m entries, each ``None`` (any type, fitness 1), one label, a
    collection of labels (fitness 1 each) or a mapping label -> fitness in [0, 1];
    distance_scale [m] > 0: distance at which the distance factor is 1/e;
    max_distance [m]: optional hard cut-off (farther pairs get Q = 0).
    """
    P = np.asarray(agent_positions, dtype=float)
    S = np.asarray(role_starts, dtype=float)
    if P.ndim != 2 or P.shape[1] != 2:
        raise RoleInputError(f"agent_positions must have shape (n, 2), got {P.shape}")
    if S.ndim != 2 or S.shape[1] != 2:
        raise RoleInputError(f"role_starts must have shape (m, 2), got {S.shape}")
    n, m = len(P), len(S)
    if not (np.isfinite(P).all() and np.isfinite(S).all()):
        raise RoleInputError("agent_positions and role_starts must be finite (found NaN or inf)")
    types = _as_labels(agent_types, "agent_types")
    if types.shape != (n,):
        raise RoleInputError(f"agent_types must have one label per agent ({n}), got {types.shape[0]}")
    H = np.asarray(agent_health, dtype=float).reshape(-1)
    if H.shape != (n,):
        raise RoleInputError(f"agent_health must have one value per agent ({n}), got {H.shape[0]}")
    if not np.isfinite(H).all() or (H < 0).any() or (H > 1).any():
        raise RoleInputError("agent_health must be finite and in [0, 1] (0 = failed, 1 = healthy)")
    role_types = list(role_types)
    if len(role_types) != m:
        raise RoleInputError(f"role_types must have one entry per role ({m}), got {len(role_types)}")
    s = float(distance_scale)
    if not np.isfinite(s) or s <= 0:
        raise RoleInputError(f"distance_scale must be a positive number of metres, got {distance_scale!r}")
    d = np.hypot(P[:, None, 0] - S[None, :, 0], P[:, None, 1] - S[None, :, 1])
    D = np.maximum(np.exp(-d / s), _TINY)
    if max_distance is not None:
        md = float(max_distance)
        if not np.isfinite(md) or md <= 0:
            raise RoleInputError(f"max_distance must be a positive number of metres or None, got {max_distance!r}")
        D[d > md] = 0.0
    return np.clip(H[:, None] * _fitness(types, role_types) * D, 0.0, 1.0)


# ---------------------------------------------------------------------------- validation / feasibility
def _check_inputs(Q, L) -> tuple[np.ndarray, np.ndarray]:
    Q = np.array(Q, dtype=float)
    if Q.ndim != 2:
        raise RoleInputError(f"Q must be an (n agents, m roles) matrix, got shape {Q.shape}")
    if not np.isfinite(Q).all():
        raise RoleInputError("Q must be finite (found NaN or inf)")
    if (Q < 0).any() or (Q > 1).any():
        raise RoleInputError(f"Q must lie in [0, 1], got values in [{Q.min():.3g}, {Q.max():.3g}]")
    La = np.asarray(L)
    if La.ndim != 1 or La.shape[0] != Q.shape[1]:
        raise RoleInputError(f"L must have one requirement per role ({Q.shape[1]}), got shape {La.shape}")
    Lf = La.astype(float)
    if not np.isfinite(Lf).all() or (Lf < 0).any() or (Lf != np.round(Lf)).any():
        raise RoleInputError("L must hold non-negative integers (agents needed per role)")
    return Q, Lf.astype(np.int64)


def _name(j: int, names) -> str:
    return repr(names[j]) if names is not None else str(j)


def _check_feasible(allowed: np.ndarray, L: np.ndarray, names=None) -> None:
    n, m = allowed.shape
    total = int(L.sum())
    if total > n:
        raise RoleAssignmentError(
            f"the roles need {total} agents in total but the team has only {n}; lower the requirements L "
            f"or add agents", roles=np.flatnonzero(L > 0))
    short = np.flatnonzero(allowed.sum(axis=0) < L)
    if short.size:
        parts = [f"role {_name(j, names)} needs {L[j]} but only {int(allowed[:, j].sum())} agents are qualified"
                 for j in short]
        raise RoleAssignmentError("cannot fill " + "; ".join(parts) +
                                  " (qualification 0 forbids a pair: check types, health, max_distance)",
                                  roles=short)
    # Hall's condition via max flow: source -> roles (cap L) -> agents (cap 1) -> sink
    src, snk = 0, 1 + m + n
    rows = np.concatenate([np.zeros(m, int), 1 + np.nonzero(allowed.T)[0], 1 + m + np.arange(n)])
    cols = np.concatenate([1 + np.arange(m), 1 + m + np.nonzero(allowed.T)[1], np.full(n, snk)])
    caps = np.concatenate([L, np.ones(int(allowed.sum()), np.int64), np.ones(n, np.int64)]).astype(np.int32)
    C = sp.csr_matrix((caps, (rows, cols)), shape=(snk + 1, snk + 1))
    res = maximum_flow(C, src, snk)
    if res.flow_value >= total:
        return
    F = res.flow.toarray() if hasattr(res, "flow") else res.residual.toarray()
    resid = C.toarray() - F  # residual capacity (reverse edges: +flow)
    reach = breadth_first_order(sp.csr_matrix(resid > 0), src, directed=True, return_predecessors=False)
    S = np.array(sorted(int(v) - 1 for v in reach if 1 <= v <= m))
    agents = np.flatnonzero(allowed[:, S].any(axis=1))
    raise RoleAssignmentError(
        f"roles {', '.join(_name(j, names) for j in S)} need {int(L[S].sum())} agents together but only "
        f"{agents.size} agents are qualified for any of them (Hall's condition fails); lower their "
        f"requirements or qualify more agents", roles=S)


# ---------------------------------------------------------------------------- solvers
def _certificate(c: np.ndarray, allowed: np.ndarray, L: np.ndarray, u: np.ndarray) -> float:
    """Dual upper bound B(u) on max c·T over the GRA polytope (valid for any prices u)."""
    a = np.where(allowed, c - u[None, :], -np.inf)
    best = a.max(axis=1, initial=-np.inf)
    return float(L @ u + np.maximum(0.0, best).sum())


def _feasible(T: np.ndarray, allowed: np.ndarray, L: np.ndarray) -> bool:
    return bool((T.sum(axis=0) == L).all() and (T.sum(axis=1) <= 1).all() and not (T.astype(bool) & ~allowed).any())


def _hungarian(c: np.ndarray, allowed: np.ndarray, L: np.ndarray) -> np.ndarray:
    cols = np.repeat(np.arange(len(L)), L)
    C = np.where(allowed[:, cols], -c[:, cols], np.inf)
    r, k = linear_sum_assignment(C)
    T = np.zeros(c.shape, np.int64)
    T[r, cols[k]] = 1
    return T


def _osqp(c, allowed, L, eps, x0=None):
    """Solve the LP; return (T_lp (n, m) float, u (m,), found, x_raw)."""
    from qpsolvers import Problem, solve_problem

    n, m = allowed.shape
    ii, jj = np.nonzero(allowed)
    nv = ii.size
    idx = np.arange(nv)
    A = sp.csc_matrix((np.ones(nv), (jj, idx)), shape=(m, nv))
    G = sp.csc_matrix((np.ones(nv), (ii, idx)), shape=(n, nv))
    P = sp.csc_matrix((nv, nv))
    prob = Problem(P, -c[ii, jj], G, np.ones(n), A, L.astype(float), np.zeros(nv), np.ones(nv))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # non-convergence is handled by the caller
        sol = solve_problem(prob, solver="osqp", initvals=x0, eps_abs=eps, eps_rel=eps,
                            max_iter=200_000, polish=False, verbose=False)
    X = np.zeros((n, m))
    ok = bool(sol.found) and sol.x is not None and np.isfinite(sol.x).all()
    if ok:
        X[ii, jj] = sol.x
        u = np.asarray(sol.y, dtype=float)
    else:
        u = np.zeros(m)
    return X, u, ok, (sol.x if ok else None)


def assign_roles(Q, L, *, int_tol: float = 1e-3, gap_tol: float = 1e-7, role_names=None,
                 bonus=None) -> Assignment:
    """Group Role Assignment: maximise Σ Q T (see the module docstring for the method and checks).

    Q: (n, m) qualifications in [0, 1] (0 = forbidden pair); L: (m,) non-negative
    integer requirements.  int_tol: how close to 0/1 the LP entries must be to
    count as integral; gap_tol: relative duality-gap tolerance for the optimality
    certificate; role_names: optional m names used in error messages; bonus:
    optional (n, m) non-negative matrix added to Q in the objective (tie-breaking,
    used by :func:`reassign`).

    Raises RoleInputError on malformed input and RoleAssignmentError when the
    requirements cannot be met.
    """
    Q, L = _check_inputs(Q, L)
    n, m = Q.shape
    if role_names is not None and len(role_names) != m:
        raise RoleInputError(f"role_names must have {m} entries, got {len(role_names)}")
    allowed = Q > 0
    _check_feasible(allowed, L, role_names)
    c = Q.copy()
    if bonus is not None:
        B = np.asarray(bonus, dtype=float)
        if B.shape != Q.shape or not np.isfinite(B).all() or (B < 0).any():
            raise RoleInputError("bonus must be a finite non-negative matrix of Q's shape")
        c = c + B
    if L.sum() == 0:
        return Assignment(T=np.zeros((n, m), np.int64), objective=0.0, solver="none", integral=True,
                          feasible=True, optimal=True, gap=0.0, message="no agent required")
    # reduce to roles that need agents and agents that may take one of them
    act_r = L > 0
    sub_allowed = allowed & act_r[None, :]
    act_a = sub_allowed.any(axis=1)
    a_idx, r_idx = np.flatnonzero(act_a), np.flatnonzero(act_r)
    al, cs, Ls = sub_allowed[np.ix_(a_idx, r_idx)], c[np.ix_(a_idx, r_idx)], L[r_idx]

    def full(Ts):
        T = np.zeros((n, m), np.int64)
        T[np.ix_(a_idx, r_idx)] = Ts
        return T

    notes = []
    x0 = None
    for path, eps in (("osqp", _EPS_FIRST), ("osqp-tight", _EPS_TIGHT)):
        X, u, ok, x0_new = _osqp(cs, al, Ls, eps, x0)
        if not ok:
            notes.append(f"{path}: OSQP did not converge")
            continue
        x0 = x0_new
        Tr = np.rint(X).astype(np.int64)
        frac = float(np.abs(X - Tr).max(initial=0.0))
        integral = frac <= int_tol
        feas = _feasible(Tr, al, Ls)
        obj_c = float((cs * Tr).sum())
        gap = max(0.0, _certificate(cs, al, Ls, u) - obj_c) if feas else np.inf
        tol = gap_tol * max(1.0, abs(obj_c))
        if integral and feas and gap <= tol:
            T = full(Tr)
            return Assignment(T=T, objective=float((Q * T).sum()), solver=path, integral=True, feasible=True,
                              optimal=True, gap=gap, lp_objective=float((cs * X).sum()),
                              message="; ".join(notes))
        notes.append(f"{path}: max distance to 0/1 {frac:.2g}, constraints {'met' if feas else 'broken'} "
                     f"after rounding, gap {gap:.2g}")
    T = full(_hungarian(cs, al, Ls))
    feas = _feasible(T, allowed, L)
    notes.append("exact Hungarian fallback on the column-expanded matrix")
    return Assignment(T=T, objective=float((Q * T).sum()), solver="hungarian", integral=False, feasible=feas,
                      optimal=True, gap=0.0, message="; ".join(notes))


def reassign(Q, L, removed_agents, *, previous: Assignment | None = None, keep_bonus: float = 1e-6,
             **kwargs) -> Assignment:
    """Re-solve GRA after agents failed or left.

    The rows of ``removed_agents`` (indices) are zeroed (forbidden).  Unaffected
    agents keep their previous roles when that costs nothing: the solved objective
    is ``Q + keep_bonus · T_prev`` (see the module docstring), so the result is
    optimal for Q within ``keep_bonus`` × (number of previous pairs).
    ``previous`` defaults to :func:`assign_roles` on the unmodified Q (the
    assignment a caller would have had before the removal).  Extra keyword
    arguments go to :func:`assign_roles`.
    """
    Q, L = _check_inputs(Q, L)
    n = Q.shape[0]
    rem = np.asarray(removed_agents, dtype=np.int64).reshape(-1)
    if rem.size and (rem.min() < 0 or rem.max() >= n):
        raise RoleInputError(f"removed_agents must be agent indices in [0, {n - 1}], got {rem.tolist()}")
    kb = float(keep_bonus)
    if not np.isfinite(kb) or kb < 0:
        raise RoleInputError(f"keep_bonus must be a non-negative number, got {keep_bonus!r}")
    if previous is None:
        previous = assign_roles(Q, L, **kwargs)
    if previous.T.shape != Q.shape:
        raise RoleInputError(f"previous assignment has shape {previous.T.shape}, Q has {Q.shape}")
    Q2 = Q.copy()
    Q2[rem] = 0.0
    prev = previous.T.astype(float)
    prev[rem] = 0.0
    res = assign_roles(Q2, L, bonus=kb * prev * (Q2 > 0), **kwargs)
    kept = int((res.T * prev).sum())
    note = f"{kept} of {int(prev.sum())} unaffected agents kept their roles"
    return Assignment(T=res.T, objective=res.objective, solver=res.solver, integral=res.integral,
                      feasible=res.feasible, optimal=res.optimal, gap=res.gap + kb * prev.sum(),
                      lp_objective=res.lp_objective, message="; ".join(x for x in (res.message, note) if x))


def assign_slots(agent_ids, positions, types, health, slot_ids, slot_positions, slot_types, requirements, *,
                 distance_scale: float = 2.0, max_distance: float | None = None) -> dict:
    """Server-layer convenience: agents and formation slots by id -> ``{agent_id: slot_id}``.

    ``requirements``: one integer per slot (sequence aligned with ``slot_ids``)
    or a mapping slot_id -> count (missing slots need 0).  Agents without a
    slot are absent from the result.  Errors name slot ids.
    """
    agent_ids, slot_ids = list(agent_ids), list(slot_ids)
    if len(set(agent_ids)) != len(agent_ids) or len(set(slot_ids)) != len(slot_ids):
        raise RoleInputError("agent_ids and slot_ids must be unique")
    if isinstance(requirements, Mapping):
        unknown = set(requirements) - set(slot_ids)
        if unknown:
            raise RoleInputError(f"requirements name unknown slots {sorted(map(str, unknown))}")
        L = [requirements.get(s, 0) for s in slot_ids]
    else:
        L = list(requirements)
    Q = qualification(positions, types, health, slot_positions, slot_types, distance_scale=distance_scale,
                      max_distance=max_distance)
    if Q.shape[0] != len(agent_ids):
        raise RoleInputError(f"{len(agent_ids)} agent ids for {Q.shape[0]} positions")
    res = assign_roles(Q, L, role_names=slot_ids)
    return {agent_ids[i]: slot_ids[j] for i, j in res.mapping.items()}
