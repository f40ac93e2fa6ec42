"""A simulated ROS 2 ground robot that speaks only ROS 2 over Zenoh: ``python -m server.ros2_robot ...``.

What a TurtleBot3 with ``rmw_zenoh`` (or behind zenoh-bridge-ros2dds) shows tvf, with the scenario's map as
its world: ``nav_msgs/Odometry`` on ``<agent>/odom`` in its own ``odom`` frame (child ``base_footprint``),
which starts at (0, 0, 0) at the robot's start pose; ``sensor_msgs/LaserScan`` on ``<agent>/scan``
(frame ``base_scan``, ``angle_min = −π``: the LDS-01 layout of the scenario's ``lidar`` section, rays cast in
the map, no return = +inf); ``geometry_msgs/Twist`` commands on ``<agent>/cmd_vel`` held for at most 0.5 s
of wall time.  The plant is the 2WMR of :class:`server.tracker.plant.SimulatedUnicycle` on the team clock
(``--epoch``, ``--time-scale``, like ``tvf track``).  It is the robot of the loopback test of
``tvf track --state-source ros2 --scan-source ros2``; it knows nothing of tvf's own keys.

Prints ``ready`` once its publishers exist and, at the end (``--lifetime`` or SIGINT / SIGTERM), one JSON
line: final map pose, collisions with the map, minimum clearance, messages sent and commands received.
"""
from __future__ import annotations

import argparse
import json
import math
import sys
import threading
import time


def main(argv=None) -> int:
    from server.commands._common import stop_event_on_signals
    from server.ros2_link import add_ros2_args

    p = argparse.ArgumentParser(prog="python -m server.ros2_robot", description=__doc__.split("\n\n")[0])
    p.add_argument("--agent", required=True)
    p.add_argument("--scenario", required=True)
    p.add_argument("--connect", required=True, help="router endpoint tcp/127.0.0.1:PORT")
    add_ros2_args(p)
    p.add_argument("--time-scale", type=float, default=1.0)
    p.add_argument("--epoch", type=float, default=None)
    p.add_argument("--rate", type=float, default=50.0, help="odometry rate, wall Hz (default 50)")
    p.add_argument("--lifetime", type=float, default=120.0)
    args = p.parse_args(argv)
    stop = stop_event_on_signals()

    import numpy as np

    from maps.raycast import LidarSpec, scan
    from maps.scenario import load_scenario
    from server.ros2 import LASERSCAN, ODOMETRY, TWIST, OdomFrame, laserscan_cdr, state_to_odometry_cdr
    from server.ros2_link import Ros2Link, settings_from_args
    from server.schema import RobotState
    from server.tracker import TeamClock
    from server.tracker.plant import SimulatedUnicycle, twist_from_cdr
    from server.transport import open_session

    sc = load_scenario(args.scenario)
    a = sc.agent(args.agent)
    st = settings_from_args(args, node=f"robot_{args.agent}") if args.ros2 else None
    if st is None:
        from server.ros2_link import Ros2Settings

        st = Ros2Settings(node=f"robot_{args.agent}")
    clock = TeamClock(epoch=args.epoch if args.epoch is not None else time.time(), scale=args.time_scale)
    start = tuple(float(x) for x in a.start)
    odom = OdomFrame(*start)
    plant = SimulatedUnicycle(start, v_max=a.v_max, omega_max=a.omega_max, agent=args.agent)
    lid = sc.section("lidar")
    lidar = LidarSpec(**lid) if lid else LidarSpec()
    sdf = sc.world.sdf(sc.resolution)
    session = open_session(mode="client", connect=[args.connect], retry_s=10.0)
    link = Ros2Link(session, st)
    cmd = {"v": 0.0, "w": 0.0, "wall": 0.0, "n": 0}
    lock = threading.Lock()

    def on_cmd(data, _meta):
        v, w = twist_from_cdr(data)
        with lock:
            cmd.update(v=v, w=w, wall=time.time(), n=cmd["n"] + 1)

    link.subscribe(st.topic(args.agent, "cmd_vel"), TWIST, on_cmd)
    odom_pub = link.publisher(st.topic(args.agent, "odom"), ODOMETRY)
    scan_pub = link.publisher(st.topic(args.agent, "scan"), LASERSCAN, sensor=True)
    print("ready", flush=True)
    stats = {"odom_sent": 0, "scans_sent": 0, "collisions": 0, "min_clearance_m": math.inf}
    inside = False
    t_last = clock.now()
    next_scan = -math.inf
    end = time.monotonic() + args.lifetime
    period = 1.0 / args.rate
    n_half = lidar.n_beams // 2
    while not stop.is_set() and time.monotonic() < end:
        stop.wait(period)
        t = clock.now()
        with lock:
            v, w = (cmd["v"], cmd["w"]) if time.time() - cmd["wall"] < 0.5 else (0.0, 0.0)
        if t > t_last:
            plant.apply((v, w), t - t_last)
        t_last = t
        x, y, th = plant.x, plant.y, plant.th
        clr = float(sdf.distance(np.array([[x, y]]))[0]) - float(a.radius)
        stats["min_clearance_m"] = min(stats["min_clearance_m"], clr)
        if clr < 0 and not inside:
            stats["collisions"] += 1
        inside = clr < 0
        xo, yo, tho = odom.to_odom(x, y, th)
        now = time.time()
        state = RobotState(agent=args.agent, t=t, stamp=now, x=xo, y=yo, yaw=tho, vx=plant.v * math.cos(tho),
                           vy=plant.v * math.sin(tho), yaw_rate=plant.w)
        odom_pub.put(state_to_odometry_cdr(state, frame_id="odom", child_frame_id="base_footprint"))
        stats["odom_sent"] += 1
        if t >= next_scan:  # the LiDAR rate (team time), rays from the current pose
            r = scan(np.array([x, y, th]), sc.world, lidar)
            scan_pub.put(laserscan_cdr(np.roll(r, n_half), angle_min=-n_half * lidar.angle_increment,
                                       angle_increment=lidar.angle_increment, range_min=lidar.range_min,
                                       range_max=lidar.range_max, stamp=now, frame_id="base_scan",
                                       scan_time=lidar.period / clock.scale))
            stats["scans_sent"] += 1
            next_scan = t + lidar.period
    with lock:
        stats["commands"] = cmd["n"]
    link.close()
    session.close()
    print(json.dumps({"x": plant.x, "y": plant.y, "yaw": plant.th, **stats}), flush=True)
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
