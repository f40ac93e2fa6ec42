"""Figures of closed-loop formation runs (matplotlib, Agg backend, imported lazily inside the functions).

* :func:`plot_snapshots` — the thesis' snapshot figures (Figs 5.8–5.10, 5.23, 6.4, 6.9): the world, the
  agents' paths, and the team at several times (bodies to scale, the formation drawn as a polygon
  through the members in slot order, leaders filled, the reference marked);
* :func:`plot_zeta_height` — ζ, the passage width W and the quadrotor's commanded and flown height over
  time (Figs 6.7–6.8);
* :func:`plot_formation_errors` — shape error per member and the leader-selection times.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

__all__ = ["plot_snapshots", "plot_zeta_height", "plot_formation_errors", "snapshot_times"]


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _draw_world(ax, world):
    from matplotlib.patches import Circle as MCircle, Polygon as MPolygon

    if world is None:
        return
    for p in world.primitives:
        if hasattr(p, "radius") and hasattr(p, "center"):
            ax.add_patch(MCircle(tuple(p.center), p.radius, color="0.35", zorder=1))
        elif hasattr(p, "vertices"):
            ax.add_patch(MPolygon(np.asarray(p.vertices), closed=True, color="0.35", zorder=1))
    if getattr(world, "grid", None) is not None:
        g = world.grid
        occ = g.occupied()
        x0, y0, x1, y1 = g.extent
        ax.imshow(np.where(occ, 0.35, 1.0), cmap="gray", vmin=0, vmax=1, origin="lower", extent=(x0, x1, y0, y1),
                  zorder=0, interpolation="nearest")
    x0, y0, x1, y1 = world.bounds
    ax.set_xlim(x0, x1)
    ax.set_ylim(y0, y1)


def snapshot_times(result, k: int = 5, events=None) -> list[float]:
    """``k`` times for snapshots: evenly spread over the run, plus the leader-selection times (``events``,
    from the formation report) when given, at most ``k + 3`` in all."""
    t = result.times
    span = float(t[-1] - t[0])
    chosen = [float(e["t"]) for e in events or () if t[0] < e["t"] < t[-1]][: k + 3]
    for x in np.linspace(t[0], t[-1], k):  # evenly spread, skipping those too close to a chosen time
        if all(abs(x - c) > 0.06 * span for c in chosen):
            chosen.append(float(x))
    return sorted(round(x, 2) for x in chosen)


def _order(offsets):
    """Slot order for the formation polygon: by angle about the offsets' centroid (lines: along the line)."""
    c = offsets - offsets.mean(axis=0)
    if np.linalg.matrix_rank(c, tol=1e-6) <= 1:
        u = c[np.argmax(np.hypot(*c.T))]
        return np.argsort(c @ u)
    return np.argsort(np.arctan2(c[:, 1], c[:, 0]))


def plot_snapshots(result, path, *, world=None, times=None, members=None, title=None, report=None):
    """Paths and the team at ``times`` (default :func:`snapshot_times`) in one panel; returns ``path``."""
    plt = _plt()
    from matplotlib.patches import Circle as MCircle

    rep = report if report is not None else (result.formation or {})
    times = list(times) if times is not None else snapshot_times(result, 5, rep.get("leader_events"))
    n = len(result.ids)
    mem = np.arange(n) if members is None else np.asarray(members)
    fig, ax = plt.subplots(figsize=(8, 6))
    _draw_world(ax, world)
    cols = plt.get_cmap("tab10")(np.arange(n) % 10)
    P = result.positions
    for i in range(n):
        ax.plot(P[:, i, 0], P[:, i, 1], "-", color=cols[i], lw=0.8, alpha=0.6,
                label=f"{result.ids[i]} ({result.types[i]})")
    ev = sorted(rep.get("leader_events", []), key=lambda e: e["t"])
    shades = plt.get_cmap("viridis")(np.linspace(0.0, 0.9, len(times)))
    radius = {"burger": 0.105, "waffle": 0.22, "crazyflie": 0.05}
    for s, tt in enumerate(times):
        k = int(np.argmin(np.abs(result.times - tt)))
        leaders = set()
        for e in ev:
            if e["t"] <= result.times[k] + 1e-9:
                leaders = set(e["leaders"])
        X = P[k]
        off = result.offsets[k] if result.offsets is not None else np.zeros((n, 2))
        o = mem[_order(off[mem])] if len(mem) > 2 else mem
        loop = np.concatenate([o, o[:1]]) if len(o) > 2 else o
        ax.plot(X[loop, 0], X[loop, 1], "-", color=shades[s], lw=1.2, zorder=3)
        for i in range(n):
            r = radius.get(result.types[i], 0.1)
            lead = result.ids[i] in leaders
            ax.add_patch(MCircle(tuple(X[i]), r, facecolor=cols[i] if lead else "white", edgecolor=cols[i],
                                 lw=1.2, zorder=4, alpha=0.9))
        ax.annotate(f"t={result.times[k]:.0f} s", X[mem].mean(axis=0), textcoords="offset points", xytext=(0, 14),
                    ha="center", fontsize=7, color=shades[s], zorder=5)
    ax.plot([], [], "o", mfc="k", mec="k", label="leader (filled)")
    ax.set_aspect("equal")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, loc="best")
    if title:
        ax.set_title(_wrap(title), fontsize=10)
    return _save(fig, path)


def _save(fig, path) -> Path:
    import matplotlib.pyplot as plt

    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def _wrap(title: str, width: int = 80) -> str:
    import textwrap

    return "\n".join(textwrap.wrap(title, width))


def plot_zeta_height(result, path, *, report=None, title=None):
    """ζ (total widening), the measured passage width W, and — when the team has quadrotors — their commanded
    and flown heights (a ground-only team gets the two upper panels only)."""
    plt = _plt()
    rep = report if report is not None else (result.formation or {})
    tr = rep.get("trace", {})
    quad = [i for i, ty in enumerate(result.types) if ty == "crazyflie"]
    fig, axes = plt.subplots(3 if quad else 2, 1, figsize=(8, 7 if quad else 5), sharex=True)
    t = np.array(tr.get("t", []), dtype=float)
    if len(t):
        zt = np.array([np.nan if v is None else v for v in tr.get("zeta_total", [None] * len(t))], dtype=float)
        z = np.array([np.nan if v is None else v for v in tr.get("zeta", [None] * len(t))], dtype=float)
        axes[0].plot(t, zt, label="ζ_total (1 = widest, 0 = narrowest)")
        axes[0].plot(t, z, "--", lw=0.8, label="ζ of the current segment")
        W = np.array([np.nan if v is None else v for v in tr.get("W", [None] * len(t))], dtype=float)
        axes[1].plot(t, W, ".", ms=2, label="W (passage width, finite while a gap is tracked)")
    axes[0].set_ylabel("ζ")
    axes[0].set_ylim(-0.05, 1.05)
    axes[0].legend(fontsize=7)
    axes[1].set_ylabel("W [m]")
    axes[1].legend(fontsize=7)
    for i in quad:
        axes[2].plot(result.times, result.z[:, i], label=f"{result.ids[i]} height")
        if result.height_commands is not None:
            axes[2].plot(result.times, result.height_commands[:, i], "--", label=f"{result.ids[i]} commanded")
    if quad:
        axes[2].set_ylabel("z [m]")
        axes[2].legend(fontsize=7)
    axes[-1].set_xlabel("t [s]")
    for a in axes:
        a.grid(alpha=0.3)
    if title:
        axes[0].set_title(_wrap(title), fontsize=10)
    return _save(fig, path)


def plot_formation_errors(result, path, *, members=None, report=None, title=None):
    """Shape error of every member over time, with the leader-selection times as vertical lines."""
    from .formation_loop import shape_errors

    plt = _plt()
    rep = report if report is not None else (result.formation or {})
    n = len(result.ids)
    mem = np.arange(n) if members is None else np.asarray(members)
    off = result.offsets if result.offsets is not None else np.zeros_like(result.positions)
    E = shape_errors(result.positions, off, mem)
    fig, ax = plt.subplots(figsize=(8, 3.5))
    for c, i in enumerate(mem):
        ax.plot(result.times, E[:, c], lw=0.9, label=result.ids[i])
    for e in rep.get("leader_events", []):
        ax.axvline(e["t"], color="0.5", lw=0.8, ls=":")
    ax.set_xlabel("t [s]")
    ax.set_ylabel("shape error [m]")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
    if title:
        ax.set_title(_wrap(title), fontsize=10)
    return _save(fig, path)
