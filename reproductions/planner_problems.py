"""Seeded planning problems for `tvf bench planner`, the exact geometry they are judged on, and route facts.

Problems (:func:`generate`)
---------------------------
* **Primitive worlds**, 10 m × 10 m with boundary walls (0.1 m thick, inside the map), built from
  :mod:`maps.geometry` walls, rectangles and circles, in four kinds:

  - ``clutter``: 10–18 random discs and rotated boxes, three of them near the straight line between
    the formation's start and goal;
  - ``wall_gap``: one wall across the map with one gap (0.55–1.0 m), in three of four problems ≥ 2.5 m
    away from where the straight line crosses the wall, plus up to three small discs or boxes;
  - ``corridor``: 2–4 walls across the map with a gap (0.6–1.0 m) at alternating ends — a serpentine
    corridor from the bottom lane to the top lane;
  - ``maze``: a 3 × 3 or 4 × 4 cell maze (randomised depth-first search, then one or two extra openings),
    start and goal in cells far apart.

  Every problem is drawn in a canonical orientation and then turned by a random multiple of 90° and
  possibly mirrored.  2–4 leader agents (turtlebot3 burger: radius 0.105 m, v_max 0.22 m/s) hold a
  ``line`` (abreast), ``triangle`` or ``square`` formation of side 0.5 m at start and goal, facing the
  goal; formation edges are the consecutive leader pairs (closed for triangle and square) with
  ``δ_ab = offset_a − offset_b``.  Starts and goals have an exact clearance ≥ radius + 0.1 m.

* **No-route problems** (a known share, by construction): ``wall_gap`` with the wall closed or a gap of
  0.08–0.16 m (< 2 × radius), ``corridor`` with one wall closed, ``clutter`` and ``maze`` with the goals
  enclosed in a closed box (``ring``; in a maze the goal cell is walled in).

* **Real maps**: the bundled ROS map_server maps ``tb3_world`` and ``depot`` (``maps/data/maps``,
  see ATTRIBUTION.md there; unknown cells are obstacles), 2 agents in a line, start and goal in free
  space with every agent's straight segment start → goal blocked by an occupied cell (out of line of
  sight, ray-checked on the grid).

"Has a route" is decided by this module, never by a planner
-----------------------------------------------------------
:class:`Lattice` holds the EXACT signed clearance (distance to the nearest obstacle, negative inside)
at the nodes of a fine square lattice (step h = 2.5 cm on primitive worlds, half a cell on grids).  The
clearance is 1-Lipschitz, so for a body of radius r:

* **route** (sufficient): start and goal nodes are 4-connected through nodes with clearance ≥ r + h/2 —
  every point of the segments between 4-neighbours lies within h/2 of a node, so the polyline keeps
  clearance ≥ r;
* **no route** (sufficient): start and goal nodes are *not* 8-connected through nodes with clearance
  ≥ r − h/√2 — any path with clearance ≥ r passes through the Voronoi squares of nodes that all have
  at least r − h/√2 and that touch each other (edge or corner);
* anything else is ambiguous and the generator draws again.  A problem has a route when every agent
  has one (agents are judged on their own; the formation and the other agents are soft / separate
  requirements of the planner).

:class:`PrimitiveGeometry` and :class:`GridGeometry` give the exact clearance the independent check
uses: :meth:`maps.world.World.primitive_distance` (analytic) for primitives, and the exact distance to
the occupied/unknown cell *squares* (cKDTree over the obstacle cells next to free space, exact
point-to-square distances) for grids; off the map counts as obstacle.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from scipy import ndimage
from scipy.spatial import cKDTree

from maps.geometry import Circle, Polygon, Rectangle, Wall, as_points, polygon_signed_distance
from maps.world import World

__all__ = ["MAP_SIZE", "RADIUS", "V_MAX", "SPACING", "START_MARGIN", "PRIMITIVE_KINDS", "KINDS", "SHAPES",
           "REAL_MAPS", "SIZES", "Lattice", "PrimitiveGeometry", "GridGeometry", "Problem", "route_exists",
           "formation_offsets", "make_problem", "make_real_problem", "generate", "real_map", "line_of_sight"]

MAP_SIZE = 10.0
"""[m] side of the primitive worlds."""
RADIUS = 0.105
"""[m] body radius (turtlebot3 burger)."""
V_MAX = 0.22
"""[m/s] speed limit (turtlebot3 burger)."""
SPACING = 0.5
"""[m] formation side / neighbour spacing."""
WALL_T = 0.1
"""[m] wall thickness."""
START_MARGIN = 0.1
"""[m] starts and goals have exact clearance ≥ RADIUS + this."""
LATTICE_STEP = 0.025
"""[m] lattice step on primitive worlds (the planner's 5 cm SDF nodes are every other node)."""
PRIMITIVE_KINDS = ("clutter", "wall_gap", "corridor", "maze")
KINDS = PRIMITIVE_KINDS + ("real",)
SHAPES = ((2, "line"), (3, "line"), (3, "triangle"), (4, "line"), (4, "square"))
"""(number of leaders, formation shape) cycled through the primitive problems."""
REAL_MAPS = {"tb3_world": (2.0, 5.5), "depot": (5.0, 12.0)}
"""Bundled map_server map -> (min, max) [m] distance between the start and goal formation centres."""
BLOCKERS = {"clutter": ("ring",), "wall_gap": ("closed", "narrow"), "corridor": ("closed",), "maze": ("ring",)}
"""How each kind is made route-less (cycled)."""
SIZES = {
    "full": {"per_kind": 50, "no_route_per_kind": 5, "real_per_map": 12},
    "quick": {"per_kind": 3, "no_route_per_kind": {"wall_gap": 1, "maze": 1}, "real_per_map": 1},
}
"""Suite sizes: primitive problems per kind (of which no-route), real-map problems per map.
full: 4 × 50 + 2 × 12 = 224 problems, 20 (≈ 9 %) without a route; quick: 14, 2 without."""
_MAX_TRIES = 200


# --------------------------------------------------------------------------- exact geometry
def _rect_distance(p: np.ndarray, center, half, angle: float) -> np.ndarray:
    """Exact signed distance from points (N, 2) to an oriented rectangle (negative inside)."""
    c, s = math.cos(angle), math.sin(angle)
    dx, dy = p[:, 0] - center[0], p[:, 1] - center[1]
    qx = np.abs(c * dx + s * dy) - half[0]
    qy = np.abs(-s * dx + c * dy) - half[1]
    outside = np.hypot(np.maximum(qx, 0.0), np.maximum(qy, 0.0))
    return outside + np.minimum(np.maximum(qx, qy), 0.0)


def fast_primitive_distance(world: World, points) -> np.ndarray:
    """(N,) exact signed distance to the world's primitives (+inf without any): the same numbers as
    :meth:`World.primitive_distance`, closed forms for walls and rectangles (for whole lattices)."""
    p = as_points(points)
    d = np.full(len(p), np.inf)
    cen, rad = world.circles
    for c, r in zip(cen, rad):
        d = np.minimum(d, np.hypot(p[:, 0] - c[0], p[:, 1] - c[1]) - r)
    for poly in world.polygons:
        if isinstance(poly, Wall):
            a, b = poly.start, poly.end
            L = float(np.hypot(*(b - a)))
            dd = _rect_distance(p, 0.5 * (a + b), (0.5 * L, 0.5 * poly.thickness), math.atan2(b[1] - a[1], b[0] - a[0]))
        elif isinstance(poly, Rectangle):
            dd = _rect_distance(p, poly.center, 0.5 * poly.size, poly.angle)
        else:
            dd = polygon_signed_distance(p, poly.vertices)
        d = np.minimum(d, dd)
    return d


def _bounds_distance(p: np.ndarray, bounds) -> np.ndarray:
    """Distance to the outside of the bounds rectangle (negative outside; off the map is an obstacle)."""
    x0, y0, x1, y1 = bounds
    return np.minimum(np.minimum(p[:, 0] - x0, x1 - p[:, 0]), np.minimum(p[:, 1] - y0, y1 - p[:, 1]))


@dataclass(frozen=True)
class Lattice:
    """Exact signed clearance at the nodes ``origin + (col, row)·step`` (rows = y)."""

    origin: np.ndarray
    step: float
    values: np.ndarray

    def nodes(self, points) -> tuple[np.ndarray, np.ndarray]:
        """(rows, cols) of the nodes nearest to the points (clipped to the lattice)."""
        p = as_points(points)
        u = np.rint((p - self.origin) / self.step).astype(np.int64)
        cols = np.clip(u[:, 0], 0, self.values.shape[1] - 1)
        rows = np.clip(u[:, 1], 0, self.values.shape[0] - 1)
        return rows, cols

    def node_positions(self, rows, cols) -> np.ndarray:
        return self.origin + np.column_stack([np.asarray(cols), np.asarray(rows)]) * self.step

    def lower_bound(self, points) -> np.ndarray:
        """(N,) a lower bound of the exact clearance: nearest node's value minus the distance to it."""
        p = as_points(points)
        r, c = self.nodes(p)
        return self.values[r, c] - np.hypot(*(p - self.node_positions(r, c)).T)

    def labels(self, threshold: float, connectivity: int) -> np.ndarray:
        struct = ndimage.generate_binary_structure(2, 1 if connectivity == 4 else 2)
        lab, _ = ndimage.label(self.values >= threshold, structure=struct)
        return lab


def route_exists(lattice: Lattice, starts, goals, radius: float) -> bool | None:
    """True: every start reaches its goal (4-connected at r + h/2); False: some agent provably cannot
    (not 8-connected at r − h/√2); None: undecided at this lattice step (module doc)."""
    h = lattice.step
    cons = lattice.labels(radius + 0.5 * h + 1e-12, 4)
    lib = lattice.labels(radius - h / math.sqrt(2.0) - 1e-12, 8)
    rs, cs = lattice.nodes(starts)
    rg, cg = lattice.nodes(goals)
    a, b = cons[rs, cs], cons[rg, cg]
    if np.all((a > 0) & (a == b)):
        return True
    a, b = lib[rs, cs], lib[rg, cg]
    if np.any((a == 0) | (b == 0) | (a != b)):
        return False
    return None


class _LatticeGeometry:
    """The exact-clearance lattice (step ``self.step`` over ``self.bounds``) both geometries build on demand."""

    @property
    def lattice(self) -> Lattice:
        if self._lattice is None:
            x0, y0, x1, y1 = self.bounds
            nx = int(round((x1 - x0) / self.step)) + 1
            ny = int(round((y1 - y0) / self.step)) + 1
            X, Y = np.meshgrid(x0 + np.arange(nx) * self.step, y0 + np.arange(ny) * self.step)
            v = self._lattice_values(np.column_stack([X.ravel(), Y.ravel()]))
            self._lattice = Lattice(np.array([x0, y0]), self.step, v.reshape(ny, nx))
        return self._lattice


class PrimitiveGeometry(_LatticeGeometry):
    """Exact geometry of a primitives-only world: clearance = min(primitive distance, distance to the bounds)."""

    kind = "primitives"

    def __init__(self, world: World, step: float = LATTICE_STEP):
        self.world = world
        self.bounds = world.bounds
        self.step = float(step)
        self._lattice = None

    def clearance(self, points) -> np.ndarray:
        """(N,) exact signed clearance [m] (World.primitive_distance, off the map negative)."""
        p = as_points(points)
        return np.minimum(self.world.primitive_distance(p), _bounds_distance(p, self.bounds))

    def _lattice_values(self, p: np.ndarray) -> np.ndarray:
        return np.minimum(fast_primitive_distance(self.world, p), _bounds_distance(p, self.bounds))


class GridGeometry(_LatticeGeometry):
    """Exact geometry of an occupancy grid: obstacles are the occupied and unknown cell squares, off the
    grid is obstacle.  Clearance of a point in a free cell = exact distance to the nearest obstacle square
    (only squares bordering free space can be nearest); points in obstacle cells get a negative value."""

    kind = "grid"

    def __init__(self, grid, step: float | None = None):
        self.grid = grid
        self.res = float(grid.resolution)
        self.half = 0.5 * self.res
        self.occ = grid.occupied(unknown_is_occupied=True)
        self.bounds = tuple(float(v) for v in grid.extent)
        self.step = float(step) if step is not None else self.half
        border = self.occ & ndimage.binary_dilation(~self.occ, structure=np.ones((3, 3), bool))
        rc = np.argwhere(border)
        self._centres = grid.cell_to_world(rc) if len(rc) else np.zeros((0, 2))
        self._tree = cKDTree(self._centres) if len(rc) else None
        self._lattice = None

    def _square_distance(self, p: np.ndarray, idx: np.ndarray) -> np.ndarray:
        c = self._centres[idx]  # (..., 2)
        q = np.abs(p[..., None, :] - c) - self.half if idx.ndim == 2 else np.abs(p - c) - self.half
        q = np.maximum(q, 0.0)
        return np.hypot(q[..., 0], q[..., 1])

    def _free_distance(self, p: np.ndarray) -> np.ndarray:
        """Exact distance from points in free cells to the union of obstacle squares."""
        if self._tree is None or len(p) == 0:
            return np.full(len(p), np.inf)
        n = len(self._centres)
        k = min(12, n)
        slack = self.half * (math.sqrt(2.0) - 1.0) + 1e-9
        out = np.empty(len(p))
        for s in range(0, len(p), 1 << 16):
            blk = p[s:s + (1 << 16)]
            dist, idx = self._tree.query(blk, k=k)
            if k == 1:
                dist, idx = dist[:, None], idx[:, None]
            d = self._square_distance(blk, idx).min(axis=1)
            # a square can only be nearer than the nearest centre's square if its centre is within
            # dc_min + h(√2 − 1); when the k-th neighbour is closer than that, look at all of them
            unsure = np.nonzero(dist[:, -1] < dist[:, 0] + slack)[0] if k < n else np.zeros(0, int)
            for i in unsure:
                cand = np.array(self._tree.query_ball_point(blk[i], dist[i, 0] + slack), dtype=np.int64)
                d[i] = self._square_distance(blk[i][None], cand[None])[0].min()
            out[s:s + len(blk)] = d
        return out

    def clearance(self, points) -> np.ndarray:
        """(N,) exact signed clearance [m] (see the class doc; negative values only mark the inside)."""
        p = as_points(points)
        rc = self.grid.world_to_cell(p)
        inside = self.grid.in_bounds(rc)
        rows = np.clip(rc[:, 0], 0, self.occ.shape[0] - 1)
        cols = np.clip(rc[:, 1], 0, self.occ.shape[1] - 1)
        blocked = ~inside | self.occ[rows, cols]
        out = np.empty(len(p))
        centre = self.grid.cell_to_world(np.column_stack([rows, cols]))
        # inside an obstacle square: minus the distance to its border (a sign, not the exact depth)
        out[blocked] = -(self.half - np.abs(p[blocked] - centre[blocked]).max(axis=1))
        free = ~blocked
        out[free] = self._free_distance(p[free])
        return np.minimum(out, _bounds_distance(p, self.bounds))

    def _lattice_values(self, p: np.ndarray) -> np.ndarray:
        return self.clearance(p)


# --------------------------------------------------------------------------- problems
@dataclass(frozen=True, kw_only=True)
class Problem:
    """One benchmark problem: world, leaders (start/goal), formation, and whether a route exists."""

    name: str
    kind: str
    """clutter, wall_gap, corridor, maze or real."""
    has_route: bool
    """Known by construction and by :func:`route_exists` (never from a planner's answer)."""
    world: World
    ids: tuple
    starts: np.ndarray
    """[m] (n, 2)."""
    goals: np.ndarray
    """[m] (n, 2)."""
    shape: str
    """line, triangle or square."""
    edges: tuple
    """((a, b, δ (2,)), ...) with δ = offset_a − offset_b."""
    blocker: str | None = None
    """How a no-route problem is blocked (closed, narrow, ring)."""
    map_name: str | None = None
    """Bundled map_server map of a real-map problem."""
    radius: float = RADIUS
    v_max: float = V_MAX
    geometry: object = field(default=None, repr=False, compare=False)

    @property
    def n_agents(self) -> int:
        return len(self.ids)

    @property
    def is_real(self) -> bool:
        return self.map_name is not None


def formation_offsets(shape: str, n: int, spacing: float = SPACING) -> np.ndarray:
    """(n, 2) offsets in the formation frame (x = towards the goal, y = left)."""
    if shape == "line":
        return np.column_stack([np.zeros(n), (np.arange(n) - 0.5 * (n - 1)) * spacing])
    if shape == "triangle" and n == 3:
        a = spacing / math.sqrt(3.0)
        return np.array([[a, 0.0], [-0.5 * a, 0.5 * spacing], [-0.5 * a, -0.5 * spacing]])
    if shape == "square" and n == 4:
        h = 0.5 * spacing
        return np.array([[h, h], [h, -h], [-h, -h], [-h, h]])
    raise ValueError(f"no formation shape {shape!r} for {n} agents (line: any n, triangle: 3, square: 4)")


def _edges(shape: str, ids, offsets) -> tuple:
    n = len(ids)
    pairs = [(i, i + 1) for i in range(n - 1)]
    if shape in ("triangle", "square"):
        pairs.append((n - 1, 0))
    return tuple((ids[i], ids[j], np.asarray(offsets[i] - offsets[j], float)) for i, j in pairs)


def _rot(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s], [s, c]])


def _boundary(size: float = MAP_SIZE) -> list:
    t = WALL_T
    return [Wall(start=(0.0, 0.5 * t), end=(size, 0.5 * t), thickness=t),
            Wall(start=(0.0, size - 0.5 * t), end=(size, size - 0.5 * t), thickness=t),
            Wall(start=(0.5 * t, 0.0), end=(0.5 * t, size), thickness=t),
            Wall(start=(size - 0.5 * t, 0.0), end=(size - 0.5 * t, size), thickness=t)]


def _box_walls(center, half: float) -> list:
    """Four walls closing a square box (corners overlap) of inner half-size ``half`` around ``center``."""
    cx, cy = center
    h, t = half + 0.5 * WALL_T, 0.5 * WALL_T
    return [Wall(start=(cx - h - t, cy - h), end=(cx + h + t, cy - h), thickness=WALL_T),
            Wall(start=(cx - h - t, cy + h), end=(cx + h + t, cy + h), thickness=WALL_T),
            Wall(start=(cx - h, cy - h - t), end=(cx - h, cy + h + t), thickness=WALL_T),
            Wall(start=(cx + h, cy - h - t), end=(cx + h, cy + h + t), thickness=WALL_T)]


class _Sym:
    """A symmetry of the square map: rotation by k·90° about the centre, optionally mirrored in x."""

    def __init__(self, k: int, mirror: bool, size: float = MAP_SIZE):
        self.L = _rot(0.5 * math.pi * k) @ (np.diag([-1.0, 1.0]) if mirror else np.eye(2))
        self.L = np.rint(self.L)  # exact ±1/0 entries
        self.c = np.array([0.5 * size, 0.5 * size])
        self.det = float(np.linalg.det(self.L))

    def point(self, p) -> np.ndarray:
        return (np.asarray(p, float) - self.c) @ self.L.T + self.c

    def vec(self, v) -> np.ndarray:
        return np.asarray(v, float) @ self.L.T

    def angle(self, a: float) -> float:
        d = self.vec([math.cos(a), math.sin(a)])
        return math.atan2(d[1], d[0])

    def prim(self, p):
        if isinstance(p, Wall):
            return Wall(start=self.point(p.start), end=self.point(p.end), thickness=p.thickness)
        if isinstance(p, Rectangle):  # a mirrored rectangle is the rectangle at the mirrored angle
            return Rectangle(center=self.point(p.center), size=p.size, angle=self.angle(p.angle))
        if isinstance(p, Circle):
            return Circle(center=self.point(p.center), radius=p.radius)
        return Polygon(vertices=self.point(p.vertices))


def _place(centre, heading: float, offsets: np.ndarray) -> np.ndarray:
    return np.asarray(centre, float) + offsets @ _rot(heading).T


def _clear_ok(world: World, pts: np.ndarray, need: float) -> bool:
    d = np.minimum(world.primitive_distance(pts), _bounds_distance(pts, world.bounds))
    return bool(np.all(d >= need))


def _random_obstacle(rng, centre, keep_out: list, lo=0.8, hi=MAP_SIZE - 0.8, sizes=((0.2, 0.6), (0.3, 1.4))):
    """A random disc or rotated box whose bounding circle keeps out of the (point, radius) list."""
    for _ in range(50):
        c = rng.uniform(lo, hi, 2) if centre is None else np.asarray(centre, float) + rng.normal(0.0, 0.25, 2)
        if rng.random() < 0.5:
            r = rng.uniform(*sizes[0])
            ob, ext = Circle(center=c, radius=r), r
        else:
            s = rng.uniform(*sizes[1], 2)
            ob, ext = Rectangle(center=c, size=s, angle=rng.uniform(0, math.pi)), 0.5 * float(np.hypot(*s))
        if all(np.hypot(*(c - q)) > ext + rq for q, rq in keep_out):
            return ob
    return None


def _canonical(kind: str, rng, offsets: np.ndarray, blocker: str | None):
    """(primitives, start centre, goal centre, heading or None) before the random symmetry."""
    ext = float(np.max(np.hypot(*offsets.T))) + RADIUS + START_MARGIN  # formation footprint radius
    prims = _boundary()
    if kind == "clutter":
        if blocker == "ring":
            half = ext + 0.25
            gc = np.array([rng.uniform(max(6.8, half + 0.4), MAP_SIZE - half - 0.3), rng.uniform(half + 0.3, MAP_SIZE - half - 0.3)])
        else:
            gc = np.array([rng.uniform(7.6, 8.8), rng.uniform(1.4, 8.6)])
        sc = np.array([rng.uniform(1.2, 2.4), rng.uniform(1.4, 8.6)])
        keep = [(sc, ext + 0.3), (gc, ext + (0.9 if blocker == "ring" else 0.3))]
        obs = []
        for f in (0.35, 0.5, 0.65):  # block the straight line
            o = _random_obstacle(rng, sc + f * (gc - sc), keep)
            if o is not None:
                obs.append(o)
        for _ in range(int(rng.integers(7, 16))):
            o = _random_obstacle(rng, None, keep)
            if o is not None:
                obs.append(o)
        prims += obs
        if blocker == "ring":
            prims += _box_walls(gc, half)
        return prims, sc, gc, None
    if kind == "wall_gap":
        xw = rng.uniform(4.0, 6.0)
        sc = np.array([rng.uniform(1.2, 2.6), rng.uniform(1.5, 8.5)])
        gc = np.array([rng.uniform(7.4, 8.8), rng.uniform(1.5, 8.5)])
        yc = sc[1] + (gc[1] - sc[1]) * (xw - sc[0]) / (gc[0] - sc[0])
        w = rng.uniform(0.55, 1.0) if blocker is None else rng.uniform(0.08, 0.16)
        lo, hi = WALL_T + 0.5 * w + 0.3, MAP_SIZE - WALL_T - 0.5 * w - 0.3
        far = [y for y in np.linspace(lo, hi, 200) if abs(y - yc) >= 2.5]
        yg = float(rng.choice(far)) if far and rng.random() < 0.75 else rng.uniform(lo, hi)
        if blocker == "closed":
            prims.append(Wall(start=(xw, 0.0), end=(xw, MAP_SIZE), thickness=WALL_T))
        else:
            prims += [Wall(start=(xw, 0.0), end=(xw, yg - 0.5 * w), thickness=WALL_T),
                      Wall(start=(xw, yg + 0.5 * w), end=(xw, MAP_SIZE), thickness=WALL_T)]
        keep = [(sc, ext + 0.3), (gc, ext + 0.3), (np.array([xw, yg]), 1.0)]
        for _ in range(int(rng.integers(0, 4))):
            o = _random_obstacle(rng, None, keep, sizes=((0.2, 0.45), (0.3, 0.8)))
            if o is not None and abs(o.bbox()[0] - xw) > 0.6 and abs(o.bbox()[2] - xw) > 0.6:
                prims.append(o)
        return prims, sc, gc, None
    if kind == "corridor":
        k = int(rng.integers(2, 5))
        lane = (MAP_SIZE - 2 * WALL_T) / (k + 1)
        left = bool(rng.random() < 0.5)
        closed = int(rng.integers(0, k)) if blocker == "closed" else -1
        for i in range(k):
            y = WALL_T + lane * (i + 1) + rng.uniform(-0.15, 0.15)
            w = rng.uniform(0.6, 1.0)
            gap_left = left if i % 2 == 0 else not left
            if i == closed:
                prims.append(Wall(start=(0.0, y), end=(MAP_SIZE, y), thickness=WALL_T))
            elif gap_left:
                prims.append(Wall(start=(WALL_T + w, y), end=(MAP_SIZE, y), thickness=WALL_T))
            else:
                prims.append(Wall(start=(0.0, y), end=(MAP_SIZE - WALL_T - w, y), thickness=WALL_T))
        sc = np.array([rng.uniform(2.0, 8.0), WALL_T + 0.5 * lane + rng.uniform(-0.1, 0.1)])
        gc = np.array([rng.uniform(2.0, 8.0), MAP_SIZE - WALL_T - 0.5 * lane + rng.uniform(-0.1, 0.1)])
        return prims, sc, gc, 0.5 * math.pi
    if kind == "maze":
        C = int(rng.choice([3, 4]))
        a = (MAP_SIZE - 2 * WALL_T) / C
        # walls between cells: vertical walls v[i][j] right of cell (i, j) (i = column), horizontal h[i][j] above
        v = np.ones((C - 1, C), bool)
        hz = np.ones((C, C - 1), bool)
        seen = np.zeros((C, C), bool)
        stack = [(int(rng.integers(C)), int(rng.integers(C)))]
        seen[stack[0]] = True
        while stack:
            i, j = stack[-1]
            nb = [(i + di, j + dj) for di, dj in ((1, 0), (-1, 0), (0, 1), (0, -1))
                  if 0 <= i + di < C and 0 <= j + dj < C and not seen[i + di, j + dj]]
            if not nb:
                stack.pop()
                continue
            ni, nj = nb[int(rng.integers(len(nb)))]
            if ni != i:
                v[min(i, ni), j] = False
            else:
                hz[i, min(j, nj)] = False
            seen[ni, nj] = True
            stack.append((ni, nj))
        for _ in range(C - 2):  # a few loops
            if rng.random() < 0.5 and v.any():
                idx = np.argwhere(v)
                v[tuple(idx[int(rng.integers(len(idx)))])] = False
            elif hz.any():
                idx = np.argwhere(hz)
                hz[tuple(idx[int(rng.integers(len(idx)))])] = False
        # start and goal cells far apart in the maze
        def cell_dist(src):
            d = -np.ones((C, C), int)
            d[src] = 0
            q = [src]
            while q:
                i, j = q.pop(0)
                for ni, nj, open_ in ((i + 1, j, i < C - 1 and not v[i, j]), (i - 1, j, i > 0 and not v[i - 1, j]),
                                      (i, j + 1, j < C - 1 and not hz[i, j]), (i, j - 1, j > 0 and not hz[i, j - 1])):
                    if open_ and d[ni, nj] < 0:
                        d[ni, nj] = d[i, j] + 1
                        q.append((ni, nj))
            return d
        s_cell = (int(rng.integers(C)), int(rng.integers(C)))
        d = cell_dist(s_cell)
        far = np.argwhere(d >= max(d.max() - 1, 2))
        g_cell = tuple(far[int(rng.integers(len(far)))])
        if blocker == "ring":  # wall the goal cell in
            gi, gj = g_cell
            if gi < C - 1:
                v[gi, gj] = True
            if gi > 0:
                v[gi - 1, gj] = True
            if gj < C - 1:
                hz[gi, gj] = True
            if gj > 0:
                hz[gi, gj - 1] = True
        t = 0.5 * WALL_T
        for i in range(C - 1):
            for j in range(C):
                if v[i, j]:
                    x = WALL_T + a * (i + 1)
                    prims.append(Wall(start=(x, WALL_T + a * j - t), end=(x, WALL_T + a * (j + 1) + t), thickness=WALL_T))
        for i in range(C):
            for j in range(C - 1):
                if hz[i, j]:
                    y = WALL_T + a * (j + 1)
                    prims.append(Wall(start=(WALL_T + a * i - t, y), end=(WALL_T + a * (i + 1) + t, y), thickness=WALL_T))
        centre = lambda c: np.array([WALL_T + a * (c[0] + 0.5), WALL_T + a * (c[1] + 0.5)])  # noqa: E731
        return prims, centre(s_cell), centre(g_cell), None
    raise ValueError(f"unknown problem kind {kind!r}; kinds: {', '.join(PRIMITIVE_KINDS)}")


def make_problem(kind: str, *, seed: int, index: int = 0, n_agents: int = 2, shape: str = "line",
                 blocker: str | None = None, name: str | None = None) -> Problem:
    """One primitive-world problem, deterministic in (kind, seed, index, n_agents, shape, blocker).

    ``blocker=None`` draws until the problem provably has a route, a blocker (closed, narrow, ring)
    until it provably has none (:func:`route_exists`)."""
    if kind not in PRIMITIVE_KINDS:
        raise ValueError(f"unknown problem kind {kind!r}; kinds: {', '.join(PRIMITIVE_KINDS)}")
    if blocker is not None and blocker not in BLOCKERS[kind]:
        raise ValueError(f"kind {kind!r} has no blocker {blocker!r}; it has {', '.join(BLOCKERS[kind])}")
    off = formation_offsets(shape, n_agents)
    ids = tuple(f"L{i + 1}" for i in range(n_agents))
    rng = np.random.default_rng([int(seed), int(index), PRIMITIVE_KINDS.index(kind), n_agents,
                                 ("line", "triangle", "square").index(shape), 0 if blocker is None else 1 + "cnr".index(blocker[0])])
    for _ in range(_MAX_TRIES):
        prims, sc, gc, heading = _canonical(kind, rng, off, blocker)
        sym = _Sym(int(rng.integers(4)), bool(rng.random() < 0.5))
        prims = tuple(sym.prim(p) for p in prims)
        sc, gc = sym.point(sc), sym.point(gc)
        hd = math.atan2(*(gc - sc)[::-1]) if heading is None else sym.angle(heading)
        world = World(bounds=(0.0, 0.0, MAP_SIZE, MAP_SIZE), primitives=prims)
        starts, goals = _place(sc, hd, off), _place(gc, hd, off)
        if not (_clear_ok(world, starts, RADIUS + START_MARGIN) and _clear_ok(world, goals, RADIUS + START_MARGIN)):
            continue
        geom = PrimitiveGeometry(world)
        route = route_exists(geom.lattice, starts, goals, RADIUS)
        if route is None or route != (blocker is None):
            continue
        world_off = off @ _rot(hd).T
        return Problem(name=name or f"{kind}-{index:03d}", kind=kind, has_route=bool(route), world=world, ids=ids,
                       starts=starts, goals=goals, shape=shape, edges=_edges(shape, ids, world_off), blocker=blocker,
                       geometry=geom)
    raise RuntimeError(f"could not draw a {kind} problem (seed {seed}, index {index}, blocker {blocker}) "
                       f"in {_MAX_TRIES} tries")  # pragma: no cover - generator bug


# --------------------------------------------------------------------------- real maps
_REAL_CACHE: dict = {}


def real_map(name: str):
    """(World, GridGeometry) of a bundled map_server map (cached; the lattice too)."""
    if name not in _REAL_CACHE:
        from maps import mapserver

        # beside the real maps package (importlib.resources.files("maps") can resolve to a namespace
        # package of the same name, e.g. tests/maps under pytest)
        path = Path(mapserver.__file__).resolve().parent / "data" / "maps" / f"{name}.yaml"
        grid = mapserver.read_map(path).grid
        world = World(bounds=grid.extent, grid=grid)
        _REAL_CACHE[name] = (world, GridGeometry(grid))
    return _REAL_CACHE[name]


def line_of_sight(grid, a, b, step: float | None = None) -> bool:
    """True when the segment a–b crosses no occupied/unknown cell (sampled at a tenth of a cell)."""
    step = step or 0.1 * grid.resolution
    a, b = np.asarray(a, float), np.asarray(b, float)
    n = max(int(math.ceil(np.hypot(*(b - a)) / step)), 1)
    p = a + np.linspace(0.0, 1.0, n + 1)[:, None] * (b - a)
    rc = grid.world_to_cell(p)
    if not np.all(grid.in_bounds(rc)):
        return False
    return not bool(np.any(grid.occupied()[rc[:, 0], rc[:, 1]]))


def make_real_problem(map_name: str, *, seed: int, index: int = 0, name: str | None = None) -> Problem:
    """A 2-leader line-formation problem on a bundled map: free start and goal, a route (lattice), and
    every agent's start → goal segment out of line of sight."""
    if map_name not in REAL_MAPS:
        raise ValueError(f"unknown real map {map_name!r}; maps: {', '.join(REAL_MAPS)}")
    world, geom = real_map(map_name)
    lat = geom.lattice
    dmin, dmax = REAL_MAPS[map_name]
    off = formation_offsets("line", 2)
    ids = ("L1", "L2")
    rng = np.random.default_rng([int(seed), int(index), 100 + list(REAL_MAPS).index(map_name)])
    cand = np.argwhere(lat.values >= RADIUS + START_MARGIN + 0.5 * SPACING)
    for _ in range(20 * _MAX_TRIES):
        s, g = cand[int(rng.integers(len(cand)))], cand[int(rng.integers(len(cand)))]
        sc, gc = lat.node_positions(*s[:, None])[0], lat.node_positions(*g[:, None])[0]
        dist = float(np.hypot(*(gc - sc)))
        if not dmin <= dist <= dmax:
            continue
        hd = math.atan2(gc[1] - sc[1], gc[0] - sc[0])
        starts, goals = _place(sc, hd, off), _place(gc, hd, off)
        if np.any(geom.clearance(np.vstack([starts, goals])) < RADIUS + START_MARGIN):
            continue
        if any(line_of_sight(geom.grid, a, b) for a, b in zip(starts, goals)):
            continue
        if route_exists(lat, starts, goals, RADIUS) is not True:
            continue
        return Problem(name=name or f"real-{map_name}-{index:02d}", kind="real", has_route=True, world=world, ids=ids,
                       starts=starts, goals=goals, shape="line", edges=_edges("line", ids, off @ _rot(hd).T),
                       map_name=map_name, geometry=geom)
    raise RuntimeError(f"could not draw a problem on {map_name} (seed {seed}, index {index})")  # pragma: no cover


# --------------------------------------------------------------------------- the suite's problem set
def generate(seed: int = 0, size: str = "full", kinds=None, progress=None) -> list[Problem]:
    """The problem set of one suite size (:data:`SIZES`), deterministic per seed.

    Per primitive kind, ``per_kind`` problems of which ``no_route_per_kind`` (spread evenly, blockers
    cycled) have no route; (leaders, shape) cycle through :data:`SHAPES` from a seeded offset; then
    ``real_per_map`` problems per bundled map.  ``kinds`` restricts the kinds (names of :data:`KINDS`).
    ``progress(fraction)`` is called after each problem."""
    if size not in SIZES:
        raise ValueError(f"unknown suite size {size!r}; sizes: {', '.join(SIZES)}")
    kinds = tuple(KINDS if kinds is None else kinds)
    bad = [k for k in kinds if k not in KINDS]
    if bad:
        raise ValueError(f"unknown problem kind(s) {bad}; kinds: {', '.join(KINDS)}")
    cfg = SIZES[size]
    per = cfg["per_kind"]
    nr = cfg["no_route_per_kind"]
    todo = []
    shift = int(np.random.default_rng([int(seed), 7]).integers(len(SHAPES)))
    gi = 0
    for kind in PRIMITIVE_KINDS:
        n_nr = nr.get(kind, 0) if isinstance(nr, dict) else int(nr)
        no_idx = set(np.linspace(per - 1, 0, n_nr, endpoint=False).round().astype(int).tolist()) if n_nr else set()
        j = 0
        for i in range(per):
            n, shape = SHAPES[(gi + shift) % len(SHAPES)]
            gi += 1
            blocker = None
            if i in no_idx:
                blocker = BLOCKERS[kind][j % len(BLOCKERS[kind])]
                j += 1
            if kind in kinds:
                todo.append(("prim", kind, i, n, shape, blocker))
    if "real" in kinds:
        for m in REAL_MAPS:
            for i in range(cfg["real_per_map"]):
                todo.append(("real", m, i, 2, "line", None))
    out = []
    for k, item in enumerate(todo):
        if item[0] == "prim":
            _, kind, i, n, shape, blocker = item
            out.append(make_problem(kind, seed=seed, index=i, n_agents=n, shape=shape, blocker=blocker))
        else:
            out.append(make_real_problem(item[1], seed=seed, index=item[2]))
        if progress is not None:
            progress((k + 1) / len(todo))
    return out
