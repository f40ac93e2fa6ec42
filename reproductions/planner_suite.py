"""`tvf bench planner`: a seeded random-map suite, every answer judged independently of the planner.

Problems come from :mod:`reproductions.planner_problems` (primitive 10 m × 10 m worlds of kinds
clutter, wall_gap, corridor and maze, 2–4 leaders in line / triangle / square formations, a known
share without any route; plus 2-leader problems on the bundled ROS map_server maps ``tb3_world`` and
``depot`` with start and goal out of line of sight).  Whether a problem has a route is known by
construction and proved on an exact-clearance lattice, never taken from a planner.

Variants, run on the same problems in the same run
--------------------------------------------------
* ``tvf``: :func:`planner.plan` with the default :class:`planner.PlannerParams` and
  ``initialisation="route"`` (route search + GPMP2; the default once the route planner has landed);
* ``straight_line``: the same parameters with ``initialisation="gp_mean"`` (today's straight-line
  initialised GPMP2);
* ``ompl_rrtconnect``: OMPL RRT-Connect per leader, independently (RealVectorStateSpace(2) bounded by the
  map, state validity = clearance ≥ radius + :data:`OMPL_MARGIN` from the exact-clearance lattice
  (a rigorous lower bound: node value minus the distance to the node), motion checks every
  :data:`OMPL_MOTION_STEP`, OMPL's built-in time limits (:data:`OMPL_SOLVE_S` per leader, then
  ``simplifySolution`` for at most :data:`OMPL_SIMPLIFY_S`)).  OMPL knows nothing of the formation
  or the other agents; its time covers setup, solve and simplification of all leaders (it stops at
  the first leader without a solution).  OMPL is optional (extra ``bench``): without it the row says
  so.

The GPMP2 variants get the SDF the service would build (``World.sdf`` at :data:`SDF_RES` on the real maps,
built once per map like the service's :func:`server.planning.world_sdf` cache; on primitive worlds the exact distances at the cell centres, computed
with closed forms — the same numbers as ``World.sdf(0.05)``, ~50× faster).  Times are
wall-clock around ``plan()`` (resp. the OMPL calls), SDF / lattice construction excluded.

Independent check (:func:`check_trajectories`, :func:`check_paths`)
-------------------------------------------------------------------
Every answer that claims success is sampled densely — at most :data:`CHECK_STEP` (1 cm) of travel
between samples, on a common time grid for all leaders — and judged against the EXACT geometry
(:meth:`maps.world.World.primitive_distance` for primitives, exact distance to the occupied/unknown cell
squares for grids; off the map is an obstacle), not the planner's SDF: body clearance ≥ 0 at every
sample (between samples ≤ 5 mm closer is possible), start and goal within :data:`ENDPOINT_TOL` of the
problem's, and (GPMP2 variants) pairwise separation ‖p_a − p_b‖ − 2r ≥ 0 at every sample.  OMPL paths
are checked as piecewise-linear polylines (obstacles and endpoints); their pairwise separation, timed
at constant v_max from a common start, is reported as ``separation_conflicts`` but does not count.

Row fields (one row per variant): ``planner``, ``available``, ``problems``, ``route_problems``,
``no_route_problems``, ``success_rate`` (checked successes / route problems), ``succeeded``,
``false_success`` (claimed success that fails the check, on any problem), ``no_path_correct``
(share of no-route problems answered NO_PATH; OMPL cannot prove that: "no solution within the time
limit" counts), ``false_no_path`` (NO_PATH on a problem with a route), ``median_ms``, ``p90_ms``
(all problems), ``median_ms_2leaders_10m`` (2 leaders on the 10 m × 10 m maps — the goal is ≤ 100 ms),
``success_<kind>`` for clutter, wall_gap, corridor, maze and real, ``status_counts``,
``min_clearance_m`` (smallest exact clearance over checked successes), ``separation_conflicts`` (OMPL),
``failures`` (names of the route problems without a checked success, and of no-route problems answered
with a claimed success) and ``note``.  ``bench()`` also returns ``results``: one record per (variant,
problem) with status, check verdict, time and the planner's message.
"""
from __future__ import annotations

import dataclasses
import math
import time
from pathlib import Path

import numpy as np

from maps.sdf import SignedDistanceField

from .planner_problems import KINDS, MAP_SIZE, SIZES, Problem, fast_primitive_distance, generate

__all__ = ["VARIANTS", "CHECK_STEP", "ENDPOINT_TOL", "OMPL_MARGIN", "SDF_RES", "Check", "check_trajectories",
           "check_paths", "planner_sdf", "run_gpmp2", "run_ompl", "ompl_available", "summarise", "markdown_table",
           "write_figures", "bench"]

VARIANTS = ("tvf", "straight_line", "ompl_rrtconnect")
CHECK_STEP = 0.01
"""[m] maximal travel between two samples of the independent check."""
ENDPOINT_TOL = 0.02
"""[m] a trajectory must start and end within this of the problem's start and goal (priors σ = 1 mm)."""
SDF_RES = 0.05
"""[m] SDF resolution given to the GPMP2 variants (the maps' cell size)."""
OMPL_MARGIN = 0.02
"""[m] OMPL's validity needs clearance ≥ radius + this (simplified paths hug obstacles)."""
OMPL_MOTION_STEP = 0.005
"""[m] OMPL motion-check resolution."""
OMPL_SOLVE_S = 1.0
"""[s] OMPL solve time limit per leader (built-in)."""
OMPL_SIMPLIFY_S = 0.5
"""[s] OMPL simplifySolution time limit per leader (built-in)."""
GOAL_2LEADER_MS = 100.0
"""[ms] the issue's goal for the median time of 2 leaders on a 10 m × 10 m map."""


# --------------------------------------------------------------------------- independent check
@dataclasses.dataclass(frozen=True)
class Check:
    ok: bool
    min_clearance_m: float
    """[m] smallest exact body clearance over all samples and agents."""
    min_separation_m: float
    """[m] smallest ‖p_a − p_b‖ − (r_a + r_b) (inf for one agent or when not checked)."""
    endpoint_error_m: float
    """[m] largest distance of a first/last sample from the agent's start/goal."""
    samples: int
    reason: str = ""


def _verdict(clear, sep, endp, n, check_sep=True) -> Check:
    why = []
    if not clear >= 0.0:
        why.append(f"clearance {clear:.4f} m < 0")
    if check_sep and not sep >= 0.0:
        why.append(f"separation {sep:.4f} m < 0")
    if not endp <= ENDPOINT_TOL:
        why.append(f"endpoint off by {endp:.4f} m > {ENDPOINT_TOL} m")
    return Check(ok=not why, min_clearance_m=float(clear), min_separation_m=float(sep), endpoint_error_m=float(endp),
                 samples=int(n), reason="; ".join(why))


def _separation(problem: Problem, pos: list) -> float:
    sep = math.inf
    for i in range(len(pos)):
        for j in range(i + 1, len(pos)):
            sep = min(sep, float((np.hypot(*(pos[i] - pos[j]).T) - 2.0 * problem.radius).min()))
    return sep


def check_trajectories(problem: Problem, trajectories, geometry=None, step: float = CHECK_STEP) -> Check:
    """Judge timed trajectories ({id: object with ``.times`` and ``.sample(t)``}) against the exact geometry.

    One common time grid over all leaders, refined until no agent moves more than ``step`` between two
    samples; then body clearance ≥ 0 (exact), pairwise separation ≥ 0, endpoints within ENDPOINT_TOL."""
    geom = geometry if geometry is not None else problem.geometry
    trs = [trajectories[i] for i in problem.ids]
    t0 = min(float(tr.times[0]) for tr in trs)
    t1 = max(float(tr.times[-1]) for tr in trs)
    n = 2 + int(sum(len(tr.times) for tr in trs))
    for _ in range(12):
        t = np.linspace(t0, t1, n)
        pos = [np.asarray(tr.sample(t)[0], float)[:, :2] for tr in trs]
        mstep = max(float(np.hypot(*np.diff(p, axis=0).T).max(initial=0.0)) for p in pos)
        if mstep <= step:
            break
        n = int(n * min(mstep / step * 1.1, 8.0)) + 1
    else:  # pragma: no cover - a trajectory that jumps
        return Check(ok=False, min_clearance_m=-math.inf, min_separation_m=-math.inf, endpoint_error_m=math.inf,
                     samples=n, reason="could not sample at ≤ 1 cm steps")
    clear = min(float((geom.clearance(p) - problem.radius).min()) for p in pos)
    endp = max(max(float(np.hypot(*(p[0] - s))), float(np.hypot(*(p[-1] - g))))
               for p, s, g in zip(pos, problem.starts, problem.goals))
    return _verdict(clear, _separation(problem, pos), endp, n * len(pos))


def _densify(path: np.ndarray, step: float) -> tuple[np.ndarray, np.ndarray]:
    """Points along a polyline at ≤ step spacing (vertices included) and their arc lengths."""
    pts, arc, s0 = [path[:1]], [np.zeros(1)], 0.0
    for a, b in zip(path[:-1], path[1:]):
        L = float(np.hypot(*(b - a)))
        k = max(int(math.ceil(L / step)), 1)
        f = np.arange(1, k + 1) / k
        pts.append(a + f[:, None] * (b - a))
        arc.append(s0 + f * L)
        s0 += L
    return np.vstack(pts), np.concatenate(arc)


def check_paths(problem: Problem, paths, geometry=None, step: float = CHECK_STEP) -> tuple[Check, int]:
    """Judge untimed polylines ({id: (K, 2)}) against the exact geometry (obstacles, endpoints).

    Returns the check and the number of agent pairs whose bodies overlap when every path is driven at
    constant v_max from a common start time (informative: untimed paths ignore each other)."""
    geom = geometry if geometry is not None else problem.geometry
    clear, endp, n = math.inf, 0.0, 0
    timed = []
    for i, s, g in zip(problem.ids, problem.starts, problem.goals):
        p = np.asarray(paths[i], float)
        d, arc = _densify(p, step)
        n += len(d)
        clear = min(clear, float((geom.clearance(d) - problem.radius).min()))
        endp = max(endp, float(np.hypot(*(p[0] - s))), float(np.hypot(*(p[-1] - g))))
        timed.append((arc, d))
    dt = step / problem.v_max
    T = max(a[-1] for a, _ in timed) / problem.v_max
    t = np.arange(0.0, T + dt, dt)
    pos = [np.column_stack([np.interp(t * problem.v_max, a, d[:, 0]), np.interp(t * problem.v_max, a, d[:, 1])])
           for a, d in timed]
    conflicts = sum(1 for i in range(len(pos)) for j in range(i + 1, len(pos))
                    if (np.hypot(*(pos[i] - pos[j]).T) - 2.0 * problem.radius).min() < 0)
    return _verdict(clear, math.inf, endp, n, check_sep=False), conflicts


# --------------------------------------------------------------------------- variants
_REAL_SDF: dict = {}
"""(map name, resolution) -> SignedDistanceField of a bundled real map."""


def planner_sdf(problem: Problem) -> SignedDistanceField:
    """The SDF the GPMP2 variants plan on (module doc)."""
    if problem.is_real:  # one field per bundled map (its World is cached by planner_problems.real_map)
        key = (problem.map_name, SDF_RES)
        if key not in _REAL_SDF:
            _REAL_SDF[key] = problem.world.sdf(SDF_RES)
        return _REAL_SDF[key]
    x0, y0, _, _ = problem.world.bounds
    _, (rows, cols) = problem.world.grid_geometry(SDF_RES)
    X, Y = np.meshgrid(x0 + np.arange(cols) * SDF_RES, y0 + np.arange(rows) * SDF_RES)
    d = fast_primitive_distance(problem.world, np.column_stack([X.ravel(), Y.ravel()])).reshape(rows, cols)
    return SignedDistanceField(d, SDF_RES, (x0, y0))


def variant_params(variant: str):
    from planner import PlannerParams

    base = PlannerParams()
    if variant == "tvf":
        return dataclasses.replace(base, initialisation="route")
    if variant == "straight_line":
        return dataclasses.replace(base, initialisation="gp_mean")
    raise ValueError(f"{variant!r} is not a GPMP2 variant")


def run_gpmp2(problem: Problem, sdf, params) -> dict:
    """Plan with :func:`planner.plan`; the record: status, wall time, trajectories, and the check.

    An exception from the planner (invalid problem, or a bug) is recorded as status ``ERROR`` with its
    message: a failed answer on this problem, not a failure of the suite."""
    from planner import FormationEdge, PlanAgent, PlanProblem, plan

    pp = PlanProblem(sdf=sdf, agents=tuple(PlanAgent(id=i, start=s, goal=g, radius=problem.radius, v_max=problem.v_max)
                                           for i, s, g in zip(problem.ids, problem.starts, problem.goals)),
                     formation=tuple(FormationEdge(a=a, b=b, delta=d) for a, b, d in problem.edges), params=params)
    t0 = time.perf_counter()
    try:
        res = plan(pp)
    except Exception as exc:  # a crash is this variant's answer on this problem, not the suite's failure
        return {"status": "ERROR", "time_s": time.perf_counter() - t0, "claimed": False, "check": None,
                "message": f"{type(exc).__name__}: {exc}", "trajectories": None}
    dt = time.perf_counter() - t0
    status = str(res.status)
    claimed = status == "SUCCEEDED"
    chk = check_trajectories(problem, res.trajectories) if claimed else None
    return {"status": status, "time_s": dt, "claimed": claimed, "check": chk, "message": res.message,
            "trajectories": res.trajectories, "planner_clearance_m": float(res.min_clearance_m)}


def ompl_available() -> tuple[bool, str]:
    try:
        from ompl import base as ob, geometric as og  # noqa: F401
    except Exception as exc:  # ImportError, or a broken binary
        return False, f"OMPL not importable ({type(exc).__name__}: {exc}); install the 'bench' extra: pip install -e '.[bench]'"
    return True, ""


_OMPL_SEEDED = False


def run_ompl(problem: Problem, *, seed: int = 0, solve_s: float = OMPL_SOLVE_S, simplify_s: float = OMPL_SIMPLIFY_S) -> dict:
    """RRT-Connect + simplifySolution per leader (module doc); the record as :func:`run_gpmp2`'s."""
    global _OMPL_SEEDED
    from ompl import base as ob, geometric as og, util as ou

    if not _OMPL_SEEDED:  # OMPL's RNG seed only takes effect before the first planner exists
        ou.setLogLevel(ou.LOG_NONE)
        ou.RNG.setSeed(int(seed) + 1)
        _OMPL_SEEDED = True
    lat = problem.geometry.lattice
    vals = getattr(problem.geometry, "_rows_list", None)
    if vals is None:  # nested lists: ~1 µs per validity check, several times faster than numpy scalar indexing
        vals = lat.values.tolist()
        problem.geometry._rows_list = vals  # cached with the geometry (shared by a real map's problems)
    ox, oy = float(lat.origin[0]), float(lat.origin[1])
    h = lat.step
    nr, nc = lat.values.shape
    thr = problem.radius + OMPL_MARGIN
    x0, y0, x1, y1 = problem.geometry.bounds

    def valid(state) -> bool:
        x, y = state[0], state[1]
        c = int((x - ox) / h + 0.5)
        r = int((y - oy) / h + 0.5)
        if not (0 <= r < nr and 0 <= c < nc):
            return False
        dx, dy = x - (ox + c * h), y - (oy + r * h)
        return vals[r][c] - math.sqrt(dx * dx + dy * dy) >= thr

    paths, solved, status = {}, True, "SOLVED"
    t0 = time.perf_counter()
    for i, s, g in zip(problem.ids, problem.starts, problem.goals):
        space = ob.RealVectorStateSpace(2)
        b = ob.RealVectorBounds(2)
        b.setLow(0, x0)
        b.setHigh(0, x1)
        b.setLow(1, y0)
        b.setHigh(1, y1)
        space.setBounds(b)
        ss = og.SimpleSetup(space)
        ss.setStateValidityChecker(valid)
        si = ss.getSpaceInformation()
        si.setStateValidityCheckingResolution(OMPL_MOTION_STEP / space.getMaximumExtent())
        ss.setPlanner(og.RRTConnect(si))
        st, gl = space.allocState(), space.allocState()
        st[0], st[1] = float(s[0]), float(s[1])
        gl[0], gl[1] = float(g[0]), float(g[1])
        ss.setStartAndGoalStates(st, gl)
        ss.solve(float(solve_s))
        if not ss.haveExactSolutionPath():
            solved, status = False, "NO_SOLUTION"
            del ss, si, space
            break
        ss.simplifySolution(float(simplify_s))
        paths[i] = np.array([[p[0], p[1]] for p in ss.getSolutionPath().getStates()])
        del ss, si, space
    dt = time.perf_counter() - t0
    rec = {"status": status, "time_s": dt, "claimed": solved, "check": None, "paths": paths if solved else None,
           "message": "" if solved else f"leader {i} has no exact solution within {solve_s} s"}
    if solved:
        rec["check"], rec["separation_conflicts"] = check_paths(problem, paths)
    return rec


# --------------------------------------------------------------------------- rows
def _r(x, nd=4):
    return None if x is None or not math.isfinite(x) else round(float(x), nd)


def summarise(variant: str, problems: list[Problem], records: list[dict] | None, note: str = "") -> dict:
    """One row from the per-problem records of one variant (records None: the variant did not run)."""
    route = [k for k, p in enumerate(problems) if p.has_route]
    noroute = [k for k, p in enumerate(problems) if not p.has_route]
    row = {"planner": variant, "available": records is not None, "problems": len(problems),
           "route_problems": len(route), "no_route_problems": len(noroute)}
    keys = ("success_rate", "succeeded", "false_success", "no_path_correct", "false_no_path", "median_ms", "p90_ms",
            "median_ms_2leaders_10m") + tuple(f"success_{k}" for k in KINDS) + ("min_clearance_m",)
    if records is None:
        row.update({k: None for k in keys})
        row.update({"status_counts": {}, "separation_conflicts": None, "failures": [], "note": note})
        return row
    good = [bool(r["claimed"] and r["check"] is not None and r["check"].ok) for r in records]
    negative = ("NO_PATH",) if variant != "ompl_rrtconnect" else ("NO_SOLUTION",)
    times = np.array([r["time_s"] for r in records]) * 1e3
    two = [times[k] for k, p in enumerate(problems) if not p.is_real and p.n_agents == 2]
    row["success_rate"] = _r(sum(good[k] for k in route) / len(route)) if route else None
    row["succeeded"] = int(sum(good[k] for k in route))
    row["false_success"] = int(sum(1 for r, g in zip(records, good) if r["claimed"] and not g))
    row["no_path_correct"] = _r(sum(records[k]["status"] in negative for k in noroute) / len(noroute)) if noroute else None
    row["false_no_path"] = int(sum(records[k]["status"] in negative for k in route))
    row["median_ms"] = _r(float(np.median(times)), 1) if len(times) else None
    row["p90_ms"] = _r(float(np.percentile(times, 90)), 1) if len(times) else None
    row["median_ms_2leaders_10m"] = _r(float(np.median(two)), 1) if two else None
    for kind in KINDS:
        idx = [k for k in route if problems[k].kind == kind]
        row[f"success_{kind}"] = _r(sum(good[k] for k in idx) / len(idx)) if idx else None
    cl = [r["check"].min_clearance_m for r, g in zip(records, good) if g]
    row["min_clearance_m"] = _r(min(cl)) if cl else None
    counts: dict = {}
    for r in records:
        counts[r["status"]] = counts.get(r["status"], 0) + 1
    row["status_counts"] = dict(sorted(counts.items()))
    row["separation_conflicts"] = (int(sum(r.get("separation_conflicts", 0) for r in records))
                                   if variant == "ompl_rrtconnect" else None)
    row["failures"] = [problems[k].name for k in route if not good[k]] + \
        [problems[k].name for k in noroute if records[k]["claimed"]]
    row["note"] = note
    return row


def _pct(x):
    return "—" if x is None else f"{100 * x:.1f} %"


def _m(x):
    return "—" if x is None else f"{x:.3f}"


def _ms(x):
    return "—" if x is None else f"{x:.0f}"


def markdown_table(rows: list[dict], *, seed: int = 0, size: str = "full") -> str:
    """The suite's Markdown section: main table, per-kind success, notes."""
    head = rows[0] if rows else {}
    out = [f"## Planner suite: seeded random maps judged independently (`tvf bench planner`, seed {seed}, {size})", "",
           f"{head.get('problems', 0)} problems ({head.get('route_problems', 0)} with a route, "
           f"{head.get('no_route_problems', 0)} without, by construction); goals: success ≥ 99 % on problems with a "
           f"route, 0 false SUCCEEDED, median ≤ {GOAL_2LEADER_MS:.0f} ms for 2 leaders on 10 m × 10 m.", "",
           "| planner | success (route problems) | false SUCCEEDED | correct NO_PATH | false NO_PATH | median ms | p90 ms "
           "| median ms, 2 leaders 10 m | min clearance m |",
           "|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        if not r["available"]:
            out.append(f"| {r['planner']} | not run: {r['note']} | | | | | | | |")
            continue
        out.append(f"| {r['planner']} | {_pct(r['success_rate'])} ({r['succeeded']}/{r['route_problems']}) | "
                   f"{r['false_success']} | {_pct(r['no_path_correct'])} | {r['false_no_path']} | {_ms(r['median_ms'])} | "
                   f"{_ms(r['p90_ms'])} | {_ms(r['median_ms_2leaders_10m'])} | "
                   f"{_m(r['min_clearance_m'])} |")
    out += ["", "| planner | " + " | ".join(KINDS) + " | statuses |", "|---|" + "---|" * (len(KINDS) + 1)]
    for r in rows:
        if r["available"]:
            st = ", ".join(f"{k} {v}" for k, v in r["status_counts"].items())
            out.append(f"| {r['planner']} | " + " | ".join(_pct(r[f"success_{k}"]) for k in KINDS) + f" | {st} |")
    ompl = next((r for r in rows if r["planner"] == "ompl_rrtconnect" and r["available"]), None)
    out += ["",
            "* Success = the planner claims success (GPMP2: SUCCEEDED; OMPL: an exact solution for every leader) AND the "
            f"independent check passes: dense samples (≤ {100 * CHECK_STEP:.0f} cm apart) against the exact geometry "
            "(analytic primitive distances; exact distance to occupied/unknown cell squares on the real maps), body "
            f"clearance ≥ 0, start/goal within {100 * ENDPOINT_TOL:.0f} cm, pairwise separation ≥ 0 (GPMP2). A claimed "
            "success that fails the check is a false SUCCEEDED.",
            "* Has a route: by construction, proved on an exact-clearance lattice (2.5 cm) per agent; no-route problems: "
            "a wall without gap, a gap < 2 × radius, goals walled in.",
            "* `tvf` = default PlannerParams with initialisation \"route\" (route search + GPMP2); `straight_line` = "
            "initialisation \"gp_mean\". Times: wall clock of `plan()`, SDF construction excluded; median / p90 over all "
            "problems.",
            f"* `ompl_rrtconnect`: RRT-Connect + simplifySolution per leader independently (validity: clearance ≥ radius + "
            f"{100 * OMPL_MARGIN:.0f} cm, motion checks every {1000 * OMPL_MOTION_STEP:.0f} mm, {OMPL_SOLVE_S:g} s solve / "
            f"{OMPL_SIMPLIFY_S:g} s simplify limits per leader). The formation and the other leaders are NOT considered "
            "by OMPL; its paths are untimed and checked as polylines (obstacles, endpoints). It cannot prove that no route "
            "exists: \"correct NO_PATH\" counts no solution within the time limit."
            + (f" Driven at constant v_max from a common start, {ompl['separation_conflicts']} leader pairs would collide "
               "(not counted)." if ompl else "")]
    return "\n".join(out) + "\n"


# --------------------------------------------------------------------------- figures
def write_figures(problems: list[Problem], examples: dict, rows: list[dict], plot_dir) -> list[Path]:
    """``planner_suite_examples.png`` (example maps with the answers of each variant) and
    ``planner_suite_times.png`` (solve-time distributions)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Circle as CirclePatch, Polygon as PolyPatch

    from maps.geometry import Circle

    d = Path(plot_dir)
    d.mkdir(parents=True, exist_ok=True)
    names = list(examples)
    ncol = min(3, max(len(names), 1))
    nrow = max(1, math.ceil(len(names) / ncol))
    fig, axs = plt.subplots(nrow, ncol, figsize=(5.2 * ncol, 5.0 * nrow), squeeze=False)
    styles = {"tvf": ("-", 1.6), "straight_line": ("--", 1.1), "ompl_rrtconnect": (":", 1.4)}
    colours = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    byname = {p.name: p for p in problems}
    for ax, name in zip(axs.ravel(), names):
        p = byname[name]
        if p.is_real:
            g = p.geometry.grid
            x0, y0, x1, y1 = g.extent
            ax.imshow(p.geometry.occ, origin="lower", extent=(x0, x1, y0, y1), cmap="gray_r", interpolation="nearest")
            pts = np.vstack([p.starts, p.goals])
            lo, hi = pts.min(axis=0) - 1.5, pts.max(axis=0) + 1.5
            ax.set_xlim(lo[0], hi[0])
            ax.set_ylim(lo[1], hi[1])
        else:
            for prim in p.world.primitives:
                if isinstance(prim, Circle):
                    ax.add_patch(CirclePatch(prim.center, prim.radius, color="0.3"))
                else:
                    ax.add_patch(PolyPatch(prim.vertices, closed=True, color="0.3"))
            ax.set_xlim(0, MAP_SIZE)
            ax.set_ylim(0, MAP_SIZE)
        labels = []
        for variant, rec in examples[name].items():
            ls, lw = styles.get(variant, ("-", 1.0))
            alpha = 1.0 if rec["_ok"] else 0.3  # failed answers (which still carry trajectories) faint
            for k, aid in enumerate(p.ids):
                xy = rec.get(aid)
                if xy is not None:
                    ax.plot(xy[:, 0], xy[:, 1], ls, lw=lw, color=colours[k % len(colours)], alpha=alpha)
            labels.append(f"{variant}: {rec['_status']}{'' if rec['_ok'] is None else (' ✓' if rec['_ok'] else ' ✗')}")
        ax.plot(*p.starts.T, "o", color="tab:green", ms=5)
        ax.plot(*p.goals.T, "x", color="tab:red", ms=6)
        ax.set_aspect("equal")
        ax.set_title(f"{p.name} ({p.n_agents} {p.shape}, {'route' if p.has_route else 'no route'})", fontsize=9)
        ax.text(0.01, 0.01, "\n".join(labels), transform=ax.transAxes, fontsize=7, va="bottom",
                bbox=dict(facecolor="white", alpha=0.8, lw=0))
    for ax in axs.ravel()[len(names):]:
        ax.axis("off")
    fig.suptitle("planner suite examples: tvf solid, straight_line dashed, OMPL dotted (faint: failed or not checked); "
                 "o start, x goal", fontsize=10)
    fig.tight_layout()
    f1 = d / "planner_suite_examples.png"
    fig.savefig(f1, dpi=110)
    plt.close(fig)
    fig, ax = plt.subplots(figsize=(7, 4))
    for r in rows:
        t = r.get("_times_ms")
        if t:
            ax.hist(np.log10(np.maximum(t, 1e-3)), bins=30, histtype="step", lw=1.5, label=r["planner"])
    ax.axvline(math.log10(GOAL_2LEADER_MS), color="k", ls=":", lw=1)
    ax.set_xlabel("log10 wall time per problem [ms]")
    ax.set_ylabel("problems")
    ax.legend()
    fig.tight_layout()
    f2 = d / "planner_suite_times.png"
    fig.savefig(f2, dpi=110)
    plt.close(fig)
    return [f1, f2]


def _example_names(problems: list[Problem]) -> list[str]:
    """One problem with a route per kind (and per real map), plus one without."""
    out, seen = [], set()
    for p in problems:
        key = p.map_name or p.kind
        if p.has_route and key not in seen:
            seen.add(key)
            out.append(p.name)
    nr = next((p.name for p in problems if not p.has_route), None)
    if nr:
        out.append(nr)
    return out


def _trace(problem: Problem, rec: dict) -> dict:
    out = {"_status": rec["status"], "_ok": None if rec.get("check") is None else rec["check"].ok}
    if rec.get("trajectories"):
        for i in problem.ids:
            out[i] = np.asarray(rec["trajectories"][i].dense_positions(8)[1])[:, :2]
    elif rec.get("paths"):
        out.update({i: np.asarray(v) for i, v in rec["paths"].items()})
    return out


# --------------------------------------------------------------------------- suite
def _parse_cases(cases) -> tuple[str, tuple | None]:
    size, kinds = "full", []
    for c in cases or ():
        if c in SIZES:
            size = c
        elif c in KINDS:
            kinds.append(c)
        else:
            raise ValueError(f"unknown planner case {c!r}; cases: sizes {', '.join(SIZES)} (default full) and/or "
                             f"problem kinds {', '.join(KINDS)}")
    return size, (tuple(dict.fromkeys(kinds)) or None)


def bench(*, cases=None, variants=None, seed: int = 0, plot_dir=None, progress=None) -> dict:
    """Run the suite: ``cases`` = a size (``full`` (default, 224 problems) or ``quick`` (14)) and/or problem
    kinds to keep; ``variants`` ⊆ :data:`VARIANTS` (default all).  Returns ``{"rows", "markdown",
    "results", "ok"}`` — ``results`` has one record per (variant, problem); ``ok`` is True when the suite
    ran (its numbers are the result)."""
    size, kinds = _parse_cases(cases)
    variants = tuple(VARIANTS if not variants else variants)
    bad = [v for v in variants if v not in VARIANTS]
    if bad:
        raise ValueError(f"unknown planner variant(s) {bad}; variants: {', '.join(VARIANTS)}")
    seed = int(seed)
    from .progress import suite_hook

    progress = suite_hook(progress)

    def prog(label, f):
        progress(label, min(max(f, 0.0), 1.0))

    problems = generate(seed, size, kinds=kinds, progress=lambda f: prog("planner: problems", 0.1 * f))
    avail, why = ompl_available() if "ompl_rrtconnect" in variants else (True, "")
    runs = [v for v in variants if v != "ompl_rrtconnect" or avail]
    examples = {n: {} for n in (_example_names(problems) if plot_dir is not None else ())}
    records = {v: [] for v in runs}
    params = {v: variant_params(v) for v in runs if v != "ompl_rrtconnect"}
    total = max(len(problems) * max(len(runs), 1), 1)
    done = 0
    results = []
    for i, p in enumerate(problems):
        prog(f"planner: problem {i + 1}/{len(problems)} {p.name}", min(0.1 + 0.9 * done / total, 0.999))
        sdf = planner_sdf(p) if any(v != "ompl_rrtconnect" for v in runs) else None
        for v in runs:
            rec = run_ompl(p, seed=seed) if v == "ompl_rrtconnect" else run_gpmp2(p, sdf, params[v])
            records[v].append(rec)
            chk = rec["check"]
            results.append({"planner": v, "problem": p.name, "kind": p.kind, "map": p.map_name, "agents": p.n_agents,
                            "shape": p.shape, "has_route": p.has_route, "blocker": p.blocker, "status": rec["status"],
                            "check_ok": None if chk is None else chk.ok, "check": None if chk is None else chk.reason,
                            "min_clearance_m": None if chk is None else _r(chk.min_clearance_m),
                            "time_ms": _r(1e3 * rec["time_s"], 2), "message": rec.get("message", "")})
            if p.name in examples:
                examples[p.name][v] = _trace(p, rec)
            done += 1
            prog(f"planner: problem {i + 1}/{len(problems)} {p.name}", min(0.1 + 0.9 * done / total, 0.999))
    rows = []
    for v in variants:
        note = ""
        if v == "ompl_rrtconnect":
            note = why if not avail else "per leader independently; formation and other leaders not considered"
        elif v == "tvf":
            note = "default PlannerParams, initialisation=route"
        else:
            note = "default PlannerParams, initialisation=gp_mean"
        row = summarise(v, problems, records.get(v), note)
        row["_times_ms"] = [1e3 * r["time_s"] for r in records.get(v, [])]
        rows.append(row)
    md = markdown_table(rows, seed=seed, size=size if kinds is None else f"{size}, kinds {', '.join(kinds)}")
    if plot_dir is not None:
        files = write_figures(problems, examples, rows, plot_dir)
        md += "\nFigures: " + ", ".join(f"`{f.name}`" for f in files) + "\n"
    prog("planner: done", 1.0)
    return {"rows": rows, "markdown": md, "results": results, "ok": True}
