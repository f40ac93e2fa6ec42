"""``paths.png`` of ``tvf demo`` (matplotlib, imported lazily by :mod:`server.demo`).

One figure: the map; every goal of the plan, filled when the team reached it and hollow when it did not
(numbered in order; agents' own goals per agent); the planned paths (dashed, GP-interpolated) and the driven
paths (solid, from the trackers' run logs, else the states the demo received) with × at the starts and ○ at
the ends; formation snapshots (grey outlines through the members in slot order) labelled with the time and
the active formation member (``square``, ``line``, …: the member the trackers commanded — their
``tvf.formation_state/1`` or their logged member switches — else, for a formation set, the member whose leader
displacement is nearest the planned leaders' at that time); faults (red ✕ where the agent was, or a red ring for
a router restart); and a legend entry for every kind of mark and every agent.
"""
from __future__ import annotations

import math

import numpy as np


def member_events(log_dir, ids, t0: float) -> list:
    """``[(t_rel, name), ...]`` sorted: the formation members the trackers logged switching to (``member``
    events of ``tvf.tracker_log/1``), when they log them."""
    import json
    from pathlib import Path

    out = []
    for a in ids:
        p = Path(log_dir) / f"{a}.json"
        if not p.is_file():
            continue
        try:
            evs = json.loads(p.read_text()).get("events", [])
        except (OSError, ValueError):
            continue
        for e in evs:
            name = e.get("name") or e.get("member_name")
            if e.get("event") == "member" and isinstance(name, str) and isinstance(e.get("t"), (int, float)):
                out.append((float(e["t"]) - t0, name))
    return sorted(out)


def active_member(doc: dict, legs: list, t_rel: float, events=()) -> str | None:
    """Name of the formation member active at relative time ``t_rel`` (module docstring); the trackers' own
    ``member`` events when given (the latest at or before ``t_rel``)."""
    from server.demo import _hermite

    past = [n for t, n in events if t <= t_rel + 1e-9]
    if past:
        return past[-1]

    form = doc.get("formation") or {}
    members = form.get("set") or []
    name = form.get("name")
    if not members:
        return name
    agents = doc.get("agents") or {}
    leg = next((lg for lg in legs if lg["t_end"] is not None and t_rel <= lg["t_end"] + 1e-9), legs[-1] if legs else None)
    lead = [a for a in (leg["planned"] if leg else []) if a in agents]
    if len(lead) < 2:
        return members[0].get("name", name)
    a, b = lead[0], lead[1]
    pa = _hermite(agents[a], [t_rel])[0][0]
    pb = _hermite(agents[b], [t_rel])[0][0]
    w = float(np.hypot(*(pa - pb)))
    best, err = None, math.inf
    for m in members:
        offs = m.get("offsets") or {}
        if a in offs and b in offs:
            e = abs(float(np.hypot(offs[a][0] - offs[b][0], offs[a][1] - offs[b][1])) - w)
            if e < err:
                best, err = m.get("name"), e
    return best or name


def _outline(sc, doc: dict, agents: list) -> list:
    """Agents ordered by the angle of their slot offset around the formation centre (a polygon outline)."""
    offs = (doc.get("formation") or {}).get("offsets") or {}
    if not offs and sc.formation is not None:
        offs = {a: list(o) for a, o in sc.formation.offsets.items()}
    pts = [(a, np.asarray(offs[a], float)) for a in agents if a in offs]
    if len(pts) < 2:
        return []
    c = np.mean([p for _, p in pts], axis=0)
    pts.sort(key=lambda ap: math.atan2(ap[1][1] - c[1], ap[1][0] - c[0]))
    return [a for a, _ in pts]


def plot_demo(out_path, sc, log_dir, ids, *, doc: dict, legs: list, record: dict, t0: float, goals: list,
              faults: list = (), title: str | None = None, snapshots: int = 6, formation_states=()) -> None:
    """Write the figure of the module docstring to ``out_path``."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.lines import Line2D

    from server.demo import _hermite, driven_tracks
    from server.plots import draw_world

    ids = list(ids)
    fig, ax = plt.subplots(figsize=(11, 6.4))
    draw_world(ax, sc.world)
    colors = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    col = {a: colors[i % len(colors)] for i, a in enumerate(ids)}
    roles = doc.get("roles") or {}
    handles = []
    # planned
    agents = doc.get("agents") or {}
    for a, e in agents.items():
        ts = np.linspace(e["t"][0], e["t"][-1], 500)
        P, _ = _hermite(e, ts)
        ax.plot(P[:, 0], P[:, 1], "--", color=col.get(a, "k"), lw=1.3, alpha=0.85)
    # driven
    tracks = driven_tracks(sc, log_dir, ids, record)
    for a in ids:
        tr = tracks.get(a)
        if tr is None:
            continue
        sel = tr["t"] >= t0 - 1e-9
        if not sel.any():
            sel = np.ones(len(tr["t"]), bool)
        x, y = tr["x"][sel], tr["y"][sel]
        ax.plot(x, y, "-", color=col[a], lw=1.2)
        ax.plot(x[0], y[0], "x", color=col[a], ms=8, mew=2)
        ax.plot(x[-1], y[-1], "o", mfc="none", color=col[a], ms=8, mew=1.5)
        handles.append(Line2D([], [], color=col[a], lw=2, label=f"{a} ({roles.get(a, '-')}, {sc.agent(a).type})"))
    # goals: the formation-centre goal of each leg (or each agent's own target), filled when reached
    for k, g in enumerate(goals):
        reached = g.get("t_reached_s") is not None
        pts = [g["goal"]] if g.get("goal") is not None else list((g.get("targets") or {}).values())
        for p in pts:
            ax.plot(p[0], p[1], "*", ms=15, mec="crimson", mfc="crimson" if reached else "none", mew=1.5, zorder=5)
            ax.annotate(str(k + 1), (p[0], p[1]), xytext=(6, 6), textcoords="offset points", color="crimson",
                        fontsize=8, zorder=6)
    # formation snapshots
    members = [a for a in ids if a in tracks]
    order = _outline(sc, doc, members)
    names = [m.get("name") for m in (doc.get("formation") or {}).get("set") or ()]

    def commanded_name(x):  # blend segment F_member → F_member+1: the nearer of the two (ζ < 0.5: the next)
        name, k, z = x[4], (x[5] if len(x) > 5 else None), (x[6] if len(x) > 6 else None)
        if isinstance(k, int) and isinstance(z, (int, float)) and z < 0.5 and k + 1 < len(names):
            return names[k + 1]
        return name

    mev = sorted((x[0] - t0, commanded_name(x)) for x in formation_states or () if len(x) > 4 and x[4]) or \
        member_events(log_dir, ids, t0)  # what the trackers commanded, else their logged member switches
    if len(order) >= 2 and snapshots > 0:
        t_hi = min(tracks[a]["t"][-1] for a in order)
        t_lo = max(t0, max(tracks[a]["t"][0] for a in order))
        if t_hi > t_lo:
            for t in np.linspace(t_lo, t_hi, snapshots):
                q = np.array([(np.interp(t, tracks[a]["t"], tracks[a]["x"]), np.interp(t, tracks[a]["t"], tracks[a]["y"]))
                              for a in order])
                ring = np.vstack((q, q[:1])) if len(q) >= 3 else q
                ax.plot(ring[:, 0], ring[:, 1], "-", color="0.45", lw=0.8, alpha=0.9, zorder=4)
                c = q.mean(axis=0)
                name = active_member(doc, legs, t - t0, mev) or "formation"
                ax.annotate(f"{t - t0:.0f} s {name}", (c[0], c[1]), xytext=(0, -14), textcoords="offset points",
                            ha="center", fontsize=7, color="0.25", zorder=6,
                            bbox=dict(boxstyle="round,pad=0.15", fc="white", ec="none", alpha=0.7))
    # faults
    for ev in faults or ():
        t = t0 + float(ev.get("t_s", 0.0))
        a = ev.get("agent")
        if a in tracks:
            tr = tracks[a]
            p = (np.interp(t, tr["t"], tr["x"]), np.interp(t, tr["t"], tr["y"]))
            ax.plot(*p, "X", color="red", ms=11, zorder=7)
            ax.annotate(ev["fault"].replace("_", " "), p, xytext=(6, -10), textcoords="offset points", color="red",
                        fontsize=7, zorder=7)
        elif members:
            q = np.array([(np.interp(t, tracks[b]["t"], tracks[b]["x"]), np.interp(t, tracks[b]["t"], tracks[b]["y"]))
                          for b in members]).mean(axis=0)
            ax.plot(*q, "o", mfc="none", mec="red", ms=16, mew=2, zorder=7)
            ax.annotate(ev["fault"].replace("_", " "), q, xytext=(8, 8), textcoords="offset points", color="red",
                        fontsize=7, zorder=7)
    marks = [Line2D([], [], color="0.2", ls="--", lw=1.3, label="planned path"),
             Line2D([], [], color="0.2", ls="-", lw=1.2, label="driven path"),
             Line2D([], [], color="0.2", marker="x", ls="none", ms=8, mew=2, label="start"),
             Line2D([], [], color="0.2", marker="o", mfc="none", ls="none", ms=8, label="end"),
             Line2D([], [], color="crimson", marker="*", ls="none", ms=13, label="goal reached (number: order)"),
             Line2D([], [], color="crimson", marker="*", mfc="none", ls="none", ms=13, label="goal not reached"),
             Line2D([], [], color="0.45", lw=0.8, label="formation snapshot (time, member)")]
    if faults:
        marks.append(Line2D([], [], color="red", marker="X", ls="none", ms=10, label="fault (agent / router)"))
    marks.append(plt.Rectangle((0, 0), 1, 1, fc="0.35", ec="none", label="obstacle"))
    ax.legend(handles=handles + marks, loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize=8, framealpha=0.9)
    ax.set_aspect("equal")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_title(title or f"{sc.name}: planned vs driven", fontsize=9)
    fig.tight_layout()
    fig.savefig(out_path, dpi=110, bbox_inches="tight")
    plt.close(fig)
