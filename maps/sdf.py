r"""Signed distance field on a regular grid (GPMP2's convention), with a stated optimism bound.

* array rows = y, columns = x; ``origin`` = world position of sample (0, 0)
  (for a field built from cells: the centre of cell (0, 0)); ``values[r, c]``
  is the signed distance at ``origin + (c, r) * resolution``;
* positive in free space, negative inside obstacles, in metres;
* :meth:`SignedDistanceField.distance` interpolates bilinearly;
  :meth:`~SignedDistanceField.gradient` is the exact gradient of that same
  interpolant (so a factor's Jacobian is consistent with its error, which is
  what finite-difference checks need);
* :attr:`SignedDistanceField.optimism_m` [m] is an upper bound of how much the
  field can read *above* the true signed distance, anywhere (on and off the
  grid): ``distance(p) <= true_sd(p) + optimism_m``.  A collision check
  ``distance(p) >= r + optimism_m`` therefore proves a true clearance ``>= r``.

Builders
--------
:meth:`SignedDistanceField.from_cells` (what :meth:`maps.World.sdf` uses for
an occupancy grid) treats every occupied cell as the closed *square* it
covers and samples, at the cell centres, the exact signed distance to the
union ``U`` of those squares (the plane outside the array is free), minus a
margin inside obstacles; ``optimism_m = resolution / 4``.  The construction
and its proof are below.

:meth:`SignedDistanceField.from_occupancy` is GPMP2's construction, kept as
it was: ``EDT(free) - EDT(occupied)`` between cell *centres*.  Measured
against the cell squares a free sample reads up to ``h·√2`` (``h`` = half a
cell) too high — its nearest square is nearer than that square's centre —
and interpolation adds ``res/√2`` (below), so its ``optimism_m`` is
``√2 · resolution``.

Constructing :class:`SignedDistanceField` from values directly assumes the
values are exact samples of a true signed distance (any 1-Lipschitz
function): ``optimism_m = resolution/√2`` unless given.

Interpolation optimism of exact samples (``res/√2``)
----------------------------------------------------
Bilinear weights ``w_i ≥ 0`` sum to 1 and reproduce linear functions
(``Σ w_i c_i = x``).  For a 1-Lipschitz ``s`` with exact samples,
``interp(x) - s(x) = Σ w_i (s(c_i) - s(x)) ≤ Σ w_i |c_i - x| ≤
sqrt(Σ w_i |c_i - x|²) = ρ(x) res`` with ``ρ² = fx(1-fx) + fy(1-fy) ≤ 1/2``
(Jensen; ``fx, fy`` = position in the cell).  Tight: a tiny obstacle at the
centre of four samples is invisible to them and reads ``res/√2``.

Exact distance to cell squares at cell centres
----------------------------------------------
Work in cell units (``h = 1/2``).  The nearest point of a closed square
``[a-h, a+h] × [b-h, b+h]`` to a point is the point clamped to the square
coordinate-wise; for a cell centre (integer coordinates) each clamped
coordinate is either the centre's own or ``a ± h``: it lies on the
*half-cell lattice*.  So the distance from a centre to ``U`` is the distance
to the nearest half-lattice point of ``U``, and the nearest such point lies
on the boundary ``∂U`` (the edges between an occupied and a free cell); the
same holds inside for the distance to the free squares.  Hence one Euclidean
distance transform on the 2×-refined lattice, whose sites are the
*interface* points (midpoints of interface edges, and corners whose four
cells are not all alike), gives ``|sd|`` exactly at every centre;
the sign comes from the cell.  (``scipy.ndimage``'s exact feature transform;
the distances are computed only at the centres.)

Memory: the refined lattice has ``(2R+1)(2C+1)`` points (64 M for a
4000 × 4000 map; scipy's transform needs 8 bytes of int32 indices per
point).  Lattices up to ``_WINDOW_PIXELS`` points (≈ 2000 × 2000 cells) go in
one window and are exact everywhere.  Larger ones run in row bands, each
band's window extended by ``_HALO_CELLS`` rows on both sides.  A centre is
exact when its in-window distance is at most the vertical distance ``g`` to
the nearest site row outside the window (no outside site can be nearer);
this holds within ``_HALO_CELLS`` cells of every obstacle and in practice
almost everywhere.  For the others (centres farther than ``g`` from every
window site, so at least ``_HALO_CELLS`` cells from any obstacle) the value
is the lower bound ``max(g, block bound)``, where the block bound is an EDT
between ``_BLOCK × _BLOCK`` blocks of the refined lattice minus the blocks'
diameter: at most ``√2 (_BLOCK - 1) ≈ 4.2`` cells below the exact value,
never above it.  Below-exact samples keep every bound that follows.

The margin, and the proof that the field reads at most ``res/4`` high
---------------------------------------------------------------------
Samples: ``v = sd`` at free centres, ``v = sd - m`` at occupied ones, with
``m = GRID_MARGIN_CELLS = 1/√2 - 1/4 ≈ 0.457`` cells.  Take ``x`` in the
square between four samples (a *dual cell*; its four cells form a 2×2
block ``B = [-h, 1+h]²``, ``x ∈ [0, 1]²``):

(A) all four cells occupied: by the Lipschitz bound ``interp(sd) ≤ sd(x) +
    1/√2`` and the margin subtracts ``m``: optimism ``≤ 1/4``.  (Without the
    margin this is attained, e.g. at the centre of a 2×2 occupied block
    whose diagonal neighbours are free: samples ``-0.707``, true ``-1.414``.)
(B) all four free: ``x`` lies in the free block, ``d_U(x) ≥ β(x)`` =
    distance to ``∂B``.  ``d_U² - |·|²`` is concave (an infimum of affine
    functions), so ``interp(d_U²) ≤ d_U(x)² + ρ²``, and by Jensen
    ``interp(d_U) ≤ sqrt(d_U(x)² + ρ²)``; optimism ``≤ sqrt(β² + ρ²) - β``.
    Where ``β = fy + 1/2`` (the other sides by symmetry) ``β² + ρ² ≤
    2 fy + 1/2``, and ``sqrt(2t + 1/2) ≤ t + 3/4 ⇔ (t - 1/4)² ≥ 0``: at most
    ``1/4``.
(C) mixed: the samples are bounded by the block alone (an occupied sample
    ``≤ -1/2 - m``; a free one ``= 1/2`` next to an occupied cell of the
    block, ``≤ 1/√2`` diagonal to one) and ``sd(x)`` is bounded below by the
    block with everything around it occupied (``sd`` only falls as cells are
    occupied).  Checking ``interp(upper samples) - lower sd`` over ``[0,1]²``
    for the 14 patterns on a 401² grid gives ``≤ 0.2072``, ``< 1/4`` even
    with the Lipschitz slack of the grid (≤ 0.006); ``tests/maps`` repeats
    the check.

So ``interp(v) ≤ sd + res/4`` on the whole sample hull (``optimism_m =
res/4``, half the issue's allowance of half a cell).  Samples that are lower
still (the far-field bound of large maps, a primitive's ``min``) only lower
the interpolant, so the bound survives.  Every occupied centre reads
``≤ -(1/2 + m) res < 0``.  The other way, the field is never more than
``res/√2`` *below* the true distance on the hull (the same three cases:
(A) ``1/4 + m``, (B) Lipschitz, (C) ``≤ 0.665``); the largest deficits are
the margin near obstacle surfaces (measured ≈ 0.65 cell) and the chord of a
convex distance far away (plus the far-field slack above, on large maps).

**Outside the grid** (documented behaviour, never an index error or a wrap):
a query point ``p`` is projected to the nearest point ``q`` of the sample
rectangle (the samples' hull) and the field is extended as
``sdf(p) = sdf(q) - |p - q|``: the distance falls by one metre per metre
outside the map, so everything off the map looks like an approaching
obstacle and an optimiser is pushed back inside.  Since a true signed
distance is 1-Lipschitz, ``true(p) ≥ true(q) - |p - q|``, so the extension
keeps the optimism bound.  The gradient there is ``∇sdf(q) - (p - q)/|p - q|``
(one-sided but consistent with the value).  Use :meth:`contains` to test
whether points lie on the grid.
"""
from __future__ import annotations

import math

import numpy as np
from scipy import ndimage

from .errors import MapValueError
from .geometry import as_points
from .validate import positive

__all__ = ["SignedDistanceField", "squares_signed_distance", "GRID_MARGIN_CELLS", "GRID_OPTIMISM_CELLS",
           "SAMPLED_OPTIMISM_CELLS"]

GRID_MARGIN_CELLS = 1.0 / math.sqrt(2.0) - 0.25
"""[cells] subtracted at occupied cell centres by :meth:`SignedDistanceField.from_cells` (see the proof above)."""
GRID_OPTIMISM_CELLS = 0.25
"""[cells] proven bound of how far a :meth:`~SignedDistanceField.from_cells` field reads above the true distance."""
SAMPLED_OPTIMISM_CELLS = 1.0 / math.sqrt(2.0)
"""[cells] the same bound for exact samples of any 1-Lipschitz signed distance (bilinear interpolation, tight)."""

_WINDOW_PIXELS = 1 << 24  # refined lattice points per distance-transform window (≈ 135 MB of int32 indices)
_HALO_CELLS = 64  # rows of context on each side of a band (more: more centres certified exact, more overlap)
_BLOCK = 4  # refined points per block side of the far-field lower bound (error <= √2 (_BLOCK - 1) half cells)


def _as_bool_grid(occupied, what: str = "occupancy") -> np.ndarray:
    occ = np.asarray(occupied)
    if occ.ndim != 2:
        raise MapValueError(f"{what} must be a 2-D array, got shape {occ.shape}")
    if occ.dtype != bool:
        if not np.all(np.isin(occ, (0, 1))):
            raise MapValueError(f"{what} must be boolean (or 0/1)")
        occ = occ.astype(bool)
    return occ


def _check_resolution(resolution) -> float:
    return positive("SDF resolution", resolution, accept="float-raw", unit=" of metres per cell",
                    wording="{name} must be a {kind}number{unit}, got {value!r}")


def _interface_sites(occ: np.ndarray) -> np.ndarray:
    """(2R+1, 2C+1) bool: half-cell lattice points on the occupied/free interface (outside the array free).

    Cell (r, c) has its centre at refined (2r+1, 2c+1); edges and corners sit at even indices.
    """
    R, C = occ.shape
    pp = np.zeros((R + 2, C + 2), bool)
    pp[1:-1, 1:-1] = occ
    S = np.zeros((2 * R + 1, 2 * C + 1), bool)
    S[1::2, 0::2] = pp[1:-1, :-1] != pp[1:-1, 1:]  # vertical edge midpoints (R, C+1)
    S[0::2, 1::2] = pp[:-1, 1:-1] != pp[1:, 1:-1]  # horizontal edge midpoints (R+1, C)
    a = pp[:-1, :-1]
    S[0::2, 0::2] = (a != pp[:-1, 1:]) | (a != pp[1:, :-1]) | (a != pp[1:, 1:])  # corners (R+1, C+1)
    return S


def _band_layout(R: int, n_cols: int) -> tuple[list[tuple[int, int]], int]:
    """Query bands [(r0, r1), ...] in cell rows and the halo in cells, for a refined lattice n_cols wide."""
    max_rows = max(_WINDOW_PIXELS // n_cols, 16)
    if 2 * R + 1 <= max_rows:
        return [(0, R)], 0
    halo = max(1, min(_HALO_CELLS, max_rows // 8))
    per = max(1, (max_rows - 1 - 4 * halo) // 2)
    n = -(-R // per)
    per = -(-R // n)
    return [(r0, min(R, r0 + per)) for r0 in range(0, R, per)], halo


def _block_lower_bound(S: np.ndarray) -> np.ndarray:
    """Lower bound [half cells] of the distance to the nearest site, per _BLOCK × _BLOCK block of the lattice.

    A block is a site block if it holds a site; the EDT between block
    indices, times ``_BLOCK``, bounds ``|c_B - c_B'|`` from below, and any
    point lies within ``(_BLOCK - 1)/√2`` of its block's centre, so
    ``D(q) >= EDT(B(q)) - √2 (_BLOCK - 1)``.
    """
    k = _BLOCK
    blk = np.logical_or.reduceat(S, np.arange(0, S.shape[0], k), axis=0)
    blk = np.logical_or.reduceat(blk, np.arange(0, S.shape[1], k), axis=1)
    lb = ndimage.distance_transform_edt(~blk) * k - math.sqrt(2.0) * (k - 1)
    return np.maximum(lb, 0.0)


def _centre_distances(S: np.ndarray, check=None) -> np.ndarray:
    """(R, C) distance, in half cells, from every cell centre to the nearest site of ``S`` (at least one).

    Exact when the lattice fits one window, and in bands wherever certified
    (always within ``_HALO_CELLS`` cells of a site); elsewhere a lower bound
    within ``√2 (_BLOCK - 1)`` half cells of the exact value.
    """
    Nr, Nc = S.shape
    R, C = (Nr - 1) // 2, (Nc - 1) // 2
    out = np.empty((R, C))
    bands, halo = _band_layout(R, Nc)
    site_rows = np.flatnonzero(S.any(axis=1))
    qx = np.arange(1, Nc, 2)
    lower = None
    for r0, r1 in bands:
        if check is not None:  # a caller's deadline / cancel flag, between bands
            check()
        wr0, wr1 = max(0, r0 - halo), min(R, r1 + halo)
        w0, w1 = 2 * wr0, 2 * wr1  # refined rows of the window, inclusive
        qy = np.arange(2 * r0 + 1, 2 * r1, 2)  # refined rows of the band's centres
        if not np.any((site_rows >= w0) & (site_rows <= w1)):
            d = np.full((len(qy), C), np.inf)
        else:
            win = S[w0:w1 + 1]
            idx = np.empty((2,) + win.shape, np.int32)
            ndimage.distance_transform_edt(~win, return_distances=False, return_indices=True, indices=idx)
            sl = slice(2 * r0 + 1 - w0, 2 * r1 - w0, 2)
            dy = idx[0, sl, 1::2] - (qy - w0)[:, None].astype(np.int32)  # int32 is exact: squares < 2^31
            dx = idx[1, sl, 1::2] - qx[None, :].astype(np.int32)
            del idx
            dy *= dy
            dx *= dx
            dy += dx
            del dx
            d = np.sqrt(dy, dtype=np.float64)
            del dy
        # Sites outside the window lie at least `gap` away (vertically); where the in-window distance
        # exceeds that, the value is replaced by a lower bound (both bounds hold, neither is optimistic).
        above = site_rows[site_rows > w1]
        below = site_rows[site_rows < w0]
        gap = np.full(len(qy), np.inf)
        if len(above):
            gap = np.minimum(gap, above[0] - qy)
        if len(below):
            gap = np.minimum(gap, qy - below[-1])
        ri, ci = np.nonzero(d > gap[:, None])
        if len(ri):
            if lower is None:
                lower = _block_lower_bound(S)
            lb = lower[qy[ri] // _BLOCK, qx[ci] // _BLOCK]
            d[ri, ci] = np.maximum(gap[ri], lb)
        out[r0:r1] = d
    return out


def squares_signed_distance(occupied, *, check=None) -> np.ndarray:
    """(R, C) exact signed distance [cells] from every cell centre to the occupied cells' closed squares.

    Positive at free centres (distance to the union of occupied squares),
    negative at occupied ones (minus the distance to the free squares); the
    plane outside the array is free.  ``+inf`` everywhere if nothing is
    occupied.  See the module docstring for the construction.
    """
    occ = _as_bool_grid(occupied)
    if not occ.any():
        return np.full(occ.shape, np.inf)
    d = _centre_distances(_interface_sites(occ), check)
    d *= 0.5
    np.negative(d, out=d, where=occ)
    return d


class SignedDistanceField:
    """Signed distance field with bilinear value and gradient, vectorised over (N, 2) points."""

    __slots__ = ("values", "resolution", "origin", "_optimism", "_rows", "_cols", "_lo", "_hi", "_v", "_imax")

    def __init__(self, values, resolution: float, origin, *, optimism_m: float | None = None):
        v = np.array(values, dtype=float)
        if v.ndim != 2 or v.shape[0] < 2 or v.shape[1] < 2:
            raise MapValueError(f"SDF values must be a 2-D array of at least 2x2 cells, got shape {v.shape}")
        if not np.all(np.isfinite(v)):
            raise MapValueError("SDF values must be finite (found NaN or inf)")
        res = _check_resolution(resolution)
        o = np.asarray(origin, dtype=float).reshape(-1)
        if o.shape != (2,) or not np.all(np.isfinite(o)):
            raise MapValueError(f"SDF origin must be two finite numbers (x, y), got {origin!r}")
        self._setup(v, res, o, optimism_m)

    @classmethod
    def _owned(cls, values: np.ndarray, resolution: float, origin, optimism_m: float) -> "SignedDistanceField":
        """Wrap a float64 array this module just built (no copy; it becomes read-only)."""
        if not np.all(np.isfinite(values)):
            raise MapValueError("SDF values must be finite (found NaN or inf)")
        self = cls.__new__(cls)
        self._setup(values, float(resolution), np.array(origin, dtype=float).reshape(2), optimism_m)
        return self

    def _setup(self, v: np.ndarray, res: float, o: np.ndarray, optimism_m) -> None:
        opt = SAMPLED_OPTIMISM_CELLS * res if optimism_m is None else float(optimism_m)
        if math.isnan(opt) or opt < 0:
            raise MapValueError(f"optimism_m must be a non-negative number of metres (inf allowed), got {optimism_m!r}")
        v.setflags(write=False)
        o.setflags(write=False)
        self.values = v
        self.resolution = res
        self.origin = o
        self._optimism = opt
        self._rows, self._cols = v.shape
        self._lo = o.copy()
        self._hi = o + np.array([self._cols - 1, self._rows - 1], dtype=float) * res
        self._v = v.ravel()  # flat view for fast gathers
        self._imax = np.array([self._cols - 2, self._rows - 2], dtype=np.int64)  # last cell's lower corner

    @property
    def optimism_m(self) -> float:
        """[m] upper bound of ``distance(p) - true_signed_distance(p)`` over every point ``p``.

        ``resolution/4`` for :meth:`from_cells` (the cell squares), ``resolution/√2``
        for exact samples of primitives (the default), ``√2·resolution`` for
        :meth:`from_occupancy`, ``0`` for a field of a world without obstacles,
        ``inf`` when nothing is known.  Use it as extra clearance: a point with
        ``distance(p) >= r + optimism_m`` truly has clearance ``>= r``.
        """
        return self._optimism

    # ------------------------------------------------------------------ build
    @classmethod
    def from_cells(cls, occupied, resolution: float, origin, *, check=None) -> "SignedDistanceField":
        """Conservative field of a boolean occupancy array whose True cells are closed squares (rows = y).

        Samples at the cell centres (``origin`` = centre of cell (0, 0)): the
        exact signed distance to the occupied squares (outside the array free),
        minus ``GRID_MARGIN_CELLS · resolution`` at occupied centres.  The
        interpolated field never reads more than ``resolution/4`` above the
        true signed distance (``optimism_m``) nor more than ``resolution/√2``
        below it on the grid.  With nothing occupied every value is the grid's
        diagonal length (a finite "far away") and ``optimism_m = 0``.  ``check``: optional callable run
        between the distance transform's bands; it may raise to abort the build (a deadline, a cancel flag).
        """
        occ = _as_bool_grid(occupied)
        res = _check_resolution(resolution)
        if not occ.any():
            return cls(np.full(occ.shape, float(np.hypot(*occ.shape)) * res), res, origin, optimism_m=0.0)
        o = np.asarray(origin, dtype=float).reshape(-1)
        if o.shape != (2,) or not np.all(np.isfinite(o)):
            raise MapValueError(f"SDF origin must be two finite numbers (x, y), got {origin!r}")
        if occ.shape[0] < 2 or occ.shape[1] < 2:
            raise MapValueError(f"SDF values must be a 2-D array of at least 2x2 cells, got shape {occ.shape}")
        v = squares_signed_distance(occ, check=check)
        np.subtract(v, GRID_MARGIN_CELLS, out=v, where=occ)
        v *= res
        return cls._owned(v, res, o, GRID_OPTIMISM_CELLS * res)

    @classmethod
    def from_occupancy(cls, occupied, resolution: float, origin) -> "SignedDistanceField":
        """GPMP2's field of a boolean occupancy array (True = obstacle; rows = y).

        ``EDT(free) - EDT(occupied)`` in cells (distances between cell
        *centres*), times ``resolution``.  A grid with no obstacle gets every
        value equal to the grid's diagonal length (a finite "far away"); a
        fully occupied grid gets minus that.  Against the cells as squares it
        can read up to ``√2 · resolution`` high (``optimism_m``); prefer
        :meth:`from_cells` for collision checking.
        """
        occ = _as_bool_grid(occupied)
        res = _check_resolution(resolution)
        far = float(np.hypot(*occ.shape))
        if not occ.any():
            return cls(np.full(occ.shape, far * res), res, origin, optimism_m=0.0)
        opt = 2.0 * SAMPLED_OPTIMISM_CELLS * res
        if occ.all():
            return cls(np.full(occ.shape, -far * res), res, origin, optimism_m=opt)
        free = ~occ
        d_out = ndimage.distance_transform_edt(free)  # free cells: distance to nearest obstacle cell
        d_in = ndimage.distance_transform_edt(occ)  # obstacle cells: distance to nearest free cell
        return cls((d_out - d_in) * res, res, origin, optimism_m=opt)

    # ------------------------------------------------------------------ query
    @property
    def shape(self) -> tuple[int, int]:
        return self.values.shape

    @property
    def extent(self) -> tuple[float, float, float, float]:
        """(xmin, ymin, xmax, ymax) of the samples' hull (where interpolation is defined)."""
        return (self._lo[0], self._lo[1], self._hi[0], self._hi[1])

    def window(self, lo, hi, *, min_cells: int = 3) -> "SignedDistanceField | None":
        """The field's samples over the world box ``lo`` .. ``hi`` (x, y; widened to whole cells, clipped to the
        grid) as a field of their own: the same values, resolution and optimism, so it answers like this one inside
        its extent.  None when the box leaves fewer than ``min_cells`` samples along a side."""
        lo, hi = np.asarray(lo, dtype=float).reshape(2), np.asarray(hi, dtype=float).reshape(2)
        res = self.resolution
        c0, r0 = np.maximum(np.floor((lo - self.origin) / res).astype(int), 0)
        c1, r1 = np.minimum(np.ceil((hi - self.origin) / res).astype(int) + 1, (self._cols, self._rows))
        if r1 - r0 < min_cells or c1 - c0 < min_cells:
            return None
        return SignedDistanceField._owned(np.array(self.values[r0:r1, c0:c1]), res,
                                          self.origin + res * np.array([c0, r0], dtype=float), self._optimism)

    def contains(self, points) -> np.ndarray:
        """(N,) True where a point lies on the grid (inside the hull of the samples)."""
        p = as_points(points)
        return np.all((p >= self._lo) & (p <= self._hi), axis=1)

    def _locate(self, p: np.ndarray):
        q = np.minimum(np.maximum(p, self._lo), self._hi)  # np.clip's wrapper costs more than both for few points
        u = (q - self._lo) / self.resolution  # (N, 2): col, row in cell units, >= 0: truncation is the floor
        i0 = u.astype(np.int64)
        np.minimum(i0, self._imax, out=i0)
        f = u - i0
        base = i0[:, 1] * self._cols + i0[:, 0]
        v = self._v
        c = self._cols
        return q, f, v[base], v[base + 1], v[base + c], v[base + (c + 1)]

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

    def distance_at(self, x: float, y: float) -> float:
        """:meth:`distance` of the one point (x, y) [m], in plain floats (a control loop's per-step clearance: a
        tenth of the numpy call's cost for one point), the same bilinear interpolation and extension outside."""
        lx, ly, hx, hy = float(self._lo[0]), float(self._lo[1]), float(self._hi[0]), float(self._hi[1])
        qx = lx if x < lx else (hx if x > hx else x)
        qy = ly if y < ly else (hy if y > hy else y)
        ux, uy = (qx - lx) / self.resolution, (qy - ly) / self.resolution
        i, j = min(math.floor(ux), self._cols - 2), min(math.floor(uy), self._rows - 2)
        fx, fy = ux - i, uy - j
        b = j * self._cols + i
        v = self._v
        v00, v10, v01, v11 = float(v[b]), float(v[b + 1]), float(v[b + self._cols]), float(v[b + self._cols + 1])
        val = (1 - fy) * (v00 + fx * (v10 - v00)) + fy * (v01 + fx * (v11 - v01))
        if qx != x or qy != y:
            val -= math.hypot(x - qx, y - qy)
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
        return (f"SignedDistanceField(shape={self.shape}, resolution={self.resolution}, "
                f"origin={self.origin.tolist()}, optimism_m={self._optimism:.4g})")
