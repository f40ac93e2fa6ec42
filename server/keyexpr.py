"""Every Zenoh key expression tvf uses, in one place (DESIGN.md §4).

The prefix is configurable (default ``tvf/v1``); ids (planner, team, agent)
match ``[A-Za-z0-9_]+`` so that they map onto ROS namespaces and can never
inject key-expression syntax (``*``, ``**``, ``/``, ``$``, ``?``, ``#``).

==========================================  ===============================================
key                                         use
==========================================  ===============================================
``<p>/plan``                                queryable of every planner: PlanRequest → PlanReply
``<p>/planners/<id>/plan``                  queryable of one planner (client fail-over)
``<p>/teams/<team>/trajectory/<agent>``     AgentTrajectory, published; latest value via get
``<p>/teams/<team>/roles``                  RoleAssignment, published; latest value via get
``<p>/robots/<agent>/state``                RobotState (trackers)
``<p>/teams/<team>/legs``                   TeamLegs: the plan's leg schedule; latest value via get
``<p>/teams/<team>/formation``              FormationState: the coordinator tracker's formation decision
``<p>/robots/<agent>/scan``                 LidarScan (ground trackers, at the LiDAR rate)
``<p>/robots/<agent>/centre``               CentreEstimate (decentralised centre estimate, SPEC §5.3)
``<p>/alive/planner/<id>``                  liveliness token of a planner service
``<p>/alive/tracker/<agent>``               liveliness token of a tracker
``<ns><agent>/plan``, ``<ns><agent>/odom``  ROS 2 CDR (bridge-style keys, :mod:`server.ros2`)
==========================================  ===============================================
"""
from __future__ import annotations

import re
from dataclasses import dataclass

from .errors import InvalidIdError

__all__ = ["DEFAULT_PREFIX", "ID_PATTERN", "validate_id", "is_valid_id", "validate_prefix", "Keys"]

DEFAULT_PREFIX = "tvf/v1"
ID_PATTERN = r"[A-Za-z0-9_]+"
_ID_RE = re.compile(ID_PATTERN + r"\Z")
_CHUNK_RE = re.compile(r"[A-Za-z0-9_\-.]+\Z")
MAX_ID_LEN = 64


def is_valid_id(value) -> bool:
    return isinstance(value, str) and 0 < len(value) <= MAX_ID_LEN and _ID_RE.match(value) is not None


def validate_id(value, what: str = "id") -> str:
    """Return ``value`` if it is a valid id (``[A-Za-z0-9_]+``, at most 64 characters), else raise :class:`InvalidIdError`."""
    if not is_valid_id(value):
        raise InvalidIdError(f"{what} must match {ID_PATTERN} (1–{MAX_ID_LEN} characters), got {value!r}")
    return value


def validate_prefix(prefix) -> str:
    """A key prefix: ``/``-separated chunks of ``[A-Za-z0-9_.-]``, no wildcards, no leading/trailing ``/``."""
    if not isinstance(prefix, str) or not prefix or any(not _CHUNK_RE.match(c) for c in prefix.split("/")):
        raise InvalidIdError(f"key prefix must be '/'-separated chunks of [A-Za-z0-9_.-] without wildcards "
                             f"(e.g. {DEFAULT_PREFIX!r}), got {prefix!r}")
    return prefix


@dataclass(frozen=True)
class Keys:
    """Key expressions under one prefix.  Methods validate every id they are given."""

    prefix: str = DEFAULT_PREFIX
    ros2_namespace: str = ""
    """Optional chunk(s) put before ``<agent>/plan`` / ``<agent>/odom`` (e.g. ``"sim"`` → ``sim/a1/plan``)."""

    def __post_init__(self):
        validate_prefix(self.prefix)
        if self.ros2_namespace:
            validate_prefix(self.ros2_namespace)

    # ---------------------------------------------------------------- planning
    @property
    def plan(self) -> str:
        return f"{self.prefix}/plan"

    def planner_plan(self, planner_id: str) -> str:
        return f"{self.prefix}/planners/{validate_id(planner_id, 'planner id')}/plan"

    @property
    def any_planner_plan(self) -> str:
        return f"{self.prefix}/planners/*/plan"

    # ---------------------------------------------------------------- teams
    def trajectory(self, team: str, agent: str) -> str:
        return f"{self.prefix}/teams/{validate_id(team, 'team id')}/trajectory/{validate_id(agent, 'agent id')}"

    def team_trajectories(self, team: str) -> str:
        return f"{self.prefix}/teams/{validate_id(team, 'team id')}/trajectory/*"

    def roles(self, team: str) -> str:
        return f"{self.prefix}/teams/{validate_id(team, 'team id')}/roles"

    @property
    def all_trajectories(self) -> str:
        return f"{self.prefix}/teams/*/trajectory/*"

    @property
    def all_roles(self) -> str:
        return f"{self.prefix}/teams/*/roles"

    @property
    def all_legs(self) -> str:
        return f"{self.prefix}/teams/*/legs"

    # ---------------------------------------------------------------- robots
    def state(self, agent: str) -> str:
        return f"{self.prefix}/robots/{validate_id(agent, 'agent id')}/state"

    @property
    def all_states(self) -> str:
        return f"{self.prefix}/robots/*/state"

    def scan(self, agent: str) -> str:
        return f"{self.prefix}/robots/{validate_id(agent, 'agent id')}/scan"

    @property
    def all_scans(self) -> str:
        return f"{self.prefix}/robots/*/scan"

    def centre(self, agent: str) -> str:
        return f"{self.prefix}/robots/{validate_id(agent, 'agent id')}/centre"

    @property
    def all_centres(self) -> str:
        return f"{self.prefix}/robots/*/centre"

    def robot_of(self, key: str, leaf: str) -> str | None:
        """The agent id of a ``<p>/robots/<agent>/<leaf>`` key (None when the key is something else)."""
        parts = str(key).split("/")
        pre = self.prefix.split("/")
        if (len(parts) == len(pre) + 3 and parts[:len(pre)] == pre and parts[len(pre)] == "robots"
                and parts[-1] == leaf and is_valid_id(parts[-2])):
            return parts[-2]
        return None

    # ---------------------------------------------------------------- team formation
    def legs(self, team: str) -> str:
        return f"{self.prefix}/teams/{validate_id(team, 'team id')}/legs"

    def formation(self, team: str) -> str:
        return f"{self.prefix}/teams/{validate_id(team, 'team id')}/formation"

    # ---------------------------------------------------------------- liveliness
    def alive_planner(self, planner_id: str) -> str:
        return f"{self.prefix}/alive/planner/{validate_id(planner_id, 'planner id')}"

    @property
    def alive_planners(self) -> str:
        return f"{self.prefix}/alive/planner/*"

    def alive_tracker(self, agent: str) -> str:
        return f"{self.prefix}/alive/tracker/{validate_id(agent, 'agent id')}"

    @property
    def alive_trackers(self) -> str:
        return f"{self.prefix}/alive/tracker/*"

    def last_chunk(self, key: str, under: str) -> str | None:
        """The id at the end of ``key`` when ``key`` is ``<under-without-*>/<id>`` (e.g. a liveliness key), else None."""
        base = under[:-1] if under.endswith("*") else under.rstrip("/") + "/"
        key = str(key)
        if not key.startswith(base):
            return None
        rest = key[len(base):]
        return rest if is_valid_id(rest) else None

    def planner_id_of(self, alive_key: str) -> str | None:
        """Planner id from an ``alive/planner/<id>`` key (None when the key is something else)."""
        return self.last_chunk(alive_key, self.alive_planners)

    def team_agent_of(self, trajectory_key: str) -> tuple[str, str] | None:
        """``(team, agent)`` from a ``teams/<team>/trajectory/<agent>`` key."""
        parts = str(trajectory_key).split("/")
        pre = self.prefix.split("/")
        if (len(parts) == len(pre) + 4 and parts[:len(pre)] == pre and parts[len(pre)] == "teams"
                and parts[len(pre) + 2] == "trajectory" and is_valid_id(parts[len(pre) + 1])
                and is_valid_id(parts[-1])):
            return parts[len(pre) + 1], parts[-1]
        return None

    # ---------------------------------------------------------------- ROS 2 bridge style
    def _ns(self) -> str:
        return f"{self.ros2_namespace}/" if self.ros2_namespace else ""

    def ros2_plan(self, agent: str) -> str:
        return f"{self._ns()}{validate_id(agent, 'agent id')}/plan"

    def ros2_odom(self, agent: str) -> str:
        return f"{self._ns()}{validate_id(agent, 'agent id')}/odom"
