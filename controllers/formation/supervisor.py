"""Per-step glue of the formation logic for a closed loop (SPEC §5–§6, Alg 5.1 / 6.1).

:class:`FormationSupervisor` is what a simulator (or a tracker node) calls
once per control step.  It owns no dynamics: it turns the team's positions
and a merged LiDAR cloud into the desired offsets, the leaders and the
communication topology for this step.

Per step (``step(positions, points, dt=...)``):

1. formation centre: given, or ``mean(x_i - δ_i)`` over the members (the
   centroid for centred offsets, the reference for offsets relative to a
   leader);
2. goal handling: when the centre is within ``goal_tolerance`` of the
   current goal, the next goal becomes current; at the first step and at
   every goal change the leaders are selected (:func:`select_leaders`),
   the topology rebuilt (:func:`build_topology`) and the gap shaper reset
   (Alg 5.1: "calculate centre, determine quadrant, assign leaders,
   create topology");
3. heading: given (e.g. the VL velocity direction), else towards the goal;
4. shaping: :class:`GapShaper` on the cloud; with a formation set the
   measured W drives :class:`VariableFormation` instead of the scales
   (Alg 6.1);
5. ``rotate_with_reference``: offsets are rotated by the heading change since
   the first step (circular references).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..errors import ControllerValueError
from .gaps import GapShaper, ShapeCommand, variable_gap_shaper
from .leaders import build_topology, select_leaders
from .params import FormationParams
from .shapes import FormationSet, FormationShape, rotate_offsets
from .variable import VariableCommand, VariableFormation

__all__ = ["FormationStep", "FormationSupervisor"]


def _ro(a):
    a = np.array(a, dtype=float)
    a.setflags(write=False)
    return a


@dataclass(frozen=True, kw_only=True)
class FormationStep:
    """What the controllers should use this step."""

    offsets: np.ndarray
    """[m] (n, 2) desired offsets δ_i now (shaped or blended, rotated when configured), world axes."""
    leaders: np.ndarray
    """Indices of the leaders (pinned to the VL / planned trajectory)."""
    adjacency: np.ndarray
    """[1] (n, n) a_ij = 1 when i receives j."""
    pinning: np.ndarray
    """[1] (n,) b_i = 1 for the leaders."""
    centre: np.ndarray
    """[m] formation centre used this step."""
    heading: float
    """[rad] direction of travel used this step."""
    goal: np.ndarray | None
    """[m] current goal of the formation centre (None without goals or when done)."""
    goal_index: int
    """Index of the current goal (== number of goals when all are reached)."""
    leaders_changed: bool
    """True when leaders / topology were (re)built this step (first step and after each reached goal)."""
    shape: ShapeCommand
    """The gap shaper's command (W, state, impassable, scales)."""
    variable: VariableCommand | None
    """The variable formation's command when a formation set is configured."""
    height: float
    """[m] commanded height for a quadrotor over the team (height_max without a formation set)."""
    impassable: bool
    """The way ahead is too narrow for this formation (or set): re-plan."""
    done: bool
    """All goals reached."""


class FormationSupervisor:
    """Leader selection + topology + shaping/variable formation, stepped by a closed loop.

    Parameters
    ----------
    shape : the nominal formation (members' offsets, rows in member order). With ``formation_set``
        it should be the set's widest formation.
    params : :class:`FormationParams`.
    goals : sequence of [x, y] goals for the formation centre (may be empty: give ``heading`` each step).
    formation_set : optional :class:`FormationSet` (continuously variable formation).
    goal_tolerance : [m] distance at which a goal counts as reached.
    n_leaders, candidates : leader selection options (:func:`select_leaders`).
    leader_fn : optional ``callable(centre, goal) -> leader indices`` used instead of
        :func:`select_leaders` at every goal (e.g. the decentralised choice agreed by
        :class:`LeaderConsensus` from the agents' own centre estimates).
    leaders, adjacency, pinning : a fixed team (e.g. a scenario's explicit topology / pinned list):
        with ``adjacency``, leaders default to the pinned agents (and pinning to the leaders); with
        only ``leaders``, the topology is built from them once.  No leader selection then happens.
    """

    def __init__(self, shape: FormationShape, params: FormationParams = FormationParams(), *, goals=(),
                 formation_set: FormationSet | None = None, goal_tolerance: float = 0.15,
                 n_leaders: int | None = None, candidates=None, leaders=None, adjacency=None, pinning=None,
                 leader_fn=None):
        if not isinstance(shape, FormationShape):
            raise ControllerValueError(f"shape must be a FormationShape, got {type(shape).__name__}")
        if formation_set is not None and formation_set.n_agents != shape.n:
            raise ControllerValueError(f"formation_set has {formation_set.n_agents} agents, the shape {shape.n}")
        self.shape = shape
        self.params = params
        self.set = formation_set
        self.goals = [np.asarray(g, dtype=float).reshape(2) for g in goals]
        if any(not np.all(np.isfinite(g)) for g in self.goals):
            raise ControllerValueError("goals must be finite [x, y] points")
        tol = float(goal_tolerance)
        if not (math.isfinite(tol) and tol > 0):
            raise ControllerValueError(f"goal_tolerance must be a positive distance in m, got {goal_tolerance!r}")
        self.goal_tolerance = tol
        self.n_leaders = n_leaders
        self.candidates = candidates
        if leader_fn is not None and not callable(leader_fn):
            raise ControllerValueError("leader_fn must be callable(centre, goal) -> leader indices")
        self.leader_fn = leader_fn
        self._fixed = adjacency is not None or leaders is not None
        if self._fixed:
            if leaders is not None:
                L = np.unique(np.asarray(leaders, dtype=np.int64).reshape(-1))
            elif pinning is not None:
                L = np.flatnonzero(np.asarray(pinning, dtype=float).reshape(-1) > 0)
            else:
                L = np.zeros(0, dtype=np.int64)
            if L.size == 0 or L.min() < 0 or L.max() >= shape.n:
                raise ControllerValueError(f"a fixed team needs leaders (indices in 0..{shape.n - 1} or pinned agents)")
            if adjacency is None:
                A, b = build_topology(formation_set.shapes[0].offsets if formation_set is not None else shape.offsets,
                                      L, n_neighbours=params.n_neighbours)
            else:
                A = np.asarray(adjacency, dtype=float)
                b = np.zeros(shape.n) if pinning is None else np.asarray(pinning, dtype=float).reshape(-1)
                if pinning is None:
                    b[L] = 1.0
                if A.shape != (shape.n, shape.n) or b.shape != (shape.n,):
                    raise ControllerValueError(f"adjacency must be ({shape.n}, {shape.n}) and pinning ({shape.n},)")
            self._A, self._b, self._L = A, b, L
        self.goal_index = 0
        self.leader_changes = 0
        self._started = False
        self._h0 = None
        self.vf = VariableFormation(formation_set, params) if formation_set is not None else None
        self.shaper: GapShaper | None = None
        self.leaders = self._L if self._fixed else None
        self.adjacency = self._A if self._fixed else None
        self.pinning = self._b if self._fixed else None

    @property
    def nominal(self) -> np.ndarray:
        return self.set.shapes[0].offsets if self.set is not None else self.shape.offsets

    def _select(self, centre, goal):
        if not self._fixed:
            if self.leader_fn is not None:
                L = np.unique(np.asarray(self.leader_fn(np.array(centre), np.array(goal)), dtype=np.int64).reshape(-1))
                if L.size == 0 or L.min() < 0 or L.max() >= self.shape.n:
                    raise ControllerValueError(f"leader_fn returned {L.tolist()}; expected indices in 0..{self.shape.n - 1}")
                self.leaders = L
            else:
                self.leaders = select_leaders(self.nominal, centre, goal, self.n_leaders, candidates=self.candidates)
            self.adjacency, self.pinning = build_topology(self.nominal, self.leaders, n_neighbours=self.params.n_neighbours)
        if self.set is not None:
            self.shaper = variable_gap_shaper(self.set, self.leaders, self.params)
        else:
            self.shaper = GapShaper(self.nominal, self.leaders, self.params)
        self.leader_changes += 1

    def step(self, positions, points, *, dt: float, centre=None, heading: float | None = None) -> FormationStep:
        """One control step: ``positions`` (n, 2) members' positions, ``points`` (K, 2) merged LiDAR cloud
        (world frame; at least the leaders' scans), ``dt`` [s] since the last step; ``centre`` / ``heading``
        override the computed ones."""
        X = np.asarray(positions, dtype=float)
        n = self.shape.n
        if X.shape != (n, 2) or not np.all(np.isfinite(X)):
            raise ControllerValueError(f"positions must be a finite ({n}, 2) array of the formation members")
        c = (X - self.nominal).mean(axis=0) if centre is None else np.asarray(centre, dtype=float).reshape(2)
        changed = False
        goal = self.goals[self.goal_index] if self.goal_index < len(self.goals) else None
        if goal is not None and self._started and np.hypot(*(c - goal)) <= self.goal_tolerance:
            self.goal_index += 1
            goal = self.goals[self.goal_index] if self.goal_index < len(self.goals) else None
            if goal is not None:
                changed = True
        done = bool(self.goals) and self.goal_index >= len(self.goals)
        if heading is None:
            if goal is None:
                if self._started and done:
                    heading = self._last_heading
                else:
                    raise ControllerValueError("no goal to head for: pass heading (e.g. the reference's direction)")
            else:
                heading = math.atan2(goal[1] - c[1], goal[0] - c[0])
        h = float(heading)
        if self._h0 is None:
            self._h0 = h
        if not self._started:
            sel_goal = goal if goal is not None else c + [math.cos(h), math.sin(h)]
            self._select(c, sel_goal)
            changed = True
            self._started = True
        elif changed:
            self._select(c, goal)
        rot = (h - self._h0) if self.params.rotate_with_reference else 0.0
        if rot:
            self.shaper.set_offsets(rotate_offsets(self.nominal, rot))
        LP = X[self.leaders]
        cmd = self.shaper.update(points, c, h, LP, dt=dt, team_positions=X)
        vc = None
        if self.vf is not None:
            vc = self.vf.update(cmd.W, dt)
            off = rotate_offsets(vc.offsets, rot) if rot else vc.offsets
            height = vc.height
            imp = vc.impassable or cmd.impassable
        else:
            off = cmd.apply(rotate_offsets(self.nominal, rot) if rot else self.nominal)
            height = self.params.height_max
            imp = cmd.impassable
        self._last_heading = h
        leaders = self.leaders.copy()
        leaders.setflags(write=False)
        return FormationStep(offsets=_ro(off), leaders=leaders, adjacency=_ro(self.adjacency),
                             pinning=_ro(self.pinning), centre=_ro(c), heading=h, goal=None if goal is None else _ro(goal),
                             goal_index=self.goal_index, leaders_changed=changed, shape=cmd, variable=vc,
                             height=float(height), impassable=bool(imp), done=done)
