"""Optional ROS 2 adapter: trajectories as ``nav_msgs/Path`` and states as ``nav_msgs/Odometry`` in ROS 2 CDR.

Serialisation uses the ``rosbags`` package's typestore (ROS 2 Humble
definitions), so no ROS installation is needed.  Keys are bridge-style
(what ``zenoh-plugin-ros2dds`` / ``zenoh-bridge-ros2dds`` map a topic
``/<agent>/plan`` to): ``[<ns>/]<agent>/plan`` and ``[<ns>/]<agent>/odom``
(:meth:`server.keyexpr.Keys.ros2_plan`).  Switched on by a flag
(``tvf serve --ros2`` publishes every trajectory as a Path as well; trackers
will publish their state as Odometry).

Conventions
-----------
* ``Path``: ``header.frame_id = "map"``, ``header.stamp`` = ``t0`` (or 0);
  one ``PoseStamped`` per support state, stamped ``t0 + t_k``, orientation
  the heading of the planned velocity (the previous heading while the
  speed is below 1 mm/s).
* ``Odometry``: ``header.frame_id = "map"``, ``child_frame_id =
  "<agent>/base_link"``, stamp = the state's team-clock time ``t``
  (``use_sim_time`` semantics), pose in the world frame, twist in the body
  frame as ROS requires (world velocities rotated by −yaw), covariances 0.
* CDR is little-endian with the 4-byte encapsulation header (what rclcpp
  sends).
"""
from __future__ import annotations

import math
from functools import lru_cache

import numpy as np

from .keyexpr import Keys
from .schema import AgentTrajectory, RobotState

__all__ = ["PATH", "ODOMETRY", "typestore", "yaw_to_quaternion", "quaternion_to_yaw", "trajectory_to_path",
           "trajectory_to_path_cdr", "path_cdr_to_arrays", "state_to_odometry", "state_to_odometry_cdr",
           "odometry_cdr_to_state", "Ros2Publisher"]

PATH = "nav_msgs/msg/Path"
ODOMETRY = "nav_msgs/msg/Odometry"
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


def trajectory_to_path(traj: AgentTrajectory, *, frame_id: str = FRAME):
    """A ``nav_msgs/Path`` message object of one agent's trajectory."""
    ty = typestore().types
    PS, Path = ty["geometry_msgs/msg/PoseStamped"], ty[PATH]
    t0 = traj.t0 or 0.0
    t = np.asarray(traj.t)
    z = np.asarray(traj.z) if traj.z is not None else np.zeros_like(t)
    yaw = _headings(np.asarray(traj.vx), np.asarray(traj.vy))
    poses = [PS(header=_header(t0 + float(t[k]), frame_id), pose=_pose(traj.x[k], traj.y[k], z[k], yaw[k]))
             for k in range(len(t))]
    return Path(header=_header(t0, frame_id), poses=poses)


def trajectory_to_path_cdr(traj: AgentTrajectory, *, frame_id: str = FRAME) -> bytes:
    """``nav_msgs/Path`` in ROS 2 CDR (little-endian)."""
    return bytes(typestore().serialize_cdr(trajectory_to_path(traj, frame_id=frame_id), PATH))


def path_cdr_to_arrays(data: bytes) -> dict:
    """Decode a Path: ``{"frame_id", "t" (N,), "xyz" (N, 3), "yaw" (N,)}`` (times as stamped)."""
    m = typestore().deserialize_cdr(bytes(data), PATH)
    t = np.array([_secs(p.header.stamp) for p in m.poses])
    xyz = np.array([[p.pose.position.x, p.pose.position.y, p.pose.position.z] for p in m.poses]).reshape(-1, 3)
    yaw = np.array([quaternion_to_yaw(p.pose.orientation.x, p.pose.orientation.y, p.pose.orientation.z,
                                      p.pose.orientation.w) for p in m.poses])
    return {"frame_id": m.header.frame_id, "t": t, "xyz": xyz, "yaw": yaw}


def state_to_odometry(state: RobotState, *, frame_id: str = FRAME):
    """A ``nav_msgs/Odometry`` message object (twist in the body frame)."""
    ty = typestore().types
    O, PWC, TWC = ty[ODOMETRY], ty["geometry_msgs/msg/PoseWithCovariance"], ty["geometry_msgs/msg/TwistWithCovariance"]
    Tw, V3 = ty["geometry_msgs/msg/Twist"], ty["geometry_msgs/msg/Vector3"]
    c, s = math.cos(state.yaw), math.sin(state.yaw)
    vbx, vby = c * state.vx + s * state.vy, -s * state.vx + c * state.vy
    zero = np.zeros(36, dtype=np.float64)
    return O(header=_header(state.t, frame_id), child_frame_id=f"{state.agent}/base_link",
             pose=PWC(pose=_pose(state.x, state.y, state.z, state.yaw), covariance=zero),
             twist=TWC(twist=Tw(linear=V3(x=vbx, y=vby, z=float(state.vz)), angular=V3(x=0.0, y=0.0, z=float(state.yaw_rate))),
                       covariance=zero.copy()))


def state_to_odometry_cdr(state: RobotState, *, frame_id: str = FRAME) -> bytes:
    return bytes(typestore().serialize_cdr(state_to_odometry(state, frame_id=frame_id), ODOMETRY))


def odometry_cdr_to_state(data: bytes, *, team: str | None = None, stamp: float = 0.0) -> RobotState:
    """Decode an Odometry back into a :class:`RobotState` (agent from ``child_frame_id``'s namespace)."""
    m = typestore().deserialize_cdr(bytes(data), ODOMETRY)
    q = m.pose.pose.orientation
    yaw = quaternion_to_yaw(q.x, q.y, q.z, q.w)
    c, s = math.cos(yaw), math.sin(yaw)
    lin = m.twist.twist.linear
    agent = m.child_frame_id.split("/", 1)[0]
    p = m.pose.pose.position
    return RobotState(agent=agent, team=team, t=_secs(m.header.stamp), stamp=stamp, x=p.x, y=p.y, z=p.z, yaw=yaw,
                      vx=c * lin.x - s * lin.y, vy=s * lin.x + c * lin.y, vz=lin.z, yaw_rate=m.twist.twist.angular.z)


class Ros2Publisher:
    """Publishes Path / Odometry CDR on the bridge-style keys of an open Zenoh session."""

    ENCODING = "application/cdr"

    def __init__(self, session, keys: Keys | None = None, *, frame_id: str = FRAME):
        self.session = session
        self.keys = keys or Keys()
        self.frame_id = frame_id

    def publish_trajectory(self, traj: AgentTrajectory) -> str:
        key = self.keys.ros2_plan(traj.agent)
        self.session.put(key, trajectory_to_path_cdr(traj, frame_id=self.frame_id), encoding=self.ENCODING)
        return key

    def publish_state(self, state: RobotState) -> str:
        key = self.keys.ros2_odom(state.agent)
        self.session.put(key, state_to_odometry_cdr(state, frame_id=self.frame_id), encoding=self.ENCODING)
        return key
