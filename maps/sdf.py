"""Signed distance field on a regular grid (GPMP2's convention).

* array rows = y, columns = x; ``origin`` = world position of cell (0, 0)
  (its centre); ``values[r, c]`` is the signed distance at
  ``origin + (c, r) * resolution``;
* positive in free space, negative inside obstacles, in metres;
* :meth:`SignedDistanceField.from_occupancy` builds it as the Euclidean
  distance transform of free space minus that of occupied space, times the
  resolution (distances between cell centres).

Interpolation is bilinear in value; :meth:`gradient` is the exact gradient of
that same bilinear interpolant (so a factor's Jacobian is consistent with
its error, which is what finite-difference checks need).

**Outside the grid** (documented behaviour, never an index error or a wrap):
a query point ``p`` is projected to the nearest point ``q`` of the grid's
rectangle (cell centres' hull) and the field is extended as
``sdf(p) = sdf(q) - |p - q|``: the distance falls by one metre per metre
outside the map, so everything off the map looks like an approaching
obstacle and an optimiser is pushed back inside.  The gradient there is
``∇sdf(q) - (p - q)/|p - q|`` (one-sided but consistent with the value).
Use :meth:`contains` to test whether points lie on the grid.
"""
from __future__ import annotations

import numpy as np
from scipy import ndimage

from .errors import MapValueError
from .geometry import as_points

__all__ = ["SignedDistanceField"]


class SignedDistanceField:
    """Signed distance field with bilinear value and gradient, vectorised over (N, 2) points."""

    __slots__ = ("values", "resolution", "origin", "_rows", "_cols", "_lo", "_hi", "_v")

    def __init__(self, values, resolution: float, origin):
        v = np.array(values, dtype=float)
        if v.ndim != 2 or v.shape[0] < 2 or v.shape[1] < 2:
            raise MapValueError(f"SDF values must be a 2-D array of at least 2x2 cells, got shape {v.shape}")
        if not np.all(np.isfinite(v)):
            raise MapValueError("SDF values must be finite (found NaN or inf)")
        res = float(resolution)
        if not np.isfinite(res) or res <= 0:
            raise MapValueError(f"SDF resolution must be a positive number of metres per cell, got {resolution!r}")
        o = np.asarray(origin, dtype=float).reshape(-1)
        if o.shape != (2,) or not np.all(np.isfinite(o)):
            raise MapValueError(f"SDF origin must be two finite numbers (x, y), got {origin!r}")
        v.setflags(write=False)
        o.setflags(write=False)
        self.values = v
        self.resolution = res
        self.origin = o
        self._rows, self._cols = v.shape
        self._lo = o.copy()
        self._hi = o + np.array([self._cols - 1, self._rows - 1], dtype=float) * res
        self._v = v.ravel()  # flat view for fast gathers

    # ------------------------------------------------------------------ build
    @classmethod
    def from_occupancy(cls, occupied, resolution: float, origin) -> "SignedDistanceField":
        """Build from a boolean occupancy array (True = obstacle; rows = y).

        ``EDT(free) - EDT(occupied)`` in cells, times ``resolution``.  A grid
        with no obstacle gets every value equal to the grid's diagonal length
        (a finite "far away"); a fully occupied grid gets minus that.
        """
        occ = np.asarray(occupied)
        if occ.ndim != 2:
            raise MapValueError(f"occupancy must be a 2-D array, got shape {occ.shape}")
        if occ.dtype != bool:
            if not np.all(np.isin(occ, (0, 1))):
                raise MapValueError("occupancy must be boolean (or 0/1)")
            occ = occ.astype(bool)
        res = float(resolution)
        if not np.isfinite(res) or res <= 0:
            raise MapValueError(f"SDF resolution must be a positive number of metres per cell, got {resolution!r}")
        far = float(np.hypot(*occ.shape))
        if not occ.any():
            return cls(np.full(occ.shape, far * res), res, origin)
        if occ.all():
            return cls(np.full(occ.shape, -far * res), res, origin)
        free = ~occ
        d_out = ndimage.distance_transform_edt(free)  # free cells: distance to nearest obstacle cell
        d_in = ndimage.distance_transform_edt(occ)  # obstacle cells: distance to nearest free cell
        return cls((d_out - d_in) * res, res, origin)

    # ------------------------------------------------------------------ query
    @property
    def shape(self) -> tuple[int, int]:
        return self.values.shape

    @property
    def extent(self) -> tuple[float, float, float, float]:
        """(xmin, ymin, xmax, ymax) of the cell centres' hull (where interpolation is defined)."""
        return (self._lo[0], self._lo[1], self._hi[0], self._hi[1])

    def contains(self, points) -> np.ndarray:
        """(N,) True where a point lies on the grid (inside the hull of cell centres)."""
        p = as_points(points)
        return np.all((p >= self._lo) & (p <= self._hi), axis=1)

    def _locate(self, p: np.ndarray):
        q = np.clip(p, self._lo, self._hi)
        u = (q - self._lo) / self.resolution  # (N, 2): col, row in cell units
        i0 = np.minimum(np.floor(u).astype(np.int64), np.array([self._cols - 2, self._rows - 2]))
        f = u - i0
        base = i0[:, 1] * self._cols + i0[:, 0]
        v = self._v
        v00, v10 = v[base], v[base + 1]
        v01, v11 = v[base + self._cols], v[base + self._cols + 1]
        return q, f, v00, v10, v01, v11

    def distance(self, points) -> np.ndarray:
        """(N,) signed distance [m] at world points (N, 2), bilinear; extended outside (see module doc)."""
        p = as_points(points)
        q, f, v00, v10, v01, v11 = self._locate(p)
        fx, fy = f[:, 0], f[:, 1]
        val = (1 - fy) * (v00 + fx * (v10 - v00)) + fy * (v01 + fx * (v11 - v01))
        out = p - q
        if out.any():
            val = val - np.hypot(out[:, 0], out[:, 1])
        return val

    def gradient(self, points) -> np.ndarray:
        """(N, 2) gradient [m/m] of :meth:`distance`, exact for the bilinear interpolant."""
        return self.distance_and_gradient(points)[1]

    def distance_and_gradient(self, points) -> tuple[np.ndarray, np.ndarray]:
        """Both at once (one lookup): ((N,), (N, 2))."""
        p = as_points(points)
        q, f, v00, v10, v01, v11 = self._locate(p)
        fx, fy = f[:, 0], f[:, 1]
        a = v10 - v00
        b = v11 - v01
        val = (1 - fy) * (v00 + fx * a) + fy * (v01 + fx * b)
        g = np.empty_like(p)
        g[:, 0] = ((1 - fy) * a + fy * b) / self.resolution
        g[:, 1] = ((v01 - v00) + fx * (b - a)) / self.resolution
        out = p - q
        if out.any():
            n = np.hypot(out[:, 0], out[:, 1])
            val = val - n
            g[out != 0] = 0.0  # q does not move along a clipped axis
            m = n > 0
            g[m] -= out[m] / n[m, None]
        return val, g

    def __repr__(self) -> str:
        return f"SignedDistanceField(shape={self.shape}, resolution={self.resolution}, origin={self.origin.tolist()})"
