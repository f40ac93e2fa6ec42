"""Time-varying leader displacements δ_ab(t) from a formation set and the free width along the route.

The planner's counterpart of SPEC §6 (continuously variable formation).
Given the initial trajectories of the leaders (a route candidate), the
formation centre's path ``c_k`` (mean of the leaders minus their mean slot
offset — the leaders' mean suffices, since δ only needs differences) and
the SDF:

1. **Free width** at support k: ``W_k = 2 · sdf(c_k)`` — in a gap the centre
   runs mid-passage, where the distance to the nearest edge is half the
   width.  Because the leaders reach a gap before the centre does, ``W_k``
   is replaced by its minimum over a look-ahead/behind window covering the
   formation's extent (its largest leader distance from the centre, plus
   the widest member's width) travelled along the route.
2. **Member and ζ** (SPEC §6): ``W ≥ M_1`` → F_1; ``M_{i+1} ≤ W < M_i`` →
   ``ζ = (W − M_{i+1}) / (M_i − M_{i+1})``, ``δ = ζ F_i + (1 − ζ) F_{i+1}``;
   ``W < M_n`` → F_n (the narrowest; the planner's obstacle factors and the
   route decide whether that passes).  Expressed as one continuous "shape
   coordinate" ``u ∈ [0, n−1]`` (0 = widest, n−1 = narrowest).
3. **Smooth transitions**: ``u`` is rate-limited (``max_rate`` members per
   second) forwards and backwards in time, keeping the *narrower* value,
   so the formation has finished narrowing when the gap is reached and
   widens only after it.
"""
from __future__ import annotations

import numpy as np

__all__ = ["shape_coordinate", "schedule_deltas"]


def shape_coordinate(widths: np.ndarray, member_widths) -> np.ndarray:
    """u(W) ∈ [0, n−1] per SPEC §6 (0 = widest member, n−1 = narrowest)."""
    M = np.asarray(member_widths, dtype=float)
    W = np.asarray(widths, dtype=float)
    u = np.zeros_like(W)
    n = len(M)
    for i in range(n - 1):
        seg = (W < M[i]) & (W >= M[i + 1])
        u = np.where(seg, i + (M[i] - W) / (M[i] - M[i + 1]), u)
    return np.where(W < M[-1], n - 1.0, u)


def _rate_limit(u: np.ndarray, times: np.ndarray, rate: float) -> np.ndarray:
    """Narrowest-wins rate limit: |du/dt| ≤ rate, never wider than the input (forward and backward passes)."""
    out = u.copy()
    dt = np.diff(times)
    for k in range(1, len(out)):
        out[k] = max(out[k], out[k - 1] - rate * dt[k - 1])
    for k in range(len(out) - 2, -1, -1):
        out[k] = max(out[k], out[k + 1] - rate * dt[k])
    return out


def schedule_deltas(sdf, times: np.ndarray, positions: np.ndarray, members, max_rate: float = 0.2):
    """Per-support displacements for every edge of the members.

    ``positions``: (A, n, 2) initial leader positions in problem agent order;
    ``members``: the problem's formation set (widest first), each with the
    same edges.  Returns ``({(a, b): (n, dim) delta}, u)`` with ``u`` the
    rate-limited shape coordinate per support state.
    """
    P = np.asarray(positions, dtype=float)[..., :2]
    centre = P.mean(axis=0)                                   # (n, 2)
    times = np.asarray(times, dtype=float)
    W = 2.0 * sdf.distance(centre)
    # window: the formation's extent ahead of and behind the centre along the route
    extent = float(np.max(np.linalg.norm(P - centre[None], axis=-1))) + float(members[0].min_width)
    step = np.linalg.norm(np.diff(centre, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(step)])
    lo = np.searchsorted(s, s - extent, side="left")
    hi = np.searchsorted(s, s + extent, side="right")
    Wmin = np.array([W[a:b].min() for a, b in zip(lo, np.maximum(hi, lo + 1))])
    u = shape_coordinate(Wmin, [m.min_width for m in members])
    u = _rate_limit(u, times, max_rate)
    n_m = len(members)
    i = np.clip(np.floor(u).astype(int), 0, n_m - 2)
    f = (u - i)[:, None]                                      # weight of the narrower member i+1
    out = {}
    for e0 in members[0].edges:
        D = np.stack([next(e.delta for e in m.edges if (e.a, e.b) == (e0.a, e0.b)) for m in members])   # (n_m, dim)
        out[(e0.a, e0.b)] = (1.0 - f) * D[i] + f * D[i + 1]
    return out, u
