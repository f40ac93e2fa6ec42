"""Chapter 3 reproduction cases (SPEC §3.5): single-agent tracking and the six-agent team.

Cases (each run with ``smc`` and ``tsmc``):

* ``spiral`` — one Crazyflie from (0, 0) tracks an Archimedean spiral
  (centre (0, 0), r = 0.5 m + 0.05 m/s · t, 0.2 rad/s) for 60 s under a small
  constant wind (0.02 m/s² in x) and gusts (0.15 m/s² for 0.5 s, 0.1 per second)
  so the two laws' precision differs (Figs 3.2 / 3.11);
* ``point`` — one 2WMR from (0, 0) heading +x to the point (0, 2) (Fig 3.3);
  SMC drives the hand point there, TSMC the centre;
* ``line`` — one 2WMR from the origin heading +x tracks the line y = x
  travelled at 0.1 m/s (Fig 3.12);
* ``consensus`` — three quadrotors + three 2WMRs from seeded random starts in
  [-5, 5]² reach consensus at the VL (0, 0) (δ = 0; Figs 3.5 / 3.13);
* ``formation`` — triangle (2WMR i under quadrotor i) with quadrotor 1 at
  (-5, -10) from the bundled scenario's starts (Figs 3.6 / 3.14);
* ``moving`` — the same triangle while the VL moves along x = y/2 at 0.2 m/s
  from (-5, -10) (Fig 3.9 a–c); ``moving_disturbed`` adds a constant
  0.05 m/s² push in +x on the quadrotors plus gusts (Fig 3.9 d–f, 3.15).

Topology (thesis Fig 3.4, as in ``maps/data/scenarios/ch3_six_agents.yaml``): q1
pinned to the VL; a chain q1 → q2 → q3; each 2WMR receives its quadrotor and
one other 2WMR (g1 ← q1, g3; g2 ← q2, g1; g3 ← q3, g2).  The quadrotors fly at
1.0, 1.5 and 2.0 m so that consensus (all at one point) is not a mid-air
collision; 2WMRs meeting at one point do touch — consensus runs count
collisions instead of stopping.

Choices where the thesis is silent or physically inconsistent:

* The thesis' disturbance "constant force of 1 N" would be 37 m/s² on a 27 g
  Crazyflie (far outside the linear model); we apply 0.05 m/s², i.e. 1.35 mN,
  below the reaching gain η = 0.1 so the sliding mode can reject it.
* Convergence tolerance 0.1 m on the team formation error (max over agents);
  0.2 m for ``moving_disturbed`` (the gusts keep kicking the team, so the
  error lives in a band rather than settling).

Why our times differ from the thesis' (≈50 s SMC / ≈30 s TSMC consensus,
≈65 s formation): with the reaching law ``ṡ = -η sat(s)`` and η = 0.1 the
sliding variable falls at most 0.1 per second, so an agent whose surface
starts at |s(0)| needs at least |s(0)| / η seconds; s ≈ e_p (SMC) or
e_p + |e_p|^{5/7} (TSMC), so TSMC's reaching phase is the longer one for
errors above ~1 m, and the 16 m from q1's start to (-5, -10) take ≥ 140 s.
Each row reports that bound (``reaching_bound_s``).  The SMC 2WMRs are
slower still: the hand-point law closes its local error at η/γ = 0.05 m/s
per axis (γ = 2 neighbours), which is what sets the SMC consensus time.  The
``tuned`` variant adds a proportional reaching term (ṡ = -η sat(s) - 0.05 s)
and lands near the thesis' times with the tilt still below 10°.

Under the constant push the TSMC quadrotors hold their slots to ~1 mm while
the SMC ones sit ~5 cm off: holding against d needs a steady tilt θ = -d/g,
which the SMC surface λ0 e_p + λ1 e_v + g e_θ can only balance with
e_p = d/λ0, whereas the terminal term c3 sig(e_p)^{5/7} balances it with
e_p ≈ (d/g)^{7/5}.  The 2WMRs' residual error in the disturbed moving case
comes from their speed limit (0.22 m/s against a 0.2 m/s reference: the
plant clips the velocity feed-forward's positive excursions but not the
negative ones).
"""
from __future__ import annotations

import math
from dataclasses import replace
from pathlib import Path

import numpy as np

from controllers.graph import CommGraph
from controllers.models import AgentConfig, Disturbance
from controllers.reference import LineReference, PointReference, SpiralReference
from controllers.simulate import SimConfig, Simulation, Team
from controllers.sliding_mode import make_controller

__all__ = ["CASES", "VARIANTS", "THESIS", "IDS", "TOPOLOGY", "build_case", "run_case", "bench", "markdown_table"]

CASES = ("spiral", "point", "line", "consensus", "formation", "moving", "moving_disturbed")
THESIS = {  # thesis' reported convergence times [s]
    ("consensus", "smc"): 50.0, ("consensus", "tsmc"): 30.0,
    ("formation", "smc"): 65.0, ("formation", "tsmc"): 65.0,
    ("moving", "smc"): 90.0,
}
IDS = ("q1", "q2", "q3", "g1", "g2", "g3")
TOPOLOGY = {"q1": [], "q2": ["q1"], "q3": ["q2"], "g1": ["q1", "g3"], "g2": ["q2", "g1"], "g3": ["q3", "g2"]}
PINNED = ("q1",)
# bundled scenario ch3_six_agents: starts (x, y, θ)
STARTS = {"q1": (3.0, 4.0, 0.0), "q2": (-6.0, 2.0, 0.0), "q3": (5.0, -7.0, 0.0),
          "g1": (-2.0, -3.0, 0.5), "g2": (1.0, 6.0, -1.0), "g3": (-4.0, -6.0, 2.0)}
TRIANGLE = {"q1": (0.0, 0.0), "q2": (-1.5, -2.6), "q3": (1.5, -2.6)}
HEIGHTS = {"q1": 1.0, "q2": 1.5, "q3": 2.0}
Q1_GOAL = (-5.0, -10.0)
LINE_DIR = math.atan2(2.0, 1.0)  # x = y / 2
TOL = 0.1
TOL_DISTURBED = 0.2  # [m] the gusts keep kicking the team: convergence = entering (and staying in) a 0.2 m band
STEADY_WINDOW = 50.0  # [s] steady-state errors are means over the last 50 s
# parameter variants: the thesis' gains, and the same laws with a proportional reaching term k s
# (ṡ = -η sat(s) - k s), which removes the |s(0)|/η reaching-time floor while the tilt stays < 10°
VARIANTS = {
    "thesis": {"smc": {}, "tsmc": {}},
    "tuned": {"smc": {"quad_k": 0.05, "ground_k": 0.05}, "tsmc": {"quad_k": 0.05}},
}


def _team(starts: dict, offsets: np.ndarray | None) -> Team:
    agents = []
    for i in IDS:
        if i.startswith("q"):
            agents.append(AgentConfig(id=i, type="crazyflie", start=starts[i], z=HEIGHTS[i]))
        else:
            agents.append(AgentConfig(id=i, type="burger", start=starts[i], v_max=0.22, omega_max=1.8))
    graph = CommGraph.from_neighbours(IDS, TOPOLOGY, PINNED)
    return Team(agents=tuple(agents), graph=graph, offsets=offsets)


def _triangle() -> np.ndarray:
    return np.array([TRIANGLE["q" + i[1]] for i in IDS], dtype=float)


def random_starts(seed: int, half_width: float = 5.0) -> dict:
    rng = np.random.default_rng(seed)
    xy = rng.uniform(-half_width, half_width, (len(IDS), 2))
    th = rng.uniform(-math.pi, math.pi, len(IDS))
    return {i: (float(xy[k, 0]), float(xy[k, 1]), float(th[k]) if i.startswith("g") else 0.0) for k, i in enumerate(IDS)}


def build_case(name: str, controller: str = "tsmc", *, variant: str = "thesis", seed: int = 0,
               overrides: dict | None = None, dt: float = 0.01) -> tuple[Simulation, dict]:
    """The :class:`Simulation` of one case and a dict of case facts (transient, goal, ...).

    ``variant`` picks a parameter set of :data:`VARIANTS`; ``overrides`` (flat
    controller parameter names, see :func:`controllers.sliding_mode.make_controller`)
    apply on top.
    """
    if name not in CASES:
        raise ValueError(f"unknown ch3 case {name!r}; cases: {', '.join(CASES)}")
    if variant not in VARIANTS:
        raise ValueError(f"unknown ch3 variant {variant!r}; variants: {', '.join(VARIANTS)}")
    ctrl = make_controller(controller, {**VARIANTS[variant].get(controller, {}), **(overrides or {})})
    info: dict = {"case": name, "controller": controller}
    if name == "spiral":
        team = Team(agents=(AgentConfig(id="q1", type="crazyflie", start=(0, 0, 0), z=1.0),),
                    graph=CommGraph.independent(("q1",)))
        ref = SpiralReference(center=(0.0, 0.0), growth=0.05, omega=0.2, radius0=0.5)
        dist = Disturbance(constant=(0.02, 0.0), gust_rate=0.1, gust_amplitude=0.15, gust_duration=0.5)
        cfg = SimConfig(dt=dt, t_max=60.0, stop_on_goal=False, convergence_tolerance=TOL, seed=seed)
        info["transient_s"] = 20.0
        return Simulation(team, ctrl, ref, config=cfg, disturbance=dist), info
    if name in ("point", "line"):
        team = Team(agents=(AgentConfig(id="g1", type="burger", start=(0, 0, 0)),), graph=CommGraph.independent(("g1",)))
        if name == "point":
            ref = PointReference(point=(0.0, 2.0))
            cfg = SimConfig(dt=dt, t_max=60.0, goal_tolerance=0.02, goal_hold=2.0, convergence_tolerance=0.02, seed=seed)
            info.update(goal=(0.0, 2.0), transient_s=0.0)
        else:
            ref = LineReference.along((0.0, 0.0), math.pi / 4, 0.1)
            cfg = SimConfig(dt=dt, t_max=80.0, convergence_tolerance=0.01, seed=seed)
            info["transient_s"] = 30.0
        return Simulation(team, ctrl, ref, config=cfg), info
    if name == "consensus":
        team = _team(random_starts(seed), None)
        cfg = SimConfig(dt=dt, t_max=200.0, stop_on_goal=False, collision="count", convergence_tolerance=TOL, seed=seed)
        return Simulation(team, ctrl, PointReference(point=(0.0, 0.0)), config=cfg), info
    team = _team(STARTS, _triangle())
    cfg = SimConfig(dt=dt, t_max=300.0, stop_on_goal=False, collision="count", convergence_tolerance=TOL, seed=seed)
    if name == "formation":
        return Simulation(team, ctrl, PointReference(point=Q1_GOAL), config=cfg), info
    ref = LineReference.along(Q1_GOAL, LINE_DIR, 0.2)
    dist = None
    if name == "moving_disturbed":
        dist = Disturbance(constant=(0.05, 0.0), gust_rate=0.05, gust_amplitude=0.2, gust_duration=0.5)
        cfg = replace(cfg, convergence_tolerance=TOL_DISTURBED)
    return Simulation(team, ctrl, ref, config=cfg, disturbance=dist), info


def _reaching_bound(res, eta: float) -> float | None:
    """[s] max over quadrotors and axes of |s(0)| / η (the constant-rate reaching time)."""
    q = res.quad_mask
    if not q.any() or not len(res.times):
        return None
    return float(np.abs(res.sliding[0, q]).max() / eta)


def run_case(name: str, controller: str = "tsmc", *, variant: str = "thesis", seed: int = 0,
             overrides: dict | None = None, dt: float = 0.01, progress=None) -> tuple:
    """Run one case; returns (SimResult, row dict)."""
    sim, info = build_case(name, controller, variant=variant, seed=seed, overrides=overrides, dt=dt)
    res = sim.run(progress=progress)
    m = res.metrics
    row = {
        "case": name, "controller": controller, "variant": variant, "converged": bool(m.converged),
        "convergence_time_s": _r(m.convergence_time_s, 2), "thesis_convergence_time_s": THESIS.get((name, controller)),
        "rms_error_m": _r(m.rms_error_m, 5), "peak_tilt_deg": _r(m.peak_tilt_deg, 3),
        "tilt_exceeded": bool(m.tilt_exceeded), "final_error_m": _r(m.final_error_m, 5),
        "status": res.status, "sim_time_s": _r(res.t_end, 2), "wall_time_s": _r(res.wall_time_s, 3),
        "saturated_commands": m.saturated_commands, "collisions": m.collisions,
    }
    fe = np.sqrt((res.formation_errors ** 2).sum(-1))  # (T, n)
    t = res.times
    if "transient_s" in info and info["transient_s"] > 0:
        sel = t >= info["transient_s"]
        row["rms_after_transient_m"] = _r(float(np.sqrt((fe[sel] ** 2).mean())), 6)
        row["transient_s"] = info["transient_s"]
    if name == "point":
        th = np.unwrap(res.headings[:, 0])
        row["total_turn_rad"] = _r(float(np.abs(np.diff(th)).sum()), 4)
        row["final_goal_distance_m"] = _r(float(fe[-1, 0]), 5)
        row["final_speed_mps"] = _r(float(abs(res.commands[-1, 0, 0])), 5)
    if name == "line":
        p = res.positions[:, 0]
        lat = np.abs(p[:, 0] - p[:, 1]) / math.sqrt(2.0)
        row["lateral_error_max_after_transient_m"] = _r(float(lat[t >= info["transient_s"]].max()), 6)
    if name in ("moving", "moving_disturbed", "formation", "consensus"):
        tc = m.convergence_time_s
        if tc is not None:
            row["max_error_after_convergence_m"] = _r(float(fe[t >= tc].max()), 5)
        row["reaching_bound_s"] = _r(_reaching_bound(res, sim.controller.quad.eta), 1)
        last = t >= t[-1] - STEADY_WINDOW
        q = res.quad_mask
        row["steady_error_quad_m"] = _r(float(fe[last][:, q].mean()), 5)
        row["steady_error_ground_m"] = _r(float(fe[last][:, ~q].mean()), 5)
    return res, row


def _r(x, nd):
    if x is None or (isinstance(x, float) and not math.isfinite(x)):
        return None
    return round(float(x), nd)


def markdown_table(rows: list[dict]) -> str:
    """Our numbers beside the thesis' (Chapter 3)."""
    head = ["case", "controller", "variant", "converged", "t_conv ours [s]", "t_conv thesis [s]", "reaching bound [s]",
            "RMS after conv. [m]", "RMS after transient [m]", "peak tilt [°]", "collisions", "notes"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in rows:
        notes = []
        if "final_goal_distance_m" in r:
            notes.append(f"stop {100 * r['final_goal_distance_m']:.2f} cm from goal, turned {r['total_turn_rad']:.2f} rad")
        if "lateral_error_max_after_transient_m" in r:
            notes.append(f"lateral ≤ {100 * r['lateral_error_max_after_transient_m']:.3f} cm after {r['transient_s']:.0f} s")
        if r.get("max_error_after_convergence_m") is not None:
            notes.append(f"max error after conv. {r['max_error_after_convergence_m']:.3f} m")
        if r.get("steady_error_quad_m") is not None:
            notes.append(f"last {STEADY_WINDOW:.0f} s mean error quad {100 * r['steady_error_quad_m']:.2f} cm, "
                         f"2WMR {100 * r['steady_error_ground_m']:.2f} cm")
        if r.get("tilt_exceeded"):
            notes.append("tilt > 10°!")
        f = lambda x, fmt: "–" if x is None else format(x, fmt)  # noqa: E731
        lines.append("| " + " | ".join([
            r["case"], r["controller"], r.get("variant", "thesis"), "yes" if r["converged"] else "no", f(r["convergence_time_s"], ".1f"),
            f(r.get("thesis_convergence_time_s"), ".0f"), f(r.get("reaching_bound_s"), ".0f"),
            f(r["rms_error_m"], ".2g"), f(r.get("rms_after_transient_m"), ".2g"), f(r["peak_tilt_deg"], ".2f"),
            str(r["collisions"]), "; ".join(notes)]) + " |")
    return "\n".join(lines) + "\n"


def bench(*, cases=None, controllers=("smc", "tsmc"), variants=("thesis", "tuned"), seed: int = 0, plot_dir=None,
          overrides: dict | None = None, progress=None) -> dict:
    """Run the suite; returns {"rows": [...], "markdown": str, "results": {(case, ctrl, variant): SimResult}}.

    ``progress(label, fraction)`` (label: the run, fraction: of the suite; default: plain lines on stderr,
    server.commands.progress); with ``plot_dir`` a summary
    figure per run and an SMC-vs-TSMC error figure per case and variant are written.
    """
    cases = tuple(cases) if cases else CASES
    bad = [c for c in cases if c not in CASES]
    if bad:
        raise ValueError(f"unknown ch3 case(s) {', '.join(bad)}; cases: {', '.join(CASES)}")
    bad = [v for v in variants if v not in VARIANTS]
    if bad:
        raise ValueError(f"unknown ch3 variant(s) {', '.join(bad)}; variants: {', '.join(VARIANTS)}")
    from .progress import suite_hook

    progress = suite_hook(progress)
    rows, results = [], {}
    n_runs, k = len(variants) * len(cases) * len(controllers), 0
    for variant in variants:
        for case in cases:
            for ctrl in controllers:
                label = f"{case}/{ctrl}/{variant} ({k + 1}/{n_runs})"
                progress(label, k / n_runs)
                cb = (lambda f, label=label, k=k: progress(label, min((k + f) / n_runs, 0.999)))
                res, row = run_case(case, ctrl, variant=variant, seed=seed, overrides=overrides, progress=cb)
                k += 1
                rows.append(row)
                results[(case, ctrl, variant)] = res
                if plot_dir is not None:
                    from controllers import plots

                    d = Path(plot_dir)
                    d.mkdir(parents=True, exist_ok=True)
                    plots.plot_summary(res, d / f"{case}_{ctrl}_{variant}.png",
                                       title=f"ch3 {case} — {ctrl.upper()} ({variant})")
            if plot_dir is not None and len(controllers) > 1:
                from controllers import plots

                plots.plot_error_comparison({c.upper(): results[(case, c, variant)] for c in controllers},
                                            Path(plot_dir) / f"{case}_{variant}_errors.png",
                                            title=f"ch3 {case} ({variant}): formation error")
    progress("ch3", 1.0)
    md = ("## Chapter 3 reproduction (SMC vs TSMC)\n\n"
          "`thesis`: η = 0.1, β = 0.001, c = 1 (reaching law ṡ = -η sat(s)); `tuned`: the same laws with an added "
          "proportional reaching term 0.05 s (quadrotors, and the SMC hand point). Convergence: team formation "
          f"error (max over agents) stays below {TOL} m ({TOL_DISTURBED} m with gusts); the reaching bound is max |s(0)|/η "
          "over the quadrotors.\n\n"
          + markdown_table(rows))
    return {"rows": rows, "markdown": md, "results": results}
