"""Decentralised formation centre and confidence-based leader consensus (SPEC §5.3, (5.6)–(5.9)).

Centre estimate (5.6)
    Every agent i keeps an estimate x̃_ci and updates it, once per step, as

        x̃_ci(t) = ( Σ_j a_ij x̃_cj(t - T_ij) + ν_i(t) ) / ( Σ_j a_ij + 1 )

    with random bounded delays ``T_ij`` ∈ {1, …, D} steps (drawn per edge
    and per step from a seeded generator; ``D = max(1, round(delay_max/dt))``,
    at least one step because a message sent now is read at the next step).

Direct term ν_i (5.7)–(5.9), corrected
    As printed, (5.7) averages the neighbours' *positions* with weights
    F (5.8) that give every distinct offset value (per axis) of i's closed
    neighbourhood the same total weight; that equals the centre only when
    those distinct values are symmetric about it (e.g. not for a
    neighbourhood that only holds the top row of a square).  SPEC §5.3 says
    the agent uses its own position minus its offset, so we average the
    neighbours' (delayed) positions **minus their offsets**:

        ν_i = Σ_{j ∈ N_i ∪ {i}} F_ij (x_j(t - T_ij) - δ_j) / Σ_j F_ij      (per axis)

    with F from (5.8)–(5.9) (``share_weights=True``) or uniform weights.
    Every term is then exactly the centre when the agents are in formation,
    whatever the weights.

What it converges to
    The update is a contraction (factor max d_i/(d_i+1) < 1 in the ∞-norm,
    delays bounded), so for static agents it converges geometrically to the
    unique fixed point ``x̃ = (I + L)^{-1} ν̄`` whatever the initial
    estimates, and the fixed point is a convex combination of the
    ``x_j - δ_j``.  In formation this is the true centre on any graph; off
    formation it stays within the spread of the ``x_j - δ_j`` (it is not
    the centroid of the team); moving at speed v it lags by at most
    ``(d_max + 1)·v·D·dt``.

Leader consensus
    Each agent selects leaders from its own centre estimate and rates the
    choice with ``C = exp(-D)``.  SPEC's ``D = 2kπ/n - |atan2(y_G - y_c,
    x_G - x_c)|`` measures the goal bearing against region k's *boundary*,
    which would make C largest where the choice is least certain; we take D
    as the angular distance between the goal bearing and the direction of the
    leaders' mean offset (for a regular polygon: the bisector of region k),
    so ``D`` ∈ [0, π/n] for a correct choice of an n-gon, C is largest when
    the goal is straight through the middle of the leading side, and
    "greater C is better" (SPEC).  Agents forward the better-confidence
    choice they hold or receive, never adopt their own echoed message, and
    are reset (with fresh own choices) at each goal.
"""
from __future__ import annotations

import math

import numpy as np

from ..errors import ControllerValueError
from .leaders import goal_direction, select_leaders_batch
from .params import FormationParams
from .shapes import as_offsets

__all__ = ["share_weights", "CentreEstimator", "leader_confidence", "decentralised_choices", "LeaderConsensus"]


def _adjacency(A, n: int) -> np.ndarray:
    M = np.asarray(A, dtype=float)
    if M.shape != (n, n):
        raise ControllerValueError(f"adjacency must be ({n}, {n}) for {n} agents, got {M.shape}")
    if not np.all(np.isfinite(M)) or np.any(M < 0) or np.any(np.diag(M) != 0):
        raise ControllerValueError("adjacency must be finite, non-negative with a zero diagonal (a_ij = 1: i receives j)")
    return (M > 0).astype(float)


def _rng(rng) -> np.random.Generator:
    if isinstance(rng, np.random.Generator):
        return rng
    if rng is None or isinstance(rng, (int, np.integer)):
        return np.random.default_rng(rng)
    raise ControllerValueError(f"rng must be a numpy Generator, an integer seed or None, got {type(rng).__name__}")


def share_weights(offsets, adjacency) -> np.ndarray:
    """(5.8)–(5.9): F[i, j, l] = 1 / #{k ∈ N*_i : δ_kl = δ_jl} for j ∈ N*_i = N_i ∪ {i}, else 0.

    Within agent i's closed neighbourhood, every distinct offset value on
    axis l gets total weight 1, shared by the agents that have it.
    """
    P = as_offsets(offsets)
    n = len(P)
    As = _adjacency(adjacency, n) + np.eye(n)
    scale = max(1.0, float(np.abs(P).max()))
    same = np.abs(P[:, None, :] - P[None, :, :]) <= 1e-9 * scale  # (j, k, l): δ_kl == δ_jl
    count = np.einsum("ik,jkl->ijl", As, same.astype(float))  # (i, j, l)
    with np.errstate(divide="ignore"):
        F = np.where(As[:, :, None] > 0, 1.0 / np.maximum(count, 1.0), 0.0)
    return F


class CentreEstimator:
    """Decentralised centre estimates of all agents, stepped together (module docstring).

    Parameters
    ----------
    offsets : (n, 2) desired offsets δ_i from the formation centre.
    adjacency : (n, n) a_ij > 0 when i receives j's messages.
    dt : [s] step (time between estimator updates).
    params : :class:`FormationParams` (``delay_max``, ``share_weights``).
    rng : numpy Generator or seed for the delays.
    positions : (n, 2) initial positions; initial estimates are ``x_i - δ_i`` unless ``initial`` is given.
    initial : (n, 2) initial estimates (optional).
    """

    def __init__(self, offsets, adjacency, *, dt: float, params: FormationParams = FormationParams(), rng=None,
                 positions=None, initial=None):
        self.offsets = as_offsets(offsets)
        n = len(self.offsets)
        self.A = _adjacency(adjacency, n)
        d = float(dt)
        if not (math.isfinite(d) and d > 0):
            raise ControllerValueError(f"dt must be a positive time in s, got {dt!r}")
        self.dt = d
        self.params = params
        self.rng = _rng(rng)
        self.delay_steps = max(1, int(round(params.delay_max / d)))
        self.F = share_weights(self.offsets, self.A) if params.share_weights else \
            np.repeat((self.A + np.eye(n))[:, :, None], 2, axis=2)
        self._deg = self.A.sum(axis=1)
        self.reset(positions, initial)

    @property
    def n(self) -> int:
        return len(self.offsets)

    def _pos(self, positions) -> np.ndarray:
        x = np.asarray(positions, dtype=float)
        if x.shape != (self.n, 2) or not np.all(np.isfinite(x)):
            raise ControllerValueError(f"positions must be a finite ({self.n}, 2) array")
        return x

    def reset(self, positions=None, initial=None) -> None:
        """Restart the histories (positions default to the offsets around the origin)."""
        x = self.offsets.copy() if positions is None else self._pos(positions)
        est = x - self.offsets if initial is None else self._pos(initial)
        L = self.delay_steps + 1
        self._pos_hist = np.repeat(x[None], L, axis=0)
        self._est_hist = np.repeat(est[None], L, axis=0)
        self.t = 0  # index of the newest history slot
        self.estimates = est.copy()

    def step(self, positions) -> np.ndarray:
        """Advance one step with the agents' current positions (n, 2); returns the new estimates (n, 2)."""
        x = self._pos(positions)
        n, L = self.n, self.delay_steps + 1
        T = self.rng.integers(1, self.delay_steps + 1, size=(n, n))  # delay of edge (i <- j), in steps
        T = np.minimum(T, self.t + 1)  # before the history fills, read the oldest entry there is
        slot = (self.t + 1 - T) % L  # slot t+1 will hold 'now'; t+1-T is T steps ago
        cols = np.broadcast_to(np.arange(n), (n, n))
        est_del = self._est_hist[slot, cols]  # (i, j, 2)
        pos_del = self._pos_hist[slot, cols]
        z = pos_del - self.offsets[None, :, :]
        z[np.arange(n), np.arange(n)] = x - self.offsets  # own term: no delay
        nu = (self.F * z).sum(axis=1) / self.F.sum(axis=1)
        new = ((self.A[:, :, None] * est_del).sum(axis=1) + nu) / (self._deg + 1.0)[:, None]
        self.t += 1
        k = self.t % L
        self._pos_hist[k] = x
        self._est_hist[k] = new
        self.estimates = new
        return new.copy()

    def fixed_point(self, positions) -> np.ndarray:
        """The estimates static agents at ``positions`` converge to: ``(I + L)^{-1} ν``."""
        x = self._pos(positions)
        z = x - self.offsets
        nu = np.einsum("ijl,jl->il", self.F, z) / self.F.sum(axis=1)
        M = np.diag(self._deg + 1.0) - self.A
        return np.linalg.solve(M, nu)


def leader_confidence(offsets, leader_masks, centres, goal) -> tuple[np.ndarray, np.ndarray]:
    """``(C, D)`` per row: D [rad] = angle between the goal bearing from ``centres`` (m, 2) and the
    leaders' mean offset direction (masks (m, n)); C = exp(-D) (see module docstring)."""
    P = as_offsets(offsets)
    M = np.asarray(leader_masks, dtype=bool).reshape(-1, len(P))
    if not M.any(axis=1).all():
        raise ControllerValueError("every leader mask must select at least one agent")
    g = goal_direction(np.asarray(centres, dtype=float).reshape(-1, 2), goal)
    mean = (M[:, :, None] * P[None]).sum(axis=1) / M.sum(axis=1)[:, None]
    ang_l = np.arctan2(mean[:, 1], mean[:, 0])
    ang_g = np.arctan2(g[:, 1], g[:, 0])
    D = np.abs(np.angle(np.exp(1j * (ang_g - ang_l))))
    return np.exp(-D), D


def decentralised_choices(offsets, estimates, goal, n_leaders: int | None = None, *, candidates=None):
    """Each agent's own leader choice from its own centre estimate: ``(masks (n, n), C (n,))``."""
    E = np.asarray(estimates, dtype=float).reshape(-1, 2)
    masks = select_leaders_batch(offsets, E, goal, n_leaders, candidates=candidates)
    C, _ = leader_confidence(offsets, masks, E, goal)
    return masks, C


class LeaderConsensus:
    """Confidence-based agreement on one leader choice (SPEC §5.3), with random bounded delays.

    Every agent holds a message (origin, confidence); the choice travels with
    its origin (``choices[origin]``).  Each step agent i reads its neighbours'
    held messages (delayed by 1…D steps), drops those whose origin is i (its
    own echo), and adopts the best one if it beats what it holds (higher C;
    equal C: lower origin).  On a strongly connected graph all agents hold the
    globally best-confidence choice after at most (diameter × D) steps.
    """

    def __init__(self, adjacency, *, delay_steps: int = 1, rng=None):
        A = np.asarray(adjacency, dtype=float)
        if A.ndim != 2 or A.shape[0] != A.shape[1]:
            raise ControllerValueError(f"adjacency must be square, got shape {A.shape}")
        self.A = _adjacency(A, A.shape[0]) > 0
        if isinstance(delay_steps, bool) or not isinstance(delay_steps, (int, np.integer)) or delay_steps < 1:
            raise ControllerValueError(f"delay_steps must be an integer >= 1, got {delay_steps!r}")
        self.delay_steps = int(delay_steps)
        self.rng = _rng(rng)
        self.choices = None

    @property
    def n(self) -> int:
        return self.A.shape[0]

    def reset(self, choices, confidences) -> None:
        """Start a new round (at each goal) with every agent's own choice (n, n) bool and confidence (n,)."""
        ch = np.asarray(choices, dtype=bool)
        c = np.asarray(confidences, dtype=float).reshape(-1)
        if ch.shape != (self.n, self.n) or c.shape != (self.n,) or not np.all(np.isfinite(c)):
            raise ControllerValueError(f"choices must be ({self.n}, {self.n}) bool and confidences ({self.n},) finite")
        self.choices = ch.copy()
        self.own_conf = c.copy()
        L = self.delay_steps + 1
        self.origin = np.arange(self.n)
        self.conf = c.copy()
        self._o_hist = np.repeat(self.origin[None], L, axis=0)
        self._c_hist = np.repeat(self.conf[None], L, axis=0)
        self.t = 0

    def update_own(self, confidences, choices=None) -> None:
        """Re-rate the agents' own choices mid-round (e.g. after their centre estimates improved).

        Agents currently holding their own message take the new confidence;
        copies of their old message still travelling are echoes to them and
        are ignored when they come back.
        """
        if self.choices is None:
            raise ControllerValueError("call reset(choices, confidences) before update_own()")
        c = np.asarray(confidences, dtype=float).reshape(-1)
        if c.shape != (self.n,) or not np.all(np.isfinite(c)):
            raise ControllerValueError(f"confidences must be ({self.n},) finite")
        if choices is not None:
            ch = np.asarray(choices, dtype=bool)
            if ch.shape != (self.n, self.n):
                raise ControllerValueError(f"choices must be ({self.n}, {self.n}) bool")
            self.choices = ch.copy()
        self.own_conf = c.copy()
        mine = self.origin == np.arange(self.n)
        self.conf = np.where(mine, c, self.conf)

    def step(self) -> np.ndarray:
        """One exchange; returns the origin whose choice each agent now holds (n,)."""
        if self.choices is None:
            raise ControllerValueError("call reset(choices, confidences) before step()")
        n, L = self.n, self.delay_steps + 1
        T = np.minimum(self.rng.integers(1, self.delay_steps + 1, size=(n, n)), self.t + 1)
        slot = (self.t + 1 - T) % L
        cols = np.broadcast_to(np.arange(n), (n, n))
        o = self._o_hist[slot, cols]  # (i, j) origin of j's message as read by i
        c = self._c_hist[slot, cols]
        ok = self.A & (o != np.arange(n)[:, None])  # an edge, and not i's own echo
        key_c = np.where(ok, c, -np.inf)
        best_c = key_c.max(axis=1)
        cand = ok & (key_c == best_c[:, None])
        best_o = np.where(cand, o, n).min(axis=1)
        better = (best_c > self.conf) | ((best_c == self.conf) & (best_o < self.origin) & np.isfinite(best_c))
        self.origin = np.where(better, best_o, self.origin)
        self.conf = np.where(better, best_c, self.conf)
        self.t += 1
        k = self.t % L
        self._o_hist[k] = self.origin
        self._c_hist[k] = self.conf
        return self.origin.copy()

    @property
    def agreed(self) -> bool:
        """True when every agent holds the same origin."""
        return self.choices is not None and bool(np.all(self.origin == self.origin[0]))

    def held_choices(self) -> np.ndarray:
        """(n, n) bool: the leader mask each agent currently follows."""
        return self.choices[self.origin]

    def run(self, max_steps: int = 1000) -> int:
        """Step until the held origins stop changing for ``delay_steps + 1`` steps and agree; returns steps taken."""
        stable = 0
        for k in range(1, int(max_steps) + 1):
            before = self.origin.copy()
            self.step()
            stable = stable + 1 if np.array_equal(before, self.origin) else 0
            if stable > self.delay_steps and self.agreed:
                return k
        return int(max_steps)
