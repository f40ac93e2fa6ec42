"""Benchmarks of the APF (SPEC §4): one 360-beam scan, a tracker step, a Table 4.1 run."""
from __future__ import annotations

import time

import numpy as np

from bench.timing import fmt_time, md_table, median_time


def _row(name, goal, t, note=""):
    if goal is None:
        return [name, "report", fmt_time(t), "—", note]
    return [name, "≤ " + fmt_time(goal), fmt_time(t), "pass" if t <= goal else "FAIL", note]


def _timed(fn, warm_s: float = 0.2, rounds: int = 3) -> float:
    """Best of ``rounds`` medians (15 samples of ≥ 20 ms each) after ``warm_s`` s of warm-up.

    The best-of-medians damps load from other processes on a shared machine (seen here: the same call
    varies by up to 1.7× between rounds); each round is still a median."""
    t_end = time.perf_counter() + warm_s
    while time.perf_counter() < t_end:
        fn()
    return min(median_time(fn, repeat=15, min_time=0.02) for _ in range(rounds))


class _Clock:
    """Advances the APF's time by one scan period per call so that every call processes a new scan."""

    def __init__(self, period):
        self.t = 0.0
        self.period = period

    def next(self):
        self.t += self.period
        return self.t


def run() -> str:
    from controllers.apf import ApfParams, LidarApf, ObstacleApf
    from controllers.models import saturate_unicycle
    from controllers.sliding_mode import GroundTSMCParams, ground_tsmc
    from maps.raycast import scan
    from reproductions.apf import ch4_scenario, run_case

    rows = []
    world = ch4_scenario(3).world
    pose = np.array([[1.9, 1.0, 0.9]])           # beside the first cylinder of sim 3: ~40 beams in the field
    ranges = scan(pose, world)
    v = np.array([0.2])
    goal = np.array([[5.0, 5.0]])
    in_field = int((ranges - 0.105 <= ApfParams().field_radius).sum())

    for method, goal_t in (("novel", 50e-6), ("classic", None)):
        apf = LidarApf(ApfParams(), method)
        apf.reset(1)
        clk = _Clock(apf.scan_period)
        poses = pose.copy()

        def one_scan(apf=apf, clk=clk, poses=poses):
            poses[0, 2] += 0.01   # the robot turns: the per-beam state is re-aligned on some scans
            apf(clk.next(), poses, v, goal, ranges)

        t = _timed(one_scan)
        rows.append(_row(f"{method} LiDAR APF, one 360-beam scan (1 robot)", goal_t, t,
                         f"{in_field} beams in the field"))

    apf = LidarApf(ApfParams())
    apf.reset(1)
    apf(0.0, pose, v, goal, ranges)
    held = {"t": 0.0}

    def held_step():
        held["t"] += 1e-4   # within the scan period: hold and re-project
        apf(held["t"], pose, v, goal, ranges)

    rows.append(_row("novel LiDAR APF, control step between scans (held)", None,
                     _timed(held_step)))

    n = 6
    poses6 = np.array([[1.9, 1.0, 0.9], [2.3, 2.5, 0.8], [0.5, 0.5, 0.7], [3.2, 3.2, 0.8], [3.0, 2.0, 1.4],
                       [1.0, 2.4, 0.2]])
    ranges6 = scan(poses6, world, other_agents=(poses6[:, :2].copy(), np.full(n, 0.105)))
    apf6 = LidarApf(ApfParams())
    apf6.reset(n)
    clk6 = _Clock(apf6.scan_period)
    v6, g6 = np.full(n, 0.2), np.tile([5.0, 5.0], (n, 1))
    rows.append(_row("novel LiDAR APF, one scan of 6 robots ((6, 360) arrays)", None,
                     _timed(lambda: apf6(clk6.next(), poses6, v6, g6, ranges6))))

    obst = ObstacleApf(ApfParams(), ch4_scenario(4).world)
    obst.reset(1)
    clko = _Clock(0.02)
    rows.append(_row("novel obstacle-based APF, one evaluation (sim 4: wall + 2 cylinders)", None,
                     _timed(lambda: obst(clko.next(), pose, v, goal, None))))

    # a full ground-robot tracker step: TSMC + APF (new scan given) + plant saturation
    tsmc = GroundTSMCParams()
    apf = LidarApf(ApfParams())
    apf.reset(1)
    clk = _Clock(apf.scan_period)
    zero = np.zeros((1, 2))
    vmax, wmax = np.array([0.22]), np.array([1.8])

    def tracker_step():
        vc, wc, *_ = ground_tsmc(pose, v, goal, zero, zero, tsmc)
        dv, dw = apf(clk.next(), pose, v, goal, ranges)
        return vc + dv, wc + dw

    rows.append(_row("tracker step: TSMC + novel LiDAR APF (new scan given)", 100e-6,
                     _timed(tracker_step)))
    rows.append(_row("  … plus the plant's saturation (controllers.models.saturate_unicycle)", None,
                     _timed(lambda: saturate_unicycle(*tracker_step(), vmax, wmax))))
    rows.append(_row("  … of which the TSMC alone (controllers.sliding_mode.ground_tsmc)", None,
                     _timed(lambda: ground_tsmc(pose, v, goal, zero, zero, tsmc))))
    rows.append(_row("LiDAR scan (ray casting, for reference), sim 3 world", None,
                     _timed(lambda: scan(pose, world))))

    # one closed-loop run of Table 4.1 (simulator, dt = 0.02 s)
    walls = []
    for _ in range(3):
        walls.append(run_case(1, "novel")["wall_s"])
    rows.append(_row("Table 4.1 sim 1, novel, whole closed-loop run (≈1700 steps, 172 scans)", None,
                     float(np.median(walls))))
    return ("## APF (controllers.apf)\n\n"
            "Best of 3 medians of wall time per call (shared machine); a 'scan' call processes a new 360-beam scan (per-beam factors, "
            "state re-alignment, shift), a held call only re-projects the last repulsion.\n\n"
            + md_table(["operation", "goal", "median", "verdict", "note"], rows))


if __name__ == "__main__":  # pragma: no cover
    print(run())
