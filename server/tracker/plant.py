"""Where a tracker's robot state comes from and where its commands go (the pluggable state source).

:class:`StateSource` is the interface a tracker drives once per control step::

    kind: "ground" | "quad"
    state() -> RobotSample | None      # the robot's current state (None until known)
    apply(command, dt) -> None         # hold ``command`` for ``dt`` seconds of team time

* :class:`SimulatedUnicycle` (default for burger / waffle): the 2WMR plant of :mod:`controllers.models` —
  commands ``(v, ω)`` saturated by the plant (:func:`~controllers.models.saturate_unicycle`; NaN raises),
  exact arc integration (:func:`maps.kinematics.arc_scalar`, the scalar form of :func:`~controllers.models.unicycle_step`).
* :class:`SimulatedQuadrotor` (crazyflie): both horizontal axes of the linear Crazyflie model integrated
  exactly (ZOH, :meth:`~controllers.models.QuadrotorModel.discretise`); command = attitude command
  ``(u_x, u_y)``; the height is held at the commanded z (altitude is decoupled, Assumption 3.4).
* :class:`ZenohOdometrySource` (``--state-source zenoh``, ground robots): the state is the latest odometry
  on a key — ``nav_msgs/Odometry`` in ROS 2 CDR (bridge style, default ``<agent>/odom``) or a
  ``tvf.robot_state/1`` JSON — and commands go out as ``geometry_msgs/Twist`` CDR on ``<agent>/cmd_vel``.
  A real robot (or a ROS 2 simulator behind zenoh-bridge-ros2dds) plugs in here.
* :class:`Ros2OdometrySource` (``--state-source ros2``, ground robots): a ROS 2 robot through
  :class:`server.ros2_link.Ros2Link` (``--ros2 bridge|rmw_zenoh``): ``nav_msgs/Odometry`` on ``<agent>/odom``
  in the robot's own ``odom`` frame (a real TurtleBot3 starts at (0, 0) wherever it was switched on), placed
  in the map by an :class:`~server.ros2.OdomFrame` (the agent's scenario start, ``--odom-origin``, or a
  ``geometry_msgs/PoseWithCovarianceStamped`` on ``<agent>/initialpose``); frame ids are checked (``map``
  is taken as is, ``odom`` / ``<agent>/odom`` transformed, anything else warned about and dropped);
  commands as ``geometry_msgs/Twist`` on ``<agent>/cmd_vel``.
* :class:`Ros2PoseSource` (``--state-source mocap``, ground robots): motion capture — a
  ``geometry_msgs/PoseStamped`` on ``<agent>/pose`` in the map (``map`` / ``world``) frame, as OptiTrack / VRPN
  bridges publish it; velocities estimated by a filtered finite difference; ``Twist`` commands as above.
* :class:`Ros2QuadSource` (``--state-source mocap``, quadrotors): a Crazyflie under Crazyswarm2 — its pose
  (motion capture or the Crazyflie's own estimate, ``<agent>/pose``) in, hover setpoints out on
  ``<agent>/cmd_hover`` (``crazyflie_interfaces/msg/Hover``): the attitude command of the linear model
  becomes the velocity it would reach within the onboard velocity loop's time constant.
* :class:`Ros2ScanSource` (``--scan-source ros2``): the robot's own ``sensor_msgs/LaserScan`` on
  ``<agent>/scan`` resampled onto the tracker's LiDAR beams (:func:`server.ros2.laserscan_to_beams`, REP 117)
  for the APF, instead of the scan simulated from the map.
"""
from __future__ import annotations

import abc
import logging
import math
import threading
import time
from dataclasses import dataclass

import numpy as np

from maps.kinematics import arc_scalar

__all__ = ["RobotSample", "StateSource", "SimulatedUnicycle", "SimulatedQuadrotor", "ZenohOdometrySource",
           "Ros2OdometrySource", "Ros2PoseSource", "Ros2QuadSource", "Ros2ScanSource", "twist_cdr", "twist_from_cdr"]

log = logging.getLogger("tvf.tracker.plant")


@dataclass(frozen=True, slots=True)
class RobotSample:
    """A robot state in the world frame."""

    x: float
    y: float
    yaw: float
    v: float = 0.0
    """[m/s] forward speed (ground robots)."""
    w: float = 0.0
    """[rad/s] turn rate."""
    vx: float = 0.0
    vy: float = 0.0
    z: float = 0.0
    stamp: float = 0.0
    """[s, Unix] when the sample was taken (external sources)."""


class StateSource(abc.ABC):
    """Base of the state sources (see the module docstring)."""

    kind = "ground"

    @abc.abstractmethod
    def state(self) -> RobotSample | None:
        """The latest sample of the robot's state (None while none has arrived)."""

    @abc.abstractmethod
    def apply(self, command, dt: float) -> None:
        """Apply ``command`` for ``dt`` seconds (a simulated plant integrates; a real robot is sent it)."""

    def close(self) -> None:
        pass


class SimulatedUnicycle(StateSource):
    """Built-in 2WMR plant: saturation in the plant, exact arcs.

    The same model as :func:`controllers.models.saturate_unicycle` + :func:`~controllers.models.unicycle_step`
    (tested equal), evaluated on Python floats for one robot (~3 µs instead of ~25 µs per step); a NaN or
    infinite command raises :class:`~controllers.errors.InvalidCommandError` through ``saturate_unicycle``.
    """

    kind = "ground"

    def __init__(self, start, *, v_max: float, omega_max: float, agent: str = "robot"):
        x, y, th = (float(c) for c in np.asarray(start, dtype=float).reshape(3))
        self.x, self.y, self.th = x, y, th
        self.v_max = float(v_max)
        self.w_max = float(omega_max)
        self.v = 0.0
        self.w = 0.0
        self._ids = (agent,)

    @property
    def pose(self) -> np.ndarray:
        return np.array([[self.x, self.y, self.th]])

    def state(self) -> RobotSample:
        c, s = math.cos(self.th), math.sin(self.th)
        return RobotSample(x=self.x, y=self.y, yaw=self.th, v=self.v, w=self.w, vx=self.v * c, vy=self.v * s)

    def apply(self, command, dt: float) -> None:
        v, w = float(command[0]), float(command[1])
        if not (math.isfinite(v) and math.isfinite(w)):
            from controllers.models import saturate_unicycle

            saturate_unicycle(np.array([v]), np.array([w]), np.array([self.v_max]), np.array([self.w_max]), self._ids)
        v = min(max(v, -self.v_max), self.v_max)
        w = min(max(w, -self.w_max), self.w_max)
        self.x, self.y, self.th = arc_scalar(self.x, self.y, self.th, v, w, dt)
        self.v, self.w = v, w


def _quad_command(command, model) -> np.ndarray:
    """The quadrotor's (2,) command, checked finite (InvalidCommandError) and saturated at ``model.u_max``."""
    u = np.asarray(command, dtype=float).reshape(2)
    if not np.all(np.isfinite(u)):
        from controllers.errors import InvalidCommandError

        raise InvalidCommandError(f"non-finite quadrotor command {u.tolist()}; check the state and parameters")
    if model.u_max < math.inf:
        u = np.clip(u, -model.u_max, model.u_max)
    return u


class SimulatedQuadrotor(StateSource):
    """Built-in Crazyflie horizontal plant (both axes), height held at its command."""

    kind = "quad"

    def __init__(self, start, *, z: float = 1.0, model=None, dt: float = 0.02):
        from controllers.models import QuadrotorModel

        self.model = model or QuadrotorModel()
        self.X = np.zeros((3, 2))  # rows p, v, θ; columns x, y
        self.X[0] = np.asarray(start, dtype=float)[:2]
        self.z = float(z)
        self._dt = None
        self._disc(dt)
        self.u = np.zeros(2)

    def _disc(self, dt):
        if self._dt != dt:
            Phi, Gu, _ = self.model.discretise(dt)
            self._Phi, self._Gu, self._dt = Phi, Gu.reshape(3, 1), dt

    def state(self) -> RobotSample:
        (px, py), (vx, vy) = self.X[0], self.X[1]
        return RobotSample(x=float(px), y=float(py), yaw=0.0, vx=float(vx), vy=float(vy), z=self.z,
                           v=math.hypot(vx, vy))

    @property
    def attitude(self) -> np.ndarray:
        """[rad] (pitch, roll) = θ of the x and y axes."""
        return self.X[2].copy()

    def apply(self, command, dt: float) -> None:
        u = _quad_command(command, self.model)
        self._disc(float(dt))
        self.X = self._Phi @ self.X + self._Gu * u[None, :]
        self.u = u


def twist_cdr(v: float, w: float) -> bytes:
    """``geometry_msgs/Twist`` (linear.x = v, angular.z = ω) in ROS 2 CDR."""
    from server.ros2 import typestore

    ty = typestore().types
    T, V3 = ty["geometry_msgs/msg/Twist"], ty["geometry_msgs/msg/Vector3"]
    msg = T(linear=V3(x=float(v), y=0.0, z=0.0), angular=V3(x=0.0, y=0.0, z=float(w)))
    return bytes(typestore().serialize_cdr(msg, "geometry_msgs/msg/Twist"))


def twist_from_cdr(data: bytes) -> tuple[float, float]:
    from server.ros2 import typestore

    m = typestore().deserialize_cdr(bytes(data), "geometry_msgs/msg/Twist")
    return float(m.linear.x), float(m.angular.z)


class _TwistCommanded(StateSource):
    """An external robot: the latest received sample is its state; commands go out as geometry_msgs/Twist CDR
    on ``self._cmd``."""

    def state(self) -> RobotSample | None:
        with self._lock:
            return self._last

    def apply(self, command, dt: float) -> None:
        v, w = command
        if not (math.isfinite(v) and math.isfinite(w)):
            from controllers.errors import InvalidCommandError

            raise InvalidCommandError(f"non-finite command v={v}, ω={w}")
        self._cmd.put(twist_cdr(v, w))


class ZenohOdometrySource(_TwistCommanded):
    """External ground robot on Zenoh: odometry in, ``cmd_vel`` out (module docstring)."""

    kind = "ground"

    def __init__(self, session, odom_key: str, cmd_key: str):
        from server.client import _callback

        self.session = session
        self.odom_key, self.cmd_key = odom_key, cmd_key
        self._lock = threading.Lock()
        self._last: RobotSample | None = None
        self.received = 0
        self._frames_warned: set[str] = set()
        self._sub = session.declare_subscriber(odom_key, _callback(self._on))
        self._cmd = session.declare_publisher(cmd_key, encoding="application/cdr")

    def _on(self, sample):
        data = sample.payload.to_bytes()
        try:
            if data[:1] == b"{":
                from server.schema import RobotState

                st = RobotState.from_json(data)
            else:
                from server.ros2 import odometry_decode

                frame, _child, st = odometry_decode(data)
                if frame.strip("/") != "map" and frame not in self._frames_warned:  # taken as map, not silently
                    self._frames_warned.add(frame)
                    log.warning("odometry on %s is in frame %r but --state-source zenoh takes it as the map frame; "
                                "for a robot's own odom frame use --state-source ros2 (placed by --odom-origin / "
                                "the start pose)", self.odom_key, frame)
        except Exception:
            return
        c, s = math.cos(st.yaw), math.sin(st.yaw)
        smp = RobotSample(x=st.x, y=st.y, yaw=st.yaw, v=c * st.vx + s * st.vy, w=st.yaw_rate, vx=st.vx, vy=st.vy,
                          z=st.z, stamp=time.time())
        with self._lock:
            self._last = smp
            self.received += 1

    def close(self) -> None:
        for e in (self._sub, self._cmd):
            try:
                e.undeclare()
            except Exception:
                pass


class Ros2OdometrySource(_TwistCommanded):
    """A ROS 2 ground robot: odometry in its ``odom`` frame → map frame, ``cmd_vel`` out (module docstring)."""

    kind = "ground"

    def __init__(self, link, agent: str, origin=None, *, map_frame: str = "map", initialpose: bool = True):
        from server.ros2 import ODOMETRY, POSE_COV, TWIST, OdomFrame

        self.link, self.agent = link, agent
        st = link.settings
        self.origin = origin if origin is not None else OdomFrame()
        self.map_frame = map_frame
        ns = st.namespace
        self._odom_frames = {"odom", f"{agent}/odom"} | ({f"{ns}/{agent}/odom", f"{ns}/odom"} if ns else set())
        self._lock = threading.Lock()
        self._last: RobotSample | None = None
        self._last_odom: tuple[float, float, float] | None = None
        self.received = 0
        self.rejected: dict[str, int] = {}
        self.odom_topic, self.cmd_topic = st.topic(agent, "odom"), st.topic(agent, "cmd_vel")
        self._cmd = link.publisher(self.cmd_topic, TWIST)
        self._subs = [link.subscribe(self.odom_topic, ODOMETRY, self._on_odom)]
        if initialpose:
            self._subs.append(link.subscribe(st.topic(agent, "initialpose"), POSE_COV, self._on_initialpose))

    def _frame_kind(self, frame: str) -> str | None:
        f = frame.strip("/")
        if f == self.map_frame:
            return "map"
        if f in self._odom_frames:
            return "odom"
        return None

    def _reject(self, frame: str, what: str) -> None:
        n = self.rejected.get(frame, 0)
        self.rejected[frame] = n + 1
        if n == 0:
            log.warning("%s: %s in frame %r ignored: expected %r or one of %s (set the robot's frame ids or "
                        "--ros-namespace)", self.agent, what, frame, self.map_frame, sorted(self._odom_frames))

    def _on_odom(self, data: bytes, _meta) -> None:
        from server.ros2 import odometry_decode

        frame, _child, st = odometry_decode(data)
        kind = self._frame_kind(frame)
        if kind is None:
            self._reject(frame, "odometry")
            return
        if kind == "odom":
            x, y, yaw, vx, vy = self.origin.to_map(st.x, st.y, st.yaw, st.vx, st.vy)
        else:
            x, y, yaw, vx, vy = st.x, st.y, st.yaw, st.vx, st.vy
        c, s = math.cos(yaw), math.sin(yaw)
        smp = RobotSample(x=x, y=y, yaw=yaw, v=c * vx + s * vy, w=st.yaw_rate, vx=vx, vy=vy, z=st.z,
                          stamp=time.time())
        with self._lock:
            self._last = smp
            if kind == "odom":
                self._last_odom = (st.x, st.y, st.yaw)
            self.received += 1

    def _on_initialpose(self, data: bytes, _meta) -> None:
        """RViz' "2D Pose Estimate": the robot is at this map pose now → re-place the odom frame."""
        from server.ros2 import OdomFrame, pose_cdr_to_xyyaw

        frame, x, y, yaw = pose_cdr_to_xyyaw(data)
        if frame.strip("/") != self.map_frame:
            self._reject(frame, "initialpose")
            return
        with self._lock:
            xo, yo, yo_yaw = self._last_odom or (0.0, 0.0, 0.0)
        th = yaw - yo_yaw
        c, s = math.cos(th), math.sin(th)
        self.origin = OdomFrame(x - (c * xo - s * yo), y - (s * xo + c * yo), th)
        log.info("%s: initialpose (%.3f, %.3f, %.3f) → odom frame %r", self.agent, x, y, yaw, self.origin)

    def close(self) -> None:
        for e in self._subs:
            e.undeclare()
        self._subs.clear()


class Ros2ScanSource:
    """The robot's own LaserScan for the APF (module docstring); ``beams(lidar)`` → (1, n_beams), inf = no return."""

    def __init__(self, link, agent: str):
        from server.ros2 import LASERSCAN

        self.topic = link.settings.topic(agent, "scan")
        self._lock = threading.Lock()
        self._scan: dict | None = None
        self.received = 0
        self.stamp = None
        self._sub = link.subscribe(self.topic, LASERSCAN, self._on, sensor=True)

    def _on(self, data: bytes, _meta) -> None:
        from server.ros2 import laserscan_from_cdr

        sc = laserscan_from_cdr(data)
        with self._lock:
            self._scan = sc
            self.received += 1
            self.stamp = time.time()

    def beams(self, lidar) -> np.ndarray:
        from server.ros2 import laserscan_to_beams

        with self._lock:
            sc = self._scan
        if sc is None:
            return np.full((1, lidar.n_beams), np.inf)
        return laserscan_to_beams(sc, lidar.n_beams, lidar.angle_increment).reshape(1, -1)

    def close(self) -> None:
        self._sub.undeclare()


class Ros2PoseSource(Ros2OdometrySource):
    """Motion capture: a robot without odometry tracked by OptiTrack / Vicon / VRPN bridges, which publish a
    ``geometry_msgs/PoseStamped`` per rigid body (``--state-source mocap``, topic ``<agent>/pose``, frame
    ``map`` or ``world`` — the mocap frame is the map).  Velocities and the turn rate are estimated by
    filtering: finite differences over the header stamps (arrival wall time when a stamp is 0), smoothed by
    a first-order low-pass of time constant ``tau`` [s] (0.1: the lag of a 100 Hz mocap stays ~1 control
    step, the noise of mm-level poses is divided by ~10).  Commands as :class:`Ros2OdometrySource`
    (``Twist`` on ``<agent>/cmd_vel``)."""

    def __init__(self, link, agent: str, *, tau: float = 0.1, map_frames=("map", "world")):
        from server.ros2 import POSE, TWIST

        self.link, self.agent = link, agent
        st = link.settings
        self.tau = float(tau)
        self.map_frames = tuple(map_frames)
        self.map_frame = self.map_frames[0]
        self._odom_frames = set()
        self._lock = threading.Lock()
        self._last: RobotSample | None = None
        self._prev = None  # (t, x, y, yaw, vx, vy, w)
        self.received = 0
        self.rejected: dict[str, int] = {}
        self.pose_topic, self.cmd_topic = st.topic(agent, "pose"), st.topic(agent, "cmd_vel")
        self._cmd = link.publisher(self.cmd_topic, TWIST)
        self._subs = [link.subscribe(self.pose_topic, POSE, self._on_pose, sensor=True)]

    def _on_pose(self, data: bytes, _meta) -> None:
        from server.ros2 import POSE, pose_cdr_to_xyyaw, typestore

        frame, x, y, yaw = pose_cdr_to_xyyaw(data, POSE)
        if frame.strip("/") not in self.map_frames:
            self._reject(frame, "pose")
            return
        m = typestore().deserialize_cdr(bytes(data), POSE)
        t = m.header.stamp.sec + m.header.stamp.nanosec * 1e-9
        now = time.time()
        if t <= 0:
            t = now
        with self._lock:
            p = self._prev
            vx = vy = w = 0.0
            if p is not None:
                dt = t - p[0]
                if dt <= 0:  # a repeated or out-of-order stamp: keep the last estimate
                    return
                k = 1.0 - math.exp(-dt / self.tau)
                vx = p[4] + k * ((x - p[1]) / dt - p[4])
                vy = p[5] + k * ((y - p[2]) / dt - p[5])
                w = p[6] + k * (math.remainder(yaw - p[3], 2 * math.pi) / dt - p[6])
            self._prev = (t, x, y, yaw, vx, vy, w)
            self._quat = (m.pose.orientation.x, m.pose.orientation.y, m.pose.orientation.z, m.pose.orientation.w)
            c, s = math.cos(yaw), math.sin(yaw)
            self._last = RobotSample(x=x, y=y, yaw=yaw, v=c * vx + s * vy, w=w, vx=vx, vy=vy,
                                     z=float(m.pose.position.z), stamp=now)
            self.received += 1


class Ros2QuadSource(Ros2PoseSource):
    """A Crazyflie under Crazyswarm2 (module docstring).

    The tracker's quadrotor law gives the attitude command ``u`` of the linear model (θ̇ = c_A θ + c_B u,
    v̇ = g θ); the Crazyflie's firmware takes velocity setpoints.  ``apply`` sends the velocity the model
    reaches from the current one within ``tau_v`` under the steady attitude of ``u``:
    ``v_cmd = v + g · (−c_B / c_A) · u · tau_v`` (world frame, rotated into the body frame for ``Hover``),
    the yaw held at 0 by ``yaw_rate = −k_yaw · yaw`` (the linear model's x / y axes are the world's), and
    the height ``z`` the tracker commands.  ``attitude`` is the measured tilt of the pose, as the law
    expects (:func:`server.ros2.tilt_of_quaternion`).  ``tau_v`` 0.4 s and ``k_yaw`` 1/s are starting
    values for a real Crazyflie, not measured here."""

    kind = "quad"

    def __init__(self, link, agent: str, *, z: float = 1.0, model=None, tau_v: float = 0.4, k_yaw: float = 1.0,
                 tau: float = 0.1):
        from controllers.models import QuadrotorModel

        self._quat = None  # before the subscription: its first pose may arrive at once
        self.model = model or QuadrotorModel()
        self.z = float(z)
        self.tau_v, self.k_yaw = float(tau_v), float(k_yaw)
        super().__init__(link, agent, tau=tau)
        self.hover_topic = link.settings.topic(agent, "cmd_hover")
        self._hover = link.publisher(self.hover_topic, "crazyflie_interfaces/msg/Hover")

    @property
    def attitude(self) -> np.ndarray:
        from server.ros2 import tilt_of_quaternion

        q = self._quat
        return np.zeros(2) if q is None else np.array(tilt_of_quaternion(*q))

    def apply(self, command, dt: float) -> None:
        from server.ros2 import hover_cdr

        u = _quad_command(command, self.model)
        smp = self.state()
        if smp is None:
            return
        gain = self.model.g * (-self.model.c_B / self.model.c_A) * self.tau_v
        vx, vy = smp.vx + gain * u[0], smp.vy + gain * u[1]
        c, s = math.cos(smp.yaw), math.sin(smp.yaw)
        self._hover.put(hover_cdr(c * vx + s * vy, -s * vx + c * vy, -self.k_yaw * smp.yaw, self.z, stamp=time.time()))
