"""E-CARGO Group Role Assignment: OSQP LP (with verification) vs the Hungarian method, same instances."""
from __future__ import annotations

import numpy as np
from scipy.optimize import linear_sum_assignment

from bench.timing import fmt_time, md_table, median_time
from planner.roles import assign_roles, qualification

SIZES = [(10, 4), (50, 20), (100, 40)]


def _instance(n: int, m: int, seed: int):
    rng = np.random.default_rng(seed)
    types = rng.choice(["2wmr", "quadrotor"], n)
    role_types = [rng.choice([None, "2wmr", "quadrotor"]) for _ in range(m)]
    Q = qualification(rng.uniform(0, 20, (n, 2)), types, rng.uniform(0.5, 1.0, n), rng.uniform(0, 20, (m, 2)),
                      role_types, distance_scale=5.0)
    L = np.ones(m, int)
    L[: (n * 6 // 10) - m] += 1  # about 60 % of the team busy
    return Q, L


def _hungarian(Q, L):
    cols = np.repeat(np.arange(len(L)), L)
    C = np.where(Q[:, cols] > 0, -Q[:, cols], np.inf)
    r, k = linear_sum_assignment(C)
    return float(Q[r, cols[k]].sum())


def run() -> str:
    rows = []
    for n, m in SIZES:
        Q, L = _instance(n, m, seed=n)
        a = assign_roles(Q, L)
        h = _hungarian(Q, L)
        t_lp = median_time(lambda: assign_roles(Q, L), repeat=15)
        t_h = median_time(lambda: _hungarian(Q, L), repeat=15, min_time=1e-3)
        rows.append([n, m, int(L.sum()), a.solver, f"{a.gap:.1e}", f"{abs(a.objective - h):.1e}",
                     fmt_time(t_lp), fmt_time(t_h), f"{t_lp / t_h:.0f}×"])
    return ("## Role assignment (E-CARGO GRA)\n\n"
            "Qualification from distance (scale 5 m, 20 m × 20 m field), type fitness (2WMR/quadrotor) and health; "
            "`assign_roles` = OSQP LP via qpsolvers + rounding + integrality/feasibility checks + duality-gap "
            "certificate (the path taken is in *path*); Hungarian = scipy `linear_sum_assignment` on the "
            "column-expanded matrix, same instance, same run.\n\n"
            + md_table(["agents n", "roles m", "Σ L", "path", "certified gap", "obj − Hungarian obj",
                        "assign_roles", "Hungarian", "ratio"], rows))
