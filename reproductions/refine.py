"""GP vs CasADi-refined leader trajectories under the TSMC tracker (SPEC §7.4; `tvf bench refine`).

The thesis notes that the leaders do not follow the GP trajectory at first,
because GPMP2 plans a double integrator that ignores the 2WMR's non-holonomic
dynamics and its initial heading.  :func:`planner.refine.refine` turns a GP
trajectory into a unicycle trajectory ``(x, y, θ, v, ω)(t)`` from the robot's
actual heading.  This experiment measures how much that shrinks the tracking
error of the simulator's TSMC (SPEC §3.4) in the first seconds.  The wiring
(planner output → controllers reference) lives here, above both: the planner and
the controllers do not import each other.  The scenario planner is the caller's
``plan_scenario`` (:func:`prepare_case`; ``tvf bench refine`` and
:mod:`server.experiments.refine` pass :func:`server.planning.plan_scenario`).

Set-up
------
For each case ``ch5_gp_case1..3``: :func:`server.planning.plan_scenario`
plans the leaders jointly (GPMP2, formation factor, scenario parameters).  For
each leader and each initial heading ``θ0 = θ_scenario + Δθ`` with
``Δθ ∈ {0, +90°, −90°, 180°}`` (:data:`HEADINGS`), one burger (v_max 0.22 m/s,
ω_max 1.8 rad/s, body radius 0.105 m) starts at the leader's scenario start
with heading θ0 and is simulated (:class:`controllers.simulate.Simulation`,
one pinned agent, default TSMC gains of :mod:`controllers.sliding_mode` plus
the scenario's ``controller`` section, dt = 0.02 s, the scenario world for the
collision check, collisions counted, not stopping the run) tracking:

* ``gp`` — the GP trajectory (:class:`planner.Trajectory`) as the reference;
* ``refined`` — ``refine(gp, theta0=θ0, sdf=<scenario SDF>)`` with
  ``RefineParams.for_robot("burger", omega_max=1.8, allow_reverse=False,
  control_period_s=0.02)`` (tube 0.3 m, clearance margin 0.05 m, the module
  defaults otherwise) as a **heading-aware reference**: the refined trajectory
  has ``sample_heading`` (:class:`controllers.reference.HeadingReference`), the
  simulator hands its θ and ω to the TSMC as SPEC §3.4's θ_d, ω_d.  Reversing
  is off because the TSMC drives forward (v ≥ 0).  ``control_period_s`` puts
  the refinement's nodes on the simulator's 0.02 s control grid, so each (v, ω)
  is held for whole control steps;
* ``refined_gpgrid`` — the same refinement on the GP's own time grid
  (``control_period_s=None``: GP intervals split evenly, nodes every ~0.28 s
  off the control grid), heading-aware: isolates what the control grid adds;
* ``refined_vel`` — the ``refined`` trajectory through :class:`VelocityOnly`
  (its heading hidden): the TSMC derives θ_d from the direction of the
  reference velocity and ω_d from ``v × a``, as it did for every reference
  before issue 11 — the "before" of the heading-aware reference;
* ``refined_ff`` — ``refined_vel`` with the old :class:`HeadingFeedForward`
  (below), the work-around the heading-aware reference replaces (kept for
  comparison, not used anywhere else).

**No APF** in any run (documented choice, the same for all variants): the
avoidance hook would add its own steering near obstacles and blur the
comparison of the two references; both the GP and the refined paths keep
their SDF clearance by construction, and the collision check (exact, with the
body radius) tells whether tracking without avoidance stays safe.

Why the heading-aware reference (and what ``refined_ff`` was)
~~~~~~~~~~~~~~~~~~~~~~~~~~~~~~~~~~~~~~~~~~~~~~~~~~~~~~~~~~~~~~
With only ``(p, v, a)`` the TSMC derives the desired heading from the direction
of ``v``.  When the refined trajectory turns on the spot (v = 0, ω ≠ 0 — what
IPOPT does for a large misalignment) that reference carries no heading at all,
the TSMC's heading term fades out (μ = |v_d|² / (|v_d|² + v0²) → 0) and the
robot only starts turning once the reference point moves away: the
refinement's heading plan is lost (``refined_vel``: 1.26× the GP's error at
180°).  The heading-aware law takes θ_d, ω_d from the reference at every speed
(:func:`controllers.sliding_mode.ground_tsmc_complex`, ``heading_d``/``omega_d``).
:class:`HeadingFeedForward` was the earlier work-around: the same positions
but, before the refined speed first reaches ``ff_speed`` (0.02 m/s), a
velocity ``ff_speed · e(θ_ref)`` and the matching centripetal acceleration, so
the velocity-only TSMC saw θ_d ≈ θ_ref while the position stood still.

Metrics (one row per run)
-------------------------
``track_*``: ``‖p(t) − p_ref(t)‖`` to the run's own reference positions (for
``refined_vel``, ``refined_ff``: the refined positions), RMS and max over the samples with
``t ≤ 5 s`` and ``t ≤ 10 s`` (``track_rms_m``, ``track_max_m``: the whole run); ``gp_dev_*``: geometric distance of the driven
path to the GP *path* (the polyline of the GP positions sampled every 0.02 s
and densified to ≤ 2 mm, nearest point), RMS over ``t ≤ 10 s`` and over the
whole run, and max; ``final_error_m``: distance to the reference's final
position at the end of the run (the run stops when the reference is at rest
and the robot within 0.02 m, or at the GP's end time + 15 s);
``min_clearance_m``: smallest obstacle distance minus the body radius;
``collisions``: collision onsets; ``refine_*``: the refinement's status,
success, wall time (NLP build + IPOPT), iterations, clearance and tube
deviation (on the ``refined*`` rows; ``None`` on ``gp`` rows);
``ratio_rms_5s``, ``ratio_max_5s``, ``ratio_rms_10s``: this run's tracking
error over the GP run's of the same case, leader and heading (``None`` on
``gp`` rows and when the GP error is 0).  ``converged``: the run ended with
status ``goal`` and no collision (and, for the refined runs, the refinement
succeeded) — the flag ``tvf bench`` counts for its exit code.

What we measured (all three cases, both leaders; first-5-s RMS tracking error; ratio to the GP's)
---------------------------------------------------------------------------------------------
(``tvf bench refine``; 2026-12-17, 120 runs; ratios per run, mean / max over the 6 runs of a heading.)

=======  ========  ==================  ======================  ============  ==========
Δθ0      GP        refined (mean/max)  refined_gpgrid (mean)   refined_vel   refined_ff
=======  ========  ==================  ======================  ============  ==========
0        0.080 mm  0.0049 / 0.0065     1.02 (max 1.17)         0.030         0.030
±90°     27.9 mm   0.00007 / 0.00008   0.0047                  0.66          0.38
180°     44.4 mm   0.00001 / 0.00002   0.0057                  1.26          0.47
=======  ========  ==================  ======================  ============  ==========

Before issue 11 (velocity-only TSMC, refinement on the GP grid; same plans):
refined/GP 1.02, 0.67, 1.23 at 0, ±90°, 180°; with the feed-forward 1.02,
0.37, 0.47.

* Heading-aware + control grid (``refined``): the robot follows the refined
  trajectory to ≤ 3.5 µm over the first 5 s at every heading: from its start
  pose it executes the refined controls exactly (whole-run max ≤ 0.1 mm, at
  the end: the last node, the GP's end time, is off the control grid).
  refined/GP ≤ 0.0065 in every one of the 24 runs.
* The two parts: the heading-aware reference removes the turn-on-the-spot lag
  (``refined_vel`` → ``refined_gpgrid`` at ±90°/180°: 0.66/1.26 → 0.005/0.006);
  the control grid removes the sampled-data error of controls that change
  inside a control step (≈ Δv·dt at every node, 0.1 mm: at Δθ0 = 0 the GP
  grid leaves refined ≈ GP ≈ 0.08 mm, both the TSMC's discretisation floor).
* No collision in any run; min body clearance 0.185–0.186 m in every ``refined``
  run (the refinement's 0.05 m margin holds), 0.181–0.193 m in the GP runs.
  Full tables: ``tvf bench refine --md FILE``.
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

__all__ = ["CASES", "HEADINGS", "VARIANTS", "ROW_FIELDS", "VelocityOnly", "HeadingFeedForward", "CaseSetup",
           "prepare_case", "run_heading", "run_suite", "markdown", "findings", "plot_case", "bench"]

CASES = ("ch5_gp_case1", "ch5_gp_case2", "ch5_gp_case3")
HEADINGS = {"0": 0.0, "+90": math.pi / 2, "-90": -math.pi / 2, "180": math.pi}
"""Initial heading offsets Δθ [rad] from the scenario's start heading, by name."""
VARIANTS = ("gp", "refined", "refined_gpgrid", "refined_vel", "refined_ff")
DT = 0.02
"""[s] control step."""
V_MAX, OMEGA_MAX = 0.22, 1.8
"""[m/s], [rad/s] the burger's limits used here (the thesis' mixed-team ω_max)."""
GOAL_TOLERANCE = 0.02
"""[m] the run stops once the reference is at rest and the robot is this close to it."""
EXTRA_TIME = 15.0
"""[s] simulated time after the GP's end time before the run times out."""
FF_SPEED = 0.02
"""[m/s] default heading feed-forward speed of :class:`HeadingFeedForward`."""
FF_OMEGA = 0.1
"""[rad/s] :class:`HeadingFeedForward` acts only where the refined turn rate is at least this (a turn)."""
ROW_FIELDS = (
    "case", "leader", "role", "heading", "heading_offset_deg", "theta0_rad", "variant", "status", "converged",
    "t_end_s", "track_rms_5s_m", "track_max_5s_m", "track_rms_10s_m", "track_max_10s_m", "track_rms_m",
    "track_max_m", "gp_dev_rms_10s_m",
    "gp_dev_rms_m", "gp_dev_max_m", "final_error_m", "min_clearance_m", "collisions", "refine_status",
    "refine_success", "refine_solve_time_s", "refine_iterations", "refine_min_clearance_m", "refine_max_tube_m",
    "ratio_rms_5s", "ratio_max_5s", "ratio_rms_10s", "plan_status", "sim_wall_s",
)
"""Fields of every row (see the module docstring)."""


class VelocityOnly:
    """A refined trajectory as a plain ``(p, v, a)`` Reference, its heading hidden (no ``sample_heading``).

    The TSMC then derives θ_d from the direction of the reference velocity and ω_d from ``v × a``, as it did
    for every reference before heading-aware references existed: the ``refined_vel`` variant ("before")."""

    def __init__(self, refined):
        self.refined = refined
        self.end_time = float(refined.end_time)
        self.duration = float(refined.duration)

    def sample_many(self, ts):
        return self.refined.sample(np.atleast_1d(np.asarray(ts, dtype=float)))

    def sample(self, t):
        return self.refined.sample(t)


class HeadingFeedForward:
    """A refined trajectory as a Reference whose initial turn on the spot is visible to the TSMC.

    Same positions as ``refined``; on ``[t0, t_go)``, where ``t_go`` is the first
    node time at which the refined speed reaches ``ff_speed`` [m/s], the velocity
    is ``ff_speed · e(θ(t))`` and the acceleration ``ff_speed · ω(t) · n(θ(t))``
    (module docstring).  Elsewhere identical to ``refined.sample``.
    """

    def __init__(self, refined, ff_speed: float = FF_SPEED, ff_omega: float = FF_OMEGA):
        ff = float(ff_speed)
        self.ff_omega = float(ff_omega)
        if not math.isfinite(ff) or ff <= 0:
            raise ValueError(f"ff_speed must be a positive number [m/s], got {ff_speed!r}")
        self.refined = refined
        self.ff_speed = ff
        fast = np.flatnonzero(np.abs(np.asarray(refined.v)) >= ff)
        self.t_go = float(refined.t[fast[0]]) if fast.size else float(refined.t[-1])
        self.end_time = float(refined.end_time)
        self.duration = float(refined.duration)

    def sample_many(self, ts):
        ts = np.atleast_1d(np.asarray(ts, dtype=float))
        P, V, A = (np.array(a) for a in self.refined.sample(ts))
        early = (ts >= self.refined.t[0]) & (ts < self.t_go)
        if early.any():
            idx = np.flatnonzero(early)
            _, w = self.refined.controls(ts[idx])
            idx, w = idx[np.abs(w) >= self.ff_omega], w[np.abs(w) >= self.ff_omega]  # only while turning
            _, _, th = self.refined.pose(ts[idx])
            c, s = np.cos(th), np.sin(th)
            V[idx] = self.ff_speed * np.column_stack([c, s])
            A[idx] = (self.ff_speed * w)[:, None] * np.column_stack([-s, c])
        return P, V, A

    def sample(self, t):
        if np.ndim(t) == 0:
            P, V, A = self.sample_many(np.array([float(t)]))
            return P[0], V[0], A[0]
        return self.sample_many(t)


@dataclass(frozen=True, kw_only=True)
class CaseSetup:
    """One planned case: scenario, plan outcome and the dense GP paths."""

    name: str
    scenario: object
    outcome: object
    """server.planning.PlanOutcome."""
    plan_time_s: float
    """[s] wall time of plan_scenario."""


def prepare_case(name: str, *, planner_overrides: dict | None = None, plan_scenario=None) -> CaseSetup:
    """Load ``name`` and plan its leaders with ``plan_scenario(scenario, overrides=...) -> PlanOutcome``
    (:func:`server.planning.plan_scenario`, formation factor on)."""
    from maps.scenario import load_scenario

    if plan_scenario is None:
        raise ValueError(f"refine case {name!r} plans its leaders: pass plan_scenario= (e.g. "
                         "server.planning.plan_scenario; `tvf bench refine` and server.experiments.refine pass it)")
    sc = load_scenario(name)
    t0 = time.perf_counter()
    out = plan_scenario(sc, overrides=planner_overrides)
    return CaseSetup(name=name, scenario=sc, outcome=out, plan_time_s=time.perf_counter() - t0)


def _dense_path(traj, step: float = 0.002) -> np.ndarray:
    """GP path positions sampled every DT then densified so consecutive points are ≤ ``step`` apart."""
    t = np.arange(traj.times[0], traj.times[-1] + 0.5 * DT, DT)
    P = np.asarray(traj.sample(t)[0])[:, :2]
    seg = np.hypot(*np.diff(P, axis=0).T)
    n = np.maximum(1, np.ceil(seg / step).astype(int))
    k = np.repeat(np.arange(len(seg)), n)
    s = np.concatenate([np.arange(m) / m for m in n])[:, None]
    return np.vstack([P[k] + s * (P[k + 1] - P[k]), P[-1:]])


def _window(e: np.ndarray, T: np.ndarray, t_hi: float | None):
    m = T <= t_hi + 1e-9 if t_hi is not None else np.ones_like(T, dtype=bool)
    x = e[m]
    return float(np.sqrt(np.mean(x * x))), float(np.max(x))


def _r(x, nd=9):
    return None if x is None or not math.isfinite(x) else round(float(x), nd)


def _simulate(scenario, aid: str, start_xy, theta0: float, reference, t_max: float, controller_overrides=None):
    from controllers.graph import CommGraph
    from controllers.models import AgentConfig
    from controllers.simulate import SimConfig, Simulation, Team
    from controllers.sliding_mode import make_controller

    agent = AgentConfig(id=aid, type="burger", start=(float(start_xy[0]), float(start_xy[1]), float(theta0)),
                        v_max=V_MAX, omega_max=OMEGA_MAX)
    team = Team(agents=(agent,), graph=CommGraph.complete((aid,), (aid,)))
    ctrl = make_controller("tsmc", {**scenario.section("controller"), **(controller_overrides or {})})
    cfg = SimConfig(dt=DT, t_max=t_max, goal_tolerance=GOAL_TOLERANCE, collision="count", stop_on_goal=True)
    sim = Simulation(team, ctrl, reference, world=scenario.world, config=cfg)
    t0 = time.perf_counter()
    res = sim.run()
    return res, time.perf_counter() - t0


def _split_overrides(overrides):
    """``overrides`` -> (RefineParams fields, TSMC parameters (``tsmc_`` prefix stripped), ff_speed)."""
    from dataclasses import fields

    from planner.refine import RefineParams

    names = {f.name for f in fields(RefineParams)}
    rp, cp, ff = {}, {}, FF_SPEED
    for k, v in (overrides or {}).items():
        if k == "ff_speed":
            ff = float(v)
        elif k.startswith("tsmc_"):
            cp[k[5:]] = v
        elif k in names:
            rp[k] = v
        else:
            raise ValueError(f"unknown refine bench override {k!r}: use a RefineParams field "
                             f"({', '.join(sorted(names))}), tsmc_<controller parameter> or ff_speed")
    return rp, cp, ff


def run_heading(case: CaseSetup, aid: str, heading: str, *, overrides: dict | None = None,
                variants=VARIANTS) -> tuple[list[dict], dict]:
    """The runs of one leader and one initial heading; returns (rows, traces for the figure)."""
    from planner.refine import RefineParams, refine

    if heading not in HEADINGS:
        raise ValueError(f"unknown heading {heading!r}; headings: {', '.join(HEADINGS)}")
    bad = [v for v in variants if v not in VARIANTS]
    if bad:
        raise ValueError(f"unknown variant(s) {bad}; variants: {', '.join(VARIANTS)}")
    rp, cp, ff = _split_overrides(overrides)
    sc, out = case.scenario, case.outcome
    spec = {a.id: a for a in sc.agents}[aid]
    gp = out.result.trajectories[aid]
    theta0 = float(math.remainder(float(spec.start[2]) + HEADINGS[heading], 2 * math.pi))
    start_xy = np.asarray(spec.start[:2], dtype=float)
    t_max = float(gp.end_time) + EXTRA_TIME
    need_ref = any(v not in ("gp", "refined_gpgrid") for v in variants)
    refined = refined_gpgrid = None
    prm = RefineParams.for_robot("burger", **{"omega_max": OMEGA_MAX, "v_max": V_MAX, "allow_reverse": False,
                                              "control_period_s": DT, **rp})
    if need_ref:
        refined = refine(gp, theta0=theta0, params=prm, sdf=out.setup.problem.sdf)
    if "refined_gpgrid" in variants:  # the same refinement on the GP's own (split) time grid
        refined_gpgrid = refine(gp, theta0=theta0, params=replace(prm, control_period_s=None),
                                sdf=out.setup.problem.sdf)
    path = _dense_path(gp)
    from scipy.spatial import cKDTree

    tree = cKDTree(path)
    base = {"case": case.name, "leader": aid, "role": out.setup.roles.get(aid), "heading": heading,
            "heading_offset_deg": round(math.degrees(HEADINGS[heading]), 3), "theta0_rad": round(theta0, 6),
            "plan_status": str(out.result.status)}
    tg = np.arange(gp.times[0], gp.times[-1] + 0.5 * DT, DT)
    rows, traces = [], {"gp_path": path, "gp_timed": np.asarray(gp.sample(tg)[0])[:, :2], "refined_path": None,
                        "runs": {}}
    if refined is not None or refined_gpgrid is not None:
        r0 = refined if refined is not None else refined_gpgrid
        ts = np.arange(r0.t[0], r0.t[-1] + 0.5 * DT, DT)
        traces["refined_path"] = np.asarray(r0.sample(ts)[0])
    for variant in variants:
        if variant == "gp":
            ref, own = gp, gp
        elif variant == "refined":
            ref, own = refined, refined
        elif variant == "refined_gpgrid":
            ref, own = refined_gpgrid, refined_gpgrid
        elif variant == "refined_vel":
            ref, own = VelocityOnly(refined), refined
        else:
            ref, own = HeadingFeedForward(refined, ff), refined
        res, wall = _simulate(sc, aid, start_xy, theta0, ref, t_max, cp)
        T = res.times
        P = res.positions[:, 0]
        Pr = np.asarray(own.sample(T)[0])[:, :2]
        e = np.hypot(*(P - Pr).T)
        dev = tree.query(P)[0]
        r5, m5 = _window(e, T, 5.0)
        r10, m10 = _window(e, T, 10.0)
        rall, mall = _window(e, T, None)
        d10, _ = _window(dev, T, 10.0)
        dall, dmax = _window(dev, T, None)
        final = float(np.hypot(*(P[-1] - np.asarray(own.sample(float(own.end_time))[0])[:2])))
        m = res.metrics
        row = {**base, "variant": variant, "status": res.status, "t_end_s": _r(res.t_end, 3),
               "track_rms_5s_m": _r(r5), "track_max_5s_m": _r(m5), "track_rms_10s_m": _r(r10),
               "track_max_10s_m": _r(m10), "track_rms_m": _r(rall), "track_max_m": _r(mall), "gp_dev_rms_10s_m": _r(d10), "gp_dev_rms_m": _r(dall),
               "gp_dev_max_m": _r(dmax), "final_error_m": _r(final),
               "min_clearance_m": _r(m.min_clearance_m) if m.min_clearance_m is not None else None,
               "collisions": int(m.collisions), "sim_wall_s": _r(wall, 3)}
        if variant == "gp":
            row.update(refine_status=None, refine_success=None, refine_solve_time_s=None, refine_iterations=None,
                       refine_min_clearance_m=None, refine_max_tube_m=None)
        else:
            rr = refined_gpgrid if variant == "refined_gpgrid" else refined
            row.update(refine_status=rr.status, refine_success=bool(rr.success),
                       refine_solve_time_s=_r(rr.solve_time_s, 4), refine_iterations=int(rr.iterations),
                       refine_min_clearance_m=_r(rr.min_clearance_m),
                       refine_max_tube_m=_r(rr.max_tube_deviation_m))
        row["converged"] = bool(res.status == "goal" and m.collisions == 0
                                and (variant == "gp" or bool(row["refine_success"])))
        rows.append(row)
        traces["runs"][variant] = {"t": T, "p": P, "e": e}
    gp_row = next((r for r in rows if r["variant"] == "gp"), None)
    for row in rows:
        for key, src in (("ratio_rms_5s", "track_rms_5s_m"), ("ratio_max_5s", "track_max_5s_m"),
                         ("ratio_rms_10s", "track_rms_10s_m")):
            if row["variant"] == "gp" or gp_row is None or not gp_row[src]:
                row[key] = None
            else:
                row[key] = _r(row[src] / gp_row[src], 6)
    return [{k: r[k] for k in ROW_FIELDS} for r in rows], traces


def run_suite(*, cases=None, headings=None, leaders=None, variants=VARIANTS, overrides=None, plot_dir=None,
              progress=None, plan_scenario=None) -> dict:
    """Every case × leader × heading; returns ``{"rows", "markdown", "figures"}``.

    ``cases`` (default :data:`CASES`), ``headings`` (names of :data:`HEADINGS`, default all), ``leaders``
    (agent ids; default every planned leader), ``variants`` (default :data:`VARIANTS`), ``overrides``
    (RefineParams fields, ``tsmc_<name>`` controller parameters, ``ff_speed``), ``plot_dir`` (one figure per
    case, ``refine_<case>.png``), ``progress(label, fraction)``, ``plan_scenario`` (:func:`prepare_case`).
    """
    cases = tuple(cases) if cases else CASES
    bad = [c for c in cases if c not in CASES]
    if bad:
        raise ValueError(f"unknown refine case(s) {', '.join(bad)}; cases: {', '.join(CASES)}")
    headings = tuple(headings) if headings else tuple(HEADINGS)
    bad = [h for h in headings if h not in HEADINGS]
    if bad:
        raise ValueError(f"unknown heading(s) {', '.join(bad)}; headings: {', '.join(HEADINGS)}")
    _split_overrides(overrides)  # fail early on bad names
    rows, figures, traces_all = [], [], {}
    n_total = len(cases) * len(headings)
    done = 0
    for name in cases:
        if progress is not None:
            progress(f"refine {name}: planning", done / n_total)
        case = prepare_case(name, plan_scenario=plan_scenario)
        ids = [a for a in case.outcome.setup.leaders if leaders is None or a in leaders]
        case_traces = {}
        for h in headings:
            if progress is not None:
                progress(f"refine {name} {h} ({done + 1}/{n_total})", done / n_total)
            for aid in ids:
                r, tr = run_heading(case, aid, h, overrides=overrides, variants=variants)
                rows.extend(r)
                case_traces[(aid, h)] = tr
            done += 1
            if progress is not None:
                progress(f"refine {name} {h} ({done}/{n_total})", min(done / n_total, 0.999))
        traces_all[name] = (case, case_traces)
        if plot_dir is not None:
            figures.append(plot_case(case, case_traces, Path(plot_dir) / f"refine_{name}.png"))
    return {"rows": rows, "markdown": markdown(rows) + "\n" + findings(rows), "figures": figures,
            "traces": traces_all}


# ------------------------------------------------------------------------------------------- report
def _f(x, nd=3, scale=1.0):
    return "—" if x is None else f"{x * scale:.{nd}f}"


def _mean(sel, variant, key):
    v = [d[variant][key] for d in sel if variant in d and d[variant][key] is not None]
    return sum(v) / len(v) if v else None


def _max(sel, variant, key):
    v = [d[variant][key] for d in sel if variant in d and d[variant][key] is not None]
    return max(v) if v else None


def _by_run(rows):
    by = {}
    for r in rows:
        by.setdefault((r["case"], r["leader"], r["heading"]), {})[r["variant"]] = r
    return by


def markdown(rows: list[dict]) -> str:
    """Tables: one line per case × leader × heading (errors in mm), then the mean ratios per heading."""
    from .tables import md_table

    by = _by_run(rows)
    lines = []
    for (case, aid, h), d in by.items():
        g, rf, gg, vel, ff = (d.get("gp"), d.get("refined"), d.get("refined_gpgrid"), d.get("refined_vel"),
                              d.get("refined_ff"))
        any_r = rf or vel or ff or gg
        runs = [x for x in (g, rf, gg, vel, ff) if x]
        lines.append([
            case.replace("ch5_gp_", ""), f"{aid} ({runs[0]['role']})", h,
            f"{any_r['refine_status']} {any_r['refine_solve_time_s']:.2f} s" if any_r else "—",
            _f(g and g["track_rms_5s_m"], 3, 1000), _f(rf and rf["track_rms_5s_m"], 4, 1000),
            _f(rf and rf["ratio_rms_5s"], 4),
            _f(g and g["track_max_5s_m"], 3, 1000), _f(rf and rf["track_max_5s_m"], 4, 1000),
            _f(g and g["track_rms_10s_m"], 3, 1000), _f(rf and rf["track_rms_10s_m"], 4, 1000),
            _f(rf and rf["ratio_rms_10s"], 4),
            _f(gg and gg["track_rms_5s_m"], 3, 1000), _f(gg and gg["ratio_rms_5s"], 3),
            _f(vel and vel["track_rms_5s_m"], 2, 1000), _f(vel and vel["ratio_rms_5s"], 2),
            _f(ff and ff["track_rms_5s_m"], 2, 1000), _f(ff and ff["ratio_rms_5s"], 2),
            " / ".join(_f(x["track_max_m"], 3, 1000) for x in runs),
            " / ".join(_f(x["gp_dev_rms_10s_m"], 2, 1000) for x in runs),
            " / ".join(_f(x["final_error_m"], 2, 1000) for x in runs),
            " / ".join(_f(x["min_clearance_m"], 3) for x in runs),
            " / ".join(str(x["collisions"]) for x in runs),
        ])
    head = ["case", "leader", "Δθ0 [°]", "refine", "GP RMS 5 s", "ref RMS 5 s", "ratio", "GP max 5 s",
            "ref max 5 s", "GP RMS 10 s", "ref RMS 10 s", "ratio 10 s", "gpgrid RMS 5 s", "gpgrid ratio",
            "vel RMS 5 s", "vel ratio", "ff RMS 5 s", "ff ratio", "max whole run (gp/ref/gpgrid/vel/ff)",
            "GP-path dev. 10 s (gp/ref/gpgrid/vel/ff)", "final (gp/ref/gpgrid/vel/ff)",
            "min clearance [m] (gp/ref/gpgrid/vel/ff)", "collisions"]
    out = [md_table(head, lines)]
    summ = []
    for h in HEADINGS:
        sel = [d for (c, a, hh), d in by.items() if hh == h]
        if not sel:
            continue
        summ.append([h, len(sel), _f(_mean(sel, "gp", "track_rms_5s_m"), 3, 1000),
                     _f(_mean(sel, "refined", "track_rms_5s_m"), 4, 1000),
                     _f(_mean(sel, "refined", "ratio_rms_5s"), 4), _f(_max(sel, "refined", "ratio_rms_5s"), 4),
                     _f(_mean(sel, "refined", "ratio_rms_10s"), 4), _f(_max(sel, "refined", "ratio_max_5s"), 4),
                     _f(_mean(sel, "refined_gpgrid", "ratio_rms_5s"), 3),
                     _f(_max(sel, "refined_gpgrid", "ratio_rms_5s"), 3),
                     _f(_mean(sel, "refined_vel", "ratio_rms_5s"), 2), _f(_mean(sel, "refined_ff", "ratio_rms_5s"), 2),
                     " / ".join(_f(_mean(sel, v, "track_max_m"), 3, 1000) for v in VARIANTS)])
    out.append(md_table(["Δθ0 [°]", "runs", "GP RMS 5 s", "ref RMS 5 s", "mean ratio 5 s", "max ratio 5 s",
                         "mean ratio 10 s", "max ratio of the 5-s max", "gpgrid mean ratio 5 s",
                         "gpgrid max ratio 5 s", "vel mean ratio 5 s", "ff mean ratio 5 s",
                         "mean max whole run (gp/ref/gpgrid/vel/ff)"], summ))
    return ("Errors in mm unless marked. `GP`: the TSMC tracking the GP trajectory; `ref`: tracking the refined "
            "trajectory (heading-aware reference: the TSMC takes θ_d, ω_d from it; nodes on the 0.02 s control "
            "period); `gpgrid`: the same, refined on the GP's own time grid (intervals split evenly, "
            "`control_period_s=None`: controls change inside control steps); `vel`: the refined "
            "trajectory read from its velocity only (`VelocityOnly`: the TSMC derives θ_d from the reference "
            "velocity, the behaviour before heading-aware references); `ff`: `vel` plus the old heading "
            "feed-forward during the initial turn on the spot (`HeadingFeedForward`, 0.02 m/s); ratio = variant / "
            "GP tracking error to its own reference.\n\n"
            + out[0] + "\nMean (and max) over cases and leaders, per initial heading offset:\n\n" + out[1])


GOAL_RATIO = 0.5
"""Issue 11's goal: refined / GP first-5-s RMS tracking error ≤ this at every initial heading (every run)."""


def findings(rows: list[dict]) -> str:
    """A short reading of the rows with their numbers (mean ratios per heading, the goal, collisions)."""
    by = _by_run(rows)
    parts, worst = [], None
    for h in HEADINGS:
        sel = [d for (c, a, hh), d in by.items() if hh == h]
        g = _mean(sel, "gp", "track_rms_5s_m")
        if g is None:
            continue
        txt = f"Δθ0 = {h}°: GP first-5-s RMS {1000 * g:.3f} mm"
        rf, rmax = _mean(sel, "refined", "ratio_rms_5s"), _max(sel, "refined", "ratio_rms_5s")
        if rf is not None:
            txt += f", refined/GP {rf:.4f} (max {rmax:.4f})"
            worst = rmax if worst is None else max(worst, rmax)
        for v, lab in (("refined_gpgrid", "GP-grid"), ("refined_vel", "velocity-only"),
                       ("refined_ff", "velocity-only+ff")):
            x = _mean(sel, v, "ratio_rms_5s")
            if x is not None:
                txt += f", {lab}/GP {x:.3f}"
        parts.append(txt)
    coll = sum(r["collisions"] for r in rows)
    bad = sum(1 for r in rows if not r["converged"])
    goal = "" if worst is None else (f" Goal refined/GP ≤ {GOAL_RATIO} in every run: "
                                     f"{'met' if worst <= GOAL_RATIO else 'NOT met'} (worst {worst:.4f}).")
    return ("Reading (means over cases and leaders): " + "; ".join(parts) + "." + goal + f" Collisions over all "
            f"runs: {coll}; runs not ending at the goal collision-free: {bad}.\n")


def plot_case(case: CaseSetup, traces: dict, out_path, *, zoom_s: float = 8.0) -> Path:
    """Figure of one case, one column per initial heading: the GP and refined paths with the driven paths over
    the map (every leader), a zoom on the first leader's first ``zoom_s`` seconds (y stretched) and the
    tracking error over the first 15 s.  Returns the written path."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from maps.plots import draw_world

    heads = [h for h in HEADINGS if any(k[1] == h for k in traces)]
    aids = list(dict.fromkeys(k[0] for k in traces))
    fig, axes = plt.subplots(3, len(heads), figsize=(4.6 * len(heads), 11.5), squeeze=False)
    colour = {"gp": "tab:blue", "refined": "tab:red", "refined_gpgrid": "tab:brown", "refined_vel": "tab:purple",
              "refined_ff": "tab:green"}

    def paths(ax, tr, t_hi, lab):
        m = None if t_hi is None else slice(0, int(round(t_hi / DT)) + 1)
        gp = tr["gp_path"] if m is None else tr["gp_timed"][m]
        ax.plot(*gp.T, color="k", ls="--", lw=1.0, label="GP path" if lab else None)
        if tr["refined_path"] is not None:
            rp = tr["refined_path"] if m is None else tr["refined_path"][m]
            ax.plot(*rp.T, color="tab:orange", ls=":", lw=1.8, label="refined path" if lab else None)
        for v, run in tr["runs"].items():
            p = run["p"] if m is None else run["p"][run["t"] <= t_hi]
            ax.plot(*p.T, color=colour[v], lw=0.9, alpha=0.9, label=f"driven: {v}" if lab else None)

    for j, h in enumerate(heads):
        ax_w, ax_z, ax_e = axes[0, j], axes[1, j], axes[2, j]
        draw_world(ax_w, case.scenario.world)
        for ai, aid in enumerate(aids):
            tr = traces.get((aid, h))
            if tr is None:
                continue
            paths(ax_w, tr, None, ai == 0)
            if ai == 0:
                paths(ax_z, tr, zoom_s, True)
                ax_z.plot(*tr["gp_path"][0], "kx")
            for v, run in tr["runs"].items():
                m = run["t"] <= 15.0
                ax_e.plot(run["t"][m], 1000 * run["e"][m], color=colour[v], ls="-" if ai == 0 else "--",
                          label=f"{aid}: {v}")
        ax_w.set_title(f"Δθ0 = {h}°")
        ax_z.set_title(f"{aids[0]}, first {zoom_s:g} s (y stretched)")
        ax_z.set_xlabel("x [m]")
        ax_z.set_ylabel("y [m]")
        ax_z.grid(alpha=0.3)
        ax_e.set_xlabel("t [s]")
        ax_e.set_ylabel("tracking error to own reference [mm]")
        ax_e.grid(alpha=0.3)
    axes[0, 0].legend(fontsize=7, loc="upper right")
    axes[1, 0].legend(fontsize=7)
    axes[2, 0].legend(fontsize=7, ncol=2)
    fig.suptitle(f"{case.name}: TSMC tracking the GP vs the refined leader trajectories "
                 f"(plan {case.outcome.result.status})")
    fig.tight_layout()
    out = Path(out_path)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return out


def bench(*, cases=None, plot_dir=None, overrides=None, progress=None, plan_scenario=None, headings=None) -> dict:
    """Adapter for ``server.commands.bench`` (``SUITES["refine"]``).

    ``cases``: any of :data:`CASES` (default all); ``overrides``: RefineParams fields, ``tsmc_<name>``
    TSMC parameters, ``ff_speed``; ``plot_dir``: one figure per case.  Returns ``{"rows", "markdown"}`` (rows:
    :data:`ROW_FIELDS`, ``converged`` as in the module docstring).  ``plan_scenario``: :func:`prepare_case`;
    ``headings``: names of :data:`HEADINGS` (default all; ``tvf bench refine --quick``: ``0`` only).
    """
    from .progress import suite_hook

    progress = suite_hook(progress)
    res = run_suite(cases=cases, headings=headings, overrides=overrides, plot_dir=plot_dir, progress=progress,
                    plan_scenario=plan_scenario)
    progress("refine", 1.0)
    md = "## GP vs refined leader trajectories: tracking error\n\n" + res["markdown"]
    return {"rows": res["rows"], "markdown": md, "figures": [str(p) for p in res["figures"]]}
