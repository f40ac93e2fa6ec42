"""`tvf sim SCENARIO [--controller smc|tsmc] [--out run.json] [--plot DIR] [--animate out.gif] [--seed N]`.

Closed-loop simulation of a scenario (bundled name or path) with the SMC or
TSMC formation controllers (controllers.simulate).  Writes the run's
``tvf.simresult/1`` JSON (status, metrics, and with ``--arrays`` the
recordings), figures (paths with × at the starts and ○ at the ends, errors,
control inputs, sliding surfaces, roll/pitch) and optionally a GIF, and
prints one summary line that starts with the outcome, in one vocabulary
that matches the exit code: ``reached`` (the goal), ``goals reached`` (a
sequence of goals), ``tracked`` (a never-resting reference followed to
``t_max`` with the formation converged, in a scenario without goals) → exit 0; ``stuck``, ``timeout``,
``collision``, ``impassable`` → exit 1.  A stuck run gets a second line per
stuck robot: where it stopped, the nearest obstacle, and why (e.g. the SMC's
ω chattering in front of a head-on obstacle, an APF local minimum).  Exit 2:
bad input or an output path that cannot be written (``--out``, ``--plot``,
``--animate`` are checked, and missing folders created, before the run).
Progress goes to stderr (server.commands.progress): a bar per phase on a
terminal (planning the leaders, simulating, rendering the figures, rendering
the animation), plain lines otherwise; the command ends by listing the files
it wrote.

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
                   help="time-varying formation logic: auto = planned for scenarios with a planner section "
                        "(or obstacles the map lacks: world.unmapped / world.moving, replanned) and a "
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


OK_OUTCOMES = ("reached", "goals reached", "tracked")
"""Outcomes of a successful run (exit 0); the others (stuck, timeout, collision, impassable) exit 1."""


def outcome(res, sc) -> str:
    """The run's outcome in the CLI's vocabulary (module doc); the exit code follows it (0 for OK_OUTCOMES).

    ``tracked`` only for a scenario without goals (a never-resting reference followed to ``t_max`` with the
    formation converged): a scenario with goals that ran out of time is a ``timeout`` however well the team
    kept its (still moving) reference, e.g. ``--t-max 5`` on a planned GP case."""
    if res.status == "goal":
        many = len(sc.goals) > 1 or any(len(a.goals) > 1 for a in sc.agents)
        return "goals reached" if many else "reached"
    if res.ok:  # timeout of a never-resting reference with the formation converged
        has_goals = bool(len(sc.goals)) or any(len(a.goals) for a in sc.agents)
        return "timeout" if has_goals else "tracked"
    return res.status


def describe_run(res, sc) -> str:
    """Outcome, time and the metrics, without contradictions (no "converged never" beside a success)."""
    m = res.metrics
    word = outcome(res, sc)
    parts = [f"{word} at t = {res.t_end:.2f} s ({res.steps} steps, {res.wall_time_s:.2f} s wall)"]
    if m.convergence_time_s is not None:
        rms = f", RMS error after {m.rms_error_m:.3g} m" if m.rms_error_m is not None else ""
        parts.append(f"formation converged at {m.convergence_time_s:.1f} s{rms}")
    elif word in OK_OUTCOMES:
        parts.append("formation error not yet within the convergence tolerance")
    else:
        parts.append("formation not converged")
    parts.append(f"final error {m.final_error_m:.3g} m")
    if m.peak_tilt_deg is not None:
        parts.append(f"peak tilt {m.peak_tilt_deg:.2f}°")
    parts.append(f"{m.collisions} collision(s), {m.saturated_commands} saturated command(s)")
    if word not in OK_OUTCOMES and res.message:
        parts.append(res.message)
    return ", ".join(parts)


def diagnose_stuck(res, sc, controller: str, window_s: float = 5.0) -> list[str]:
    """One line per stuck robot: where it stopped, the nearest obstacle and the likely reason."""
    import numpy as np

    ids = list(res.ids)
    import re

    who = [i for i in ids if re.search(rf"\b{re.escape(i)}\b", res.message or "")] or ids
    T = len(res.times)
    k0 = int(np.searchsorted(res.times, res.times[-1] - window_s)) if T else 0
    lines = []
    for aid in who:
        i = ids.index(aid)
        p = np.asarray(res.positions[-1, i], float)
        tgt = np.asarray(res.targets[-1, i], float)
        to_goal = tgt - p
        dgoal = float(np.linalg.norm(to_goal))
        bits = [f"at ({p[0]:.2f}, {p[1]:.2f}), {dgoal:.2f} m from its target"]
        head_on = False
        try:
            d0 = float(sc.world.distance(p[None])[0])
            h = 1e-3
            g = np.array([(float(sc.world.distance((p + [h, 0])[None])[0]) - d0) / h,
                          (float(sc.world.distance((p + [0, h])[None])[0]) - d0) / h])
            if np.isfinite(d0) and d0 < 1.0 and np.linalg.norm(g) > 1e-6 and dgoal > 1e-6:
                to_obst = -g / np.linalg.norm(g)
                ang = float(np.degrees(np.arccos(np.clip(to_obst @ (to_goal / dgoal), -1, 1))))
                head_on = ang < 35.0
                ahead = " straight ahead, between it and its target" if head_on else ""
                bits.append(f"obstacle {d0:.2f} m away{ahead}")
        except Exception:  # noqa: BLE001 - a diagnosis must never break the summary
            pass
        reasons = []
        cmd = np.asarray(res.commands[k0:, i], float)
        dur = max(res.times[-1] - res.times[k0], 1e-9) if T else 1.0
        if len(cmd) > 2:
            col = 0 if res.types[i] == "crazyflie" else 1  # quad: u_x; 2WMR: ω
            sig = np.sign(np.where(np.abs(cmd[:, col]) < 1e-6, 0.0, cmd[:, col]))
            flips = int(np.sum(sig[1:] * sig[:-1] < 0))
            rate = flips / dur
            spd = float(np.mean(np.linalg.norm(np.asarray(res.velocities[k0:, i], float), axis=-1)))
            if rate > 2.0:
                what = "ω" if col == 1 else "u_x"
                reasons.append(f"{controller.upper()} command {what} chattering ({rate:.0f} sign flips/s) while "
                               f"moving {spd:.3f} m/s on average")
        if head_on:
            reasons.append("the obstacle's repulsion balances the attraction to the target head-on (a local "
                           "minimum of the potential field)")
        hint = ""
        if controller == "smc" and reasons:
            hint = "; try --controller tsmc"
        elif head_on:
            hint = "; try --apf novel or move the goal off the obstacle's axis"
        why = "; ".join(reasons) if reasons else "no progress towards its target"
        lines.append(f"stuck: {aid} {', '.join(bits)}: {why}{hint}")
    return lines


def run(args) -> int:
    from controllers.errors import ControllerError
    from controllers.simulate import simulation_from_scenario

    from ._common import UsageError, check_output_path, load_scenario_arg, report_written, writing
    from .progress import busy, fraction_callback

    out_path = check_output_path(args.out, "--out") if args.out is not None else None
    plot_dir = check_output_path(args.plot, "--plot", kind="dir") if args.plot is not None else None
    gif = check_output_path(args.animate, "--animate", suffixes=(".gif",)) if args.animate is not None else None
    if args.frames < 2:
        raise UsageError(f"--frames: expected at least 2 frames, got {args.frames}")
    try:
        ctrl_over = parse_assignments(args.set)
        sim_over = parse_assignments(args.sim_set, "--sim-set")
    except ValueError as exc:
        raise UsageError(str(exc)) from None
    if args.t_max is not None:
        if not args.t_max > 0:
            raise UsageError(f"--t-max: expected a positive number of seconds, got {args.t_max}")
        sim_over["t_max"] = args.t_max
    if args.dt is not None:
        if not args.dt > 0:
            raise UsageError(f"--dt: expected a positive number of seconds, got {args.dt}")
        sim_over["dt"] = args.dt
    if args.seed is not None:
        sim_over["seed"] = args.seed
    sc = load_scenario_arg(args.scenario)  # MapError -> exit 2 in cli.main
    method = args.avoid
    if method == "auto":
        has_obst = sc.has_obstacles  # static or moving
        method = "novel" if has_obst and any(a.is_ground for a in sc.agents) else "none"
    from server.compose import compose

    # the one composition (server.compose): the sim and controller sections with the command line's values, the
    # APF section when the APF runs, the LiDAR (as the trackers use it); errors (ControllerError -> exit 2) name the
    # file and the field path
    parts = ("sim", "controller", "lidar") + (("apf",) if method != "none" else ())
    configs = compose(sc, controller=args.controller, parts=parts, sim_overrides=sim_over,
                      controller_overrides=ctrl_over)
    from controllers.formation_loop import wants_formation_hook

    fmode = args.formation
    if fmode == "auto":
        if not wants_formation_hook(sc):
            fmode = "off"
        elif configs.plans_leaders:
            fmode = "planned"
        else:
            fmode = "supervised"
    try:
        fhook = None
        if fmode == "supervised":
            from controllers.formation_loop import formation_hook_from_scenario

            fhook = formation_hook_from_scenario(sc, seed=args.seed or 0)
        elif fmode == "planned" and sc.discovers:  # obstacles the map lacks: replanned from the LiDAR (iSAM2)
            from server.experiments.replan import replanning_hook

            with busy(f"planning the leaders of {sc.name} (GPMP2; replanned as the LiDAR sees more)", delay_s=0.0):
                fhook, _info = replanning_hook(sc)
        elif fmode == "planned":
            from server.sim_hooks import planned_hook

            with busy(f"planning the leaders of {sc.name} (GPMP2)", delay_s=0.0):
                fhook, _info = planned_hook(sc)
    except Exception as exc:  # planner / formation input problems
        raise UsageError(f"cannot set up the formation logic: {exc}") from exc
    label = f"{sc.name} {args.controller}"
    try:
        hook = None
        if method != "none":
            from controllers.apf import apf_from_scenario

            over = {}
            if method == "classic" and "omega_r" not in sc.section("apf"):
                from reproductions.apf import TUNED_CLASSIC_OMEGA_R

                over["omega_r"] = TUNED_CLASSIC_OMEGA_R
            hook = apf_from_scenario(sc, method, variant=args.avoid_variant, overrides=over, params=configs.apf,
                                     lidar=configs.lidar)
        sim = simulation_from_scenario(sc, configs.controller, sim_config=configs.sim, avoidance=hook, formation=fhook,
                                       lidar=configs.lidar)
        with fraction_callback(f"simulating {label}") as bar:
            res = sim.run(progress=bar)
    except ControllerError:
        raise  # -> exit 2 with its message (cli.main)
    written = []
    if out_path is not None:
        with writing(out_path, "--out"):
            res.to_json(out_path, arrays=args.arrays)
        written.append(out_path)
    if plot_dir is not None or gif is not None:
        from controllers import plots

        if plot_dir is not None:
            pre = f"{sc.name}_{args.controller}"
            with writing(plot_dir, "--plot"), busy(f"rendering figures into {plot_dir}", delay_s=0.0) as b:
                written += plots.plot_all(res, plot_dir, prefix=pre, world=sc.world,
                                          progress=lambda f, k, n: b.note(f"{k} figures, last {f.name}"))
                written.append(plots.plot_summary(res, plot_dir / f"{pre}_summary.png",
                                                  title=f"{sc.name} — {args.controller.upper()}: {outcome(res, sc)} "
                                                        f"at {res.t_end:.1f} s", world=sc.world))
                if fhook is not None:
                    from controllers import formation_plots as fp

                    members = getattr(fhook, "members", None)
                    base = plot_dir / pre
                    written.append(fp.plot_snapshots(res, f"{base}_snapshots.png", world=sc.world, members=members,
                                                     title=sc.name))
                    written.append(fp.plot_formation_errors(res, f"{base}_shape_errors.png", members=members))
                    if sc.formation_set:
                        written.append(fp.plot_zeta_height(res, f"{base}_zeta_height.png", title=sc.name))
                b.note(f"{len([w for w in written if w is not None and Path(w).parent == plot_dir])} figures")
        if gif is not None:
            n_frames = min(max(2, args.frames), len(res.times))
            with writing(gif, "--animate"), fraction_callback(f"rendering the animation {gif} ({n_frames} frames)") as f:
                written.append(plots.animate(res, gif, world=sc.world, max_frames=max(2, args.frames),
                                             title=f"{sc.name} ({args.controller.upper()})", progress=f))
    avoid = "" if method == "none" else f" + {method} APF"
    form = "" if fhook is None else f" + {fmode} formation"
    print(f"{sc.name} {args.controller}{avoid}{form}: {describe_run(res, sc)}")
    if fhook is not None:
        from controllers.formation_loop import formation_metrics

        fm = formation_metrics(res, getattr(fhook, "members", None))
        print("formation: " + ", ".join(f"{k} {v}" for k, v in fm.items() if k not in ("status", "reached")))
    if res.status == "stuck":
        for line in diagnose_stuck(res, sc, args.controller):
            print(line)
    report_written([w for w in written if w is not None])
    return 0 if outcome(res, sc) in OK_OUTCOMES else 1
