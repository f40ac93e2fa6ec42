"""Planar geometry: angle wrapping and obstacle primitives with exact signed distances.

Every primitive reduces to circles or polygons:

* :class:`Circle` (centre, radius),
* :class:`Polygon` (simple polygon, any orientation, convex or not),
* :class:`Rectangle` (centre, size, angle) -> polygon with four vertices,
* :class:`Wall` (segment with thickness) -> the oriented rectangle of length
  ``|end - start|`` and width ``thickness`` around the segment (flat ends,
  which is how walls are drawn in the thesis' arenas).

Signed distance convention (as the SDF): positive outside, negative inside,
in metres.  All functions are vectorised over ``(N, 2)`` point arrays.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .errors import MapValueError

__all__ = [
    "wrap_angle",
    "Circle",
    "Polygon",
    "Rectangle",
    "Wall",
    "Primitive",
    "as_points",
    "segment_distance",
    "polygon_signed_distance",
]


def wrap_angle(a):
    """Wrap angles to (-pi, pi]. Works on scalars and arrays."""
    a = np.asarray(a, dtype=float)
    w = np.mod(a + np.pi, 2.0 * np.pi) - np.pi
    w = np.where(w == -np.pi, np.pi, w)
    return float(w) if w.ndim == 0 else w


def as_points(points) -> np.ndarray:
    """Return ``points`` as a float ``(N, 2)`` array (a single point becomes N = 1)."""
    p = np.asarray(points, dtype=float)
    if p.ndim == 1:
        p = p.reshape(1, -1)
    if p.ndim != 2 or p.shape[1] != 2:
        raise MapValueError(f"points must have shape (N, 2), got {np.shape(points)}")
    return p


def _finite_vec(name: str, v, n: int) -> np.ndarray:
    a = np.asarray(v, dtype=float).reshape(-1)
    if a.shape != (n,) or not np.all(np.isfinite(a)):
        raise MapValueError(f"{name} must be {n} finite numbers, got {v!r}")
    a.setflags(write=False)
    return a


def segment_distance(points: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Unsigned distance from points (N, 2) to segments a[k]->b[k] (E, 2): returns (N, E)."""
    d = b - a  # (E, 2)
    L2 = np.einsum("ij,ij->i", d, d)
    L2 = np.where(L2 > 0, L2, 1.0)
    rel = points[:, None, :] - a[None, :, :]  # (N, E, 2)
    t = np.clip(np.einsum("nej,ej->ne", rel, d) / L2, 0.0, 1.0)
    diff = rel - t[..., None] * d[None]
    return np.sqrt(np.einsum("nej,nej->ne", diff, diff))


def _points_in_polygon(points: np.ndarray, verts: np.ndarray) -> np.ndarray:
    """Even-odd rule point-in-polygon test, vectorised: (N,) bool."""
    x, y = points[:, 0:1], points[:, 1:2]
    x0, y0 = verts[:, 0][None], verts[:, 1][None]
    x1, y1 = np.roll(verts[:, 0], -1)[None], np.roll(verts[:, 1], -1)[None]
    crosses = (y0 > y) != (y1 > y)
    with np.errstate(divide="ignore", invalid="ignore"):
        xint = x0 + (y - y0) * (x1 - x0) / (y1 - y0)
    hit = crosses & (x < xint)
    return (np.count_nonzero(hit, axis=1) % 2) == 1


def polygon_signed_distance(points: np.ndarray, verts: np.ndarray) -> np.ndarray:
    """Exact signed distance from points to a simple polygon (negative inside)."""
    d = segment_distance(points, verts, np.roll(verts, -1, axis=0)).min(axis=1)
    inside = _points_in_polygon(points, verts)
    return np.where(inside, -d, d)


@dataclass(frozen=True, kw_only=True)
class Circle:
    """A disc obstacle."""

    center: np.ndarray
    """[m] centre (x, y)."""
    radius: float
    """[m] radius, > 0."""
    kind: str = field(default="circle", init=False)

    def __post_init__(self):
        object.__setattr__(self, "center", _finite_vec("circle center", self.center, 2))
        r = float(self.radius)
        if not np.isfinite(r) or r <= 0:
            raise MapValueError(f"circle radius must be a positive finite number, got {self.radius!r}")
        object.__setattr__(self, "radius", r)

    def signed_distance(self, points) -> np.ndarray:
        p = as_points(points)
        return np.hypot(p[:, 0] - self.center[0], p[:, 1] - self.center[1]) - self.radius

    def bbox(self) -> tuple[float, float, float, float]:
        c, r = self.center, self.radius
        return (c[0] - r, c[1] - r, c[0] + r, c[1] + r)

    def to_dict(self) -> dict:
        return {"type": "circle", "center": self.center.tolist(), "radius": self.radius}


@dataclass(frozen=True, kw_only=True)
class Polygon:
    """A simple polygon obstacle (vertices in order, either orientation, not closed)."""

    vertices: np.ndarray
    """[m] (K, 2) vertices, K >= 3."""
    kind: str = field(default="polygon", init=False)

    def __post_init__(self):
        v = np.asarray(self.vertices, dtype=float)
        if v.ndim != 2 or v.shape[1] != 2 or v.shape[0] < 3 or not np.all(np.isfinite(v)):
            raise MapValueError(f"polygon vertices must be >= 3 finite (x, y) pairs, got shape {v.shape}")
        area2 = np.sum(v[:, 0] * np.roll(v[:, 1], -1) - np.roll(v[:, 0], -1) * v[:, 1])
        if abs(area2) < 1e-12:
            raise MapValueError("polygon has zero area (collinear or repeated vertices)")
        v = v.copy()
        v.setflags(write=False)
        object.__setattr__(self, "vertices", v)

    @property
    def edges(self) -> tuple[np.ndarray, np.ndarray]:
        """Edge start points and end points, both (K, 2)."""
        return self.vertices, np.roll(self.vertices, -1, axis=0)

    def signed_distance(self, points) -> np.ndarray:
        return polygon_signed_distance(as_points(points), self.vertices)

    def bbox(self) -> tuple[float, float, float, float]:
        lo, hi = self.vertices.min(axis=0), self.vertices.max(axis=0)
        return (lo[0], lo[1], hi[0], hi[1])

    def to_dict(self) -> dict:
        return {"type": "polygon", "vertices": self.vertices.tolist()}


def _box_vertices(center, size, angle) -> np.ndarray:
    hw, hh = 0.5 * size[0], 0.5 * size[1]
    local = np.array([[-hw, -hh], [hw, -hh], [hw, hh], [-hw, hh]])
    c, s = np.cos(angle), np.sin(angle)
    R = np.array([[c, -s], [s, c]])
    return local @ R.T + np.asarray(center)


@dataclass(frozen=True, kw_only=True)
class Rectangle(Polygon):
    """An oriented rectangle: centre, size (width along the rotated x, height), angle."""

    center: np.ndarray
    """[m] centre (x, y)."""
    size: np.ndarray
    """[m] (width, height), both > 0."""
    angle: float = 0.0
    """[rad] rotation counter-clockwise about the centre."""
    vertices: np.ndarray = None  # derived
    kind: str = field(default="rectangle", init=False)

    def __post_init__(self):
        c = _finite_vec("rectangle center", self.center, 2)
        s = _finite_vec("rectangle size", self.size, 2)
        if np.any(s <= 0):
            raise MapValueError(f"rectangle size must be positive, got {s.tolist()}")
        a = float(self.angle)
        if not np.isfinite(a):
            raise MapValueError(f"rectangle angle must be finite, got {self.angle!r}")
        object.__setattr__(self, "center", c)
        object.__setattr__(self, "size", s)
        object.__setattr__(self, "angle", a)
        object.__setattr__(self, "vertices", _box_vertices(c, s, a))
        super().__post_init__()

    def to_dict(self) -> dict:
        return {"type": "rectangle", "center": self.center.tolist(), "size": self.size.tolist(), "angle": self.angle}


@dataclass(frozen=True, kw_only=True)
class Wall(Polygon):
    """A wall segment with thickness: the oriented rectangle around start->end."""

    start: np.ndarray
    """[m] one end of the centre line."""
    end: np.ndarray
    """[m] the other end of the centre line."""
    thickness: float = 0.1
    """[m] wall thickness, > 0."""
    vertices: np.ndarray = None  # derived
    kind: str = field(default="wall", init=False)

    def __post_init__(self):
        a = _finite_vec("wall start", self.start, 2)
        b = _finite_vec("wall end", self.end, 2)
        t = float(self.thickness)
        if not np.isfinite(t) or t <= 0:
            raise MapValueError(f"wall thickness must be positive, got {self.thickness!r}")
        L = float(np.hypot(*(b - a)))
        if L <= 0:
            raise MapValueError("wall start and end coincide")
        object.__setattr__(self, "start", a)
        object.__setattr__(self, "end", b)
        object.__setattr__(self, "thickness", t)
        ang = float(np.arctan2(b[1] - a[1], b[0] - a[0]))
        object.__setattr__(self, "vertices", _box_vertices(0.5 * (a + b), (L, t), ang))
        super().__post_init__()

    def to_dict(self) -> dict:
        return {"type": "wall", "start": self.start.tolist(), "end": self.end.tolist(), "thickness": self.thickness}


Primitive = Circle | Polygon
