"""GPMP2 planner speed: batched vs naive factors, scaling in support states and agents, memory.

Problem: the bundled ``ch5_gp_case1`` as ``tvf plan`` builds it (2 leaders,
50 support states, 5 interpolated checks per interval, formation factor,
separation, speed limits, 45 s horizon).  Times are ``planner.plan()``
end to end (graph build + optimisation + dense check), wall-clock medians;
CPU-time medians are given too because the benchmark machine is shared.
Per-iteration time is the median over iterations of the time between
progress callbacks.
"""
from __future__ import annotations

import dataclasses
import resource
import statistics
import time
import tracemalloc

import numpy as np

from bench.timing import fmt_time, md_table

SCENARIO = "ch5_gp_case1"


def _problem(**overrides):
    from maps.scenario import load_scenario
    from server.planning import build_problem

    return build_problem(load_scenario(SCENARIO), overrides=overrides or None).problem


def _timed_plan(problem):
    from planner import plan

    ticks = []
    t0, c0 = time.perf_counter(), time.process_time()
    r = plan(problem, progress=lambda p: ticks.append(time.perf_counter()))
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    per_iter = statistics.median(np.diff(ticks)) if len(ticks) > 2 else (wall / max(r.iterations, 1))
    return r, wall, cpu, per_iter


def _medians(problem, repeat: int):
    _timed_plan(problem)  # warm-up
    runs = [_timed_plan(problem) for _ in range(repeat)]
    r = runs[-1][0]
    return r, statistics.median(x[1] for x in runs), statistics.median(x[2] for x in runs), \
        statistics.median(x[3] for x in runs)


_AGENT_SDF = None


def _agents_problem(n: int, base):
    """n agents in a column (0.6 m apart) crossing a 10 x 6 m map with two discs; chain formation."""
    global _AGENT_SDF
    from maps import Circle, World
    from planner import FormationEdge, PlanAgent, PlanProblem

    if _AGENT_SDF is None:
        _AGENT_SDF = World(bounds=(0, 0, 10, 6), primitives=(Circle(center=[5.0, 1.8], radius=0.4),
                                                             Circle(center=[5.5, 4.2], radius=0.4))).sdf(0.05)
    ys = 3.0 + 0.6 * (np.arange(n) - (n - 1) / 2)
    ags = tuple(PlanAgent(id=f"a{i}", start=[1.0, y], goal=[9.0, y], radius=0.105, v_max=0.22) for i, y in enumerate(ys))
    edges = tuple(FormationEdge(a=ags[i].id, b=ags[i + 1].id, delta=ags[i].start - ags[i + 1].start) for i in range(n - 1))
    return PlanProblem(sdf=_AGENT_SDF, agents=ags, formation=edges, params=base.params)


def run() -> str:
    from planner import plan

    base = _problem()
    rows = []
    res = {}
    for mode, rep in (("batched", 15), ("interval", 5), ("naive", 3)):
        pr = dataclasses.replace(base, params=dataclasses.replace(base.params, factor_mode=mode))
        r, wall, cpu, it = _medians(pr, rep)
        res[mode] = wall
        rows.append([mode, str(r.status), r.iterations, fmt_time(wall), fmt_time(cpu), fmt_time(it),
                     f"{r.min_clearance_m:.3f}", f"{res['batched'] and wall / res['batched']:.1f}×"])
    head = md_table(["factor mode", "status", "iterations", "solve (wall, median)", "solve (CPU, median)",
                     "per iteration", "min clearance [m]", "vs batched"], rows)

    # scaling in support states
    rows_n = []
    for N in (25, 50, 100, 200, 400):
        pr = dataclasses.replace(base, params=dataclasses.replace(base.params, n_support=N))
        r, wall, cpu, it = _medians(pr, 5 if N <= 100 else 3)
        rows_n.append([N, str(r.status), r.iterations, fmt_time(it), f"{it / N * 1e6:.1f} µs", fmt_time(wall)])
    # scaling in agents
    rows_a = []
    for n in (1, 2, 4, 8):
        pr = _agents_problem(n, base)
        r, wall, cpu, it = _medians(pr, 5 if n <= 2 else 3)
        rows_a.append([n, str(r.status), r.iterations, fmt_time(it), f"{it / n * 1e3:.2f} ms", fmt_time(wall),
                       f"{r.min_separation_m:.3f}" if n > 1 else "–"])
    # memory
    mem_rows = []
    for label, pr in (("ch5_gp_case1, N = 50, 2 agents", base),
                      ("N = 400, 2 agents", dataclasses.replace(base, params=dataclasses.replace(base.params, n_support=400))),
                      ("N = 50, 8 agents", _agents_problem(8, base))):
        tracemalloc.start()
        plan(pr)
        _, peak = tracemalloc.get_traced_memory()
        tracemalloc.stop()
        mem_rows.append([label, f"{peak / 2**20:.1f} MiB"])
    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024

    ratio = res["naive"] / res["batched"]
    out = ["## GPMP2 planner (planner.plan)", "",
           f"`{SCENARIO}` as `tvf plan` builds it: 2 leaders, {base.params.n_support} support states, "
           f"{base.params.check_inter} interpolated checks per interval, formation + separation + speed-limit factors, "
           "Levenberg–Marquardt.  Same cost in every mode (tests/planner/test_factors.py checks equal error and "
           "Hessian): `batched` = one CustomFactor per group of intervals (all agents' checks) served from one "
           "vectorised evaluation of the whole graph, linear factors native; `interval` = one self-evaluating CustomFactor per agent-interval; `naive` = one "
           "Python CustomFactor per check point and per linear factor (GPMP2 ported literally).", "",
           head, "",
           f"Batched median solve **{fmt_time(res['batched'])}** (goal ≤ 50 ms); naive / batched = **{ratio:.0f}×** "
           "(same run).", "",
           "### Scaling in support states (2 leaders)", "",
           "GTSAM's Python binding copies the whole `Values` into every CustomFactor callback, so each "
           "callback costs O(agents × N): the batched mode groups several intervals per factor "
           "(`slice_intervals`, automatic 4 → 8 beyond 100 intervals) to keep that quadratic term small.", "",
           md_table(["support states N", "status", "iterations", "per iteration", "per iteration / N",
                     "solve (wall)"], rows_n), "",
           "### Scaling in agents (N = 50, chain formation, all-pairs separation)", "",
           "Agents 0.6 m apart in a column cross a map with two discs (formation edges between neighbours, "
           "separation between every pair: rows grow as agents², and with ≥ 3 agents each interval is one "
           "factor, see `planner.graph.auto_group`).", "",
           md_table(["agents", "status", "iterations", "per iteration", "per iteration / agent", "solve (wall)",
                     "min separation [m]"], rows_a), "",
           "### Memory", "",
           md_table(["problem", "peak Python allocations (tracemalloc)"], mem_rows), "",
           f"Process peak RSS after the whole benchmark: {rss:.0f} MiB (includes GTSAM, CasADi imports).", ""]
    return "\n".join(out)


if __name__ == "__main__":  # pragma: no cover
    print(run())
