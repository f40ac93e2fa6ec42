"""Incremental (iSAM2) vs batch replanning of a 2-leader plan when the map changes (planner.replan, issue 16).

Cases: a 0.6 m box dropped on one leader's straight route (incremental), the planned gap of a wall closed
with another one opened (the old route is blocked: rerouted), and a box on the route of two leaders 0.35 m apart
(every separation hinge within reach: the separation terms' share of a replan).
Batch = ``planner.plan`` from the same switch states on the new map (what the fallback runs), in the same run.
"""
from __future__ import annotations

import dataclasses
import datetime as _dt
import statistics
import time

import numpy as np

from maps import Rectangle, World
from planner import PlanAgent, PlannerParams, PlanProblem, plan
from planner.replan import REANCHOR_FRACTION, IncrementalPlanner

REPS = 5
REANCHOR_REPS = 10


def _two_leaders(sdf, spacing: float = 1.0) -> PlanProblem:
    ag = (PlanAgent(id="L1", start=[1.0, 3.0 + spacing / 2], goal=[9.0, 3.0 + spacing / 2]),
          PlanAgent(id="L2", start=[1.0, 3.0 - spacing / 2], goal=[9.0, 3.0 - spacing / 2]))
    return PlanProblem(sdf=sdf, agents=ag, formation={("L1", "L2"): [0.0, spacing]}, params=PlannerParams())


def _cases():
    open_sdf = World(bounds=(0, 0, 10, 6)).sdf(0.05)
    box = World(bounds=(0, 0, 10, 6), primitives=(Rectangle(center=[6.0, 3.7], size=[0.6, 0.6]),)).sdf(0.05)
    gap = World(bounds=(0, 0, 10, 6), primitives=(Rectangle(center=[4.0, 1.1], size=[0.4, 2.2]),
                                                  Rectangle(center=[4.0, 4.9], size=[0.4, 2.2]))).sdf(0.05)
    closed = World(bounds=(0, 0, 10, 6), primitives=(Rectangle(center=[4.0, 3.6], size=[0.4, 4.8]),
                                                     Rectangle(center=[4.0, 0.1], size=[0.4, 0.2]))).sdf(0.05)
    yield "box on the route", _two_leaders(open_sdf), box, [[5.7, 3.4, 6.3, 4.0]], 0.25
    yield "gap closed, another open", _two_leaders(gap, 0.6), closed, None, 0.15
    # leaders 0.35 m apart: every separation window within reach (49 separation hinges)
    close = World(bounds=(0, 0, 10, 6), primitives=(Rectangle(center=[6.0, 3.45], size=[0.5, 0.5]),)).sdf(0.05)
    yield "close pair (0.35 m apart), box on the route", _two_leaders(open_sdf, 0.35), close, [[5.75, 3.2, 6.25, 3.7]], 0.25


def closed_loop() -> str:
    """`tvf bench replan`'s table: the bundled replan_* scenarios in tvf sim's closed loop (TSMC + novel APF)."""
    from server.experiments.replan import bench

    out = bench(progress=lambda label, frac: None)
    return out["markdown"]


def _column(A: int, N: int):
    """(problem, its plan, middle leader's y): A leaders in a column (formation chain) from x = 1 to 19 m in an
    open 20 m x 8 m world, N supports over 120 s."""
    sdf0 = World(bounds=(0, 0, 20, 8)).sdf(0.05)
    ys = np.linspace(1.0, 7.0, A)
    ag = tuple(PlanAgent(id=f"L{i}", start=[1.0, y], goal=[19.0, y]) for i, y in enumerate(ys))
    form = {(f"L{i}", f"L{i + 1}"): [0.0, ys[i] - ys[i + 1]] for i in range(A - 1)}
    prob = PlanProblem(sdf=sdf0, agents=ag, formation=form, params=PlannerParams(n_support=N, total_time=120.0))
    return prob, plan(prob), float(ys[A // 2])


def scaling() -> str:
    """Incremental vs batch as the team and horizon grow: A leaders in a column (formation chain), N supports,
    a box dropped on the middle leader's route, switch at 30 s of 120 s."""
    rows = []
    for A, N in ((2, 50), (6, 100), (8, 200)):
        prob, r, yb = _column(A, N)
        sdf1 = World(bounds=(0, 0, 20, 8), primitives=(Rectangle(center=[12.0, yb + 0.2], size=[0.6, 0.6]),)).sdf(0.05)
        ti, tb, out = [], [], None
        for _ in range(3):
            ip = IncrementalPlanner(prob, r)
            t0 = time.perf_counter()
            out = ip.replan(sdf1, t_switch=30.0, regions=[[11.7, yb - 0.1, 12.3, yb + 0.5]], fallback=False)
            ti.append(time.perf_counter() - t0)
            k = out.k_switch
            agents = tuple(dataclasses.replace(a, start=r.trajectories[a.id].states[k, :2],
                                               start_velocity=r.trajectories[a.id].states[k, 2:]) for a in prob.agents)
            sub = dataclasses.replace(prob, sdf=sdf1, agents=agents, params=dataclasses.replace(
                prob.params, time_scaling=False, total_time=120.0 - out.t_switch))
            t0 = time.perf_counter()
            plan(sub)
            tb.append(time.perf_counter() - t0)
        mi, mb = statistics.median(ti), statistics.median(tb)
        rows.append(f"| {A} | {N} | {out.status.value} | {out.updates} | {out.terms_relinearized} / {out.updates * A * (N - 1)} "
                    f"| {out.reeliminated} / {out.updates * out.variables} "
                    f"| {mi * 1e3:.1f} | {mb * 1e3:.1f} | {mi / mb:.2f} |")
    return ("| leaders | supports | status | iSAM2 updates | hinge terms relinearised / (updates × intervals) | "
            "variables re-eliminated / (updates × variables) | replan [ms] | batch plan() [ms] | ratio |\n"
            "|---|---|---|---|---|---|---|---|---|\n" + "\n".join(rows) + "\n")


def reanchor() -> str:
    """A second replan after the graph started anew from the first one's switch (planner.replan
    ``_reanchor``) vs the same second replan on the whole graph: 6 leaders, 100 supports over 120 s, a box at 40 s,
    a second one at 75 s; median of REANCHOR_REPS, the two variants interleaved."""
    prob, r, yb = _column(6, 100)
    b1, b2 = (Rectangle(center=[x, yb + 0.2], size=[0.6, 0.6]) for x in (9.5, 15.0))
    sdf1 = World(bounds=(0, 0, 20, 8), primitives=(b1,)).sdf(0.05)
    sdf2 = World(bounds=(0, 0, 20, 8), primitives=(b1, b2)).sdf(0.05)
    variants = (("graph from the first switch on", REANCHOR_FRACTION), ("whole graph (no re-anchoring)", 2.0))
    times, last = {v: [] for v, _ in variants}, {}
    for rep in range(REANCHOR_REPS):  # the two variants interleaved, alternating which goes first
        for label, frac in (variants if rep % 2 == 0 else variants[::-1]):
            ip = IncrementalPlanner(prob, r, reanchor_fraction=frac)
            ip.replan(sdf1, t_switch=40.0, regions=[[9.2, yb - 0.1, 9.8, yb + 0.5]], fallback=False)
            ip.prepare()
            o2 = ip.replan(sdf2, t_switch=75.0, regions=[[14.7, yb - 0.1, 15.3, yb + 0.5]], fallback=False)
            times[label].append(o2.time_s)
            last[label] = o2
    rows = [(label, str(last[label].status.value), str(last[label].variables), str(last[label].updates),
             f"{1e3 * statistics.median(times[label]):.1f}", f"{last[label].min_clearance_m:.3f}",
             f"{last[label].switch_error_m:.1e}") for label, _ in variants]
    ratio = float(rows[0][4]) / float(rows[1][4])
    return ("| second replan on | status | support states | iSAM2 updates | replan median [ms] | min clearance [m] | "
            "switch error [m] |\n|---|---|---|---|---|---|---|\n" + "\n".join("| " + " | ".join(x) + " |" for x in rows)
            + f"\n\nRe-anchored / whole graph: {ratio:.2f}.\n")


def run() -> str:
    loop = closed_loop()
    scale = scaling()
    anchor = reanchor()
    rows = []
    for name, prob, sdf1, regions, frac in _cases():
        r = plan(prob)
        inc, bat, last = [], [], None
        for _ in range(REPS):
            ip = IncrementalPlanner(prob, r)
            out = ip.replan(sdf1, t_switch=frac * r.total_time_s, regions=regions, max_updates=15)
            inc.append(out.time_s)
            last = out
            k = out.k_switch
            agents = tuple(dataclasses.replace(ag, start=r.trajectories[ag.id].states[k, :2],
                                               start_velocity=r.trajectories[ag.id].states[k, 2:]) for ag in prob.agents)
            sub = dataclasses.replace(prob, sdf=sdf1, agents=agents,
                                      params=dataclasses.replace(prob.params, time_scaling=False))
            t0 = time.perf_counter()
            plan(sub)
            bat.append(time.perf_counter() - t0)
        mi, mb = statistics.median(inc), statistics.median(bat)
        rows.append((name, last.mode, str(last.status.value if hasattr(last.status, "value") else last.status),
                     f"{mi * 1e3:.1f}", f"{mb * 1e3:.1f}", f"{mi / mb:.2f}", str(last.updates),
                     f"{last.terms_relinearized}", f"{last.reeliminated}/{last.updates * last.variables}",
                     str(last.factors_replaced),
                     f"{last.min_clearance_m:.3f}", f"{last.switch_error_m:.1e} / {last.switch_error_m_s:.1e}"))
    head = ("| case | mode | status | replan median [ms] | batch plan() median [ms] | ratio | iSAM2 updates | "
            "hinge terms relinearised | variables re-eliminated / (updates × variables) | obstacle factors made | "
            "min clearance [m] | switch error [m / m/s] |")
    sep = "|" + "---|" * 12
    body = "\n".join("| " + " | ".join(r) + " |" for r in rows) + (
        "\n\nScaling (median of 3): the hinges are evaluated for the whole team in one numpy pass and only the "
        "terms whose states moved (or that turned active) are linearised anew and handed to iSAM2 as linear "
        "factors (planner.hinge_terms); iSAM2 re-eliminates only the cliques above them.  The formation factor "
        "couples every leader, so a detour of one still moves all of them; the share of the graph re-eliminated "
        "per update falls as the team and horizon grow.\n\n"
        + scale + "\nThe past dropped (median of " + str(REANCHOR_REPS) + ", the two interleaved): after an incremental replan whose switch lies past a quarter "
        "of the graph, the graph starts anew from the switch, built off the latency path (`prepare()`, which the "
        "service and `tvf bench replan` call once the new trajectories are out): later replans no longer carry the "
        "past's variables.\n\n" + anchor)
    when = _dt.datetime.now(_dt.timezone.utc).strftime("%Y-%m-%d %H:%M UTC")
    return ("## Incremental replanning (iSAM2) vs batch\n\n"
            f"_Measured {when} (`bench.run --only bench_replan`); absolute times move with this shared machine's "
            "load from run to run (the batch plan() columns show it), the ratios are taken within one run._\n\n"
            "Closed loop (`tvf bench replan`): each replan_* scenario has obstacles the planner's map lacks; the "
            "team's LiDAR scans feed a live map (maps.live_map), triggers ask for a replan, iSAM2 replans the "
            "leaders; when the old route is blocked (the incremental solution stays in collision, or the remaining "
            "path crosses a large obstacle) it reroutes: the global route from the switch seeds Gauss–Newton on the plan "
            "from the switch (banded solves in numpy, its iSAM2 graph built after; `rerouted`); the batch planner only when "
            "that fails too (`replans (batch fallbacks)`). "
            "Latency: wall time from the scan step that revealed the obstacle to the new trajectories in the loop. "
            "incremental / batch: the replan's time over a planner.plan from the same switch states on the same "
            "field, same run.  replan_two_goals is a goal sequence (leaders re-selected at the first goal, the box "
            "on the second leg): it is replanned leg by leg (planner.sequence_replan), and its batch figure is "
            "planner.plan on every leg the replan changed.  replan_person: the person is tracked from the returns "
            "no map explains (maps.mover_tracker) and every replan carries its prediction (space-time hinges); its "
            "batch figure is planner.plan with the same predictions.\n\n"
            + loop + "\n"
            f"Replanner alone (planner.replan on fixed fields): `bench/bench_replan.py`, {REPS} repetitions each, 2 leaders, 50 support states, 5 cm SDF. The replan "
            "time includes the dense check; for the fallback case it includes the failed incremental attempt and "
            "the batch plan.\n\n" + head + "\n" + sep + "\n" + body + "\n\n")


if __name__ == "__main__":
    print(run())
