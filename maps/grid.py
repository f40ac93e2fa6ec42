"""Occupancy grid and world <-> cell conversion.

Convention (shared with :mod:`maps.sdf`, GPMP2's): array rows index y,
columns index x, and ``origin`` is the world position of the *centre* of
cell (0, 0).  Cell (r, c) therefore has its centre at
``origin + (c * resolution, r * resolution)``.  (ROS map_server's origin is
the lower-left *corner* of the lower-left pixel; :mod:`maps.mapserver` converts.)

Cell values follow nav_msgs/OccupancyGrid: 0 free, 100 occupied, -1 unknown,
1..99 a probability in percent (``mode: scale`` maps).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .errors import MapValueError
from .validate import positive

FREE = 0
OCCUPIED = 100
UNKNOWN = -1


def _check_res_origin(resolution, origin):
    res = positive("resolution", resolution, accept="float-raw", unit=" of metres per cell")
    o = np.asarray(origin, dtype=float).reshape(-1)
    if o.shape != (2,) or not np.all(np.isfinite(o)):
        raise MapValueError(f"origin must be two finite numbers (x, y), got {origin!r}")
    o.setflags(write=False)
    return res, o


@dataclass(frozen=True, kw_only=True)
class OccupancyGrid:
    """A 2-D occupancy grid (rows = y, columns = x)."""

    data: np.ndarray
    """(rows, cols) int16 cells: 0 free, 100 occupied, -1 unknown, 1..99 percent."""
    resolution: float
    """[m/cell] edge length of one square cell."""
    origin: np.ndarray
    """[m] world position of the centre of cell (0, 0)."""
    yaw: float = 0.0
    """[rad] map_server's origin yaw; kept for round trips, ignored geometrically (as nav2 does)."""
    occupied_thresh: int = 65
    """[%] cells with value >= this count as obstacles in :meth:`occupied`."""

    def __post_init__(self):
        d = np.asarray(self.data)
        if d.ndim != 2 or d.shape[0] < 2 or d.shape[1] < 2:
            raise MapValueError(f"occupancy data must be a 2-D array of at least 2x2 cells, got shape {d.shape}")
        d = d.astype(np.int16, copy=True)
        if np.any((d < -1) | (d > 100)):
            raise MapValueError("occupancy values must be -1 (unknown) or 0..100")
        d.setflags(write=False)
        res, o = _check_res_origin(self.resolution, self.origin)
        object.__setattr__(self, "data", d)
        object.__setattr__(self, "resolution", res)
        object.__setattr__(self, "origin", o)
        object.__setattr__(self, "yaw", float(self.yaw))

    @property
    def shape(self) -> tuple[int, int]:
        return self.data.shape

    @property
    def extent(self) -> tuple[float, float, float, float]:
        """(xmin, ymin, xmax, ymax) of the cell *edges* covered by the grid."""
        h = 0.5 * self.resolution
        rows, cols = self.shape
        return (self.origin[0] - h, self.origin[1] - h,
                self.origin[0] + (cols - 1) * self.resolution + h,
                self.origin[1] + (rows - 1) * self.resolution + h)

    def occupied(self, unknown_is_occupied: bool = True) -> np.ndarray:
        """Boolean obstacle mask; unknown cells count as obstacles unless told otherwise."""
        occ = self.data >= self.occupied_thresh
        if unknown_is_occupied:
            occ = occ | (self.data == UNKNOWN)
        return occ

    def world_to_cell(self, points) -> np.ndarray:
        """(N, 2) world points -> (N, 2) integer (row, col) of the containing cell (may lie outside)."""
        p = np.asarray(points, dtype=float).reshape(-1, 2)
        rc = np.floor((p[:, ::-1] - self.origin[::-1]) / self.resolution + 0.5)
        return rc.astype(np.int64)

    def cell_to_world(self, rc) -> np.ndarray:
        """(N, 2) (row, col) -> (N, 2) world (x, y) of the cell centres."""
        rc = np.asarray(rc, dtype=float).reshape(-1, 2)
        return self.origin + rc[:, ::-1] * self.resolution

    def in_bounds(self, rc) -> np.ndarray:
        rc = np.asarray(rc).reshape(-1, 2)
        return (rc[:, 0] >= 0) & (rc[:, 0] < self.shape[0]) & (rc[:, 1] >= 0) & (rc[:, 1] < self.shape[1])

    def cell_centers(self) -> np.ndarray:
        """(rows*cols, 2) world coordinates of every cell centre, row-major."""
        rows, cols = self.shape
        xs = self.origin[0] + np.arange(cols) * self.resolution
        ys = self.origin[1] + np.arange(rows) * self.resolution
        X, Y = np.meshgrid(xs, ys)
        return np.column_stack([X.ravel(), Y.ravel()])
