"""LiDAR simulation: exact, vectorised ray casting against a :class:`~maps.world.World`.

What a beam hits
----------------
A ray ``p(t) = o + t·(cos φ, sin φ)``, ``t >= 0`` in metres, returns the
smallest ``t`` at which it meets

* a **circle** (world circles and other agents' bodies): the smaller
  non-negative root of ``|o + t·d - c|² = r²``;
* a **polygon edge** (every edge of every polygon / rectangle / wall of the
  world, stacked once into ``(E, 2)`` arrays): exact segment intersection;
* an **occupied grid cell** (``world.grid.occupied()``, so unknown cells count
  as obstacles): the boundary of the first occupied cell the ray enters,
  found by an exact grid traversal (Amanatides–Woo DDA in closed form: the
  cells entered at every x-line and every y-line crossing are computed for
  all beams at once — the loop, when there is one, is over blocks of
  crossings, never over beams);

and ``inf`` when nothing is met within ``max_range``.  With both primitives
and a grid the nearer hit wins.

Conventions (documented choices)
--------------------------------
* **Origin inside an obstacle.**  The first boundary crossing at ``t >= 0``
  counts, so a ray starting inside a circle or polygon returns the distance
  to where it leaves it.  For the grid, the cell that contains the origin is
  *not* tested (a sensor embedded in an inflated or coarse occupied cell is
  not blinded); the first occupied cell entered after it is.  A ray that
  starts outside the grid and enters it hits at the grid's edge if the entry
  cell is occupied.  Cells outside the grid are free.
* **Grazing.**  A ray through a polygon vertex hits (edge parameter tolerance
  ``1e-12``); a ray exactly tangent to a circle hits at the tangent point.
  In the grid a cell counts as entered by where the ray is just after the
  crossing (1e-9 cell later), so a ray through a lattice corner passes
  straight to the diagonal cell, and an origin on a cell edge starts in the
  cell the ray moves into.  A ray
  parallel to an edge does not hit that edge (its neighbours catch it).
* **Self-exclusion.**  Other agents are circles ``(centres (M, 2), radii
  (M,))``.  ``self_index=None`` (default) excludes, for each ray origin, every
  agent circle that contains that origin (a robot's own body always contains
  its LiDAR, which sits on the robot's centre) — so the same agents list can
  be passed for every robot of a team.  Give ``self_index`` (one int, or one
  per origin, ``-1`` = none) to exclude exactly that agent instead, e.g. when
  bodies may overlap.  Excluding applies only to agents, never to world
  obstacles.
* **LDS-01 ranges** (:func:`scan`): returns shorter than ``range_min`` are
  reported as ``inf`` (the LDS-01 reports no return, not a short one, for
  targets inside its blind zone), as are beams with nothing within
  ``range_max``.

Speed
-----
:class:`RayCaster` stacks the world's circles, polygon edges and grid once;
:func:`RayCaster.of` caches one per World object (keyed on ``id`` with a
weak reference).  :func:`scan` uses uniformly spaced beams to enumerate only
the (beam, obstacle) pairs whose angular interval can contain a hit — each
circle covers ``±asin(r/d)`` around its direction, each edge the angle
between its end points — culls obstacles beyond ``range_max``, and evaluates
the exact intersection only for those pairs.  :func:`cast_rays` (arbitrary
angles) evaluates every (ray, obstacle) pair, in chunks.
"""
from __future__ import annotations

import weakref
from dataclasses import dataclass

import numpy as np

from .errors import MapValueError
from .world import World

__all__ = ["LidarSpec", "RayCaster", "cast_rays", "scan", "scan_to_points"]

_TWO_PI = 2.0 * np.pi
_S_TOL = 1e-12        # edge-parameter tolerance: a ray through a vertex hits one of its edges
_BEAM_TOL = 1e-7      # [beams] widening of candidate beam ranges (the exact test decides)
_CHUNK_ELEMS = 1 << 20  # (ray, obstacle) pairs per block in the dense path


# --------------------------------------------------------------------------- spec
@dataclass(frozen=True, kw_only=True)
class LidarSpec:
    """A 2-D scanning LiDAR; defaults are the TurtleBot3's LDS-01 (SPEC §1.1)."""

    n_beams: int = 360
    """[beams] beams per scan; 1–4096.  Beam k points at heading + k·angle_increment."""
    angle_increment: float = np.pi / 180.0
    """[rad] angle between consecutive beams; n_beams·angle_increment must not exceed 2π."""
    range_min: float = 0.12
    """[m] blind zone: shorter returns are reported as inf (no return); LDS-01 0.12."""
    range_max: float = 3.5
    """[m] maximum range: farther targets give inf; LDS-01 3.5.  Larger costs more time (grid traversal)."""
    period: float = 0.2
    """[s] time for one full scan (5 Hz for the LDS-01); used by simulators to schedule scans."""

    def __post_init__(self):
        n = self.n_beams
        if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or not 1 <= int(n) <= 4096:
            raise MapValueError(f"LidarSpec.n_beams must be an integer in 1..4096, got {n!r}")
        object.__setattr__(self, "n_beams", int(n))
        vals = {}
        for name in ("angle_increment", "range_min", "range_max", "period"):
            v = getattr(self, name)
            try:
                f = float(v)
            except (TypeError, ValueError):
                raise MapValueError(f"LidarSpec.{name} must be a number, got {v!r}") from None
            if not np.isfinite(f):
                raise MapValueError(f"LidarSpec.{name} must be finite, got {v!r}")
            vals[name] = f
            object.__setattr__(self, name, f)
        if vals["angle_increment"] <= 0:
            raise MapValueError(f"LidarSpec.angle_increment must be > 0 rad, got {vals['angle_increment']}")
        if self.n_beams * vals["angle_increment"] > _TWO_PI * (1 + 1e-9):
            raise MapValueError(
                f"LidarSpec: n_beams·angle_increment = {self.n_beams * vals['angle_increment']:.6f} rad exceeds 2π; "
                "reduce n_beams or angle_increment (beams must not overlap)")
        if vals["range_min"] < 0:
            raise MapValueError(f"LidarSpec.range_min must be >= 0 m, got {vals['range_min']}")
        if vals["range_max"] <= vals["range_min"]:
            raise MapValueError(
                f"LidarSpec.range_max ({vals['range_max']} m) must be greater than range_min ({vals['range_min']} m)")
        if vals["period"] <= 0:
            raise MapValueError(f"LidarSpec.period must be > 0 s, got {vals['period']}")

    @property
    def beam_angles(self) -> np.ndarray:
        """(n_beams,) beam angles [rad] in the robot frame (0 = straight ahead, counter-clockwise)."""
        return np.arange(self.n_beams) * self.angle_increment

    @property
    def rate(self) -> float:
        """[Hz] scans per second."""
        return 1.0 / self.period


# --------------------------------------------------------------------------- input checks
def _origins(origins) -> np.ndarray:
    o = np.asarray(origins, dtype=float)
    if o.ndim == 1:
        o = o.reshape(1, -1)
    if o.ndim != 2 or o.shape[1] != 2:
        raise MapValueError(f"ray origins must have shape (2,) or (N, 2), got {np.shape(origins)}")
    if not np.all(np.isfinite(o)):
        raise MapValueError("ray origins contain NaN or inf")
    return o


def _poses(pose) -> tuple[np.ndarray, bool]:
    p = np.asarray(pose, dtype=float)
    single = p.ndim == 1
    if single:
        p = p.reshape(1, -1)
    if p.ndim != 2 or p.shape[1] != 3:
        raise MapValueError(f"pose must have shape (3,) [x, y, θ] or (N, 3), got {np.shape(pose)}")
    if not np.all(np.isfinite(p)):
        raise MapValueError("pose contains NaN or inf")
    return p, single


def _max_range(max_range) -> float:
    try:
        r = float(max_range)
    except (TypeError, ValueError):
        raise MapValueError(f"max_range must be a number of metres, got {max_range!r}") from None
    if not r > 0:  # also rejects NaN
        raise MapValueError(f"max_range must be > 0 m (inf allowed), got {max_range!r}")
    return r


def _agents(agents) -> tuple[np.ndarray, np.ndarray]:
    if agents is None:
        return np.zeros((0, 2)), np.zeros(0)
    try:
        cen, rad = agents
    except (TypeError, ValueError):
        raise MapValueError("agents must be a pair (centres (M, 2), radii (M,)) or None") from None
    cen = np.asarray(cen, dtype=float)
    if cen.size == 0:
        cen = cen.reshape(0, 2)
    cen = cen.reshape(-1, 2) if cen.ndim == 1 and cen.size == 2 else cen
    if cen.ndim != 2 or cen.shape[1] != 2:
        raise MapValueError(f"agent centres must have shape (M, 2), got {cen.shape}")
    rad = np.broadcast_to(np.asarray(rad, dtype=float), (len(cen),)) if np.ndim(rad) == 0 else np.asarray(rad, float)
    if rad.shape != (len(cen),):
        raise MapValueError(f"agent radii must have shape ({len(cen)},) to match the centres, got {rad.shape}")
    if not (np.all(np.isfinite(cen)) and np.all(np.isfinite(rad))):
        raise MapValueError("agent centres / radii contain NaN or inf")
    if np.any(rad <= 0):
        raise MapValueError("agent radii must be > 0 m")
    return cen, np.array(rad, dtype=float)


def _exclusion(origins: np.ndarray, cen: np.ndarray, rad: np.ndarray, self_index) -> np.ndarray:
    """(N, M) True where agent m is excluded for origin n (see module doc, 'Self-exclusion')."""
    n, m = len(origins), len(cen)
    if m == 0:
        return np.zeros((n, 0), bool)
    if self_index is None:
        d2 = ((origins[:, None, :] - cen[None]) ** 2).sum(-1)
        return d2 <= (rad * rad)[None] * (1 + 1e-12)
    idx = np.asarray(self_index)
    if idx.dtype.kind not in "iu":
        raise MapValueError(f"self_index must be an integer or one integer per origin, got {self_index!r}")
    idx = np.broadcast_to(idx, (n,)) if idx.ndim == 0 else idx
    if idx.shape != (n,):
        raise MapValueError(f"self_index must be one integer or ({n},) integers (one per origin), got shape {idx.shape}")
    if np.any((idx < -1) | (idx >= m)):
        raise MapValueError(f"self_index values must be -1 (none) or in 0..{m - 1} (agent rows), got {idx.tolist()}")
    return np.arange(m)[None, :] == idx[:, None]


# --------------------------------------------------------------------------- kernels
def _t_circle(fx, fy, c, dx, dy):
    """First t >= 0 where o + t·d meets a circle (inf if none); f = o - centre, c = |f|² - r². Broadcasts."""
    b = fx * dx + fy * dy
    disc = b * b - c
    sq = np.sqrt(np.maximum(disc, 0.0))
    q = np.where(b <= 0, sq - b, -b - sq)  # the root of larger magnitude, |q| = |b| + sq: no cancellation
    r2 = np.divide(c, q, out=np.zeros(np.shape(q)), where=q != 0)  # the other root (product of roots = c)
    lo, hi = np.minimum(q, r2), np.maximum(q, r2)
    t = np.where(lo >= 0, lo, hi)
    return np.where((disc >= 0) & (t >= 0), t, np.inf)


def _t_segment(wx, wy, tn, ex, ey, dx, dy):
    """First t >= 0 where o + t·d meets segment a + s·e, s in [0, 1]; w = a - o, tn = w × e. Broadcasts."""
    den = dx * ey - dy * ex
    par = den == 0  # parallel: no hit
    inv = np.divide(1.0, den, out=np.zeros(np.shape(den)), where=~par)
    t = tn * inv
    s = (wx * dy - wy * dx) * inv
    ok = (t >= 0) & (s >= -_S_TOL) & (s <= 1 + _S_TOL) & ~par
    return np.where(ok, t, np.inf)


def _beam_pairs(start, width, full, heading, n_beams, inc):
    """Enumerate (interval id, beam k) for beams whose angle lies in [start, start + width].

    ``start, width, heading``: (P,) per interval; ``full``: (P,) bool = every
    beam.  Beam k has angle heading + k·inc.  Returns (pid, k) int arrays.
    """
    a = np.mod(start - heading, _TWO_PI)
    lo1 = np.ceil(a / inc - _BEAM_TOL)
    hi1 = np.floor((a + width) / inc + _BEAM_TOL)
    lo2 = np.ceil((a - _TWO_PI) / inc - _BEAM_TOL)
    hi2 = np.floor((a + width - _TWO_PI) / inc + _BEAM_TOL)
    lo1 = np.where(full, 0, lo1)
    hi1 = np.where(full, n_beams - 1, hi1)
    hi2 = np.where(full, -1, hi2)
    lo = np.concatenate([np.maximum(lo1, 0), np.maximum(lo2, 0)]).astype(np.int64)
    hi = np.concatenate([np.minimum(hi1, n_beams - 1), np.minimum(hi2, n_beams - 1)]).astype(np.int64)
    cnt = np.maximum(hi - lo + 1, 0)
    tot = int(cnt.sum())
    p = len(start)
    ids = np.arange(2 * p)
    ids[p:] -= p
    if tot == 0:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    pid = np.repeat(ids, cnt)
    first = np.cumsum(cnt) - cnt
    k = np.arange(tot) - np.repeat(first - lo, cnt)
    return pid, k


# --------------------------------------------------------------------------- ray caster
_CACHE: dict[int, tuple[weakref.ref, "RayCaster"]] = {}


class RayCaster:
    """A World's obstacles stacked for ray casting (circles, all polygon edges, padded grid mask).

    Build once per world (or use :meth:`of`, which caches) and pass it to
    :func:`scan` / :func:`cast_rays` in place of the World.
    """

    __slots__ = ("_world", "_cc", "_cr", "_ea", "_ee", "_neg_inv_l2", "_grid", "__weakref__")

    def __init__(self, world: World):
        if not isinstance(world, World):
            raise MapValueError(f"RayCaster needs a maps.World, got {type(world).__name__}")
        self._world = weakref.ref(world)  # weak: the id-keyed cache must not keep worlds alive
        cen, rad = world.circles
        self._cc = np.ascontiguousarray(cen, dtype=float).reshape(-1, 2)
        self._cr = np.asarray(rad, dtype=float).reshape(-1)
        polys = world.polygons
        if polys:
            a = np.concatenate([p.vertices for p in polys])
            b = np.concatenate([np.roll(p.vertices, -1, axis=0) for p in polys])
        else:
            a = b = np.zeros((0, 2))
        self._ea = np.ascontiguousarray(a)
        self._ee = np.ascontiguousarray(b - a)
        self._neg_inv_l2 = -1.0 / np.maximum((self._ee ** 2).sum(axis=1), 1e-300)  # polygons have no 0-length edge
        self._grid = None
        g = world.grid
        if g is not None:
            rows, cols = g.shape
            occ = np.zeros((rows + 2, cols + 2), bool)  # one free cell of padding all round
            occ[1:-1, 1:-1] = g.occupied()
            corner = np.asarray(g.origin, float) - 0.5 * g.resolution  # lower-left edge of cell (0, 0)
            self._grid = (occ.ravel(), rows, cols, float(g.resolution), corner)

    @classmethod
    def of(cls, world) -> "RayCaster":
        """The cached RayCaster of ``world`` (built on first use; a RayCaster is returned as is)."""
        if isinstance(world, RayCaster):
            return world
        if not isinstance(world, World):
            raise MapValueError(f"expected a maps.World or RayCaster, got {type(world).__name__}")
        key = id(world)
        hit = _CACHE.get(key)
        if hit is not None and hit[0]() is world:
            return hit[1]
        rc = cls(world)
        _CACHE[key] = (weakref.ref(world, lambda _r, k=key: _CACHE.pop(k, None)), rc)
        return rc

    @property
    def world(self) -> World | None:
        """The World this caster was built from (None once that World has been garbage-collected)."""
        return self._world()

    @property
    def n_circles(self) -> int:
        return len(self._cr)

    @property
    def n_edges(self) -> int:
        return len(self._ea)

    # ------------------------------------------------------------ general rays
    def cast(self, origins, angles, *, max_range=np.inf, agents=None, self_index=None) -> np.ndarray:
        """Distances [m] along rays from ``origins`` at world ``angles``; see :func:`cast_rays`."""
        single = np.ndim(origins) == 1 and np.ndim(angles) <= 1
        o = _origins(origins)
        ang = np.asarray(angles, dtype=float)
        if ang.ndim == 0:
            ang = ang.reshape(1)
        if ang.ndim == 1:
            ang = np.broadcast_to(ang, (len(o), ang.shape[0]))
        if ang.ndim != 2:
            raise MapValueError(f"angles must have shape (B,) or (N, B), got {np.shape(angles)}")
        if len(o) == 1 and ang.shape[0] > 1:
            o = np.broadcast_to(o, (ang.shape[0], 2))
        if ang.shape[0] != len(o):
            raise MapValueError(f"angles {ang.shape} must have one row per origin ({len(o)} origins)")
        if not np.all(np.isfinite(ang)):
            raise MapValueError("ray angles contain NaN or inf")
        rmax = _max_range(max_range)
        acen, arad = _agents(agents)
        excl = _exclusion(o, acen, arad, self_index)
        cen = np.concatenate([self._cc, acen])
        rad = np.concatenate([self._cr, arad])
        n, b = ang.shape
        dx, dy = np.cos(ang), np.sin(ang)
        out = np.full((n, b), np.inf)
        per = max(1, _CHUNK_ELEMS // max(1, b * (len(rad) + self.n_edges)))
        for s in range(0, n, per):
            sl = slice(s, s + per)
            oo, ddx, ddy = o[sl], dx[sl], dy[sl]
            best = out[sl]
            if len(rad):
                fx = (oo[:, 0:1] - cen[None, :, 0])[:, None, :]  # (n, 1, C)
                fy = (oo[:, 1:2] - cen[None, :, 1])[:, None, :]
                c = fx * fx + fy * fy - (rad * rad)[None, None, :]
                t = _t_circle(fx, fy, c, ddx[..., None], ddy[..., None])  # (n, B, C)
                if excl.any():
                    ex = np.concatenate([np.zeros((len(oo), len(self._cr)), bool), excl[sl]], axis=1)
                    t = np.where(ex[:, None, :], np.inf, t)
                best = np.minimum(best, t.min(axis=2))
            if self.n_edges:
                wx = (self._ea[None, :, 0] - oo[:, 0:1])[:, None, :]  # (n, 1, E)
                wy = (self._ea[None, :, 1] - oo[:, 1:2])[:, None, :]
                ex_, ey_ = self._ee[:, 0], self._ee[:, 1]
                tn = wx * ey_ - wy * ex_
                t = _t_segment(wx, wy, tn, ex_, ey_, ddx[..., None], ddy[..., None])
                best = np.minimum(best, t.min(axis=2))
            out[sl] = best
        if self._grid is not None:
            og = np.repeat(o, b, axis=0)
            tg = self._cast_grid(og[:, 0], og[:, 1], dx.ravel(), dy.ravel(), rmax)
            out = np.minimum(out, tg.reshape(n, b))
        out[out > rmax] = np.inf
        return out[0] if single else out

    # ------------------------------------------------------------ uniform beams (scan)
    def cast_uniform(self, origins, headings, n_beams: int, increment: float, *, max_range: float,
                     agents=None, self_index=None) -> np.ndarray:
        """(N, n_beams) distances for beams at ``headings[n] + k·increment`` (fast path of :func:`scan`).

        Only (beam, obstacle) pairs whose angular interval can contain a hit
        and obstacles within ``max_range`` are evaluated.  ``max_range`` must
        be finite.
        """
        o = _origins(origins)
        h = np.asarray(headings, dtype=float).reshape(-1)
        if h.size == 1 and len(o) > 1:
            h = np.full(len(o), h[0])
        if h.shape != (len(o),):
            raise MapValueError(f"headings must be one per origin ({len(o)}), got shape {np.shape(headings)}")
        if not np.isfinite(h).all():
            raise MapValueError("headings contain NaN or inf")
        rmax = _max_range(max_range)
        if not np.isfinite(rmax):
            raise MapValueError("cast_uniform needs a finite max_range (use cast for unbounded rays)")
        nb, inc = int(n_beams), float(increment)
        if nb < 1 or not inc > 0 or nb * inc > _TWO_PI * (1 + 1e-9):
            raise MapValueError(f"need n_beams >= 1 and 0 < increment with n_beams·increment <= 2π, got {nb}, {inc}")
        return self._uniform(o, h, nb, inc, rmax, agents, self_index)

    def _uniform(self, o, h, nb, inc, rmax, agents, self_index) -> np.ndarray:
        """cast_uniform on validated input: o (N, 2), h (N,), finite rmax."""
        n = len(o)
        ang = h[:, None] + inc * np.arange(nb)
        dxf, dyf = np.cos(ang).ravel(), np.sin(ang).ravel()
        out = np.full(n * nb, np.inf)

        # candidate intervals: circles (world + agents) first, then edges
        acen, arad = _agents(agents)
        if len(arad):
            excl = _exclusion(o, acen, arad, self_index)
            cen, rad = np.concatenate([self._cc, acen]), np.concatenate([self._cr, arad])
        else:
            cen, rad = self._cc, self._cr
        starts, widths, fulls, owners = [], [], [], []
        nc = len(rad)
        if nc:
            fx = o[:, 0:1] - cen[:, 0]  # (N, C): origin - centre
            fy = o[:, 1:2] - cen[:, 1]
            d = np.hypot(fx, fy)
            keep = d - rad <= rmax
            if len(arad):
                keep[:, len(self._cr):] &= ~excl
            cni, cci = np.nonzero(keep)
            fxk, fyk, dk, rk = fx[cni, cci], fy[cni, cci], d[cni, cci], rad[cci]
            ck = (dk - rk) * (dk + rk)
            cfull = dk <= rk
            delta = np.arcsin(rk / np.maximum(dk, rk))
            starts.append(np.arctan2(-fyk, -fxk) - delta)
            widths.append(2.0 * delta)
            fulls.append(cfull)
            owners.append(cni)
        ncp = len(starts[0]) if starts else 0
        if self.n_edges:
            ea, ee = self._ea, self._ee
            wx = ea[:, 0] - o[:, 0:1]  # (N, E): a - o
            wy = ea[:, 1] - o[:, 1:2]
            ex, ey = ee[:, 0], ee[:, 1]
            # range culling by the distance from the origin to the segment
            s = np.minimum(np.maximum((wx * ex + wy * ey) * self._neg_inv_l2, 0.0), 1.0)
            qx, qy = wx + s * ex, wy + s * ey
            eni, eei = np.nonzero(qx * qx + qy * qy <= rmax * rmax)
            wxk, wyk, exk, eyk = wx[eni, eei], wy[eni, eei], ex[eei], ey[eei]
            pa = np.arctan2(wyk, wxk)
            dphi = np.arctan2(wyk + eyk, wxk + exk) - pa
            dphi -= _TWO_PI * np.round(dphi / _TWO_PI)  # wrap to [-π, π]
            starts.append(np.where(dphi >= 0, pa, pa + dphi))
            widths.append(np.abs(dphi))
            fulls.append(np.zeros(len(eni), bool))
            owners.append(eni)
        if starts:
            own = np.concatenate(owners)
            pid, k = _beam_pairs(np.concatenate(starts), np.concatenate(widths), np.concatenate(fulls),
                                 h[own], nb, inc)
            if len(pid):
                ray = own[pid] * nb + k
                isc = pid < ncp
                rc, pc = ray[isc], pid[isc]
                tc = _t_circle(fxk[pc], fyk[pc], ck[pc], dxf[rc], dyf[rc]) if len(pc) else np.zeros(0)
                pe = pid[~isc] - ncp
                re = ray[~isc]
                if len(pe):
                    tn = wxk * eyk - wyk * exk
                    te = _t_segment(wxk[pe], wyk[pe], tn[pe], exk[pe], eyk[pe], dxf[re], dyf[re])
                else:
                    te = np.zeros(0)
                np.minimum.at(out, np.concatenate([rc, re]), np.concatenate([tc, te]))

        # ---- grid
        if self._grid is not None:
            tg = self._cast_grid(np.repeat(o[:, 0], nb), np.repeat(o[:, 1], nb), dxf, dyf, rmax)
            out = np.minimum(out, tg)
        out[out > rmax] = np.inf
        return out.reshape(n, nb)

    # ------------------------------------------------------------ grid traversal
    def _cast_grid(self, ox, oy, dx, dy, max_range: float, block: int = 24) -> np.ndarray:
        """(R,) distance to the first occupied cell entered by each ray (inf if none within max_range).

        Closed-form Amanatides–Woo: the k-th crossing of a vertical grid
        line happens at ``tx0 + k·res/|dx|`` and enters column ``ix0 +
        sx·(k+1)`` at row ``floor(y(t + ε))`` (likewise for horizontal
        lines), so a block of crossings (``block`` per axis, doubling each
        round) is evaluated for every live ray at once; rays are retired as
        soon as their hit precedes every unprocessed crossing.  The grid's
        ``yaw`` is ignored (as nav2 does).
        """
        occ, rows, cols, res, corner = self._grid
        W = cols + 2
        R = len(ox)
        out = np.full(R, np.inf)
        ux = (ox - corner[0]) / res  # origin in cell units (x = column coordinate)
        uy = (oy - corner[1]) / res
        kx, ky = dx / res, dy / res  # cell units per metre

        def slab(u, d, n):
            with np.errstate(divide="ignore", invalid="ignore"):
                t1 = -u / d
                t2 = (n - u) / d
            lo, hi = np.minimum(t1, t2), np.maximum(t1, t2)
            zero = d == 0
            inside = (u >= 0) & (u <= n)
            lo = np.where(zero, np.where(inside, -np.inf, np.inf), lo)
            hi = np.where(zero, np.where(inside, np.inf, -np.inf), hi)
            return lo, hi

        lx, hx = slab(ux, kx, cols)
        ly, hy = slab(uy, ky, rows)
        t_in = np.maximum(np.maximum(lx, ly), 0.0)
        t_out = np.minimum(np.minimum(hx, hy), max_range)
        live = np.nonzero(t_in < t_out)[0]
        if len(live) == 0:
            return out
        ux, uy, kx, ky = ux[live], uy[live], kx[live], ky[live]
        t_in, t_out = t_in[live], t_out[live]
        entering = t_in > 0
        # every cell is identified by the ray's position a hair (1e-9 cell) after the event, so a
        # ray through a lattice corner goes to the diagonal cell whatever the rounding
        eps = 1e-9 * res
        ix = np.clip(np.floor(ux + kx * (t_in + eps)), 0, cols - 1).astype(np.int64)
        iy = np.clip(np.floor(uy + ky * (t_in + eps)), 0, rows - 1).astype(np.int64)
        best = np.where(entering & occ[(iy + 1) * W + ix + 1], t_in, np.inf)

        # Crossing j (0, 1, ...) of a vertical grid line happens at t = tx0 + j·dtx and enters column
        # ix + sx·(j+1) at row floor(uy + ky·(t + eps)) = floor(ay + by·j); horizontal lines likewise.  Flat
        # padded index: (row + 1)·W + col + 1.  Crossings beyond the exit (j >= n) are masked; an axis
        # the ray is parallel to has n = 0 and dummies that index the start cell.
        fl = np.floor
        with np.errstate(divide="ignore", invalid="ignore"):
            mx, my = kx != 0, ky != 0
            dtx = np.where(mx, 1.0 / np.abs(kx), 0.0)  # metres between vertical-line crossings
            dty = np.where(my, 1.0 / np.abs(ky), 0.0)
            tx0 = np.where(mx, (ix + (kx > 0) - ux) / kx, 0.0)
            ty0 = np.where(my, (iy + (ky > 0) - uy) / ky, 0.0)
            nx = np.where(mx, fl((t_out - tx0) / np.where(mx, dtx, 1.0)) + 1, 0)
            ny = np.where(my, fl((t_out - ty0) / np.where(my, dty, 1.0)) + 1, 0)
        nx = np.maximum(nx, 0)
        ny = np.maximum(ny, 0)
        sx = np.where(kx > 0, 1.0, -1.0)
        sy = np.where(ky > 0, 1.0, -1.0)
        # vertical lines: row = floor(ay + by·j), col0 + sx·j with col0 = ix + 1 + sx (padded)
        ay = np.where(nx > 0, uy + ky * (tx0 + eps), iy + 0.5)
        by = np.where(nx > 0, ky * dtx, 0.0)
        cx0 = W + ix + 1 + np.where(nx > 0, sx, 0.0)
        # horizontal lines: col = floor(ax + bx·j), row0 + sy·j with row0 = iy + 1 + sy (padded)
        ax = np.where(ny > 0, ux + kx * (ty0 + eps), ix + 0.5)
        bx = np.where(ny > 0, kx * dty, 0.0)
        ry0 = (iy + 1 + np.where(ny > 0, sy, 0.0)) * W + 1
        sxj = np.where(nx > 0, sx, 0.0)
        syw = np.where(ny > 0, sy * W, 0.0)
        # per-ray parameters in one matrix so that retiring rays costs one gather per block
        par = np.column_stack([ay, by, cx0, sxj, nx, tx0, dtx, ax, bx, ry0, syw, ny, ty0, dty])
        idx = np.arange(len(live))
        j0 = 0
        while len(idx):
            q = par[idx].T
            jj = np.arange(j0, j0 + block, dtype=float)
            jxc = np.minimum(jj, np.maximum(q[4] - 1, 0)[:, None])  # clamp to the last real crossing
            f = (fl(q[0][:, None] + q[1][:, None] * jxc) * W + q[2][:, None] + q[3][:, None] * jxc).astype(np.intp)
            hit = occ[f] & (jj < q[4][:, None])
            j1 = hit.argmax(axis=1)
            th = np.where(hit[np.arange(len(idx)), j1], q[5] + (j0 + j1) * q[6], np.inf)
            jyc = np.minimum(jj, np.maximum(q[11] - 1, 0)[:, None])
            f = (fl(q[7][:, None] + q[8][:, None] * jyc) + q[9][:, None] + q[10][:, None] * jyc).astype(np.intp)
            hit = occ[f] & (jj < q[11][:, None])
            j1 = hit.argmax(axis=1)
            tv = np.where(hit[np.arange(len(idx)), j1], q[12] + (j0 + j1) * q[13], np.inf)
            b = np.minimum(best[idx], np.minimum(th, tv))
            best[idx] = b
            j0 += block
            # a ray is done when its best hit precedes both next unprocessed crossings (or none are left)
            nxt = np.minimum(np.where(j0 < q[4], q[5] + j0 * q[6], np.inf),
                             np.where(j0 < q[11], q[12] + j0 * q[13], np.inf))
            idx = idx[b > nxt]
            block *= 2
        out[live] = best
        return out


def _caster(world) -> RayCaster:
    return RayCaster.of(world)


# --------------------------------------------------------------------------- public functions
def cast_rays(origins, angles, world, agents=None, max_range=np.inf, *, self_index=None) -> np.ndarray:
    """Exact distances [m] along rays; ``inf`` where nothing is met within ``max_range``.

    ``origins``: (2,) or (N, 2) [m]; ``angles``: (B,) or (N, B) [rad, world
    frame] — one origin with (B,) angles gives (B,), otherwise (N, B).
    ``world``: a :class:`~maps.world.World` or its :class:`RayCaster`.
    ``agents``: optional (centres (M, 2), radii (M,)) circles; ``self_index``:
    see module doc ('Self-exclusion').  Evaluates every (ray, obstacle) pair;
    for full scans prefer :func:`scan`.
    """
    return _caster(world).cast(origins, angles, max_range=max_range, agents=agents, self_index=self_index)


def scan(pose, world, spec: LidarSpec = LidarSpec(), other_agents=None, *, self_index=None) -> np.ndarray:
    """Simulated LiDAR scan(s) [m] from ``pose`` (3,) -> (n_beams,) or ``poses`` (N, 3) -> (N, n_beams).

    Beam k of robot n points at ``θ_n + k·spec.angle_increment``.  Returns
    ``inf`` for no return: nothing within ``spec.range_max``, or a return
    closer than ``spec.range_min`` (the LDS-01 reports those as no return).
    ``other_agents`` = (centres (M, 2), radii (M,)) bodies seen as circles;
    each robot's own body is excluded (``self_index=None``: circles that
    contain the robot's position; or pass indices, see module doc).
    ``world`` may be a World or a :class:`RayCaster`.
    """
    if not isinstance(spec, LidarSpec):
        raise MapValueError(f"spec must be a LidarSpec, got {type(spec).__name__}")
    p, single = _poses(pose)
    r = _caster(world)._uniform(p[:, :2], p[:, 2], spec.n_beams, spec.angle_increment, spec.range_max,
                                other_agents, self_index)
    r[r < spec.range_min] = np.inf
    return r[0] if single else r


def scan_to_points(pose, ranges, spec: LidarSpec = LidarSpec()) -> np.ndarray:
    """(K, 2) world-frame points of the finite returns of ``ranges``.

    ``pose`` (3,) with ranges (n_beams,), or poses (N, 3) with ranges
    (N, n_beams) — the points of all scans are stacked (a merged cloud),
    robot by robot, beam order kept.
    """
    p, single = _poses(pose)
    r = np.asarray(ranges, dtype=float)
    if r.ndim == 1:
        r = r.reshape(1, -1)
    if r.shape != (len(p), spec.n_beams):
        raise MapValueError(f"ranges must have shape ({spec.n_beams},) or (N, {spec.n_beams}) matching the poses, "
                            f"got {np.shape(ranges)} for {len(p)} pose(s)")
    if np.any(np.isnan(r)) or np.any(r < 0):
        raise MapValueError("ranges must be >= 0 or inf (no return); found NaN or a negative value")
    ni, k = np.nonzero(np.isfinite(r))
    ang = p[ni, 2] + k * spec.angle_increment
    d = r[ni, k]
    return np.column_stack([p[ni, 0] + d * np.cos(ang), p[ni, 1] + d * np.sin(ang)])
