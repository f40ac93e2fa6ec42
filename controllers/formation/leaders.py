"""Dynamic leader selection and the topology built from the leaders (SPEC §5.1, Table 5.1).

Leader selection uses the *desired* offsets δ_i (not the agents' actual
positions, thesis 5.1.1) and the goal in local coordinates
``g = x_goal - x_c`` (5.1).

Face rule (default, ``n_leaders=None``)
    The leaders are the agents on the *leading side* of the formation: the
    edge of the convex hull of the (candidate) offsets whose outward normal
    is closest in angle to ĝ, with every candidate lying on that edge.  The
    sector boundaries are the bisectors between consecutive hull normals;
    for the square with corners at ±45° they are the lines y = x and y = -x,
    so the rule *is* Table 5.1 (green = top, blue = left, yellow = right,
    red = bottom).  A regular polygon gets its two front vertices; a 4×4
    grid with all agents as candidates gets the four agents of its leading
    edge, with ``candidates=hull_vertices(...)`` its two leading corners
    (thesis Fig 5.5); a 2×3 grid gets three leaders towards its long sides,
    two towards its short ones (Fig 5.4c).  A collinear formation also has
    its two end points as faces (a column travelling along itself is led by
    its front agent).

Ranking rule (``n_leaders=k``)
    The ``k`` agents with the largest ``δ_i · ĝ`` (SPEC's generalisation).
    For convex regular polygons and k = 2 it coincides with the face rule.

Ties (a goal exactly on a sector boundary, or equal projections) are broken
deterministically towards larger y, then larger x, then the lower index —
Table 5.1's ``>=`` comparisons assign each boundary to the quadrant with
the larger y, which this reproduces.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..errors import ControllerValueError, GraphError
from ..graph import unreachable_agents
from .shapes import as_offsets

__all__ = [
    "LeaderFaces", "select_leaders", "select_leaders_batch", "hull_vertices", "table_5_1_quadrant",
    "TABLE_5_1_SIDES", "build_topology", "goal_direction",
]

# Table 5.1: quadrant colour -> the side of the square whose two corners lead
TABLE_5_1_SIDES = {"green": (0.0, 1.0), "blue": (-1.0, 0.0), "yellow": (1.0, 0.0), "red": (0.0, -1.0)}
_REL_TOL = 1e-9  # relative tolerance (of the formation size) for "same projection" / "on the hull edge"


def table_5_1_quadrant(g_local) -> np.ndarray | str:
    """Table 5.1 verbatim: the quadrant colour of local goal(s) ``g_local`` (2,) or (m, 2).

    Compares ``y`` with the lines ``y = x`` and ``y = -x``: green (>=, >=),
    blue (>=, <), yellow (<, >=), red (<, <).
    """
    g = np.asarray(g_local, dtype=float)
    x, y = g[..., 0], g[..., 1]
    a, b = y >= x, y >= -x
    out = np.where(a & b, "green", np.where(a, "blue", np.where(b, "yellow", "red")))
    return str(out) if out.ndim == 0 else out


def goal_direction(centre, goal) -> np.ndarray:
    """Unit local goal direction(s) ĝ = (goal - centre)/|goal - centre|; centre (2,) or (m, 2)."""
    c = np.asarray(centre, dtype=float)
    g = np.asarray(goal, dtype=float)
    if c.shape[-1:] != (2,) or g.shape[-1:] != (2,):
        raise ControllerValueError(f"centre and goal must be [x, y] points, got shapes {c.shape} and {g.shape}")
    if not (np.all(np.isfinite(c)) and np.all(np.isfinite(g))):
        raise ControllerValueError("centre and goal must be finite; found NaN or inf")
    d = g - c
    nrm = np.hypot(d[..., 0], d[..., 1])
    if np.any(nrm <= 1e-12):
        raise ControllerValueError("the goal coincides with the formation centre, so it has no direction; "
                                   "select leaders for the next goal instead")
    return d / nrm[..., None]


def _candidate_mask(candidates, n: int) -> np.ndarray:
    if candidates is None:
        return np.ones(n, dtype=bool)
    c = np.asarray(candidates)
    if c.dtype == bool:
        if c.shape != (n,):
            raise ControllerValueError(f"a candidate mask needs {n} entries, got shape {c.shape}")
        m = c.copy()
    else:
        idx = c.reshape(-1)
        if idx.size and (not np.issubdtype(idx.dtype, np.integer) or idx.min() < 0 or idx.max() >= n):
            raise ControllerValueError(f"candidate indices must be integers in 0..{n - 1}, got {c.tolist()}")
        m = np.zeros(n, dtype=bool)
        m[idx.astype(np.int64)] = True
    if not m.any():
        raise ControllerValueError("no leader candidates: give at least one agent that may lead")
    return m


def _priority(vectors: np.ndarray, tol: float) -> np.ndarray:
    """Rank (0 = preferred) by larger y, then larger x (with tolerance), then lower index."""
    qy = np.round(vectors[:, 1] / tol).astype(np.int64)
    qx = np.round(vectors[:, 0] / tol).astype(np.int64)
    order = np.lexsort((np.arange(len(vectors)), -qx, -qy))
    rank = np.empty(len(vectors), dtype=np.int64)
    rank[order] = np.arange(len(vectors))
    return rank


def hull_vertices(offsets) -> np.ndarray:
    """Indices of the strict corners of the convex hull of ``offsets`` (agents on an edge's interior excluded).

    Use as ``candidates`` for 'only the corner agents may lead' (thesis Fig 5.5a).
    """
    faces = LeaderFaces.from_offsets(offsets)
    P = faces.offsets
    if len(P) == 1:
        return np.array([0])
    keep = np.zeros(len(P), dtype=bool)
    for f in range(len(faces.normals)):
        mem = np.flatnonzero(faces.members[f])
        t = P[mem] @ np.array([-faces.normals[f, 1], faces.normals[f, 0]])
        keep[mem[np.argmin(t)]] = True
        keep[mem[np.argmax(t)]] = True
    return np.flatnonzero(keep)


@dataclass(frozen=True, kw_only=True)
class LeaderFaces:
    """The leading-side faces of a formation, precomputed once for many goal directions."""

    offsets: np.ndarray
    """[m] (n, 2) the formation's offsets."""
    normals: np.ndarray
    """[1] (F, 2) outward unit normals of the candidate hull's faces."""
    members: np.ndarray
    """(F, n) bool: the candidate agents on each face."""
    priority: np.ndarray
    """(F,) tie-break rank of each face (0 preferred: larger normal y, then x)."""
    tol: float
    """[m] tolerance used for 'on the face'."""

    @classmethod
    def from_offsets(cls, offsets, candidates=None) -> "LeaderFaces":
        P = as_offsets(offsets)
        n = len(P)
        cand = _candidate_mask(candidates, n)
        scale = max(1.0, float(np.abs(P).max()))
        tol = _REL_TOL * scale
        C = P[cand]
        idx = np.flatnonzero(cand)
        normals = []
        if len(C) >= 2:
            i, j = np.triu_indices(len(C), 1)
            d = C[j] - C[i]
            nn = np.column_stack([d[:, 1], -d[:, 0]]) / np.hypot(d[:, 0], d[:, 1])[:, None]
            nn = np.concatenate([nn, -nn])
            base = np.concatenate([C[i], C[i]])
            side = np.einsum("pk,qk->pq", nn, C) - np.einsum("pk,pk->p", nn, base)[:, None]
            on_hull = np.all(side <= tol, axis=1)
            normals = nn[on_hull]
            centred = C - C.mean(axis=0)
            if np.linalg.matrix_rank(centred, tol=tol) <= 1:  # collinear: end points are faces too
                k = np.argmax(np.hypot(*centred.T))
                u = centred[k] / np.hypot(*centred[k])
                normals = np.concatenate([normals, [u, -u]])
            # deduplicate (collinear agents give one edge several times)
            q = np.round(normals / 1e-9).astype(np.int64)
            _, first = np.unique(q, axis=0, return_index=True)
            normals = normals[np.sort(first)]
        else:
            normals = np.zeros((0, 2))
        F = len(normals)
        members = np.zeros((max(F, 1), n), dtype=bool)
        if F:
            proj = normals @ C.T  # (F, c)
            on = proj >= proj.max(axis=1, keepdims=True) - tol
            members[:, idx] = on
        else:  # a single candidate leads in every direction
            members[0, idx] = True
        pr = _priority(normals, 1e-9) if F else np.zeros(1, dtype=np.int64)
        for a in (P, normals, members, pr):
            a.setflags(write=False)
        return cls(offsets=P, normals=np.asarray(normals), members=members, priority=pr, tol=tol)

    def choose(self, directions) -> np.ndarray:
        """Face index for each unit direction ĝ (m, 2) (or (2,) -> scalar index)."""
        g = np.asarray(directions, dtype=float)
        single = g.ndim == 1
        g = g.reshape(-1, 2)
        if len(self.normals) == 0:
            out = np.zeros(len(g), dtype=np.int64)
        else:
            s = g @ self.normals.T  # (m, F)
            tie = s >= s.max(axis=1, keepdims=True) - 1e-9  # same tolerance as the ranking rule's
            out = np.where(tie, self.priority[None, :], np.iinfo(np.int64).max).argmin(axis=1)
        return int(out[0]) if single else out

    def select(self, directions) -> np.ndarray:
        """(m, n) bool leader masks (or (n,) for one direction)."""
        f = self.choose(directions)
        return self.members[f].copy()


def _rank_select(P: np.ndarray, cand: np.ndarray, ghat: np.ndarray, k: int) -> np.ndarray:
    """(m, n) masks: the k candidates with the largest δ·ĝ (deterministic ties)."""
    n = len(P)
    if k > cand.sum():
        raise ControllerValueError(f"n_leaders = {k} exceeds the {int(cand.sum())} leader candidate(s)")
    scale = max(1.0, float(np.abs(P).max()))
    tol = _REL_TOL * scale
    proj = ghat @ P.T  # (m, n)
    q = np.round(proj / tol).astype(np.int64)
    q = np.where(cand[None, :], q, np.iinfo(np.int64).min // 2)
    pr = np.broadcast_to(_priority(P, tol), q.shape)
    order = np.lexsort((pr, -q), axis=-1)[:, :k]
    mask = np.zeros((len(ghat), n), dtype=bool)
    np.put_along_axis(mask, order, True, axis=1)
    return mask


def select_leaders_batch(offsets, centres, goal, n_leaders: int | None = None, *, candidates=None) -> np.ndarray:
    """(m, n) bool leader masks for m centre estimates (e.g. one per agent) and one goal."""
    P = as_offsets(offsets)
    ghat = goal_direction(np.asarray(centres, dtype=float).reshape(-1, 2), goal)
    if n_leaders is None:
        return LeaderFaces.from_offsets(P, candidates).select(ghat).reshape(len(ghat), len(P))
    if isinstance(n_leaders, bool) or not isinstance(n_leaders, (int, np.integer)) or n_leaders < 1:
        raise ControllerValueError(f"n_leaders must be None or an integer >= 1, got {n_leaders!r}")
    return _rank_select(P, _candidate_mask(candidates, len(P)), ghat, int(n_leaders))


def select_leaders(offsets, centre, goal, n_leaders: int | None = None, *, candidates=None) -> np.ndarray:
    """Indices (ascending) of the leaders for the goal ``goal`` seen from the formation centre ``centre``.

    ``offsets`` (n, 2) desired offsets; ``n_leaders=None`` applies the face
    rule, an integer the ranking rule (module docstring); ``candidates``
    (indices or bool mask) restricts who may lead.
    """
    c = np.asarray(centre, dtype=float)
    if c.shape != (2,):
        raise ControllerValueError(f"centre must be one [x, y] point, got shape {c.shape}")
    return np.flatnonzero(select_leaders_batch(offsets, c, goal, n_leaders, candidates=candidates)[0])


def build_topology(offsets, leaders, *, n_neighbours: int = 2, leader_links: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """Adjacency ``A`` (n, n) and pinning ``b`` (n,) built from the leaders (SPEC §5.1, §2).

    * leaders are pinned to the virtual leader / planned trajectory (b_i = 1)
      and, with ``leader_links``, receive from each other (so the leaders'
      formation errors are coupled, thesis Fig 5.3);
    * followers are connected in order of their desired distance from the
      leader set (ties: lower index); each receives (a_ij = 1) from its
      ``n_neighbours`` nearest agents (by desired offset) among the leaders
      and the followers connected before it — so every follower has a
      directed path from the VL, nearer agents relay to farther ones.

    ``a_ij = 1`` means i receives j's state.  The result is checked with
    :func:`controllers.graph.unreachable_agents` (a :class:`GraphError`
    names any agent the VL cannot reach, which cannot happen by
    construction unless there are no leaders).
    """
    P = as_offsets(offsets)
    n = len(P)
    L = np.asarray(leaders)
    if L.dtype == bool:
        if L.shape != (n,):
            raise ControllerValueError(f"a leader mask needs {n} entries, got shape {L.shape}")
        lead = L.copy()
    else:
        L = L.reshape(-1)
        if L.size and (not np.issubdtype(L.dtype, np.integer) or L.min() < 0 or L.max() >= n):
            raise ControllerValueError(f"leader indices must be integers in 0..{n - 1}, got {L.tolist()}")
        lead = np.zeros(n, dtype=bool)
        lead[L.astype(np.int64)] = True
    if not lead.any():
        raise GraphError("no leaders: at least one agent must be pinned to the virtual leader", unreachable=tuple(range(n)))
    if isinstance(n_neighbours, bool) or not isinstance(n_neighbours, (int, np.integer)) or n_neighbours < 1:
        raise ControllerValueError(f"n_neighbours must be an integer >= 1, got {n_neighbours!r}")
    D = np.hypot(*(P[:, None, :] - P[None, :, :]).transpose(2, 0, 1))
    A = np.zeros((n, n))
    b = lead.astype(float)
    li = np.flatnonzero(lead)
    if leader_links and len(li) > 1:
        A[np.ix_(li, li)] = 1.0
        A[li, li] = 0.0
    fol = np.flatnonzero(~lead)
    if len(fol):
        dist_to_leaders = D[np.ix_(fol, li)].min(axis=1)
        order = fol[np.lexsort((fol, np.round(dist_to_leaders / 1e-9)))]
        placed = lead.copy()
        for i in order:  # one row per follower; the candidate set grows, so this is inherently sequential
            cand = np.flatnonzero(placed)
            k = min(int(n_neighbours), len(cand))
            near = cand[np.lexsort((cand, np.round(D[i, cand] / 1e-9)))[:k]]
            A[i, near] = 1.0
            placed[i] = True
    bad = unreachable_agents(A, b)
    if len(bad):
        raise GraphError(f"topology has no directed spanning tree rooted at the virtual leader: agents {bad.tolist()} "
                         "are unreachable", unreachable=tuple(int(x) for x in bad))
    return A, b
