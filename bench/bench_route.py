"""Route search for GPMP2's initialisation: which shortest-path library, and what a search costs.

One search = the minimum-cost 8-connected path on the SDF lattice from a
start to a goal cell (cost 1 per metre plus the clearance term of
planner.route), the same cost array for every implementation:

* ``skimage MCP_Geometric`` — scikit-image's compiled Dijkstra on the
  array itself (what planner.route uses);
* ``scipy csgraph.dijkstra`` — SciPy's compiled Dijkstra on a sparse graph
  built from the array with numpy (the graph build is part of its time: a
  planner builds it per request);
* ``python heapq`` — a textbook Dijkstra loop in Python (the baseline the
  issue rules out; only on the small map).

Also: ``planner.route.find_routes`` end to end (up to 3 homotopy classes,
smoothing), and a 4000 × 4000-cell map (the largest the planner accepts
in its bad-input tests) with time and peak resident memory.
"""
from __future__ import annotations

import heapq
import math
import resource
import time

import numpy as np

from bench.timing import fmt_time, md_table, median_time

R = 0.105


def _maze_world(size: float, res: float, seed: int = 0):
    from maps import World
    from maps.geometry import Wall

    rng = np.random.default_rng(seed)
    walls = []
    n = int(size // 2)
    for i in range(1, n):
        x = i * size / n
        gap = rng.uniform(0.1 * size, 0.9 * size)
        walls.append(Wall(start=(x, 0.0), end=(x, gap - 0.4), thickness=0.1))
        walls.append(Wall(start=(x, gap + 0.4), end=(x, size), thickness=0.1))
    return World(bounds=(0.0, 0.0, size, size), primitives=tuple(walls))


def _cost(sdf):
    V = sdf.values
    free = V >= R
    pen = np.clip(1.0 - (V - R) / 0.3, 0.0, 1.0)
    return np.where(free, 1.0 + 4.0 * pen, np.inf)


def _ends(sdf, start, goal):
    def cell(p):
        u = (np.asarray(p, float) - sdf.origin) / sdf.resolution
        return (int(round(u[1])), int(round(u[0])))
    return cell(start), cell(goal)


def _mcp(cost, s, g):
    from skimage.graph import MCP_Geometric

    m = MCP_Geometric(cost, fully_connected=True)
    cum, _ = m.find_costs([s], [g])
    return float(cum[g])


def _csgraph(cost, s, g):
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import dijkstra

    rows, cols = cost.shape
    idx = np.arange(rows * cols).reshape(rows, cols)
    src, dst, w = [], [], []
    for dr, dc in ((0, 1), (1, 0), (1, 1), (1, -1)):
        a = idx[max(0, -dr):rows - max(0, dr), max(0, -dc):cols - max(0, dc)]
        b = idx[max(0, dr):rows - max(0, -dr) or None, max(0, dc):cols - max(0, -dc) or None]
        ca = cost.ravel()[a.ravel()]
        cb = cost.ravel()[b.ravel()]
        ww = 0.5 * (ca + cb) * math.hypot(dr, dc)
        ok = np.isfinite(ww)
        src += [a.ravel()[ok], b.ravel()[ok]]
        dst += [b.ravel()[ok], a.ravel()[ok]]
        w += [ww[ok], ww[ok]]
    G = coo_matrix((np.concatenate(w), (np.concatenate(src), np.concatenate(dst))), shape=(rows * cols,) * 2).tocsr()
    d = dijkstra(G, indices=idx[s], min_only=True)
    return float(d[idx[g]])


def _heapq(cost, s, g):
    rows, cols = cost.shape
    dist = np.full(cost.shape, np.inf)
    dist[s] = 0.0
    pq = [(0.0, s)]
    steps = [(dr, dc, math.hypot(dr, dc)) for dr in (-1, 0, 1) for dc in (-1, 0, 1) if dr or dc]
    while pq:
        d, (r, c) = heapq.heappop(pq)
        if (r, c) == g:
            return d
        if d > dist[r, c]:
            continue
        for dr, dc, L in steps:
            rr, cc = r + dr, c + dc
            if 0 <= rr < rows and 0 <= cc < cols and np.isfinite(cost[rr, cc]):
                nd = d + 0.5 * (cost[r, c] + cost[rr, cc]) * L
                if nd < dist[rr, cc]:
                    dist[rr, cc] = nd
                    heapq.heappush(pq, (nd, (rr, cc)))
    return math.inf


def _maps():
    out = [("maze 10 m, 0.05 m", _maze_world(10.0, 0.05).sdf(0.05), (0.5, 5.0), (9.5, 5.0)),
           ("maze 50 m, 0.05 m (1000²)", _maze_world(50.0, 0.05).sdf(0.05), (0.5, 25.0), (49.5, 25.0))]
    return out


def run() -> str:
    from planner.route import find_routes

    rows = []
    ratio_rows = []
    for name, sdf, start, goal in _maps():
        cost = _cost(sdf)
        s, g = _ends(sdf, start, goal)
        rep = 5 if cost.size < 1e5 else 2
        t_mcp = median_time(lambda: _mcp(cost, s, g), repeat=rep, warmup=1)
        t_cs = median_time(lambda: _csgraph(cost, s, g), repeat=rep, warmup=1)
        c1, c2 = _mcp(cost, s, g), _csgraph(cost, s, g)
        t_py = c3 = None
        if cost.size <= 50_000:
            t_py = median_time(lambda: _heapq(cost, s, g), repeat=2, warmup=0)
            c3 = _heapq(cost, s, g)
        t_routes = median_time(lambda: find_routes(sdf, start, goal, R), repeat=rep, warmup=1)
        n_routes = len(find_routes(sdf, start, goal, R))
        rows.append([name, f"{cost.shape[1]}×{cost.shape[0]}", fmt_time(t_mcp), fmt_time(t_cs),
                     "-" if t_py is None else fmt_time(t_py), fmt_time(t_routes), n_routes,
                     f"{abs(c1 - c2) / c1:.1e}" + ("" if c3 is None else f" / {abs(c1 - c3) / c1:.1e}")])
        ratio_rows.append([name, f"{t_cs / t_mcp:.1f}×", "-" if t_py is None else f"{t_py / t_mcp:.0f}×"])
    # the largest map: a 4000 × 4000-cell occupancy grid (200 m at 0.05 m, a maze drawn into the array)
    from maps import World
    from maps.grid import OCCUPIED, OccupancyGrid

    rng = np.random.default_rng(1)
    data = np.zeros((4000, 4000), np.int16)
    for c in range(200, 4000, 200):
        gap = int(rng.integers(400, 3600))
        data[:, c:c + 2] = OCCUPIED
        data[gap - 10:gap + 10, c:c + 2] = 0
    rss0 = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    t0 = time.perf_counter()
    world = World(bounds=(-0.025, -0.025, 199.975, 199.975),
                  grid=OccupancyGrid(data=data, resolution=0.05, origin=(0.0, 0.0)))
    big = world.sdf(0.05)
    t_sdf = time.perf_counter() - t0
    t0 = time.perf_counter()
    routes = find_routes(big, (2.0, 100.0), (198.0, 100.0), R)
    t_big = time.perf_counter() - t0
    rss1 = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    md = ["## Route search (planner.route)", "",
          "Minimum-cost 8-connected path on the SDF lattice (cost 1/m + clearance term), same cost array for each "
          "implementation; walls of a seeded maze. Relative cost differences show the implementations agree "
          "(skimage and SciPy differ only in how diagonal costs are averaged).", "",
          md_table(["map", "lattice", "skimage MCP", "scipy csgraph (incl. graph build)", "python heapq",
                    "find_routes (≤ 3 classes)", "classes found", "cost diff vs MCP (scipy / heapq)"], rows), "",
          md_table(["map", "scipy / skimage", "python / skimage"], ratio_rows), "",
          f"4000 × 4000-cell occupancy grid (200 m maze at 0.05 m): SDF {t_sdf:.1f} s, find_routes {t_big:.1f} s "
          f"({len(routes)} route(s), search on a block-min lattice of 0.05 m or coarser), peak RSS "
          f"{max(rss0, rss1) / 1024:.0f} MB (process maximum, includes everything before).", "",
          "Choice: scikit-image's MCP_Geometric works on the cost array directly (no graph to build), is "
          "compiled, and was the fastest here; SciPy's csgraph needs a sparse graph of 8 edges per cell first. "
          "OMPL (sampling-based) is compared as a whole planner in `tvf bench planner`.", ""]
    return "\n".join(md)


if __name__ == "__main__":
    print(run())
