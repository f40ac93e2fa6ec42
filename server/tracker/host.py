"""Several trackers in one process: ``python -m server.tracker.host --agents a,b,c ...`` (load tests, bench).

Each hosted tracker is a full :class:`~server.tracker.Tracker` (its own Zenoh client session, simulated plant,
controller and LiDAR) running in its own thread.  With ``--count N`` every tracker publishes exactly N
states and stops, so a subscriber can check that nothing was lost.  Prints one ``ready`` line when every
tracker has started and, at the end, one JSON line ``{"sent": {agent: n}, "max_lag_s": {...}, ...}``.
Every session is loopback-only with scouting off (server.transport); ``--lifetime`` bounds the run.
With ``--ros2 bridge|rmw_zenoh`` (and the other ``--ros-*`` flags of ``tvf track``) every hosted tracker also
publishes its Odometry and followed Path (server.ros2): the ROS 2 output under load.
"""
from __future__ import annotations

import argparse
import json
import sys
import threading
import time


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m server.tracker.host", description=__doc__.split("\n\n")[0])
    p.add_argument("--agents", required=True, help="comma-separated agent ids of the scenario")
    p.add_argument("--scenario", required=True)
    p.add_argument("--connect", required=True, help="router endpoint tcp/127.0.0.1:PORT")
    p.add_argument("--rate", type=float, default=20.0)
    p.add_argument("--count", type=int, default=None, help="states each tracker publishes before it stops")
    p.add_argument("--time-scale", type=float, default=1.0)
    p.add_argument("--epoch", type=float, default=None)
    p.add_argument("--wait-go", action="store_true",
                   help="after the ready line, wait for one line on stdin before starting (EOF also starts)")
    p.add_argument("--peer-states", action="store_true", help="every tracker subscribes to every robot's state")
    p.add_argument("--lifetime", type=float, default=120.0)
    from server.ros2_link import add_ros2_args, settings_from_args

    add_ros2_args(p)
    args = p.parse_args(argv)
    try:
        ros2 = settings_from_args(args) or False
    except ValueError as exc:  # ConfigError: e.g. rosbags missing
        print(f"error: {exc}", file=sys.stderr)
        return 2

    from maps.scenario import load_scenario
    from server.compose import compose
    from server.tracker import TeamClock, Tracker, TrackerConfig

    clock = TeamClock(epoch=args.epoch if args.epoch is not None else time.time(), scale=args.time_scale)
    sc = load_scenario(args.scenario)  # once for every hosted tracker, and its typed configs once (server.compose)
    configs = compose(sc, parts=("sim", "controller", "apf", "lidar"))
    trackers = []
    for a in args.agents.split(","):
        cfg = TrackerConfig(agent=a, scenario=args.scenario, connect=(args.connect,), rate_hz=args.rate,
                            time_scale=args.time_scale, epoch=clock.epoch, max_publish=args.count,
                            peer_states=args.peer_states, role_manager=False, serve_cache=args.peer_states,
                            resume=False, ros2=ros2)
        trackers.append(Tracker(cfg, clock=clock, scenario=sc, configs=configs).start())
    print(f"ready {len(trackers)}", flush=True)
    if args.wait_go:
        sys.stdin.readline()
    stop = threading.Event()
    threads = [threading.Thread(target=t.run, args=(stop,), kwargs={"lifetime_s": args.lifetime}, daemon=True)
               for t in trackers]
    for th in threads:
        th.start()
    end = time.monotonic() + args.lifetime + 5.0
    for th in threads:
        th.join(timeout=max(0.0, end - time.monotonic()))
    stop.set()
    for th in threads:
        th.join(timeout=5.0)
    for t in trackers:
        t.close()
    print(json.dumps({"sent": {t.agent: t.stats["published"] for t in trackers},
                      "max_lag_s": {t.agent: round(t.stats["max_lag_s"], 4) for t in trackers},
                      "late": {t.agent: t.stats["late_publications"] for t in trackers},
                      "steps": {t.agent: t.stats["steps"] for t in trackers},
                      "received": {t.agent: t.stats["states_received"] for t in trackers}}), flush=True)
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
