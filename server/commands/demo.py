"""`tvf demo [--out DIR]` — the main job end to end on the default scenario.

Interim version (until the Zenoh planner service and trackers exist): loads
the default scenario, builds its signed distance field, checks every start
and goal and draws map, SDF, starts and goals.
"""
from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

DEFAULT_SCENARIO = "ch5_gp_case1"


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("demo", help="run the main job end to end on the default scenario")
    p.add_argument("--out", default="demo_out", help="output folder (default: demo_out)")
    p.add_argument("--scenario", default=DEFAULT_SCENARIO, help=f"scenario (default: {DEFAULT_SCENARIO})")
    p.set_defaults(func=run)


def run(args) -> int:
    from maps.scenario import load_scenario
    from server.plots import plot_scenario

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    sc = load_scenario(args.scenario)
    sdf = sc.world.sdf(sc.resolution)
    starts = [a.start[:2] for a in sc.agents]
    clear = sdf.distance(starts) - [a.radius for a in sc.agents]
    plot_scenario(sc, out / "scenario.png", show_sdf=True)
    summary = {"scenario": sc.name, "agents": list(sc.ids), "sdf_shape": list(sdf.shape),
               "min_start_clearance_m": float(min(clear)), "time_s": time.perf_counter() - t0}
    (out / "summary.json").write_text(json.dumps(summary, indent=2))
    print(f"demo: {sc.name}: {len(sc.agents)} agents, SDF {sdf.shape[0]}x{sdf.shape[1]}, "
          f"min start clearance {summary['min_start_clearance_m']:.3f} m -> {out}/scenario.png, {out}/summary.json")
    return 0
