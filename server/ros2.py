"""Optional ROS 2 adapter: trajectories as ``nav_msgs/Path`` and states as ``nav_msgs/Odometry`` in ROS 2 CDR.

Serialisation uses the ``rosbags`` package's typestore (ROS 2 Humble
definitions — byte-identical to Jazzy's for every message used here), so no
ROS installation is needed.  Where the bytes go is :mod:`server.ros2_link`
(``--ros2 bridge``: zenoh-bridge-ros2dds keys ``[<ns>/]<agent>/<topic>``;
``--ros2 rmw_zenoh``: rmw_zenoh's keys, :mod:`server.rmw_zenoh`).  The plan
topic is ``<agent>/formation_plan`` by default (nav2 owns ``plan``).

Conventions
-----------
* ``Path``: ``header.frame_id = "map"``; stamps are Unix times: with the
  team clock's ``epoch`` (and ``scale``) the start is ``epoch + t0 / scale``,
  without it the publication wall time ``traj.stamp`` (a plan without ``t0``
  starts on receipt) — never 1970; one ``PoseStamped`` per support state,
  stamped ``start + t_k / scale``, orientation the heading of the planned
  velocity (the previous heading while the speed is below 1 mm/s).
* ``Odometry``: ``header.frame_id = "map"``, ``child_frame_id =
  "<agent>/base_link"``, stamp = the state's wall time ``stamp`` [s, Unix],
  pose in the world frame, twist in the body frame as ROS requires (world
  velocities rotated by −yaw), covariances 0.
* ``LaserScan``: REP 117 — +inf no return within ``range_max``, −inf a
  detection closer than ``range_min``, NaN an erroneous reading;
  :func:`laserscan_to_beams` resamples any scan onto a tracker's LiDAR beams.
* CDR is little-endian with the 4-byte encapsulation header (what rclcpp
  sends).
"""
from __future__ import annotations

import math
from functools import lru_cache

import numpy as np

from .keyexpr import Keys
from .schema import AgentTrajectory, RobotState

__all__ = ["PATH", "ODOMETRY", "TWIST", "LASERSCAN", "POSE_COV", "POSE", "typestore", "yaw_to_quaternion",
           "quaternion_to_yaw", "path_start", "trajectory_to_path", "trajectory_to_path_cdr", "path_cdr_to_arrays",
           "state_to_odometry", "state_to_odometry_cdr", "odometry_cdr_to_state", "odometry_decode", "odometry_frames",
           "OdomFrame",
           "pose_cdr_to_xyyaw", "pose_cdr", "laserscan_cdr", "laserscan_from_cdr", "laserscan_to_beams",
           "HOVER", "register_crazyflie_types", "hover_cdr", "hover_from_cdr", "tilt_of_quaternion",
           "Ros2Publisher", "service_publisher", "tracker_publisher"]

PATH = "nav_msgs/msg/Path"
ODOMETRY = "nav_msgs/msg/Odometry"
TWIST = "geometry_msgs/msg/Twist"
LASERSCAN = "sensor_msgs/msg/LaserScan"
POSE_COV = "geometry_msgs/msg/PoseWithCovarianceStamped"
POSE = "geometry_msgs/msg/PoseStamped"
FRAME = "map"


@lru_cache(maxsize=1)
def typestore():
    from rosbags.typesys import Stores, get_typestore

    return get_typestore(Stores.ROS2_HUMBLE)


def yaw_to_quaternion(yaw: float) -> tuple[float, float, float, float]:
    """(x, y, z, w) of a rotation by ``yaw`` about z."""
    return 0.0, 0.0, math.sin(yaw / 2.0), math.cos(yaw / 2.0)


def quaternion_to_yaw(x: float, y: float, z: float, w: float) -> float:
    return math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))


def _time(t: float):
    T = typestore().types["builtin_interfaces/msg/Time"]
    if not math.isfinite(t) or t < 0:
        t = 0.0
    sec = int(math.floor(t))
    nsec = int(round((t - sec) * 1e9))
    if nsec >= 1_000_000_000:
        sec, nsec = sec + 1, nsec - 1_000_000_000
    return T(sec=sec, nanosec=nsec)


def _secs(stamp) -> float:
    return stamp.sec + stamp.nanosec * 1e-9


def _header(t: float, frame_id: str):
    H = typestore().types["std_msgs/msg/Header"]
    return H(stamp=_time(t), frame_id=frame_id)


def _pose(x, y, z, yaw):
    ty = typestore().types
    P, Pt, Q = ty["geometry_msgs/msg/Pose"], ty["geometry_msgs/msg/Point"], ty["geometry_msgs/msg/Quaternion"]
    qx, qy, qz, qw = yaw_to_quaternion(yaw)
    return P(position=Pt(x=float(x), y=float(y), z=float(z)), orientation=Q(x=qx, y=qy, z=qz, w=qw))


def _headings(vx: np.ndarray, vy: np.ndarray) -> np.ndarray:
    yaw = np.arctan2(vy, vx)
    slow = np.hypot(vx, vy) < 1e-3
    out = yaw.copy()
    last = 0.0
    first_fast = np.flatnonzero(~slow)
    if len(first_fast):
        last = float(yaw[first_fast[0]])
    for k in range(len(out)):  # hold the previous heading while (almost) standing
        if slow[k]:
            out[k] = last
        else:
            last = float(out[k])
    return out


def path_start(traj: AgentTrajectory, *, epoch: float | None = None, scale: float = 1.0) -> float:
    """[s, Unix] stamp of the trajectory's t = 0 (module docstring: never 1970)."""
    if epoch is not None and traj.t0 is not None:
        return float(epoch) + float(traj.t0) / scale
    if traj.stamp is not None and math.isfinite(traj.stamp) and traj.stamp > 0:
        return float(traj.stamp)
    import time

    return time.time()


def trajectory_to_path(traj: AgentTrajectory, *, frame_id: str = FRAME, epoch: float | None = None,
                       scale: float = 1.0, start: float | None = None):
    """A ``nav_msgs/Path`` message object of one agent's trajectory (stamps: ``start``, else :func:`path_start`)."""
    ty = typestore().types
    PS, Path = ty["geometry_msgs/msg/PoseStamped"], ty[PATH]
    t0 = path_start(traj, epoch=epoch, scale=scale) if start is None else float(start)
    t = np.asarray(traj.t)
    z = np.asarray(traj.z) if traj.z is not None else np.zeros_like(t)
    yaw = _headings(np.asarray(traj.vx), np.asarray(traj.vy))
    poses = [PS(header=_header(t0 + float(t[k]) / scale, frame_id), pose=_pose(traj.x[k], traj.y[k], z[k], yaw[k]))
             for k in range(len(t))]
    return Path(header=_header(t0, frame_id), poses=poses)


def trajectory_to_path_cdr(traj: AgentTrajectory, *, frame_id: str = FRAME, epoch: float | None = None,
                           scale: float = 1.0, start: float | None = None) -> bytes:
    """``nav_msgs/Path`` in ROS 2 CDR (little-endian)."""
    return bytes(typestore().serialize_cdr(trajectory_to_path(traj, frame_id=frame_id, epoch=epoch, scale=scale,
                                                              start=start), PATH))


def path_cdr_to_arrays(data: bytes) -> dict:
    """Decode a Path: ``{"frame_id", "t" (N,), "xyz" (N, 3), "yaw" (N,)}`` (times as stamped)."""
    m = typestore().deserialize_cdr(bytes(data), PATH)
    t = np.array([_secs(p.header.stamp) for p in m.poses])
    xyz = np.array([[p.pose.position.x, p.pose.position.y, p.pose.position.z] for p in m.poses]).reshape(-1, 3)
    yaw = np.array([quaternion_to_yaw(p.pose.orientation.x, p.pose.orientation.y, p.pose.orientation.z,
                                      p.pose.orientation.w) for p in m.poses])
    return {"frame_id": m.header.frame_id, "t": t, "xyz": xyz, "yaw": yaw}


def state_to_odometry(state: RobotState, *, frame_id: str = FRAME, child_frame_id: str | None = None,
                      stamp: float | None = None):
    """A ``nav_msgs/Odometry`` message object (twist in the body frame; stamp [s, Unix] = ``stamp``, default the
    state's wall time ``state.stamp``)."""
    ty = typestore().types
    O, PWC, TWC = ty[ODOMETRY], ty["geometry_msgs/msg/PoseWithCovariance"], ty["geometry_msgs/msg/TwistWithCovariance"]
    Tw, V3 = ty["geometry_msgs/msg/Twist"], ty["geometry_msgs/msg/Vector3"]
    c, s = math.cos(state.yaw), math.sin(state.yaw)
    vbx, vby = c * state.vx + s * state.vy, -s * state.vx + c * state.vy
    zero = np.zeros(36, dtype=np.float64)
    return O(header=_header(state.stamp if stamp is None else stamp, frame_id), child_frame_id=child_frame_id or f"{state.agent}/base_link",
             pose=PWC(pose=_pose(state.x, state.y, state.z, state.yaw), covariance=zero),
             twist=TWC(twist=Tw(linear=V3(x=vbx, y=vby, z=float(state.vz)), angular=V3(x=0.0, y=0.0, z=float(state.yaw_rate))),
                       covariance=zero.copy()))


def state_to_odometry_cdr(state: RobotState, *, frame_id: str = FRAME, child_frame_id: str | None = None,
                          stamp: float | None = None) -> bytes:
    return bytes(typestore().serialize_cdr(state_to_odometry(state, frame_id=frame_id, child_frame_id=child_frame_id,
                                                             stamp=stamp), ODOMETRY))


def odometry_decode(data: bytes, *, team: str | None = None, stamp: float = 0.0) -> tuple[str, str, RobotState]:
    """``(header.frame_id, child_frame_id, state)`` of an Odometry in CDR (one decode)."""
    m = typestore().deserialize_cdr(bytes(data), ODOMETRY)
    return m.header.frame_id, m.child_frame_id, _odometry_state(m, team, stamp)


def odometry_cdr_to_state(data: bytes, *, team: str | None = None, stamp: float = 0.0) -> RobotState:
    """Decode an Odometry back into a :class:`RobotState` (agent from ``child_frame_id``'s namespace; ``t`` = the
    header stamp; frames are not checked here — :func:`odometry_frames`)."""
    return _odometry_state(typestore().deserialize_cdr(bytes(data), ODOMETRY), team, stamp)


def _odometry_state(m, team, stamp) -> RobotState:
    q = m.pose.pose.orientation
    yaw = quaternion_to_yaw(q.x, q.y, q.z, q.w)
    c, s = math.cos(yaw), math.sin(yaw)
    lin = m.twist.twist.linear
    agent = m.child_frame_id.split("/", 1)[0]
    p = m.pose.pose.position
    return RobotState(agent=agent, team=team, t=_secs(m.header.stamp), stamp=stamp, x=p.x, y=p.y, z=p.z, yaw=yaw,
                      vx=c * lin.x - s * lin.y, vy=s * lin.x + c * lin.y, vz=lin.z, yaw_rate=m.twist.twist.angular.z)


def odometry_frames(data: bytes) -> tuple[str, str]:
    """``(header.frame_id, child_frame_id)`` of an Odometry in CDR."""
    m = typestore().deserialize_cdr(bytes(data), ODOMETRY)
    return m.header.frame_id, m.child_frame_id


# ---------------------------------------------------------------------------------------------- odometry frames
class OdomFrame:
    """The robot's ``odom`` frame placed in the map: ``map ← odom`` is a rotation by ``yaw`` then ``(x, y)``.

    A real robot's odometry starts at (0, 0, 0) in ``odom`` wherever it was switched on; with the robot's
    start pose in the map (the scenario's start, ``--odom-origin``, or ``initialpose``) as this transform the
    tracker controls in the map frame.  Velocities rotate with the pose."""

    def __init__(self, x: float = 0.0, y: float = 0.0, yaw: float = 0.0):
        self.x, self.y, self.yaw = float(x), float(y), float(yaw)
        self._c, self._s = math.cos(self.yaw), math.sin(self.yaw)

    def to_map(self, x, y, yaw, vx=0.0, vy=0.0) -> tuple[float, float, float, float, float]:
        c, s = self._c, self._s
        return (self.x + c * x - s * y, self.y + s * x + c * y, math.remainder(yaw + self.yaw, 2 * math.pi),
                c * vx - s * vy, s * vx + c * vy)

    def to_odom(self, x, y, yaw) -> tuple[float, float, float]:
        c, s = self._c, self._s
        dx, dy = x - self.x, y - self.y
        return c * dx + s * dy, -s * dx + c * dy, math.remainder(yaw - self.yaw, 2 * math.pi)

    def __repr__(self):
        return f"OdomFrame({self.x:g}, {self.y:g}, {self.yaw:g})"


def pose_cdr_to_xyyaw(data: bytes, msgtype: str = POSE_COV) -> tuple[str, float, float, float]:
    """``(frame_id, x, y, yaw)`` of a ``PoseWithCovarianceStamped`` (``initialpose``) or ``PoseStamped``."""
    m = typestore().deserialize_cdr(bytes(data), msgtype)
    pose = m.pose.pose if msgtype == POSE_COV else m.pose
    q = pose.orientation
    return m.header.frame_id, pose.position.x, pose.position.y, quaternion_to_yaw(q.x, q.y, q.z, q.w)


def pose_cdr(frame_id: str, x: float, y: float, yaw: float, *, stamp: float = 0.0, msgtype: str = POSE_COV) -> bytes:
    ty = typestore().types
    if msgtype == POSE_COV:
        msg = ty[POSE_COV](header=_header(stamp, frame_id), pose=ty["geometry_msgs/msg/PoseWithCovariance"](
            pose=_pose(x, y, 0.0, yaw), covariance=np.zeros(36)))
    else:
        msg = ty[msgtype](header=_header(stamp, frame_id), pose=_pose(x, y, 0.0, yaw))
    return bytes(typestore().serialize_cdr(msg, msgtype))


# ---------------------------------------------------------------------------------------------- LaserScan
def laserscan_cdr(ranges, *, angle_min: float, angle_increment: float, range_min: float, range_max: float,
                  stamp: float, frame_id: str, scan_time: float = 0.0) -> bytes:
    """``sensor_msgs/LaserScan`` in CDR (``ranges`` as float32; pass inf for no return, REP 117)."""
    ty = typestore().types
    r = np.asarray(ranges, dtype=np.float32).reshape(-1)
    n = len(r)
    msg = ty[LASERSCAN](header=_header(stamp, frame_id), angle_min=float(angle_min),
                        angle_max=float(angle_min + (n - 1) * angle_increment), angle_increment=float(angle_increment),
                        time_increment=0.0, scan_time=float(scan_time), range_min=float(range_min),
                        range_max=float(range_max), ranges=r, intensities=np.zeros(0, dtype=np.float32))
    return bytes(typestore().serialize_cdr(msg, LASERSCAN))


def laserscan_from_cdr(data: bytes) -> dict:
    """``{"frame_id", "stamp", "angle_min", "angle_increment", "range_min", "range_max", "ranges" (float64)}``."""
    m = typestore().deserialize_cdr(bytes(data), LASERSCAN)
    return {"frame_id": m.header.frame_id, "stamp": _secs(m.header.stamp), "angle_min": float(m.angle_min),
            "angle_increment": float(m.angle_increment), "range_min": float(m.range_min),
            "range_max": float(m.range_max), "ranges": np.asarray(m.ranges, dtype=np.float64)}


def laserscan_to_beams(scan: dict, n_beams: int, angle_increment: float) -> np.ndarray:
    """Resample a LaserScan onto ``n_beams`` beams at ``k · angle_increment`` from the robot's heading (the
    tracker's :class:`~maps.raycast.LidarSpec` layout; inf = no return), the nearest return per beam.

    REP 117: +inf, NaN and readings outside ``[range_min, range_max]`` are no return; −inf (an object
    closer than ``range_min``) becomes ``range_min`` — a conservative obstacle, not silence.  A source beam
    counts for the target beam it falls closest to, and a target beam between sparse source beams takes its
    nearest source beam (within half a source increment), so any angle range, increment and beam count
    works; target beams outside the scanned sector are no return."""
    r = np.asarray(scan["ranges"], dtype=np.float64).reshape(-1)
    rmin, rmax = float(scan["range_min"]), float(scan["range_max"])
    valid = np.where(np.isneginf(r), max(rmin, 0.0), r)
    ok = np.isfinite(valid) & (valid >= rmin) & (valid <= rmax) | np.isneginf(r)
    valid = np.where(ok, valid, np.inf)
    out = np.full(int(n_beams), np.inf)
    if len(r) == 0 or not math.isfinite(scan["angle_increment"]) or scan["angle_increment"] == 0:
        return out
    a0, da = float(scan["angle_min"]), float(scan["angle_increment"])
    two_pi = 2.0 * math.pi
    src_ang = a0 + da * np.arange(len(r))
    k = np.rint(np.mod(src_ang, two_pi) / angle_increment).astype(np.int64) % int(n_beams)
    full_circle = n_beams * angle_increment >= two_pi - 1e-9
    if not full_circle:
        inside = np.rint(np.mod(src_ang, two_pi) / angle_increment) < n_beams
        k, vals = k[inside], valid[inside]
    else:
        vals = valid
    np.minimum.at(out, k, vals)
    # target beams falling between sparse source beams: their nearest source beam
    tgt = angle_increment * np.arange(int(n_beams))
    g = np.mod(math.copysign(1.0, da) * (tgt - a0), two_pi) / abs(da)  # fractional source index, [0, 2π/|da|)
    f = np.where(g > len(r) - 0.5, g - two_pi / abs(da), g)  # just before the first beam: negative
    j = np.rint(f).astype(np.int64)
    near = (j >= 0) & (j < len(r)) & (np.abs(f - j) <= 0.5 + 1e-9)
    out[near] = np.minimum(out[near], valid[j[near]])
    return out


# ---------------------------------------------------------------------------------------------- Crazyswarm2
HOVER = "crazyflie_interfaces/msg/Hover"
HOVER_MSG = "std_msgs/Header header\nfloat32 vx\nfloat32 vy\nfloat32 yaw_rate\nfloat32 z_distance\n"
"""Crazyswarm2's ``crazyflie_interfaces/msg/Hover`` (not in rosbags' stores: registered from this text)."""


def register_crazyflie_types(store=None) -> None:
    """Add ``crazyflie_interfaces/msg/Hover`` to ``store`` (default: :func:`typestore`; the Jazzy store of
    :mod:`server.rmw_zenoh` too, for its type hash) unless it is there."""
    from rosbags.typesys import get_types_from_msg

    stores = [store] if store is not None else [typestore()]
    if store is None:
        from .rmw_zenoh import _store

        stores += [_store("jazzy"), _store("humble")]
    for st in stores:
        if HOVER not in st.fielddefs:
            st.register(get_types_from_msg(HOVER_MSG, HOVER))


def hover_cdr(vx_body: float, vy_body: float, yaw_rate: float, z: float, *, stamp: float = 0.0,
              frame_id: str = "") -> bytes:
    """Crazyswarm2's hover setpoint in CDR: ``vx``, ``vy`` [m/s] in the Crazyflie's body frame (x forward,
    y left), ``yaw_rate`` [rad/s] (ROS sign: counter-clockwise positive), ``z_distance`` [m] height.
    ``crazyflie_server`` (cflib backend) forwards it as ``commander.send_hover_setpoint(vx, vy,
    -degrees(yaw_rate), z_distance)`` (docs/ros2.md)."""
    register_crazyflie_types()
    ty = typestore().types
    msg = ty[HOVER](header=_header(stamp, frame_id), vx=float(vx_body), vy=float(vy_body), yaw_rate=float(yaw_rate),
                    z_distance=float(z))
    return bytes(typestore().serialize_cdr(msg, HOVER))


def hover_from_cdr(data: bytes) -> tuple[float, float, float, float]:
    register_crazyflie_types()
    m = typestore().deserialize_cdr(bytes(data), HOVER)
    return float(m.vx), float(m.vy), float(m.yaw_rate), float(m.z_distance)


def tilt_of_quaternion(x: float, y: float, z: float, w: float) -> tuple[float, float]:
    """World-axis tilts ``(θ_x, θ_y)`` of the linear quadrotor model (v̇ = g θ) from a body orientation: the
    body pitch (nose down = +, accelerates +x_body) and −roll (accelerates +y_body), rotated by the yaw."""
    roll = math.atan2(2.0 * (w * x + y * z), 1.0 - 2.0 * (x * x + y * y))
    pitch = math.asin(max(-1.0, min(1.0, 2.0 * (w * y - z * x))))
    yaw = quaternion_to_yaw(x, y, z, w)
    c, s = math.cos(yaw), math.sin(yaw)
    tb_x, tb_y = pitch, -roll
    return c * tb_x - s * tb_y, s * tb_x + c * tb_y


@lru_cache(maxsize=1)
def _warm_up() -> None:
    """Load the typestore and run every message type tvf sends or reads through rosbags once (~0.1–0.3 s the
    first time in a process; a tracker's first control step would otherwise stall that long)."""
    ts = typestore()
    st = RobotState(agent="a", t=0.0, stamp=0.0, x=0.0, y=0.0, yaw=0.0)
    for cdr, msgtype in ((state_to_odometry_cdr(st), ODOMETRY), (laserscan_cdr(
            [1.0], angle_min=0.0, angle_increment=0.1, range_min=0.1, range_max=1.0, stamp=0.0, frame_id=""), LASERSCAN),
            (pose_cdr("map", 0.0, 0.0, 0.0), POSE_COV), (pose_cdr("map", 0.0, 0.0, 0.0, msgtype=POSE), POSE)):
        ts.deserialize_cdr(cdr, msgtype)
    ty = ts.types
    path = ty[PATH](header=_header(0.0, ""), poses=[])
    ts.deserialize_cdr(bytes(ts.serialize_cdr(path, PATH)), PATH)
    twist = ty[TWIST](linear=ty["geometry_msgs/msg/Vector3"](x=0.0, y=0.0, z=0.0),
                      angular=ty["geometry_msgs/msg/Vector3"](x=0.0, y=0.0, z=0.0))
    ts.deserialize_cdr(bytes(ts.serialize_cdr(twist, TWIST)), TWIST)


class Ros2Publisher:
    """Publishes Path / Odometry CDR for tvf (through :class:`server.ros2_link.Ros2Link`, either mode).

    The plan topic is latched (late joiners get the last plan); ``publish_state`` is odometry in ``map``."""

    ENCODING = "application/cdr"

    def __init__(self, session, keys: Keys | None = None, *, frame_id: str = FRAME, settings=None, link=None):
        from .ros2_link import Ros2Link, Ros2Settings

        self.session = session
        self.keys = keys or Keys()
        self.frame_id = frame_id
        if settings is None:
            settings = Ros2Settings(namespace=self.keys.ros2_namespace)
        self.settings = settings
        self.link = link or Ros2Link(session, settings)
        self._own_link = link is None
        _warm_up()  # rosbags builds its typestore and (de)serialisers on first use: not in a control step

    def publish_trajectory(self, traj: AgentTrajectory, *, t0: float | None = None) -> str:
        """``nav_msgs/Path`` of ``traj`` on ``<agent>/<plan_topic>``; returns the key it went out on."""
        st = self.settings
        tr = traj if t0 is None else _with_t0(traj, t0)
        start = self.link.stamp(path_start(tr, epoch=st.epoch, scale=st.scale))
        cdr = trajectory_to_path_cdr(tr, frame_id=self.frame_id, scale=st.scale, start=start)
        return self.link.publish(st.plan(traj.agent), PATH, cdr, latched=True)

    def publish_state(self, state: RobotState) -> str:
        st = self.settings
        # the wall time of the state's team time (or its /clock time with --ros-stamps clock)
        stamp = self.link.stamp(st.wall(state.t) if st.epoch is not None else state.stamp)
        return self.link.publish(st.topic(state.agent, "odom"), ODOMETRY,
                                 state_to_odometry_cdr(state, frame_id=self.frame_id, stamp=stamp))

    def publish_scan(self, agent: str, ranges, lidar, t_team: float | None = None) -> str:
        """A simulated plant's scan as ``sensor_msgs/LaserScan`` on ``<agent>/scan`` (frame ``<agent>/base_scan``,
        beam k at ``k · angle_increment`` from the heading, no return = +inf): what a real robot's LiDAR shows."""
        import time

        st = self.settings
        wall = st.wall(t_team) if (st.epoch is not None and t_team is not None) else time.time()
        cdr = laserscan_cdr(ranges, angle_min=0.0, angle_increment=lidar.angle_increment, range_min=lidar.range_min,
                            range_max=lidar.range_max, stamp=self.link.stamp(wall), frame_id=f"{agent}/base_scan",
                            scan_time=lidar.period / st.scale)
        return self.link.publish(st.topic(agent, "scan"), LASERSCAN, cdr, sensor=True)

    def close(self) -> None:
        if self._own_link:
            self.link.close()


def _with_t0(traj: AgentTrajectory, t0: float) -> AgentTrajectory:
    import dataclasses

    return dataclasses.replace(traj, t0=float(t0))


def service_publisher(session, config):
    """The planner service's ROS 2 hook: a :class:`Ros2Publisher` for ``config.ros2`` (True = bridge mode, or
    a :class:`~server.ros2_link.Ros2Settings`); None when ROS 2 is off."""
    from .ros2_link import Ros2Settings, require_rosbags

    if not config.ros2:
        return None
    require_rosbags()
    st = config.ros2 if isinstance(config.ros2, Ros2Settings) else Ros2Settings(namespace=config.ros2_namespace)
    st = st.with_(node=f"tvf_{config.id}")  # the rmw_zenoh node of this planner (ROS names start with a letter)
    return Ros2Publisher(session, Keys(config.prefix, config.ros2_namespace), settings=st)


def tracker_publisher(session, config, clock):
    """A tracker's ROS 2 hook: a :class:`Ros2Publisher` (and its link) with the team clock for stamps, as the
    rmw_zenoh node ``tvf_<agent>`` in rmw_zenoh mode.  ``config.ros2`` True / False = bridge mode."""
    from .ros2_link import Ros2Settings, require_rosbags

    require_rosbags("--ros2 / --state-source ros2 / --scan-source ros2")
    st = config.ros2 if isinstance(config.ros2, Ros2Settings) else Ros2Settings(namespace=config.ros2_namespace)
    st = st.with_(epoch=clock.epoch, scale=clock.scale, node=f"tvf_{config.agent}")
    return Ros2Publisher(session, Keys(config.prefix, config.ros2_namespace), settings=st)
