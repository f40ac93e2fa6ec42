"""Planner suite (`tvf bench planner`): the full seeded random-map suite, all variants, seed 0.

224 problems (4 primitive kinds × 50, 20 of them without a route; 2 × 12 on real map_server maps),
each answer judged by the suite's independent exact-geometry check; `tvf` (route + GPMP2),
`straight_line` (GPMP2 from the straight line) and OMPL RRT-Connect on the same problems.  Takes a
few minutes on the 2-core benchmark machine.  The suite itself lives in
:mod:`reproductions.planner_suite` (the installed package never imports ``bench``).
"""
from __future__ import annotations

import time

SEED = 0


def run() -> str:
    from reproductions.planner_suite import bench
    from server.commands.progress import suite_progress

    t0 = time.perf_counter()
    out = bench(cases=["full"], seed=SEED, progress=suite_progress(None, "planner"))  # plain lines on stderr
    wall = time.perf_counter() - t0
    md = out["markdown"].rstrip() + "\n"
    return md + (f"\nWhole suite: {wall:.0f} s wall (problem generation, SDFs, three variants, checks). "
                 f"Reproduce: `tvf bench planner --seed {SEED} --json rows.json`.\n")
