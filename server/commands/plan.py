"""`tvf plan SCENARIO --out traj.json [--plot plan.png] [--no-formation] [--refine]`: offline map → trajectory.

Plans the scenario's leader roles with GPMP2 (server.planning): every team
goal in order, a reference sampled into time-stamped waypoints, or each
agent's own goals — one leg each, chained into one trajectory per agent.
Writes the ``tvf.trajectory/1`` document (docs/trajectory.md) and prints one
summary line (``…, N legs`` when there is more than one leg).  When no route
exists at some agent's body radius (status ``NO_PATH``) a second line on
stderr says ``unreachable`` with the planner's message (which agent, where
the free space is cut; which leg).  Exit codes: 0 the plan (and, with
``--refine``, every refinement) succeeded; 1 it did not (the file is still
written: a failed plan carries its trajectories); 2 bad input (unknown
scenario, start/goal in collision, bad parameter, an output path that cannot
be written — ``--out`` and ``--plot`` are checked, and missing folders
created, before planning).  Progress goes to stderr (server.commands.progress):
on a terminal a line with the elapsed time, the leg, the iteration and the
factor-graph error, otherwise plain lines per phase; the command ends by
listing the files it wrote.  ``--plot`` draws every leg of the sequence and, with
``--refine``, the refined unicycle trajectories over the GP paths.
"""
from __future__ import annotations

import argparse
import json
import sys

from .sim import parse_assignments


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("plan", help="plan the leaders' trajectories of a scenario with GPMP2 (writes trajectory JSON)",
                       description=__doc__.split("\n\n")[0])
    p.add_argument("scenario", help="bundled scenario name (e.g. ch5_gp_case1) or path to a scenario YAML")
    p.add_argument("--out", required=True, metavar="JSON", help="where to write the tvf.trajectory/1 document")
    p.add_argument("--plot", metavar="PNG", help="also write a figure: SDF, obstacles, paths, formation snapshots")
    p.add_argument("--no-formation", action="store_true", help="plan without the formation factor")
    p.add_argument("--refine", action="store_true",
                   help="refine each ground leader into a unicycle trajectory (CasADi/IPOPT, planner.refine)")
    p.add_argument("--set", action="append", default=[], metavar="NAME=VALUE",
                   help="override a planner parameter (PlannerParams field), e.g. --set n_support=100; repeatable")
    p.set_defaults(func=run)


def _iteration_note(b):
    """The planner's per-iteration callback (planner.sequence.SequenceProgress) as a note of ``b``."""
    def show(p):
        leg = f"leg {p.leg + 1}/{p.n_legs}, " if getattr(p, "n_legs", 1) > 1 else ""
        b.note(f"{leg}iteration {p.iteration}, error {p.error:.4g}")
    return show


def run(args) -> int:
    from planner import PlanStatus
    from server.planning import display_problem, plan_scenario

    from ._common import FIGURE_SUFFIXES, UsageError, check_output_path, load_scenario_arg, report_written, writing
    from .progress import busy

    out_path = check_output_path(args.out, "--out")
    plot_path = check_output_path(args.plot, "--plot", suffixes=FIGURE_SUFFIXES) if args.plot is not None else None
    try:
        overrides = parse_assignments(args.set)
    except ValueError as exc:
        raise UsageError(str(exc)) from None
    sc = load_scenario_arg(args.scenario)
    from planner.errors import PlannerError

    try:
        with busy(f"planning {sc.name} ({len(sc.agents)} agents{', then refining' if args.refine else ''})",
                  delay_s=0.0) as b:
            from server.compose import compose

            configs = compose(sc, options=overrides, parts=("planner", "refine") if args.refine else ("planner",))
            out = plan_scenario(sc, use_formation=not args.no_formation, overrides=overrides, refine=args.refine,
                                configs=configs, progress=_iteration_note(b),
                                refine_progress=lambda aid, k, n: b.note(f"refining {aid} ({k + 1}/{n})"))
            b.note(f"{out.result.status}, {out.result.iterations} iterations{', refined' if args.refine else ''}")
    except PlannerError:
        raise
    except ValueError as exc:  # a bad override value that the planner's parameter types refuse
        raise UsageError(str(exc)) from exc
    r = out.result
    with writing(out_path, "--out"):
        out_path.write_text(json.dumps(out.document, indent=1))
    written = [out_path]
    roles = ", ".join(f"{a}={out.setup.roles[a]}" for a in out.setup.leaders)
    n_legs = len(out.setup.legs)
    line = (f"{sc.name}: {r.status} in {r.iterations} iterations, {r.solve_time_s * 1e3:.0f} ms, "
            f"min clearance {r.min_clearance_m:.3f} m ({roles}"
            f"{', no formation factor' if args.no_formation else ''}){f', {n_legs} legs' if n_legs > 1 else ''} "
            f"-> {out_path}")
    ok = r.succeeded
    if args.refine:
        ref = ", ".join(f"{a} {x.status}" for a, x in out.refined.items()) or "no ground leaders"
        line += f"; refined: {ref}"
        ok = ok and all(x.success for x in out.refined.values())
    print(line)
    if r.status is PlanStatus.NO_PATH:
        print(f"tvf plan: {sc.name}: unreachable: {r.message}", file=sys.stderr)
    if plot_path is not None:
        from planner.plots import plot_plan

        legs = f", {n_legs} legs" if n_legs > 1 else ""
        refined = f", refined ({len(out.refined)} ground)" if args.refine else ""
        goals = [leg.goal for leg in out.setup.legs if getattr(leg, "goal", None) is not None]
        with writing(plot_path, "--plot"), busy(f"drawing {plot_path}", delay_s=0.0):
            plot_plan(plot_path, display_problem(out.setup, r), r, roles=out.setup.roles,
                      refined=out.refined if args.refine else None, leg_goals=goals if n_legs > 1 else None,
                      title=f"{sc.name}: {r.status}, {r.iterations} it, {r.solve_time_s * 1e3:.0f} ms, "
                            f"clearance {r.min_clearance_m:.3f} m{legs}{refined}"
                            f"{' (no formation factor)' if args.no_formation else ''}")
        written.append(plot_path)
    report_written(written)
    return 0 if ok else 1
