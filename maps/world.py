"""The world: map bounds plus obstacle primitives and/or an occupancy grid.

A :class:`World` answers three questions for the rest of tvf:

* signed distance to its obstacles (:meth:`World.distance`): exact for the
  primitives, and for a grid the conservative field of its cells (below);
* rasterisation to an occupancy grid at a chosen resolution
  (:meth:`World.rasterise`: a cell is occupied when its centre is inside an
  obstacle or within ``inflate`` metres of one);
* a signed distance field (:meth:`World.sdf`).

The bounds are the map's extent (not walls: arena walls are primitives).

SDF of a world with an occupancy grid (``method="cells"``, the default)
-----------------------------------------------------------------------
The grid's occupied cells — and its unknown ones, as
:meth:`OccupancyGrid.occupied` counts them — are closed squares; the plane
outside the grid is free (as for ray casting).  The field is built on the
grid's **own lattice** (samples at the map cells' centres, the map's
resolution) by :meth:`SignedDistanceField.from_cells`, **whatever resolution
is asked for**: resampling a distance field onto another lattice can only add
interpolation optimism, while the native lattice keeps the proven bound —
the field never reads more than ``resolution/4`` above the true signed
distance to the squares (``sdf.optimism_m``), and every occupied cell's
centre reads ``< 0``.  (The earlier construction rasterised the world at the
requested resolution on a lattice anchored at the bounds' corner, i.e. on the
map cells' corners: an isolated occupied cell had all four corners free and
vanished from the field.)  Check ``sdf.resolution``; it is the map's.

The lattice covers the grid plus a one-cell free ring (so the grid's edge is
interpolated, not extrapolated) and the bounds; :meth:`World.sdf` crops it
to the smallest sample rectangle that contains the bounds (so every
in-bounds point is on the field: ``sdf.contains``).  Primitives present in a
grid world are combined by ``min`` with their exact distance at the same
samples; a primitive's exact samples can interpolate ``resolution/√2`` high
(a thin obstacle between samples), so such a field reports that bound.

Memory and time, 4000 × 4000 cells (measured on a shared 2-core machine):
6–9 s and a peak of about 0.5 GB of arrays including the 122 MB result
(the previous construction: 18 s and 2.2 GB); see :mod:`maps.sdf` for the
banding that bounds it.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from .errors import MapValueError
from .geometry import Circle, Polygon, as_points
from .grid import FREE, OCCUPIED, OccupancyGrid
from .sdf import SAMPLED_OPTIMISM_CELLS, SignedDistanceField

__all__ = ["World", "has_obstacles"]

_CHUNK = 1 << 15  # points per vectorised block at most
BLOCK_BYTES = 32 << 20
"""[bytes] temporaries of one vectorised distance block (World.primitive_distance): 32 MiB."""
_MAX_FIELD_CELLS = 100_000_000  # a grid world's SDF lattice (grid ∪ bounds at the map's resolution): 800 MB of values


def has_obstacles(world) -> bool:
    """The world has obstacles: primitives or an occupancy grid (the one test, issue 12).

    Accepts None (no world: False) and any object with ``primitives`` and/or ``grid`` attributes.
    """
    return world is not None and (len(getattr(world, "primitives", ())) > 0 or getattr(world, "grid", None) is not None)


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
    def has_obstacles(self) -> bool:
        """Any obstacle: a primitive, or an occupancy grid (even one with no occupied cell)."""
        return has_obstacles(self)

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

    def primitive_distance(self, points, *, check=None) -> np.ndarray:
        """(N,) exact signed distance to the nearest primitive (+inf when there are none).

        ``check``: optional callable run before every vectorised block; it may raise to abort the
        computation (a service's deadline or cancel flag, see :meth:`sdf`).
        """
        p = as_points(points)
        out = np.full(len(p), np.inf)
        chunk = self._points_per_block()
        cen, rad = self._circles
        polys = self.polygons
        for s in range(0, len(p), chunk):
            if check is not None:
                check()
            blk = p[s:s + chunk]
            d = out[s:s + chunk]
            if len(rad):
                dc = np.hypot(blk[:, 0:1] - cen[None, :, 0], blk[:, 1:2] - cen[None, :, 1])
                dc -= rad[None]
                np.minimum(d, dc.min(axis=1), out=d)
                del dc
            for poly in polys:
                np.minimum(d, poly.signed_distance(blk), out=d)
        return out

    @property
    def primitive_cost(self) -> int:
        """[-] distance terms per sample point: circles plus polygon edges (the work of one exact sample)."""
        return int(len(self._circles[1]) + sum(len(poly.vertices) for poly in self.polygons))

    def _points_per_block(self) -> int:
        """Points per vectorised block so that one block's temporaries stay within :data:`BLOCK_BYTES`.

        A block of n points allocates about n·M·3 doubles for M circles and
        n·E·6 doubles for a polygon of E edges (segment distances and the
        point-in-polygon test), whatever the number of primitives or vertices
        a world (or a hostile request) brings.
        """
        m = len(self._circles[1])
        e = max((len(poly.vertices) for poly in self.polygons), default=0)
        per_point = 8 * max(4 * m, 6 * e, 1)
        return int(min(_CHUNK, max(1, BLOCK_BYTES // per_point)))

    def distance(self, points, grid_sdf: SignedDistanceField | None = None) -> np.ndarray:
        """(N,) signed distance to the nearest obstacle: exact for primitives; for the grid, its cells' field.

        The grid part is :meth:`SignedDistanceField.from_cells` on the grid's
        lattice (cached): at most ``grid.resolution/4`` above the true
        distance to the occupied squares, at most ``resolution/√2`` below it.
        ``grid_sdf`` overrides that field.
        """
        d = self.primitive_distance(points)
        if self.grid is not None:
            g = grid_sdf if grid_sdf is not None else self._grid_sdf()
            d = np.minimum(d, g.distance(points))
        return d

    def prepare(self, check=None) -> None:
        """Build (and cache) the grid's cells field now, with ``check`` run between its bands (see :meth:`sdf`),
        so that later distance queries (collision checks, :meth:`sdf`) reuse it; nothing to do without a grid."""
        if self.grid is not None:
            self._grid_sdf(check)

    def _grid_lattice(self) -> tuple[int, int, int, int, int, int, int, int]:
        """Grid-lattice indices (c0, r0, c1, r1) of the field's domain, then (bc0, br0, bc1, br1) of the bounds' cover.

        Index (c, r) is the point ``grid.origin + (c, r) * grid.resolution``;
        the cover is the smallest index rectangle whose points' hull contains
        the bounds; the domain adds the grid and a one-cell ring around it.
        """
        g = self.grid
        res = g.resolution
        rows, cols = g.shape
        x0, y0, x1, y1 = self.bounds
        ox, oy = g.origin
        bc0 = int(np.floor((x0 - ox) / res))  # no tolerance: a sample a hair inside the bounds would leave
        br0 = int(np.floor((y0 - oy) / res))  # the edge off the field; an extra row costs nothing
        bc1 = max(int(np.ceil((x1 - ox) / res)), bc0 + 1)
        br1 = max(int(np.ceil((y1 - oy) / res)), br0 + 1)
        return (min(-1, bc0), min(-1, br0), max(cols, bc1), max(rows, br1), bc0, br0, bc1, br1)

    def _grid_sdf(self, check=None) -> SignedDistanceField:
        """The grid's cells' field on its own lattice over the grid (+ a free ring) and the bounds (cached)."""
        cache = self.__dict__.get("_grid_sdf_cache")
        if cache is None:
            g = self.grid
            c0, r0, c1, r1 = self._grid_lattice()[:4]
            shape = (r1 - r0 + 1, c1 - c0 + 1)
            if shape[0] * shape[1] > _MAX_FIELD_CELLS:
                raise MapValueError(f"the grid world's SDF would need {shape[0]} x {shape[1]} cells at the map's "
                                    f"{g.resolution} m (grid {g.shape}, bounds {self.bounds}); crop the bounds to the "
                                    f"map or coarsen the map")
            occ = np.zeros(shape, bool)
            occ[-r0:-r0 + g.shape[0], -c0:-c0 + g.shape[1]] = g.occupied()
            origin = g.origin + np.array([c0, r0], dtype=float) * g.resolution
            cache = SignedDistanceField.from_cells(occ, g.resolution, origin, check=check)
            object.__setattr__(self, "_grid_sdf_cache", cache)
        return cache

    def _cells_sdf(self, check=None) -> SignedDistanceField:
        """World.sdf for a grid world: the grid field cropped to the bounds' cover, min the primitives (cached)."""
        cache = self.__dict__.get("_cells_sdf_cache")
        if cache is not None:
            return cache
        f = self._grid_sdf(check)
        c0, r0, c1, r1, bc0, br0, bc1, br1 = self._grid_lattice()
        res = f.resolution
        full = (bc0, br0, bc1, br1) == (c0, r0, c1, r1)
        if full and not self.primitives:
            cache = f
        else:
            v = np.array(f.values[br0 - r0:br1 - r0 + 1, bc0 - c0:bc1 - c0 + 1])
            origin = self.grid.origin + np.array([bc0, br0], dtype=float) * res
            opt = f.optimism_m
            if self.primitives:
                for a, d in self._row_blocks(origin, res, v.shape, check):
                    np.minimum(v[a:a + len(d)], d, out=v[a:a + len(d)])
                opt = max(opt, SAMPLED_OPTIMISM_CELLS * res)
            cache = SignedDistanceField._owned(v, res, origin, opt)
        object.__setattr__(self, "_cells_sdf_cache", cache)
        return cache

    def _row_blocks(self, origin, res: float, shape: tuple[int, int], check=None):
        """Yield ``(first_row, (k, cols) exact primitive distances)`` of a lattice in row blocks of at most
        :data:`_CHUNK` points, so the sample points never exist all at once (``check`` runs per block)."""
        rows, cols = shape
        xs = origin[0] + np.arange(cols) * res
        step = max(1, _CHUNK // cols)
        for a in range(0, rows, step):
            ys = origin[1] + np.arange(a, min(rows, a + step)) * res
            X, Y = np.meshgrid(xs, ys)
            pts = np.column_stack([X.ravel(), Y.ravel()])
            del X, Y
            yield a, self.primitive_distance(pts, check=check).reshape(len(ys), cols)

    def sdf_cells(self, resolution: float, method: str = "auto") -> int:
        """[cells] samples of :meth:`sdf` (``method`` auto/cells/exact) without building anything: the bounds'
        lattice at ``resolution`` (primitives only), or the grid's own lattice over grid, ring and bounds.
        Float arithmetic, so absurd inputs give a huge number instead of an overflow."""
        if method == "auto":
            method = "cells" if self.grid is not None else "exact"
        if method == "cells" and self.grid is not None:
            g = self.grid
            res = float(g.resolution)
            x0, y0, x1, y1 = self.bounds
            ex0, ey0, ex1, ey1 = g.extent
            w = (max(x1, ex1) - min(x0, ex0)) / res + 4.0
            h = (max(y1, ey1) - min(y0, ey0)) / res + 4.0
            return int(min(w * h, 1e30))
        res = float(resolution)
        if not (res > 0 and math.isfinite(res)):
            return 10 ** 30
        x0, y0, x1, y1 = self.bounds
        w = math.floor(min((x1 - x0) / res, 1e15) + 1e-9) + 1
        h = math.floor(min((y1 - y0) / res, 1e15) + 1e-9) + 1
        return int(w * h)

    # ------------------------------------------------------------ rasterise
    def grid_geometry(self, resolution: float) -> tuple[np.ndarray, tuple[int, int]]:
        """Origin (cell (0,0) centre) and (rows, cols) of a grid covering the bounds at ``resolution``."""
        res = float(resolution)
        if not np.isfinite(res) or res <= 0:
            raise MapValueError(f"resolution must be a positive number of metres per cell, got {resolution!r}")
        x0, y0, x1, y1 = self.bounds
        fc, fr = (x1 - x0) / res, (y1 - y0) / res
        if not (fc * fr < 1e15):  # also catches inf: a resolution far too fine for the bounds
            raise MapValueError(f"resolution {res!r} m is too fine for bounds {self.bounds}: "
                                f"{fc:.3g} x {fr:.3g} cells")
        cols = int(np.floor(fc + 1e-9)) + 1
        rows = int(np.floor(fr + 1e-9)) + 1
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

    def sdf(self, resolution: float, method: str = "auto", *, check=None) -> SignedDistanceField:
        """Signed distance field over the bounds (``sdf.optimism_m`` says how far it can read high).

        ``check``: optional callable run between the construction's blocks (row blocks of exact samples,
        distance-transform bands); it may raise to abort the build (a service passes its deadline and cancel
        flag; nothing is cached then).  Peak memory besides the result: one block's temporaries
        (:data:`BLOCK_BYTES`) for the exact field, the banded distance transform for a grid (:mod:`maps.sdf`).

        ``method``:

        * ``"cells"`` (grid worlds): the grid's occupied and unknown cells as
          squares, on the **map's own lattice and resolution** —
          ``resolution`` is checked but not used (see the module docstring);
          ``optimism_m = map resolution / 4`` (``/√2`` with primitives too);
        * ``"exact"`` (primitives-only worlds): the analytic distance at the
          cells of a ``resolution`` lattice anchored at the bounds' corner;
          ``optimism_m = resolution/√2``;
        * ``"edt"``: GPMP2's construction — rasterise at ``resolution`` and
          EDT between cell centres; thin obstacles can vanish, so
          ``optimism_m = inf`` (kept for comparison);
        * ``"auto"``: ``"cells"`` with a grid, ``"exact"`` without.

        A world without obstacles gets ``optimism_m = 0``.
        """
        if method not in ("auto", "cells", "exact", "edt"):
            raise MapValueError(f"unknown SDF method {method!r}; expected auto, cells, exact or edt")
        res = float(resolution)
        if not np.isfinite(res) or res <= 0:
            raise MapValueError(f"resolution must be a positive number of metres per cell, got {resolution!r}")
        if method == "auto":
            method = "cells" if self.grid is not None else "exact"
        if method == "cells":
            if self.grid is None:
                raise MapValueError("the 'cells' SDF needs an occupancy grid; this world has none (use 'exact')")
            return self._cells_sdf(check)
        origin, (rows, cols) = self.grid_geometry(resolution)
        if method == "exact":
            if self.grid is not None:
                raise MapValueError("exact SDF needs a primitives-only world; this world has an occupancy grid "
                                    "(use 'cells')")
            if not self.primitives:  # no obstacles at all
                return SignedDistanceField._owned(np.full((rows, cols), float(np.hypot(rows, cols)) * res),
                                                  res, origin, 0.0)
            d = np.empty((rows, cols))
            for a, blk in self._row_blocks(origin, res, (rows, cols), check):
                d[a:a + len(blk)] = blk
            if not np.all(np.isfinite(d)):  # no obstacles at all
                return SignedDistanceField(np.full((rows, cols), float(np.hypot(rows, cols)) * resolution),
                                           resolution, origin, optimism_m=0.0)
            return SignedDistanceField._owned(d, res, origin, SAMPLED_OPTIMISM_CELLS * res)
        occ = self.rasterise(resolution).occupied()
        f = SignedDistanceField.from_occupancy(occ, resolution, origin)
        empty = not self.primitives and (self.grid is None or not self.grid.occupied().any())
        return SignedDistanceField._owned(f.values, res, origin, 0.0 if empty else float("inf"))
