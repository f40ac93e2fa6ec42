"""`tvf serve [--id ID] [--config FILE] [--log-format json|text|none]` — run a planner service
(server.planner_service) until SIGINT/SIGTERM; ``--log-format`` prints one line per request on stdout."""
from __future__ import annotations

import argparse
import sys
import time

from ._common import (add_endpoint_args, close_session_bounded, end_process, exit_with_parent, lifetime_arg,
                      open_session_or_exit, stop_event_on_signals)

SERVICE_CLOSE_TIMEOUT_S = 8.0  # PlannerService.close waits up to 5 s for plans in flight


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("serve", help="run a planner service on Zenoh (queryables tvf/v1/plan, tvf/v1/planners/ID/plan)")
    p.add_argument("--id", default=None, help="planner id [A-Za-z0-9_]+ (default: from the config, else planner_<pid>)")
    p.add_argument("--config", default=None, metavar="FILE", help="service config, YAML or JSON (see docs/wire.md)")
    add_endpoint_args(p)
    p.add_argument("--workers", type=int, default=None, help="planning worker threads (default 2)")
    p.add_argument("--map-folder", action="append", default=None, metavar="DIR",
                   help="folder whose scenario/map files requests may name (repeatable)")
    p.add_argument("--planner", choices=("gpmp2", "fake"), default="gpmp2",
                   help="gpmp2 (default) or fake: a zero-time straight-line stand-in for tests and benchmarks")
    from server.ros2_link import add_ros2_args

    add_ros2_args(p)  # --ros2 [bridge|rmw_zenoh], --ros-domain, --ros-namespace, --ros-distro, --ros-plan-topic
    p.add_argument("--replan", action="store_true",
                   help="keep a live map per team from its trackers' scans and replan its plan with iSAM2 when they "
                        "reveal obstacles the map lacks (trackers: tvf track --publish-scans)")
    p.add_argument("--log-format", choices=("json", "text", "none"), default="none",
                   help="one line per request on stdout: json (a tvf.request_log/1 object: request_id, plan_id, "
                        "source, status, code, name, solve_ms, service_ms, reply_bytes) or text; default none")
    p.add_argument("--connect-timeout", type=float, default=10.0, metavar="S",
                   help="keep trying to reach the router for up to S seconds at start (default 10)")
    lifetime_arg(p)
    p.set_defaults(func=run)


def build_config(args):
    from server.config import ServiceConfig, load_config

    cfg = load_config(args.config) if args.config else ServiceConfig()
    kw = {}
    if args.id:
        kw["id"] = args.id
    if args.prefix:
        kw["prefix"] = args.prefix
    if args.workers is not None:
        kw["workers"] = args.workers
        if cfg.max_pending < args.workers:
            kw["max_pending"] = args.workers
    if args.map_folder:
        kw["map_folders"] = tuple(cfg.map_folders) + tuple(args.map_folder)
    if getattr(args, "replan", False):
        kw["replan"] = True
    if getattr(args, "ros2", None) or cfg.ros2:  # a Path per trajectory (server.ros2); rosbags missing: exit 2
        from server.ros2_link import require_rosbags, settings_from_args

        require_rosbags()
        st = settings_from_args(args)
        if st is not None:
            kw["ros2"] = st.with_(namespace=st.namespace or cfg.ros2_namespace)
    t = {}
    if args.connect is not None:
        t["connect"] = tuple(args.connect)
    if args.listen is not None:  # a listening planner is a peer (clients and a router may connect to it)
        t["listen"] = tuple(args.listen)
        t["mode"] = "peer"
        if args.connect is None:
            t["connect"] = ()
    if t:
        kw["transport"] = cfg.transport.with_(**t)
    return cfg.with_(**kw) if kw else cfg


def format_request_record(rec: dict, fmt: str) -> str:
    """One log line for a request record of :class:`server.planner_service.PlannerService` (``on_request``):
    ``json`` a ``tvf.request_log/1`` object, ``text`` ``key=value`` pairs (strings quoted when needed)."""
    import json

    if fmt == "json":
        return json.dumps({"schema": "tvf.request_log/1", **rec}, separators=(",", ":"), allow_nan=False,
                          ensure_ascii=True)
    parts = []
    for k in ("planner_id", "request_id", "plan_id", "source", "status", "code", "name", "solve_ms", "service_ms",
              "reply_bytes"):
        v = rec.get(k)
        if v is None:
            v = "-"
        elif isinstance(v, str) and (not v or any(c.isspace() or c in '"=\\' or not c.isprintable() for c in v)):
            v = json.dumps(v, ensure_ascii=True)
        parts.append(f"{k}={v}")
    return "tvf serve: request " + " ".join(parts)


def request_logger(fmt: str):
    """The ``on_request`` sink for ``--log-format`` (None for ``none``): one flushed line per request on stdout."""
    if fmt in (None, "none"):
        return None
    import threading

    lock = threading.Lock()

    def sink(rec: dict) -> None:
        line = format_request_record(rec, fmt)
        with lock:
            sys.stdout.write(line + "\n")
            sys.stdout.flush()

    return sink


def run(args) -> int:
    """The command (:func:`_run`); run as a process it then ends the process at once with its code
    (:func:`server.commands._common.end_process`)."""
    return end_process(args, _run(args))


def _run(args) -> int:
    # signals first: a SIGINT / SIGTERM while GTSAM loads or the router is still being reached ends the start
    # cleanly (exit 0) instead of a traceback or a default-action death
    stop = stop_event_on_signals()
    exit_with_parent()
    from server.errors import ConfigError, InvalidIdError
    from server.planner_service import PlannerService, default_planner

    try:
        cfg = build_config(args)
        planner = default_planner(args.planner)
        if args.planner == "gpmp2":
            # import GTSAM, the planner and the role solver before declaring readiness, so the first
            # request does not pay for it (~2 s on this machine)
            import importlib

            for mod in ("planner.planner", "planner.roles", "server.planning"):
                importlib.import_module(mod)
    except (ConfigError, InvalidIdError) as exc:
        print(f"tvf serve: error: {exc}", file=sys.stderr)
        return 2
    if stop.is_set():
        return 0
    session, rc = open_session_or_exit("serve", cfg.transport, args.connect_timeout, stop)
    if session is None:  # the router cannot be reached (3), or stopped while connecting (0)
        return rc
    from server.tracker.link import bounded

    if cfg.replan:  # one line per replan (why, mode, time, switch, generation) in the planner's log
        import logging

        h = logging.StreamHandler(sys.stdout)
        h.setFormatter(logging.Formatter("tvf serve: %(message)s"))
        lg = logging.getLogger("tvf.replan")
        lg.setLevel(logging.INFO)
        lg.addHandler(h)
        lg.propagate = False
    svc = None
    try:
        svc = PlannerService(session, cfg, planner=planner, on_request=request_logger(args.log_format)).start()
        where = ", ".join([f"connect {e}" for e in cfg.transport.connect] + [f"listen {e}" for e in cfg.transport.listen])
        print(f"tvf serve: planner {svc.id} ready on {svc.keys.plan} and {svc.keys.planner_plan(svc.id)} "
              f"({args.planner}; {where})", flush=True)
        end = None if args.lifetime is None else time.monotonic() + args.lifetime
        while not stop.is_set():
            wait = 0.5 if end is None else min(0.5, end - time.monotonic())
            if wait <= 0:
                break
            stop.wait(wait)
        print(f"tvf serve: planner {svc.id} stopping ({svc.stats['replied']} plans, "
              f"{svc.stats['errors']} errors)", flush=True)
    finally:
        # bounded: a Zenoh call stuck in an exchange with a router that died with the demo must not keep the
        # process past its supervisor's grace (plans in flight get the service's own 5 s close timeout)
        closed = svc is None or bounded(svc.close, SERVICE_CLOSE_TIMEOUT_S)
        if not (close_session_bounded(session) and closed):
            print("tvf serve: Zenoh did not close in time; exiting without it", file=sys.stderr, flush=True)
    return 0
