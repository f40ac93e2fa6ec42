"""Figures of the maps layer (matplotlib, imported lazily by the callers; never by core code)."""
from __future__ import annotations

import numpy as np

__all__ = ["draw_world"]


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
