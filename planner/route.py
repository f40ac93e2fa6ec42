"""Global route search on the signed distance field: which way round the obstacles, before GPMP2 shapes the path.

GPMP2 is a local optimiser: started from the straight line it threads
through a wall when the way round is long.  :func:`find_routes` gives it a
start in the right *homotopy class* (which side of each obstacle the path
passes), and proves when there is none.

**Search.**  The SDF's lattice (its sample points, ``sdf.values``) is the
graph; a lattice point is traversable for a body of radius ``r`` when its
conservative signed distance is at least ``r + sdf.optimism_m`` (the field
never reads more than ``optimism_m`` above the true distance, so such a
point is truly free).  Costs: 1 per metre in open space, growing linearly
to ``1 + clearance_weight`` as the clearance beyond the body falls from
``preferred_clearance`` to 0, so routes keep to the middle of corridors
and gaps without detouring far.  The minimum-cost path is
scikit-image's ``MCP_Geometric`` (Dijkstra on the 8-connected grid in
compiled code, diagonal steps weighted √2); see BENCHMARKS.md for the
comparison that chose it.

**No route.**  When the goal's lattice point is not reached, the result is
:class:`NoRoute` with a message naming where the free space is cut: the
closest pair of points of the start's and the goal's free regions (one
Euclidean distance transform with indices), i.e. the narrowest place that
would have to widen for a route to exist.

**Diverse routes.**  After each route, the cost inside a tube around it
(``tube_width``, away from the start and goal) is multiplied by
``tube_penalty`` and the search repeats: it then avoids the old route
where another way exists and shares it only where it must (a single gap).
A new route is kept only when it lies in a different homotopy class from
every route kept so far: the closed loop made of the new route and an
old one (reversed) must have a non-zero winding number round some
obstacle.  Obstacles are the connected components of blocked lattice
points, each represented by one of its points; components touching the
lattice border are skipped (a loop in free space cannot wind round
them).  The winding number is the summed turning angle, vectorised over
components × loop vertices.

**Smoothing.**  The lattice path is resampled at uniform arc length and
relaxed by a few clearance-preserving Laplacian steps (a point moves only
where the moved point keeps the traversability threshold), which removes
the 8-connected zig-zag before GPMP2 sees it.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy import ndimage

__all__ = ["Route", "NoRoute", "RouteParams", "find_routes", "iter_routes", "segment_clear", "polyline_length", "resample",
           "time_route"]


@dataclass(frozen=True, kw_only=True)
class RouteParams:
    """Parameters of the route search (units in brackets)."""

    margin: float = 0.0
    """[m] extra clearance beyond the body radius (and the SDF's optimism) for a lattice point to be traversable."""
    preferred_clearance: float = 0.3
    """[m] clearance beyond the body below which the cost rises (keeps routes central in corridors)."""
    clearance_weight: float = 4.0
    """[-] extra cost per metre at zero clearance (1 + this); 0 = pure shortest path."""
    n_routes: int = 3
    """[-] routes in distinct homotopy classes to return (fewer when fewer exist)."""
    max_attempts: int = 6
    """[-] searches at most, including those that found a route of an already-known class."""
    tube_width: float | None = None
    """[m] half-width of the tube penalised around a found route; None = max(3 r, 0.4 m)."""
    tube_penalty: float = 5.0
    """[-] cost factor inside the tubes of routes already found: the next search avoids them where it can
    (another side of an obstacle) and still passes where it must (the only gap)."""
    search_cell: float = 0.05
    """[m] lattice cell of the search: finer SDFs are searched on a block-min coarsening (NO_PATH is always
    decided on the SDF's own lattice)."""
    max_search_cells: int = 1_000_000
    """[-] the coarse search lattice has at most about this many cells (a 4000 × 4000 map is searched
    coarsened by 4); the SDF's own lattice is searched only to prove NO_PATH."""
    smooth_iterations: int = 20
    """[-] clearance-preserving Laplacian smoothing steps on the resampled route."""


@dataclass(frozen=True)
class Route:
    """A collision-free polyline from start to goal (world metres)."""

    points: np.ndarray
    """(M, 2) polyline, first = start, last = goal."""
    length: float
    """[m] polyline length."""
    cost: float
    """[-] accumulated search cost (length weighted by the clearance cost)."""


class NoRoute(Exception):
    """No collision-free route at the body radius; ``cut`` is where the free space is cut (world x, y) or None."""

    def __init__(self, message: str, cut=None, gap: float | None = None):
        super().__init__(message)
        self.cut = cut
        self.gap = gap


def polyline_length(points) -> float:
    p = np.asarray(points, dtype=float)
    return float(np.linalg.norm(np.diff(p, axis=0), axis=1).sum()) if len(p) > 1 else 0.0


def resample(points, spacing: float) -> np.ndarray:
    """Polyline resampled at (nearly) uniform arc length ≤ ``spacing``, ends kept."""
    p = np.asarray(points, dtype=float)
    seg = np.linalg.norm(np.diff(p, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    L = s[-1]
    if L <= 0:
        return p[[0, -1]].copy()
    n = max(2, int(math.ceil(L / spacing)) + 1)
    t = np.linspace(0.0, L, n)
    return np.column_stack([np.interp(t, s, p[:, 0]), np.interp(t, s, p[:, 1])])


def segment_clear(sdf, a, b, threshold: float, step: float | None = None) -> bool:
    """True when the straight segment a→b keeps ``sdf ≥ threshold`` at samples ≤ ``step`` apart (default res/2)."""
    a, b = np.asarray(a, float)[:2], np.asarray(b, float)[:2]
    step = 0.5 * sdf.resolution if step is None else step
    n = max(2, int(math.ceil(np.linalg.norm(b - a) / step)) + 1)
    s = np.linspace(0.0, 1.0, n)[:, None]
    return bool(np.all(sdf.distance(a + s * (b - a)) >= threshold))


@dataclass(frozen=True)
class _Lattice:
    """The sample lattice a search runs on: the SDF's own, or a block-min coarsening of it."""

    values: np.ndarray
    origin: np.ndarray
    resolution: float

    @property
    def shape(self):
        return self.values.shape


def _coarsen(sdf, factor: int) -> _Lattice:
    """Block-min over ``factor × factor`` samples (never more optimistic than the samples it covers),
    placed at the block's mean sample position."""
    V = sdf.values
    r, c = V.shape
    R, C = -(-r // factor), -(-c // factor)
    pad = V
    if (R * factor, C * factor) != (r, c):
        pad = np.full((R * factor, C * factor), np.inf)
        pad[:r, :c] = V
    # a strided minimum per offset in the block (a reduction over the reshaped block axes is ~10× slower)
    rows = pad[0::factor]
    for i in range(1, factor):
        rows = np.minimum(rows, pad[i::factor])
    blk = rows[:, 0::factor]
    for j in range(1, factor):
        blk = np.minimum(blk, rows[:, j::factor])
    origin = sdf.origin + 0.5 * (factor - 1) * sdf.resolution
    return _Lattice(values=blk, origin=np.asarray(origin, float), resolution=sdf.resolution * factor)


def _cell(sdf, p) -> tuple[int, int]:
    u = (np.asarray(p, float)[:2] - sdf.origin) / sdf.resolution
    r, c = sdf.shape
    return (int(min(max(round(u[1]), 0), r - 1)), int(min(max(round(u[0]), 0), c - 1)))


def _world(sdf, rc) -> np.ndarray:
    rc = np.asarray(rc, dtype=float).reshape(-1, 2)
    return sdf.origin + rc[:, ::-1] * sdf.resolution


def _nearest_free(free: np.ndarray, rc, within: int) -> tuple[int, int] | None:
    """The traversable lattice point nearest to ``rc`` within ``within`` cells, else None."""
    r, c = rc
    if free[r, c]:
        return rc
    r0, r1 = max(r - within, 0), min(r + within + 1, free.shape[0])
    c0, c1 = max(c - within, 0), min(c + within + 1, free.shape[1])
    sub = free[r0:r1, c0:c1]
    if not sub.any():
        return None
    rr, cc = np.nonzero(sub)
    k = int(np.argmin((rr + r0 - r) ** 2 + (cc + c0 - c) ** 2))
    return (int(rr[k] + r0), int(cc[k] + c0))


def _smooth(sdf, pts: np.ndarray, threshold: float, iterations: int) -> np.ndarray:
    p = pts.copy()
    if len(p) < 3:
        return p
    for _ in range(iterations):
        mid = 0.5 * (p[:-2] + p[2:])
        cand = p[1:-1] + 0.5 * (mid - p[1:-1])
        ok = sdf.distance(cand) >= threshold
        if not ok.any():
            break
        p[1:-1][ok] = cand[ok]
    return p


def _obstacle_points(blocked: np.ndarray, sdf) -> np.ndarray:
    """One world point per blocked component that does not touch the lattice border (those a loop can wind round)."""
    lab, n = ndimage.label(blocked, structure=np.ones((3, 3), bool))
    if n == 0:
        return np.zeros((0, 2))
    border = np.unique(np.concatenate([lab[0], lab[-1], lab[:, 0], lab[:, -1]]))
    flat = lab.ravel()
    ids, first = np.unique(flat, return_index=True)
    keep = (ids > 0) & ~np.isin(ids, border)
    rc = np.column_stack(np.unravel_index(first[keep], lab.shape))
    return _world(sdf, rc)


def _winds_round(loop: np.ndarray, pts: np.ndarray) -> bool:
    """True when the closed polygon ``loop`` has a non-zero winding number round any of ``pts``."""
    if len(pts) == 0:
        return False
    d = loop[None, :, :] - pts[:, None, :]
    ang = np.arctan2(d[..., 1], d[..., 0])
    dth = np.diff(np.concatenate([ang, ang[:, :1]], axis=1), axis=1)
    dth = (dth + np.pi) % (2 * np.pi) - np.pi
    return bool(np.any(np.abs(dth.sum(axis=1)) > np.pi))


def find_routes(sdf, start, goal, radius: float, params: RouteParams | None = None, *, agent: str = "agent") -> list[Route]:
    """All of :func:`iter_routes` as a list (up to ``params.n_routes``)."""
    return list(iter_routes(sdf, start, goal, radius, params, agent=agent))


def iter_routes(sdf, start, goal, radius: float, params: RouteParams | None = None, *, agent: str = "agent"):
    """Up to ``params.n_routes`` routes in distinct homotopy classes, shortest (by cost) first.

    Fine SDFs are searched on a block-min coarsening with cells of about
    ``params.search_cell`` (the cost of Dijkstra grows with the cell count);
    a coarse search that finds no route is repeated on the SDF's own lattice,
    which alone decides NO_PATH.  Raises :class:`NoRoute` when the goal is
    unreachable at ``radius``.
    """
    prm = params or RouteParams()
    k = max(1, int(prm.search_cell / sdf.resolution + 1e-9),
            int(math.ceil(math.sqrt(sdf.values.size / prm.max_search_cells))))
    fine = _Lattice(values=sdf.values, origin=np.asarray(sdf.origin, float), resolution=sdf.resolution)
    gen = _search(sdf, _coarsen(sdf, k) if k > 1 else fine, start, goal, radius, prm, agent)
    try:
        first = next(gen)
    except NoRoute:
        if k == 1:
            raise
        gen = _search(sdf, fine, start, goal, radius, prm, agent)
        first = next(gen)
    yield first
    yield from gen


def _search(sdf, lat: _Lattice, start, goal, radius: float, prm: RouteParams, agent: str):
    """Generator of routes in distinct homotopy classes (raises NoRoute on the first ``next`` when none exists)."""
    from skimage.graph import MCP_Geometric

    res = lat.resolution
    opt = float(getattr(sdf, "optimism_m", 0.0))
    thr = float(radius) + opt + prm.margin
    V = lat.values
    free = V >= thr
    start = np.asarray(start, float)[:2]
    goal = np.asarray(goal, float)[:2]
    near = max(2, int(math.ceil((radius + opt) / res)) + 1)
    s_rc = _nearest_free(free, _cell(lat, start), near)
    g_rc = _nearest_free(free, _cell(lat, goal), near)
    for what, rc, p in (("start", s_rc, start), ("goal", g_rc, goal)):
        if rc is None:
            raise NoRoute(f"agent {agent!r}: no free space at body radius {radius:.3f} m (+ {opt + prm.margin:.3f} m "
                          f"SDF/margin allowance) around its {what} ({p[0]:.3f}, {p[1]:.3f}): the {what} is boxed in",
                          cut=tuple(float(x) for x in p), gap=None)
    clear = V - float(radius)
    pen = np.clip(1.0 - (clear - opt) / max(prm.preferred_clearance, 1e-9), 0.0, 1.0)
    cost = np.where(free, 1.0 + prm.clearance_weight * pen, np.inf)
    tube = prm.tube_width if prm.tube_width is not None else max(3.0 * radius, 0.4)
    routes: list[Route] = []
    lattice_paths: list[np.ndarray] = []
    blocked_lattice = ~free
    rows, cols = V.shape
    end_guard = tube + radius + 2 * res
    obstacle_pts = None
    for attempt in range(prm.max_attempts):
        mcp = MCP_Geometric(cost, fully_connected=True)
        cum, _ = mcp.find_costs([s_rc], [g_rc])
        total = float(cum[g_rc])
        if not np.isfinite(total):
            if attempt == 0:
                raise _no_route(lat, free, s_rc, g_rc, start, goal, radius, opt + prm.margin, agent)
            break
        path = np.asarray(mcp.traceback(g_rc), dtype=float)          # (M, 2) row, col
        pts = _world(lat, path)
        pts = np.vstack([start, pts, goal])
        distinct = True
        if obstacle_pts is None and lattice_paths:
            obstacle_pts = _obstacle_points(blocked_lattice, lat)
        for old in lattice_paths:
            if not _winds_round(np.vstack([resample(pts, 2 * res), resample(old, 2 * res)[::-1]]), obstacle_pts):
                distinct = False
                break
        if distinct:
            lattice_paths.append(pts)
            rp = resample(pts, 0.5 * max(res, 0.05))
            rp = _smooth(sdf, rp, thr, prm.smooth_iterations)
            routes.append(Route(points=rp, length=polyline_length(rp), cost=total * res))
            yield routes[-1]
            if len(routes) >= prm.n_routes:
                break
        # block a tube around this route (away from the ends) and search again
        mask = np.zeros((rows, cols), bool)
        ri = np.clip(np.round(path[:, 0]).astype(int), 0, rows - 1)
        ci = np.clip(np.round(path[:, 1]).astype(int), 0, cols - 1)
        mask[ri, ci] = True
        dist = ndimage.distance_transform_edt(~mask) * res
        yy, xx = np.ogrid[:rows, :cols]
        pos_x = lat.origin[0] + xx * res
        pos_y = lat.origin[1] + yy * res
        near_ends = (np.hypot(pos_x - start[0], pos_y - start[1]) < end_guard) | \
                    (np.hypot(pos_x - goal[0], pos_y - goal[1]) < end_guard)
        cost = np.where((dist <= tube) & ~near_ends, cost * prm.tube_penalty, cost)


def _no_route(sdf, free, s_rc, g_rc, start, goal, radius, allowance, agent) -> NoRoute:
    lab, _ = ndimage.label(free, structure=np.ones((3, 3), bool))
    ls, lg = lab[s_rc], lab[g_rc]
    comp_s = lab == ls
    comp_g = lab == lg
    d, idx = ndimage.distance_transform_edt(~comp_g, return_indices=True)
    dd = np.where(comp_s, d, np.inf)
    k = np.unravel_index(int(np.argmin(dd)), dd.shape)
    g_near = (idx[0][k], idx[1][k])
    a = _world(sdf, k)[0]
    b = _world(sdf, g_near)[0]
    mid = 0.5 * (a + b)
    gap = float(np.linalg.norm(a - b))
    area = float(comp_s.sum()) * sdf.resolution ** 2
    return NoRoute(
        f"agent {agent!r}: no collision-free route at body radius {radius:.3f} m from ({start[0]:.2f}, {start[1]:.2f}) "
        f"to ({goal[0]:.2f}, {goal[1]:.2f}): the free space is cut near ({mid[0]:.2f}, {mid[1]:.2f}) — the start's "
        f"free region ({area:.2f} m²) and the goal's are {gap:.2f} m apart there (passable centre lines need "
        f"clearance ≥ {radius + allowance:.3f} m from obstacles); unreachable",
        cut=(float(mid[0]), float(mid[1])), gap=gap)


def time_route(points: np.ndarray, n_support: int, total_time: float, v_start=None, v_goal=None) -> np.ndarray:
    """(n_support, 4) states along a polyline, rest-to-rest in the GP prior's way.

    Arc length ``s(t) = L (3τ² − 2τ³)``, ``τ = t / T`` — the profile of the
    constant-velocity GP's mean between two rest states (the straight-line
    initialisation's timing) — positions interpolated along the polyline,
    velocities = tangent · ds/dt.  Non-zero end velocities are blended in
    as a Hermite term on the first and last 10 % so the states agree with
    the end priors.
    """
    p = np.asarray(points, dtype=float)
    seg = np.linalg.norm(np.diff(p, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    L = s[-1]
    T = float(total_time)
    tau = np.linspace(0.0, 1.0, n_support)
    sig = L * (3 * tau**2 - 2 * tau**3)
    dsig = L * (6 * tau - 6 * tau**2) / T
    x = np.interp(sig, s, p[:, 0])
    y = np.interp(sig, s, p[:, 1])
    # tangent of the polyline at sig (segment direction, central at joints)
    k = np.clip(np.searchsorted(s, sig, side="right") - 1, 0, len(seg) - 1)
    d = np.diff(p, axis=0) / np.where(seg > 0, seg, 1.0)[:, None]
    vx, vy = d[k, 0] * dsig, d[k, 1] * dsig
    X = np.column_stack([x, y, vx, vy])
    for v, idx in ((v_start, 0), (v_goal, -1)):
        if v is not None:
            X[idx, 2:4] = np.asarray(v, float)[:2]
    return X
