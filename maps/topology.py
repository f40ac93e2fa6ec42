"""Communication topology → adjacency: the one builder (issue 12).

A scenario's ``topology`` maps an agent id to the ids it receives from
(:func:`maps.scenario` parses it); the consensus laws need the matrix
``A[i, j] = 1`` when ``members[i]`` receives from ``members[j]`` and the pinning
vector ``b[i] = 1`` for the members that see the reference.
"""
from __future__ import annotations

from collections.abc import Mapping, Sequence

import numpy as np

from .errors import MapValueError

__all__ = ["topology_adjacency"]


def topology_adjacency(members: Sequence[str], receives: Mapping[str, Sequence[str]], pinned: Sequence[str] = (), *,
                       strict: bool = False, error: type[Exception] = MapValueError) -> tuple[np.ndarray, np.ndarray]:
    """``(A, b)``: float ``(n, n)`` adjacency and ``(n,)`` pinning of ``members`` (in that order).

    ``strict=False``: a sub-team — entries and pinned ids naming agents outside ``members`` are
    skipped.  ``strict=True``: the whole team — an unknown id, an agent receiving from itself or
    an unknown pinned id raises ``error`` (e.g. ``controllers.errors.GraphError``).  Ids missing
    from ``receives`` receive from nobody.
    """
    ids = tuple(members)
    pos = {k: i for i, k in enumerate(ids)}
    n = len(ids)
    A = np.zeros((n, n))
    for k, nbs in receives.items():
        if k not in pos:
            if strict:
                raise error(f"topology names unknown agent {k!r}; agents are {', '.join(ids)}")
            continue
        for j in nbs:
            if j not in pos:
                if strict:
                    raise error(f"agent {k!r} receives from unknown agent {j!r}")
                continue
            if j == k and strict:
                raise error(f"agent {k!r} cannot receive from itself")
            A[pos[k], pos[j]] = 1.0
    b = np.zeros(n)
    for k in pinned:
        if k not in pos:
            if strict:
                raise error(f"pinned agent {k!r} is not in the team ({', '.join(ids)})")
            continue
        b[pos[k]] = 1.0
    return A, b
