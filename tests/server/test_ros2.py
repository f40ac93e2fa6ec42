"""ROS 2 CDR adapter: Path / Odometry round trips through rosbags' serializers, and over loopback Zenoh."""
from __future__ import annotations

import math
import time

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from server.keyexpr import Keys
from server.ros2 import (Ros2Publisher, odometry_cdr_to_state, path_cdr_to_arrays, quaternion_to_yaw,
                         state_to_odometry_cdr, trajectory_to_path_cdr, typestore, yaw_to_quaternion)
from server.schema import AgentTrajectory, RobotState

# CDR stores float64 exactly; the only losses are the stamp's nanosecond rounding and the
# quaternion/atan2 round trip of the yaw (a few ulps).
STAMP_TOL = 1e-9
ANGLE_TOL = 1e-12


def _traj(**kw):
    t = [0.0, 0.5, 1.0, 1.5]
    d = dict(team="t1", agent="a1", plan_id="p1", planner_id="pa", stamp=1.0, t=t, x=[0, 1, 2, 2], y=[0, 0, 1, 2],
             vx=[1.0, 1.0, 1.0, 0.0], vy=[0.0, 0.0, 1.0, 0.0], role="L1", t0=100.25)
    d.update(kw)
    return AgentTrajectory(**d)


def test_path_round_trip_positions_times_and_headings():
    tr = _traj()
    data = trajectory_to_path_cdr(tr, epoch=1.7e9, scale=1.0)
    assert data[:4] == b"\x00\x01\x00\x00"  # CDR little-endian encapsulation header
    d = path_cdr_to_arrays(data)
    assert d["frame_id"] == "map"
    # stamps: team-clock epoch + t0 + t (1.7e9 s: the ns rounding of a float64 stamp, ~0.3 µs)
    np.testing.assert_allclose(d["t"], np.array(tr.t) + 1.7e9 + 100.25, rtol=0, atol=1e-6)
    np.testing.assert_array_equal(d["xyz"], np.column_stack([tr.x, tr.y, np.zeros(4)]))
    # heading of the velocity; the last (standing) state keeps the previous heading
    np.testing.assert_allclose(d["yaw"], [0.0, 0.0, math.pi / 4, math.pi / 4], atol=ANGLE_TOL)


def test_path_3d_uses_z():
    tr = _traj(z=[1.0, 1.1, 1.2, 1.3], vz=[0.1] * 4, t0=None, stamp=1.7e9)
    d = path_cdr_to_arrays(trajectory_to_path_cdr(tr))
    np.testing.assert_array_equal(d["xyz"][:, 2], [1.0, 1.1, 1.2, 1.3])
    # no t0: the plan starts on receipt, stamped from its publication wall time (never 1970)
    np.testing.assert_allclose(d["t"], np.array(tr.t) + 1.7e9, rtol=0, atol=1e-6)


def test_path_stamps_never_1970_and_scaled():
    tr = _traj(t0=4.0, stamp=1.7e9)
    assert path_cdr_to_arrays(trajectory_to_path_cdr(tr))["t"][0] == pytest.approx(1.7e9, abs=1e-6)
    d = path_cdr_to_arrays(trajectory_to_path_cdr(tr, epoch=1.6e9, scale=8.0))
    np.testing.assert_allclose(d["t"], 1.6e9 + (4.0 + np.array(tr.t)) / 8.0, rtol=0, atol=1e-6)


def test_path_is_a_real_nav_msgs_path():
    m = typestore().deserialize_cdr(trajectory_to_path_cdr(_traj(), epoch=0.0), "nav_msgs/msg/Path")
    assert m.__msgtype__ == "nav_msgs/msg/Path" and len(m.poses) == 4
    assert m.poses[1].header.stamp.sec == 100 and m.poses[1].header.stamp.nanosec == 750_000_000


@settings(max_examples=60, deadline=None)
@given(x=st.floats(-1e3, 1e3), y=st.floats(-1e3, 1e3), z=st.floats(0, 10), yaw=st.floats(-math.pi + 1e-6, math.pi - 1e-6),
       vx=st.floats(-5, 5), vy=st.floats(-5, 5), w=st.floats(-3, 3), t=st.floats(0, 1e5))
def test_odometry_round_trip(x, y, z, yaw, vx, vy, w, t):
    s = RobotState(agent="r2", team="t", t=5.0, stamp=t, x=x, y=y, z=z, yaw=yaw, vx=vx, vy=vy, vz=0.25, yaw_rate=w)
    back = odometry_cdr_to_state(state_to_odometry_cdr(s), team="t", stamp=5.0)  # header stamp = wall time
    assert back.agent == "r2" and back.team == "t"
    assert (back.x, back.y, back.z, back.vz, back.yaw_rate) == (x, y, z, 0.25, w)  # float64 copied exactly
    assert abs(back.t - t) <= 1e-9 * max(1.0, t) + STAMP_TOL
    assert abs(back.yaw - yaw) <= 1e-12
    # body-frame twist rotated back: a few ulps of |v|
    assert math.isclose(back.vx, vx, abs_tol=1e-12 * (1 + abs(vx) + abs(vy)))
    assert math.isclose(back.vy, vy, abs_tol=1e-12 * (1 + abs(vx) + abs(vy)))


def test_odometry_twist_is_in_body_frame():
    s = RobotState(agent="r1", t=1.0, stamp=1.0, x=0, y=0, yaw=math.pi / 2, vx=0.0, vy=0.2, yaw_rate=0.1)
    m = typestore().deserialize_cdr(state_to_odometry_cdr(s), "nav_msgs/msg/Odometry")
    assert m.child_frame_id == "r1/base_link" and m.header.frame_id == "map"
    assert math.isclose(m.twist.twist.linear.x, 0.2, abs_tol=1e-15) and abs(m.twist.twist.linear.y) < 1e-15


@pytest.mark.parametrize("yaw", [-3.0, -1.0, 0.0, 0.5, 3.1])
def test_quaternion_yaw(yaw):
    assert abs(quaternion_to_yaw(*yaw_to_quaternion(yaw)) - yaw) < ANGLE_TOL


def test_publish_over_zenoh_on_bridge_keys(sessions, zu):
    a, b = sessions(), sessions()
    keys = Keys(ros2_namespace="sim")
    got = {}
    sub = b.declare_subscriber("sim/*/*", lambda s: got.setdefault(str(s.key_expr), (s.payload.to_bytes(), str(s.encoding))))
    try:
        time.sleep(0.1)
        pub = Ros2Publisher(a, keys)
        assert pub.publish_trajectory(_traj()) == "sim/a1/formation_plan"
        st_ = RobotState(agent="a1", t=2.0, stamp=2.0, x=1, y=2, yaw=0.3)
        assert pub.publish_state(st_) == "sim/a1/odom"
        assert zu.wait_until(lambda: len(got) == 2, 10)
    finally:
        sub.undeclare()
    assert path_cdr_to_arrays(got["sim/a1/formation_plan"][0])["xyz"].shape == (4, 3)
    # zenoh-bridge-ros2dds (route_subscriber.rs) serves a late TRANSIENT_LOCAL reader with an advanced
    # subscriber (history, late-publisher detection): it gets the last plan from tvf's publisher cache
    import zenoh.ext as zx

    late = []
    adv = zx.declare_advanced_subscriber(b, "sim/a1/formation_plan", lambda s: late.append(s.payload.to_bytes()),
                                         history=zx.HistoryConfig(detect_late_publishers=True, max_samples=1))
    try:
        assert zu.wait_until(lambda: late, 10)
    finally:
        adv.undeclare()
        pub.close()
    assert late[0] == got["sim/a1/formation_plan"][0]
    assert odometry_cdr_to_state(got["sim/a1/odom"][0]).yaw == pytest.approx(0.3, abs=ANGLE_TOL)
    assert got["sim/a1/odom"][1].startswith("application/cdr")


def test_service_ros2_flag_publishes_paths(make_service, client_session, zu):
    import json

    make_service("pa", ros2=True)
    s = client_session
    assert zu.wait_planners(s, ["pa"])
    got = {}
    sub = s.declare_subscriber("*/formation_plan", lambda smp: got.setdefault(str(smp.key_expr), smp.payload.to_bytes()))
    try:
        time.sleep(0.1)
        rep = [r for r in s.get(Keys().plan, payload=json.dumps({"schema": "tvf.plan_request/1",
                                                                   "scenario": "ch5_gp_case1"}).encode(), timeout=10)]
        assert rep[0].ok is not None
        assert zu.wait_until(lambda: len(got) == 4, 10)
    finally:
        sub.undeclare()
    assert sorted(got) == ["r1/formation_plan", "r2/formation_plan", "r3/formation_plan", "r4/formation_plan"]
    traj = json.loads(rep[0].ok.payload.to_bytes())["trajectory"]["agents"]["r1"]
    d = path_cdr_to_arrays(got["r1/formation_plan"])
    np.testing.assert_array_equal(d["xyz"][:, 0], traj["x"])
    assert d["t"][0] > 1e9  # no t0 in the request: stamped from the publication wall time, not 1970
    # a late joiner through zenoh-bridge-ros2dds: its history query on the key gets the last plan
    late = [r.ok.payload.to_bytes() for r in s.get("r1/formation_plan", timeout=5) if r.ok is not None]
    assert late and late[-1] == got["r1/formation_plan"]


@pytest.mark.parametrize("argv", [["serve", "--ros2", "rmw_zenoh", "--connect", "tcp/127.0.0.1:9"],
                                  ["serve", "--ros2"],
                                  ["track", "--agent", "r1", "--scenario", "ch5_gp_case1", "--ros2"],
                                  ["track", "--agent", "r1", "--scenario", "ch5_gp_case1", "--scan-source", "ros2"],
                                  ["demo", "--ros2", "--planner", "fake"]])
def test_ros2_flag_without_rosbags_exits_2_naming_the_package(argv, monkeypatch, capsys):
    """No rosbags: refused at start (exit 2, before any connection) with the install command."""
    import sys

    from server.cli import main

    for m in [m for m in sys.modules if m == "rosbags" or m.startswith("rosbags.")]:
        monkeypatch.delitem(sys.modules, m)
    monkeypatch.setitem(sys.modules, "rosbags", None)  # import rosbags -> ImportError
    assert main(argv) == 2
    assert "pip install 'tvf[ros2]'" in capsys.readouterr().err


def test_ros2_flags_parse_once_for_every_command():
    import argparse

    from server.commands import demo, serve, track
    from server.ros2_link import Ros2Settings, settings_from_args

    for mod in (serve, track, demo):
        ap = argparse.ArgumentParser()
        sub = ap.add_subparsers()
        mod.register(sub)
        name = mod.__name__.rsplit(".", 1)[1]
        base = [name] + (["--agent", "r1", "--scenario", "x"] if name == "track" else [])
        a = ap.parse_args(base + ["--ros2"])
        assert settings_from_args(a) == Ros2Settings()  # bare --ros2 = bridge (the old boolean flag)
        a = ap.parse_args(base + ["--ros2", "rmw_zenoh", "--ros-domain", "7", "--ros-namespace", "/team1",
                                  "--ros-distro", "humble"])
        st = settings_from_args(a)
        assert (st.mode, st.domain, st.namespace, st.distro) == ("rmw_zenoh", 7, "team1", "humble")
        assert st.plan("r1") == "/team1/r1/formation_plan" and st.topic("r1", "odom") == "/team1/r1/odom"
        assert settings_from_args(ap.parse_args(base)) is None
    with pytest.raises(Exception, match="domain"):
        Ros2Settings(domain=300)


# ---------------------------------------------------------------------------------------- odometry frames
@settings(max_examples=40, deadline=None)
@given(ox=st.floats(-10, 10), oy=st.floats(-10, 10), oyaw=st.floats(-3.1, 3.1), x=st.floats(-5, 5),
       y=st.floats(-5, 5), yaw=st.floats(-3.1, 3.1))
def test_odom_frame_round_trip(ox, oy, oyaw, x, y, yaw):
    from server.ros2 import OdomFrame

    f = OdomFrame(ox, oy, oyaw)
    mx, my, myaw, _, _ = f.to_map(x, y, yaw)
    bx, by, byaw = f.to_odom(mx, my, myaw)
    # float64 rotations: a few ulps of the 15 m magnitudes
    assert math.isclose(bx, x, abs_tol=1e-9) and math.isclose(by, y, abs_tol=1e-9)
    assert abs(math.remainder(byaw - yaw, 2 * math.pi)) < 1e-12


def test_odom_origin_is_the_start_pose():
    from server.ros2 import OdomFrame

    f = OdomFrame(2.0, 1.0, math.pi / 2)
    x, y, yaw, vx, vy = f.to_map(0.0, 0.0, 0.0, 0.2, 0.0)  # odom (0, 0, 0) = the start; forward = map +y
    assert (x, y) == (2.0, 1.0) and yaw == pytest.approx(math.pi / 2, abs=1e-15)
    assert vx == pytest.approx(0.0, abs=1e-15) and vy == pytest.approx(0.2, abs=1e-15)
    assert f.to_map(1.0, 0.0, 0.0)[:2] == pytest.approx((2.0, 2.0), abs=1e-15)


class _FakeLink:
    """Ros2Link stand-in: records subscriptions / publications (no Zenoh)."""

    def __init__(self, namespace=""):
        from server.ros2_link import Ros2Settings

        self.settings = Ros2Settings(namespace=namespace)
        self.subs, self.pubs = {}, {}

    def subscribe(self, topic, msgtype, cb, **kw):
        self.subs[topic] = cb
        return type("S", (), {"undeclare": lambda self: None})()

    def publisher(self, topic, msgtype, **kw):
        out = self.pubs.setdefault(topic, [])
        return type("P", (), {"put": lambda self, b: out.append(b), "key": topic})()


def test_ros2_odometry_source_transforms_checks_frames_and_takes_initialpose(caplog):
    from server.ros2 import OdomFrame, pose_cdr
    from server.tracker.plant import Ros2OdometrySource, twist_from_cdr

    link = _FakeLink("team")
    src = Ros2OdometrySource(link, "r1", OdomFrame(1.0, -1.0, math.pi))
    odom = link.subs["/team/r1/odom"]

    def send(frame, x, y, yaw, vx=0.0):
        s = RobotState(agent="r1", t=0.0, stamp=1.7e9, x=x, y=y, yaw=yaw, vx=vx, vy=0.0)
        odom(state_to_odometry_cdr(s, frame_id=frame, child_frame_id="base_footprint"), None)

    send("odom", 0.5, 0.0, 0.0, vx=0.1)
    smp = src.state()  # odom +x = map −x (origin yaw π)
    assert (smp.x, smp.y) == pytest.approx((0.5, -1.0), abs=1e-12) and smp.v == pytest.approx(0.1, abs=1e-12)
    send("team/r1/odom", 1.0, 0.0, 0.0)
    assert src.state().x == pytest.approx(0.0, abs=1e-12)
    send("map", 3.0, 4.0, 0.5)  # already in the map: taken as is
    assert (src.state().x, src.state().y) == (3.0, 4.0)
    with caplog.at_level("WARNING"):
        send("r2/odom", 9.0, 9.0, 0.0)  # another robot's frame: warned about and dropped
    assert src.state().x == 3.0 and src.rejected == {"r2/odom": 1}
    assert "r2/odom" in caplog.text
    # initialpose: "the robot is at (5, 5, 0) now" with odom at (1, 0, 0) -> the odom frame is re-placed
    send("odom", 1.0, 0.0, 0.0)
    link.subs["/team/r1/initialpose"](pose_cdr("map", 5.0, 5.0, 0.0), None)
    send("odom", 1.0, 0.0, 0.0)
    assert (src.state().x, src.state().y) == pytest.approx((5.0, 5.0), abs=1e-12)
    send("odom", 2.0, 0.0, 0.0)
    assert (src.state().x, src.state().y) == pytest.approx((6.0, 5.0), abs=1e-12)
    src.apply((0.1, -0.2), 0.02)
    assert twist_from_cdr(link.pubs["/team/r1/cmd_vel"][-1]) == (0.1, -0.2)


# ---------------------------------------------------------------------------------------- LaserScan
def test_laserscan_cdr_round_trip_through_rosbags():
    from server.ros2 import laserscan_cdr, laserscan_from_cdr

    r = np.array([0.5, np.inf, np.nan, 3.0], dtype=np.float32)
    data = laserscan_cdr(r, angle_min=-1.0, angle_increment=0.5, range_min=0.12, range_max=3.5, stamp=1.7e9,
                         frame_id="base_scan")
    m = typestore().deserialize_cdr(data, "sensor_msgs/msg/LaserScan")
    assert m.angle_max == pytest.approx(0.5, abs=1e-7)  # float32 fields
    assert bytes(typestore().serialize_cdr(m, "sensor_msgs/msg/LaserScan")) == data  # byte-identical re-encoding
    d = laserscan_from_cdr(data)
    assert d["frame_id"] == "base_scan" and d["ranges"][0] == 0.5 and np.isnan(d["ranges"][2])


def test_laserscan_to_beams_rep117_and_any_layout():
    from server.ros2 import laserscan_to_beams

    inc = math.pi / 180
    # a -pi..pi scan of 360 beams (the LDS-01 driver's layout) onto the tracker's 0..2pi layout
    r = np.full(360, np.inf)
    r[180] = 1.0  # angle 0: straight ahead
    r[270] = 2.0  # +pi/2: left
    r[90] = -np.inf  # -pi/2: closer than range_min
    r[0] = np.nan  # -pi: erroneous
    r[10] = 0.05  # below range_min: invalid
    r[20] = 9.0  # beyond range_max: no return
    b = laserscan_to_beams({"ranges": r, "angle_min": -math.pi, "angle_increment": inc, "range_min": 0.12,
                            "range_max": 3.5}, 360, inc)
    assert b[0] == 1.0 and b[90] == 2.0 and b[270] == 0.12  # -inf -> range_min (a conservative obstacle)
    assert np.isinf(b[180]) and np.isinf(b[190]) and np.isinf(b[200])
    assert np.isfinite(b).sum() == 3
    # a sparse 90° front sector of 10 beams onto 360: beams between sparse returns take the nearest one,
    # beams outside the sector are no return
    # (9.5° increments: ±42.75°, each edge beam covering half an increment more, to ±47.5°: no ties at whole degrees)
    da = math.radians(9.5)
    s = {"ranges": np.full(10, 2.0), "angle_min": -4.5 * da, "angle_increment": da, "range_min": 0.1, "range_max": 4.0}
    b = laserscan_to_beams(s, 360, inc)
    assert np.all(b[:48] == 2.0) and np.all(b[-47:] == 2.0) and np.all(np.isinf(b[48:313]))
    # a reversed scan (negative increment) is read the same way
    s2 = dict(s, angle_min=4.5 * da, angle_increment=-da)
    np.testing.assert_array_equal(laserscan_to_beams(s2, 360, inc), b)


def test_mocap_pose_source_estimates_velocity_and_checks_frames(caplog):
    """--state-source mocap: PoseStamped at 100 Hz of a robot moving at 0.2 m/s along +x while turning at
    0.5 rad/s; after 0.6 s (6 filter time constants) the estimate is within 1 % (e^-6 = 0.25 % lag error
    plus the discretisation of the finite difference)."""
    from server.ros2 import POSE, pose_cdr
    from server.tracker.plant import Ros2PoseSource

    link = _FakeLink()
    src = Ros2PoseSource(link, "cf1")
    on = link.subs["/cf1/pose"]
    for k in range(61):
        t = 1.7e9 + 0.01 * k
        on(pose_cdr("world", 1.0 + 0.2 * 0.01 * k, 2.0, 0.5 * 0.01 * k, stamp=t, msgtype=POSE), None)
    smp = src.state()
    assert smp.x == pytest.approx(1.0 + 0.2 * 0.6, abs=1e-9) and smp.yaw == pytest.approx(0.3, abs=1e-9)
    assert smp.vx == pytest.approx(0.2, rel=0.01) and abs(smp.vy) < 1e-6
    assert smp.w == pytest.approx(0.5, rel=0.01)
    assert smp.v == pytest.approx(0.2 * math.cos(0.3), rel=0.01)  # forward speed = projection on the heading
    with caplog.at_level("WARNING"):
        on(pose_cdr("odom", 9.0, 9.0, 0.0, stamp=1.7e9 + 1, msgtype=POSE), None)
    assert src.state().x == smp.x and src.rejected == {"odom": 1} and "odom" in caplog.text


def test_ros_stamps_clock_uses_the_clock_topic(sessions, zu):
    """--ros-stamps clock: Odometry / Path stamps are the ROS time of /clock (use_sim_time), extrapolated at
    wall rate from the last /clock message (the bound 30 s: however slow this machine is between the /clock
    put and the stamp, never the 1.7e9 of the wall clock)."""
    from server.ros2_link import Ros2Settings

    a, b = sessions(), sessions()
    pub = Ros2Publisher(a, settings=Ros2Settings(stamps="clock"))
    got = []
    sub = b.declare_subscriber("a1/odom", lambda s: got.append(s.payload.to_bytes()))
    try:
        ty = typestore().types
        clock = bytes(typestore().serialize_cdr(ty["rosgraph_msgs/msg/Clock"](clock=ty["builtin_interfaces/msg/Time"](
            sec=100, nanosec=0)), "rosgraph_msgs/msg/Clock"))
        time.sleep(0.1)
        b.put("clock", clock)
        assert zu.wait_until(lambda: pub.link._clock is not None, 10)
        pub.publish_state(RobotState(agent="a1", t=0.0, stamp=time.time(), x=0, y=0, yaw=0))
        assert zu.wait_until(lambda: got, 10)
        assert 100.0 <= odometry_cdr_to_state(got[0]).t < 130.0
        assert 100.0 <= path_cdr_to_arrays(trajectory_to_path_cdr(_traj(), start=pub.link.stamp(time.time())))["t"][0] < 130
    finally:
        sub.undeclare()
        pub.close()


def test_crazyswarm2_hover_setpoint_from_the_attitude_command():
    """A quadrotor under Crazyswarm2 (--state-source mocap): pose in, crazyflie_interfaces/Hover out — the
    world-frame velocity the linear model reaches within tau_v under the command's steady attitude, in the
    body frame, yaw driven to 0, the commanded height.  Float32 message fields: 1e-6 relative."""
    from server.ros2 import POSE, hover_from_cdr, tilt_of_quaternion, typestore
    from server.tracker.plant import Ros2QuadSource

    link = _FakeLink()
    src = Ros2QuadSource(link, "cf1", z=0.8, tau_v=0.5, k_yaw=2.0)
    ty = typestore().types
    yaw, pitch = 0.5, 0.05  # body pitch 0.05 rad nose down, heading 0.5 rad
    q = (-math.sin(pitch / 2) * math.sin(yaw / 2), math.sin(pitch / 2) * math.cos(yaw / 2),
         math.cos(pitch / 2) * math.sin(yaw / 2), math.cos(pitch / 2) * math.cos(yaw / 2))  # Rz(yaw) · Ry(pitch)
    msg = ty[POSE](header=ty["std_msgs/msg/Header"](stamp=ty["builtin_interfaces/msg/Time"](sec=1, nanosec=0),
                                                     frame_id="world"),
                   pose=ty["geometry_msgs/msg/Pose"](position=ty["geometry_msgs/msg/Point"](x=1.0, y=2.0, z=0.8),
                                                     orientation=ty["geometry_msgs/msg/Quaternion"](
                                                         x=q[0], y=q[1], z=q[2], w=q[3])))
    link.subs["/cf1/pose"](bytes(typestore().serialize_cdr(msg, POSE)), None)
    # the measured tilt, in world axes: pitch along the heading
    np.testing.assert_allclose(src.attitude, [pitch * math.cos(yaw), pitch * math.sin(yaw)], atol=1e-6)
    np.testing.assert_allclose(tilt_of_quaternion(*q), src.attitude, atol=0)
    src.apply((0.02, -0.01), 0.02)
    vx_b, vy_b, w, z = hover_from_cdr(link.pubs["/cf1/cmd_hover"][-1])
    m = src.model
    gain = m.g * (-m.c_B / m.c_A) * 0.5
    vx, vy = gain * 0.02, gain * -0.01  # from rest
    c, s = math.cos(yaw), math.sin(yaw)
    assert vx_b == pytest.approx(c * vx + s * vy, rel=1e-6) and vy_b == pytest.approx(-s * vx + c * vy, rel=1e-6)
    assert w == pytest.approx(-2.0 * yaw, rel=1e-6) and z == pytest.approx(0.8, rel=1e-6)


def test_simulated_tracker_publishes_its_scan_as_laserscan(router, sessions, zu):
    """tvf track --ros2 on the simulated plant: its simulated LiDAR scan goes out as sensor_msgs/LaserScan
    on <agent>/scan — the same message a real robot publishes (and --scan-source ros2 reads)."""
    from server.ros2 import laserscan_from_cdr, laserscan_to_beams
    from server.tracker import Tracker, TrackerConfig

    s = sessions()
    got = []
    sub = s.declare_subscriber("r1/scan", lambda smp: got.append(smp.payload.to_bytes()))
    tr = Tracker(TrackerConfig(agent="r1", scenario="ch4_sim1", connect=router.endpoints, ros2=True,
                               role_manager=False, resume=False))
    try:
        tr.start()
        time.sleep(0.1)
        tr.control_step(tr.sim_t)
        assert zu.wait_until(lambda: got, 10)
    finally:
        sub.undeclare()
        tr.close()
    sc = laserscan_from_cdr(got[0])
    assert sc["frame_id"] == "r1/base_scan" and len(sc["ranges"]) == tr.lidar.n_beams
    # float32 ranges: the tracker's own scan to 1e-6 relative; resampling the message gives it back
    np.testing.assert_allclose(laserscan_to_beams(sc, tr.lidar.n_beams, tr.lidar.angle_increment), tr._ranges[0],
                               rtol=1e-6)
    assert np.isfinite(sc["ranges"]).any()  # the cylinder ahead of r1 at (2.45, 2.55) is within 3.5 m


def test_bridge_link_subscription_and_zenoh_source_frame_warning(sessions, zu, caplog):
    """Bridge mode: a ROS 2 publication on the bare key reaches a Ros2Link subscription (no attachment); the
    plain --state-source zenoh source warns (once) about an Odometry that is not in the map frame."""
    from server.ros2_link import Ros2Link, Ros2Settings
    from server.tracker.plant import ZenohOdometrySource

    a, b = sessions(), sessions()
    link = Ros2Link(a, Ros2Settings(namespace="bot1"))
    got = []
    link.subscribe("/bot1/r1/odom", "nav_msgs/msg/Odometry", lambda cdr, meta: got.append((cdr, meta)))
    src = ZenohOdometrySource(a, "bot1/r1/odom", "bot1/r1/cmd_vel")
    try:
        time.sleep(0.1)
        st_ = RobotState(agent="r1", t=0.0, stamp=1.7e9, x=1.0, y=2.0, yaw=0.0)
        with caplog.at_level("WARNING"):
            for _ in range(2):
                b.put("bot1/r1/odom", state_to_odometry_cdr(st_, frame_id="odom"))
            assert zu.wait_until(lambda: len(got) == 2 and src.received == 2, 10)
    finally:
        src.close()
        link.close()
    assert got[0][1] is None and odometry_cdr_to_state(got[0][0]).x == 1.0
    assert caplog.text.count("takes it as the map frame") == 1
