"""Table 4.1 of the thesis reproduced, and the APF parameter studies (`tvf bench apf`).

Everything runs through :class:`controllers.simulate.Simulation` (TSMC for the
2WMR of SPEC §3.4 + the avoidance hook of :mod:`controllers.apf`), one burger
(body radius 0.105 m, v_max 0.22 m/s, ω_max 1.8 rad/s) from (0, 0) heading
π/4 to the goal (5, 5), reached within 0.07 m, dt 0.02 s, LiDAR at 5 Hz.
Statuses: ``reached`` / ``stuck`` (no 0.05 m improvement of the distance to
the goal within 20 s) / ``collision`` / ``timeout``.

Geometry (the thesis prints no coordinates; SPEC §4.3 describes them)
--------------------------------------------------------------------
These are the worlds tuned against (all cylinders 1 m diameter, r = 0.5 m),
bundled as ``maps/data/scenarios/ch4_sim1..4.yaml`` (the experiments load
those files, so there is one source of the geometry).

* sim 1 — one cylinder nearly head-on: centre (2.45, 2.55) (0.07 m left of
  the straight line);
* sim 2 — the same cylinder 0.5 m to −x: centre (1.95, 2.55);
* sim 3 — three cylinders funnelling to a narrow gap: (1.45, 1.75) just
  left of the line, then the pair (3.73, 2.67) and (2.67, 3.73) placed
  symmetrically about the diagonal with a **0.50 m** gap between their
  surfaces (0.145 m clearance each side of the robot in the middle).  At a
  0.61 m gap a classic APF tuned to keep the novel APF's clearance still
  squeezes through; at 0.50 m it gets trapped (the local minimum the thesis
  describes) while the novel APF passes;
* sim 4 — a long wall (2.82 m, 0.1 m thick) from (0.3, 2.2) to (2.8, 0.9)
  across the direct route, *oblique* to it (the thesis: "the agent gradually
  approaches the wall until a sufficiently large force causes it to align
  parallel with the wall, tracking along this way until passing the
  corner"), then cylinders at (3.9, 2.6) and (3.8, 4.1).  A wall exactly
  perpendicular to the route and symmetric about it (the bundled
  ``ch4_sim4.yaml``) is a dead end for any purely reactive method with this
  tracker: facing along the wall the goal is more than 90° off the heading,
  so the TSMC's along-track speed is 0 and the robot stops there (we
  measured it: ``stuck`` for every gain tried), hence the oblique wall.

The chattering check uses sim 3's layout.  The head-on check (an obstacle
exactly on the line) uses :data:`HEAD_ON_OBSTACLE` (2.5, 2.5).

Classic tuning (honest, same field radius)
------------------------------------------
A weaker classic field always gives a shorter, faster classic path — until
the robot scrapes the obstacles — so "best time and distance" needs a safety
condition, otherwise the optimum is ω_R → 0.  We use *equal safety*: the
classic gain ω_R is swept over :data:`CLASSIC_OMEGA_SWEEP` with every other
gain (P_r, k_l, k_α) equal to the novel APF's, and the chosen ω_R is the one
with the smallest mean of (distance / 7.00 m + time / 31.8 s) over sims 1–2
among those that reach both goals without collision and keep at least the
novel APF's minimum clearance over sims 1–2.  The whole sweep (all four
sims) is written to the JSON and the Markdown so the choice can be checked.
"""
from __future__ import annotations

import argparse
import json
import math
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

__all__ = [
    "ch4_obstacles", "HEAD_ON_OBSTACLE", "THESIS_TABLE_4_1", "CLASSIC_OMEGA_SWEEP", "ch4_scenario", "run_case",
    "classic_sweep", "select_classic", "table_4_1", "check_ordering", "c_sweep", "chattering", "factor_sweep",
    "factor_traces", "run_suite", "add_arguments", "markdown_table", "suite", "bench", "write_figures",
]

CIRCLE_R = 0.5


def ch4_obstacles(sim: int) -> tuple:
    """Obstacles of Table 4.1's simulation ``sim`` (1–4) as scenario-file entries, read from the bundled file."""
    from maps.scenario import load_scenario

    return tuple(p.to_dict() for p in load_scenario(f"ch4_sim{sim}").world.primitives)


HEAD_ON_OBSTACLE = ({"type": "circle", "center": [2.5, 2.5], "radius": CIRCLE_R},)
SIM_DESCRIPTIONS = {
    1: "one obstacle nearly head-on",
    2: "same obstacle 0.5 m to the left (-x)",
    3: "three obstacles funnelling to a narrow gap",
    4: "long wall blocking the direct route, then two cylinders",
}
THESIS_TABLE_4_1 = {  # sim: (classic dist, novel dist, classic time, novel time); None = not reported / failed
    1: (8.04, 7.36, 50.2, 35.9),
    2: (7.65, 7.18, 40.9, 34.8),
    3: (None, 7.78, None, 38.5),
    4: (None, None, None, None),
}
TUNED_CLASSIC_OMEGA_R = 0.2
"""[m²] the classic APF's ω_R chosen by :func:`select_classic` on the full sweep (equal-safety rule, see the
module docstring); `tvf sim --apf classic` uses it so a single run matches the Table 4.1 rows.  The bench
re-derives it every run and reports any difference."""
CLASSIC_OMEGA_SWEEP = (0.005, 0.01, 0.02, 0.03, 0.05, 0.08, 0.12, 0.2, 0.3)
STRAIGHT_M, STRAIGHT_S = 7.00, 31.8
START = (0.0, 0.0, math.pi / 4)
GOAL = (5.0, 5.0)
SIM_DEFAULTS = {"dt": 0.02, "t_max": 150.0, "goal_tolerance": 0.07, "stuck_window": 20.0, "stuck_threshold": 0.05}
STATUS_NAMES = {"goal": "reached", "stuck": "stuck", "collision": "collision", "timeout": "timeout"}


# --------------------------------------------------------------------------- scenarios
def _doc(name: str, obstacles, description: str = "") -> dict:
    return {
        "schema": "tvf.scenario/1", "name": name, "description": description,
        "world": {"bounds": [-1, -1, 6, 6], "resolution": 0.02, "obstacles": [dict(o) for o in obstacles]},
        "team": [{"id": "r1", "type": "burger", "start": list(START), "limits": {"v_max": 0.22, "omega_max": 1.8},
                  "goals": [list(GOAL)]}],
        "parameters": {"sim": {"dt": SIM_DEFAULTS["dt"], "t_max": SIM_DEFAULTS["t_max"],
                               "goal_tolerance": SIM_DEFAULTS["goal_tolerance"]}},
    }


def ch4_scenario(sim, obstacles=None):
    """The :class:`maps.scenario.Scenario` of Table 4.1's simulation ``sim`` (1–4, or ``"head_on"``)."""
    from maps.scenario import parse_scenario

    if obstacles is None:
        if sim == "head_on":
            obstacles = HEAD_ON_OBSTACLE
        elif sim in (1, 2, 3, 4):
            from maps.scenario import load_scenario

            return load_scenario(f"ch4_sim{sim}")
        else:
            raise ValueError(f"unknown Table 4.1 simulation {sim!r}; expected 1, 2, 3, 4 or 'head_on'")
    name = f"ch4_sim{sim}" if sim != "head_on" else "ch4_head_on"
    return parse_scenario(_doc(name, obstacles, SIM_DESCRIPTIONS.get(sim, "")), source=f"experiments:{name}")


def scenario_yaml(sim) -> str:
    """The scenario file text for ``sim`` (what the bundled ``ch4_sim<k>.yaml`` should contain)."""
    import yaml

    return yaml.safe_dump(_doc(f"ch4_sim{sim}", ch4_obstacles(sim), SIM_DESCRIPTIONS[sim]), sort_keys=False)


# --------------------------------------------------------------------------- one run
def _rms_domega_dt(times, omega) -> float:
    if len(times) < 3:
        return 0.0
    d = np.diff(omega) / np.diff(times)
    return float(np.sqrt(np.mean(d * d)))


def run_case(sim, method: str = "novel", *, params=None, overrides=None, variant: str = "lidar", dt=None,
             record: bool = False, sim_overrides=None, scenario=None) -> dict:
    """Run one simulation; returns a row dict (JSON-friendly) plus ``_path``/``_times``/``_omega`` arrays
    (and ``_samples`` of the APF internals with ``record``)."""
    from controllers.apf import ApfParams, ApfRecorder, make_apf
    from controllers.simulate import simulation_from_scenario

    sc = scenario if scenario is not None else ch4_scenario(sim)
    p = params if params is not None else ApfParams()
    if overrides:
        p = replace(p, **overrides)
    radii = [a.radius for a in sc.agents]
    apf = make_apf(method, variant=variant, world=sc.world, params=p, body_radius=radii)
    hook = ApfRecorder(apf) if record else apf
    so = {k: v for k, v in SIM_DEFAULTS.items() if k in ("stuck_window", "stuck_threshold")}
    if dt is not None:
        so["dt"] = float(dt)
    so.update(sim_overrides or {})
    simulation = simulation_from_scenario(sc, avoidance=hook, sim_overrides=so)
    t0 = time.perf_counter()
    res = simulation.run()
    wall = time.perf_counter() - t0
    pos = res.positions[:, 0]
    m = res.metrics
    row = {
        "sim": sim, "method": method, "variant": variant, "status": STATUS_NAMES.get(res.status, res.status),
        "distance_m": round(float(m.path_length_m[res.ids[0]]), 4), "time_s": round(float(res.t_end), 3),
        "min_clearance_m": None if m.min_clearance_m is None else round(float(m.min_clearance_m), 4),
        "final_goal_distance_m": round(float(np.hypot(*(pos[-1] - np.asarray(GOAL)))), 4),
        "rms_domega_dt": round(_rms_domega_dt(res.times, res.commands[:, 0, 1]), 4),
        "omega_r": p.omega_r, "field_radius_m": p.field_radius, "dt_s": res.dt, "wall_s": round(wall, 3),
        "_path": pos.copy(), "_times": res.times.copy(), "_omega": res.commands[:, 0, 1].copy(),
    }
    if record:
        row["_samples"] = hook.samples
    return row


def public(row: dict) -> dict:
    """The row without its arrays (keys starting with ``_``)."""
    return {k: v for k, v in row.items() if not k.startswith("_")}


# --------------------------------------------------------------------------- Table 4.1
def classic_sweep(params, *, sims=(1, 2, 3, 4), omegas=CLASSIC_OMEGA_SWEEP, variant="lidar", dt=None) -> list[dict]:
    """The classic APF over ω_R (every other gain as ``params``) on ``sims``."""
    return [run_case(s, "classic", params=replace(params, omega_r=w), variant=variant, dt=dt)
            for w in omegas for s in sims]


def select_classic(sweep: list[dict], novel_rows: list[dict]) -> tuple[float, str]:
    """ω_R of the classic APF by the equal-safety rule of the module docstring; returns (ω_R, reason)."""
    tuned = [r for r in novel_rows if r["sim"] in (1, 2)]
    floor = min(r["min_clearance_m"] for r in tuned)
    omegas = sorted({r["omega_r"] for r in sweep})
    best, best_score, why = None, math.inf, ""
    fallback, fallback_score = None, math.inf
    for w in omegas:
        rows = [r for r in sweep if r["omega_r"] == w and r["sim"] in (1, 2)]
        if len(rows) < 2 or any(r["status"] != "reached" for r in rows):
            continue
        score = float(np.mean([r["distance_m"] / STRAIGHT_M + r["time_s"] / STRAIGHT_S for r in rows]))
        clr = min(r["min_clearance_m"] for r in rows)
        if score < fallback_score:
            fallback, fallback_score = w, score
        if clr >= floor - 1e-9 and score < best_score:
            best, best_score = w, score
            why = (f"smallest mean (distance/7.00 m + time/31.8 s) over sims 1–2 = {score:.4f} among gains that "
                   f"reach both without collision and keep ≥ the novel APF's clearance {floor:.3f} m")
    if best is None:
        if fallback is None:
            return omegas[0], "no classic gain reached sims 1–2; took the smallest"
        return fallback, f"no classic gain kept the novel's clearance {floor:.3f} m; took the best collision-free"
    return best, why


def table_4_1(params=None, *, variant="lidar", dt=None, sweep_omegas=CLASSIC_OMEGA_SWEEP, sims=(1, 2, 3, 4)) -> dict:
    """Novel runs, the classic sweep, the selected classic and the table rows."""
    from controllers.apf import ApfParams

    p = params if params is not None else ApfParams()
    run_sims = sorted(set(sims) | {1, 2})   # sims 1–2 always run: they define the classic's tuning
    novel = [run_case(s, "novel", params=p, variant=variant, dt=dt) for s in run_sims]
    sweep = classic_sweep(p, sims=run_sims, omegas=sweep_omegas, variant=variant, dt=dt)
    w, why = select_classic(sweep, novel)
    classic = [r for r in sweep if r["omega_r"] == w and r["sim"] in sims]
    return {"novel": [r for r in novel if r["sim"] in sims], "classic": classic, "sweep": sweep,
            "classic_omega_r": w, "classic_reason": why, "params": _params_dict(p)}


def check_ordering(novel: list[dict], classic: list[dict]) -> list[tuple[str, bool]]:
    """The thesis' ordering (SPEC §4.3) as (statement, holds) pairs."""
    N = {r["sim"]: r for r in novel}
    C = {r["sim"]: r for r in classic}
    out = []
    for s in (1, 2):
        if s in N and s in C:
            ok = (N[s]["status"] == "reached" and C[s]["status"] == "reached"
                  and N[s]["distance_m"] < C[s]["distance_m"] and N[s]["time_s"] < C[s]["time_s"])
            out.append((f"sim {s}: novel shorter and faster than classic", ok))
    if 3 in N and 3 in C:
        out.append(("sim 3: classic stuck, novel reaches", C[3]["status"] == "stuck" and N[3]["status"] == "reached"))
    if 4 in N:
        out.append(("sim 4: novel reaches", N[4]["status"] == "reached"))
    out.append(("novel never collides", all(r["status"] != "collision" for r in novel)))
    return out


def _fmt(x, unit):
    return "—" if x is None else f"{x:.2f} {unit}"


def markdown_table(novel: list[dict], classic: list[dict]) -> str:
    """Our Table 4.1 beside the thesis'."""
    from .tables import md_table

    N = {r["sim"]: r for r in novel}
    C = {r["sim"]: r for r in classic}
    rows = []
    for s in sorted(N):
        n, c = N[s], C.get(s)
        th = THESIS_TABLE_4_1.get(s, (None,) * 4)

        def res(r, key, unit):
            if r is None:
                return "—"
            return _fmt(r[key], unit) if r["status"] == "reached" else r["status"]

        rows.append([s, SIM_DESCRIPTIONS.get(s, ""),
                     res(c, "distance_m", "m"), res(n, "distance_m", "m"), res(c, "time_s", "s"), res(n, "time_s", "s"),
                     _fmt(c["min_clearance_m"] if c else None, "m"), _fmt(n["min_clearance_m"], "m"),
                     _fmt(th[0], "m") if th[0] else ("fails" if s == 3 else "—"),
                     _fmt(th[1], "m") if th[1] else ("reaches" if s == 4 else "—"),
                     _fmt(th[2], "s") if th[2] else "—", _fmt(th[3], "s") if th[3] else "—"])
    head = ["sim", "setting", "classic dist", "novel dist", "classic time", "novel time", "classic min clr",
            "novel min clr", "thesis classic dist", "thesis novel dist", "thesis classic time", "thesis novel time"]
    return md_table(head, rows)


def sweep_markdown(sweep: list[dict]) -> str:
    from .tables import md_table

    sims = sorted({r["sim"] for r in sweep})
    rows = []
    for w in sorted({r["omega_r"] for r in sweep}):
        line = [f"{w:g}"]
        for s in sims:
            r = next(x for x in sweep if x["omega_r"] == w and x["sim"] == s)
            line.append(f"{r['status']} {r['distance_m']:.2f} m {r['time_s']:.1f} s clr {r['min_clearance_m']:.3f}")
        rows.append(line)
    return md_table(["classic ω_R [m²]"] + [f"sim {s}" for s in sims], rows)


# --------------------------------------------------------------------------- parameter studies
def c_sweep(params=None, *, sim=1, values=None, variant="lidar", dt=None) -> list[dict]:
    """Distance travelled vs the heading offset c (thesis Fig 4.5–4.6: 0…1 step 0.05)."""
    from controllers.apf import ApfParams

    p = params if params is not None else ApfParams()
    vals = np.round(np.arange(0.0, 1.0 + 1e-9, 0.05), 2) if values is None else values
    out = []
    for c in vals:
        r = run_case(sim, "novel", params=replace(p, c=float(c)), variant=variant, dt=dt)
        r["c"] = float(c)
        out.append(r)
    return out


def chattering(params=None, *, sim=3, values=(0.0, 0.1, 0.2), variant="lidar", dt=None) -> list[dict]:
    """RMS of dω/dt of the applied turn rate for c = 0, 0.1, 0.2 in the three-obstacle layout (Fig 4.7)."""
    return c_sweep(params, sim=sim, values=values, variant=variant, dt=dt)


FACTOR_SWEEPS = {
    "D": (1.0, 5.0, 10.0, 20.0),          # thesis Fig 4.8
    "a": (0.5, 1.0, 2.0, 5.0, 20.0, 100.0),  # thesis Fig 4.9 (0.5 … 100)
    "k_s": (0.0, 0.2, 0.4, 0.6, 0.8, 1.0),   # thesis Fig 4.10 (K_S 0 … 1)
}


def factor_sweep(name: str, values=None, params=None, *, sim=1, variant="lidar", dt=None) -> list[dict]:
    """Sweep one novel-APF gain (``D``, ``a`` or ``k_s``) on ``sim``."""
    from controllers.apf import ApfParams

    p = params if params is not None else ApfParams()
    vals = FACTOR_SWEEPS[name] if values is None else values
    out = []
    for v in vals:
        r = run_case(sim, "novel", params=replace(p, **{name: float(v)}), variant=variant, dt=dt)
        r[name] = float(v)
        out.append(r)
    return out


def factor_traces(params=None, *, sim=1, dt=None) -> dict:
    """k_T, k_H, k_D of the (single) obstacle over a run of the obstacle-based novel APF (thesis Fig 4.13)."""
    from controllers.apf import ApfParams

    p = params if params is not None else ApfParams()
    r = run_case(sim, "novel", params=p, variant="obstacle", dt=dt, record=True)
    S = r.pop("_samples")
    t = np.array([s["t"] for s in S])
    tr = {"t": t}
    for k in ("k_t", "k_h", "k_d", "u", "d"):
        tr[k] = np.array([s[k][0] for s in S])     # (T, n_terms) of robot 0
    tr["in_field"] = np.array([s["in_field"][0] for s in S])
    tr["shift"] = np.array([s["shift"][0] for s in S])
    return {"run": r, "traces": tr}


def _params_dict(p) -> dict:
    from dataclasses import fields

    out = {}
    for f in fields(p):
        v = getattr(p, f.name)
        out[f.name] = ("inf" if v > 0 else "-inf") if isinstance(v, float) and math.isinf(v) else v
    return out


# --------------------------------------------------------------------------- CLI
def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of ``tvf bench apf``."""
    parser.add_argument("--json", metavar="PATH", help="write every row and study as JSON")
    parser.add_argument("--plot", metavar="DIR", help="write the figures (PNG) into DIR")
    parser.add_argument("--variant", choices=("lidar", "obstacle"), default="lidar",
                        help="APF formulation for Table 4.1 and the sweeps (default: lidar, as the thesis)")
    parser.add_argument("--quick", action="store_true",
                        help="coarse run: dt 0.05 s, fewer sweep points (for a smoke check)")
    parser.add_argument("--no-studies", action="store_true", help="only Table 4.1 (no c/D/a/K_S sweeps, traces)")


def suite(*, variant: str = "lidar", quick: bool = False, studies: bool = True, sims=(1, 2, 3, 4),
          overrides=None, progress=None) -> dict:
    """Table 4.1 (+ the classic sweep) and, with ``studies``, the parameter studies.

    Returns ``{"json": <JSON-friendly document>, "markdown": str, "table": ..., "studies": ..., "checks": ...}``
    (``table``/``studies`` keep the arrays for the figures).  ``overrides``: ApfParams fields for every run.
    ``progress(label, fraction)`` is called between the parts.
    """
    from .tables import md_table
    from controllers.apf import ApfParams

    def prog(label, f):
        if progress is not None:
            progress(label, f)

    p = ApfParams()
    if overrides:
        p = replace(p, **dict(overrides))
    dt = 0.05 if quick else None
    sims = tuple(sorted({int(s) for s in sims}))
    prog("apf: Table 4.1 + classic sweep", 0.0)
    omegas = CLASSIC_OMEGA_SWEEP if not quick else (0.01, 0.03, 0.08, 0.2)
    tab = table_4_1(p, variant=variant, dt=dt, sweep_omegas=omegas, sims=sims)
    checks = check_ordering(tab["novel"], tab["classic"])
    out = {"schema": "tvf.bench.apf/1", "variant": variant, "quick": quick, "params": tab["params"],
           "classic_omega_r": tab["classic_omega_r"], "classic_reason": tab["classic_reason"],
           "rows": [public(r) for r in tab["novel"] + tab["classic"]],
           "classic_sweep": [public(r) for r in tab["sweep"]],
           "checks": [{"statement": s, "holds": ok} for s, ok in checks],
           "thesis_table_4_1": {str(k): dict(zip(("classic_dist_m", "novel_dist_m", "classic_time_s", "novel_time_s"), v))
                                for k, v in THESIS_TABLE_4_1.items()},
           "geometry": {str(k): list(ch4_obstacles(k)) for k in (1, 2, 3, 4)}}
    md = ["## APF: Table 4.1 reproduction (`tvf bench apf`)", "",
          f"Variant: {variant}; classic ω_R = {tab['classic_omega_r']:g} m² ({tab['classic_reason']}); "
          f"novel ω_R = {p.omega_r:g} m²; field radius P_r = {p.field_radius:g} m for both.", "",
          markdown_table(tab["novel"], tab["classic"]), "",
          "Ordering checks: " + "; ".join(f"{s}: {'yes' if ok else 'NO'}" for s, ok in checks), "",
          "### Classic APF gain sweep (same P_r, k_l, k_α)", "", sweep_markdown(tab["sweep"])]
    st = {}
    if studies:
        prog("apf: factor traces", 0.4)
        ft = factor_traces(p, dt=dt)
        st["factor_traces"] = ft
        tr = ft["traces"]
        out["factor_traces"] = {"run": public(ft["run"]),
                                "max_k_d": float(np.nanmax(np.where(tr["in_field"], tr["k_d"], np.nan))),
                                "min_k_h_in_field": float(np.nanmin(np.where(tr["in_field"], tr["k_h"], np.nan)))}
        prog("apf: c sweep", 0.5)
        cs = c_sweep(p, values=None if not quick else (0.0, 0.25, 0.5, 1.0), dt=dt, variant=variant)
        st["c_sweep"] = cs
        out["c_sweep"] = [public(r) for r in cs]
        prog("apf: chattering", 0.7)
        ch = chattering(p, dt=dt, variant=variant)
        other = "obstacle" if variant == "lidar" else "lidar"
        ch2 = chattering(p, dt=dt, variant=other)   # the other formulation: separates c from the 5 Hz hold
        st["chattering"] = ch
        out["chattering"] = [{"c": r["c"], "variant": r["variant"], "rms_domega_dt": r["rms_domega_dt"],
                              "status": r["status"], "distance_m": r["distance_m"],
                              "min_clearance_m": r["min_clearance_m"]} for r in ch + ch2]
        for i, name in enumerate(FACTOR_SWEEPS):
            prog(f"apf: {name} sweep", 0.8 + 0.06 * i)
            fs = factor_sweep(name, None if not quick else FACTOR_SWEEPS[name][::2], p, dt=dt, variant=variant)
            st[name] = fs
            out[f"{name}_sweep"] = [public(r) for r in fs]
        md += ["", "### Heading offset c (sim 1): distance travelled", "",
               md_table(["c", "status", "distance", "time", "min clearance"],
                        [[f"{r['c']:.2f}", r["status"], f"{r['distance_m']:.3f} m", f"{r['time_s']:.1f} s",
                          f"{r['min_clearance_m']:.3f} m"] for r in cs]),
               "### Chattering (sim 3 layout): RMS of dω/dt of the applied turn rate", "",
               md_table(["c", "variant", "status", "distance", "min clearance", "RMS dω/dt [rad/s²]"],
                        [[f"{r['c']:.2f}", r["variant"], r["status"], f"{r['distance_m']:.3f} m",
                          f"{r['min_clearance_m']:.3f} m", f"{r['rms_domega_dt']:.3f}"] for r in ch + ch2]),
               "(The LiDAR variant's dω/dt is dominated by the steps of the 5 Hz update; the obstacle-based "
               "variant is evaluated every control step.)", ""]
        for name in FACTOR_SWEEPS:
            md += [f"### Sweep of {name} (sim 1)", "",
                   md_table([name, "status", "distance", "time", "min clearance"],
                            [[f"{r[name]:g}", r["status"], f"{r['distance_m']:.3f} m", f"{r['time_s']:.1f} s",
                              f"{r['min_clearance_m']:.3f} m"] for r in st[name]])]
        md += ["### Factors over sim 1 (obstacle-based, thesis Fig 4.13)", "",
               f"k_D peak {out['factor_traces']['max_k_d']:.3f}, k_H minimum in the field "
               f"{out['factor_traces']['min_k_h_in_field']:.3f} (= c), k_T ramps to 1 in 1/a = {1 / p.a:g} s."]
    prog("apf: done", 1.0)
    return {"json": out, "markdown": "\n".join(md) + "\n", "table": tab, "studies": st, "checks": checks}


def write_figures(result: dict, plot_dir) -> list[Path]:
    """Figures of a :func:`suite` result into ``plot_dir``; returns the files."""
    from controllers import apf_plots

    d = Path(plot_dir)
    d.mkdir(parents=True, exist_ok=True)
    tab, st = result["table"], result["studies"]
    files = []
    for s in sorted({r["sim"] for r in tab["novel"]}):
        n = next(r for r in tab["novel"] if r["sim"] == s)
        c = next(r for r in tab["classic"] if r["sim"] == s)
        f = d / f"table4_1_sim{s}.png"
        apf_plots.paths_figure(ch4_scenario(s).world, [("novel", n), (f"classic ω_R={c['omega_r']:g}", c)], f,
                               title=f"Table 4.1 sim {s}: {SIM_DESCRIPTIONS[s]}", goal=GOAL)
        files.append(f)
    files.append(d / "classic_sweep.png")
    apf_plots.classic_sweep_figure(tab["sweep"], files[-1])
    if st:
        files.append(d / "factor_traces_sim1.png")
        apf_plots.factor_traces_figure(st["factor_traces"]["traces"], files[-1])
        files.append(d / "c_sweep_paths.png")
        apf_plots.sweep_figure(ch4_scenario(1).world, st["c_sweep"], "c", files[-1], goal=GOAL)
        files.append(d / "c_sweep_distance.png")
        apf_plots.distance_vs_figure(st["c_sweep"], "c", files[-1])
        files.append(d / "chattering_c.png")
        apf_plots.chattering_figure(st["chattering"], files[-1])
        for name in FACTOR_SWEEPS:
            files.append(d / f"{name}_sweep.png")
            apf_plots.sweep_figure(ch4_scenario(1).world, st[name], name, files[-1], goal=GOAL)
    return files


def run_suite(args, *, progress=None) -> int:
    """``python -m reproductions.apf`` (argparse front end, see :func:`add_arguments`): prints the Markdown, writes
    ``--json`` (the whole document) and ``--plot`` figures.  Exit 0 when the thesis' ordering holds, else 1.
    ``progress(label, fraction)``: the suite's progress hook (:mod:`reproductions.progress`; default none)."""
    from .progress import suite_hook

    res = suite(variant=getattr(args, "variant", "lidar"), quick=bool(getattr(args, "quick", False)),
                studies=not getattr(args, "no_studies", False), progress=suite_hook(progress))
    print(res["markdown"])
    if getattr(args, "json", None):
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(res["json"], indent=1, allow_nan=False, default=_json_default) + "\n")
    if getattr(args, "plot", None):
        write_figures(res, args.plot)
    failed = [s for s, h in res["checks"] if not h]
    if failed:
        print("apf: the thesis' ordering does NOT hold: " + "; ".join(failed), file=sys.stderr)
    return 1 if failed else 0


def bench(*, cases=None, variants=None, plot_dir=None, overrides=None, progress=None) -> dict:
    """Adapter for ``server.commands.bench`` (``SUITES["apf"] = "reproductions.apf:bench"``).

    ``cases``: any of ``sim1`` … ``sim4`` (Table 4.1 simulations; default all) and ``studies`` (the c, D,
    a, K_S sweeps, chattering and factor traces; default on when no case is given; ``quick`` runs the
    coarse smoke version).  ``variants``: ``lidar`` (default) and/or ``obstacle``.  ``overrides``: ApfParams
    fields.  Returns ``{"rows", "markdown", "document"}``; ``rows`` are the Table 4.1 rows (sim, method,
    variant, status, distance_m, time_s, min_clearance_m, …) with ``converged`` = *the outcome the thesis
    reports* (reached, except the classic APF's local minimum in sim 3), so the dispatcher's exit code is 0
    exactly when the ordering is reproduced.  The full document (sweeps, studies) is written to
    ``plot_dir/apf_bench.json`` when ``plot_dir`` is given.
    """
    cases = list(cases or [])
    bad = [c for c in cases if c not in ("sim1", "sim2", "sim3", "sim4", "studies", "quick")]
    if bad:
        raise ValueError(f"unknown apf case(s) {bad}; cases: sim1, sim2, sim3, sim4, studies, quick")
    sims = tuple(int(c[3]) for c in cases if c.startswith("sim")) or (1, 2, 3, 4)
    studies = "studies" in cases or not [c for c in cases if c != "quick"]
    quick = "quick" in cases
    variants = tuple(variants or ("lidar",))
    for v in variants:
        if v not in ("lidar", "obstacle"):
            raise ValueError(f"unknown apf variant {v!r}; variants: lidar, obstacle")
    from .progress import suite_hook

    progress = suite_hook(progress)
    rows, md, docs = [], [], {}
    for i, v in enumerate(variants):
        def part(label, f, i=i, v=v):  # the suite's fraction over every variant; 1.0 only at the very end
            progress(f"{v}: {label}" if len(variants) > 1 else label, min((i + f) / len(variants), 0.999))

        res = suite(variant=v, quick=quick, studies=studies and v == variants[0], sims=sims, overrides=overrides,
                    progress=part)
        ok = dict(res["checks"])
        for r in res["json"]["rows"]:
            expected = "stuck" if (r["method"] == "classic" and r["sim"] == 3) else "reached"
            rows.append({**r, "expected_status": expected, "converged": r["status"] == expected})
        md.append(res["markdown"])
        docs[v] = res["json"]
        docs[v]["ordering_holds"] = all(ok.values())
        if plot_dir is not None:
            write_figures(res, Path(plot_dir) / v if len(variants) > 1 else plot_dir)
    if plot_dir is not None:
        Path(plot_dir).mkdir(parents=True, exist_ok=True)
        (Path(plot_dir) / "apf_bench.json").write_text(
            json.dumps(docs, indent=1, allow_nan=False, default=_json_default) + "\n")
    progress("apf", 1.0)
    return {"rows": rows, "markdown": "\n".join(md), "document": docs}


def _json_default(o):
    if isinstance(o, (np.floating, np.integer)):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m reproductions.apf", description=__doc__.splitlines()[0])
    add_arguments(ap)
    return run_suite(ap.parse_args(argv))


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
