"""`tvf request SCENARIO` — send one plan request over Zenoh and print the reply summary (or write it).

SCENARIO is a bundled name, or a scenario file on this machine: it is sent inline, with the cells of a map file
it names beside it (``tvf.grid/1`` in the request's ``maps``), so the planner never opens a path of this machine
(:func:`server.client.scenario_source`).  ``--by-path`` sends the reference for the planner's own map folders.
Exit codes: 0 planned; 1 the plan did not succeed (status, message and a hint on stderr); 2 bad input or a
rejected request; 3 no planner / transport error / timeout.  Checked before anything is parsed or sent (exit 2):
``--timeout`` and ``--planner-timeout`` (positive, finite seconds), ``--out`` (a writable file), and the size of
a scenario file sent inline (over :data:`server.commands._common.MAX_SCENARIO_BYTES` it is refused without
being parsed, as a planner would refuse the request: ``REQUEST_TOO_LARGE``).  Parsing the file and waiting for
the reply show progress on stderr when they take more than a second; ``--out`` is listed at the end.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from ._common import add_endpoint_args


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("request", help="send one plan request to the planner services over Zenoh")
    p.add_argument("scenario", help="bundled scenario name, or a scenario file on this machine (sent inline, with "
                                    "the cells of a map file it names beside it), or with --by-path a scenario "
                                    "path inside one of the planner's map folders")
    g = p.add_mutually_exclusive_group()
    g.add_argument("--inline", action="store_true",
                   help="SCENARIO must be a local file (YAML/JSON); send it inline (the default for an existing file)")
    g.add_argument("--by-path", action="store_true",
                   help="send SCENARIO as a reference the planner resolves in its own map folders")
    add_endpoint_args(p, listen=False)
    p.add_argument("--timeout", type=float, default=60.0, metavar="S", help="overall timeout (default 60 s)")
    p.add_argument("--planner-timeout", type=float, default=None, metavar="S",
                   help="planning time budget sent as options.timeout_s")
    p.add_argument("--planner-id", default=None, help="ask this planner only (no fail-over)")
    p.add_argument("--team", default=None, help="team id for the publish keys (default: the scenario name)")
    p.add_argument("--no-publish", action="store_true", help="do not publish trajectories/roles on the team keys")
    p.add_argument("--set", action="append", default=[], metavar="NAME=VALUE",
                   help="planner parameter override, e.g. --set n_support=40 (repeatable; VALUE parsed as JSON)")
    p.add_argument("--out", default=None, metavar="JSON", help="write the full reply (or error) to this file")
    p.set_defaults(func=run)


def _request_dict(args) -> dict:
    from server.client import scenario_source
    from server.errors import InvalidMessageError

    d = {"schema": "tvf.plan_request/1"}
    d.update(scenario_source(args.scenario, inline=True if args.inline else (False if args.by_path else None)))
    if args.team:
        d["team"] = args.team
    opts: dict = {}
    if args.planner_timeout is not None:
        opts["timeout_s"] = args.planner_timeout
    if args.no_publish:
        opts["publish"] = False
    over = {}
    for s in args.set:
        if "=" not in s:
            raise InvalidMessageError(f"--set expects NAME=VALUE, got {s!r}")
        k, v = s.split("=", 1)
        try:
            over[k.strip()] = json.loads(v)
        except json.JSONDecodeError:
            over[k.strip()] = v
    if over:
        opts["planner"] = over
    if opts:
        d["options"] = opts
    return d


def _check_seconds(value, flag: str) -> None:
    import math

    from ._common import UsageError

    if value is not None and not (math.isfinite(value) and value > 0):
        raise UsageError(f"{flag}: expected a positive number of seconds, got {value:g}")


def check_inline_size(args) -> None:
    """A scenario file that would be sent inline and is over MAX_SCENARIO_BYTES: refused before parsing."""
    from ._common import MAX_SCENARIO_BYTES, UsageError

    if args.by_path:
        return
    path = Path(str(args.scenario)).expanduser()
    try:
        size = path.stat().st_size if path.is_file() else None
    except OSError:
        size = None
    if size is not None and size > MAX_SCENARIO_BYTES:
        raise UsageError(f"scenario {path}: file is {size / 2**20:.1f} MiB, over the {MAX_SCENARIO_BYTES // 2**20} MiB "
                         "limit for a scenario sent inline (a planner refuses such a request: REQUEST_TOO_LARGE); "
                         "refer to the map (world.map) instead of embedding it, or send a path of the planner's map "
                         "folders with --by-path")


def run(args) -> int:
    from maps.errors import MapError
    from server import client
    from server.errors import RequestError, ServerError, TransportError
    from server.keyexpr import DEFAULT_PREFIX
    from server.transport import DEFAULT_ENDPOINT

    from ._common import check_output_path, report_written, writing
    from .progress import busy

    _check_seconds(args.timeout, "--timeout")
    _check_seconds(args.planner_timeout, "--planner-timeout")
    out = check_output_path(args.out, "--out") if args.out is not None else None
    check_inline_size(args)
    try:
        with busy(f"parsing {args.scenario}"):
            req = client.make_request(_request_dict(args))
    except (RequestError, MapError, ValueError) as exc:
        print(f"tvf request: error: {exc}", file=sys.stderr)
        return 2
    try:
        with busy(f"waiting for the plan of {args.scenario} (timeout {args.timeout:g} s)"):
            reply = client.plan(req, args.timeout, planner_id=args.planner_id, prefix=args.prefix or DEFAULT_PREFIX,
                                connect=tuple(args.connect or (DEFAULT_ENDPOINT,)))
    except client.PlanRejected as exc:
        print(f"tvf request: {exc}", file=sys.stderr)
        hint = client.failure_hint(args.scenario, exc.name)
        if hint:
            print(f"tvf request: hint: {hint}", file=sys.stderr)
        if out is not None:
            with writing(out, "--out"):
                out.write_text(json.dumps(exc.error.to_dict(), indent=1))
            report_written([out])
        return 1 if exc.name.startswith("PLAN_") else 2
    except (client.PlanTimeout, client.NoPlannerAvailable, TransportError) as exc:
        print(f"tvf request: error: {exc}", file=sys.stderr)
        return 3
    except ServerError as exc:
        print(f"tvf request: error: {exc}", file=sys.stderr)
        return 2
    mc = "-" if reply.min_clearance_m is None else f"{reply.min_clearance_m:.3f} m"
    print(f"{reply.status}: {reply.scenario} planned by {reply.planner_id} in {reply.solve_time_s:.3f} s "
          f"({reply.iterations} iterations, min clearance {mc}); plan {reply.plan_id}, team {reply.team}"
          f"{', published' if reply.published else ''}")
    if out is not None:
        with writing(out, "--out"):
            out.write_text(json.dumps(reply.to_dict(), indent=1))
        report_written([out])
    return 0
