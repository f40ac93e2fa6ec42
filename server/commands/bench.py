"""`tvf bench SUITE [--json PATH] [--md PATH] [--plot DIR] [--case NAME ...] [--controller ...] [--seed N] [--quick]`.

Runs a reproduction suite and writes its rows (JSON list, one per case,
controller and variant), a Markdown table beside the thesis' numbers
(printed, and written with ``--md``) and figures (``--plot``).

Suites register in :data:`SUITES` as ``name -> "module:function"`` (lazily
imported).  A suite function has the signature::

    bench(*, cases=None, controllers=None | tuple, variants=None | tuple, seed=0, plot_dir=None,
          overrides=None, progress=None) -> {"rows": [dict, ...], "markdown": str, ...}

and lives in the installed package ``reproductions/<suite>.py`` when it needs
only maps, planner and controllers (its ``progress`` hook passed in by this
command), or in ``server/experiments/<suite>.py`` when it needs the service
(``e2e``, ``fuzz``, ``replan``) or binds the service's planner to a reproduction
(``formation``, ``refine``); options it does not take are
not passed when left at their defaults.  Exit codes: 0 ok, 1 some row did not
converge / succeed, 2 bad input.  A suite whose rows are measurements rather
than pass/fail runs (``planner``: one row per planner variant) returns
``"ok": True`` when it ran, and the exit code follows that flag (0) instead of
the rows' ``converged``.

``--quick`` runs each suite's smallest meaningful case (:data:`QUICK`: seconds, not minutes; a smoke test of an
install, not the reproduction); options given on the command line win over it.
"""
from __future__ import annotations

import argparse
import importlib
import inspect
import json
import sys
import time
from pathlib import Path

SUITES = {
    "ch3": "reproductions.ch3:bench",
    "apf": "reproductions.apf:bench",
    "formation": "server.experiments.formation:bench",
    "refine": "server.experiments.refine:bench",
    "planner": "reproductions.planner_suite:bench",
    "e2e": "server.experiments.e2e:bench",
    "fuzz": "server.experiments.fuzz:bench",
    "replan": "server.experiments.replan:bench",
}
"""Suite name -> "module:function" (the one registry of ``tvf bench`` suites); a new suite adds one line."""

QUICK = {
    "ch3": {"cases": ["point"], "controllers": ("tsmc",), "variants": ("thesis",)},
    "apf": {"cases": ["quick", "sim1"]},  # coarse classic sweep, dt 0.05 s
    "formation": {"cases": ["ch5_gap"], "fast": True},  # dt 0.05 s
    "refine": {"cases": ["ch5_gp_case1"], "headings": ("0",)},
    "planner": {"cases": ["quick", "wall_gap"], "variants": ("tvf",)},
    "e2e": {"cases": ["ch4_sim1"]},
    "fuzz": {"cases": ["fake"], "n": 300},
    "replan": {"cases": ["replan_box"], "dt": 0.05},
}
"""Suite name -> the keyword arguments of ``tvf bench SUITE --quick`` (every suite of :data:`SUITES` has one)."""


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("bench", help="run a reproduction suite (ch3 ...) and write rows JSON, Markdown and figures",
                       description=__doc__.split("\n\n")[0])
    p.add_argument("suite", help=f"suite name: {', '.join(SUITES)}")
    p.add_argument("--json", metavar="PATH", help="write the rows (JSON list) here")
    p.add_argument("--md", metavar="PATH", help="write the Markdown table here")
    p.add_argument("--plot", metavar="DIR", help="write figures into DIR")
    p.add_argument("--case", action="append", default=None, metavar="NAME",
                   help="run only this case (repeatable; planner: size quick or full, and/or problem kinds)")
    p.add_argument("--controller", action="append", default=None, choices=("smc", "tsmc"),
                   help="run only this controller (repeatable; default both)")
    p.add_argument("--variant", action="append", default=None, metavar="NAME",
                   help="parameter variant (ch3: thesis, tuned; planner: tvf, straight_line, ompl_rrtconnect; "
                        "repeatable; default all)")
    p.add_argument("--seed", type=int, default=0, help="seed for random starts / disturbances (default 0)")
    p.add_argument("--set", action="append", default=[], metavar="NAME=VALUE",
                   help="override a controller parameter in every run (e.g. eta=0.2); repeatable")
    p.add_argument("--quick", action="store_true",
                   help="the suite's smallest meaningful case (seconds; options given here win), e.g. to check an install")
    p.set_defaults(func=run)


def load_suite(name: str):
    if name not in SUITES:
        raise KeyError(f"unknown bench suite {name!r}; suites: {', '.join(SUITES)}")
    mod, fn = SUITES[name].split(":")
    return getattr(importlib.import_module(mod), fn)



class _LazySuiteProgress:
    """``progress(label, fraction)`` for a suite: a :class:`server.commands.progress.suite_callback` made at the
    suite's first report (so a suite that rejects its input prints no progress line, as before)."""

    def __init__(self, suite: str):
        self.suite = suite
        self._cb = None

    def __call__(self, label: str, fraction: float) -> None:
        if self._cb is None:
            from .progress import suite_progress

            self._cb = suite_progress(None, self.suite)
        self._cb(label, fraction)


def _clean(row: dict) -> dict:
    return {k: v for k, v in row.items() if not str(k).startswith("_")}


def run(args) -> int:
    from controllers.errors import ControllerError

    from .sim import parse_assignments

    try:
        fn = load_suite(args.suite)
        overrides = parse_assignments(args.set)
    except (KeyError, ValueError) as exc:
        print(f"tvf bench: error: {exc.args[0] if exc.args else exc}", file=sys.stderr)
        return 2
    kw = {"cases": args.case, "seed": args.seed, "plot_dir": args.plot, "overrides": overrides or None}
    if args.controller:
        kw["controllers"] = tuple(dict.fromkeys(args.controller))
    if args.variant:
        kw["variants"] = tuple(dict.fromkeys(args.variant))
    accepted = inspect.signature(fn).parameters
    if getattr(args, "quick", False):
        for k, v in QUICK.get(args.suite, {}).items():
            if kw.get(k) is None:  # a QUICK key the suite does not take: the error below (a registry bug)
                kw[k] = v
    for k in list(kw):
        if k not in accepted:
            if kw[k] not in (None, False, 0) or k in ("controllers", "variants"):
                print(f"tvf bench: error: suite {args.suite!r} does not take option {k}", file=sys.stderr)
                return 2
            del kw[k]
    if "progress" in accepted:  # every suite reports through server.commands.progress (a bar or plain lines)
        kw["progress"] = _LazySuiteProgress(args.suite)
    t0 = time.perf_counter()
    t_wall0 = time.time() - 1.0  # files under --plot changed from here on were written by this run
    try:
        out = fn(**kw)
    except (ControllerError, ValueError) as exc:
        print(f"tvf bench: error: {exc}", file=sys.stderr)
        return 2
    rows = [_clean(r) for r in out["rows"]]
    wrote = []
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(rows, indent=1, allow_nan=False) + "\n")
        wrote.append(args.json)
    md = out.get("markdown", "")
    if args.md:
        Path(args.md).parent.mkdir(parents=True, exist_ok=True)
        Path(args.md).write_text(md)
        wrote.append(args.md)
    if args.plot and Path(args.plot).is_dir():
        wrote += sorted(str(p) for p in Path(args.plot).rglob("*") if p.is_file() and p.stat().st_mtime >= t_wall0)
    if wrote:
        from ._common import report_written

        report_written(wrote)
    print(md, end="" if md.endswith("\n") else "\n")
    if "ok" in out:  # measurement suites: the numbers are the result
        print(f"{args.suite}: {len(rows)} rows, {time.perf_counter() - t0:.1f} s")
        return 0 if out["ok"] else 1
    ok = sum(1 for r in rows if r.get("converged", r.get("status") in ("goal", "reached")))
    print(f"{args.suite}: {len(rows)} rows, {ok} converged, {time.perf_counter() - t0:.1f} s")
    return 0 if ok == len(rows) else 1
