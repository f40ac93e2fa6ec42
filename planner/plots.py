"""Figures of planned trajectories (matplotlib; import this module lazily, never from core code).

* :func:`plot_plan` — SDF heat map, obstacles (the SDF's zero level set,
  filled), planned paths (dense GP interpolation, support states as dots),
  starts/goals and formation snapshots (segments between formation partners
  at evenly spaced times).
* :func:`plot_formation_comparison` — the same with and without the
  formation factor side by side, plus the leader displacement error
  ‖(p_a − p_b) − δ_ab‖ over time.
"""
from __future__ import annotations

import numpy as np

__all__ = ["draw_sdf", "draw_plan", "draw_refined", "plot_plan", "plot_formation_comparison"]

_COLOURS = ("tab:red", "tab:green", "tab:blue", "tab:cyan", "tab:orange", "tab:purple", "tab:brown", "tab:pink")


def draw_sdf(ax, sdf, *, colorbar: bool = True, vmax: float | None = 1.0):
    """SDF heat map and filled obstacles (sdf < 0) on ``ax``."""
    x0, y0, x1, y1 = sdf.extent
    h = 0.5 * sdf.resolution
    ext = (x0 - h, x1 + h, y0 - h, y1 + h)
    v = sdf.values
    top = float(np.max(v)) if vmax is None else vmax
    im = ax.imshow(np.clip(v, None, top), origin="lower", extent=ext, cmap="magma", alpha=0.85, vmin=min(0.0, float(v.min())), vmax=top)
    if colorbar:
        ax.figure.colorbar(im, ax=ax, label="signed distance [m]", shrink=0.75)
    xs = np.linspace(x0, x1, v.shape[1])
    ys = np.linspace(y0, y1, v.shape[0])
    if v.min() < 0:
        ax.contourf(xs, ys, v, levels=[v.min() - 1, 0.0], colors=["0.25"])
        ax.contour(xs, ys, v, levels=[0.0], colors="k", linewidths=0.8)
    ax.set_xlim(ext[0], ext[1])
    ax.set_ylim(ext[2], ext[3])
    ax.set_aspect("equal")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")


def draw_plan(ax, problem, result, *, snapshots: int = 6, style: str = "-", label_suffix: str = "", roles=None,
              colours=_COLOURS):
    """Paths, support states, starts (×), goals (○) and formation snapshots of ``result`` on ``ax``."""
    trajs = result.trajectories
    for i, a in enumerate(problem.agents):
        tr = trajs[a.id]
        c = colours[i % len(colours)]
        _, p = tr.dense_positions(10)
        name = a.id if roles is None or a.id not in roles else f"{a.id} ({roles[a.id]})"
        ax.plot(p[:, 0], p[:, 1], style, color=c, lw=1.6, label=name + label_suffix)
        ax.plot(tr.positions[:, 0], tr.positions[:, 1], ".", color=c, ms=3)
        ax.plot(*a.start[:2], "x", color=c, ms=8, mew=2)
        ax.plot(*a.goal[:2], "o", color=c, ms=8, mfc="none", mew=2)
    if snapshots and problem.formation:
        t0, t1 = trajs[problem.agents[0].id].start_time, trajs[problem.agents[0].id].end_time
        ts = np.linspace(t0, t1, snapshots + 2)[1:-1]
        for e in problem.formation:
            pa, pb = trajs[e.a].sample(ts)[0], trajs[e.b].sample(ts)[0]
            for u, w in zip(pa, pb):
                ax.plot([u[0], w[0]], [u[1], w[1]], style, color="w", lw=1.0, alpha=0.9)
                ax.plot([u[0], w[0]], [u[1], w[1]], "s", color="w", ms=3, alpha=0.9)


def draw_refined(ax, refined, *, colours=_COLOURS, order=()):
    """The refined unicycle trajectories (``{id: planner.refine.RefinedTrajectory}``) as dashed black-edged lines
    with a heading arrow every few nodes; a failed refinement is drawn dotted and labelled with its status."""
    ids = list(order) + [a for a in refined if a not in order]
    for i, aid in enumerate(a for a in ids if a in refined):
        r = refined[aid]
        x, y = np.asarray(r.x, float), np.asarray(r.y, float)
        if x.size == 0:
            continue
        c = colours[ids.index(aid) % len(colours)]
        ls = "--" if r.success else ":"
        ax.plot(x, y, ls, color="k", lw=2.6, alpha=0.8)
        ax.plot(x, y, ls, color=c, lw=1.4, label=f"{aid} refined{'' if r.success else f' ({r.status})'}")
        step = max(1, x.size // 12)
        th = np.asarray(r.theta, float)[::step]
        ax.quiver(x[::step], y[::step], np.cos(th), np.sin(th), color=c, scale=30, width=0.004, alpha=0.9)


def plot_plan(out_path, problem, result, *, snapshots: int = 6, title: str | None = None, roles=None,
              refined=None, leg_goals=None) -> None:
    """Write a figure of one plan to ``out_path`` (PNG/PDF by extension).

    ``refined``: ``{id: RefinedTrajectory}`` drawn over the GP paths (``tvf plan --refine``); ``leg_goals``:
    the team goal of each leg of a sequence, drawn as numbered stars (every leg is in ``result``).
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(9, 5.5))
    draw_sdf(ax, problem.sdf)
    draw_plan(ax, problem, result, snapshots=snapshots, roles=roles)
    if refined:
        draw_refined(ax, refined, order=[a.id for a in problem.agents])
    for k, g in enumerate(leg_goals or ()):
        g = np.asarray(g, float)
        ax.plot(g[0], g[1], "*", color="gold", mec="k", ms=13, label="leg goals" if k == 0 else None)
        ax.annotate(str(k + 1), (g[0], g[1]), textcoords="offset points", xytext=(7, 5), fontsize=9, color="k",
                    fontweight="bold")
    ax.set_title(title or f"{result.status}: {result.iterations} it, {result.solve_time_s * 1e3:.0f} ms, "
                          f"min clearance {result.min_clearance_m:.3f} m")
    ax.legend(loc="upper right", fontsize=8)
    fig.tight_layout()
    fig.savefig(out_path, dpi=120)
    plt.close(fig)


def plot_formation_comparison(out_path, problem, comparison, *, snapshots: int = 6, title: str | None = None) -> None:
    """Paths with/without the formation factor and the displacement error over time (one figure)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig = plt.figure(figsize=(14, 8.5))
    gs = fig.add_gridspec(2, 2, height_ratios=[3, 1.6])
    rows = (("with formation factor", comparison.with_formation, comparison.metrics_with),
            ("without formation factor", comparison.without_formation, comparison.metrics_without))
    for j, (label, res, m) in enumerate(rows):
        ax = fig.add_subplot(gs[0, j])
        draw_sdf(ax, problem.sdf, colorbar=False)
        draw_plan(ax, problem, res, snapshots=snapshots)
        ax.set_title(f"{label}: {res.status}\nRMS |Δ−δ| {m.rms_displacement_error_m:.3f} m, min spacing "
                     f"{m.min_leader_spacing_m:.2f} m, clearance {m.min_clearance_m:.3f} m", fontsize=9)
    ax = fig.add_subplot(gs[1, :])
    for label, res, ls in (("with", comparison.with_formation, "-"), ("without", comparison.without_formation, "--")):
        first = res.trajectories[problem.agents[0].id]
        t = first.dense_times(10)
        for e in problem.formation:
            err = np.linalg.norm(res.trajectories[e.a].sample(t)[0] - res.trajectories[e.b].sample(t)[0] - e.delta, axis=1)
            ax.plot(t, err, ls, label=f"{e.a}–{e.b} {label} formation factor")
    ax.set_xlabel("t [s]")
    ax.set_ylabel("‖(p_a − p_b) − δ_ab‖ [m]")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(out_path, dpi=110)
    plt.close(fig)
