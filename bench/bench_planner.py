"""GPMP2 planner speed: batched vs naive factors, scaling in support states and agents, memory.

Problem: the bundled ``ch5_gp_case1`` as ``tvf plan`` builds it (2 leaders,
50 support states, 5 interpolated checks per interval, formation factor,
separation, speed limits, 45 s horizon).  Times are ``planner.plan()``
end to end (graph build + optimisation + dense check), wall-clock medians;
CPU-time medians are given too because the benchmark machine is shared.
Per-iteration time is the median over iterations of the time between
progress callbacks (wall clock; the scaling tables also give the CPU-time
median, which the other processes of a shared machine disturb less).

The separation factors are culled between iterations
(``build_graph(..., cull_pairs=True)`` + ``planner.solve.optimize_built``).
Until ``plan()`` calls ``optimize_built`` itself, :func:`_culled_plan` makes
it do so for the duration of the benchmark (a no-op once
``planner.planner`` imports ``optimize_built``).
"""
from __future__ import annotations

import contextlib
import dataclasses
import resource
import statistics
import time
import tracemalloc

import numpy as np

from bench.timing import fmt_time, md_table

SCENARIO = "ch5_gp_case1"
N_VALUES = (25, 50, 100, 200, 400)
A_VALUES = (1, 2, 4, 8, 16)


@contextlib.contextmanager
def _culled_plan():
    """Make ``plan()`` build culled graphs and solve them with ``optimize_built`` (unless it already does)."""
    import planner.planner as pp

    if hasattr(pp, "optimize_built"):
        yield
        return
    from planner.solve import optimize_built

    build, opt = pp.build_graph, pp.optimize
    last = {}

    def build_culled(*a, **kw):
        kw.setdefault("cull_pairs", True)
        last["built"] = build(*a, **kw)
        return last["built"]

    def optimize(graph, initial, **kw):
        built = last.get("built")
        if built is not None and graph is built.graph and initial is built.initial:
            return optimize_built(built, **kw)
        return opt(graph, initial, **kw)

    pp.build_graph, pp.optimize = build_culled, optimize
    try:
        yield
    finally:
        pp.build_graph, pp.optimize = build, opt


def _problem(**overrides):
    from maps.scenario import load_scenario
    from server.planning import build_problem

    return build_problem(load_scenario(SCENARIO), overrides=overrides or None).problem


def _timed_plan(problem):
    from planner import plan

    ticks, cticks = [], []

    def tick(p):
        ticks.append(time.perf_counter())
        cticks.append(time.process_time())

    t0, c0 = time.perf_counter(), time.process_time()
    r = plan(problem, progress=tick)
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    n = max(r.iterations, 1)
    per_iter = statistics.median(np.diff(ticks)) if len(ticks) > 2 else wall / n
    per_iter_cpu = statistics.median(np.diff(cticks)) if len(cticks) > 2 else cpu / n
    return r, wall, cpu, per_iter, per_iter_cpu


def _medians(problem, repeat: int):
    _timed_plan(problem)  # warm-up
    runs = [_timed_plan(problem) for _ in range(repeat)]
    r = runs[-1][0]
    return (r,) + tuple(statistics.median(x[i] for x in runs) for i in range(1, 5))


_AGENT_SDF = {}


def _agents_problem(n: int, base):
    """n agents in a column (0.6 m apart) crossing a 10 m wide map with two discs; chain formation.

    The map is 6 m tall (as before) up to 8 agents and 0.6·n + 1.2 m beyond, the discs keep their places
    relative to its middle."""
    from maps import Circle, World
    from planner import FormationEdge, PlanAgent, PlanProblem

    H = max(6.0, 0.6 * n + 1.2)
    if H not in _AGENT_SDF:
        _AGENT_SDF[H] = World(bounds=(0, 0, 10, H), primitives=(Circle(center=[5.0, H / 2 - 1.2], radius=0.4),
                                                                Circle(center=[5.5, H / 2 + 1.2], radius=0.4))).sdf(0.05)
    ys = H / 2 + 0.6 * (np.arange(n) - (n - 1) / 2)
    ags = tuple(PlanAgent(id=f"a{i}", start=[1.0, y], goal=[9.0, y], radius=0.105, v_max=0.22) for i, y in enumerate(ys))
    edges = tuple(FormationEdge(a=ags[i].id, b=ags[i + 1].id, delta=ags[i].start - ags[i + 1].start) for i in range(n - 1))
    return PlanProblem(sdf=_AGENT_SDF[H], agents=ags, formation=edges, params=base.params)


def _with(problem, **kw):
    return dataclasses.replace(problem, params=dataclasses.replace(problem.params, **kw))


def run() -> str:
    with _culled_plan():
        return _run()


def _run() -> str:
    from planner import plan

    base = _problem()
    rows = []
    res = {}
    for mode, rep in (("batched", 15), ("interval", 5), ("naive", 3)):
        pr = _with(base, factor_mode=mode)
        r, wall, cpu, it, _ = _medians(pr, rep)
        res[mode] = wall
        rows.append([mode, str(r.status), r.iterations, fmt_time(wall), fmt_time(cpu), fmt_time(it),
                     f"{r.min_clearance_m:.3f}", f"{res['batched'] and wall / res['batched']:.1f}×"])
    head = md_table(["factor mode", "status", "iterations", "solve (wall, median)", "solve (CPU, median)",
                     "per iteration", "min clearance [m]", "vs batched"], rows)

    # scaling in support states (straight-line initialisation so that N is the N of the row)
    rows_n, per_n = [], {}
    for N in N_VALUES:
        pr = _with(base, n_support=N, initialisation="gp_mean")
        r, wall, cpu, it, itc = _medians(pr, 5 if N <= 100 else 3)
        per_n[N] = (it / N, itc / N)
        rows_n.append([N, str(r.status), r.iterations, r.factor_counts.get("check_inter", "–"), fmt_time(it),
                       f"{it / N * 1e6:.1f} µs", f"{itc / N * 1e6:.1f} µs", fmt_time(wall)])
    # scaling in agents
    rows_a, per_a = [], {}
    for n in A_VALUES:
        pr = _agents_problem(n, base)
        r, wall, cpu, it, itc = _medians(pr, 5 if n <= 2 else 3)
        per_a[n] = (it / n, itc / n)
        fc = r.factor_counts
        pw = f"{fc.get('pair_window', '?')} / {fc.get('pair_window_total', '?')}" if n > 1 else "–"
        rows_a.append([n, str(r.status), r.iterations, pw, fmt_time(it), f"{it / n * 1e3:.2f} ms",
                       f"{itc / n * 1e3:.2f} ms", fmt_time(wall), f"{r.min_separation_m:.3f}" if n > 1 else "–"])
    rn = per_n[400][0] / per_n[50][0], per_n[400][1] / per_n[50][1]
    ra = per_a[16][0] / per_a[2][0], per_a[16][1] / per_a[2][1]
    # memory
    mem_rows = []
    for label, pr in (("ch5_gp_case1, N = 50, 2 agents", base),
                      ("N = 400, 2 agents", _with(base, n_support=400, initialisation="gp_mean")),
                      ("N = 50, 8 agents", _agents_problem(8, base)),
                      ("N = 50, 16 agents", _agents_problem(16, base))):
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
           "Levenberg–Marquardt.  Same cost in every mode (tests/planner/test_factors.py and "
           "tests/planner/test_graph_scaling.py check equal error and Hessian): `batched` = one CustomFactor per agent "
           "and group of intervals (that agent's obstacle checks and speed limits) and one per active agent pair and "
           "window of 4 intervals (separation), all served from one vectorised evaluation of the whole graph, linear "
           "factors native; `interval` = one self-evaluating CustomFactor per agent-interval and pair-interval; `naive` "
           "= one Python CustomFactor per check point and per linear factor (GPMP2 ported literally).  Separation "
           "factors exist only for (pair, window)s within reach (culled between iterations, "
           "`planner.graph.BuiltGraph.update_pairs`); LM / Gauss–Newton iterate in Python on GTSAM's linear algebra "
           "(`planner.solve`: GTSAM's own optimiser copies the whole `Values` into every Python callback).", "",
           head, "",
           f"Batched median solve **{fmt_time(res['batched'])}** (goal ≤ 50 ms); naive / batched = **{ratio:.0f}×** "
           "(same run).", "",
           "### Scaling in support states (2 leaders)", "",
           f"`{SCENARIO}` with N support states, initialised on the straight line (GP mean) so that the planner "
           "keeps N (the route initialisation raises N to the route length / 0.15 m); `check_inter` is the planner's "
           "adaptive value (coarse grids check more points per interval).  Agent group factors span 4 intervals "
           "(8 beyond 100 intervals, `planner.graph.auto_group`).", "",
           md_table(["support states N", "status", "iterations", "check_inter", "per iteration", "per iteration / N",
                     "per iteration / N (CPU)", "solve (wall)"], rows_n), "",
           f"Per-iteration time per support state, N = 400 vs N = 50: **{rn[0]:.2f}×** wall, {rn[1]:.2f}× CPU "
           "(goal ≤ 1.5×, same run).", "",
           "### Scaling in agents (N = 50, chain formation, culled separation)", "",
           "Agents 0.6 m apart in a column cross a map with two discs (formation edges between neighbours; "
           "separation factors only for (pair, window)s whose check points come within r_a + r_b + ε_sep + margin; "
           "'active windows' = after the solve / all pairs × windows).", "",
           md_table(["agents", "status", "iterations", "active pair windows", "per iteration", "per iteration / agent",
                     "per iteration / agent (CPU)", "solve (wall)", "min separation [m]"], rows_a), "",
           f"Per-iteration time per agent, 16 vs 2 agents: **{ra[0]:.2f}×** wall, {ra[1]:.2f}× CPU "
           "(goal ≤ 2×, same run).", "",
           "### Memory", "",
           md_table(["problem", "peak Python allocations (tracemalloc)"], mem_rows), "",
           f"Process peak RSS after the whole benchmark: {rss:.0f} MiB (includes GTSAM, CasADi imports).", ""]
    return "\n".join(out)


if __name__ == "__main__":  # pragma: no cover
    print(run())
