"""GP vs CasADi-refined leader trajectories under the TSMC tracker (SPEC §7.4): first-seconds tracking error.

Runs :func:`server.experiments.refine.run_suite` on ``ch5_gp_case1..3``, every planned leader and the
initial heading offsets 0, +90°, −90°, 180° (three simulations each: GP, refined, refined + heading
feed-forward); ~25 s on the 2-core machine.
"""
from __future__ import annotations

import time

from bench.timing import md_table


def run() -> str:
    from server.experiments.refine import run_suite

    t0 = time.perf_counter()
    res = run_suite()
    wall = time.perf_counter() - t0
    rows = res["rows"]
    solve = sorted(r["refine_solve_time_s"] for r in rows if r["variant"] == "refined")
    med = solve[len(solve) // 2] if solve else float("nan")
    timing = md_table(["runs", "refinements", "median refine time", "max refine time", "suite wall time"],
                      [[len(rows), len(solve), f"{med:.2f} s", f"{max(solve):.2f} s" if solve else "—",
                        f"{wall:.1f} s"]])
    return ("## GP vs refined leader trajectories: tracking error\n\n"
            "`tvf bench refine` (server/experiments/refine.py): GPMP2 plans the leaders of ch5_gp_case1..3 "
            "(formation factor on); each leader is driven by one burger (v_max 0.22 m/s, ω_max 1.8 rad/s) under "
            "the TSMC of SPEC §3.4, dt 0.02 s, no APF, the scenario's obstacles for the collision check, from its "
            "scenario start with the heading offset Δθ0, tracking the GP trajectory, the refined one "
            "(planner.refine, θ0 = the robot's heading, scenario SDF, no reversing) and the refined one with a "
            "heading feed-forward during its initial turn on the spot (the TSMC reads θ_d from the reference "
            "velocity, so a pure rotation is invisible to it). Tracking error = distance to the run's own "
            "reference at the same time.\n\n"
            + res["markdown"] + "\n" + timing)
