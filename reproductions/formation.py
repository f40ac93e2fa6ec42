"""Chapters 5–6 reproduced in closed loop: time-varying formations on the simulator (`tvf bench formation`).

Every scenario runs the TSMC formation controllers of :mod:`controllers.simulate`
with the novel LiDAR APF on the 2WMRs (:mod:`controllers.apf`, 5 Hz scans) and
a formation hook (:mod:`controllers.formation_loop`):

* **supervised** scenarios (``ch5_gap``, ``ch5_three_goals``, ``ch5_three_goals_hex``,
  ``ch5_decentralised``, ``ch6_tri_line``, ``ch6_hetero``, ``ch6_circle``):
  :func:`controllers.formation_loop.formation_hook_from_scenario` — leader selection at the
  start and at every goal, shaping through gaps (Chapter 5) or the continuously variable
  formation (Chapter 6), a virtual leader driven to the goals (or the scenario's own
  reference), the decentralised centre estimate for ``ch5_decentralised`` (its formation
  section sets ``delay_max``), the quadrotor of ``ch6_hetero`` over the ground team's centre
  with its height from ζ;
* **planned** scenarios (``ch5_gp_case1..3``, Figs 5.12–5.19): the server composes planner and
  controllers — the caller's ``planned_hook(scenario, planner_overrides)`` (``tvf bench formation``:
  :func:`server.sim_hooks.planned_hook`, :func:`server.planning.plan_scenario`) plans the leader slots with
  GPMP2 and the formation factor (E-CARGO role assignment), then
  :class:`controllers.formation_loop.PlannedLeadersFormation` pins each leader to its own
  trajectory and lets the followers keep the square with the TSMC, their offsets following
  the planned leaders' spacing (:func:`controllers.formation_loop.leader_shaped_offsets`).
  The APF stays on for everyone: the planned paths keep their clearance, so it only acts near
  obstacles.

Rows (:func:`run_scenario`): ``scenario``, ``kind``, ``reached``, ``status``, ``collisions``
(agent–obstacle and agent–agent, with the body radii), ``time_s``, ``formation_rms_m``
(:func:`controllers.formation_loop.formation_metrics`: RMS shape error after the forming phase),
``formed_at_s``, ``min_agent_distance_m`` (centre to centre), ``min_agent_gap_m`` (surface to
surface), ``min_clearance_m``, ``leader_changes``, ``leader_selections``, plus per kind:
``min_scale`` (smallest leader-edge scale s_f), ``zeta_min``, ``height_min_m`` / ``height_max_m``
(quadrotor), ``centre_error_max_m`` (decentralised estimate vs the true centre after 10 s),
``plan_status`` / ``plan_time_s`` (GP cases), ``wall_time_s`` and ``speedup`` (simulated / wall time), and
``converged`` = reached with zero collisions (the success flag ``tvf bench`` counts).

``fast=True`` (tests, ``tvf bench formation --quick``) runs with ``dt = 0.05 s`` instead of the scenario's 0.02 s.

The planned scenarios need ``planned_hook`` (:func:`build_run`, :func:`run_scenario`, :func:`bench`): this
package does not import the service layer; :mod:`server.experiments.formation` binds the service's planner.
"""
from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from controllers.apf import apf_from_scenario
from controllers.formation_loop import formation_hook_from_scenario, formation_metrics
from controllers.simulate import simulation_from_scenario
from maps.scenario import load_scenario

__all__ = ["CASES", "GP_CASES", "FAST_DT", "build_run", "run_scenario", "bench", "markdown_table",
           "write_figures"]

CASES = ("ch5_gap", "ch5_three_goals", "ch5_three_goals_hex", "ch5_decentralised", "ch5_gp_case1", "ch5_gp_case2",
         "ch5_gp_case3", "ch6_tri_line", "ch6_hetero", "ch6_circle")
GP_CASES = ("ch5_gp_case1", "ch5_gp_case2", "ch5_gp_case3")
FAST_DT = 0.05
"""[s] control step of the fast configuration (tests): 2.5× the scenarios' 0.02 s, still 4 steps per scan."""
THESIS = {  # what the thesis shows for each scenario (qualitative: it prints no numbers for these runs)
    "ch5_gap": "square shrinks to pass the 0.9 m gap, expands after (Fig 5.8)",
    "ch5_three_goals": "leaders re-selected at each of the three goals (Fig 5.9)",
    "ch5_three_goals_hex": "the same with six agents in a hexagon (Fig 5.10)",
    "ch5_decentralised": "centre estimated under delays; gap, then an obstacle on the left (Fig 5.23)",
    "ch5_gp_case1": "GP leaders shrink through the gap, widen around the block (Figs 5.12–5.15)",
    "ch5_gp_case2": "both leaders shift down past the block (Figs 5.16–5.17)",
    "ch5_gp_case3": "leaders pass on both sides of the block (Figs 5.18–5.19)",
    "ch6_tri_line": "triangle ↔ line through gaps of 1.0 m and 0.7 m (Figs 6.1–6.3)",
    "ch6_hetero": "ζ ≈ 0.5 in gap 1, full line in gap 2; quadrotor height follows ζ (Figs 6.5–6.9)",
    "ch6_circle": "narrows between two obstacles on a circle; one outer obstacle moves two agents only (Fig 6.4)",
}


def build_run(name: str, *, fast: bool = False, dt: float | None = None, seed: int = 0, apf: bool = True,
              sim_overrides: dict | None = None, controller_overrides: dict | None = None, loop=None,
              planner_overrides: dict | None = None, planned_hook=None):
    """``(simulation, hook, info)`` for one scenario (module docstring); ``dt`` overrides the step.
    ``planned_hook(scenario, planner_overrides) -> (hook, info)``: plans the leaders of a planned scenario
    (:data:`GP_CASES`; e.g. :func:`server.sim_hooks.planned_hook`)."""
    sc = load_scenario(name)
    info: dict = {"scenario": sc.name}
    if sc.name in GP_CASES:
        if planned_hook is None:
            raise ValueError(f"formation case {sc.name!r} plans its leaders: pass planned_hook= (a function "
                             "(scenario, planner_overrides) -> (hook, info), e.g. server.sim_hooks.planned_hook; "
                             "`tvf bench formation` and server.experiments.formation pass it)")
        hook, extra = planned_hook(sc, planner_overrides)
        info.update(kind="planned", **extra)
    else:
        hook = formation_hook_from_scenario(sc, loop=loop, seed=seed)
        kind = "variable" if hook.set is not None else "shaping"
        info["kind"] = ("decentralised " + kind) if hook.decentralised else kind
    over = dict(sim_overrides or {})
    if fast and dt is None:
        dt = FAST_DT
    if dt is not None:
        over["dt"] = dt
    over.setdefault("collision", "count")  # report every collision (the row must show zero)
    av = apf_from_scenario(sc, "novel") if apf else None
    sim = simulation_from_scenario(sc, "tsmc", seed=seed, sim_overrides=over, controller_overrides=controller_overrides,
                                   avoidance=av, formation=hook)
    info["scenario_obj"] = sc
    return sim, hook, info


def _r(x, nd=4):
    if x is None or (isinstance(x, float) and not math.isfinite(x)):
        return None
    return round(float(x), nd)


def run_scenario(name: str, *, fast: bool = False, dt: float | None = None, seed: int = 0, progress=None,
                 **kwargs) -> tuple:
    """Run one scenario; returns ``(SimResult, row)``."""
    sim, hook, info = build_run(name, fast=fast, dt=dt, seed=seed, **kwargs)
    res = sim.run(progress=progress)
    members = getattr(hook, "members", None)
    if members is None:  # planned: every agent is a member
        members = np.arange(len(res.ids))
    row = {"scenario": info["scenario"], "kind": info["kind"]}
    row.update(formation_metrics(res, members))
    row["converged"] = bool(row["reached"] and row["collisions"] == 0)  # the success flag `tvf bench` counts
    rep = res.formation or {}
    tr = rep.get("trace", {})
    if "scale" in tr:
        row["min_scale"] = _r(min(tr["scale"]))
    if tr.get("zeta_total"):
        z = [v for v in tr["zeta_total"] if v is not None]
        row["zeta_min"] = _r(min(z)) if z else None
    if rep.get("kind") == "planned_leaders":
        row["min_scale"] = _r(rep.get("min_lateral_scale"))
    q = [i for i, t in enumerate(res.types) if t == "crazyflie"]
    if q:
        row["height_min_m"] = _r(float(res.z[:, q].min()), 3)
        row["height_max_m"] = _r(float(res.z[:, q].max()), 3)
        row["peak_tilt_deg"] = _r(res.metrics.peak_tilt_deg, 3)
    if rep.get("decentralised"):
        row["centre_error_max_m"] = _r(rep.get("centre_error_max_after_10s_m"))
    for k in ("plan_status", "plan_time_s", "plan_min_clearance_m"):
        if k in info:
            row[k] = info[k]
    row["leaders"] = [e["leaders"] for e in rep.get("leader_events", [])]
    row["dt_s"] = res.dt
    row["wall_time_s"] = _r(res.wall_time_s, 3)
    row["speedup"] = _r(res.t_end / res.wall_time_s if res.wall_time_s > 0 else None, 1)
    row["_scenario"] = info["scenario_obj"]
    row["_members"] = members
    return res, row


def markdown_table(rows: list[dict]) -> str:
    head = ["scenario", "kind", "reached", "collisions", "time [s]", "formation RMS [m]", "formed at [s]",
            "min agent dist [m]", "min clearance [m]", "leader changes", "min s_f / ζ", "notes"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    f = lambda x, fmt: "–" if x is None else format(x, fmt)  # noqa: E731
    for r in rows:
        notes = []
        if r.get("height_min_m") is not None:
            notes.append(f"quadrotor z {r['height_min_m']:.2f}–{r['height_max_m']:.2f} m, tilt ≤ {r['peak_tilt_deg']:.1f}°")
        if r.get("centre_error_max_m") is not None:
            notes.append(f"centre estimate within {100 * r['centre_error_max_m']:.1f} cm after 10 s")
        if r.get("plan_status") is not None:
            notes.append(f"plan {r['plan_status']} in {r['plan_time_s']:.2f} s")
        if r.get("leaders"):
            notes.append("leaders " + " → ".join("+".join(ls) for ls in r["leaders"]))
        if r.get("status") not in ("goal", None) and not r.get("reached"):
            notes.append(f"status {r['status']}")
        shape = r.get("zeta_min") if r.get("zeta_min") is not None else r.get("min_scale")
        shape_s = ("ζ " if r.get("zeta_min") is not None else "s_f ") + f(shape, ".2f") if shape is not None else "–"
        lines.append("| " + " | ".join([
            r["scenario"], r["kind"], "yes" if r["reached"] else "**no**", str(r["collisions"]), f(r["time_s"], ".1f"),
            f(r["formation_rms_m"], ".3f"), f(r.get("formed_at_s"), ".1f"), f(r["min_agent_distance_m"], ".3f"),
            f(r["min_clearance_m"], ".3f"), str(r["leader_changes"]), shape_s, "; ".join(notes)]) + " |")
    return "\n".join(lines) + "\n"


def write_figures(res, row, plot_dir) -> list[Path]:
    from controllers import formation_plots as fp

    d = Path(plot_dir)
    d.mkdir(parents=True, exist_ok=True)
    sc, name = row["_scenario"], row["scenario"]
    members = row["_members"]
    files = [fp.plot_snapshots(res, d / f"{name}_snapshots.png", world=sc.world, members=members,
                               title=f"{name}: {THESIS.get(name, '')}"),
             fp.plot_formation_errors(res, d / f"{name}_errors.png", members=members, title=f"{name}: shape error")]
    if row.get("zeta_min") is not None or row.get("height_min_m") is not None:
        files.append(fp.plot_zeta_height(res, d / f"{name}_zeta_height.png", title=f"{name}: ζ, W and height"))
    return files


def bench(*, cases=None, seed: int = 0, plot_dir=None, overrides: dict | None = None, progress=None,
          fast: bool = False, planned_hook=None) -> dict:
    """Run the suite; returns ``{"rows": [...], "markdown": str, "results": {name: SimResult}}``.

    ``overrides`` are controller parameters for every run; ``progress(label, fraction)`` (label: the scenario,
    fraction: of the suite; default: none, :mod:`reproductions.progress`); ``planned_hook``: see
    :func:`build_run` (needed by the planned cases);
    ``plot_dir`` gets per scenario ``<name>_snapshots.png``, ``<name>_errors.png`` and, for the
    continuously variable formation, ``<name>_zeta_height.png``.
    """
    cases = tuple(cases) if cases else CASES
    bad = [c for c in cases if c not in CASES]
    if bad:
        raise ValueError(f"unknown formation case(s) {', '.join(bad)}; cases: {', '.join(CASES)}")
    from .progress import suite_hook

    progress = suite_hook(progress)
    rows, results = [], {}
    for k, name in enumerate(cases):
        label = f"{name} ({k + 1}/{len(cases)})"
        progress(label, k / len(cases))  # before the set-up (a planned case plans its leaders first)
        cb = (lambda fr, label=label, k=k: progress(label, min((k + fr) / len(cases), 0.999)))
        res, row = run_scenario(name, fast=fast, seed=seed, progress=cb, controller_overrides=overrides,
                                planned_hook=planned_hook)
        results[name] = res
        if plot_dir is not None:
            write_figures(res, row, plot_dir)
        rows.append(row)
    progress("formation", 1.0)
    ok = sum(1 for r in rows if r["reached"] and r["collisions"] == 0)
    md = ("## Chapters 5–6: time-varying formation in closed loop\n\n"
          "TSMC + novel LiDAR APF (5 Hz) on every 2WMR; formation hook: leader selection, gap shaping / "
          "continuously variable formation, virtual leader (or the scenario's reference); GP cases: GPMP2 "
          "leaders with the formation factor, followers on leader-shaped offsets. Formation RMS = RMS shape "
          "error |x_i − x̄ − δ_i(t)| after the forming phase (every member within 0.15 m of its slot). "
          f"{ok}/{len(rows)} reached with zero collisions.\n\n" + markdown_table(rows))
    for r in rows:
        r.pop("_scenario", None)
        r.pop("_members", None)
    return {"rows": rows, "markdown": md, "results": results}
