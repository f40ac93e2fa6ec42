"""Figures of the APF experiments (Table 4.1 paths, factor traces, parameter sweeps).

matplotlib is imported inside the functions (Agg backend), never at module
import, so core code can import this module's names cheaply; only the CLI
and the experiments call it.  Every function takes plain rows (dicts with
``_path``, ``_times``, ``_omega`` arrays as produced by
:func:`server.experiments.apf.run_case`) and writes one PNG.
"""
from __future__ import annotations

import numpy as np

__all__ = ["paths_figure", "factor_traces_figure", "sweep_figure", "distance_vs_figure", "chattering_figure",
           "classic_sweep_figure"]


def _plt():
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    return plt


def _draw_world(ax, world):
    from maps.geometry import Circle

    for prim in world.primitives:
        if isinstance(prim, Circle):
            ax.add_patch(_plt().Circle(prim.center, prim.radius, color="0.65", zorder=1))
        else:
            ax.add_patch(_plt().Polygon(prim.vertices, closed=True, color="0.65", zorder=1))


def _finish(fig, path):
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    _plt().close(fig)


def _label(r):
    if r["status"] == "reached":
        return f"{r['distance_m']:.2f} m, {r['time_s']:.1f} s, clr {r['min_clearance_m']:.3f} m"
    return f"{r['status']} at {r['time_s']:.1f} s"


def paths_figure(world, runs, path, *, title="", goal=None):
    """Overlay the paths of ``runs`` = [(label, row), ...] on the world."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(6, 6))
    _draw_world(ax, world)
    for lab, r in runs:
        p = r["_path"]
        ax.plot(p[:, 0], p[:, 1], lw=1.6, label=f"{lab}: {_label(r)}", zorder=3)
    if goal is not None:
        ax.plot(*goal, marker="*", color="red", ms=12, zorder=4)
    ax.plot(0, 0, "ko", ms=4)
    ax.set_aspect("equal")
    ax.set_xlim(-0.5, 5.7)
    ax.set_ylim(-0.5, 5.7)
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, loc="upper left")
    ax.set_title(title, fontsize=9)
    _finish(fig, path)


def factor_traces_figure(tr, path, *, term=0):
    """k_T, k_H, k_D (and the surface distance) of one obstacle term over time (thesis Fig 4.13)."""
    plt = _plt()
    t = tr["t"]
    inf = tr["in_field"][:, term]
    fig, (a1, a2) = plt.subplots(2, 1, figsize=(7, 5.5), sharex=True)
    for key, lab in (("k_t", "time factor $k_T$"), ("k_h", "heading factor $k_H$"), ("k_d", "velocity factor $k_D$")):
        y = np.where(inf, tr[key][:, term], np.nan)
        a1.plot(t, y, label=lab)
    a1.set_ylabel("factor [–]")
    a1.grid(alpha=0.3)
    a1.legend(fontsize=8)
    a1.set_title("novel APF factors while the obstacle is in the field (obstacle-based, sim 1)", fontsize=9)
    a2.plot(t, tr["d"][:, term], color="k", lw=1)
    a2.set_ylabel("surface distance [m]")
    a2.set_xlabel("t [s]")
    a2.grid(alpha=0.3)
    _finish(fig, path)


def sweep_figure(world, rows, name, path, *, goal=None):
    """Paths of a one-parameter sweep (``rows[i][name]`` the value)."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(6, 6))
    _draw_world(ax, world)
    cmap = plt.get_cmap("viridis")
    n = max(1, len(rows) - 1)
    for i, r in enumerate(rows):
        p = r["_path"]
        ax.plot(p[:, 0], p[:, 1], color=cmap(i / n), lw=1.2, label=f"{name} = {r[name]:g}: {_label(r)}", zorder=3)
    if goal is not None:
        ax.plot(*goal, marker="*", color="red", ms=12, zorder=4)
    ax.set_aspect("equal")
    ax.set_xlim(-0.5, 5.7)
    ax.set_ylim(-0.5, 5.7)
    ax.grid(alpha=0.3)
    if len(rows) <= 8:
        ax.legend(fontsize=6, loc="upper left")
    ax.set_title(f"novel APF, sweep of {name}", fontsize=9)
    _finish(fig, path)


def distance_vs_figure(rows, name, path):
    """Distance travelled vs the swept value (thesis Fig 4.6 for c)."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(6, 3.5))
    x = [r[name] for r in rows]
    ax.plot(x, [r["distance_m"] for r in rows], "o-")
    ax.set_xlabel(name)
    ax.set_ylabel("distance travelled [m]")
    ax.grid(alpha=0.3)
    _finish(fig, path)


def chattering_figure(rows, path):
    """dω/dt over time for each run (thesis Fig 4.7), with its RMS in the legend."""
    plt = _plt()
    fig, axes = plt.subplots(len(rows), 1, figsize=(7, 2.2 * len(rows)), sharex=True, squeeze=False)
    for ax, r in zip(axes[:, 0], rows):
        t, w = r["_times"], r["_omega"]
        d = np.diff(w) / np.diff(t)
        ax.plot(t[1:], d, lw=0.7)
        ax.set_ylabel("dω/dt [rad/s²]")
        ax.set_title(f"c = {r['c']:g}: RMS {r['rms_domega_dt']:.3f} rad/s²", fontsize=8)
        ax.grid(alpha=0.3)
    axes[-1, 0].set_xlabel("t [s]")
    _finish(fig, path)


def classic_sweep_figure(sweep, path):
    """Distance and time of the classic APF vs its gain ω_R, per simulation (failed runs marked)."""
    plt = _plt()
    fig, (a1, a2) = plt.subplots(1, 2, figsize=(9, 3.5))
    for s in sorted({r["sim"] for r in sweep}):
        rows = sorted((r for r in sweep if r["sim"] == s), key=lambda r: r["omega_r"])
        w = np.array([r["omega_r"] for r in rows])
        ok = np.array([r["status"] == "reached" for r in rows])
        dist = np.array([r["distance_m"] if r["status"] == "reached" else np.nan for r in rows])
        tim = np.array([r["time_s"] if r["status"] == "reached" else np.nan for r in rows])
        ln, = a1.semilogx(w, dist, "o-", label=f"sim {s}")
        a2.semilogx(w, tim, "o-", color=ln.get_color())
        if (~ok).any():
            a1.semilogx(w[~ok], np.full((~ok).sum(), 7.0), "x", color=ln.get_color())
            a2.semilogx(w[~ok], np.full((~ok).sum(), 31.8), "x", color=ln.get_color())
    a1.set_xlabel("classic ω_R [m²]")
    a1.set_ylabel("distance [m] (x: not reached)")
    a2.set_xlabel("classic ω_R [m²]")
    a2.set_ylabel("time [s]")
    for a in (a1, a2):
        a.grid(alpha=0.3)
    a1.legend(fontsize=8)
    _finish(fig, path)
