"""Communication graph, pinning to the virtual leader and local formation errors (SPEC §2).

``a_ij > 0`` means agent i *receives* agent j's state (directed graphs are
allowed); ``b_i > 0`` means i receives the virtual leader (VL).  With
formation offsets ``δ`` (from the formation reference) the local error of
agent i on any state x is

    e_i = Σ_j a_ij (x̃_i - x̃_j) + b_i (x̃_i - x_VL),   x̃ = x - δ,   γ_i = Σ_j a_ij + b_i

which in matrix form is ``e = M x̃ - b x_VL`` with ``M = diag(γ) - A``
(:func:`local_errors`).  The graph augmented with the VL must contain a
directed spanning tree rooted at the VL; :class:`CommGraph` refuses one
that does not and names the agents the VL cannot reach.
"""
from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np

from maps.topology import topology_adjacency

from .errors import GraphError

__all__ = ["CommGraph", "local_errors", "unreachable_agents"]


def unreachable_agents(adjacency: np.ndarray, pinning: np.ndarray) -> np.ndarray:
    """Indices of agents not reachable from the VL (information flows j → i when a_ij > 0)."""
    A = np.asarray(adjacency) > 0
    reached = np.asarray(pinning) > 0
    while True:
        new = reached | (A[:, reached].any(axis=1) if reached.any() else reached)
        if np.array_equal(new, reached):
            break
        reached = new
    return np.flatnonzero(~reached)


@dataclass(frozen=True, kw_only=True)
class CommGraph:
    """Adjacency + pinning of a team, validated (weights, spanning tree rooted at the VL)."""

    ids: tuple
    """Agent ids, in the order of the matrix rows."""
    adjacency: np.ndarray
    """[1] (n, n) a_ij ≥ 0 (1 = i receives j), zero diagonal."""
    pinning: np.ndarray
    """[1] (n,) b_i ≥ 0 (1 = i receives the virtual leader)."""
    gamma: np.ndarray = field(init=False, repr=False)
    """[1] (n,) γ_i = Σ_j a_ij + b_i (> 0 for every agent of a valid graph)."""
    M: np.ndarray = field(init=False, repr=False)
    """[1] (n, n) diag(γ) - A, so that local errors are ``M x̃ - b x_VL``."""

    def __post_init__(self):
        ids = tuple(str(i) for i in self.ids)
        n = len(ids)
        if n == 0:
            raise GraphError("a communication graph needs at least one agent")
        if len(set(ids)) != n:
            raise GraphError(f"duplicate agent ids in {ids}")
        A = np.array(self.adjacency, dtype=float)
        b = np.array(self.pinning, dtype=float).reshape(-1)
        if A.shape != (n, n):
            raise GraphError(f"adjacency must be ({n}, {n}) for {n} agents, got {A.shape}")
        if b.shape != (n,):
            raise GraphError(f"pinning must have {n} entries, got {b.shape}")
        if not (np.all(np.isfinite(A)) and np.all(np.isfinite(b))) or np.any(A < 0) or np.any(b < 0):
            raise GraphError("adjacency and pinning weights must be finite and non-negative")
        if np.any(np.diag(A) != 0):
            raise GraphError(f"a_ii must be 0 (an agent does not receive from itself): agents "
                             f"{[ids[i] for i in np.flatnonzero(np.diag(A))]}")
        bad = unreachable_agents(A, b)
        if len(bad):
            names = [ids[i] for i in bad]
            raise GraphError(f"no directed spanning tree rooted at the virtual leader: agent(s) {', '.join(names)} "
                             "receive no information from it; pin one of them (b_i = 1) or add an edge from a "
                             "reachable agent", unreachable=names)
        gamma = A.sum(axis=1) + b
        M = np.diag(gamma) - A
        for arr in (A, b, gamma, M):
            arr.setflags(write=False)
        object.__setattr__(self, "ids", ids)
        object.__setattr__(self, "adjacency", A)
        object.__setattr__(self, "pinning", b)
        object.__setattr__(self, "gamma", gamma)
        object.__setattr__(self, "M", M)

    @property
    def n(self) -> int:
        return len(self.ids)

    def index(self, agent_id: str) -> int:
        try:
            return self.ids.index(agent_id)
        except ValueError:
            raise GraphError(f"unknown agent {agent_id!r}; agents are {', '.join(self.ids)}") from None

    def neighbours(self, agent_id: str) -> tuple[str, ...]:
        """Ids agent ``agent_id`` receives from."""
        i = self.index(agent_id)
        return tuple(self.ids[j] for j in np.flatnonzero(self.adjacency[i]))

    @classmethod
    def from_neighbours(cls, ids: Sequence[str], receives: Mapping[str, Sequence[str]],
                        pinned: Sequence[str]) -> "CommGraph":
        """From ``{id: [ids it receives from]}`` (missing ids receive from nobody) and the pinned ids."""
        ids = tuple(ids)
        A, b = topology_adjacency(ids, receives, pinned, strict=True, error=GraphError)
        return cls(ids=ids, adjacency=A, pinning=b)

    @classmethod
    def complete(cls, ids: Sequence[str], pinned: Sequence[str] | None = None) -> "CommGraph":
        """Everyone receives from everyone; ``pinned`` None pins every agent."""
        ids = tuple(ids)
        n = len(ids)
        A = np.ones((n, n)) - np.eye(n)
        b = np.ones(n) if pinned is None else np.array([1.0 if k in set(pinned) else 0.0 for k in ids])
        return cls(ids=ids, adjacency=A, pinning=b)

    @classmethod
    def independent(cls, ids: Sequence[str]) -> "CommGraph":
        """No inter-agent edges, every agent pinned (each tracks the reference on its own)."""
        ids = tuple(ids)
        return cls(ids=ids, adjacency=np.zeros((len(ids), len(ids))), pinning=np.ones(len(ids)))

    def to_dict(self) -> dict:
        return {"ids": list(self.ids), "receives": {k: list(self.neighbours(k)) for k in self.ids},
                "pinned": [k for k, b in zip(self.ids, self.pinning) if b > 0]}


def local_errors(M: np.ndarray, pinning: np.ndarray, x_tilde: np.ndarray, x_ref: np.ndarray) -> np.ndarray:
    """Local formation errors ``M x̃ - b x_ref`` for states x̃ (n, d) (offsets already removed).

    ``x_ref`` is the VL's state, (d,) or per-agent (n, d) (rows of unpinned agents are ignored).
    """
    return M @ x_tilde - pinning[:, None] * x_ref
