"""`tvf demo [--out DIR] [--scenario NAME_OR_PATH]` — the main job end to end on loopback (server.demo).

Starts ``tvf router`` and a planner service (``tvf serve``), plans the scenario (default ``ch5_gp_case1``;
a scenario file of this machine is sent inline with its map's cells), and only when the plan succeeded
starts one ``tvf track`` per agent on ``tcp/127.0.0.1:<free port>``, publishes the plan to them and lets
the team drive through every goal of the plan with simulated time sped up (×8 by default).  It stops
every process by pid and writes ``DIR/summary.json``, ``DIR/trajectory.json``, ``DIR/paths.png`` and
``DIR/logs/``, and ends by listing every file it wrote (on stderr; not with ``--quiet``).  Exit codes: 0 the whole team reached the last goal without a collision; 1 it did not, the
plan failed (status, the planner's message and a hint are printed) or a process failed; 2 bad input;
130 / 143 stopped by SIGINT / SIGTERM (every child process is still ended and the summary written).
"""
from __future__ import annotations

import argparse
import sys

from ._common import stop_event_on_signals

DEFAULT_SCENARIO = "ch5_gp_case1"


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("demo", help="run the main job end to end on loopback (router, planner, one tracker per agent)",
                       description=__doc__.split("\n\n")[0])
    p.add_argument("--out", default="demo_out", help="output folder (default: demo_out)")
    p.add_argument("--scenario", default=DEFAULT_SCENARIO, metavar="NAME_OR_PATH",
                   help=f"bundled scenario or a scenario file (default: {DEFAULT_SCENARIO})")
    p.add_argument("--time-scale", type=float, default=8.0, metavar="K",
                   help="simulated seconds per wall second (default 8)")
    p.add_argument("--rate", type=float, default=40.0, metavar="HZ", help="tracker state rate, wall Hz (default 40)")
    p.add_argument("--planner", choices=("gpmp2", "fake"), default="gpmp2",
                   help="gpmp2 (default) or fake: straight lines (quick checks)")
    p.add_argument("--budget", type=float, default=None, metavar="S",
                   help="wall seconds allowed for driving after the plan (default: from the planned duration)")
    p.add_argument("--plan-timeout", type=float, default=60.0, metavar="S", help="planning time budget (default 60 s)")
    p.add_argument("--goal-tolerance", type=float, default=None, metavar="M",
                   help="final-goal tolerance (default: the scenario's sim.goal_tolerance, else 0.15 m)")
    p.add_argument("--hold", type=float, default=2.0, metavar="S",
                   help="team seconds every agent must hold its final target (default 2)")
    p.add_argument("--fault", action="append", default=[], metavar="SPEC",
                   help="inject a fault: KIND[:AGENT][@T|@gap][+DURATION], KIND = kill_tracker, pause_tracker, "
                        "restart_router; T team seconds after the start or gap (the plan's narrowest point); "
                        "DURATION wall seconds of pause / router downtime (repeatable)")
    p.add_argument("--refine", action="store_true",
                   help="ask for refined (unicycle) leader trajectories (the plan request's options.refine); with "
                        "replanning, new generations are refined too")
    p.add_argument("--reassign-grace", type=float, default=3.0, metavar="S",
                   help="the trackers' --reassign-grace: wall seconds an agent must be gone before its role is "
                        "reassigned (default 3)")
    from server.ros2_link import add_ros2_args

    add_ros2_args(p)  # the demo's processes get the bare --ros2 (bridge) only: see _demo_ros2
    p.add_argument("--no-plot", action="store_true", help="do not write paths.png")
    p.add_argument("--quiet", action="store_true", help="print only the final summary")
    p.set_defaults(func=run)


def summary_line(s: dict, out) -> str:
    def f(k, fmt="{:.3f}"):
        v = s.get(k)
        return "-" if v is None else fmt.format(v)

    state = "REACHED" if s.get("reached") else "NOT reached"
    if s.get("interrupted"):
        state = f"INTERRUPTED ({s['interrupted']})"
    elif s.get("plan_error"):
        state = f"PLAN FAILED ({s.get('plan_status')})"
    when = f" in {f('time_s', '{:.1f}')} s (team time)" if s.get("time_s") is not None else ""
    lost = f", lost {', '.join(s['lost_agents'])}" if s.get("lost_agents") else ""
    return (f"demo {s['scenario']}: {state}{when}, goals {s.get('goals_reached', 0)}/{s.get('goals_total', 0)}, "
            f"collisions {f('collisions', '{}')}, min clearance {f('min_clearance_m')} m, "
            f"formation RMS {f('formation_rms_m')} m, plan {f('plan_time_s')} s, wall {f('wall_time_s', '{:.1f}')} s"
            f"{lost}{'; error: ' + s['error'] if s.get('error') and not s.get('plan_error') else ''} -> {out}/summary.json")


def files_written(res, out, since: float) -> list:
    """The files this run wrote: those :func:`server.demo.run_demo` names (summary, trajectory, paths.png), then
    every file under ``out/logs/`` modified since ``since`` (Unix time; older files are a previous run's)."""
    from pathlib import Path

    named = [Path(p) for p in dict.fromkeys((res.files or {}).values()) if p and Path(p).is_file()]
    logs = Path(out) / "logs"
    extra = []
    if logs.is_dir():
        for p in sorted(logs.rglob("*")):
            try:
                if p.is_file() and p.stat().st_mtime >= since - 1.0 and p not in named:
                    extra.append(p)
            except OSError:
                pass
    return named + extra


def _demo_ros2(args) -> bool:
    """``--ros2`` of the demo: rosbags checked now (exit 2); server.demo passes a bare ``--ros2`` (bridge mode,
    default domain / namespace / distro) to tvf serve and tvf track, so other settings are refused."""
    from server.ros2_link import Ros2Settings, settings_from_args

    st = settings_from_args(args)
    if st is not None and st != Ros2Settings():
        raise ValueError("tvf demo runs its planner and trackers with the bare --ros2 (bridge mode, domain 0, no "
                         "namespace, jazzy, formation_plan); run tvf serve / tvf track for other ROS 2 settings")
    return st is not None


def run(args) -> int:
    stop = stop_event_on_signals()  # before any child exists: a signal ends the run, never orphans a child
    import time

    from server.demo import DemoConfig, Fault, run_demo

    from ._common import load_scenario_arg, report_written

    try:
        load_scenario_arg(args.scenario)  # MapError -> exit 2 in cli.main (size checked before parsing)
        faults = tuple(Fault.parse(x) for x in args.fault)
        cfg = DemoConfig(out=args.out, scenario=args.scenario, time_scale=args.time_scale, rate_hz=args.rate,
                         planner=args.planner, budget_s=args.budget, plan_timeout_s=args.plan_timeout,
                         goal_tolerance_m=args.goal_tolerance, hold_s=args.hold, faults=faults, ros2=_demo_ros2(args),
                         reassign_grace_s=args.reassign_grace, refine=args.refine,
                         plot=not args.no_plot, verbose=not args.quiet)
    except ValueError as exc:
        print(f"tvf demo: error: {exc}", file=sys.stderr)
        return 2
    if stop.is_set():
        return 128 + int(stop.signum)
    t_start = time.time()
    res = run_demo(cfg, stop)
    print(summary_line(res.summary, cfg.out), flush=True)
    if not args.quiet:
        report_written(files_written(res, cfg.out, t_start))
    if stop.signum is not None:
        return 128 + int(stop.signum)
    return res.exit_code
