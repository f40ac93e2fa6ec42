"""`tvf demo [--out DIR]` — the main job end to end on loopback (server.demo).

Starts ``tvf router``, a planner service (``tvf serve``) and one ``tvf track`` per agent as separate
processes on ``tcp/127.0.0.1:<free port>``, sends the planning request for the scenario (default
``ch5_gp_case1``), lets the team drive to its goal with simulated time sped up (×8 by default), stops every
process by pid and writes ``DIR/summary.json``, ``DIR/trajectory.json``, ``DIR/paths.png`` (planned vs
driven paths) and ``DIR/logs/``.  Exit codes: 0 the team reached its goal without a collision; 1 it did not
(or a process failed); 2 bad input.
"""
from __future__ import annotations

import argparse
import sys

DEFAULT_SCENARIO = "ch5_gp_case1"


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("demo", help="run the main job end to end on loopback (router, planner, one tracker per agent)",
                       description=__doc__.split("\n\n")[0])
    p.add_argument("--out", default="demo_out", help="output folder (default: demo_out)")
    p.add_argument("--scenario", default=DEFAULT_SCENARIO, help=f"bundled scenario (default: {DEFAULT_SCENARIO})")
    p.add_argument("--time-scale", type=float, default=8.0, metavar="K",
                   help="simulated seconds per wall second (default 8)")
    p.add_argument("--rate", type=float, default=40.0, metavar="HZ", help="tracker state rate, wall Hz (default 40)")
    p.add_argument("--planner", choices=("gpmp2", "fake"), default="gpmp2",
                   help="gpmp2 (default) or fake: straight lines (quick checks)")
    p.add_argument("--budget", type=float, default=None, metavar="S",
                   help="wall seconds allowed for driving after the plan (default: from the planned duration)")
    p.add_argument("--ros2", action="store_true", help="also publish nav_msgs/Path and nav_msgs/Odometry (ROS 2 CDR)")
    p.add_argument("--no-plot", action="store_true", help="do not write paths.png")
    p.add_argument("--quiet", action="store_true", help="print only the final summary")
    p.set_defaults(func=run)


def run(args) -> int:
    from maps.scenario import load_scenario
    from server.demo import DemoConfig, run_demo

    try:
        load_scenario(args.scenario)  # MapError -> exit 2 in cli.main
        cfg = DemoConfig(out=args.out, scenario=args.scenario, time_scale=args.time_scale, rate_hz=args.rate,
                         planner=args.planner, budget_s=args.budget, ros2=args.ros2, plot=not args.no_plot,
                         verbose=not args.quiet)
    except ValueError as exc:
        print(f"tvf demo: error: {exc}", file=sys.stderr)
        return 2
    res = run_demo(cfg)
    s = res.summary

    def f(k, fmt="{:.3f}"):
        v = s.get(k)
        return "-" if v is None else fmt.format(v)

    print(f"demo {s['scenario']}: {'REACHED' if s.get('reached') else 'NOT reached'}"
          f"{' in ' + f('time_s', '{:.1f}') + ' s (team time)' if s.get('time_s') is not None else ''}, "
          f"collisions {s.get('collisions', '-')}, min clearance {f('min_clearance_m')} m, "
          f"formation RMS {f('formation_rms_m')} m, plan {f('plan_time_s')} s, wall {f('wall_time_s', '{:.1f}')} s"
          f"{'; error: ' + s['error'] if s.get('error') else ''} -> {cfg.out}/summary.json")
    return res.exit_code
