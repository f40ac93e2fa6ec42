"""The one place that makes GTSAM keys.

A support state of agent ``a`` (0-based index in the problem) at support
index ``k`` is the vector variable ``x`` with symbol index ``a · 2^20 + k``
(``gtsam.symbol('x', ...)``).  Sorting keys therefore orders states
agent-major, time-minor, which is what :func:`gtsam.utilities.extractVectors`
returns and what the batched factors rely on.
"""
from __future__ import annotations

import gtsam

__all__ = ["STATE_CHAR", "MAX_SUPPORT", "MAX_AGENTS", "state_key", "state_keys", "decode_state_key"]

STATE_CHAR = "x"
_SHIFT = 20
MAX_SUPPORT = 1 << _SHIFT
"""Largest number of support states per agent."""
MAX_AGENTS = 1 << 16
"""Largest number of agents in one problem."""


def state_key(agent: int, k: int) -> int:
    """GTSAM key of agent ``agent``'s support state ``k``."""
    if not (0 <= agent < MAX_AGENTS and 0 <= k < MAX_SUPPORT):
        raise ValueError(f"state key out of range: agent {agent} (< {MAX_AGENTS}), k {k} (< {MAX_SUPPORT})")
    return gtsam.symbol(STATE_CHAR, (agent << _SHIFT) | k)


def state_keys(n_agents: int, n_support: int):
    """(n_agents, n_support) int64 array of :func:`state_key` for every agent and support index (vectorised: a
    symbol is the character in the top byte, the index below it)."""
    import numpy as np

    if not (0 <= n_agents <= MAX_AGENTS and 0 <= n_support <= MAX_SUPPORT):
        raise ValueError(f"state keys out of range: {n_agents} agents (≤ {MAX_AGENTS}), {n_support} supports "
                         f"(≤ {MAX_SUPPORT})")
    idx = (np.arange(n_agents, dtype=np.int64)[:, None] << _SHIFT) | np.arange(n_support, dtype=np.int64)[None, :]
    return (np.int64(ord(STATE_CHAR)) << np.int64(56)) | idx


def decode_state_key(key: int) -> tuple[int, int]:
    """Inverse of :func:`state_key`: ``(agent, k)``."""
    s = gtsam.Symbol(key)
    if chr(s.chr()) != STATE_CHAR:
        raise ValueError(f"key {key} is not a state key")
    i = s.index()
    return i >> _SHIFT, i & (MAX_SUPPORT - 1)
