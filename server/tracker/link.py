"""The tracker's Zenoh link: session, subscriptions, queryables, publications, liveliness, teardown.

:class:`TrackerLink` opens (or takes) the session and declares, for one tracker (its *host*, a
:class:`~server.tracker.core.Tracker`): the subscriber on every robot's state, the cache queryables (roles,
trajectories, states), the state publisher, the ROS 2 side (odometry / path / scans, ``--ros2``), the followers of
the team's trajectories and roles, and the liveliness token; :meth:`TrackerLink.close` undeclares all of it.

What arrives is stored on the host by the callbacks here (:func:`on_state`, :func:`on_traj`, :func:`offer_roles`,
plain functions of the host, bound as the tracker's methods): the raw states ``_raw_states``, the trajectories
``_trajs`` / ``_traj_raw`` (kept by :func:`~server.tracker.view._traj_rank`), the roles ``_roles`` /
``_roles_raw``, with ``_dirty`` set for the view to be rebuilt; all under the host's ``_lock``.
"""
from __future__ import annotations

import logging
import threading

from ..schema import AgentTrajectory, RoleAssignment, RobotState
from ..transport import TransportConfig
from .view import _traj_rank

__all__ = ["TrackerLink", "CLOSE_TIMEOUT_S", "JSON", "bounded", "on_state", "on_traj", "on_roles", "offer_roles",
           "reply_all"]

log = logging.getLogger("tvf.track")

CLOSE_TIMEOUT_S = 4.0
"""[s, wall] how long closing a tracker may wait for Zenoh (the demo's SIGTERM grace is 10 s)."""
JSON = "application/json"


# ---------------------------------------------------------------- callbacks (zenoh threads), functions of the host
def on_state(host, sample) -> None:
    key = str(sample.key_expr)
    parts = key.rsplit("/", 2)
    if len(parts) != 3 or parts[2] != "state":
        return
    agent = parts[1]
    if agent == host.agent:
        return
    host._raw_states[agent] = sample.payload.to_bytes()
    host.stats["states_received"] += 1


def on_traj(host, key, msg) -> None:
    if not isinstance(msg, AgentTrajectory) or msg.team != host.team:
        return
    with host._lock:
        old = host._trajs.get(key)
        if old is not None and _traj_rank(old) >= _traj_rank(msg):
            return  # an older plan or generation arriving late (e.g. a late-joiner reply)
        host._trajs[key] = msg
        host._traj_raw[key] = msg.to_json()
        host._dirty = True
        host.stats["trajectories"] += 1


def on_roles(host, key, msg) -> None:
    if not isinstance(msg, RoleAssignment) or msg.team != host.team:
        return
    host.offer_roles(msg)


def offer_roles(host, msg: RoleAssignment, raw: bytes | None = None) -> bool:
    """Take a roles message if it is newer (stamp, generation) than the current one."""
    with host._lock:
        old = host._roles
        if old is not None and (msg.stamp, msg.generation) <= (old.stamp, old.generation):
            return False
        host._roles = msg
        host._roles_raw = raw or msg.to_json()
        host._dirty = True
        host.stats["roles"] += 1
    return True


def reply_all(query, items) -> None:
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


def on_roles_query(host, query) -> None:
    with host._lock:
        items = [(host.keys.roles(host.team), host._roles_raw)] if host._roles_raw else []
    reply_all(query, items)


def on_traj_query(host, query) -> None:
    import zenoh

    try:
        want = zenoh.KeyExpr(str(query.key_expr))
        with host._lock:
            items = [(k, b) for k, b in host._traj_raw.items() if want.intersects(zenoh.KeyExpr(k))]
    except Exception:  # pragma: no cover
        items = []
    reply_all(query, items)


def on_state_query(host, query) -> None:
    import zenoh

    try:
        want = zenoh.KeyExpr(str(query.key_expr))
        items = []
        own = host._own_state_bytes
        if own is not None:
            items.append((host.keys.state(host.agent), own))
        for a, b in list(host._raw_states.items()):
            k = host.keys.state(a)
            if want.intersects(zenoh.KeyExpr(k)):
                items.append((k, b))
        items = [(k, b) for k, b in items if want.intersects(zenoh.KeyExpr(k))]
    except Exception:  # pragma: no cover
        items = []
    reply_all(query, items)


# ---------------------------------------------------------------- the link
class TrackerLink:
    """The Zenoh entities of one tracker (module docstring).  ``open_io()``, then ``follow()``; ``close_all()``."""

    def __init__(self, host, session=None):
        self.host = host
        self.session = session
        self.own_session = session is None
        self.entities: list = []
        self.followers: list = []
        self.token = None
        self.pub = None
        self.ros = None
        self.scan_src = None

    def open_io(self) -> None:
        """Open the session (unless given); declare the state subscriber, the cache queryables, the state
        publisher and the ROS 2 side."""
        from ..client import _callback
        from ..transport import open_session
        import zenoh

        h, cfg = self.host, self.host.config
        if self.session is None:
            self.session = open_session(TransportConfig(mode="client", connect=cfg.connect),
                                        retry_s=cfg.connect_timeout_s)
        s, k = self.session, h.keys
        if cfg.peer_states:
            self.entities.append(s.declare_subscriber(k.all_states, _callback(h._on_state)))
        if cfg.serve_cache:
            self.entities.append(s.declare_queryable(k.roles(h.team), _callback(h._on_roles_query)))
            self.entities.append(s.declare_queryable(k.team_trajectories(h.team), _callback(h._on_traj_query)))
            self.entities.append(s.declare_queryable(k.all_states, _callback(h._on_state_query)))
        self.pub = s.declare_publisher(k.state(h.agent), encoding=JSON, congestion_control=zenoh.CongestionControl.BLOCK)
        if cfg.ros2 or cfg.state_source in ("ros2", "mocap") or cfg.scan_source == "ros2":
            from ..ros2 import tracker_publisher

            self.ros = tracker_publisher(s, cfg, h.clock)
            if cfg.scan_source == "ros2":
                from .plant import Ros2ScanSource

                self.scan_src = Ros2ScanSource(self.ros.link, h.agent)

    def follow(self) -> None:
        """Follow the team's trajectories and roles (latest values fetched now), start the formation side's
        entities and declare the liveliness token."""
        from ..client import LatestFollower

        h, s, k = self.host, self.session, self.host.keys
        self.followers.append(LatestFollower(s, k.team_trajectories(h.team), h._on_traj, fetch_timeout_s=1.0))
        self.followers.append(LatestFollower(s, k.roles(h.team), h._on_roles, fetch_timeout_s=1.0))
        ents, fols, _pubs = h.formation.start(s, k, h.team, serve_cache=h.config.serve_cache)
        self.entities.extend(ents)
        self.followers.extend(fols)
        self.token = s.liveliness().declare_token(k.alive_tracker(h.agent))

    def fetch_own_state(self) -> RobotState | None:
        """The newest state of the host's agent that the team still serves (a restarted tracker resumes it)."""
        h = self.host
        best = None
        try:
            for rep in self.session.get(h.keys.state(h.agent), timeout=0.5):
                if rep.ok is None:
                    continue
                try:
                    st = RobotState.from_json(rep.ok.payload.to_bytes())
                except Exception:
                    continue
                if st.agent == h.agent and (best is None or st.stamp > best.stamp):
                    best = st
        except Exception:  # pragma: no cover - transport trouble: start from the scenario
            return None
        return best

    def publish(self, body: bytes) -> None:
        self.pub.put(body)

    def close_all(self, role_manager=None, formation=None, source=None) -> None:
        """Undeclare everything (the role manager's entities first, the session last when it is the link's)."""
        if role_manager is not None:
            role_manager.close()
        if self.token is not None:
            _quiet(self.token.undeclare)
        for f in self.followers:
            _quiet(f.close)
        for e in self.entities:
            _quiet(e.undeclare)
        if formation is not None:
            _quiet(formation.close)
        if source is not None:
            _quiet(source.close)
        if self.scan_src is not None:
            _quiet(self.scan_src.close)
        if self.ros is not None:
            _quiet(self.ros.close)
        if self.pub is not None:
            _quiet(self.pub.undeclare)
        if self.own_session and self.session is not None:
            _quiet(self.session.close)


def bounded(fn, timeout_s: float) -> bool:
    """Run ``fn()`` in a daemon thread and wait at most ``timeout_s``: True when it returned (or raised) in time."""
    th = threading.Thread(target=lambda: _quiet(fn), name="tvf-close", daemon=True)
    th.start()
    th.join(max(float(timeout_s), 0.0))
    return not th.is_alive()


def _quiet(fn):
    try:
        fn()
    except Exception:
        pass
