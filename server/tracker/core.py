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

import json
import logging
import math
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..errors import ConfigError, ServerError
from ..keyexpr import DEFAULT_PREFIX, Keys, validate_id
from ..schema import AgentTrajectory, RoleAssignment, RobotState
from ..transport import DEFAULT_ENDPOINT, TransportConfig, check_endpoint
from .clock import TeamClock
from .formation import ShapeTransform, is_leader_role, role_number, role_slots, topology_for, travel_direction
from .formation import topology_from
from .plan import PlanTrack
from .plant import SimulatedQuadrotor, SimulatedUnicycle, StateSource, ZenohOdometrySource
from .team import HEIGHT_RATE, TeamFormation, formation_kind

__all__ = ["TrackerError", "TrackerConfig", "Tracker", "View", "MODES"]

log = logging.getLogger("tvf.track")

CLOSE_TIMEOUT_S = 4.0
"""[s, wall] how long closing a tracker may wait for Zenoh (the demo's SIGTERM grace is 10 s)."""
JSON = "application/json"
TRAIL_END_M = 0.05
"""[m] a leader within this arc length of its leg path's end has arrived (trail release, :meth:`Tracker._trail`)."""
TRAIL_RELEASE_M = 0.25
"""[m] a trailing follower this close to its trail point while its leader rests at the path's end leaves the trail
for its slot (for the rest of that leg)."""
MODES = ("waiting", "tracking", "holding", "following", "stopping", "stopped", "idle")
"""waiting: no plan for my role yet (hold); tracking: leader on its trajectory; holding: leader past the end
of its trajectory (holds the end); following: follower on its slot; stopping / stopped: follower without a
fresh neighbour (brake, then hold); idle: no role in the current assignment (hold)."""
_MODE_CODE = {m: i for i, m in enumerate(MODES)}
GAP_STATES = ("clear", "shaping", "expanding", "impassable")
"""Codes of the run log's ``samples.shaping`` (index; -1 / null without a formation decision)."""
_GAP_CODE = {g: i for i, g in enumerate(GAP_STATES)}


class TrackerError(ServerError, RuntimeError):
    """A tracker failed (error code 100 TRACKER_ERROR)."""

    error_name = "TRACKER_ERROR"


def _pos(name, v, *, allow_zero=False):
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v < 0 or (v == 0 and not allow_zero):
        raise ConfigError(f"tracker {name} must be a {'non-negative' if allow_zero else 'positive'} finite number, got {v!r}")
    return float(v)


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
    formation with goals and ``topology: auto`` without a planner section, else planned), ``supervised`` (the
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


@dataclass(frozen=True)
class View:
    """What the current roles and trajectories mean for this agent (rebuilt when either changes)."""

    kind: str = "none"
    """leader | follower | none."""
    role: str | None = None
    track: PlanTrack | None = None
    """The followed trajectory (leaders)."""
    offset: tuple[float, float] = (0.0, 0.0)
    """[m] this agent's static slot offset (followers)."""
    neighbours: tuple = ()
    """((agent, static offset), ...) a follower receives from."""
    shape: ShapeTransform | None = None
    roles: dict = field(default_factory=dict)
    generation: int = 0
    plan_id: str | None = None
    leader_tracks: dict = field(default_factory=dict)
    """role -> PlanTrack of the current plan's leader roles."""
    tracks: dict = field(default_factory=dict)
    """role -> PlanTrack of every role with a trajectory (multi-leg plans: agents that lead in a later leg)."""
    my_track: PlanTrack | None = None
    """The trajectory of this agent's slot (its role's), also while it follows (it may lead in another leg)."""


class Tracker:
    """One tracker client (see the module docstring).  ``start()``, then ``run(stop)`` or ``spin(t)``; ``close()``."""

    def __init__(self, config: TrackerConfig, *, session=None, scenario=None, clock: TeamClock | None = None,
                 source: StateSource | None = None):
        from maps.scenario import load_scenario

        self.config = config
        self.scenario = scenario if scenario is not None else load_scenario(config.scenario)
        self.spec = self.scenario.agent(config.agent)  # unknown agent -> ScenarioError (exit 2)
        self.agent = config.agent
        self.team = config.team or self.scenario.name
        validate_id(self.team, "team id")
        self.keys = Keys(config.prefix, config.ros2_namespace)
        self.clock = clock or TeamClock(epoch=config.epoch if config.epoch is not None else time.time(),
                                        scale=config.time_scale)
        self.dt = float(config.dt or self.scenario.section("sim").get("dt", 0.02))
        self._session = session
        self._own_session = session is None
        self._source = source
        self._lock = threading.RLock()
        self._entities: list = []
        self._followers: list = []
        self._token = None
        self._pub = None
        self._ros = None
        self._scan_src = None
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
        self.started = False
        self.closed = False
        self.role_manager = None
        # recording and statistics
        self._rec: dict[str, list] = {k: [] for k in ("t", "x", "y", "yaw", "v", "w", "mode", "clearance", "sep",
                                                      "z", "leg", "leaders", "zeta", "member", "scale", "shaping",
                                                      "off_x", "off_y")}
        self.events: list[dict] = []
        self.stats = {"steps": 0, "published": 0, "states_received": 0, "collisions_obstacle": 0,
                      "collisions_agent": 0, "min_clearance_m": math.inf, "min_separation_m": math.inf,
                      "max_lag_s": 0.0, "late_publications": 0, "bursts_capped": 0, "resumed": False, "trajectories": 0, "roles": 0, "cpu_s": 0.0, "max_lag_at": None}
        self._in_obst = False
        self._in_agent = False
        self._ranges = None
        self._next_scan = -math.inf
        self._followed_key = None
        self._trail_released = None  # the LeaderPath whose trail this follower left at the path's end
        try:
            self.formation_kind = formation_kind(self.scenario, config.formation)
        except ValueError as exc:
            raise ConfigError(str(exc)) from None
        self._build_controller()
        self.formation = TeamFormation(self, self.formation_kind)
        self._leader_sets: list[list[str]] = []
        self._leader_set_index: dict[tuple, int] = {}
        self._leg_view = None
        self._roles_leaders = None
        self._fs = (None, -1, None, None, None, None, None)  # leg, leader set, ζ_total, member, s_f, state, own offset

    # ---------------------------------------------------------------- setup
    def _build_controller(self):
        sc, a = self.scenario, self.spec
        from controllers.sliding_mode import make_controller

        self.ctrl = make_controller("tsmc", sc.section("controller"))
        self.is_ground = a.is_ground
        self.radius = float(a.radius)
        self.sdf = sc.world.sdf(sc.resolution)
        self.apf = None
        self.lidar = None
        obstacles = bool(len(sc.world.primitives) or sc.world.grid is not None)
        scans = self.config.publish_scans if self.config.publish_scans is not None else (
            self.formation_kind == "supervised" and obstacles)
        if self.is_ground and ((self.config.avoid and (obstacles or len(sc.agents) > 1)) or scans):
            from maps.raycast import LidarSpec

            lid = sc.section("lidar")
            self.lidar = LidarSpec(**lid) if lid else LidarSpec()
        if self.is_ground and self.config.avoid and (obstacles or len(sc.agents) > 1):
            from controllers.apf import make_apf

            self.apf = make_apf("novel", variant="lidar", world=sc.world, overrides=sc.section("apf"),
                                body_radius=[self.radius], lidar=self.lidar)
            self.apf.reset(1)
        if not self.is_ground:
            from controllers.models import QuadrotorModel

            self.quad_model = QuadrotorModel()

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
        return self._session

    @property
    def source(self) -> StateSource:
        return self._source

    def start(self) -> "Tracker":
        """Open the session (unless given), declare everything, fetch the latest roles / trajectories."""
        from ..client import LatestFollower, _callback
        from ..transport import open_session
        import zenoh

        if self.started:
            return self
        cfg = self.config
        if self._session is None:
            self._session = open_session(TransportConfig(mode="client", connect=cfg.connect),
                                         retry_s=cfg.connect_timeout_s)
        s, k = self._session, self.keys
        if cfg.peer_states:
            self._entities.append(s.declare_subscriber(k.all_states, _callback(self._on_state)))
        if cfg.serve_cache:
            self._entities.append(s.declare_queryable(k.roles(self.team), _callback(self._on_roles_query)))
            self._entities.append(s.declare_queryable(k.team_trajectories(self.team), _callback(self._on_traj_query)))
            self._entities.append(s.declare_queryable(k.all_states, _callback(self._on_state_query)))
        self._pub = s.declare_publisher(k.state(self.agent), encoding=JSON,
                                        congestion_control=zenoh.CongestionControl.BLOCK)
        if cfg.ros2 or cfg.state_source in ("ros2", "mocap") or cfg.scan_source == "ros2":
            from ..ros2 import tracker_publisher

            self._ros = tracker_publisher(s, cfg, self.clock)
            if cfg.scan_source == "ros2":
                from .plant import Ros2ScanSource

                self._scan_src = Ros2ScanSource(self._ros.link, self.agent)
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
        self._followers.append(LatestFollower(s, k.team_trajectories(self.team), self._on_traj, fetch_timeout_s=1.0))
        self._followers.append(LatestFollower(s, k.roles(self.team), self._on_roles, fetch_timeout_s=1.0))
        ents, fols, _pubs = self.formation.start(s, k, self.team, serve_cache=cfg.serve_cache)
        self._entities.extend(ents)
        self._followers.extend(fols)
        self._token = s.liveliness().declare_token(k.alive_tracker(self.agent))
        if cfg.role_manager:
            from ..role_manager import RoleManager

            self.role_manager = RoleManager(self, grace_s=cfg.reassign_grace_s).start()
        self.sim_t = self.clock.now()
        self.started = True
        self._rebuild_view()
        return self

    def _fetch_own_state(self) -> RobotState | None:
        best = None
        try:
            for rep in self._session.get(self.keys.state(self.agent), timeout=0.5):
                if rep.ok is None:
                    continue
                try:
                    st = RobotState.from_json(rep.ok.payload.to_bytes())
                except Exception:
                    continue
                if st.agent == self.agent and (best is None or st.stamp > best.stamp):
                    best = st
        except Exception:  # pragma: no cover - transport trouble: start from the scenario
            return None
        return best

    # ---------------------------------------------------------------- zenoh callbacks (zenoh threads)
    def _on_state(self, sample):
        key = str(sample.key_expr)
        parts = key.rsplit("/", 2)
        if len(parts) != 3 or parts[2] != "state":
            return
        agent = parts[1]
        if agent == self.agent:
            return
        self._raw_states[agent] = sample.payload.to_bytes()
        self.stats["states_received"] += 1

    def _on_traj(self, key, msg):
        if not isinstance(msg, AgentTrajectory) or msg.team != self.team:
            return
        with self._lock:
            old = self._trajs.get(key)
            if old is not None and _traj_rank(old) >= _traj_rank(msg):
                return  # an older plan or generation arriving late (e.g. a late-joiner reply)
            self._trajs[key] = msg
            self._traj_raw[key] = msg.to_json()
            self._dirty = True
            self.stats["trajectories"] += 1

    def _on_roles(self, key, msg):
        if not isinstance(msg, RoleAssignment) or msg.team != self.team:
            return
        self.offer_roles(msg)

    def offer_roles(self, msg: RoleAssignment, raw: bytes | None = None) -> bool:
        """Take a roles message if it is newer (stamp, generation) than the current one."""
        with self._lock:
            old = self._roles
            if old is not None and (msg.stamp, msg.generation) <= (old.stamp, old.generation):
                return False
            self._roles = msg
            self._roles_raw = raw or msg.to_json()
            self._dirty = True
            self.stats["roles"] += 1
        return True

    def _reply_all(self, query, items):
        try:
            for key, body in items:
                query.reply(key, body, encoding=JSON)
        except Exception as exc:  # pragma: no cover
            log.debug("cache reply failed: %s", exc)
        finally:
            try:
                query.drop()
            except Exception:
                pass

    def _on_roles_query(self, query):
        with self._lock:
            items = [(self.keys.roles(self.team), self._roles_raw)] if self._roles_raw else []
        self._reply_all(query, items)

    def _on_traj_query(self, query):
        import zenoh

        try:
            want = zenoh.KeyExpr(str(query.key_expr))
            with self._lock:
                items = [(k, b) for k, b in self._traj_raw.items() if want.intersects(zenoh.KeyExpr(k))]
        except Exception:  # pragma: no cover
            items = []
        self._reply_all(query, items)

    def _on_state_query(self, query):
        import zenoh

        try:
            want = zenoh.KeyExpr(str(query.key_expr))
            items = []
            own = self._own_state_bytes
            if own is not None:
                items.append((self.keys.state(self.agent), own))
            for a, b in list(self._raw_states.items()):
                k = self.keys.state(a)
                if want.intersects(zenoh.KeyExpr(k)):
                    items.append((k, b))
            items = [(k, b) for k, b in items if want.intersects(zenoh.KeyExpr(k))]
        except Exception:  # pragma: no cover
            items = []
        self._reply_all(query, items)

    _own_state_bytes: bytes | None = None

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
        age = t - st.t
        if age <= self.config.stale_s:
            a = max(age, -self.config.stale_s)
            return st.x + st.vx * a, st.y + st.vy * a, st.vx, st.vy, True
        return st.x, st.y, 0.0, 0.0, False

    # ---------------------------------------------------------------- view
    def _rebuild_view(self):
        with self._lock:
            self._dirty = False
            roles_msg = self._roles
            trajs = list(self._trajs.items())
        mine_by_key = None
        by_role: dict[str, AgentTrajectory] = {}
        pid = roles_msg.plan_id if roles_msg is not None else None
        for key, tr in trajs:
            if tr.agent == self.agent and (mine_by_key is None or _traj_rank(tr) > _traj_rank(mine_by_key)):
                mine_by_key = tr
            if tr.role is None:
                continue
            cur = by_role.get(tr.role)
            if cur is None or (tr.plan_id == pid, *_traj_rank(tr)) > (cur.plan_id == pid, *_traj_rank(cur)):
                by_role[tr.role] = tr
        if roles_msg is not None:
            roles = dict(roles_msg.roles)
            role = roles.get(self.agent)
            gen = roles_msg.generation
        else:
            role = mine_by_key.role if mine_by_key is not None else None
            roles = {self.agent: role} if role else {}
            gen = 0
        tracks = {r: PlanTrack.of(tr, self.clock) for r, tr in by_role.items()}
        my_track = tracks.get(role) if role is not None else None
        if my_track is None and mine_by_key is not None and (roles_msg is None or mine_by_key.plan_id == pid):
            my_track = PlanTrack.of(mine_by_key, self.clock)
        view = View(role=role, roles=roles, generation=gen, plan_id=pid,
                    leader_tracks={r: t for r, t in tracks.items() if is_leader_role(r)}, tracks=tracks,
                    my_track=my_track)
        self._leg_view = None
        if role is not None and role in tracks and (is_leader_role(role) or role not in self.slots):
            view = _replace(view, kind="leader", track=tracks[role])
        elif role is None and mine_by_key is not None and roles_msg is None:
            view = _replace(view, kind="leader", track=PlanTrack.of(mine_by_key, self.clock))
        elif role is not None and role in self.slots and not is_leader_role(role):
            topo = topology_for(self.scenario, roles, self.slots)
            nbs = tuple((j, self.slot_offsets[self.slots[roles[j]]]) for j in topo.get(self.agent, ()))
            view = _replace(view, kind="follower", offset=self.slot_offsets[self.slots[role]], neighbours=nbs,
                            shape=self._shape(tracks))
        self.view = view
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
        if self.formation_kind == "off":
            return None
        lead = sorted((r for r in tracks if is_leader_role(r) and r in self.slots), key=role_number)
        if len(lead) < 2:
            return None
        a, b = lead[0], lead[1]
        try:
            return ShapeTransform(tracks[a], tracks[b], self.slot_offsets[self.slots[a]], self.slot_offsets[self.slots[b]],
                                  forward=self.forward)
        except ValueError:
            return None

    # ---------------------------------------------------------------- control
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
        sx = sy = svx = svy = 0.0
        n = 0
        frame = shape.frame(t) if shape is not None else None
        for j, off in neighbours:
            pj = self.peer_position(j, t)
            if pj is None or not pj[4]:
                continue
            oj = shape.offset(off, t, frame) if shape is not None else off
            dj = shape.offset_rate(off, t) if shape is not None else (0.0, 0.0)
            sx += pj[0] - oj[0]
            sy += pj[1] - oj[1]
            svx += pj[2] - dj[0]
            svy += pj[3] - dj[1]
            n += 1
        if n == 0:  # no fresh neighbour: brake (control_step turns "stopping" into "stopped" at rest)
            return self._brake_mode()
        oi = shape.offset(offset, t, frame) if shape is not None else offset
        di = shape.offset_rate(offset, t) if shape is not None else (0.0, 0.0)
        return "following", (oi[0] + sx / n, oi[1] + sy / n, di[0] + svx / n, di[1] + svy / n, 0.0, 0.0)

    def _follow_decision(self, t, d, smp=None):
        """Slot target from the formation decision: ``δ_i(t) + mean_j (p_j(t) - δ_j(t))`` over the fresh agents
        this one receives from, the ramped offset rates as velocity feed-forward."""
        fm = self.formation
        sx = sy = svx = svy = 0.0
        n = 0
        for j in d.neighbours.get(self.agent, ()):
            pj = self.peer_position(j, t)
            if pj is None or not pj[4]:
                continue
            oj = fm.offset(j, t)
            if oj is None:
                continue
            dj = fm.offset_rate(j, t)
            sx += pj[0] - oj[0]
            sy += pj[1] - oj[1]
            svx += pj[2] - dj[0]
            svy += pj[3] - dj[1]
            n += 1
        if n == 0:
            return self._brake_mode()
        oi = fm.offset(self.agent, t) or (0.0, 0.0)
        di = fm.offset_rate(self.agent, t)
        cx, cy, cvx, cvy = sx / n, sy / n, svx / n, svy / n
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
        hx, hy = self._trail_frame(t, d)
        best = None
        for a in d.leaders:
            ol = fm.offset(a, t)
            if ol is None:
                continue
            rx, ry = oi[0] - ol[0], oi[1] - ol[1]
            along, lat = rx * hx + ry * hy, -rx * hy + ry * hx
            if along >= -1e-6:
                continue
            key = (round(abs(lat), 6), -along, a)
            if best is None or key < best[0]:
                best = (key, a, ol)
        if best is None:
            return None
        _, lead, ol = best
        path = fm.leader_path(t, (lead,))
        if path is None:
            return None
        mx, my = cx + ol[0], cy + ol[1]
        s_now = path.locate((mx, my))
        pm, u = path.at(s_now)
        rx, ry = oi[0] - ol[0], oi[1] - ol[1]
        a = rx * hx + ry * hy
        b = -rx * hy + ry * hx
        pq, uq = path.at(s_now + a)
        ex, ey = mx - pm[0], my - pm[1]
        sp = cvx * u[0] + cvy * u[1]
        out = (pq[0] - b * uq[1] + ex, pq[1] + b * uq[0] + ey, sp * uq[0], sp * uq[1], 0.0, 0.0)
        if self._trail_released is path:
            return None
        if s_now >= float(path.s[-1]) - TRAIL_END_M and smp is not None \
                and math.hypot(smp.x - out[0], smp.y - out[1]) <= TRAIL_RELEASE_M:
            # the leader rests at its path's end and this follower came along the path to its trail point: from
            # here it takes its slot at the goal (the trail point |a| of arc behind a bend is not the slot)
            self._trail_released = path
            self._event("trail_released", leader=lead, t=t)
            return None
        return out

    def _trail_frame(self, t, d) -> tuple[float, float]:
        """Unit travel direction the trail splits offsets in: the running leg's direction (previous goal, or the
        start centre, to the leg's goal: the way the leaders' planned path goes), else the decision's heading.
        The decision's heading is the bearing from the (estimated) centre to the goal: it swings round as the
        centre closes on the goal and is frozen at an arbitrary angle once the supervisor is done, which turned
        the along/lateral split by up to 180° at the last goal (``ch5_decentralised``: a follower sent across
        the obstacle and back through the gap)."""
        if d.state in ("shaping", "expanding") and d.shape_heading is not None:
            # the shaped offsets are lateral × s_f, along × s_f^p in the shaper's frame: split them in that frame,
            # so a follower's lateral distance from its leader's path is the shrunk one (another frame mixes the
            # along-track part into it and can put the trail point in the gap's wall)
            return math.cos(d.shape_heading), math.sin(d.shape_heading)
        sched = self.formation.leg_at(t)
        if sched is not None:
            fwd = self._leg_forward(sched[1])
            if fwd is not None:
                return fwd
        return math.cos(d.heading), math.sin(d.heading)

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
        soa = self.formation.slot_of_agent()
        out = None
        if self.agent in soa and self.agent not in lead:
            topo = topology_from(self.scenario, soa, set(lead))
            nbs = tuple((j, self.slot_offsets[soa[j]]) for j in topo.get(self.agent, ()))
            shape = None
            roles = self.view.roles
            tracks = self.view.tracks
            pair = [a for a in lead if roles.get(a) in tracks][:2]
            if len(pair) == 2 and self.formation_kind != "off":
                try:
                    shape = ShapeTransform(tracks[roles[pair[0]]], tracks[roles[pair[1]]],
                                           self.slot_offsets[soa[pair[0]]], self.slot_offsets[soa[pair[1]]],
                                           forward=self._leg_forward(leg))
                except ValueError:
                    shape = None
            out = (nbs, self.slot_offsets[soa[self.agent]], shape)
        self._leg_view = (key, out)
        return out

    def _leg_forward(self, leg):
        if leg.kind == "goal" and leg.goal is not None and leg.index > 0:
            prev = self.formation.schedule().legs[leg.index - 1].goal
            if prev is not None:
                dx, dy = leg.goal[0] - prev[0], leg.goal[1] - prev[1]
                n = math.hypot(dx, dy)
                if n > 1e-9:
                    return (dx / n, dy / n)
        return self.forward

    def _bodies(self, t: float):
        cen, rad = [], []
        for a in self.peer_agents():
            p = self.peer_position(a, t)
            if p is None:
                continue
            st = self.peer_state(a)
            if st is not None and st.z > 0.3:  # flying: above the ground robots' LiDAR plane
                continue
            try:
                r = self.scenario.agent(a).radius
            except Exception:
                r = 0.105
            cen.append((p[0], p[1]))
            rad.append(r)
        if not cen:
            return None
        return np.array(cen, dtype=float), np.array(rad, dtype=float)

    def control_step(self, t: float) -> None:
        """One control step at team time ``t`` over ``dt`` (desired point, law, APF, plant, bookkeeping)."""
        if self._dirty:
            self._rebuild_view()
        src = self._source
        smp = src.state()
        if smp is None:  # external source without odometry yet
            return
        if self.lidar is not None and (self._ranges is None or t >= self._next_scan - 1e-9):
            from maps.raycast import scan

            pose = (smp.x, smp.y, smp.yaw)
            bodies = self._bodies(t)
            if self._scan_src is not None:  # the robot's own LaserScan (--scan-source ros2)
                self._ranges = self._scan_src.beams(self.lidar)
            else:
                self._ranges = scan(np.array([pose]), self.scenario.world, self.lidar, bodies, self_index=None)
                if self._ros is not None and self.config.state_source == "sim":  # as a real robot's LaserScan
                    _quiet(lambda: self._ros.publish_scan(self.agent, self._ranges[0], self.lidar, t))
            self._next_scan = t + self.lidar.period
            if self.formation.supervised or self.formation.publishes_scans:
                self.formation.note_scan(t, pose, _without_bodies(pose, self._ranges[0], bodies, self.lidar))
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
                v = max(0.0, smp.v - self.config.brake * self.dt) if smp.v >= 0 else min(0.0, smp.v + self.config.brake * self.dt)
                cmd = (v, 0.0)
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

    def _command_height(self, h):
        """Quadrotors: move the commanded height towards ζ's height (formation sets) at HEIGHT_RATE, else the
        agent's own height (SPEC §6: height is a function of ζ; altitude held by its own PID)."""
        src = self._source
        if not hasattr(src, "z"):
            return
        target = float(h) if h is not None else (float(self.spec.z) or 1.0)
        step = HEIGHT_RATE * self.dt
        src.z += max(-step, min(step, target - src.z))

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
        key = tuple(lead)
        li = self._leader_set_index.get(key)
        if li is None:
            li = self._leader_set_index[key] = len(self._leader_sets)
            self._leader_sets.append(list(key))
        sched = fm.leg_at(t) if d is None else None
        leg = d.leg if d is not None else (sched[0] if sched is not None else None)
        if d is None:
            self._fs = (leg, li, None, None, None, None, None)
        else:
            self._fs = (leg, li, d.zeta_total, d.member, d.scale, _GAP_CODE.get(d.state, -1), fm.offset(self.agent, t))

    def _ground_law(self, t, smp, d):
        from controllers.sliding_mode import ground_tsmc_complex

        pos = np.array([complex(smp.x, smp.y)])
        h = np.array([complex(math.cos(smp.yaw), math.sin(smp.yaw))])
        pd = np.array([complex(d[0], d[1])])
        vd = np.array([complex(d[2], d[3])])
        ad = np.array([complex(d[4], d[5])])
        hk = {}
        if len(d) > 6:  # a refined (unicycle) plan: its heading θ_d and turn rate ω_d (PlanTrack.sample)
            hk = {"heading_d": np.array([complex(math.cos(d[6]), math.sin(d[6]))]), "omega_d": np.array([d[7]])}
        v, w, _s, _xe = ground_tsmc_complex(pos, h, np.array([smp.v]), pd, vd, ad, self.ctrl.ground, **hk)
        v, w = float(v[0]), float(w[0])
        if self.apf is not None:  # the scan is taken in control_step (every LiDAR period)
            dv, dw = self.apf(t, np.array([[smp.x, smp.y, smp.yaw]]), np.array([smp.v]),
                              np.array([[d[0], d[1]]]), self._ranges)
            v += float(dv[0])
            w += float(dw[0])
        return v, w

    def _quad_law(self, smp, d):
        from controllers.sliding_mode import quad_tsmc

        src = self._source
        g = self.quad_model.g
        theta = src.attitude.reshape(1, 2) if hasattr(src, "attitude") else np.zeros((1, 2))
        ep = np.array([[smp.x - d[0], smp.y - d[1]]])
        ev = np.array([[smp.vx - d[2], smp.vy - d[3]]])
        eth = theta - np.array([[d[4], d[5]]]) / g
        u, _s = quad_tsmc(ep, ev, eth, theta, np.array([1.0]), np.zeros((1, 2)), self.ctrl.quad, self.quad_model)
        return u[0]

    def _account(self, t):
        smp = self._source.state()
        if smp is None:
            return
        clr = float(self.sdf.distance(np.array([[smp.x, smp.y]]))[0]) - self.radius
        sep = math.inf
        for a in self.peer_agents():
            p = self.peer_position(a, t)
            if p is None:
                continue
            st = self.peer_state(a)
            if st is not None and abs(st.z - smp.z) > 0.3:
                continue
            try:
                r = self.scenario.agent(a).radius
            except Exception:
                r = 0.105
            sep = min(sep, math.hypot(p[0] - smp.x, p[1] - smp.y) - self.radius - r)
        st = self.stats
        if self.is_ground:
            st["min_clearance_m"] = min(st["min_clearance_m"], clr)
            hit = clr < 0
            if hit and not self._in_obst:
                st["collisions_obstacle"] += 1
                self._event("collision", with_="obstacle", t=t, clearance=clr)
            self._in_obst = hit
        st["min_separation_m"] = min(st["min_separation_m"], sep)
        hit = sep < 0
        if hit and not self._in_agent:
            st["collisions_agent"] += 1
            self._event("collision", with_="agent", t=t, separation=sep)
        self._in_agent = hit
        r = self._rec
        r["t"].append(round(t, 4))
        r["x"].append(round(smp.x, 5))
        r["y"].append(round(smp.y, 5))
        r["yaw"].append(round(smp.yaw, 5))
        r["v"].append(round(smp.v, 5))
        r["w"].append(round(smp.w, 5))
        r["mode"].append(_MODE_CODE.get(self.mode, -1))
        r["clearance"].append(round(clr, 5))
        r["sep"].append(round(sep, 5) if math.isfinite(sep) else None)
        leg, li, zt, mem, sc_, gs, off = self._fs
        r["z"].append(round(smp.z, 4))
        r["leg"].append(leg)
        r["leaders"].append(li)
        r["zeta"].append(None if zt is None else round(zt, 4))
        r["member"].append(mem)
        r["scale"].append(None if sc_ is None else round(sc_, 4))
        r["shaping"].append(gs)
        r["off_x"].append(None if off is None else round(off[0], 4))
        r["off_y"].append(None if off is None else round(off[1], 4))

    def _event(self, event: str, **kw):
        kw.setdefault("t", self.sim_t)
        self.events.append({"event": event, "wall": round(time.time(), 4), **kw})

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
        self._pub.put(body)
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
        st = dict(self.stats)
        for k in ("min_clearance_m", "min_separation_m"):
            if not math.isfinite(st[k]):
                st[k] = None
        return {"schema": "tvf.tracker_log/1", "agent": self.agent, "team": self.team, "type": self.spec.type,
                "radius": self.radius, "dt": self.dt, "time_scale": self.clock.scale, "epoch": self.clock.epoch,
                "scenario": self.scenario.name, "modes": list(MODES), "stats": st, "events": self.events,
                "role": self.view.role, "mode": self.mode, "formation": self.formation_report(), "samples": self._rec}

    def formation_report(self) -> dict:
        """The log's ``formation`` section: kind, the leader-set table of ``samples.leaders``, shaper state codes,
        the coordinator, publication counts, the leg schedule seen, and the last decision."""
        fm = self.formation
        d = fm.decision
        legs = fm.schedule()
        return {"kind": self.formation_kind, "leader_sets": [list(x) for x in self._leader_sets],
                "shaping_states": list(GAP_STATES), "coordinator": fm.coordinator,
                "scans_published": fm.scans_published, "states_published": fm.states_published,
                "legs": None if legs is None else [{"index": lg.index, "kind": lg.kind, "t_start": lg.t_start,
                                                     "t_end": lg.t_end, "leaders": list(lg.leaders)} for lg in legs.legs],
                "t0": fm.t0(), "own": fm.trace if fm.supervised else None,
                "last": None if d is None else {"t": d.t, "source": d.source, "leg": d.leg, "goal_index": d.goal_index,
                                                "leaders": list(d.leaders), "state": d.state, "W": d.W,
                                                "scale": d.scale, "zeta": d.zeta, "zeta_total": d.zeta_total,
                                                "member": d.member, "member_name": d.member_name,
                                                "height": d.height, "impassable": d.impassable, "done": d.done}}

    def close(self, timeout_s: float = CLOSE_TIMEOUT_S) -> bool:
        """Write the run log, then undeclare everything on Zenoh within ``timeout_s`` wall seconds.  False when
        the undeclarations did not finish in time (a session stuck in a router exchange, e.g. right after a
        neighbour was killed): the caller should then exit without waiting for the session either."""
        if self.closed:
            return True
        self.closed = True
        if self.config.log_path:  # first: whatever Zenoh does next, the run's record is on disk
            p = Path(self.config.log_path)
            p.parent.mkdir(parents=True, exist_ok=True)
            tmp = p.with_suffix(p.suffix + ".tmp")
            tmp.write_text(json.dumps(self.log_document(), separators=(",", ":")))
            tmp.replace(p)
        ok = bounded(self._undeclare_all, timeout_s)
        if not ok:
            log.warning("tracker %s: Zenoh undeclarations did not finish within %.1f s", self.agent, timeout_s)
        return ok

    def _undeclare_all(self) -> None:
        if self.role_manager is not None:
            self.role_manager.close()
        if self._token is not None:
            _quiet(self._token.undeclare)
        for f in self._followers:
            _quiet(f.close)
        for e in self._entities:
            _quiet(e.undeclare)
        _quiet(self.formation.close)
        if self._source is not None:
            _quiet(self._source.close)
        if self._scan_src is not None:
            _quiet(self._scan_src.close)
        if self._ros is not None:
            _quiet(self._ros.close)
        if self._pub is not None:
            _quiet(self._pub.undeclare)
        if self._own_session and self._session is not None:
            _quiet(self._session.close)

    def __enter__(self):
        return self.start()

    def __exit__(self, *exc):
        self.close()


def _without_bodies(pose, ranges, bodies, lidar, margin: float = 0.02):
    """``ranges`` with the returns off the teammates' bodies (as placed in the ray cast) set to inf: the
    environment part of the scan, which is what the team's formation cloud is made of (SPEC §5.2: the team's
    own bodies are not obstructions; dropping them where the scan was taken avoids mistaking a teammate that
    has moved since for an obstacle)."""
    r = np.asarray(ranges, dtype=float)
    if bodies is None:
        return r
    cen, rad = bodies
    k = np.flatnonzero(np.isfinite(r))
    if not k.size:
        return r
    ang = pose[2] + k * lidar.angle_increment
    px = pose[0] + r[k] * np.cos(ang)
    py = pose[1] + r[k] * np.sin(ang)
    d = np.hypot(px[:, None] - cen[None, :, 0], py[:, None] - cen[None, :, 1]) - rad[None, :]
    hit = (d <= margin).any(axis=1)
    if not hit.any():
        return r
    out = r.copy()
    out[k[hit]] = np.inf
    return out


def _replace(view: View, **kw) -> View:
    from dataclasses import replace

    return replace(view, **kw)


def _traj_rank(tr: AgentTrajectory) -> tuple:
    """Order of trajectory messages for one key / role: the newer plan (stamp), then the higher replan generation
    of that plan (which keeps its stamp), then the planner id (two planners' competing generations: the same
    winner on every tracker)."""
    return (tr.stamp, tr.generation, tr.planner_id)


def bounded(fn, timeout_s: float) -> bool:
    """Run ``fn()`` in a daemon thread and wait at most ``timeout_s``: True when it returned (or raised) in time."""
    import threading

    th = threading.Thread(target=lambda: _quiet(fn), name="tvf-close", daemon=True)
    th.start()
    th.join(max(float(timeout_s), 0.0))
    return not th.is_alive()


def _quiet(fn):
    try:
        fn()
    except Exception:
        pass
