"""Controllers and simulator speed: one closed-loop step, a 100 s run, scaling with team size."""
from __future__ import annotations

import time

import numpy as np

from bench.timing import fmt_time, md_table, median_time


def _team(n: int, seed: int = 0):
    """n agents like the ch3 team: n/2 quadrotors in a chain pinned at the first, each 2WMR listening to its
    quadrotor and the previous 2WMR; random starts in a box growing with n; a triangle-ish lattice of offsets."""
    from controllers.graph import CommGraph
    from controllers.models import AgentConfig
    from controllers.simulate import Team

    rng = np.random.default_rng(seed)
    mq = n // 2
    half = 5.0 * np.sqrt(n / 6.0)
    ids = [f"q{i}" for i in range(mq)] + [f"g{i}" for i in range(n - mq)]
    agents, receives = [], {}
    for k, i in enumerate(ids):
        xy = rng.uniform(-half, half, 2)
        if i.startswith("q"):
            agents.append(AgentConfig(id=i, type="crazyflie", start=(xy[0], xy[1], 0.0), z=1.0 + 0.5 * k))
            receives[i] = [ids[k - 1]] if k else []
        else:
            j = k - mq
            agents.append(AgentConfig(id=i, type="burger", start=(xy[0], xy[1], rng.uniform(-3, 3)), v_max=0.22,
                                      omega_max=1.8))
            receives[i] = [f"q{j % mq}"] + ([f"g{j - 1}"] if j else [])
    offs = np.array([[3.0 * (k % mq % 4), 3.0 * (k % mq // 4)] for k in range(n)], dtype=float)
    return Team(agents=tuple(agents), graph=CommGraph.from_neighbours(ids, receives, [ids[0]]), offsets=offs)


def _sim(n: int, controller: str, t_max: float = 100.0):
    from controllers.reference import PointReference
    from controllers.simulate import SimConfig, Simulation

    return Simulation(_team(n), controller, PointReference(point=(-5.0, -10.0)),
                      config=SimConfig(dt=0.01, t_max=t_max, stop_on_goal=False, collision="count"))


def run() -> str:
    out = ["## Controllers and closed-loop simulator\n",
           "Fixed step dt = 0.01 s (100 Hz), thesis gains. A step = local formation errors for every agent, the "
           "quadrotor law (both axes) and the 2WMR law, plant saturation and NaN check, exact ZOH quadrotor and "
           "exact-arc unicycle integration, recording, collision and stop tests. Teams are the ch3 pattern (half "
           "quadrotors in a pinned chain, each 2WMR listening to its quadrotor and the previous 2WMR).\n"]
    # 1. one step, 6 agents
    rows = []
    for ctrl in ("smc", "tsmc"):
        sim = _sim(6, ctrl, t_max=1e4)
        t = median_time(sim.step, repeat=15, warmup=50, min_time=0.02)
        rows.append([ctrl.upper(), fmt_time(t)])
    out.append("### One control + plant step, 6 agents (3 quadrotors + 3 2WMRs)\n")
    out.append(md_table(["controller", "time per step"], rows))
    # 2. 100 s run at 100 Hz
    rows = []
    for ctrl in ("smc", "tsmc"):
        walls, loops = [], []
        for _ in range(3):
            sim = _sim(6, ctrl, t_max=100.0)
            t0 = time.perf_counter()
            while sim.step():
                pass
            t1 = time.perf_counter()
            sim._result(t1 - t0)  # recordings -> errors, sliding variables, metrics
            t2 = time.perf_counter()
            loops.append(t1 - t0)
            walls.append(t2 - t0)
        w, lp = float(np.median(walls)), float(np.median(loops))
        rows.append([ctrl.upper(), "10 000", fmt_time(lp), fmt_time(w), f"{100.0 / w:.0f}×"])
    out.append("\n### A 100 s run at 100 Hz, 6 agents\n")
    out.append(md_table(["controller", "steps", "loop", "loop + results", "faster than real time"], rows))
    # 3. scaling
    rows = []
    for n in (6, 24, 100):
        cells = [str(n)]
        for ctrl in ("smc", "tsmc"):
            sim = _sim(n, ctrl, t_max=1e4)
            t = median_time(sim.step, repeat=9, warmup=20, min_time=0.02)
            cells += [fmt_time(t), fmt_time(t / n)]
        rows.append(cells)
    out.append("\n### Cost per step vs team size\n")
    out.append(md_table(["agents", "SMC / step", "SMC / agent", "TSMC / step", "TSMC / agent"], rows))
    out.append("\nWith a handful of agents the step is bound by numpy call overhead (~0.3 µs per array "
               "operation, ~150 operations per step), so the per-step cost stays nearly flat from 6 to 24 agents and "
               "grows sub-linearly to 100 (dense n×n graph products and the pairwise collision test are the "
               "O(n²) parts; they stay small at these sizes).\n")
    return "\n".join(out)


if __name__ == "__main__":  # pragma: no cover
    print(run())
