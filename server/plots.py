"""Figures of the server/CLI layer (matplotlib, imported lazily by the commands)."""
from __future__ import annotations

import numpy as np


from maps.plots import draw_world  # noqa: E402,F401  (moved to the maps layer; the reproductions draw worlds too)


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
