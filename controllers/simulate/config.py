"""Simulator inputs: :class:`SimConfig` (settings), :class:`Team` (agents, graph, offsets, goals) and
:class:`FormationUpdate` (what a formation hook changes from a control step on)."""
from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np

from maps.params import params_from_mapping
from maps.validate import check_fields

from ..errors import ControllerValueError
from ..graph import CommGraph
from ..models import AgentConfig

__all__ = ["SimConfig", "Team", "FormationUpdate"]

@dataclass(frozen=True, kw_only=True)
class SimConfig:
    """Simulator settings."""

    dt: float = 0.01
    """[s] control and integration step (100 Hz)."""
    t_max: float = 100.0
    """[s] timeout."""
    record_every: int = 1
    """[steps] record one sample every this many steps (1 = all)."""
    stop_on_goal: bool = True
    """Stop when the reference is at rest and every agent holds its target."""
    goal_tolerance: float = 0.05
    """[m] distance of an agent's formation point to its target that counts as 'at goal'."""
    goal_hold: float = 0.0
    """[s] how long every agent must stay within goal_tolerance before the run stops on goal."""
    collision: str = "stop"
    """``stop`` (end the run, status collision), ``count`` (record and continue) or ``off``."""
    z_separation: float = 0.3
    """[m] quadrotors closer than this in height can collide with each other (2WMRs never with quadrotors)."""
    stuck_window: float = 0.0
    """[s] window of the stuck test (0 = off): no improvement of the distance to target within it -> 'stuck'."""
    stuck_threshold: float = 0.05
    """[m] improvement of the distance to target that resets the stuck timer."""
    convergence_tolerance: float = 0.1
    """[m] team formation error below which the run counts as converged (metrics)."""
    formation_point: str = "auto"
    """2WMR point used in the formation: ``auto`` (hand under SMC, centre under TSMC), ``hand`` or ``centre``."""
    seed: int = 0
    """Seed of the numpy Generator for gusts and sensor noise."""
    ground_acceleration: bool = False
    """Communicate each 2WMR's centripetal acceleration ``v·ω`` (over g, last command) as its θ-equivalent
    instead of dropping it, so that a 2WMR following neighbours on a curve gets their acceleration as
    feed-forward (the along-track part ``v̇`` is still dropped: for a kinematic unicycle it is an impulse
    train).  Off by default (SPEC §2's 'drop that term'); formation scenarios on curved paths turn it on."""
    lidar_ignores_team: bool = False
    """Drop LiDAR returns that hit another 2WMR of the team (matched against its known position and body
    radius) before the hooks see a scan: the APF then avoids obstacles only and the formation controller
    alone keeps the agents apart (a column of 2WMRs would otherwise brake on the robot ahead).  The
    teammate still occludes what is behind it (those beams report no return)."""
    lidar_team_keep_within: float = 0.0
    """[m] with ``lidar_ignores_team``, teammate returns at a range below this are kept: the APF still pushes off
    a teammate that comes this close (0 = drop them all).  0.3–0.45 for burgers keeps a safety margin
    without braking a column whose spacing is larger."""
    impassable_hold: float = 2.0
    """[s] how long a formation hook must report the way ahead impassable before the run ends (status
    ``impassable``); brief misdetections while a gap comes into view do not end it."""

    def __post_init__(self):
        # float() errors of non-numbers propagate as before (accept="float-raw")
        check_fields(self, positive=("dt", "t_max", "goal_tolerance", "z_separation", "stuck_threshold",
                                     "convergence_tolerance"),
                     nonneg=("goal_hold", "stuck_window", "impassable_hold", "lidar_team_keep_within"),
                     error=ControllerValueError, accept="float-raw")
        if self.dt > self.t_max:
            raise ControllerValueError(f"SimConfig.dt ({self.dt}) must not exceed t_max ({self.t_max})")
        if int(self.record_every) != self.record_every or self.record_every < 1:
            raise ControllerValueError(f"SimConfig.record_every must be a positive integer, got {self.record_every!r}")
        object.__setattr__(self, "record_every", int(self.record_every))
        if self.collision not in ("stop", "count", "off"):
            raise ControllerValueError(f"SimConfig.collision must be stop, count or off, got {self.collision!r}")
        if self.formation_point not in ("auto", "hand", "centre"):
            raise ControllerValueError(f"SimConfig.formation_point must be auto, hand or centre, got {self.formation_point!r}")
        object.__setattr__(self, "stop_on_goal", bool(self.stop_on_goal))
        object.__setattr__(self, "ground_acceleration", bool(self.ground_acceleration))
        object.__setattr__(self, "lidar_ignores_team", bool(self.lidar_ignores_team))
        object.__setattr__(self, "seed", int(self.seed))

    @classmethod
    def from_overrides(cls, overrides: Mapping | None, *, where: str = "", **base) -> "SimConfig":
        """Defaults, then ``base``, then ``overrides`` (e.g. a scenario's ``sim`` section); unknown names raise
        (:func:`maps.params.params_from_mapping`; ``where`` names the section in errors)."""
        return params_from_mapping(cls, overrides, where=where, base=base, error=ControllerValueError,
                                   noun="sim parameter")


@dataclass(frozen=True, kw_only=True)
class Team:
    """Agents, communication graph, formation offsets and optional per-agent goal sequences."""

    agents: tuple
    """:class:`AgentConfig` in the graph's order."""
    graph: CommGraph
    """Who receives whom; pinned agents receive the reference."""
    offsets: np.ndarray | None = None
    """[m] (n, 2) formation offsets δ_i from the reference (None = zeros: consensus)."""
    goals: tuple = ()
    """Per-agent goal sequences ((K_i, 2) arrays, empty tuple for none); an agent with goals tracks them
    (advancing at goal_tolerance) instead of the team reference."""

    def __post_init__(self):
        agents = tuple(self.agents)
        if not agents or not all(isinstance(a, AgentConfig) for a in agents):
            raise ControllerValueError("a team needs a non-empty tuple of AgentConfig")
        ids = tuple(a.id for a in agents)
        if ids != self.graph.ids:
            raise ControllerValueError(f"team agent ids {ids} must match the graph's ids {self.graph.ids} (same order)")
        n = len(agents)
        off = np.zeros((n, 2)) if self.offsets is None else np.array(self.offsets, dtype=float)
        if off.shape != (n, 2) or not np.all(np.isfinite(off)):
            raise ControllerValueError(f"offsets must be a finite ({n}, 2) array, got shape {off.shape}")
        off.setflags(write=False)
        object.__setattr__(self, "agents", agents)
        object.__setattr__(self, "offsets", off)
        goals = tuple(self.goals)
        if goals:
            if len(goals) != n:
                raise ControllerValueError(f"goals must have one (possibly empty) sequence per agent ({n}), got {len(goals)}")
            clean = []
            for a, gseq in zip(agents, goals):
                g = np.array(gseq, dtype=float).reshape(-1, 2) if len(gseq) else np.zeros((0, 2))
                if not np.all(np.isfinite(g)):
                    raise ControllerValueError(f"agent {a.id!r}: goals must be finite (x, y) points")
                if len(g) and not self.graph.pinning[ids.index(a.id)] > 0:
                    raise ControllerValueError(f"agent {a.id!r} has its own goals but is not pinned; pin it")
                g.setflags(write=False)
                clean.append(g)
            goals = tuple(clean)
        object.__setattr__(self, "goals", goals)

    @property
    def ids(self) -> tuple:
        return self.graph.ids

    @property
    def n(self) -> int:
        return len(self.agents)


@dataclass(frozen=True, kw_only=True)
class FormationUpdate:
    """What a formation hook changes from the current control step on (team order; None = keep).

    Built once per control step, so it is checked lightly here (shapes and
    finiteness are checked by the simulator when it applies the update).
    """

    offsets: np.ndarray | None = None
    """[m] (n, 2) desired offsets δ_i from the reference."""
    offset_rates: np.ndarray | None = None
    """[m/s] (n, 2) dδ_i/dt, the velocity feed-forward of changing offsets (None with new offsets: zeros)."""
    graph: CommGraph | None = None
    """New communication graph (same ids and order as the team)."""
    reference: tuple | None = None
    """``(p, v, a)`` [m, m/s, m/s²]: each (2,) (one virtual leader for every pinned agent) or (n, 2) (one row
    per agent: a pinned agent tracks its own row); replaces the precomputed reference until the next one."""
    heights: np.ndarray | None = None
    """[m] (n,) commanded heights (quadrotor entries are used)."""
    done: bool = False
    """Every formation goal is reached: the run stops once every agent holds its target."""
    impassable: bool = False
    """The way ahead is narrower than the formation can become (SPEC §5.2, §6)."""
