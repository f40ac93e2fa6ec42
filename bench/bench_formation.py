"""Formation logic per-step costs: gap detection / shaping on merged LiDAR clouds, leader selection,
topology, centre estimation and the continuously variable formation."""
from __future__ import annotations

import math

import numpy as np

from bench.timing import fmt_time, md_table, median_time
from controllers.formation import (CentreEstimator, FormationParams, GapShaper, VariableFormation, build_topology,
                                   find_gaps, formation_from_scenario, grid, min_shaping_scale, select_leaders,
                                   variable_gap_shaper)
from maps.raycast import LidarSpec, scan, scan_to_points
from maps.scenario import load_scenario

SPEC = LidarSpec()


def _cloud(world, X, heading=0.0):
    poses = np.column_stack([X, np.full(len(X), heading)])
    return scan_to_points(poses, scan(poses, world, SPEC, other_agents=(X, np.full(len(X), 0.105))), SPEC)


def _ring(n):
    A = np.zeros((n, n))
    i = np.arange(n)
    A[i, (i + 1) % n] = A[i, (i - 1) % n] = 1
    return A


def run() -> str:
    rows = []
    sc = load_scenario("ch5_gap")
    _, shape, _ = formation_from_scenario(sc)
    prm = FormationParams.from_section(sc.section("formation"))
    c = np.array([1.5, 0.0])
    X = c + shape.offsets
    lead = select_leaders(shape.offsets, c, sc.goals[0])
    for who, label in ((lead, "2 leaders"), (np.arange(4), "4 agents")):
        pts = _cloud(sc.world, X[who])
        t = median_time(lambda: find_gaps(pts, c, 0.0, formation_width=1.21, params=prm, a_min=0.5), repeat=30,
                        min_time=2e-3)
        rows.append([f"find_gaps, ch5_gap wall, {label}", f"{len(pts)} points", fmt_time(t)])
        sh = GapShaper(shape.offsets, lead, prm)
        t = median_time(lambda: sh.update(pts, c, 0.0, X[lead], dt=0.2, team_positions=X), repeat=30, min_time=2e-3)
        rows.append([f"GapShaper.update (tracking), {label}", f"{len(pts)} points", fmt_time(t)])
    sc6 = load_scenario("ch5_decentralised")
    _, sh6, _ = formation_from_scenario(sc6)
    c6 = np.zeros(2)
    h6 = math.atan2(-1.0, 2.5)
    X6 = c6 + sh6.offsets
    pts6 = _cloud(sc6.world, X6, h6)
    t = median_time(lambda: find_gaps(pts6, c6, h6, formation_width=2.16, a_min=0.4), repeat=30, min_time=2e-3)
    rows.append(["find_gaps, oblique wall (ch5_decentralised), 4 agents", f"{len(pts6)} points", fmt_time(t)])
    sc_h = load_scenario("ch6_hetero")
    _, _, fs = formation_from_scenario(sc_h)
    Xh = np.array([1.0, 0.0]) + fs.shapes[0].offsets
    ptsh = _cloud(sc_h.world, Xh)
    t = median_time(lambda: scan(np.column_stack([Xh, np.zeros(4)]), sc_h.world, SPEC,
                                 other_agents=(Xh, np.full(4, 0.105))), repeat=30, min_time=2e-3)
    rows.append(["(reference) maps.raycast.scan, 4 robots × 360 beams", "", fmt_time(t)])
    vsh = variable_gap_shaper(fs, [0, 1], FormationParams())
    vf = VariableFormation(fs, FormationParams())
    t = median_time(lambda: vf.update(vsh.update(ptsh, np.array([1.0, 0.0]), 0.0, Xh[:2], dt=0.2, team_positions=Xh).W, 0.2),
                    repeat=30, min_time=2e-3)
    rows.append(["variable_gap_shaper + VariableFormation.update, ch6_hetero", f"{len(ptsh)} points", fmt_time(t)])
    g16 = grid(4, 4, 1.0).offsets
    t = median_time(lambda: select_leaders(g16, (0, 0), (5.0, 1.0)), repeat=30, min_time=2e-3)
    rows.append(["select_leaders, 16-agent grid", "", fmt_time(t)])
    t = median_time(lambda: build_topology(g16, [3, 7, 11, 15]), repeat=30, min_time=2e-3)
    rows.append(["build_topology, 16 agents", "", fmt_time(t)])
    t = median_time(lambda: min_shaping_scale(g16, 0.0), repeat=30, min_time=2e-3)
    rows.append(["min_shaping_scale, 16 agents (120 pairs)", "", fmt_time(t)])
    for n in (4, 16):
        off = grid(1, n, 0.5).offsets if n == 4 else g16
        est = CentreEstimator(off, _ring(n), dt=0.02, params=FormationParams(delay_max=0.5), rng=0)
        pos = off + 1.0
        t = median_time(lambda: est.step(pos), repeat=30, min_time=2e-3)
        rows.append([f"CentreEstimator.step, {n} agents, delays ≤ 25 steps", "", fmt_time(t)])
    return ("## Formation logic (controllers.formation)\n\n"
            "Per-call cost of the pure formation functions (LiDAR clouds simulated with maps.raycast; "
            "1° beams, 3.5 m range). A closed loop calls the shaper once per scan (5 Hz).\n\n"
            + md_table(["operation", "input", "median time"], rows) + "\n")
