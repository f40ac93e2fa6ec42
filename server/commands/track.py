"""`tvf track --agent ID --scenario NAME_OR_PATH [...]` — one tracker client (server.tracker) until SIGINT/SIGTERM.

The robot follows its role from ``<p>/teams/<team>/roles``: a leader its planned trajectory, a follower its
formation slot from its neighbours' published states (TSMC + novel LiDAR APF on the built-in simulated
plant by default).  Prints one ready line and, at the end, one summary line (and ``wrote LOG`` on stderr
for ``--log``).  Exit codes: 0 stopped by a signal or ``--lifetime``; 1 the controller failed (e.g. a
non-finite command); 2 bad input (unknown agent or scenario, bad flag, a ``--start`` outside the map or in
an obstacle); 3 the router cannot be reached.
"""
from __future__ import annotations

import argparse
import os
import sys

from ._common import (add_endpoint_args, close_session_bounded, end_process, exit_with_parent, lifetime_arg,
                      open_session_or_exit, stop_event_on_signals)


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("track", help="run a tracker client: one robot following its role (leader trajectory or "
                                     "formation slot) on Zenoh", description=__doc__.split("\n\n")[0])
    p.add_argument("--agent", required=True, help="agent id of the scenario's team")
    p.add_argument("--scenario", required=True, metavar="NAME_OR_PATH",
                   help="bundled scenario name or scenario YAML (the shared world, team and formation)")
    p.add_argument("--team", default=None, help="team id of the keys (default: the scenario name)")
    add_endpoint_args(p, listen=False)
    p.add_argument("--time-scale", type=float, default=1.0, metavar="K",
                   help="simulated seconds per wall second, the same for every process of a run (default 1)")
    p.add_argument("--epoch", type=float, default=None, metavar="WALL_T0",
                   help="Unix time at which the team clock is 0, the same for every process of a run (default: now)")
    p.add_argument("--rate", type=float, default=20.0, metavar="HZ", help="state publication rate, wall Hz (default 20)")
    p.add_argument("--stale", type=float, default=2.0, metavar="S",
                   help="team-clock age after which a neighbour's state is not used; a follower without fresh "
                        "neighbours brakes to a stop (default 2 s)")
    p.add_argument("--dt", type=float, default=None, metavar="S", help="control step, team time (default: scenario sim.dt)")
    p.add_argument("--no-avoid", action="store_true", help="switch the LiDAR APF off")
    p.add_argument("--publish-scans", action="store_true",
                   help="publish every LiDAR scan on <p>/robots/<agent>/scan (tvf.scan/1) also for a planned "
                        "formation (a replanning planner, tvf serve --replan, builds its live map from them)")
    from server.ros2_link import add_ros2_args

    add_ros2_args(p)  # --ros2 [bridge|rmw_zenoh] (Odometry on <agent>/odom, Path on <agent>/formation_plan), --ros-*
    p.add_argument("--scan-source", choices=("sim", "ros2"), default="sim",
                   help="LiDAR scan of the APF: sim (simulated from the map, default) or ros2 (the robot's "
                        "sensor_msgs/LaserScan on <agent>/scan)")
    p.add_argument("--odom-origin", default=None, metavar="X,Y,YAW",
                   help="--state-source ros2: map pose of the robot's odom frame origin (default: the start pose)")
    p.add_argument("--ros2-namespace", default="", metavar="NS", help="namespace before <agent>/odom, /plan, /cmd_vel")
    p.add_argument("--state-source", choices=("sim", "zenoh", "ros2", "mocap"), default="sim",
                   help="sim: built-in simulated plant (default); zenoh: odometry from --odom-key, commands on --cmd-key; "
                        "ros2: a ROS 2 robot's nav_msgs/Odometry (odom frame) and geometry_msgs/Twist cmd_vel; "
                        "mocap: geometry_msgs/PoseStamped on <agent>/pose (motion capture), Twist cmd_vel")
    p.add_argument("--odom-key", default=None, help="odometry key of --state-source zenoh (default <agent>/odom; "
                                                    "nav_msgs/Odometry CDR or tvf.robot_state/1 JSON)")
    p.add_argument("--cmd-key", default=None, help="command key of --state-source zenoh (default <agent>/cmd_vel, Twist CDR)")
    p.add_argument("--start", default=None, metavar="X,Y[,YAW]",
                   help="start pose of the simulated robot (default: resume from the team's last state of this "
                        "agent, else the scenario start)")
    p.add_argument("--no-resume", action="store_true", help="do not resume from the team's last state of this agent")
    p.add_argument("--no-role-manager", action="store_true",
                   help="do not take part in E-CARGO reassignment when an agent disappears")
    p.add_argument("--reassign-grace", type=float, default=3.0, metavar="S",
                   help="wall seconds an agent must be gone before its role is reassigned (default 3)")
    p.add_argument("--log", default=None, metavar="JSON", help="write the run log (every control step) here at exit")
    p.add_argument("--connect-timeout", type=float, default=10.0, metavar="S",
                   help="keep trying to reach the router for up to S seconds at start (default 10)")
    lifetime_arg(p)
    p.set_defaults(func=run)


def build_config(args):
    from server.keyexpr import DEFAULT_PREFIX
    from server.tracker import TrackerConfig
    from server.transport import DEFAULT_ENDPOINT

    import math

    start = None
    if args.start:
        try:
            start = tuple(float(x) for x in args.start.split(","))
        except ValueError:
            from server.errors import ConfigError

            raise ConfigError(f"--start expects X,Y[,YAW] numbers, got {args.start!r}") from None
        if len(start) not in (2, 3) or not all(math.isfinite(v) for v in start):
            from server.errors import ConfigError

            raise ConfigError(f"--start expects X,Y[,YAW]: 2 or 3 finite numbers, got {args.start!r}")
    return TrackerConfig(agent=args.agent, scenario=args.scenario, team=args.team,
                         connect=tuple(args.connect or (DEFAULT_ENDPOINT,)), prefix=args.prefix or DEFAULT_PREFIX,
                         time_scale=args.time_scale, epoch=args.epoch, rate_hz=args.rate, stale_s=args.stale,
                         dt=args.dt, avoid=not args.no_avoid, ros2=_ros2(args), ros2_namespace=args.ros2_namespace,
                         scan_source=args.scan_source, odom_origin=_floats(args.odom_origin, "--odom-origin", 3),
                         state_source=args.state_source, odom_key=args.odom_key, cmd_key=args.cmd_key, start=start,
                         resume=not args.no_resume, role_manager=not args.no_role_manager,
                         reassign_grace_s=args.reassign_grace, log_path=args.log,
                         publish_scans=True if args.publish_scans else None,
                         connect_timeout_s=args.connect_timeout)


def _ros2(args):
    from server.ros2_link import require_rosbags, settings_from_args

    if args.state_source in ("ros2", "mocap") or args.scan_source == "ros2":
        require_rosbags(f"--state-source {args.state_source} / --scan-source {args.scan_source}")
    return settings_from_args(args) or False


def _floats(text, flag, n):
    if text is None:
        return None
    try:
        v = tuple(float(x) for x in text.split(","))
    except ValueError:
        v = ()
    if len(v) != n:
        from server.errors import ConfigError

        raise ConfigError(f"{flag} expects {n} comma-separated numbers, got {text!r}")
    return v


def run(args) -> int:
    """The command (:func:`_run`); run as a process it then ends the process at once with its code
    (:func:`server.commands._common.end_process`): the run log and the summary line are written by then."""
    return end_process(args, _run(args))


def _run(args) -> int:
    # signals first: SIGINT / SIGTERM during the start (imports, reaching the router) end it cleanly (exit 0);
    # once running, they end the control loop and the run log is written (Tracker.close)
    stop = stop_event_on_signals()
    exit_with_parent()
    from controllers.errors import ControllerError
    from maps.errors import MapError
    from maps.scenario import load_scenario
    from server.errors import ConfigError, InvalidIdError, TransportError
    from server.tracker import Tracker
    from server.transport import TransportConfig

    try:
        cfg = build_config(args)
        sc = load_scenario(cfg.scenario)
        sc.agent(cfg.agent)  # unknown agent: exit 2 before any connection attempt
        from ._common import check_start_pose

        check_start_pose(sc, cfg.agent, cfg.start)  # outside the map or in an obstacle: exit 2, named
    except (ConfigError, InvalidIdError, MapError) as exc:
        print(f"tvf track: error: {exc}", file=sys.stderr)
        return 2
    session, rc = open_session_or_exit("track", TransportConfig(mode="client", connect=cfg.connect),
                                       cfg.connect_timeout_s, stop)
    if session is None:  # the router cannot be reached (3), or stopped while connecting (0)
        return rc
    try:
        tr = Tracker(cfg, session=session, scenario=sc)
    except (ConfigError, InvalidIdError, MapError) as exc:
        print(f"tvf track: error: {exc}", file=sys.stderr)
        _close(session)
        return 2
    try:
        tr.start()
    except TransportError as exc:
        print(f"tvf track: error: {exc}", file=sys.stderr)
        tr.close()
        _close(session)
        return 3
    failed = False
    try:
        smp = tr.source.state()
        where = f"({smp.x:.2f}, {smp.y:.2f})" if smp is not None else "(waiting for odometry)"
        print(f"tvf track: {tr.agent} of team {tr.team} ready at {where}{' resumed' if tr.stats['resumed'] else ''}; "
              f"time scale x{tr.clock.scale:g}, dt {tr.dt:g} s, {cfg.rate_hz:g} Hz; mode {tr.mode}", flush=True)
        tr.run(stop, lifetime_s=args.lifetime)
    except ControllerError as exc:  # e.g. a non-finite command: the robot is stopped, the run failed
        print(f"tvf track: error: {exc}", file=sys.stderr)
        failed = True
        return 1
    finally:
        # the run log is written first; Zenoh gets a bounded time to let go (a session stuck in a router exchange
        # must not keep the process past its supervisor's grace): if it does not, exit without waiting for it
        if not (tr.close() and _close(session)):
            print(f"tvf track: {tr.agent}: Zenoh did not close in time; exiting without it", file=sys.stderr, flush=True)
            sys.stdout.flush()
            os._exit(1 if failed else 0)
    s = tr.stats
    mc = s["min_clearance_m"]
    clr = f", min clearance {mc:.3f} m" if mc != float("inf") else ""
    print(f"tvf track: {tr.agent} stopping in mode {tr.mode} (role {tr.view.role or '-'}): {s['steps']} steps, "
          f"{s['published']} states published, collisions {s['collisions_obstacle']} obstacle / "
          f"{s['collisions_agent']} agent{clr}", flush=True)
    if cfg.log_path and os.path.isfile(cfg.log_path):  # written by tr.close()
        from ._common import report_written

        report_written([cfg.log_path])
    return 0


def _close(session) -> bool:
    """Close the session within the tracker's close timeout: False when it did not return in time."""
    return close_session_bounded(session)
