"""The world: map bounds plus obstacle primitives and/or an occupancy grid.

A :class:`World` answers three questions for the rest of tvf:

* exact signed distance to its primitives (:meth:`World.distance`), and via
  the grid where it has one;
* rasterisation to an occupancy grid at a chosen resolution
  (:meth:`World.rasterise`: a cell is occupied when its centre is inside an
  obstacle or within ``inflate`` metres of one);
* a signed distance field (:meth:`World.sdf`), computed exactly from the
  primitives at the cell centres when the world has no grid, else from the
  grid by the EDT (GPMP2's construction).

The bounds are the map's extent (not walls: arena walls are primitives).
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .errors import MapValueError
from .geometry import Circle, Polygon, as_points
from .grid import FREE, OCCUPIED, OccupancyGrid
from .sdf import SignedDistanceField

__all__ = ["World"]

_CHUNK = 1 << 15  # points per vectorised block (bounds memory to ~ chunk x edges)


@dataclass(frozen=True, kw_only=True)
class World:
    """Bounds + primitives (+ optional occupancy grid)."""

    bounds: tuple[float, float, float, float]
    """[m] (xmin, ymin, xmax, ymax) of the map."""
    primitives: tuple = ()
    """Obstacle primitives (:class:`Circle` / :class:`Polygon` and subclasses)."""
    grid: OccupancyGrid | None = None
    """Optional occupancy grid (e.g. from a map_server file); its obstacles add to the primitives'."""
    _circles: tuple = field(default=None, init=False, repr=False, compare=False)

    def __post_init__(self):
        b = np.asarray(self.bounds, dtype=float).reshape(-1)
        if b.shape != (4,) or not np.all(np.isfinite(b)) or b[2] <= b[0] or b[3] <= b[1]:
            raise MapValueError(f"bounds must be finite (xmin, ymin, xmax, ymax) with xmax > xmin and ymax > ymin, got {self.bounds!r}")
        object.__setattr__(self, "bounds", tuple(float(x) for x in b))
        prims = tuple(self.primitives)
        for p in prims:
            if not isinstance(p, (Circle, Polygon)):
                raise MapValueError(f"unknown primitive {p!r}")
        object.__setattr__(self, "primitives", prims)
        circ = [p for p in prims if isinstance(p, Circle)]
        cen = np.array([c.center for c in circ]).reshape(-1, 2)
        rad = np.array([c.radius for c in circ], dtype=float)
        object.__setattr__(self, "_circles", (cen, rad))

    # ----------------------------------------------------------- primitives
    @property
    def circles(self) -> tuple[np.ndarray, np.ndarray]:
        """All circle primitives as ((M, 2) centres, (M,) radii)."""
        return self._circles

    @property
    def polygons(self) -> list[Polygon]:
        return [p for p in self.primitives if isinstance(p, Polygon)]

    def in_bounds(self, points) -> np.ndarray:
        p = as_points(points)
        x0, y0, x1, y1 = self.bounds
        return (p[:, 0] >= x0) & (p[:, 0] <= x1) & (p[:, 1] >= y0) & (p[:, 1] <= y1)

    def primitive_distance(self, points) -> np.ndarray:
        """(N,) exact signed distance to the nearest primitive (+inf when there are none)."""
        p = as_points(points)
        out = np.full(len(p), np.inf)
        for s in range(0, len(p), _CHUNK):
            blk = p[s:s + _CHUNK]
            d = np.full(len(blk), np.inf)
            cen, rad = self._circles
            if len(rad):
                dc = np.sqrt(((blk[:, None, :] - cen[None]) ** 2).sum(-1)) - rad[None]
                d = np.minimum(d, dc.min(axis=1))
            for poly in self.polygons:
                d = np.minimum(d, poly.signed_distance(blk))
            out[s:s + _CHUNK] = d
        return out

    def distance(self, points, grid_sdf: SignedDistanceField | None = None) -> np.ndarray:
        """(N,) signed distance to the nearest obstacle: exact for primitives, from the grid's SDF if any."""
        d = self.primitive_distance(points)
        if self.grid is not None:
            g = grid_sdf if grid_sdf is not None else self._grid_sdf()
            d = np.minimum(d, g.distance(points))
        return d

    def _grid_sdf(self) -> SignedDistanceField:
        cache = self.__dict__.get("_grid_sdf_cache")
        if cache is None:
            cache = SignedDistanceField.from_occupancy(self.grid.occupied(), self.grid.resolution, self.grid.origin)
            object.__setattr__(self, "_grid_sdf_cache", cache)
        return cache

    # ------------------------------------------------------------ rasterise
    def grid_geometry(self, resolution: float) -> tuple[np.ndarray, tuple[int, int]]:
        """Origin (cell (0,0) centre) and (rows, cols) of a grid covering the bounds at ``resolution``."""
        res = float(resolution)
        if not np.isfinite(res) or res <= 0:
            raise MapValueError(f"resolution must be a positive number of metres per cell, got {resolution!r}")
        x0, y0, x1, y1 = self.bounds
        cols = int(np.floor((x1 - x0) / res + 1e-9)) + 1
        rows = int(np.floor((y1 - y0) / res + 1e-9)) + 1
        if rows < 2 or cols < 2:
            raise MapValueError(f"resolution {res} m is too coarse for bounds {self.bounds}")
        return np.array([x0, y0]), (rows, cols)

    def rasterise(self, resolution: float, inflate: float = 0.0) -> OccupancyGrid:
        """Occupancy grid over the bounds: a cell is occupied if its centre is within ``inflate`` of an obstacle."""
        origin, (rows, cols) = self.grid_geometry(resolution)
        tmp = OccupancyGrid(data=np.zeros((rows, cols), np.int16), resolution=resolution, origin=origin)
        centres = tmp.cell_centers()
        occ = (self.distance(centres) <= inflate).reshape(rows, cols)
        return OccupancyGrid(data=np.where(occ, OCCUPIED, FREE), resolution=resolution, origin=origin)

    def sdf(self, resolution: float, method: str = "auto") -> SignedDistanceField:
        """Signed distance field over the bounds.

        ``method``: ``"exact"`` evaluates the analytic distance at each cell
        centre (primitives only); ``"edt"`` rasterises and uses the EDT;
        ``"auto"`` picks exact without a grid and EDT with one.
        """
        if method not in ("auto", "exact", "edt"):
            raise MapValueError(f"unknown SDF method {method!r}; expected auto, exact or edt")
        origin, (rows, cols) = self.grid_geometry(resolution)
        if method == "auto":
            method = "edt" if self.grid is not None else "exact"
        if method == "exact":
            if self.grid is not None:
                raise MapValueError("exact SDF needs a primitives-only world; this world has an occupancy grid")
            tmp = OccupancyGrid(data=np.zeros((rows, cols), np.int16), resolution=resolution, origin=origin)
            d = self.primitive_distance(tmp.cell_centers()).reshape(rows, cols)
            if not np.all(np.isfinite(d)):  # no obstacles at all
                d = np.full((rows, cols), float(np.hypot(rows, cols)) * resolution)
            return SignedDistanceField(d, resolution, origin)
        occ = self.rasterise(resolution).occupied()
        return SignedDistanceField.from_occupancy(occ, resolution, origin)
