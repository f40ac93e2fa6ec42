"""ROS 2 settings (the ``--ros2 bridge|rmw_zenoh`` flags) and the link that publishes / subscribes ROS 2 topics.

Two ways a ROS 2 robot reaches tvf over Zenoh (docs/ros2.md):

* ``bridge``: through ``zenoh-bridge-ros2dds`` / ``zenoh-plugin-ros2dds`` next to a DDS ROS 2 system — a
  topic ``/r1/odom`` is the key ``r1/odom`` (the bridge's own ``namespace`` setting goes before it), the
  payload is bare CDR.  A latched (TRANSIENT_LOCAL) topic is answered to late joiners: tvf keeps the last
  value and answers ``get`` on the key itself (the bridge's history query), and publishes through a
  zenoh-ext advanced publisher with a one-sample cache (the bridge's advanced subscriber history).
* ``rmw_zenoh``: tvf is itself a ROS 2 node on Zenoh (:mod:`server.rmw_zenoh`): rmw_zenoh's keys, type
  hashes, attachments and liveliness tokens.

Topics: ``[/<ns>]/<agent>/<name>``; the plan goes on ``formation_plan`` by default (``/plan`` is nav2's
global plan, which a robot-namespaced bridge would otherwise collide with).
"""
from __future__ import annotations

import threading
from dataclasses import dataclass, replace

from .errors import ConfigError

__all__ = ["MODES", "Ros2Settings", "add_ros2_args", "settings_from_args", "require_rosbags", "Ros2Link"]

MODES = ("bridge", "rmw_zenoh")
INSTALL_HINT = "pip install 'tvf[ros2]'"


def require_rosbags(flag: str = "--ros2") -> None:
    """Raise :class:`ConfigError` naming the install command when the optional ``rosbags`` is missing."""
    try:
        import rosbags.typesys  # noqa: F401
    except ImportError:
        raise ConfigError(f"{flag} needs the optional package 'rosbags', which is not installed: "
                          f"{INSTALL_HINT}") from None


def _name_ok(s: str) -> bool:
    import re

    return bool(re.fullmatch(r"[A-Za-z_][A-Za-z0-9_]*(/[A-Za-z_][A-Za-z0-9_]*)*", s))


@dataclass(frozen=True, kw_only=True)
class Ros2Settings:
    """How tvf speaks ROS 2 (``--ros2 MODE --ros-domain N --ros-namespace NS --ros-distro D``)."""

    mode: str = "bridge"
    """``bridge`` (zenoh-bridge-ros2dds keys, bare CDR) or ``rmw_zenoh`` (tvf is an rmw_zenoh node)."""
    domain: int = 0
    """ROS_DOMAIN_ID of rmw_zenoh keys (0–232); not part of bridge keys (the bridge has its own)."""
    namespace: str = ""
    """ROS namespace before ``<agent>/<topic>`` (no leading slash), e.g. ``team1`` → ``/team1/r1/odom``."""
    distro: str = "jazzy"
    """``jazzy`` (RIHS01 type hashes in rmw_zenoh keys) or ``humble`` (``TypeHashNotSupported``)."""
    plan_topic: str = "formation_plan"
    """Topic name of the planned path under each agent (default avoids nav2's ``plan``)."""
    node: str = "tvf"
    """rmw_zenoh node name of this process (its namespace is the settings' namespace)."""
    epoch: float | None = None
    """[s, Unix] team-clock epoch for message stamps (trackers know it; None = the publication wall time)."""
    scale: float = 1.0
    """Team-clock seconds per wall second (stamps = epoch + t / scale)."""
    stamps: str = "wall"
    """``wall`` (Unix time) or ``clock``: the ROS time of ``/clock`` (``use_sim_time`` peers, e.g. Gazebo),
    extrapolated at wall rate since the last ``/clock`` message; wall time until the first one arrives."""

    def __post_init__(self):
        if self.mode not in MODES:
            raise ConfigError(f"--ros2 must be one of {', '.join(MODES)}, got {self.mode!r}")
        if self.stamps not in ("wall", "clock"):
            raise ConfigError(f"--ros-stamps must be wall or clock, got {self.stamps!r}")
        if self.distro not in ("humble", "jazzy"):
            raise ConfigError(f"--ros-distro must be humble or jazzy, got {self.distro!r}")
        if isinstance(self.domain, bool) or not isinstance(self.domain, int) or not 0 <= self.domain <= 232:
            raise ConfigError(f"--ros-domain must be an integer 0..232, got {self.domain!r}")
        ns = (self.namespace or "").strip("/")
        if ns and not _name_ok(ns):
            raise ConfigError(f"--ros-namespace must be ROS name tokens joined by '/', got {self.namespace!r}")
        object.__setattr__(self, "namespace", ns)
        for what in ("plan_topic", "node"):
            if not _name_ok(getattr(self, what)) or "/" in getattr(self, what):
                raise ConfigError(f"ROS 2 {what} must be one ROS name token, got {getattr(self, what)!r}")

    def with_(self, **kw) -> "Ros2Settings":
        return replace(self, **kw)

    def topic(self, agent: str, name: str) -> str:
        """Fully qualified topic ``/[<ns>/]<agent>/<name>``."""
        return "/" + "/".join(p for p in (self.namespace, agent, name) if p)

    def plan(self, agent: str) -> str:
        return self.topic(agent, self.plan_topic)

    def bridge_key(self, topic: str) -> str:
        return topic.strip("/")

    def wall(self, t_team: float) -> float:
        """[s, Unix] stamp of team time ``t_team`` (needs ``epoch``)."""
        return float(self.epoch) + float(t_team) / self.scale


def add_ros2_args(p) -> None:
    """The ROS 2 flags of ``tvf serve``, ``tvf track`` and ``tvf demo`` (one definition)."""
    p.add_argument("--ros2", nargs="?", const="bridge", default=None, choices=MODES, metavar="MODE",
                   help="speak ROS 2 over Zenoh: bridge (zenoh-bridge-ros2dds keys; the default of a bare "
                        "--ros2) or rmw_zenoh (tvf is a ROS 2 node of rmw_zenoh: its keys, type hashes, "
                        "attachments and liveliness tokens); needs the optional rosbags package")
    p.add_argument("--ros-domain", type=int, default=0, metavar="N", help="ROS_DOMAIN_ID of rmw_zenoh keys (default 0)")
    p.add_argument("--ros-namespace", default="", metavar="NS",
                   help="ROS namespace before <agent>/<topic> (default none)")
    p.add_argument("--ros-distro", choices=("humble", "jazzy"), default="jazzy",
                   help="ROS 2 distribution of the peers: type hashes in rmw_zenoh keys (jazzy, default) or "
                        "TypeHashNotSupported (humble)")
    p.add_argument("--ros-plan-topic", default="formation_plan", metavar="NAME",
                   help="topic of the planned nav_msgs/Path under each agent (default formation_plan)")
    p.add_argument("--ros-stamps", choices=("wall", "clock"), default="wall",
                   help="message stamps: wall clock (default) or the ROS time of /clock (use_sim_time peers)")


def settings_from_args(args, **kw) -> Ros2Settings | None:
    """:class:`Ros2Settings` of parsed flags (None without ``--ros2``); checks that rosbags is installed."""
    mode = getattr(args, "ros2", None)
    if not mode:
        return None
    require_rosbags()
    ns = getattr(args, "ros_namespace", "") or getattr(args, "ros2_namespace", "") or ""
    return Ros2Settings(mode=mode, domain=args.ros_domain, namespace=ns, distro=args.ros_distro,
                        plan_topic=getattr(args, "ros_plan_topic", "formation_plan"),
                        stamps=getattr(args, "ros_stamps", "wall"), **kw)


def ros2_cli_args(s: Ros2Settings | None) -> list[str]:
    """The flags that give a child process the same settings (``tvf demo`` → serve / track)."""
    if s is None:
        return []
    out = ["--ros2", s.mode, "--ros-domain", str(s.domain), "--ros-distro", s.distro, "--ros-plan-topic", s.plan_topic,
           "--ros-stamps", s.stamps]
    if s.namespace:
        out += ["--ros-namespace", s.namespace]
    return out


class _BridgePublisher:
    """Bare CDR on the bridge key; latched topics keep their last value for late joiners."""

    def __init__(self, session, key: str, latched: bool):
        self.key = key
        self._last: bytes | None = None
        self._lock = threading.Lock()
        self._queryable = None
        if latched:
            import zenoh.ext as zx

            # sample-miss detection makes the advanced publisher sequence its samples itself (without it, it
            # needs Zenoh timestamping, which tvf's sessions do not enable)
            self._pub = zx.declare_advanced_publisher(session, key, encoding="application/cdr",
                                                      cache=zx.CacheConfig(max_samples=1), publisher_detection=True,
                                                      sample_miss_detection=zx.MissDetectionConfig(
                                                          sporadic_heartbeat=0.5))
            self._queryable = session.declare_queryable(key, self._on_query, complete=False)
        else:
            self._pub = session.declare_publisher(key, encoding="application/cdr")
        self.published = 0

    def _on_query(self, query):
        with self._lock:
            last = self._last
        try:
            if last is not None:
                query.reply(self.key, last, encoding="application/cdr")
        except Exception:
            pass

    def put(self, cdr: bytes) -> None:
        with self._lock:
            self._last = bytes(cdr)
        self._pub.put(bytes(cdr))
        self.published += 1

    def undeclare(self) -> None:
        for e in (self._queryable, self._pub):
            if e is not None:
                try:
                    e.undeclare()
                except Exception:
                    pass


class _BridgeSubscription:
    def __init__(self, session, key: str, callback):
        self.key = key
        self.received = 0

        def on(sample):
            self.received += 1
            try:
                callback(sample.payload.to_bytes(), None)
            except Exception:
                pass

        self._sub = session.declare_subscriber(key, on)

    def undeclare(self) -> None:
        try:
            self._sub.undeclare()
        except Exception:
            pass


class Ros2Link:
    """Publishers and subscriptions of ROS 2 topics on an open Zenoh session, in either mode.

    ``publisher(topic, msgtype, latched=..., sensor=...)`` returns an object with ``put(cdr)`` and ``key``;
    ``subscribe(topic, msgtype, callback)`` calls ``callback(cdr_bytes, attachment_or_None)``."""

    def __init__(self, session, settings: Ros2Settings):
        self.session, self.settings = session, settings
        self._pubs: dict[str, object] = {}
        self._subs: list = []
        self._lock = threading.Lock()
        self.node = None
        self._clock: tuple[float, float] | None = None  # (ROS time of the last /clock, wall time of its arrival)
        if settings.mode == "rmw_zenoh":
            from .rmw_zenoh import RmwNode

            self.node = RmwNode(session, settings.node, namespace=settings.namespace or "/", domain=settings.domain,
                                distro=settings.distro)
        if settings.stamps == "clock":
            self.subscribe("/clock", "rosgraph_msgs/msg/Clock", self._on_clock, sensor=True)

    def _on_clock(self, data: bytes, _meta) -> None:
        import time

        from .ros2 import typestore

        m = typestore().deserialize_cdr(bytes(data), "rosgraph_msgs/msg/Clock")
        self._clock = (m.clock.sec + m.clock.nanosec * 1e-9, time.time())

    def stamp(self, wall: float) -> float:
        """[s] the message stamp of Unix time ``wall``: itself, or (``stamps: clock``) the ROS time of /clock
        then, extrapolated at wall rate from the last /clock (wall time while none has arrived)."""
        c = self._clock
        if c is None:
            return float(wall)
        return c[0] + (float(wall) - c[1])

    def _qos(self, latched: bool, sensor: bool):
        from .rmw_zenoh import QOS_DEFAULT, QOS_LATCHED, QOS_SENSOR

        return QOS_LATCHED if latched else (QOS_SENSOR if sensor else QOS_DEFAULT)

    def publisher(self, topic: str, msgtype: str, *, latched: bool = False, sensor: bool = False):
        with self._lock:
            p = self._pubs.get(topic)
            if p is None:
                if self.node is not None:
                    p = self.node.publisher(topic, msgtype, self._qos(latched, sensor))
                else:
                    p = _BridgePublisher(self.session, self.settings.bridge_key(topic), latched)
                self._pubs[topic] = p
            return p

    def publish(self, topic: str, msgtype: str, cdr: bytes, **kw) -> str:
        p = self.publisher(topic, msgtype, **kw)
        p.put(cdr)
        return p.key

    def subscribe(self, topic: str, msgtype: str, callback, *, latched: bool = False, sensor: bool = False):
        if self.node is not None:
            sub = self.node.subscription(topic, msgtype, callback, self._qos(latched, sensor))
        else:
            sub = _BridgeSubscription(self.session, self.settings.bridge_key(topic), callback)
        with self._lock:
            self._subs.append(sub)
        return sub

    def close(self) -> None:
        with self._lock:
            ents = list(self._pubs.values()) + self._subs
            self._pubs.clear()
            self._subs.clear()
        for e in ents:
            e.undeclare()
        if self.node is not None:
            self.node.close()
