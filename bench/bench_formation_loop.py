"""Closed-loop time-varying formation speed: ch6_hetero (4 2WMRs with LiDAR + 1 quadrotor) against real time.

Issue 7's speed target: ``ch6_hetero`` — five agents, a 360-beam LiDAR scan of every ground robot at 5 Hz
(ray casting, novel LiDAR APF, merged cloud for the gap detector), TSMC for everyone, the continuously
variable formation with the quadrotor's height from ζ — at least 50× faster than real time at the
scenario's dt = 0.02 s.  Also: the other scenarios of ``tvf bench formation`` (one run each) and the
per-step cost split of a ch6_hetero step.
"""
from __future__ import annotations

import statistics
import time

from bench.timing import fmt_time, md_table, median_time

TARGET = 50.0  # [1] issue 7: simulated seconds per wall-clock second


def _run(name: str, dt: float | None = None):
    from server.experiments.formation import build_run

    sim, hook, info = build_run(name, dt=dt)
    t0 = time.perf_counter()
    res = sim.run()
    return res, time.perf_counter() - t0


def run() -> str:
    out = ["## Time-varying formation in closed loop (issue 7)\n",
           "`tvf bench formation` scenarios through `controllers.simulate` with the formation hook "
           "(`controllers.formation_loop`), TSMC, novel LiDAR APF on every 2WMR (360 beams, 5 Hz, ray cast against "
           "the map and the other robots), gap detection on the merged cloud at every scan. Speed = simulated time / "
           f"wall time of the whole run (to the goal). Target for ch6_hetero: ≥ {TARGET:.0f}× real time.\n"]
    # 1. ch6_hetero, repeated
    rows, speeds = [], []
    for dt in (0.02, 0.05):
        ws = []
        for _ in range(5 if dt == 0.02 else 3):
            res, w = _run("ch6_hetero", dt)
            ws.append(w)
        w = statistics.median(ws)
        sp = res.t_end / w
        if dt == 0.02:
            speeds.append(sp)
            rows_step = fmt_time(w / res.steps)
        rows.append([f"{dt:.2f}", res.steps, f"{res.t_end:.1f}", fmt_time(w), fmt_time(w / res.steps), f"{sp:.0f}×",
                     f"{res.t_end / max(ws):.0f}×", res.status])
    out.append("### ch6_hetero (4 burgers + 1 Crazyflie, two gaps, ζ and height)\n")
    out.append(md_table(["dt [s]", "steps", "simulated [s]", "wall (median)", "per step", "speed (median)",
                         "speed (slowest run)", "status"], rows))
    verdict = "meets" if speeds[0] >= TARGET else "**misses**"
    out.append(f"\nAt the scenario's dt = 0.02 s the run {verdict} the {TARGET:.0f}× target ({speeds[0]:.0f}×).\n")
    # 2. cost split of one step (ch6_hetero mid-run)
    from server.experiments.formation import build_run

    sim, hook, _ = build_run("ch6_hetero")
    for _ in range(400):  # into the first gap's approach
        sim.step()
    import numpy as np

    pos = sim.Z[0][sim.inv_perm]
    hd = np.zeros(sim.team.n)
    cloud = _cloud(sim)
    parts = [
        ("formation hook call between scans (VL, offsets ramp)", lambda: hook(sim.t, pos, hd, None)),
        (f"supervisor step on the merged cloud ({len(cloud)} points, once per scan)",
         lambda: hook.sup.step(pos[hook.members], cloud, dt=0.2, heading=0.0)),
        ("LiDAR scans of the 4 robots (once per scan)", sim._scan),
        ("collision / clearance test", lambda: sim._collisions(sim.t)),
    ]
    rows = [[name, fmt_time(median_time(fn, repeat=15, warmup=3, min_time=0.01))] for name, fn in parts]
    rows.append(["one whole control step (average over the median run above)", rows_step])
    out.append("### Where a ch6_hetero step goes\n")
    out.append(md_table(["part", "time"], rows))
    # 3. every scenario once
    rows = []
    from server.experiments.formation import CASES

    for name in CASES:
        res, w = _run(name)
        rows.append([name, f"{res.t_end:.1f}", fmt_time(w), f"{res.t_end / w:.0f}×", res.status])
    out.append("### Every scenario of `tvf bench formation` (dt = 0.02 s, one run each; GP cases exclude planning)\n")
    out.append(md_table(["scenario", "simulated [s]", "wall", "speed", "status"], rows))
    return "\n".join(out)


def _cloud(sim):
    from maps import raycast

    return raycast.scan_to_points(sim.poses, sim._scan(), raycast.LidarSpec())


if __name__ == "__main__":
    print(run())
