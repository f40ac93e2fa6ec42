"""The demo pipeline on every bundled scenario, next to ``tvf sim`` (``tvf bench e2e``).

For each scenario (``--case NAME`` selects some):

* **pipeline** — :func:`server.demo.run_demo`: ``tvf router``, ``tvf serve`` (GPMP2), one ``tvf track`` per
  agent as separate processes on loopback, plan first, then drive every leg of the plan (×4 simulated
  time, :data:`DEFAULT_TIME_SCALE`; ×2 for the centre-estimating scenarios, :data:`HEAVY_TIME_SCALE`); the row
  takes the demo's ``summary.json`` figures (``time_scale``, ``tracker_lag_p95_s`` included);
* **simulator** — what ``tvf sim SCENARIO`` runs (:mod:`server.commands.sim`: TSMC, the novel LiDAR APF when
  the map has obstacles, the formation logic chosen by ``--formation auto``), with collisions counted instead
  of stopping the run (``collision=count``), figures from :func:`controllers.formation_loop.formation_metrics`.

Row keys (``--json``): ``scenario``, ``plan_status``, ``plan_time_s``, ``reached``, ``goals_reached``,
``goals_total``, ``collisions``, ``min_clearance_m``, ``formation_rms_m``, ``goal_time_s`` (team time to the
last goal), ``sim_time_s`` / ``wall_time_s`` (the drive's length on the team clock / the wall clock),
``demo_wall_s`` (the whole demo: process start, plan, drive, stop), ``lost_agents``, and the same figures of
``tvf sim`` under ``sim_``: ``sim_reached``, ``sim_status``, ``sim_collisions``, ``sim_min_clearance_m``,
``sim_formation_rms_m``, ``sim_goal_time_s`` (its t_end when the run succeeded: goal reached, or a reference
tracked to its end), ``sim_sim_time_s`` (its
simulated length), ``sim_wall_time_s``; then the comparison ``d_goal_time_rel`` (pipeline / sim − 1),
``d_min_clearance_m``, ``d_formation_rms_m`` (pipeline − sim) and ``close_to_sim`` (within 20 %, 0.05 m,
0.05 m), and ``converged`` = reached with zero collisions (what ``tvf bench`` counts).
"""
from __future__ import annotations

import math
import shutil
import tempfile
import time
from pathlib import Path

__all__ = ["all_cases", "sim_figures", "pipeline_row", "bench", "markdown_table", "TIME_REL_TOL",
           "CLEARANCE_TOL_M", "RMS_TOL_M"]

TIME_REL_TOL = 0.20
"""Pipeline and simulator agree when the time to the last goal differs by at most 20 % ..."""
CLEARANCE_TOL_M = 0.05
"""... the minimum clearance by at most 0.05 m ..."""
RMS_TOL_M = 0.05
"""... and the formation RMS by at most 0.05 m (the issue's thresholds)."""


def all_cases() -> tuple[str, ...]:
    """Every bundled scenario (those with obstacles their map lacks — ``world.unmapped`` or moving ones,
    ``world.moving`` — are replanned: ``tvf demo`` starts the planner with ``--replan`` and the trackers with
    ``--publish-scans``, whose simulated LiDAR and clearance include the moving discs; tvf sim runs its
    replanning hook)."""
    from maps.scenario import list_scenarios

    return tuple(list_scenarios())


def _r(x, nd=4):
    if x is None or (isinstance(x, float) and not math.isfinite(x)):
        return None
    return round(float(x), nd)


def sim_figures(name: str, *, dt: float | None = None, seed: int | None = None) -> dict:
    """``tvf sim NAME``'s run (module docstring) as ``sim_*`` figures."""
    from controllers.formation_loop import formation_metrics, wants_formation_hook
    from controllers.simulate import simulation_from_scenario
    from maps.scenario import load_scenario

    sc = load_scenario(name)
    has_obst = sc.has_obstacles  # static or moving
    method = "novel" if has_obst and any(a.is_ground for a in sc.agents) else "none"
    fmode = "off"
    if wants_formation_hook(sc):
        from server.compose import plans_leaders

        fmode = "planned" if plans_leaders(sc) else "supervised"
    fhook = None
    if fmode == "supervised":
        from controllers.formation_loop import formation_hook_from_scenario

        fhook = formation_hook_from_scenario(sc, seed=seed or 0)
    elif fmode == "planned" and sc.discovers:
        from server.experiments.replan import replanning_hook

        fhook, _ = replanning_hook(sc)
    elif fmode == "planned":
        from server.sim_hooks import planned_hook

        fhook, _ = planned_hook(sc)
    avoid = None
    if method != "none":
        from controllers.apf import apf_from_scenario

        avoid = apf_from_scenario(sc, method)
    over = {"collision": "count"}
    if dt is not None:
        over["dt"] = dt
    sim = simulation_from_scenario(sc, "tsmc", seed=seed, sim_overrides=over, avoidance=avoid, formation=fhook)
    res = sim.run()
    fm = formation_metrics(res, getattr(fhook, "members", None))
    reached = bool(res.ok)
    return {"sim_formation": fmode, "sim_apf": method, "sim_reached": reached, "sim_status": res.status,
            "sim_collisions": int(fm["collisions"]), "sim_min_clearance_m": fm["min_clearance_m"],
            "sim_formation_rms_m": fm["formation_rms_m"],
            "sim_goal_time_s": _r(res.t_end, 2) if reached else None,
            "sim_sim_time_s": _r(res.t_end, 2), "sim_wall_time_s": _r(res.wall_time_s, 2), "sim_dt_s": res.dt}


def pipeline_row(name: str, out_dir: Path, *, time_scale: float = 8.0, plot: bool = False) -> dict:
    """The demo on ``name`` (module docstring), its figures as a row."""
    from server.demo import DemoConfig, run_demo

    res = run_demo(DemoConfig(out=out_dir, scenario=name, time_scale=time_scale, plot=plot, verbose=False))
    s = res.summary
    return {"scenario": name, "plan_status": s.get("plan_status"), "plan_time_s": _r(s.get("plan_time_s"), 3),
            "reached": bool(s.get("reached")), "goals_reached": s.get("goals_reached", 0),
            "goals_total": s.get("goals_total", 0), "collisions": s.get("collisions"),
            "min_clearance_m": s.get("min_clearance_m"), "formation_rms_m": s.get("formation_rms_m"),
            "goal_time_s": s.get("time_s"), "sim_time_s": s.get("drive_time_s"), "wall_time_s": s.get("drive_wall_s"),
            "demo_wall_s": s.get("wall_time_s"), "planned_duration_s": _r(s.get("planned_duration_s"), 2),
            "lost_agents": s.get("lost_agents", []), "error": s.get("error"), "time_scale": time_scale,
            "tracker_lag_p95_s": (s.get("tracker_lag_s") or {}).get("p95"),
            "_summary": s}


def compare(row: dict) -> dict:
    """Pipeline − simulator differences and ``close_to_sim`` (module docstring)."""
    g, sg = row.get("goal_time_s"), row.get("sim_goal_time_s")
    c, sc = row.get("min_clearance_m"), row.get("sim_min_clearance_m")
    f, sf = row.get("formation_rms_m"), row.get("sim_formation_rms_m")
    out = {"d_goal_time_rel": _r(g / sg - 1.0, 3) if g is not None and sg else None,
           "d_min_clearance_m": _r(c - sc) if c is not None and sc is not None else None,
           "d_formation_rms_m": _r(f - sf) if f is not None and sf is not None else None}
    ok = [out["d_goal_time_rel"] is not None and abs(out["d_goal_time_rel"]) <= TIME_REL_TOL,
          out["d_min_clearance_m"] is not None and abs(out["d_min_clearance_m"]) <= CLEARANCE_TOL_M,
          out["d_formation_rms_m"] is not None and abs(out["d_formation_rms_m"]) <= RMS_TOL_M]
    out["close_to_sim"] = all(ok)
    return out


def markdown_table(rows: list[dict]) -> str:
    head = ["scenario", "plan", "plan [s]", "reached", "goals", "collisions", "to last goal [s]", "drive sim / wall [s]",
            "min clearance [m]", "formation RMS [m]", "tvf sim: reached", "collisions", "to goal [s]",
            "min clearance [m]", "formation RMS [m]", "close"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]

    def f(x, fmt):
        return "–" if x is None else format(x, fmt)

    for r in rows:
        yes = lambda v: "–" if v is None else ("yes" if v else "**no**")  # noqa: E731
        lines.append("| " + " | ".join([
            r["scenario"], str(r.get("plan_status")), f(r.get("plan_time_s"), ".2f"), yes(r.get("reached")),
            f"{r.get('goals_reached', 0)}/{r.get('goals_total', 0)}", f(r.get("collisions"), "d"),
            f(r.get("goal_time_s"), ".1f"), f"{f(r.get('sim_time_s'), '.0f')} / {f(r.get('wall_time_s'), '.1f')}",
            f(r.get("min_clearance_m"), ".3f"), f(r.get("formation_rms_m"), ".3f"), yes(r.get("sim_reached")),
            f(r.get("sim_collisions"), "d"), f(r.get("sim_goal_time_s"), ".1f"), f(r.get("sim_min_clearance_m"), ".3f"),
            f(r.get("sim_formation_rms_m"), ".3f"), "–" if "close_to_sim" not in r else ("yes" if r["close_to_sim"] else "no")])
            + " |")
    return "\n".join(lines) + "\n"


DEFAULT_TIME_SCALE = 4.0
"""[1] simulated seconds per wall second of the suite's demos: half the demo's ×8, so that six trackers and
their LiDAR keep up with the team clock on a shared two-core machine (at ×8 a starved tracker falls seconds
behind and its neighbours see it stale, which the simulator never does)."""
HEAVY_TIME_SCALE = 2.0
"""[1] the time scale of scenarios whose trackers also estimate the formation centre (``delay_max`` in the
formation section: ch5_decentralised, map_arena5): four supervised replicas with centre estimation and LiDAR need
about 60 % of the two cores at ×4, and with any other load they lag the team clock and the followers stall at the
gap (2 of 2 full-suite runs at ×4 missed map_arena5's second goal; 8 of 8 single runs reached it)."""


def time_scale_for(name: str, default: float = DEFAULT_TIME_SCALE) -> float:
    """The suite's time scale for one scenario (:data:`HEAVY_TIME_SCALE` for the centre-estimating ones)."""
    from maps.scenario import load_scenario

    heavy = "delay_max" in load_scenario(name).section("formation")
    return min(default, HEAVY_TIME_SCALE) if heavy else default


def bench(*, cases=None, plot_dir=None, progress=None, seed: int = 0, time_scale: float = DEFAULT_TIME_SCALE,
          sim: bool = True, log=None) -> dict:
    """Run the suite; returns ``{"rows", "markdown"}``.  ``plot_dir`` keeps every demo's output folder
    (``<plot_dir>/<scenario>/``: summary.json, trajectory.json, paths.png, logs/); without it the demos run in a
    temporary folder that is removed.  ``progress(label, fraction)`` (default: plain lines on stderr); ``log(line)`` (default: stderr)
    gets one line per finished scenario."""
    import sys

    names = tuple(cases) if cases else all_cases()
    known = set(all_cases())
    bad = [c for c in names if c not in known]
    if bad:
        raise ValueError(f"unknown scenario(s) {', '.join(bad)}; bundled: {', '.join(sorted(known))}")
    say = log if log is not None else (lambda line: print(line, file=sys.stderr, flush=True))
    from server.commands.progress import suite_progress

    progress = suite_progress(progress, "e2e")
    keep = plot_dir is not None
    root = Path(plot_dir) if keep else Path(tempfile.mkdtemp(prefix="tvf_e2e_"))
    rows = []
    t_start = time.perf_counter()
    try:
        for i, name in enumerate(names):
            progress(f"{name} pipeline ({i + 1}/{len(names)})", i / len(names))
            row = pipeline_row(name, root / name, time_scale=time_scale_for(name, time_scale), plot=keep)
            if sim:
                progress(f"{name} tvf sim ({i + 1}/{len(names)})", (i + 0.5) / len(names))
                try:
                    row.update(sim_figures(name, seed=seed or None))
                except Exception as exc:  # a simulator failure is a finding of the row, not the end of the suite
                    row["sim_error"] = f"{type(exc).__name__}: {exc}"
                row.update(compare(row))
            row["converged"] = bool(row["reached"] and row["collisions"] == 0)
            row.pop("_summary", None)
            rows.append(row)
            say(f"e2e {i + 1}/{len(names)} {name}: plan {row['plan_status']}, "
                f"{'reached' if row['reached'] else 'NOT reached'} (goals {row['goals_reached']}/{row['goals_total']}), "
                f"collisions {row['collisions']}, goal at {row['goal_time_s']} s"
                + (f"; tvf sim: {'reached' if row.get('sim_reached') else 'not reached'}, goal at "
                   f"{row.get('sim_goal_time_s')} s" if sim else "")
                + f"  [{time.perf_counter() - t_start:.0f} s]")
        progress("e2e", 1.0)
    finally:
        if not keep:
            shutil.rmtree(root, ignore_errors=True)
    ok = sum(1 for r in rows if r["converged"])
    close = sum(1 for r in rows if r.get("close_to_sim"))
    md = ("## End to end: the demo pipeline on every bundled scenario, next to `tvf sim`\n\n"
          f"`tvf bench e2e`: `tvf router`, `tvf serve` (GPMP2) and one `tvf track` per agent as processes on "
          f"loopback, plan first, then drive every leg (simulated time ×{time_scale:g}, "
          f"×{min(time_scale, HEAVY_TIME_SCALE):g} for the scenarios whose trackers also estimate the formation centre: "
          "ch5_decentralised, map_arena5); `tvf sim` with the same "
          "controllers and formation logic `--formation auto` chooses, collisions counted. "
          f"{ok}/{len(rows)} reached with zero collisions; {close}/{len(rows)} within 20 % time to the last goal, "
          "0.05 m minimum clearance and 0.05 m formation RMS of `tvf sim`.\n\n" + markdown_table(rows))
    return {"rows": rows, "markdown": md}
