"""`tvf sim SCENARIO [--controller smc|tsmc] [--out run.json] [--plot DIR] [--animate out.gif] [--seed N]`.

Closed-loop simulation of a scenario (bundled name or path) with the SMC or
TSMC formation controllers (controllers.simulate).  Writes the run's
``tvf.simresult/1`` JSON (status, metrics, and with ``--arrays`` the
recordings), figures (paths with × at the starts and ○ at the ends, errors,
control inputs, sliding surfaces, roll/pitch) and optionally a GIF, and
prints one summary line.  Exit codes: 0 the run succeeded (goal reached, or a
never-resting reference tracked to the end with the formation converged);
1 it did not (collision, stuck, timeout before the goal); 2 bad input.  A
progress bar goes to stderr only when it is a terminal.

Time-varying formations (``--formation``, default ``auto``): a scenario with
a formation set, or with a formation, team goals and ``topology: auto``, runs
with the formation hook of :mod:`controllers.formation_loop` (leader
selection, gap shaping / continuously variable formation, virtual leader);
one that also has a ``planner`` section (the GP cases) plans its leaders with
GPMP2 and lets the followers keep the formation
(:mod:`server.experiments.formation`).  The summary then adds the formation
metrics, and ``--plot`` the snapshot, shape-error and ζ/height figures.
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("sim", help="closed-loop simulation of a scenario (metrics JSON, figures, animation)",
                       description=__doc__.split("\n\n")[0])
    p.add_argument("scenario", help="bundled scenario name (e.g. ch3_six_agents) or path to a scenario YAML")
    p.add_argument("--controller", choices=("smc", "tsmc"), default="tsmc", help="formation controller (default tsmc)")
    p.add_argument("--out", metavar="JSON", help="write the tvf.simresult/1 document here")
    p.add_argument("--arrays", action="store_true", help="include the recorded arrays in --out (decimated to 2000 samples)")
    p.add_argument("--plot", metavar="DIR", help="write figures into DIR (created if missing)")
    p.add_argument("--animate", metavar="GIF", help="write an animation of the run (GIF)")
    p.add_argument("--frames", type=int, default=150, metavar="N", help="at most N animation frames (default 150)")
    p.add_argument("--seed", type=int, default=None, help="seed of the disturbance / noise generator (default: scenario or 0)")
    p.add_argument("--t-max", type=float, default=None, metavar="S", help="override the timeout [s]")
    p.add_argument("--dt", type=float, default=None, metavar="S", help="override the control step [s]")
    p.add_argument("--apf", "--avoid", dest="avoid", choices=("auto", "none", "novel", "classic"), default="auto",
                   help="2WMR obstacle avoidance (controllers.apf): auto = novel APF when the map has obstacles; "
                        "classic uses the gain chosen by the Table 4.1 tuning sweep unless the scenario sets omega_r")
    p.add_argument("--avoid-variant", choices=("lidar", "obstacle"), default="lidar",
                   help="APF input: simulated LiDAR scans (default) or the map's known obstacles")
    p.add_argument("--formation", choices=("auto", "off", "supervised", "planned"), default="auto",
                   help="time-varying formation logic: auto = planned for scenarios with a planner section and a "
                        "formation with goals, supervised for a formation set or a formation with goals and "
                        "topology auto, else off")
    p.add_argument("--set", action="append", default=[], metavar="NAME=VALUE",
                   help="override a controller parameter (e.g. eta=0.2, quad_k=0.05, ground_lam=2); repeatable")
    p.add_argument("--sim-set", action="append", default=[], metavar="NAME=VALUE",
                   help="override a simulator parameter (SimConfig field, e.g. collision=count); repeatable")
    p.set_defaults(func=run)


def parse_assignments(items, flag: str = "--set") -> dict:
    """``["a=1", "b=x"]`` -> {"a": 1, "b": "x"} (ints, floats, true/false, none parsed)."""
    out = {}
    for it in items:
        if "=" not in it:
            raise ValueError(f"{flag} expects NAME=VALUE, got {it!r}")
        k, v = (s.strip() for s in it.split("=", 1))
        low = v.lower()
        if low in ("true", "false"):
            out[k] = low == "true"
        elif low in ("none", "null"):
            out[k] = None
        else:
            try:
                out[k] = int(v)
            except ValueError:
                try:
                    out[k] = float(v)
                except ValueError:
                    out[k] = v
    return out


def progress_bar(label: str = "sim", stream=None):
    """A ``progress(fraction)`` callback drawing a bar on a terminal; None when not a TTY."""
    stream = stream or sys.stderr
    if not stream.isatty():
        return None
    t0 = time.perf_counter()

    def show(f: float) -> None:
        n = int(30 * f)
        stream.write(f"\r{label} [{'#' * n}{'.' * (30 - n)}] {100 * f:5.1f}% {time.perf_counter() - t0:6.1f} s")
        if f >= 1.0:
            stream.write("\n")
        stream.flush()

    return show


def run(args) -> int:
    from controllers.errors import ControllerError
    from controllers.simulate import simulation_from_scenario
    from maps.scenario import load_scenario

    try:
        ctrl_over = parse_assignments(args.set)
        sim_over = parse_assignments(args.sim_set, "--sim-set")
    except ValueError as exc:
        print(f"tvf sim: error: {exc}", file=sys.stderr)
        return 2
    if args.t_max is not None:
        sim_over["t_max"] = args.t_max
    if args.dt is not None:
        sim_over["dt"] = args.dt
    sc = load_scenario(args.scenario)  # MapError -> exit 2 in cli.main
    method = args.avoid
    if method == "auto":
        has_obst = len(sc.world.primitives) > 0 or sc.world.grid is not None
        method = "novel" if has_obst and any(a.is_ground for a in sc.agents) else "none"
    from controllers.formation_loop import wants_formation_hook

    fmode = args.formation
    if fmode == "auto":
        if not wants_formation_hook(sc):
            fmode = "off"
        elif "planner" in sc.parameters and sc.goals and not sc.formation_set:
            fmode = "planned"
        else:
            fmode = "supervised"
    try:
        fhook = None
        if fmode == "supervised":
            from controllers.formation_loop import formation_hook_from_scenario

            fhook = formation_hook_from_scenario(sc, seed=args.seed or 0)
        elif fmode == "planned":
            from server.experiments.formation import planned_hook

            fhook, _info = planned_hook(sc)
    except Exception as exc:  # planner / formation input problems
        print(f"tvf sim: error: cannot set up the formation logic: {exc}", file=sys.stderr)
        return 2
    try:
        hook = None
        if method != "none":
            from controllers.apf import apf_from_scenario

            over = {}
            if method == "classic" and "omega_r" not in sc.section("apf"):
                from server.experiments.apf import TUNED_CLASSIC_OMEGA_R

                over["omega_r"] = TUNED_CLASSIC_OMEGA_R
            hook = apf_from_scenario(sc, method, variant=args.avoid_variant, overrides=over)
        sim = simulation_from_scenario(sc, args.controller, seed=args.seed, sim_overrides=sim_over,
                                       controller_overrides=ctrl_over, avoidance=hook, formation=fhook)
        res = sim.run(progress=progress_bar(f"{sc.name} {args.controller}"))
    except ControllerError as exc:
        print(f"tvf sim: error: {exc}", file=sys.stderr)
        return 2
    if args.out:
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        res.to_json(args.out, arrays=args.arrays)
    if args.plot or args.animate:
        from controllers import plots

        if args.plot:
            files = plots.plot_all(res, args.plot, prefix=f"{sc.name}_{args.controller}", world=sc.world)
            plots.plot_summary(res, Path(args.plot) / f"{sc.name}_{args.controller}_summary.png",
                               title=f"{sc.name} — {args.controller.upper()}", world=sc.world)
            files.append(Path(args.plot) / f"{sc.name}_{args.controller}_summary.png")
            if fhook is not None:
                from controllers import formation_plots as fp

                members = getattr(fhook, "members", None)
                pre = Path(args.plot) / f"{sc.name}_{args.controller}"
                fp.plot_snapshots(res, f"{pre}_snapshots.png", world=sc.world, members=members, title=sc.name)
                fp.plot_formation_errors(res, f"{pre}_shape_errors.png", members=members)
                if sc.formation_set:
                    fp.plot_zeta_height(res, f"{pre}_zeta_height.png", title=sc.name)
        if args.animate:
            plots.animate(res, args.animate, world=sc.world, max_frames=max(2, args.frames))
    avoid = "" if method == "none" else f" + {method} APF"
    form = "" if fhook is None else f" + {fmode} formation"
    print(f"{sc.name} {args.controller}{avoid}{form}: {res.summary()}")
    if fhook is not None:
        from controllers.formation_loop import formation_metrics

        fm = formation_metrics(res, getattr(fhook, "members", None))
        print("formation: " + ", ".join(f"{k} {v}" for k, v in fm.items() if k not in ("status",)))
    return 0 if res.ok else 1
