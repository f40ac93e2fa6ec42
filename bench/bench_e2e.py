"""End to end through the service (`tvf bench e2e`): every bundled scenario in the demo pipeline next to `tvf sim`.

Per scenario: a router, a GPMP2 planner service and one `tvf track` process per robot on loopback
(plan first, then drive every leg; team clock ×4), and the same scenario in the in-process
simulator.  About ten minutes on the 2-core benchmark machine.  The suite itself lives in
:mod:`server.experiments.e2e` (the installed package never imports ``bench``).
"""
from __future__ import annotations

import time

NOTES = """
Where the pipeline differs from `tvf sim` (the issue's closeness rule: time to the last goal within 20 %, clearance
and formation RMS within 0.05 m):

* ch4_sim1–4 (one robot, no formation): the pipeline follows the GPMP2 trajectory's schedule (rest to rest, the
  planner's 0.2 m safety band), `tvf sim` drives straight at the goal at full speed with the APF alone — hence
  ≈ 30 % more time and more clearance in the pipeline.
* Formation RMS on the supervised Chapter 5–6 scenarios: followers receive their neighbours' states over Zenoh at
  40 Hz wall (10 Hz team time at ×4) and extrapolate them; the simulator gives exact states every 20 ms. That is
  communication delay and rate, not a different law (the trackers run the same FormationSupervisor as `tvf sim`).
* Every tracker is a separate Python process: on two shared cores they lag the team clock under load
  (`tracker_lag_s` in each summary), which widens the formation error further.  ch5_decentralised and map_arena5
  (four supervised trackers that also estimate the formation centre) run at ×2: at ×4 they need about 60 % of the
  two cores and, with any other load, lag and stall the followers at the gap (2 of 2 full-suite runs at ×4 missed
  map_arena5's second goal; 8 of 8 single runs at ×4 reached it).
* replan_box / replan_gap_closed / replan_wall / replan_person: the world has obstacles the planner's map lacks
  (replan_person's moves: the trackers' simulated LiDAR sees it on the plan's clock); `tvf demo` starts the
  planner with `--replan` and the trackers with `--publish-scans`, so the service replans the leaders from the
  trackers' scans (docs/replanning.md), and `tvf sim` runs its replanning hook.
"""


def run() -> str:
    from server.experiments.e2e import bench

    t0 = time.perf_counter()
    out = bench()
    wall = time.perf_counter() - t0
    return out["markdown"].rstrip() + "\n" + NOTES + (f"\nWhole suite: {wall:.0f} s wall. Reproduce: "
                                                    "`tvf bench e2e --json e2e.json --plot e2e_runs`.\n")
