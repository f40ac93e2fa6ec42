"""The tracker client behind ``tvf track``: one robot, its role, its controller, its Zenoh I/O.

What one :class:`Tracker` does (one robot per process; tests and the benchmark host several in one):

* **Role**: follows ``<p>/teams/<team>/roles`` (:class:`~server.schema.RoleAssignment`, last value fetched
  on start with :func:`server.client.fetch_latest` through :class:`~server.client.LatestFollower`).  A
  *leader* role (``L<k>``) tracks the published trajectory of that role (``teams/<team>/trajectory/*``; the
  trajectory is looked up by its ``role``, so a reassigned leader takes over the planned path of the role).
  A *follower* role (``F<k>``) keeps its formation slot relative to the agents it receives from (topology of
  :mod:`server.tracker.formation`) using their published states ``robots/<j>/state``, extrapolated with
  their velocity to the current team time; the slot offsets change with the planned leader spacing
  (:class:`~server.tracker.formation.ShapeTransform`).  No role / no trajectory yet: hold position.
* **Formation (Chapters 5–6)**: ``formation`` (``tvf track --formation``) decides as ``tvf sim --formation
  auto`` does.  *supervised* (formation sets; formations with goals and ``topology: auto`` without a planner
  section): every tracker runs a replica of the formation supervisor (:mod:`server.tracker.team`) on the
  team's states and the ground robots' LiDAR scans it receives (``robots/<j>/scan``, ``tvf.scan/1``, which
  ground trackers publish at the LiDAR rate), the best-ranked tracker publishes its decision
  (``teams/<team>/formation``, ``tvf.formation_state/1``) and the others follow it: leaders now, shaped /
  blended offsets per agent and the topology; followers track ``δ_i + mean_j (p_j - δ_j)``; quadrotors that are
  not formation members track the members' centre at the commanded height of ζ.  *planned*: as above (the
  shape from the planned leader spacing).  Multi-leg plans: with the plan's leg schedule
  (``teams/<team>/legs``, ``tvf.legs/1``) the leaders of the leg that runs now lead (their slot's planned
  piece) and the others follow, in both kinds.  The decentralised centre estimate (``robots/<j>/centre``,
  ``tvf.centre_estimate/1``) runs where the scenario asks for it.
* **Control**: the 2WMR TSMC of SPEC §3.4 (:func:`controllers.sliding_mode.ground_tsmc_complex`) towards
  the desired point, plus the novel LiDAR APF (:class:`controllers.apf.LidarApf`) on the robot's own
  simulated scan (:func:`maps.raycast.scan` against the scenario world and the other agents' bodies
  from their published states) every LiDAR period; the plant saturates.  Quadrotors: the fast TSMC of
  SPEC §3.3 per axis on the error to the desired point (no APF; they fly above the ground robots).
* **Faults**: the planner may die — the tracker keeps the last trajectory, finishes it and holds its end
  (``mode = holding``); a newer trajectory (later ``stamp``) replaces it at once.  A neighbour whose state is
  older than ``stale_s`` (team time) is ignored; a follower with no fresh neighbour brakes to a stop
  (``mode = stopping`` → ``stopped``) instead of chasing old data, and resumes when fresh states return.
  The window is widened by this tracker's own lateness while it catches up (:meth:`Tracker.stale_window`):
  a loop that could not run for a while could not hear its neighbours either, so that silence is its own,
  not theirs.
  A restarted tracker fetches the latest roles and trajectories, and resumes the simulated robot from
  the newest state of itself that the other trackers still hold (they serve the last states, roles
  and trajectories they know on ``get``, so the team does not depend on a living planner for that).
  Agents that disappear are handled by :mod:`server.role_manager` (E-CARGO reassignment), which every
  tracker runs; the lowest alive agent id publishes.
* **Time**: simulated time = :class:`~server.tracker.clock.TeamClock` (epoch + scale, the same for every
  process of a run).  The loop integrates fixed ``dt`` steps until it reaches the team clock (bounded
  bursts), publishes :class:`~server.schema.RobotState` at ``rate_hz`` (wall) and sleeps in between.
* **Run log** (``log_path``): per control step ``samples`` ``t, x, y, yaw, v, w, mode`` (index into ``modes``),
  ``clearance, sep, z``, ``leg`` (active leg, null without a schedule), ``leaders`` (index into
  ``formation.leader_sets``), ``zeta`` (ζ_total: 1 widest … 0 narrowest; null without a formation set or
  decision), ``member`` (blend segment), ``scale`` (s_f), ``shaping`` (index into ``formation.shaping_states``),
  ``off_x, off_y`` (this agent's offset from the formation centre in the decision in use, ramped; null without);
  ``formation`` (kind, tables, coordinator, the leg schedule, the own replica's decisions) and ``events``
  (``leg``, ``leaders``, ``shaping``, ``member``, ``coordinator``, ``consensus``, ``legs``, … besides the others).
* **Liveliness**: token ``<p>/alive/tracker/<agent>`` while running.  **ROS 2** (``ros2=True``): states
  also as ``nav_msgs/Odometry`` on ``<agent>/odom``, the followed trajectory as ``nav_msgs/Path`` on
  ``<agent>/plan`` when it changes.
"""
from __future__ import annotations

import logging
import math
import threading
import time
from dataclasses import dataclass

import numpy as np

from maps.validate import positive

from ..errors import ConfigError, ServerError
from ..keyexpr import DEFAULT_PREFIX, Keys, validate_id
from ..schema import AgentTrajectory, RoleAssignment, RobotState
from ..transport import DEFAULT_ENDPOINT, check_endpoint
from . import link as link_mod
from . import view as view_mod
from .accounting import (_GAP_CODE, _MODE_CODE, GAP_STATES, MODES, NO_FORMATION, RunLog,  # noqa: F401 (re-exported)
                         clearance_and_separation, formation_report, formation_sample, write_log)
from .clock import TeamClock
from .control import brake_command, build_control, ground_command, height_step, quad_command
from .formation import ShapeTransform, is_leader_role, role_number, role_slots, travel_direction
from .link import CLOSE_TIMEOUT_S, JSON, TrackerLink, _quiet, bounded  # noqa: F401 (re-exported)
from .plant import SimulatedQuadrotor, SimulatedUnicycle, StateSource, ZenohOdometrySource
from .team import HEIGHT_RATE, TeamFormation, formation_kind
from .view import (DEFAULT_RADIUS, TRAIL_END_M, TRAIL_RELEASE_M, View, _replace, _traj_rank,  # noqa: F401
                   bodies, build_view, decision_target, extrapolate, leg_follow_view, leg_forward, shape_of,
                   slot_target, trail_frame, trail_target, without_bodies as _without_bodies)

__all__ = ["TrackerError", "TrackerConfig", "Tracker", "View", "MODES"]

log = logging.getLogger("tvf.track")


class TrackerError(ServerError, RuntimeError):
    """A tracker failed (error code 100 TRACKER_ERROR)."""

    error_name = "TRACKER_ERROR"


def _pos(name, v, *, allow_zero=False):
    """A positive (non-negative with ``allow_zero``) finite int or float (:func:`maps.validate.positive`)."""
    return positive(f"tracker {name}", v, allow_zero=allow_zero, accept="builtin", error=ConfigError, wording=_POS_WORDING)


_POS_WORDING = "{name} must be a {kind}{finite}number{unit}, got {value!r}"
"""One message for every failure of :func:`_pos` (a non-number too), as the tracker always said."""


@dataclass(frozen=True, kw_only=True)
class TrackerConfig:
    """Everything ``tvf track`` configures."""

    agent: str
    """Agent id (an id of the scenario's team)."""
    scenario: str
    """Bundled scenario name or scenario path: the shared world, the team and the formation."""
    team: str | None = None
    """Team id of the keys; None = the scenario's name."""
    connect: tuple[str, ...] = (DEFAULT_ENDPOINT,)
    """Router endpoints (``tcp/127.0.0.1:PORT``)."""
    prefix: str = DEFAULT_PREFIX
    """Key prefix."""
    time_scale: float = 1.0
    """[1] simulated seconds per wall second (same for every process of a run); 1–10 typical."""
    epoch: float | None = None
    """[s, Unix] wall time at which the team clock is 0 (same for every process of a run); None = now."""
    rate_hz: float = 20.0
    """[Hz, wall] state publication rate; 5–100.  Higher: fresher neighbour data, more traffic."""
    stale_s: float = 2.0
    """[s, team time] a neighbour state older than this is not used; a follower without fresh neighbours stops."""
    dt: float | None = None
    """[s, team time] control step; None = the scenario's ``sim.dt`` (default 0.02)."""
    avoid: bool = True
    """Use the novel LiDAR APF on the simulated scan (ground robots)."""
    brake: float = 0.5
    """[m/s²] deceleration of a follower stopping for lack of fresh neighbour data."""
    ros2: bool = False
    """Also publish nav_msgs/Odometry on <agent>/odom and the followed nav_msgs/Path on <agent>/formation_plan;
    True = bridge mode, or a :class:`server.ros2_link.Ros2Settings` (``--ros2 bridge|rmw_zenoh``)."""
    ros2_namespace: str = ""
    """Optional namespace before <agent>/odom, <agent>/plan, <agent>/cmd_vel."""
    state_source: str = "sim"
    """``sim`` (built-in plant), ``zenoh`` (odometry from ``odom_key``, commands on ``cmd_key``) or ``ros2`` (a ROS 2
    robot through ``ros2``'s link: odometry in its odom frame placed by ``odom_origin``, server.tracker.plant)."""
    scan_source: str = "sim"
    """``sim`` (the scan simulated from the map) or ``ros2`` (the robot's sensor_msgs/LaserScan on <agent>/scan)."""
    odom_origin: tuple[float, float, float] | None = None
    """[m, m, rad] the map pose of the robot's odom frame origin (state_source ros2); None = the start pose."""
    odom_key: str | None = None
    """Odometry key of the zenoh state source; None = ``[ns/]<agent>/odom``."""
    cmd_key: str | None = None
    """Command key of the zenoh state source; None = ``[ns/]<agent>/cmd_vel``."""
    start: tuple[float, float, float] | None = None
    """[m, m, rad] start pose of the simulated robot; None = resume from the team's last state, else the scenario start."""
    resume: bool = True
    """On start, ask the other trackers for this agent's last published state and resume from it."""
    peer_states: bool = True
    """Subscribe to every robot's state (bodies for the LiDAR, neighbours); off only for load tests."""
    role_manager: bool = True
    """Take part in E-CARGO reassignment when an agent disappears (server.role_manager)."""
    reassign_grace_s: float = 3.0
    """[s, wall] an agent's liveliness must be gone this long (confirmed by a liveliness get) before its roles are reassigned."""
    serve_cache: bool = True
    """Answer get on the team's roles / trajectories / states with the last values this tracker knows."""
    log_path: str | None = None
    """Write the run log (every control step) as JSON here on close."""
    max_publish: int | None = None
    """Stop the run loop after this many state publications (load tests: a bounded, known count); None = no limit."""
    max_burst: int = 400
    """[steps] at most this many control steps in one catch-up burst before I/O is serviced."""
    connect_timeout_s: float = 10.0
    """[s] keep trying to reach the router this long at start."""
    formation: str = "auto"
    """Time-varying formation logic (as ``tvf sim --formation``): ``auto`` (supervised for a formation set or a
    formation with goals and ``topology: auto`` without a planner section or obstacles the map lacks, else
    planned), ``supervised`` (the
    formation supervisor replica of :mod:`server.tracker.team`: leaders, gap shaping from the team's merged LiDAR
    scans, ζ, quadrotor height), ``planned`` (followers shaped by the planned leader spacing,
    :class:`~server.tracker.formation.ShapeTransform`) or ``off`` (static slot offsets)."""
    publish_scans: bool | None = None
    """Publish this ground robot's LiDAR scans on ``robots/<agent>/scan``; None = when the formation is supervised."""
    scan_max_hz: float = 20.0
    """[Hz, wall] at most this many scan publications per wall second (scans are taken at the LiDAR rate, 5 Hz
    of team time); 1–50.  Lower: less traffic, older clouds for the formation supervisor."""

    def __post_init__(self):
        validate_id(self.agent, "agent id")
        if self.team is not None:
            validate_id(self.team, "team id")
        object.__setattr__(self, "connect", tuple(self.connect))
        if not self.connect:
            raise ConfigError("a tracker needs at least one endpoint to connect to (tcp/127.0.0.1:PORT)")
        for ep in self.connect:
            check_endpoint(ep)
        object.__setattr__(self, "time_scale", _pos("time_scale", self.time_scale))
        if self.epoch is not None:
            object.__setattr__(self, "epoch", _pos("epoch", self.epoch, allow_zero=True))
        r = _pos("rate_hz", self.rate_hz)
        if not 0.1 <= r <= 1000:
            raise ConfigError(f"tracker rate_hz must be in [0.1, 1000] Hz, got {r}")
        object.__setattr__(self, "rate_hz", r)
        object.__setattr__(self, "stale_s", _pos("stale_s", self.stale_s))
        if self.dt is not None:
            object.__setattr__(self, "dt", _pos("dt", self.dt))
        object.__setattr__(self, "brake", _pos("brake", self.brake))
        object.__setattr__(self, "reassign_grace_s", _pos("reassign_grace_s", self.reassign_grace_s, allow_zero=True))
        object.__setattr__(self, "connect_timeout_s", _pos("connect_timeout_s", self.connect_timeout_s, allow_zero=True))
        if self.state_source not in ("sim", "zenoh", "ros2", "mocap"):
            raise ConfigError(f"state_source must be sim, zenoh, ros2 or mocap, got {self.state_source!r}")
        if self.scan_source not in ("sim", "ros2"):
            raise ConfigError(f"scan_source must be sim or ros2, got {self.scan_source!r}")
        if self.start is not None:
            s = tuple(float(x) for x in self.start)
            if len(s) == 2:
                s = s + (0.0,)
            if len(s) != 3 or not all(math.isfinite(x) for x in s):
                raise ConfigError(f"start must be finite x, y[, yaw], got {self.start!r}")
            object.__setattr__(self, "start", s)
        if self.max_publish is not None and (int(self.max_publish) != self.max_publish or self.max_publish < 1):
            raise ConfigError(f"max_publish must be a positive integer or None, got {self.max_publish!r}")
        if int(self.max_burst) != self.max_burst or self.max_burst < 1:
            raise ConfigError(f"max_burst must be a positive integer, got {self.max_burst!r}")
        if self.formation not in ("auto", "supervised", "planned", "off"):
            raise ConfigError(f"formation must be auto, supervised, planned or off, got {self.formation!r}")
        if self.publish_scans is not None and not isinstance(self.publish_scans, bool):
            raise ConfigError(f"publish_scans must be true, false or None, got {self.publish_scans!r}")
        q = _pos("scan_max_hz", self.scan_max_hz)
        if not 0.1 <= q <= 1000:
            raise ConfigError(f"tracker scan_max_hz must be in [0.1, 1000] Hz, got {q}")
        object.__setattr__(self, "scan_max_hz", q)
        Keys(self.prefix, self.ros2_namespace)  # validates both


class Tracker:
    """One tracker client (see the module docstring).  ``start()``, then ``run(stop)`` or ``spin(t)``; ``close()``.

    The composition of :class:`~server.tracker.link.TrackerLink` (Zenoh), :mod:`server.tracker.view` (what the
    received roles / trajectories / states mean for this agent), :mod:`server.tracker.control` (laws, APF),
    the state source (:mod:`server.tracker.plant`), :class:`~server.tracker.team.TeamFormation` and
    :class:`~server.tracker.accounting.RunLog`.  What :class:`server.role_manager.RoleManager` uses of it is
    :class:`server.role_manager.RoleHost`."""

    def __init__(self, config: TrackerConfig, *, session=None, scenario=None, clock: TeamClock | None = None,
                 source: StateSource | None = None, configs=None):
        """``configs``: the scenario's typed configs (:class:`server.compose.Composed` with ``controller``,
        ``apf``, ``lidar``, ``control_period_s``) if composed already; None = composed here from ``scenario``."""
        from maps.scenario import load_scenario

        self.config = config
        self.scenario = scenario if scenario is not None else load_scenario(config.scenario)
        if configs is None:
            from ..compose import compose

            configs = compose(self.scenario, parts=("sim", "controller", "apf", "lidar"))
        self.configs = configs
        self.spec = self.scenario.agent(config.agent)  # unknown agent -> ScenarioError (exit 2)
        self.agent = config.agent
        self.team = config.team or self.scenario.name
        validate_id(self.team, "team id")
        self.keys = Keys(config.prefix, config.ros2_namespace)
        self.clock = clock or TeamClock(epoch=config.epoch if config.epoch is not None else time.time(),
                                        scale=config.time_scale)
        self.dt = float(config.dt or configs.control_period_s)
        self.link = TrackerLink(self, session)
        self._source = source
        self._lock = threading.RLock()
        # what arrives (filled by the link's callbacks)
        self._raw_states: dict[str, bytes] = {}
        self._states: dict[str, tuple[bytes, RobotState]] = {}
        self._trajs: dict[str, AgentTrajectory] = {}
        self._traj_raw: dict[str, bytes] = {}
        self._roles: RoleAssignment | None = None
        self._roles_raw: bytes | None = None
        self._dirty = True
        self.view = View()
        self.slots = role_slots(self.scenario)
        self.slot_offsets = {} if self.scenario.formation is None else {
            s: (float(o[0]), float(o[1])) for s, o in self.scenario.formation.offsets.items()}
        self.forward = travel_direction(self.scenario)
        self.mode = "waiting"
        self._hold: tuple[float, float] | None = None
        self._last_cmd = (0.0, 0.0)
        self.sim_t: float | None = None
        self._late = 0.0  # team seconds the running burst started late (stale_window)
        self.started = False
        self.closed = False
        self.role_manager = None
        # recording and statistics (the run log's containers, also as _rec / events / stats)
        self.runlog = RunLog()
        self._rec = self.runlog.rec
        self.events = self.runlog.events
        self.stats = self.runlog.stats
        self._ranges = None
        self._next_scan = -math.inf
        self._followed_key = None
        self._trail_released = None  # the LeaderPath whose trail this follower left at the path's end
        self._movers_at = None  # (time, the movers' discs then): _movers evaluates them once per step
        try:
            self.formation_kind = formation_kind(self.scenario, config.formation)
        except ValueError as exc:
            raise ConfigError(str(exc)) from None
        self._build_controller()
        self.formation = TeamFormation(self, self.formation_kind)
        self._leader_sets = self.runlog.leader_sets
        self._leg_view = None
        self._roles_leaders = None
        self._fs = NO_FORMATION  # leg, leader set, ζ_total, member, s_f, state, own offset

    # ---------------------------------------------------------------- setup
    def _build_controller(self):
        c = build_control(self.scenario, self.spec, avoid=self.config.avoid, publish_scans=self.config.publish_scans,
                          formation_kind=self.formation_kind, configs=self.configs)
        self.control = c
        self.ctrl = c.ctrl
        self.is_ground = c.is_ground
        self.radius = c.radius
        self.sdf = c.sdf
        self.apf = c.apf
        self.lidar = c.lidar
        if c.quad_model is not None:
            self.quad_model = c.quad_model

    def _make_source(self, start) -> StateSource:
        a = self.spec
        if self.config.state_source == "zenoh":
            if not a.is_ground:
                raise ConfigError("the zenoh state source supports ground robots only")
            ns = f"{self.config.ros2_namespace}/" if self.config.ros2_namespace else ""
            return ZenohOdometrySource(self._session, self.config.odom_key or f"{ns}{self.agent}/odom",
                                       self.config.cmd_key or f"{ns}{self.agent}/cmd_vel")
        if self.config.state_source in ("ros2", "mocap"):
            from ..ros2 import OdomFrame
            from .plant import Ros2OdometrySource, Ros2PoseSource

            if self.config.state_source == "mocap":  # a quadrotor: Crazyswarm2 hover setpoints
                if not a.is_ground:
                    from .plant import Ros2QuadSource

                    return Ros2QuadSource(self._ros.link, self.agent, z=float(a.z) or 1.0, model=self.quad_model)
                return Ros2PoseSource(self._ros.link, self.agent)
            if not a.is_ground:
                raise ConfigError("the ros2 state source supports ground robots only (quadrotors: mocap)")
            return Ros2OdometrySource(self._ros.link, self.agent, OdomFrame(*(self.config.odom_origin or start)))
        if a.is_ground:
            return SimulatedUnicycle(start, v_max=a.v_max, omega_max=a.omega_max, agent=self.agent)
        return SimulatedQuadrotor(start, z=float(a.z) or 1.0, model=self.quad_model, dt=self.dt)

    @property
    def session(self):
        return self.link.session

    @property
    def _session(self):
        return self.link.session

    @property
    def _ros(self):
        return self.link.ros

    @property
    def _scan_src(self):
        return self.link.scan_src

    @property
    def source(self) -> StateSource:
        return self._source

    def start(self) -> "Tracker":
        """Open the session (unless given), declare everything, fetch the latest roles / trajectories."""
        if self.started:
            return self
        cfg = self.config
        self.link.open_io()
        start = cfg.start
        if start is None and cfg.resume and cfg.state_source == "sim":
            st = self._fetch_own_state()
            if st is not None:
                start = (st.x, st.y, st.yaw)
                self.stats["resumed"] = True
                self._event("resumed", x=st.x, y=st.y, t=st.t)
        if start is None:
            start = tuple(float(x) for x in self.spec.start)
        if self._source is None:
            self._source = self._make_source(start)
        self.link.follow()
        if cfg.role_manager:
            from ..role_manager import RoleManager

            self.role_manager = RoleManager(self, grace_s=cfg.reassign_grace_s).start()
        self.sim_t = self.clock.now()
        self.started = True
        self._rebuild_view()
        return self

    def _fetch_own_state(self) -> RobotState | None:
        return self.link.fetch_own_state()

    # ---------------------------------------------------------------- zenoh callbacks (zenoh threads; server.tracker.link)
    _on_state = link_mod.on_state
    _on_traj = link_mod.on_traj
    _on_roles = link_mod.on_roles
    offer_roles = link_mod.offer_roles
    _on_roles_query = link_mod.on_roles_query
    _on_traj_query = link_mod.on_traj_query
    _on_state_query = link_mod.on_state_query

    def _reply_all(self, query, items):
        link_mod.reply_all(query, items)

    _own_state_bytes: bytes | None = None

    # ---------------------------------------------------------------- the role manager's view (server.role_manager.RoleHost)
    def current_roles(self) -> RoleAssignment | None:
        """The roles message in use (None before any)."""
        return self._roles

    def note_event(self, event: str, **kw) -> None:
        """Add an event to the run log."""
        self._event(event, **kw)

    def positions_now(self, t: float) -> dict[str, tuple[float, float]]:
        """agent -> (x, y) at team time ``t`` of this agent (its state source) and every peer it has a state of."""
        out = {}
        for a in self.scenario.ids:
            if a == self.agent:
                smp = self.source.state()
                if smp is not None:
                    out[a] = (smp.x, smp.y)
                continue
            p = self.peer_position(a, t)
            if p is not None:
                out[a] = (p[0], p[1])
        return out

    def role_positions(self, cur: RoleAssignment, positions: dict, t: float) -> dict[str, tuple]:
        """role -> (x, y) now (:func:`server.tracker.view.role_positions` on this tracker's view and formation)."""
        view = self.view
        shape = self._shape(view.leader_tracks) if view.leader_tracks else None
        return view_mod.role_positions(cur, positions, t, view, self.slots, self.slot_offsets, shape,
                                       getattr(self, "formation", None))

    def leaders_now(self, t: float):
        """The agents that lead now (leg schedule / formation decision), or None (the roles of the plan's start)."""
        fm = getattr(self, "formation", None)
        return fm.leaders_now(t) if fm is not None and self.view.roles else None

    # ---------------------------------------------------------------- peers
    def peer_state(self, agent: str) -> RobotState | None:
        """The newest state received from ``agent`` (parsed lazily, once per new message)."""
        raw = self._raw_states.get(agent)
        if raw is None:
            return None
        got = self._states.get(agent)
        if got is not None and got[0] is raw:
            return got[1]
        try:
            st = RobotState.from_json(raw)
        except Exception:
            return got[1] if got is not None else None
        self._states[agent] = (raw, st)
        return st

    def peer_agents(self) -> list[str]:
        return list(self._raw_states)

    def peer_position(self, agent: str, t: float) -> tuple[float, float, float, float, bool] | None:
        """``(x, y, vx, vy, fresh)`` of a peer at team time ``t``: extrapolated with its velocity while its
        state is at most ``stale_s`` old, else its last position (at rest, ``fresh = False``).  A state from
        *later* than ``t`` (this tracker is catching up after its loop ran late) is taken back to ``t`` the same
        way (by at most ``stale_s``), so a late tracker does not chase where its neighbours will be."""
        st = self.peer_state(agent)
        if st is None:
            return None
        return extrapolate(st, t, self.stale_window())

    def stale_window(self) -> float:
        """Team seconds a peer's message stays fresh: ``stale_s`` plus how late this loop woke for the burst it
        is running (:meth:`spin`).  Without the second term a stall of this tracker's own process longer than
        ``stale_s`` (no control step and no message handled) made every neighbour look silent on waking, and a
        follower braked behind leaders that had never stopped talking.  A neighbour that really went silent is
        still dropped once it has been silent for ``stale_s`` of this tracker's running time."""
        return self.config.stale_s + self._late

    def _peer_bodies(self, t: float) -> list[tuple]:
        """``(x, y, z | None, radius)`` of every peer with a state, at team time ``t``."""
        out = []
        for a in self.peer_agents():
            p = self.peer_position(a, t)
            if p is None:
                continue
            st = self.peer_state(a)
            try:
                r = self.scenario.agent(a).radius
            except Exception:
                r = DEFAULT_RADIUS
            out.append((p[0], p[1], None if st is None else st.z, r))
        return out

    # ---------------------------------------------------------------- view
    def _rebuild_view(self):
        with self._lock:
            self._dirty = False
            roles_msg = self._roles
            trajs = list(self._trajs.items())
        view = build_view(self.agent, roles_msg, trajs, self.clock, self.scenario, self.slots, self.slot_offsets,
                          self._shape)
        self._leg_view = None
        self.view = view
        role, gen, pid = view.role, view.generation, view.plan_id
        if view.kind == "leader":
            tj = view.track.traj
            key = (tj.agent, view.track.plan_id, tj.stamp, tj.generation)
            if key != self._followed_key:
                self._followed_key = key
                ev = dict(plan_id=view.track.plan_id, role=role, of=tj.agent, t0=view.track.t0, generation=tj.generation)
                if tj.switch_t is not None:  # a replanned generation: it differs from the last from switch_t on
                    ev["switch_t"] = view.track.t0 + tj.switch_t
                    ev["late_s"] = round(max(0.0, self.clock.now() - ev["switch_t"]), 4)
                self._event("trajectory", **ev)
                if self._ros is not None:  # the followed trajectory as nav_msgs/Path on <agent>/formation_plan
                    try:
                        self._ros.publish_trajectory(view.track.traj, t0=view.track.t0)
                    except Exception as exc:  # pragma: no cover
                        log.debug("ros2 path publish failed: %s", exc)
        self._event("view", kind=view.kind, role=role, generation=gen, plan_id=pid,
                    neighbours=[j for j, _ in view.neighbours])

    def _shape(self, tracks) -> ShapeTransform | None:
        return shape_of(tracks, self.slots, self.slot_offsets, self.forward, self.formation_kind)

    # ---------------------------------------------------------------- desired point
    def _set_mode(self, mode: str, x: float, y: float, t: float):
        if mode != self.mode:
            self._event("mode", mode=mode, previous=self.mode, t=t)
            self.mode = mode
            if mode in ("waiting", "idle", "stopped"):
                self._hold = (x, y)
        if mode in ("waiting", "idle", "stopped") and self._hold is None:
            self._hold = (x, y)

    def desired(self, t: float, smp) -> tuple[str, tuple | None]:
        """``(mode, (px, py, vx, vy, ax, ay) | None)`` for team time ``t`` (None = brake).

        With a formation decision (supervised) or a leg schedule the leaders of *now* lead: a leader tracks its
        slot's planned trajectory, the others keep their slot (decision offsets and topology; or, planned, the
        leg's topology and the planned leader spacing).  Otherwise the roles of the plan's start decide."""
        v = self.view
        fm = self.formation
        if v.roles:
            lead = fm.leaders_now(t)
            if lead is not None:
                if self.agent in lead and v.my_track is not None:
                    tr = v.my_track
                    ts, held = fm.plan_time(t)
                    d = tr.sample(ts)
                    if held:  # the next leg waits for the team: hold this leg's end at rest
                        return "holding", (d[0], d[1], 0.0, 0.0, 0.0, 0.0)
                    return ("tracking" if ts < tr.t_end else "holding"), d
                d = fm.decision
                if d is not None and self.agent in d.neighbours:
                    return self._follow_decision(t, d, smp)
                lv = self._leg_follow_view(t)
                if lv is not None:
                    return self._follow(t, lv[0], lv[1], lv[2])
        if v.kind == "leader":
            d = v.track.sample(t)
            return ("tracking" if t < v.track.t_end else "holding"), d
        if v.kind == "follower":
            return self._follow(t, v.neighbours, v.offset, v.shape)
        return ("idle" if v.roles and v.role is None else "waiting"), None

    def _brake_mode(self):
        return ("stopped" if self.mode == "stopped" else "stopping"), None

    def _follow(self, t, neighbours, offset, shape):
        """Slot target from the fresh neighbours ``((agent, static offset), ...)``, offsets shaped by ``shape``."""
        d = slot_target(t, neighbours, offset, shape, self.peer_position)
        if d is None:  # no fresh neighbour: brake (control_step turns "stopping" into "stopped" at rest)
            return self._brake_mode()
        return "following", d

    def _follow_decision(self, t, d, smp=None):
        """Slot target from the formation decision: ``δ_i(t) + mean_j (p_j(t) - δ_j(t))`` over the fresh agents
        this one receives from, the ramped offset rates as velocity feed-forward."""
        got = decision_target(self.agent, t, d, self.formation, self.peer_position)
        if got is None:
            return self._brake_mode()
        (cx, cy, cvx, cvy), oi, di = got
        if d.leaders and self.agent not in d.leaders and d.state in ("shaping", "expanding"):
            tr = self._trail(t, d, cx, cy, cvx, cvy, oi, smp)
            if tr is not None:
                return "following", tr
        return "following", (oi[0] + cx, oi[1] + cy, di[0] + cvx, di[1] + cvy, 0.0, 0.0)

    def _trail(self, t, d, cx, cy, cvx, cvy, oi, smp=None):
        """While the team shapes through a gap, a follower behind a leader keeps its along-track distance *along
        that leader's planned path* (through the gap where the leader passed it, round the corner it took
        behind it) instead of straight behind in the travel heading (which cuts the corner through the wall).
        The leader is the one laterally nearest in the decision's heading frame (the one ahead in its column);
        r = δ_i - δ_l is split in that frame into a (< 0: behind) and b (lateral); with the leader's estimated
        position m = c + δ_l located on its path, the target is the path point |a| (arc length) behind m plus b
        along that point's normal, shifted by m's deviation from the path; the feed-forward is the team's speed
        along the path there.  The frame is the running leg's direction (:meth:`_trail_frame`).  Once the leader
        rests at its path's end and the follower came within ``TRAIL_RELEASE_M`` of its trail point, the trail is
        released for that path: the follower takes its slot at the goal.  None: not a formation member, no leader
        ahead, no path, or released (plain slot target).
        ``tvf sim`` gets the same effect from its virtual leader, which runs along the gap's axis until the
        whole formation is through."""
        fm = self.formation
        if fm.replica is None or self.agent not in fm.replica.index:
            return None
        out, release = trail_target(fm, self.agent, t, d, cx, cy, cvx, cvy, oi, smp, self._trail_frame(t, d),
                                    self._trail_released)
        if release is not None:
            self._trail_released = release[0]
            self._event("trail_released", leader=release[1], t=t)
        return out

    def _trail_frame(self, t, d) -> tuple[float, float]:
        """Unit travel direction the trail splits offsets in: the running leg's direction (previous goal, or the
        start centre, to the leg's goal: the way the leaders' planned path goes), else the decision's heading.
        The decision's heading is the bearing from the (estimated) centre to the goal: it swings round as the
        centre closes on the goal and is frozen at an arbitrary angle once the supervisor is done, which turned
        the along/lateral split by up to 180° at the last goal (``ch5_decentralised``: a follower sent across
        the obstacle and back through the gap).  While shaping, the shaper's frame (the shaped offsets are
        lateral × s_f, along × s_f^p in it: another frame mixes the along-track part into the lateral distance
        from the leader's path and can put the trail point in the gap's wall)."""
        sched = None
        if not (d.state in ("shaping", "expanding") and d.shape_heading is not None):
            sched = self.formation.leg_at(t)
        return trail_frame(d, sched, self._leg_forward)

    def _leg_follow_view(self, t):
        """``(neighbours, offset, shape)`` of this agent as a follower in the leg running at ``t`` (planned
        formation with a leg schedule), cached per leg; None when there is no schedule or no slot."""
        sched = self.formation.leg_at(t)
        if sched is None:
            return None
        k, leg, lead = sched
        key = (k, lead, id(self.view))
        if self._leg_view is not None and self._leg_view[0] == key:
            return self._leg_view[1]
        out = leg_follow_view(self.agent, self.scenario, self.formation.slot_of_agent(), lead, self.view,
                              self.slot_offsets, self.formation_kind, lambda: self._leg_forward(leg))
        self._leg_view = (key, out)
        return out

    def _leg_forward(self, leg):
        return leg_forward(leg, self.formation.schedule, self.forward)

    def _bodies(self, t: float):
        return bodies(self._peer_bodies(t))

    def _movers(self, t: float):
        """``(centres (M, 2), radii (M,))`` of the scenario's moving obstacles (``world.moving``) at team time ``t``
        — on the plan's clock (time since its t0, as in tvf sim), the team clock before a plan — or None.  The
        simulated LiDAR sees them and the run log's clearance counts them; the robot's own scans (ROS 2) see the
        real world instead."""
        mv = self.scenario.moving
        if not mv:
            return None
        from maps.moving import discs_at

        t0 = self.formation.t0()
        tm = t - (t0 if t0 is not None else 0.0)
        last = self._movers_at
        if last is None or last[0] != tm:  # one evaluation per step (the scan and the log's clearance ask alike)
            last = self._movers_at = (tm, discs_at(mv, tm))
        return last[1]

    # ---------------------------------------------------------------- control step
    def control_step(self, t: float) -> None:
        """One control step at team time ``t`` over ``dt`` (desired point, law, APF, plant, bookkeeping)."""
        if self._dirty:
            self._rebuild_view()
        src = self._source
        smp = src.state()
        if smp is None:  # external source without odometry yet
            return
        if self.lidar is not None and (self._ranges is None or t >= self._next_scan - 1e-9):
            self._take_scan(t, smp)
        fm = self.formation
        fm.step(t, smp)
        mode, d = self.desired(t, smp)
        if mode == "stopping" and d is None and abs(smp.v) < 1e-3 and math.hypot(smp.vx, smp.vy) < 1e-3:
            mode = "stopped"
        self._set_mode(mode, smp.x, smp.y, t)
        if d is None and mode in ("waiting", "idle"):
            hx, hy = self._hold
            d = (hx, hy, 0.0, 0.0, 0.0, 0.0)
        if self.is_ground:
            if mode == "stopped":  # no fresh data: stay stopped (no law, no APF: nothing to act on)
                cmd = (0.0, 0.0)
            elif d is None:  # stopping: brake along the current heading, no turning
                cmd = brake_command(smp.v, self.config.brake, self.dt)
            else:
                cmd = self._ground_law(t, smp, d)
        else:
            if d is None:  # stopping / stopped: hold the current point (a quadrotor brakes by itself)
                if self._hold is None or mode == "stopping":
                    self._hold = (smp.x, smp.y)
                d = (self._hold[0], self._hold[1], 0.0, 0.0, 0.0, 0.0)
            cmd = self._quad_law(smp, d)
            self._command_height(fm.height())
        src.apply(cmd, self.dt)
        self._last_cmd = cmd
        self._note_formation(t, fm)
        self._account(t + self.dt)

    def _take_scan(self, t, smp):
        """The LiDAR scan at ``t`` (simulated against the world and the teammates' bodies, or the robot's own),
        published as a LaserScan (ROS 2, simulated robot) and noted for the formation side."""
        from maps.raycast import scan

        pose = (smp.x, smp.y, smp.yaw)
        bds = self._bodies(t)
        if self._scan_src is not None:  # the robot's own LaserScan (--scan-source ros2)
            self._ranges = self._scan_src.beams(self.lidar)
        else:  # teammates and moving obstacles in the beams; only the teammates are taken out for the formation side
            mv = self._movers(t)
            seen = bds if mv is None else mv if bds is None else (np.concatenate([bds[0], mv[0]]),
                                                                   np.concatenate([bds[1], mv[1]]))
            self._ranges = scan(np.array([pose]), self.scenario.world, self.lidar, seen, self_index=None)
            if self._ros is not None and self.config.state_source == "sim":  # as a real robot's LaserScan
                _quiet(lambda: self._ros.publish_scan(self.agent, self._ranges[0], self.lidar, t))
        self._next_scan = t + self.lidar.period
        if self.formation.supervised or self.formation.publishes_scans:
            self.formation.note_scan(t, pose, _without_bodies(pose, self._ranges[0], bds, self.lidar))

    def _command_height(self, h):
        """Quadrotors: move the commanded height towards ζ's height (formation sets) at HEIGHT_RATE, else the
        agent's own height (SPEC §6: height is a function of ζ; altitude held by its own PID)."""
        src = self._source
        if not hasattr(src, "z"):
            return
        target = float(h) if h is not None else (float(self.spec.z) or 1.0)
        src.z = height_step(src.z, target, HEIGHT_RATE, self.dt)

    def _note_formation(self, t, fm):
        """What the run log records per sample: active leg, leader set, ζ_total, blend member, s_f, shaper state."""
        d = fm.decision
        lead = fm.leaders_now(t) if self.view.roles else None
        if lead is None:
            v = self.view
            c = self._roles_leaders
            if c is None or c[0] is not v:
                c = self._roles_leaders = (v, tuple(sorted((a for a, r in v.roles.items() if is_leader_role(r)),
                                                           key=lambda a: role_number(v.roles[a]))))
            lead = c[1]
        li = self.runlog.leader_set(tuple(lead))
        sched = fm.leg_at(t) if d is None else None
        self._fs = formation_sample(d, li, sched, None if d is None else fm.offset(self.agent, t))

    def _ground_law(self, t, smp, d):
        return ground_command(t, smp, d, self.ctrl.ground, self.apf, self._ranges)

    def _quad_law(self, smp, d):
        src = self._source
        att = src.attitude if hasattr(src, "attitude") else None
        return quad_command(smp, d, att, self.ctrl.quad, self.quad_model)

    def _account(self, t):
        smp = self._source.state()
        if smp is None:
            return
        clr, sep = clearance_and_separation(smp, self.radius, self.sdf, self._peer_bodies(t), movers=self._movers(t))
        self.runlog.record(t, smp, self.mode, clr, sep, ground=self.is_ground, fs=self._fs)

    def _event(self, event: str, **kw):
        self.runlog.event(event, self.sim_t, **kw)

    # ---------------------------------------------------------------- publishing
    def current_state(self) -> RobotState | None:
        smp = self._source.state()
        if smp is None:
            return None
        return RobotState(agent=self.agent, team=self.team, t=float(self.sim_t), stamp=time.time(), x=smp.x, y=smp.y,
                          z=smp.z, yaw=smp.yaw, vx=smp.vx, vy=smp.vy, yaw_rate=smp.w, role=self.view.role,
                          mode=self.mode)

    def publish_state(self) -> RobotState | None:
        st = self.current_state()
        if st is None:
            return None
        body = st.to_json()
        self._own_state_bytes = body
        self.link.publish(body)
        self.stats["published"] += 1
        self.formation.publish_centre(st.t)
        if self._ros is not None and self.config.state_source == "sim":
            self._ros.publish_state(st)
        return st

    # ---------------------------------------------------------------- loops
    def spin(self, t_team: float) -> int:
        """Advance the control loop to team time ``t_team`` (bounded burst); returns the steps taken."""
        n = 0
        cap = self.config.max_burst
        c0 = time.thread_time()
        self._late = max(0.0, t_team - self.sim_t - self.dt)
        while self.sim_t + self.dt <= t_team + 1e-9 and n < cap:
            self.control_step(self.sim_t)
            self.sim_t += self.dt
            self.stats["steps"] += 1
            n += 1
        if n == cap:
            self.stats["bursts_capped"] += 1
        if n:
            self.stats["cpu_s"] += time.thread_time() - c0
        return n

    def run(self, stop: threading.Event | None = None, *, lifetime_s: float | None = None,
            on_ready=None) -> int:
        """Run until ``stop`` is set (or ``lifetime_s`` wall seconds pass); returns 0."""
        stop = stop or threading.Event()
        if not self.started:
            self.start()
        if on_ready is not None:
            on_ready(self)
        if self.stats["steps"] == 0:  # started a while ago but never stepped: the robot begins now, at rest
            self.sim_t = self.clock.now()
        period = 1.0 / self.config.rate_hz
        next_pub = time.monotonic()
        end = None if lifetime_s is None else time.monotonic() + lifetime_s
        quantum = 0.01
        while not stop.is_set():
            now_t = self.clock.now()
            lag = now_t - self.sim_t - self.dt  # how late this wake-up is (team time)
            if lag > self.stats["max_lag_s"]:
                self.stats["max_lag_s"] = lag
                self.stats["max_lag_at"] = round(now_t, 3)
            self.spin(now_t)
            m = time.monotonic()
            if m >= next_pub:
                self.publish_state()
                next_pub += period
                if next_pub < m:  # more than one period late: skip ahead instead of bursting
                    next_pub = m + period
                    self.stats["late_publications"] += 1
                if self.config.max_publish is not None and self.stats["published"] >= self.config.max_publish:
                    break
            if end is not None and m >= end:
                break
            nxt_step = self.clock.wall_of_team(self.sim_t + self.dt) - time.time()
            wait = min(max(nxt_step, quantum), next_pub - time.monotonic(), 0.05)
            if wait > 0:
                stop.wait(wait)
        return 0

    # ---------------------------------------------------------------- teardown
    def log_document(self) -> dict:
        return {"schema": "tvf.tracker_log/1", "agent": self.agent, "team": self.team, "type": self.spec.type,
                "radius": self.radius, "dt": self.dt, "time_scale": self.clock.scale, "epoch": self.clock.epoch,
                "scenario": self.scenario.name, "modes": list(MODES), "stats": self.runlog.final_stats(),
                "events": self.events, "role": self.view.role, "mode": self.mode, "formation": self.formation_report(),
                "samples": self._rec}

    def formation_report(self) -> dict:
        """The log's ``formation`` section (:func:`server.tracker.accounting.formation_report`)."""
        return formation_report(self.formation, self.formation_kind, self._leader_sets)

    def close(self, timeout_s: float = CLOSE_TIMEOUT_S) -> bool:
        """Write the run log, then undeclare everything on Zenoh within ``timeout_s`` wall seconds.  False when
        the undeclarations did not finish in time (a session stuck in a router exchange, e.g. right after a
        neighbour was killed): the caller should then exit without waiting for the session either."""
        if self.closed:
            return True
        self.closed = True
        if self.config.log_path:  # first: whatever Zenoh does next, the run's record is on disk
            write_log(self.config.log_path, self.log_document())
        ok = bounded(self._undeclare_all, timeout_s)
        if not ok:
            log.warning("tracker %s: Zenoh undeclarations did not finish within %.1f s", self.agent, timeout_s)
        return ok

    def _undeclare_all(self) -> None:
        self.link.close_all(self.role_manager, self.formation, self._source)

    def __enter__(self):
        return self.start()

    def __exit__(self, *exc):
        self.close()
