"""rmw_zenoh interoperability: exact key strings, RIHS01 hashes, attachments and liveliness tokens, and a
loopback exchange with a stand-in "ROS 2 node" that speaks only rmw_zenoh's keys."""
from __future__ import annotations

import contextlib
import time

import numpy as np
import pytest

from server import rmw_zenoh as rz
from server.ros2 import (LASERSCAN, ODOMETRY, PATH, TWIST, laserscan_cdr, laserscan_from_cdr, path_cdr_to_arrays,
                         state_to_odometry_cdr, typestore)
from server.ros2_link import Ros2Link, Ros2Settings
from server.schema import RobotState

# published RIHS01 values of the Jazzy message definitions (ROS 2 REP 2011; /work/shared/NOTES.md)
PUBLISHED = {
    "nav_msgs/msg/Path": "RIHS01_1957a5bb3cee5da65c4e52e52b65a93df227efce4c20f8458b36e73066ca334b",
    "nav_msgs/msg/Odometry": "RIHS01_3cc97dc7fb7502f8714462c526d369e35b603cfc34d946e3f2eda2766dfec6e0",
    "geometry_msgs/msg/Twist": "RIHS01_9c45bf16fe0983d80e3cfe750d6835843d265a9a6c46bd2e609fcddde6fb8d2a",
    "sensor_msgs/msg/LaserScan": "RIHS01_64c191398013af96509d518dac71d5164f9382553fce5c1f8cca5be7924bd828",
}


@pytest.mark.parametrize("msgtype", sorted(PUBLISHED))
def test_rihs01_matches_published(msgtype):
    assert rz.rihs01(msgtype) == PUBLISHED[msgtype]


def test_rihs01_of_std_msgs_string_and_empty():
    # std_msgs/String is the talker's type in rmw_zenoh's own docs; Empty exercises the dummy member
    assert rz.rihs01("std_msgs/msg/String") == "RIHS01_df668c740482bbd48fb39d76a70dfd4bd59db1288021743503259e948f6b1a18"
    fields = rz.type_description("std_msgs/msg/Empty")["type_description"]["fields"]
    assert [f["name"] for f in fields] == ["structure_needs_at_least_one_member"]


def test_type_description_shape():
    d = rz.type_description("nav_msgs/msg/Path")
    assert d["type_description"]["type_name"] == "nav_msgs/msg/Path"
    poses = d["type_description"]["fields"][1]
    assert poses == {"name": "poses", "type": {"type_id": 1 + 144, "capacity": 0, "string_capacity": 0,
                                               "nested_type_name": "geometry_msgs/msg/PoseStamped"}}
    refs = [r["type_name"] for r in d["referenced_type_descriptions"]]
    assert refs == sorted(refs) and "builtin_interfaces/msg/Time" in refs and "std_msgs/msg/Header" in refs
    cov = rz.type_description("nav_msgs/msg/Odometry")["referenced_type_descriptions"]
    pwc = next(r for r in cov if r["type_name"] == "geometry_msgs/msg/PoseWithCovariance")
    assert pwc["fields"][1]["type"] == {"type_id": 11 + 48, "capacity": 36, "string_capacity": 0, "nested_type_name": ""}


@pytest.mark.parametrize("msgtype,name", [("nav_msgs/msg/Path", "nav_msgs::msg::dds_::Path_"),
                                          ("sensor_msgs/msg/LaserScan", "sensor_msgs::msg::dds_::LaserScan_")])
def test_dds_type_names(msgtype, name):
    assert rz.dds_type_name(msgtype) == name


def test_data_keys_jazzy_and_humble():
    assert rz.topic_key(0, "/r1/formation_plan", PATH) == \
        "0/r1/formation_plan/nav_msgs::msg::dds_::Path_/" + PUBLISHED[PATH]
    assert rz.topic_key(7, "/team/r2/odom", ODOMETRY) == "7/team/r2/odom/nav_msgs::msg::dds_::Odometry_/" + PUBLISHED[ODOMETRY]
    assert rz.topic_key(0, "/r1/cmd_vel", TWIST, "humble") == \
        "0/r1/cmd_vel/geometry_msgs::msg::dds_::Twist_/TypeHashNotSupported"
    with pytest.raises(ValueError):
        rz.topic_key(0, "/", PATH)


def test_qos_keyexpr():
    assert rz.qos_keyexpr(rz.QOS_DEFAULT) == "::,:,:,:,,"
    assert rz.qos_keyexpr(rz.QoS(depth=7)) == "::,7:,:,:,,"  # the demo talker's token in rmw_zenoh's docs
    assert rz.qos_keyexpr(rz.QOS_LATCHED) == ":1:,1:,:,:,,"
    assert rz.qos_keyexpr(rz.QOS_SENSOR) == "2::,5:,:,:,,"


def test_liveliness_keys():
    zid = "aac3178e146ba6f1fc6e6a4085e77f21"
    assert rz.liveliness_key(0, zid, 0, 0, "NN", node="tvf") == f"@ros2_lv/0/{zid}/0/0/NN/%/%/tvf"
    assert rz.liveliness_key(0, zid, 0, 10, "MP", node="talker", topic="/chatter", msgtype="std_msgs/msg/String",
                             qos=rz.QoS(depth=7)) == (
        f"@ros2_lv/0/{zid}/0/10/MP/%/%/talker/%chatter/std_msgs::msg::dds_::String_/"
        "RIHS01_df668c740482bbd48fb39d76a70dfd4bd59db1288021743503259e948f6b1a18/::,7:,:,:,,")
    k = rz.liveliness_key(3, zid, 1, 2, "MS", node="tvf", namespace="/team1", topic="team1/r1/odom",
                          msgtype=ODOMETRY, distro="humble")
    assert k == f"@ros2_lv/3/{zid}/1/2/MS/%/%team1/tvf/%team1%r1%odom/nav_msgs::msg::dds_::Odometry_/TypeHashNotSupported/::,:,:,:,,"


def test_attachment_is_zenoh_ext_serialisation():
    import zenoh.ext as zx

    gid = bytes(range(16))
    a = rz.attachment(5, 1_700_000_000_123_456_789, gid)
    assert len(a) == 33
    # zenoh-ext (the serialiser rmw_zenoh uses) is the independent reference
    assert a == zx.z_serialize((zx.Int64(5), zx.Int64(1_700_000_000_123_456_789), gid)).to_bytes()
    assert rz.parse_attachment(a) == (5, 1_700_000_000_123_456_789, gid)
    with pytest.raises(ValueError):
        rz.parse_attachment(a[:-1])
    with pytest.raises(ValueError):
        rz.attachment(1, 1, b"short")


def test_publisher_tokens_attachment_and_late_joiner(sessions, zu):
    """tvf's rmw_zenoh publishers: node and publisher tokens on @ros2_lv, the attachment on every sample
    (sequence numbers from 1, wall-clock ns, the GID), and a transient-local late joiner gets the last plan."""
    import zenoh
    import zenoh.ext as zx

    tvf_s, ros_s = sessions(), sessions()
    link = Ros2Link(tvf_s, Ros2Settings(mode="rmw_zenoh", domain=3))
    got = []
    key = rz.topic_key(3, "/r1/odom", ODOMETRY)
    sub = ros_s.declare_subscriber(key, lambda s: got.append((s.payload.to_bytes(), s.attachment.to_bytes())))
    try:
        time.sleep(0.1)
        for k in range(3):
            st = RobotState(agent="r1", t=float(k), stamp=1.7e9 + k, x=float(k), y=0.0, yaw=0.0)
            assert link.publish("/r1/odom", ODOMETRY, state_to_odometry_cdr(st)) == key
        assert zu.wait_until(lambda: len(got) == 3, 10)
        t_ns = time.time_ns()
        seqs = [rz.parse_attachment(a) for _, a in got]
        assert [s for s, _, _ in seqs] == [1, 2, 3]
        assert all(abs(ts - t_ns) < 60e9 for _, ts, _ in seqs)  # wall clock ns (generous: a loaded machine)
        assert len({g for _, _, g in seqs}) == 1
        m = typestore().deserialize_cdr(got[2][0], ODOMETRY)
        assert m.pose.pose.position.x == 2.0 and m.header.stamp.sec == 1_700_000_002
        # liveliness: the node and its publisher
        toks = [str(r.ok.key_expr) for r in ros_s.liveliness().get("@ros2_lv/3/**", timeout=5) if r.ok is not None]
        zid = str(tvf_s.info.zid())
        assert any(t.startswith(f"@ros2_lv/3/{zid}/") and "/NN/%/%/tvf" in t for t in toks), toks
        assert any(t.endswith("/MP/%/%/tvf/%r1%odom/nav_msgs::msg::dds_::Odometry_/" + PUBLISHED[ODOMETRY]
                              + "/::,:,:,:,,") for t in toks), toks
        # a latched plan, then a subscriber that joins late (rmw_zenoh's transient-local: advanced subscriber)
        plan = bytes(typestore().serialize_cdr(typestore().types[PATH](
            header=typestore().types["std_msgs/msg/Header"](stamp=typestore().types["builtin_interfaces/msg/Time"](
                sec=1, nanosec=0), frame_id="map"), poses=[]), PATH))
        pkey = link.publish("/r1/formation_plan", PATH, plan, latched=True)
        late = []
        time.sleep(0.2)
        adv = zx.declare_advanced_subscriber(ros_s, pkey, lambda s: late.append(s.payload.to_bytes()),
                                             history=zx.HistoryConfig(detect_late_publishers=True))
        try:
            assert zu.wait_until(lambda: len(late) >= 1, 10)
        finally:
            adv.undeclare()
        assert late[0] == plan
        assert path_cdr_to_arrays(late[0])["frame_id"] == "map"
    finally:
        sub.undeclare()
        link.close()
    # tokens are gone after close
    assert zu.wait_until(lambda: not [r for r in ros_s.liveliness().get(f"@ros2_lv/3/{tvf_s.info.zid()}/**", timeout=2)
                                      if r.ok is not None], 10)
    del zenoh


def test_subscription_receives_ros_node_publication_with_attachment(sessions, zu):
    """A ROS 2 node's LaserScan (rmw_zenoh key, attachment) reaches a tvf rmw_zenoh subscription."""
    tvf_s, ros_s = sessions(), sessions()
    link = Ros2Link(tvf_s, Ros2Settings(mode="rmw_zenoh", distro="humble"))
    got = []
    link.subscribe("/r1/scan", LASERSCAN, lambda cdr, meta: got.append((laserscan_from_cdr(cdr), meta)), sensor=True)
    try:
        key = rz.topic_key(0, "/r1/scan", LASERSCAN, "humble")
        assert key.endswith("/TypeHashNotSupported")
        time.sleep(0.1)
        ranges = np.array([1.0, np.inf, np.nan, 2.5], dtype=np.float32)
        data = laserscan_cdr(ranges, angle_min=-0.1, angle_increment=0.05, range_min=0.12, range_max=3.5,
                             stamp=1.7e9, frame_id="r1/base_scan")
        ros_s.put(key, data, attachment=rz.attachment(42, 123, b"\x01" * 16))
        assert zu.wait_until(lambda: len(got) == 1, 10)
        toks = [str(r.ok.key_expr) for r in ros_s.liveliness().get("@ros2_lv/0/**", timeout=5) if r.ok is not None]
        assert any("/MS/%/%/tvf/%r1%scan/sensor_msgs::msg::dds_::LaserScan_/TypeHashNotSupported/2::,5:,:,:,," in t
                   for t in toks), toks
    finally:
        link.close()
    scan, meta = got[0]
    assert meta == (42, 123, b"\x01" * 16)
    assert scan["frame_id"] == "r1/base_scan"
    np.testing.assert_array_equal(scan["ranges"][[0, 3]], [1.0, 2.5])
    assert np.isinf(scan["ranges"][1]) and np.isnan(scan["ranges"][2])


# ------------------------------------------------------------------------------------------- loopback robot
def _spawn(args, root):
    import os
    import subprocess
    import sys

    env = dict(os.environ, PYTHONPATH=str(root) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    return subprocess.Popen([sys.executable, "-m", *args], cwd=str(root), env=env, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)


def _end(p, timeout=10):
    import subprocess

    if p.poll() is None:
        p.terminate()  # SIGTERM: both print their summary and exit
        try:
            p.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait(timeout=5)
    out, err = p.communicate(timeout=5)
    return out, err


@contextlib.contextmanager
def _ros2_robot_tracked(client_session, zu, ep, scenario: str, *, domain: int, scale: float, lifetime: float, log,
                        track_args=()):
    """A separate "ROS 2 robot" process (server.ros2_robot) and the `tvf track --ros2 rmw_zenoh --state-source ros2
    --scan-source ros2` process driving it, on one epoch; yields a namespace with the robot's odometry ``poses``
    (its odom frame) once the tracker's scan subscription is in the ROS 2 graph; on exit both are ended (SIGTERM)
    and ``robot_out`` / ``track_out`` / ``track`` hold their outputs and the tracker's process."""
    import threading
    from types import SimpleNamespace

    from server.ros2 import odometry_cdr_to_state
    from tests.server.conftest import ROOT

    epoch = time.time()
    ros = ["--ros2", "rmw_zenoh", "--ros-domain", str(domain)]
    run = SimpleNamespace(poses=[], track=None, robot_out=("", ""), track_out=("", ""))
    robot = _spawn(["server.ros2_robot", "--agent", "r1", "--scenario", scenario, "--connect", ep, *ros,
                    "--time-scale", str(scale), "--epoch", repr(epoch), "--lifetime", str(lifetime)], ROOT)
    sub = client_session.declare_subscriber(rz.topic_key(domain, "/r1/odom", ODOMETRY), lambda s: run.poses.append(
        odometry_cdr_to_state(s.payload.to_bytes())))
    try:
        ready = threading.Event()
        threading.Thread(target=lambda: (robot.stdout.readline(), ready.set()), daemon=True).start()
        assert ready.wait(20), robot.stderr.read() if robot.poll() is not None else "robot not ready"
        run.track = _spawn(["server.cli", "track", "--agent", "r1", "--scenario", scenario, "--connect", ep, *ros,
                            "--state-source", "ros2", "--scan-source", "ros2", *track_args,
                            "--time-scale", str(scale), "--epoch", repr(epoch), "--rate", "50", "--no-role-manager",
                            "--no-resume", "--lifetime", str(lifetime), "--log", str(log)], ROOT)
        # the ROS 2 graph sees both nodes' entities (what `ros2 topic list` reads)
        assert zu.wait_until(lambda: any("/MS/%/%/tvf_r1/%r1%scan/" in str(r.ok.key_expr) for r in
                                         client_session.liveliness().get(f"@ros2_lv/{domain}/**", timeout=1)
                                         if r.ok), 20)
        yield run
    finally:
        sub.undeclare()
        if run.track is not None:
            run.track_out = _end(run.track)
        run.robot_out = _end(robot)


def test_tvf_track_drives_a_ros2_robot_over_rmw_zenoh(router, make_service, client_session, zu, tmp_path):
    """The whole loop through ROS 2 messages only: a separate "ROS 2 robot" process (server.ros2_robot:
    Odometry in its odom frame and LaserScan out, Twist in, on rmw_zenoh keys with attachments) is driven by
    `tvf track --ros2 rmw_zenoh --state-source ros2 --scan-source ros2` along a straight-line plan through
    ch4_sim1's 1 m cylinder: only the APF on the robot's published scans keeps it off the cylinder.  The goal
    is reached (within 0.25 m: the scenario's 0.07 m tolerance plus the straight reference's end being
    approached after the detour, at x5 time over loopback) with 0 collisions."""
    import json

    from server import client
    from server.ros2 import OdomFrame

    make_service("pa")
    assert zu.wait_planners(client_session, ["pa"])
    log = tmp_path / "r1.json"
    start = OdomFrame(0.0, 0.0, 0.7853981634)
    with _ros2_robot_tracked(client_session, zu, router.endpoints[0], "ch4_sim1", domain=9, scale=5.0, lifetime=60,
                             log=log) as run:
        rep = client.plan({"scenario": "ch4_sim1", "options": {"planner": {"total_time": 36.0}}}, 10,
                          session=client_session)
        assert rep.status == "SUCCEEDED"

        def at_goal():
            if not run.poses:
                return False
            p = run.poses[-1]
            x, y, *_ = start.to_map(p.x, p.y, p.yaw)
            return math.hypot(x - 5.0, y - 5.0) < 0.25

        assert zu.wait_until(at_goal, 40, 0.1), run.poses[-1:]
    res = json.loads(run.robot_out[0].strip().splitlines()[-1])
    # 0 collisions although the reference runs 0.07 m from the cylinder's centre: the APF, fed only by the
    # robot's LaserScans (the tracker's map raycast is off with --scan-source ros2), took it round
    assert res["collisions"] == 0 and res["min_clearance_m"] > 0, res
    assert res["scans_sent"] > 20 and res["commands"] > 50, res
    assert math.hypot(res["x"] - 5.0, res["y"] - 5.0) < 0.25, res
    assert run.track.returncode == 0 and "tvf track: r1 stopping" in run.track_out[0], run.track_out
    doc = json.loads(log.read_text())
    assert doc["stats"]["collisions_obstacle"] == 0, doc["stats"]


import math  # noqa: E402  (used by the loopback test)


def _box_doc() -> dict:
    """One burger on a straight route through a box the planner's map does not have (``world.unmapped``)."""
    return {"schema": "tvf.scenario/1", "name": "rosbox",
            "world": {"bounds": [0.0, 0.0, 7.0, 4.0], "resolution": 0.05, "obstacles": [],
                      "unmapped": [{"type": "rectangle", "center": [3.5, 2.0], "size": [0.6, 0.6]}]},
            "team": [{"id": "r1", "type": "burger", "start": [0.5, 2.0, 0.0], "limits": {"v_max": 0.22, "omega_max": 1.8},
                      "goals": [[6.5, 2.0]]}],
            "parameters": {"sim": {"goal_tolerance": 0.1}}}


def test_ros2_robot_laserscans_reach_the_replanning_service(router, make_service, client_session, zu, tmp_path):
    """ROS 2 LaserScan input to the service's live map (issue 16): a separate "ROS 2 robot" process publishes
    its LaserScans (cast against the true world, the box included) on rmw_zenoh keys; `tvf track --scan-source
    ros2 --publish-scans` reads them for its APF and republishes them as tvf.scan/1; the planner service
    (--replan) integrates them into the team's live map, replans the leader round the box (a new generation,
    switched to by the tracker) and the robot reaches the goal with 0 collisions.  The service receives scans
    from nothing else, so its replan comes from the robot's own sensor."""
    import json

    from server import client
    from server.planner_service import gpmp2_planner

    doc = _box_doc()
    path = tmp_path / "rosbox.json"
    path.write_text(json.dumps(doc))
    svc = make_service("pr2", planner=gpmp2_planner, replan=True)
    assert zu.wait_planners(client_session, ["pr2"])
    log = tmp_path / "r1.json"
    with _ros2_robot_tracked(client_session, zu, router.endpoints[0], str(path), domain=11, scale=5.0, lifetime=80,
                             log=log, track_args=("--publish-scans",)) as run:
        rep = client.plan({"inline": doc, "team": "rosbox"}, 30, session=client_session)
        assert rep.status == "SUCCEEDED"
        assert zu.wait_until(lambda: svc.replanner("rosbox") is not None, 10)
        rp = svc.replanner("rosbox")

        def at_goal():  # odom frame: the robot starts at its odom origin facing +x (start yaw 0)
            return bool(run.poses) and math.hypot(run.poses[-1].x + 0.5 - 6.5, run.poses[-1].y) < 0.25

        assert zu.wait_until(at_goal, 50, 0.1), (run.poses[-1:], rp.events, rp.stats)
    res = json.loads(run.robot_out[0].strip().splitlines()[-1])
    assert res["collisions"] == 0 and res["min_clearance_m"] > 0, res
    assert rp.stats["scans"] > 10, rp.stats  # the tracker's republished LaserScans, nothing else publishes any
    ok = [e for e in rp.events if e.get("status") == "SUCCEEDED"]
    assert ok, rp.events  # the robot's own sensor revealed the box and the service replanned round it
    assert run.track.returncode == 0, run.track_out
    doc_log = json.loads(log.read_text())
    gens = [e["generation"] for e in doc_log["events"] if e["event"] == "trajectory"]
    assert gens[0] == 0 and max(gens) >= 1, gens  # the tracker switched to the replanned generation
    assert doc_log["stats"]["collisions_obstacle"] == 0, doc_log["stats"]

def test_tracker_host_publishes_every_hosted_robot_on_rmw_zenoh(router, client_session, zu, capsys):
    """python -m server.tracker.host --ros2 rmw_zenoh: each hosted tracker is its own rmw_zenoh node
    (tvf_<agent>) publishing its Odometry with attachments; --count 5 = exactly 5 states each."""
    from server.tracker.host import main as host_main

    got = {}
    sub = client_session.declare_subscriber("4/*/odom/**", lambda s: got.setdefault(str(s.key_expr), []).append(
        rz.parse_attachment(s.attachment.to_bytes())))
    try:
        time.sleep(0.1)
        assert host_main(["--agents", "r1,r2", "--scenario", "ch5_gp_case1", "--connect", router.endpoints[0],
                          "--count", "5", "--rate", "50", "--lifetime", "20", "--ros2", "rmw_zenoh",
                          "--ros-domain", "4"]) == 0
        assert zu.wait_until(lambda: sum(len(v) for v in got.values()) >= 10, 10)
    finally:
        sub.undeclare()
    assert sorted(got) == [rz.topic_key(4, f"/{a}/odom", ODOMETRY) for a in ("r1", "r2")]
    for key, atts in got.items():
        assert [s for s, _, _ in atts] == [1, 2, 3, 4, 5], key
    assert len({atts[0][2] for atts in got.values()}) == 2  # one GID per publisher
    assert '"sent": {"r1": 5, "r2": 5}' in capsys.readouterr().out


def test_humble_and_jazzy_definitions_agree_for_tvf_messages():
    """server.ros2 serialises with rosbags' Humble store; the Jazzy definitions of every message tvf uses
    are the same (same type description, hence the same CDR layout)."""
    for t in (PATH, ODOMETRY, TWIST, LASERSCAN, "geometry_msgs/msg/PoseStamped",
              "geometry_msgs/msg/PoseWithCovarianceStamped", "rosgraph_msgs/msg/Clock"):
        assert rz.type_description(t, "humble") == rz.type_description(t, "jazzy"), t


def test_tvf_serve_ros2_rmw_zenoh_cli(spawn_planner, client_session, zu):
    """`tvf serve --ros2 rmw_zenoh --ros-domain 5`: the planner is the rmw_zenoh node tvf_<id> and every
    published trajectory is a Path on rmw_zenoh's key with an attachment."""
    from server import client
    from server.ros2 import path_cdr_to_arrays

    got = {}
    sub = client_session.declare_subscriber("5/*/formation_plan/**", lambda s: got.setdefault(
        str(s.key_expr), (s.payload.to_bytes(), rz.parse_attachment(s.attachment.to_bytes()))))
    try:
        spawn_planner("pr", "--ros2", "rmw_zenoh", "--ros-domain", "5")
        assert zu.wait_until(lambda: any("/NN/%/%/tvf_pr" in str(r.ok.key_expr) for r in
                                         client_session.liveliness().get("@ros2_lv/5/**", timeout=1) if r.ok), 20)
        rep = client.plan({"scenario": "ch5_gp_case1"}, 10, session=client_session)
        assert rep.status == "SUCCEEDED"
        assert zu.wait_until(lambda: len(got) == 4, 10)
    finally:
        sub.undeclare()
    key = rz.topic_key(5, "/r1/formation_plan", PATH)
    assert key in got and got[key][1][0] == 1  # the first sample of that publisher
    assert path_cdr_to_arrays(got[key][0])["t"][0] > 1e9  # wall-clock stamps
