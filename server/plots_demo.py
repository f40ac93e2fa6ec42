"""Figure of ``tvf demo``: planned vs driven paths (matplotlib, imported lazily by the demo)."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np


def plot_demo_paths(out_path, scenario, log_dir, ids, *, doc: dict, epoch: float, scale: float,
                    title: str | None = None, snapshots: int = 6) -> None:
    """World, planned leader paths (dashed, GP-interpolated), driven paths of every agent (solid, from the
    trackers' run logs; × start, ○ end), the team goal (★) and formation snapshots (grey outlines, in slot
    order) at ``snapshots`` evenly spaced times of the run."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from server.plots import draw_world
    from server.schema import AgentTrajectory

    fig, ax = plt.subplots(figsize=(9, 5.8))
    draw_world(ax, scenario.world)
    colors = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    logs = {}
    for a in ids:
        p = Path(log_dir) / f"{a}.json"
        if p.is_file():
            logs[a] = json.loads(p.read_text())
    roles = doc.get("roles") or {}
    for k, (a, e) in enumerate(doc.get("agents", {}).items()):
        m = AgentTrajectory.from_entry(e, team="t", agent=a, plan_id="p", planner_id="p", stamp=0.0, t0=0.0)
        from server.tracker import PlanTrack

        tr = PlanTrack(m, 0.0)
        ts = np.linspace(m.t[0], m.t[-1], 400)
        P = np.array([tr.position(t) for t in ts])
        c = colors[list(ids).index(a) % len(colors)] if a in ids else colors[k % len(colors)]
        ax.plot(P[:, 0], P[:, 1], "--", color=c, lw=1.4, alpha=0.9, label=f"{a} planned ({e.get('role', '')})")
    for a in ids:
        lg = logs.get(a)
        if lg is None:
            continue
        s = lg["samples"]
        x, y = np.asarray(s["x"]), np.asarray(s["y"])
        if not len(x):
            continue
        c = colors[list(ids).index(a) % len(colors)]
        ax.plot(x, y, "-", color=c, lw=1.2, label=f"{a} driven ({roles.get(a, lg.get('role') or '-')})")
        ax.plot(x[0], y[0], "x", color=c, ms=8, mew=2)
        ax.plot(x[-1], y[-1], "o", mfc="none", color=c, ms=8, mew=1.5)
    # formation snapshots on a common time grid, members in slot order (outline of the shape)
    if logs and snapshots > 0 and scenario.formation is not None:
        t_lo = max(lg["samples"]["t"][0] for lg in logs.values() if lg["samples"]["t"])
        t_hi = min(lg["samples"]["t"][-1] for lg in logs.values() if lg["samples"]["t"])
        order = _outline_order(scenario, roles, [a for a in ids if a in logs])
        if t_hi > t_lo and len(order) >= 3:
            for t in np.linspace(t_lo, t_hi, snapshots):
                pts = []
                for a in order:
                    s = logs[a]["samples"]
                    pts.append((np.interp(t, s["t"], s["x"]), np.interp(t, s["t"], s["y"])))
                pts.append(pts[0])
                q = np.array(pts)
                ax.plot(q[:, 0], q[:, 1], "-", color="0.55", lw=0.7, alpha=0.8)
    for g in scenario.goals:
        ax.plot(g[0], g[1], "*", color="crimson", ms=14)
    ax.set_title(title or f"{scenario.name}: planned vs driven")
    ax.legend(loc="upper left", fontsize=7, ncol=2, framealpha=0.85)
    fig.tight_layout()
    fig.savefig(out_path, dpi=110)
    plt.close(fig)


def _outline_order(scenario, roles: dict, agents: list) -> list:
    """Agents ordered by the angle of their slot offset around the formation centre (a polygon outline)."""
    from server.tracker import role_slots

    slots = role_slots(scenario)
    offs = scenario.formation.offsets
    pts = []
    for a in agents:
        r = roles.get(a)
        s = slots.get(r, a) if r else a
        if s in offs:
            pts.append((a, np.asarray(offs[s], dtype=float)))
    if not pts:
        return []
    c = np.mean([p for _, p in pts], axis=0)
    pts.sort(key=lambda ap: np.arctan2(ap[1][1] - c[1], ap[1][0] - c[0]))
    return [a for a, _ in pts]
