"""Figures of simulation results (matplotlib, Agg backend, imported lazily inside the functions).

* :func:`plot_paths` — horizontal paths, × at the starts, ○ at the ends, targets dashed;
* :func:`plot_errors` — formation error |p_i - target_i| vs time (and the team max);
* :func:`plot_commands` — quadrotor inputs u_x, u_y and 2WMR v, ω;
* :func:`plot_sliding` — sliding variables;
* :func:`plot_tilt` — quadrotor roll / pitch with the ±10° validity band;
* :func:`plot_summary` — all of the above in one figure; :func:`plot_all` — one PNG each;
* :func:`plot_error_comparison` — team error of several runs (e.g. SMC vs TSMC);
* :func:`animate` — GIF of the team moving (blitted frames, Pillow).

Every function takes a :class:`controllers.simulate.SimResult`; the ``plot_*``
panel functions draw into a given Axes (or a new figure) and return it.
"""
from __future__ import annotations

import math
from pathlib import Path

import numpy as np

__all__ = ["plot_paths", "plot_errors", "plot_commands", "plot_sliding", "plot_tilt", "plot_summary", "plot_all",
           "plot_error_comparison", "animate"]


def _plt():
    import matplotlib

    if matplotlib.get_backend().lower() != "agg":
        matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt

    return plt


def _colors(n):
    plt = _plt()
    cmap = plt.get_cmap("tab10")
    return [cmap(i % 10) for i in range(n)]


def _ax(ax):
    if ax is None:
        plt = _plt()
        _, ax = plt.subplots(figsize=(6, 4.5))
    return ax


def _label(res, i):
    kind = "quad" if res.types[i] == "crazyflie" else "2WMR"
    return f"{res.ids[i]} ({kind})"


def plot_paths(res, ax=None, *, world=None, show_targets: bool = True):
    """Paths in the x-y plane; × = start, ○ = end; dashed = targets (reference + offsets)."""
    ax = _ax(ax)
    if world is not None:
        _draw_world(ax, world)
    cols = _colors(len(res.ids))
    for i, c in enumerate(cols):
        p = res.positions[:, i]
        ax.plot(p[:, 0], p[:, 1], color=c, lw=1.4, label=_label(res, i))
        ax.plot(p[0, 0], p[0, 1], "x", color=c, ms=9, mew=2)
        ax.plot(p[-1, 0], p[-1, 1], "o", color=c, ms=8, mfc="none", mew=2)
        if show_targets:
            tg = res.targets[:, i]
            if np.ptp(tg, axis=0).max() > 1e-9:
                ax.plot(tg[:, 0], tg[:, 1], "--", color=c, lw=0.8, alpha=0.6)
            else:
                ax.plot(tg[-1, 0], tg[-1, 1], "+", color=c, ms=10, alpha=0.7)
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_title("paths (× start, ○ end)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, loc="best")
    return ax


def _draw_world(ax, world, *, label: bool = False):
    """Occupancy grid (occupied cells dark grey) and primitives of ``world``; with ``label`` one legend entry."""
    from matplotlib.patches import Circle as MCircle, Patch, Polygon as MPolygon

    grid = getattr(world, "grid", None)
    if grid is not None:
        x0, y0, x1, y1 = grid.extent
        occ = np.asarray(grid.occupied(), dtype=float)
        ax.imshow(np.ma.masked_where(occ < 0.5, occ), origin="lower", extent=(x0, x1, y0, y1), cmap="Greys",
                  vmin=0.0, vmax=1.6, interpolation="nearest", zorder=0)
    for prim in getattr(world, "primitives", ()):
        if hasattr(prim, "radius") and hasattr(prim, "center"):
            ax.add_patch(MCircle(prim.center, prim.radius, color="0.5", alpha=0.6))
        elif hasattr(prim, "vertices"):
            ax.add_patch(MPolygon(prim.vertices, closed=True, color="0.5", alpha=0.6))
    if label and (grid is not None or len(getattr(world, "primitives", ()))):
        return Patch(color="0.5", alpha=0.6, label="obstacles")
    return None


def _has(res, kind: str) -> bool:
    """Whether the team has quadrotors (``"quad"``) / ground robots (``"ground"``)."""
    q = np.asarray(res.quad_mask, bool)
    return bool(q.any()) if kind == "quad" else bool((~q).any())


def plot_errors(res, ax=None, *, log: bool = False):
    """Formation error norm per agent and the team max vs time."""
    ax = _ax(ax)
    e = np.sqrt((res.formation_errors ** 2).sum(-1))
    for i, c in enumerate(_colors(len(res.ids))):
        ax.plot(res.times, e[:, i], color=c, lw=1.0, label=res.ids[i])
    ax.plot(res.times, e.max(axis=1), "k--", lw=1.0, label="team max")
    tc = res.metrics.convergence_time_s
    if tc is not None:
        ax.axvline(tc, color="k", ls=":", lw=0.8)
    if log:
        ax.set_yscale("log")
    ax.set_xlabel("t [s]")
    ax.set_ylabel("|p - target| [m]")
    ax.set_title("formation error" + (f" (converged {tc:.1f} s)" if tc is not None else ""))
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, ncol=2)
    return ax


def plot_commands(res, axes=None):
    """Quadrotor inputs (u_x, u_y) and 2WMR commands (v, ω); returns the Axes — one panel per kind of agent
    present (two for a mixed team; given ``axes`` of a kind that is absent are hidden)."""
    plt = _plt()
    kinds = [k for k in ("quad", "ground") if _has(res, k)]
    if axes is None:
        _, axes = plt.subplots(len(kinds), 1, figsize=(6, 2.5 + 2.5 * len(kinds)), sharex=True, squeeze=False)
        axes = list(axes[:, 0])
        if len(kinds) == 1:
            axes = [axes[0], None] if kinds[0] == "quad" else [None, axes[0]]
    q = res.quad_mask
    cols = _colors(len(res.ids))
    a0, a1 = axes
    if a0 is not None and not _has(res, "quad"):
        a0.set_visible(False)
        a0 = None
    if a1 is not None and not _has(res, "ground"):
        a1.set_visible(False)
        a1 = None

    class _Null:  # drawing into an absent panel is a no-op
        def plot(self, *a, **k):
            return None

    a0 = a0 if a0 is not None else _Null()
    a1 = a1 if a1 is not None else _Null()
    for i, c in enumerate(cols):
        if q[i]:
            a0.plot(res.times, res.commands[:, i, 0], color=c, lw=0.9, label=f"{res.ids[i]} u_x")
            a0.plot(res.times, res.commands[:, i, 1], color=c, lw=0.9, ls="--", label=f"{res.ids[i]} u_y")
        else:
            a1.plot(res.times, res.commands[:, i, 0], color=c, lw=0.9, label=f"{res.ids[i]} v [m/s]")
            a1.plot(res.times, res.commands[:, i, 1], color=c, lw=0.9, ls="--", label=f"{res.ids[i]} ω [rad/s]")
    shown = [a for a in (a0, a1) if not isinstance(a, _Null)]
    if not isinstance(a0, _Null):
        a0.set_ylabel("quadrotor u")
    if not isinstance(a1, _Null):
        a1.set_ylabel("2WMR v, ω")
    shown[-1].set_xlabel("t [s]")
    shown[0].set_title("control inputs")
    for a in shown:
        a.grid(alpha=0.3)
        if a.lines:
            a.legend(fontsize=6, ncol=2)
    return tuple(shown)


def plot_sliding(res, ax=None):
    """Sliding variables (quadrotor s_x, s_y; 2WMR SMC s_x, s_y or TSMC s_α)."""
    ax = _ax(ax)
    q = res.quad_mask
    tsmc = res.controller.get("kind") == "tsmc"
    for i, c in enumerate(_colors(len(res.ids))):
        ax.plot(res.times, res.sliding[:, i, 0], color=c, lw=0.9, label=f"{res.ids[i]} " + ("s_x" if q[i] or not tsmc else "s_α"))
        if q[i] or not tsmc:
            ax.plot(res.times, res.sliding[:, i, 1], color=c, lw=0.9, ls="--")
    ax.set_xlabel("t [s]")
    ax.set_ylabel("s")
    ax.set_title("sliding surfaces (dashed: y axis)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=6, ncol=2)
    return ax


def plot_tilt(res, ax=None, *, limit_deg: float = 10.0):
    """Quadrotor pitch (x axis) and roll (y axis) in degrees with the ±limit band."""
    ax = _ax(ax)
    q = np.flatnonzero(res.quad_mask)
    cols = _colors(len(res.ids))
    for i in q:
        ax.plot(res.times, np.degrees(res.tilt[:, i, 0]), color=cols[i], lw=0.9, label=f"{res.ids[i]} pitch")
        ax.plot(res.times, np.degrees(res.tilt[:, i, 1]), color=cols[i], lw=0.9, ls="--", label=f"{res.ids[i]} roll")
    for s in (-1, 1):
        ax.axhline(s * limit_deg, color="r", ls=":", lw=0.8)
    ax.set_xlabel("t [s]")
    ax.set_ylabel("angle [deg]")
    peak = res.metrics.peak_tilt_deg
    ax.set_title("roll / pitch" + (f" (peak {peak:.2f}°)" if peak is not None else " (no quadrotors)"))
    ax.grid(alpha=0.3)
    if ax.lines and len(q):
        ax.legend(fontsize=6, ncol=2)
    return ax


def plot_summary(res, path, *, title: str | None = None, world=None):
    """One figure: paths, errors, commands (a panel per kind of agent present), sliding variables and — with
    quadrotors in the team — roll/pitch; saved to ``path``."""
    plt = _plt()
    fig = plt.figure(figsize=(15, 8.5))
    gs = fig.add_gridspec(2, 3)
    plot_paths(res, fig.add_subplot(gs[:, 0]), world=world)
    plot_errors(res, fig.add_subplot(gs[0, 1]))
    both = _has(res, "quad") and _has(res, "ground")
    quads = _has(res, "quad")
    cmd_cell = gs[0, 2] if quads else gs[1, 2]
    if both:
        sub = cmd_cell.subgridspec(2, 1, hspace=0.05)
        a0 = fig.add_subplot(sub[0])
        a1 = fig.add_subplot(sub[1], sharex=a0)
        plot_commands(res, (a0, a1))
    else:
        a = fig.add_subplot(cmd_cell)
        plot_commands(res, (a, None) if quads else (None, a))
    plot_sliding(res, fig.add_subplot(gs[1, 1]))
    if quads:
        plot_tilt(res, fig.add_subplot(gs[1, 2]))
    else:  # ground-only team: the commands take the tilt panel's place; the paths' neighbour shows the speed
        ax = fig.add_subplot(gs[0, 2])
        cols = _colors(len(res.ids))
        sp = np.sqrt((res.velocities ** 2).sum(-1))
        for i, c in enumerate(cols):
            ax.plot(res.times, sp[:, i], color=c, lw=0.9, label=res.ids[i])
        ax.set_xlabel("t [s]")
        ax.set_ylabel("speed [m/s]")
        ax.set_title("speed")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=6, ncol=2)
    fig.suptitle(title or f"{res.controller.get('kind', '').upper()} — {res.status} at {res.t_end:.1f} s")
    fig.tight_layout()
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return Path(path)


def plot_all(res, out_dir, prefix: str = "run", *, world=None, progress=None) -> list[Path]:
    """One PNG per figure kind in ``out_dir``: ``<prefix>_{paths,errors,commands,sliding}.png`` and, when the
    team has quadrotors, ``<prefix>_tilt.png``.  ``progress(path, k, n)``: called after the k-th (1-based) of
    the n figures is written."""
    plt = _plt()
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    files = []
    kinds = [("paths", lambda: plot_paths(res, world=world)), ("errors", lambda: plot_errors(res)),
             ("commands", lambda: plot_commands(res)), ("sliding", lambda: plot_sliding(res))]
    if _has(res, "quad"):
        kinds.append(("tilt", lambda: plot_tilt(res)))
    for name, fn in kinds:
        r = fn()
        fig = (r[0] if isinstance(r, (tuple, list, np.ndarray)) else r).figure
        fig.tight_layout()
        f = out / f"{prefix}_{name}.png"
        fig.savefig(f, dpi=90)
        plt.close(fig)
        files.append(f)
        if progress is not None:
            progress(f, len(files), len(kinds))
    return files


def plot_error_comparison(results: dict, path, *, title: str = "formation error"):
    """Team formation error (max over agents) of several runs, log scale; ``results`` = {label: SimResult}."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(7, 4))
    for label, res in results.items():
        e = np.sqrt((res.formation_errors ** 2).sum(-1)).max(axis=1)
        ax.plot(res.times, np.maximum(e, 1e-6), lw=1.2, label=label)
    ax.set_yscale("log")
    ax.set_xlabel("t [s]")
    ax.set_ylabel("team max |p - target| [m]")
    ax.set_title(title)
    ax.grid(alpha=0.3, which="both")
    ax.legend()
    fig.tight_layout()
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return Path(path)


def animate(res, path, *, fps: int = 15, max_frames: int = 150, world=None, trail: bool = True, dpi: int = 100,
            title: str | None = None, min_px: int = 640, progress=None):
    """GIF of the team (Pillow): agents as markers (quadrotors ▲, 2WMRs ● with heading), trails, targets +.

    The view covers the whole map (``world.bounds``, plus anything that leaves it), with the obstacles, axes
    in metres, a legend (agents, targets, obstacles) and ``title`` (e.g. the scenario name) with the time
    stamp of each frame; the shorter side of the image is at least ``min_px`` pixels.  ``progress``: an
    optional ``progress(fraction)`` callback called after each rendered frame.
    """
    plt = _plt()
    from matplotlib.lines import Line2D

    T = len(res.times)
    idx = np.unique(np.linspace(0, T - 1, min(max_frames, T)).round().astype(int))
    P = res.positions
    lo = np.minimum(P.reshape(-1, 2).min(0), res.targets.reshape(-1, 2).min(0)) - 0.5
    hi = np.maximum(P.reshape(-1, 2).max(0), res.targets.reshape(-1, 2).max(0)) + 0.5
    if world is not None and getattr(world, "bounds", None) is not None:
        b = np.asarray(world.bounds, float)
        lo = np.minimum(lo, b[:2])
        hi = np.maximum(hi, b[2:])
    span = np.maximum(hi - lo, 1e-6)
    aspect = float(span[1] / span[0])
    # map panel of width w_in, plus room for the legend on the right and the labels
    w_in = 7.0
    h_in = max(3.0, min(12.0, w_in * aspect))
    fig_w, fig_h = w_in + 2.4, h_in + 1.2
    scale_px = max(1.0, min_px / (dpi * min(fig_w, fig_h)))
    fig, ax = plt.subplots(figsize=(fig_w * scale_px, fig_h * scale_px))
    handles = []
    if world is not None:
        h = _draw_world(ax, world, label=True)
        if h is not None:
            handles.append(h)
    ax.set_xlim(lo[0], hi[0])
    ax.set_ylim(lo[1], hi[1])
    ax.set_aspect("equal")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.grid(alpha=0.3)
    cols = _colors(len(res.ids))
    q = res.quad_mask
    trails = [ax.plot([], [], color=c, lw=1.0)[0] for c in cols]
    marks = [ax.plot([], [], "^" if q[i] else "o", color=c, ms=8, label=_label(res, i))[0] for i, c in enumerate(cols)]
    heads = [ax.plot([], [], color=c, lw=2)[0] for c in cols]
    tgt = ax.plot([], [], "k+", ms=9)[0]
    handles = ([Line2D([], [], marker="^" if q[i] else "o", color=c, ls="-", lw=1.0, label=_label(res, i))
                for i, c in enumerate(cols)]
               + [Line2D([], [], marker="+", color="k", ls="", ms=9, label="targets")] + handles)
    ax.legend(handles=handles, loc="upper left", bbox_to_anchor=(1.02, 1.0), fontsize=8, borderaxespad=0.0)
    name = title or f"{res.controller.get('kind', '').upper()} run"
    txt = ax.set_title(f"{name} — t = {res.times[-1]:.1f} s / {res.t_end:.1f} s")  # full width for the layout
    length = 0.03 * float(np.max(span))

    def update(f):
        k = idx[f]
        for i in range(len(res.ids)):
            if trail:
                trails[i].set_data(P[:k + 1, i, 0], P[:k + 1, i, 1])
            marks[i].set_data([P[k, i, 0]], [P[k, i, 1]])
            if not q[i]:
                th = res.headings[k, i]
                heads[i].set_data([P[k, i, 0], P[k, i, 0] + length * math.cos(th)],
                                  [P[k, i, 1], P[k, i, 1] + length * math.sin(th)])
        tgt.set_data(res.targets[k, :, 0], res.targets[k, :, 1])
        txt.set_text(f"{name} — t = {res.times[k]:.1f} s / {res.t_end:.1f} s")
        return trails + marks + heads + [tgt, txt]

    # blitting: the map, axes, grid and legend are drawn once; each frame redraws only the moving artists
    fig.tight_layout()
    fig.set_dpi(dpi)
    moving = trails + marks + heads + [tgt, txt]
    for a in moving:
        a.set_animated(True)
    canvas = fig.canvas
    canvas.draw()
    background = canvas.copy_from_bbox(fig.bbox)
    # Pillow, through matplotlib (its required dependency, which matplotlib's own GIF writer uses): plots modules
    # depend on matplotlib only (tests/test_layers.py)
    from matplotlib import animation as _manim

    Image = _manim.Image

    def render(f):
        update(f)
        canvas.restore_region(background)
        for a in moving:
            fig.draw_artist(a)
        return Image.fromarray(np.asarray(canvas.buffer_rgba())[..., :3].copy())

    # one palette for every frame, from the last one (all trails drawn): mapping onto it is fast
    palette = render(len(idx) - 1).quantize(colors=128, method=Image.Quantize.MEDIANCUT)
    frames = []
    for f in range(len(idx)):
        frames.append(render(f).quantize(palette=palette, dither=Image.Dither.NONE))
        if progress is not None:
            progress((f + 1) / len(idx))
    plt.close(fig)
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    frames[0].save(str(path), format="GIF", save_all=True, append_images=frames[1:], duration=int(round(1000 / fps)),
                   loop=0, optimize=False)
    return Path(path)
