r"""Live occupancy map of a team: the static map plus what the LiDARs see, with an incremental SDF.

Lattice
-------
The live map has the static grid's lattice (:mod:`maps.grid` convention:
rows = y, columns = x, ``origin`` = centre of cell (0, 0), square cells of
``resolution`` metres).  Its observed layer is a log-odds array of the same
shape (no growth with time); it is stored padded to whole ``tile × tile``
tiles, and every change is reported per tile ``(tile_row, tile_col)``.

Log-odds (per cell, dimensionless)
----------------------------------
Prior 0 (unknown/free).  :meth:`LiveMap.integrate_scan` adds ``l_occ`` at
the end cell of every valid return and ``l_free`` at the cells a beam
crosses before it (sampled every ``resolution/2`` along the beam, so cells
only grazed at a corner may be skipped); one scan counts a cell once and a
hit wins over free in the same scan.  Values are clamped to
``[l_min, l_max]``.  A cell is *observed-occupied* when its log-odds is
``> threshold``.  Ranges follow REP 117: a finite value in
``[range_min, range_max]`` is a hit; ``+inf`` means nothing within
``range_max`` (clear to ``range_max``); NaN, ``-inf``, values below
``range_min`` and finite values above ``range_max`` are invalid and ignored.
Beams are clipped to the map.  Returns on the team's own robots are not
obstacles: pass their bodies as ``exclude`` circles (the beam clears up to
them, no hit).

Decay: every cell moves towards its prior at ``decay_per_s`` log-odds per
second (applied lazily at the time of each call; time never runs backwards:
an older ``t`` decays nothing).  A cell seen again is reinforced by the next
scan; one that is not (a person who walked away) falls below ``threshold``
and disappears.  With ``static_is_fixed=True`` (default) the static map's
cells are always occupied and never updated; with ``False`` they start at
(and decay towards) ``l_max`` and can be cleared by beams.

Incremental SDF: exact up to ``influence_m``, clipped beyond
--------------------------------------------------------------
An exact signed distance changes everywhere when an obstacle appears, so
the live field is the :meth:`SignedDistanceField.from_cells` field of the
live occupancy **clipped to** ``[-(D + m·res), D]`` with ``D = influence_m``
and ``m = GRID_MARGIN_CELLS`` (free distances above ``D`` read ``D``; cells
deeper than ``D`` inside an obstacle read ``-(D + m·res)``).  Invariant,
after every :meth:`LiveMap.sdf`::

    live.sdf().values == clip(SignedDistanceField.from_cells(live.occupied(), res, origin).values, -(D + m res), D)

Proof that recomputing windows keeps it.  Let ``d(p)`` be the unclipped
distance [cells] of centre ``p`` to the occupied/free interface (what
from_cells computes; the sign comes from the cell).  Let the changed cells
lie in the tile box ``B``.  (1) *Outside the window* ``W = B ⊕ k`` cells,
``k = ceil(D/res - 1/2)``: the distance from ``p`` to any changed cell's
square is ``≥ k + 1/2 ≥ D/res``.  If ``p``'s nearest interface point is not
on a changed square it survives and new ones are farther, so ``d' = d``;
otherwise ``d ≥ D/res`` and ``d' ≥ min(d, dist(p, changed)) ≥ D/res``: in
both cases ``min(d', D/res) = min(d, D/res)`` — the stored value is still
exact.  (2) *Inside W* the distance transform runs on the crop ``A = W ⊕ k``
(cut by the map).  Interface points strictly inside ``A`` depend only on
cells of ``A``, so they are the full map's; only those on ``A``'s cut edges
can be spurious or missing, and they lie ``≥ k + 1/2 ≥ D/res`` cells from
every centre of ``W``.  So a crop distance ``< D/res`` is the true one, and
a crop distance ``≥ D/res`` means the true one is too: clipped, they are
equal.  (On the map's own edges the crop and the full field both treat the
outside as free.)  Hence the windowed update equals the clipped full
rebuild (tests check it to 1e-9 m, float rounding).  Large crops go through
:func:`maps.sdf.squares_signed_distance`'s row bands, which are exact
within its halo (64 cells) of an obstacle — beyond that, lower bounds.

Optimism.  Clipping only lowers free samples, so wherever the true signed
distance is ``≥ -D + res`` the field keeps from_cells' bound
``distance(p) <= true_sd(p) + res/4`` (``optimism_m``; the four samples
around such a point are less than ``D`` deep, hence unclipped from below).
Deeper inside obstacles it reads about ``-D`` (negative, flat): collision
checks ``distance(p) >= r + optimism_m`` are sound for any ``r >= -D + 1.5 res``
(all practical ``r >= 0``).  Pick ``influence_m`` above the planner's
``ε`` + robot radius + ``res``: beyond ``D`` the field is flat (gradient 0),
where the hinge cost is zero anyway.

The obstacle factors to rebuild after :meth:`LiveMap.sdf` are those whose
support points lie in ``last_update.boxes`` (the windows ``W``): the field
did not change anywhere else.  :meth:`LiveMap.changed_region` gives the
changed tiles themselves (pending since the last ``sdf()``).
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass
from functools import partial

import numpy as np
from scipy import ndimage

from .errors import MapValueError
from .sdf import GRID_MARGIN_CELLS, GRID_OPTIMISM_CELLS, SignedDistanceField, squares_signed_distance
from .validate import finite

__all__ = ["LiveMap", "LiveMapUpdate", "add_boxes"]

_MAX_SAMPLES = 1 << 20  # beam samples per vectorised block (about 40 MB of temporaries)
_MAX_BEAMS = 1 << 16
_MAX_EXCLUDE = 4096  # team-mate circles per scan
_MAX_POSE_OFF_MAP_M = 1e7  # beyond it float steps along a beam lose the cell resolution
_MAX_CELLS = 100_000_000  # same cap as a World's SDF lattice
_FULL_FRACTION = 0.7  # windows (with their context) covering this fraction of the map: one transform instead


@dataclass(frozen=True)
class LiveMapUpdate:
    """Statistics of the last :meth:`LiveMap.sdf` call."""

    tiles_changed: int
    """[tiles] changed tiles since the previous call (all tiles for the first, full build)."""
    windows: int
    """[-] rectangular windows recomputed (0 when nothing changed)."""
    cells_recomputed: int
    """[cells] field values rewritten (the windows W)."""
    cells_transformed: int
    """[cells] cells the distance transforms ran on (the windows plus their context frames)."""
    seconds: float
    """[s] wall time of the call (including the copy into the new field)."""
    full: bool
    """True for a full rebuild: the first call, or changes whose windows would cover most of the map."""
    boxes: tuple = ()
    """World boxes (xmin, ymin, xmax, ymax) [m, cell edges] of the windows W: the field changed nowhere else."""


_finite = partial(finite, wording="terse")


class LiveMap:
    """Static occupancy plus observed obstacles (log-odds), with an incremental, clipped SDF.

    Parameters
    ----------
    static_occupied : (H, W) bool (or 0/1) array, rows = y; the static map's obstacles.
    resolution : [m/cell] > 0.
    origin : [m] world (x, y) of the centre of cell (0, 0).
    tile : [cells] tile edge for change tracking (default 32).
    l_occ, l_free : log-odds added per hit (> 0) / per free crossing (< 0).
    l_min, l_max : clamp (``l_min < 0``, ``l_max > 0``).
    threshold : log-odds above which a cell is observed-occupied (``0 <= threshold < l_max``).
    decay_per_s : [log-odds/s] decay towards the prior (>= 0).
    static_is_fixed : static cells always occupied (True) or a prior that beams can clear (False).
    influence_m : [m] D, the SDF clip and exactness radius (>= 2 resolution; see module doc).
    """

    def __init__(self, static_occupied, resolution, origin, *, tile: int = 32, l_occ: float = 0.85,
                 l_free: float = -0.4, l_min: float = -2.0, l_max: float = 3.5, threshold: float = 0.0,
                 decay_per_s: float = 0.5, static_is_fixed: bool = True, influence_m: float = 1.0):
        occ = np.asarray(static_occupied)
        if occ.ndim != 2 or occ.shape[0] < 2 or occ.shape[1] < 2:
            raise MapValueError(f"static_occupied must be a 2-D array of at least 2x2 cells, got shape {occ.shape}")
        if occ.dtype != bool:
            if not np.all(np.isin(occ, (0, 1))):
                raise MapValueError("static_occupied must be boolean (or 0/1)")
            occ = occ.astype(bool)
        if occ.size > _MAX_CELLS:
            raise MapValueError(f"static_occupied has {occ.size} cells, more than {_MAX_CELLS}; coarsen or crop it")
        res = _finite("resolution", resolution)
        if res <= 0:
            raise MapValueError(f"resolution must be a positive number of metres per cell, got {resolution!r}")
        try:
            o = np.array(origin, dtype=float).reshape(-1)
        except (TypeError, ValueError):
            o = np.zeros(0)
        if o.shape != (2,) or not np.all(np.isfinite(o)):
            raise MapValueError(f"origin must be two finite numbers (x, y), got {origin!r}")
        if isinstance(tile, bool) or not isinstance(tile, (int, np.integer)) or not 1 <= int(tile) <= 4096:
            raise MapValueError(f"tile must be an integer number of cells in 1..4096, got {tile!r}")
        l_occ, l_free = _finite("l_occ", l_occ), _finite("l_free", l_free)
        l_min, l_max = _finite("l_min", l_min), _finite("l_max", l_max)
        threshold, decay = _finite("threshold", threshold), _finite("decay_per_s", decay_per_s)
        D = _finite("influence_m", influence_m)
        if l_occ <= 0 or l_free >= 0:
            raise MapValueError(f"l_occ must be > 0 and l_free < 0, got l_occ={l_occ}, l_free={l_free}")
        if not l_min < 0 < l_max:
            raise MapValueError(f"need l_min < 0 < l_max, got l_min={l_min}, l_max={l_max}")
        if not 0 <= threshold < l_max:
            raise MapValueError(f"threshold must be in [0, l_max={l_max}) (the prior 0 is free), got {threshold}")
        if decay < 0:
            raise MapValueError(f"decay_per_s must be >= 0 log-odds per second, got {decay}")
        if D < 2 * res:
            raise MapValueError(f"influence_m must be at least 2 cells ({2 * res} m), got {D}")

        self.shape = occ.shape
        self.resolution = res
        self.origin = o
        o.setflags(write=False)
        self.tile = int(tile)
        self.l_occ, self.l_free, self.l_min, self.l_max = l_occ, l_free, l_min, l_max
        self.threshold, self.decay_per_s = threshold, decay
        self.static_is_fixed = bool(static_is_fixed)
        self.influence_m = D
        H, W = occ.shape
        T = self.tile
        self._tshape = (-(-H // T), -(-W // T))
        Hp, Wp = self._tshape[0] * T, self._tshape[1] * T
        self._static = np.zeros((Hp, Wp), bool)
        self._static[:H, :W] = occ
        self._static.setflags(write=False)
        self._L = np.zeros((Hp, Wp), np.float32)
        if self.static_is_fixed:
            self._prior = None
        else:
            self._prior = np.where(self._static, np.float32(l_max), np.float32(0.0))
            self._L[:] = self._prior
        self._active = np.zeros(self._tshape, bool)  # tiles whose log-odds differ from the prior
        self._pending = np.zeros(self._tshape, bool)  # tiles changed since the last sdf()
        self._since = np.full((Hp, Wp), np.nan)  # [s] time each cell last became occupied (NaN: not occupied)
        self._t = None
        self._k = max(1, math.ceil(D / res - 0.5))  # window dilation and context frame [cells]
        self._values = None  # working (clipped) field values, float64 (H, W)
        self._field = None
        self.last_update: LiveMapUpdate | None = None

    @classmethod
    def from_world(cls, world, resolution=None, **kwargs) -> "LiveMap":
        """Live map of a :class:`~maps.world.World`'s obstacles.

        Grid worlds: the grid's own lattice (as :meth:`World.sdf` does; ``resolution`` is ignored), extended
        to cover the bounds; occupied = the grid's occupied and unknown cells, plus cell centres inside a
        primitive.  Primitive-only worlds: :meth:`World.rasterise` at ``resolution`` (default 0.05 m).
        ``kwargs`` go to the constructor.
        """
        g = getattr(world, "grid", None)
        if g is None:
            res = 0.05 if resolution is None else resolution
            r = world.rasterise(res)
            return cls(r.occupied(), r.resolution, r.origin, **kwargs)
        res = g.resolution
        rows, cols = g.shape
        x0, y0, x1, y1 = world.bounds
        ox, oy = g.origin
        tol = 1e-6  # bounds on a cell edge (e.g. the grid's extent) need no extra cell
        c0 = min(0, int(np.floor((x0 - ox) / res + 0.5 + tol)))  # cells whose squares cover the bounds
        r0 = min(0, int(np.floor((y0 - oy) / res + 0.5 + tol)))
        c1 = max(cols - 1, int(np.ceil((x1 - ox) / res - 0.5 - tol)))
        r1 = max(rows - 1, int(np.ceil((y1 - oy) / res - 0.5 - tol)))
        if (r1 - r0 + 1) * (c1 - c0 + 1) > _MAX_CELLS:
            raise MapValueError(f"the live map of grid {g.shape} over bounds {world.bounds} would exceed "
                                f"{_MAX_CELLS} cells; crop the bounds")
        occ = np.zeros((r1 - r0 + 1, c1 - c0 + 1), bool)
        occ[-r0:-r0 + rows, -c0:-c0 + cols] = g.occupied()
        origin = np.array([ox + c0 * res, oy + r0 * res])
        if world.primitives:
            xs = origin[0] + np.arange(occ.shape[1]) * res
            for a in range(0, occ.shape[0], max(1, (1 << 15) // occ.shape[1])):
                ys = origin[1] + np.arange(a, min(occ.shape[0], a + max(1, (1 << 15) // occ.shape[1]))) * res
                X, Y = np.meshgrid(xs, ys)
                d = world.primitive_distance(np.column_stack([X.ravel(), Y.ravel()])).reshape(len(ys), -1)
                occ[a:a + len(ys)] |= d <= 0
        return cls(occ, res, origin, **kwargs)

    # ------------------------------------------------------------------ layers
    def _state(self, L: np.ndarray, S: np.ndarray) -> np.ndarray:
        if self.static_is_fixed:
            return S | (L > self.threshold)
        return L > self.threshold

    def occupied(self) -> np.ndarray:
        """(H, W) bool: static OR observed-occupied (a new array)."""
        H, W = self.shape
        return self._state(self._L[:H, :W], self._static[:H, :W])

    def observed(self) -> np.ndarray:
        """(H, W) bool: cells occupied now that the static map does not have."""
        H, W = self.shape
        return (self._L[:H, :W] > self.threshold) & ~self._static[:H, :W]

    @property
    def log_odds(self) -> np.ndarray:
        """(H, W) read-only view of the log-odds layer."""
        H, W = self.shape
        v = self._L[:H, :W].view()
        v.setflags(write=False)
        return v

    @property
    def n_tiles(self) -> tuple[int, int]:
        """(tile rows, tile columns)."""
        return self._tshape

    def tile_box(self, tile_rc) -> tuple[float, float, float, float]:
        """World box (xmin, ymin, xmax, ymax) [m] of a tile's cells (cell edges, clipped to the map)."""
        ti, tj = (int(v) for v in tile_rc)
        return self._cells_box(ti * self.tile, min((ti + 1) * self.tile, self.shape[0]),
                               tj * self.tile, min((tj + 1) * self.tile, self.shape[1]))

    def _cells_box(self, r0, r1, c0, c1):
        h, res = 0.5 * self.resolution, self.resolution
        ox, oy = self.origin
        return (float(ox + c0 * res - h), float(oy + r0 * res - h), float(ox + (c1 - 1) * res + h),
                float(oy + (r1 - 1) * res + h))

    def changed_tiles(self) -> frozenset:
        """Tiles (tile_row, tile_col) whose occupied state changed since the last :meth:`sdf` call."""
        return frozenset(zip(*(a.tolist() for a in np.nonzero(self._pending))))

    def changed_region(self) -> list[tuple[float, float, float, float]]:
        """World boxes of :meth:`changed_tiles`, sorted by tile; the SDF changes within ``influence_m`` of them."""
        return [self.tile_box(t) for t in sorted(self.changed_tiles())]

    # ------------------------------------------------------------------ updates
    def _tiles_of(self, flat: np.ndarray) -> frozenset:
        if len(flat) == 0:
            return frozenset()
        Wp = self._L.shape[1]
        tr, tc = (flat // Wp) // self.tile, (flat % Wp) // self.tile
        self._pending[tr, tc] = True
        u = np.unique(tr * self._tshape[1] + tc)
        return frozenset(zip((u // self._tshape[1]).tolist(), (u % self._tshape[1]).tolist()))

    def _decay_cells(self, t: float) -> np.ndarray:
        """Decay to time t; flat (padded) indices of cells whose occupied state flipped."""
        none = np.zeros(0, np.int64)
        if self._t is None or t <= self._t:
            self._t = t if self._t is None else max(self._t, t)
            return none
        step = np.float32(self.decay_per_s * (t - self._t))
        self._t = t
        if step <= 0 or not self._active.any():
            return none
        ti, tj = np.nonzero(self._active)
        T = self.tile
        L4 = self._L.reshape(self._tshape[0], T, self._tshape[1], T)
        S4 = self._static.reshape(L4.shape)
        blk = L4[ti, :, tj, :]  # (n, T, T) copy
        sblk = S4[ti, :, tj, :]
        if self._prior is None:
            prior = np.float32(0.0)
        else:
            prior = self._prior.reshape(L4.shape)[ti, :, tj, :]
        before = self._state(blk, sblk)
        diff = blk - prior
        new = prior + np.sign(diff) * np.maximum(np.abs(diff) - step, np.float32(0.0))
        new = new.astype(np.float32, copy=False)
        L4[ti, :, tj, :] = new
        self._active[ti, tj] = np.any(new != prior, axis=(1, 2))
        k, a, b = np.nonzero(before != self._state(new, sblk))
        return (ti[k] * T + a) * self._L.shape[1] + tj[k] * T + b

    def decay(self, t) -> frozenset:
        """Decay every cell towards its prior up to time ``t`` [s]; the tiles whose occupied state changed."""
        t = _finite("t", t)
        flips = self._decay_cells(t)
        self._mark(flips, t)
        return self._tiles_of(flips)

    def _mark(self, flat: np.ndarray, t: float) -> None:
        """Record when the flipped cells (flat padded indices) became occupied (NaN when they became free)."""
        if len(flat) == 0:
            return
        occ = self._state(self._L.reshape(-1)[flat], self._static.reshape(-1)[flat])
        self._since.reshape(-1)[flat] = np.where(occ, t, np.nan)

    def distance_to_persistent(self, points, min_age_s: float) -> np.ndarray:
        """(n,) [m] distance from each point (n, 2) to the nearest cell centre of :meth:`persistent` (inf: none)."""
        P = np.asarray(points, dtype=float).reshape(-1, 2)
        rr, cc = np.nonzero(self.persistent(min_age_s))
        if not len(rr):
            return np.full(len(P), np.inf)
        from scipy.spatial import cKDTree

        C = np.column_stack([self.origin[0] + cc * self.resolution, self.origin[1] + rr * self.resolution])
        return cKDTree(C).query(P)[0]

    def persistent(self, min_age_s: float) -> np.ndarray:
        """(H, W) bool: observed cells (not static) occupied without a break for at least ``min_age_s`` [s] up to
        the last update — what stays (a box, a wall), as opposed to cells a walking person passes over and frees
        again within seconds."""
        H, W = self.shape
        since = self._since[:H, :W]
        now = -np.inf if self._t is None else self._t
        with np.errstate(invalid="ignore"):
            old = since <= now - float(min_age_s)
        return old & self.observed()

    def integrate_scan(self, pose, ranges, angle_min, angle_increment, range_min, range_max, t, *,
                       exclude=None) -> frozenset:
        """Integrate one planar scan taken at ``pose`` = (x [m], y [m], yaw [rad]) at time ``t`` [s].

        ``ranges`` (K,) [m]; beam k points at ``yaw + angle_min + k·angle_increment`` [rad] in the world
        frame; ``range_min``/``range_max`` [m] as in sensor_msgs/LaserScan (REP 117 handling: module doc).
        ``exclude``: optional (centres (M, 2) [m], radii (M,) [m]) circles — the team's own robots, tracked movers: a
        return inside one (grown by one cell) is no hit; the beam still clears the cells before it (up to √2 cells
        short of the return: the cell it lands in is left as it was).
        Decays first (to ``t``).  Returns the tiles (tile_row, tile_col) whose occupied state differs from
        before the call (decay and scan together).
        """
        try:
            p = np.asarray(pose, dtype=float).reshape(-1)
        except (TypeError, ValueError):
            p = None
        if p is None or p.shape != (3,) or not np.all(np.isfinite(p)):
            raise MapValueError(f"pose must be three finite numbers (x, y, yaw), got {pose!r}")
        x0, y0, x1, y1 = self._cells_box(0, self.shape[0], 0, self.shape[1])
        if max(x0 - p[0], p[0] - x1, y0 - p[1], p[1] - y1) > _MAX_POSE_OFF_MAP_M:
            raise MapValueError(f"pose ({p[0]:g}, {p[1]:g}) is more than {_MAX_POSE_OFF_MAP_M:g} m off the map "
                                f"({x0:g}, {y0:g}, {x1:g}, {y1:g})")
        try:
            r = np.asarray(ranges, dtype=float)
        except (TypeError, ValueError):
            raise MapValueError("ranges must be a 1-D array of numbers") from None
        if r.ndim != 1 or not 1 <= len(r) <= _MAX_BEAMS:
            raise MapValueError(f"ranges must be a 1-D array of 1..{_MAX_BEAMS} values, got shape {r.shape}")
        a0, inc = _finite("angle_min", angle_min), _finite("angle_increment", angle_increment)
        rmin, rmax = _finite("range_min", range_min), _finite("range_max", range_max)
        t = _finite("t", t)
        if rmin < 0 or rmax <= rmin:
            raise MapValueError(f"need 0 <= range_min < range_max, got range_min={rmin}, range_max={rmax}")
        ex = None
        if exclude is not None:
            try:
                cen = np.asarray(exclude[0], dtype=float).reshape(-1, 2)
                rad = np.asarray(exclude[1], dtype=float).reshape(-1)
            except (TypeError, ValueError, IndexError):
                raise MapValueError("exclude must be (centres (M, 2), radii (M,)) in metres") from None
            if len(rad) > _MAX_EXCLUDE:
                raise MapValueError(f"exclude has {len(rad)} circles, more than {_MAX_EXCLUDE}")
            if len(cen) != len(rad) or not (np.all(np.isfinite(cen)) and np.all(np.isfinite(rad))) or np.any(rad < 0):
                raise MapValueError(f"exclude must be (centres (M, 2), radii (M,)) of finite numbers, radii >= 0; "
                                    f"got {cen.shape} centres and {rad.shape} radii")
            ex = (cen, rad + self.resolution)
        dec = self._decay_cells(t)
        scn = self._scan_cells(p, r, a0, inc, rmin, rmax, ex)
        flips = np.setxor1d(dec, scn)  # a cell flipped by both is back where it was
        self._mark(flips, t)
        return self._tiles_of(flips)

    def _scan_cells(self, p, r, a0, inc, rmin, rmax, ex=None) -> np.ndarray:
        res = self.resolution
        H, W = self.shape
        ang = p[2] + a0 + np.arange(len(r)) * inc
        cs, sn = np.cos(ang), np.sin(ang)
        with np.errstate(invalid="ignore"):
            hit = np.isfinite(r) & (r >= rmin) & (r <= rmax)
            clear = np.where(hit, r, np.where(r == np.inf, rmax, 0.0))
        if ex is not None and len(ex[1]) and hit.any():  # returns on a team mate: clear up to them, no hit
            k = np.flatnonzero(hit)
            hx, hy = p[0] + r[k] * cs[k], p[1] + r[k] * sn[k]
            on = np.any(np.hypot(hx[:, None] - ex[0][None, :, 0], hy[:, None] - ex[0][None, :, 1]) <= ex[1][None], axis=1)
            hit[k[on]] = False
            # the cell the return lands in is the excluded body's (a mover beside an obstacle: its face): not cleared
            # (√2 cells back along the beam is outside it whatever the angle)
            clear[k[on]] = np.maximum(r[k[on]] - math.sqrt(2.0) * res, 0.0)
        inv = 1.0 / res
        ox, oy = self.origin
        # the part of every beam inside the map (slab test against the cell-edge box): beams are clipped to it
        bx0, by0, bx1, by1 = self._cells_box(0, H, 0, W)
        with np.errstate(divide="ignore", invalid="ignore"):
            tx0, tx1 = (bx0 - p[0]) / cs, (bx1 - p[0]) / cs
            ty0, ty1 = (by0 - p[1]) / sn, (by1 - p[1]) / sn
        inx = (p[0] >= bx0) & (p[0] <= bx1)  # a beam parallel to an axis is inside on that axis or never
        iny = (p[1] >= by0) & (p[1] <= by1)
        zx, zy = np.abs(cs) < 1e-300, np.abs(sn) < 1e-300
        lo_x = np.where(zx, np.where(inx, -np.inf, np.inf), np.minimum(tx0, tx1))
        hi_x = np.where(zx, np.where(inx, np.inf, -np.inf), np.maximum(tx0, tx1))
        lo_y = np.where(zy, np.where(iny, -np.inf, np.inf), np.minimum(ty0, ty1))
        hi_y = np.where(zy, np.where(iny, np.inf, -np.inf), np.maximum(ty0, ty1))
        s_in = np.maximum(0.0, np.maximum(lo_x, lo_y))
        s_out = np.minimum(hi_x, hi_y)
        s_end = np.minimum(clear, s_out)

        def cells(x, y):
            c = np.floor((x - ox) * inv + 0.5)
            rr = np.floor((y - oy) * inv + 0.5)
            ok = (c >= 0) & (c < W) & (rr >= 0) & (rr < H)
            return rr[ok].astype(np.int64), c[ok].astype(np.int64)

        hr, hc = cells(p[0] + r[hit] * cs[hit], p[1] + r[hit] * sn[hit])
        step = 0.5 * res
        beams = np.flatnonzero(s_end > s_in)
        blocks = []
        if len(beams):
            J = int(math.ceil((s_end[beams] - s_in[beams]).max() / step)) + 1  # <= map diagonal / step
            jj = np.arange(J) * step
            per = max(1, _MAX_SAMPLES // J)
            for b0 in range(0, len(beams), per):  # blocks of beams (one block for ordinary scans)
                b = beams[b0:b0 + per]
                s = s_in[b, None] + jj[None, :]
                # samples past the beam's end repeat its first one (inside the map, cleared anyway): no masks
                np.copyto(s, s_in[b, None], where=s >= s_end[b, None])
                # every sample lies in the map's cell-edge box, so truncation is the floor (clamped at the
                # far edge); no bounds mask needed
                cc = ((p[0] - ox) * inv + 0.5 + s * (cs[b, None] * inv)).astype(np.intp)
                rr = ((p[1] - oy) * inv + 0.5 + s * (sn[b, None] * inv)).astype(np.intp)
                np.clip(cc, 0, W - 1, out=cc)
                np.clip(rr, 0, H - 1, out=rr)
                blocks.append((rr, cc))
        if not blocks and len(hr) == 0:
            return np.zeros(0, np.int64)
        lo_r = [x.min() for x, _ in blocks] + ([hr.min()] if len(hr) else [])
        hi_r = [x.max() for x, _ in blocks] + ([hr.max()] if len(hr) else [])
        lo_c = [x.min() for _, x in blocks] + ([hc.min()] if len(hc) else [])
        hi_c = [x.max() for _, x in blocks] + ([hc.max()] if len(hc) else [])
        r0, r1, c0, c1 = int(min(lo_r)), int(max(hi_r)) + 1, int(min(lo_c)), int(max(hi_c)) + 1
        box = (r1 - r0, c1 - c0)
        delta = np.zeros(box, np.float32)  # one value per cell per scan; hit assigned last wins
        flat = delta.reshape(-1)
        for rr, cc in blocks:
            rr -= r0
            rr *= box[1]
            rr += cc
            rr -= c0
            flat[rr] = self.l_free
        delta[hr - r0, hc - c0] = self.l_occ
        Sb = self._static[r0:r1, c0:c1]
        if self.static_is_fixed:
            delta[Sb] = 0.0
        Lb = self._L[r0:r1, c0:c1]
        before = self._state(Lb, Sb)
        Lb += delta
        np.clip(Lb, self.l_min, self.l_max, out=Lb)
        T = self.tile
        self._active[r0 // T:(r1 - 1) // T + 1, c0 // T:(c1 - 1) // T + 1] = True  # decay tidies up
        a, b = np.nonzero(before != self._state(Lb, Sb))
        return (a + r0) * self._L.shape[1] + (b + c0)

    # ------------------------------------------------------------------ SDF
    def _field_of(self, occ: np.ndarray) -> np.ndarray:
        """Clipped from_cells values [m] of a crop (outside the crop free)."""
        D = self.influence_m
        v = squares_signed_distance(occ)  # cells; +inf with nothing occupied
        np.subtract(v, GRID_MARGIN_CELLS, out=v, where=occ)
        v *= self.resolution
        np.clip(v, -(D + GRID_MARGIN_CELLS * self.resolution), D, out=v)
        return v

    def sdf(self) -> SignedDistanceField:
        """Signed distance field [m] of :meth:`occupied` (clipped at ``influence_m``; module doc), updated
        incrementally since the last call.  Returns the same object while nothing changed; a new
        (immutable) one otherwise.  Statistics in :attr:`last_update`."""
        t0 = time.perf_counter()
        H, W = self.shape
        n_changed = int(self._pending.sum())
        if self._values is None:
            occ = self.occupied()
            self._values = self._field_of(occ)
            n = H * W
            stats = dict(tiles_changed=self._pending.size, windows=1, cells_recomputed=n, cells_transformed=n,
                         full=True, boxes=(self._cells_box(0, H, 0, W),))
        elif n_changed == 0:
            self.last_update = LiveMapUpdate(0, 0, 0, 0, time.perf_counter() - t0, False, ())
            return self._field
        else:
            occ = self.occupied()
            T, k = self.tile, self._k
            # merge components whose context frames would overlap (fewer, larger transforms)
            grow = -(-2 * k // T)
            near = ndimage.binary_dilation(self._pending, np.ones((3, 3), bool), iterations=grow)
            lab, _ = ndimage.label(near, np.ones((3, 3), int))
            lab[~self._pending] = 0
            wins = []
            for sl in ndimage.find_objects(lab):
                if sl is None:
                    continue
                br0, br1 = sl[0].start * T, min(sl[0].stop * T, H)
                bc0, bc1 = sl[1].start * T, min(sl[1].stop * T, W)
                wr0, wr1, wc0, wc1 = max(0, br0 - k), min(H, br1 + k), max(0, bc0 - k), min(W, bc1 + k)
                ar0, ar1, ac0, ac1 = max(0, wr0 - k), min(H, wr1 + k), max(0, wc0 - k), min(W, wc1 + k)
                wins.append(((wr0, wr1, wc0, wc1), (ar0, ar1, ac0, ac1)))
            tra = sum((a[1] - a[0]) * (a[3] - a[2]) for _, a in wins)
            full = tra >= _FULL_FRACTION * H * W  # windows as large as the map: one transform is cheaper
            if full:
                wins = [((0, H, 0, W), (0, H, 0, W))]
            boxes, rec, tra = [], 0, 0
            for (wr0, wr1, wc0, wc1), (ar0, ar1, ac0, ac1) in wins:
                v = self._field_of(occ[ar0:ar1, ac0:ac1])
                self._values[wr0:wr1, wc0:wc1] = v[wr0 - ar0:wr1 - ar0, wc0 - ac0:wc1 - ac0]
                boxes.append(self._cells_box(wr0, wr1, wc0, wc1))
                rec += (wr1 - wr0) * (wc1 - wc0)
                tra += (ar1 - ar0) * (ac1 - ac0)
            stats = dict(tiles_changed=n_changed, windows=len(boxes), cells_recomputed=rec, cells_transformed=tra,
                         full=full, boxes=tuple(boxes))
        self._pending[:] = False
        self._field = SignedDistanceField(self._values, self.resolution, self.origin,
                                          optimism_m=GRID_OPTIMISM_CELLS * self.resolution)  # copies
        self.last_update = LiveMapUpdate(seconds=time.perf_counter() - t0, **stats)
        return self._field

    def __repr__(self) -> str:
        return (f"LiveMap(shape={self.shape}, resolution={self.resolution}, origin={self.origin.tolist()}, "
                f"tile={self.tile}, observed={int(self.observed().sum())} cells)")


def first_approach(live, tracks, t_from: float, *, step: float, persist_s: float, trigger_m: float) -> float | None:
    """[s] first time from ``t_from`` at which one of ``tracks`` — ``(trajectory, body radius)`` pairs, sampled every
    ``step`` s — comes within ``trigger_m`` (beyond its radius) of a cell of ``live`` occupied for ``persist_s``
    (:meth:`maps.live_map.LiveMap.persistent`); None when none does.  The replan trigger of the service and of
    tvf sim's replanning hook (reproductions.replan)."""
    samples = []
    for tr, radius in tracks:
        t_end = float(tr.times[-1])
        ts = np.arange(max(t_from, float(tr.times[0])), t_end, step)
        if len(ts):
            samples.append((ts, np.asarray(tr.sample(ts)[0], dtype=float).reshape(len(ts), -1)[:, :2], float(radius)))
    if not samples:
        return None
    # one query of the persistent cells for every track's samples (the cells and their k-d tree made once)
    d_all = live.distance_to_persistent(np.concatenate([P for _, P, _ in samples]), persist_s) - 0.5 * live.resolution
    t_hit, i0 = None, 0
    for ts, P, radius in samples:
        d = d_all[i0:i0 + len(P)]
        i0 += len(P)
        near = np.flatnonzero(d - radius < trigger_m)
        if len(near):
            t_hit = float(ts[near[0]]) if t_hit is None else min(t_hit, float(ts[near[0]]))
    return t_hit


def add_boxes(pending: list, boxes) -> None:
    """Append to ``pending`` (changed world boxes waiting for the next replan) those of ``boxes`` it does not hold
    yet: every scan reports the windows it changed, mostly the same ones again, and the list must stay as long as
    the distinct windows however long no replan comes."""
    for b in boxes:
        b = tuple(float(v) for v in b)
        if b not in pending:
            pending.append(b)
