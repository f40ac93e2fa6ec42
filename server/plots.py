"""Figures of the server/CLI layer (matplotlib, imported lazily by the commands)."""
from __future__ import annotations

import numpy as np


def draw_world(ax, world, *, sdf=None, face="0.35"):
    """Draw a world's bounds, grid obstacles and primitives on ``ax`` (optional SDF heat map)."""
    import matplotlib.patches as mpatches

    x0, y0, x1, y1 = world.bounds
    if sdf is not None:
        ex = sdf.extent
        h = 0.5 * sdf.resolution
        im = ax.imshow(sdf.values, origin="lower", extent=(ex[0] - h, ex[2] + h, ex[1] - h, ex[3] + h),
                       cmap="viridis", alpha=0.6)
        ax.figure.colorbar(im, ax=ax, label="signed distance [m]", shrink=0.8)
    if world.grid is not None:
        g = world.grid
        ex = g.extent
        occ = np.ma.masked_where(~g.occupied(), np.ones(g.shape))
        ax.imshow(occ, origin="lower", extent=(ex[0], ex[2], ex[1], ex[3]), cmap="Greys", vmin=0, vmax=1.5)
    for p in world.primitives:
        if p.kind == "circle":
            ax.add_patch(mpatches.Circle(p.center, p.radius, color=face))
        else:
            ax.add_patch(mpatches.Polygon(p.vertices, closed=True, color=face))
    ax.add_patch(mpatches.Rectangle((x0, y0), x1 - x0, y1 - y0, fill=False, ec="k", lw=0.8))
    ax.set_xlim(x0 - 0.2, x1 + 0.2)
    ax.set_ylim(y0 - 0.2, y1 + 0.2)
    ax.set_aspect("equal")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")


def plot_scenario(scenario, out_path, *, show_sdf: bool = False) -> None:
    """Map, obstacles, agent starts (×, heading arrow) and goals (○ / ★ for team goals)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 6))
    sdf = scenario.world.sdf(max(scenario.resolution, 0.05)) if show_sdf else None
    draw_world(ax, scenario.world, sdf=sdf)
    colors = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    for k, a in enumerate(scenario.agents):
        c = colors[k % len(colors)]
        x, y, th = a.start
        ax.plot(x, y, "x", color=c, ms=9, mew=2, label=f"{a.id} ({a.type})")
        if a.is_ground:
            ax.arrow(x, y, 0.3 * np.cos(th), 0.3 * np.sin(th), color=c, width=0.01, head_width=0.08)
        for g in a.goals:
            ax.plot(g[0], g[1], "o", mfc="none", color=c, ms=9, mew=2)
    for i, g in enumerate(scenario.goals):
        ax.plot(g[0], g[1], "*", color="crimson", ms=14)
        ax.annotate(f"G{i + 1}", g, textcoords="offset points", xytext=(6, 6))
    ax.set_title(f"{scenario.name}")
    ax.legend(loc="best", fontsize=8)
    fig.tight_layout()
    fig.savefig(out_path, dpi=110)
    plt.close(fig)
