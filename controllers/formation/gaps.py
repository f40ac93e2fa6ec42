"""Formation shaping through gaps (SPEC §5.2, thesis Alg 5.1–5.2, (5.2)).

Pipeline, per LiDAR update (all vectorised over points):

1. **Merge** the leaders' scans into one world-frame cloud (``maps.raycast.scan_to_points``
   stacks several scans); drop returns from team members' bodies.
2. **Travel frame** at the formation centre: along-track ``a = (p - c)·u``,
   lateral ``l = (p - c)·n`` for the heading ψ (``u = (cos ψ, sin ψ)``).
3. **Obstruction**: the nearest point ahead of the leaders (``a > a_lead``,
   within ``lookahead``) inside the formation's swept corridor
   (``|l| <= width/2 + corridor_margin``, width including bodies).  The
   *obstruction line* goes through it, square to the travel (β = 0) unless
   a tilted line (|β| <= 60°) is clearly better covered by returns near it
   — an oblique wall — in which case the angle is refined by a
   least-squares fit.  The band ``0 <= ν <= band_depth`` behind the line
   (ν measured along its normal) is the obstruction.
4. **Gaps**: the band points inside the lateral window are placed at the
   lateral coordinate of their foot on the line (for β = 0 simply ``l``;
   on an oblique wall the along-wall width times cos β, the width the
   formation sees across its travel), sorted, and split wherever
   consecutive points are more than ``min_gap`` (one robot diameter plus
   clearance) apart: the pieces are obstacle *clusters*, the spaces between
   them free *intervals*.  A cluster that stops short of the window edge by
   more than ``min_gap`` leaves an open interval (the end of a wall),
   reported with an infinite bound.
5. **Isolated obstacles**: a cluster narrower than ``isolated_max_width``
   whose free intervals on *both* sides are at least the formation's width
   plus clearance is a single obstacle, not the side of a gap (thesis: left
   to the APF, only the agents it affects move).  Such clusters are
   removed and the intervals merged; if nothing is left across the corridor
   the obstacle's returns are set aside and the next obstruction farther
   ahead is examined.
6. **The gap the path uses**: the free interval containing the centre line
   (``l = 0``), else the nearest one.  Its width is W (``inf`` when open).

Scaling (5.2): with the formation's lateral centre-to-centre extent
``w_c`` and body radius r, the leader-edge scale is
``s_f = min(1, (W - clearance - 2r) / w_c)`` — SPEC's ``(W - clearance) /
width`` with the bodies kept out of the clearance — applied to the
*lateral* components of all offsets, and ``s_f**p`` to the along-track
components (Fig 5.7: width 50 %, depth behind the leaders 79 %).  The
smallest usable scale ``s_min`` is the one at which two agents come closer
than ``agent_separation``; a gap narrower than ``clearance + 2r + s_min·w_c``
(for the square: two robots plus clearance) is **impassable** — reported in
the result, not raised.

:class:`GapShaper` is the state machine around this: ``clear`` →
``shaping`` (the obstruction line frozen at detection, W re-measured on
every scan and the narrowest measurement kept) → ``expanding`` once every
leader (with ``expand_after_all``: every team member) is past the
obstruction's back by ``body_radius + pass_margin`` (SPEC: expand back once
the leaders have passed) → ``clear`` when the scale is back at 1;
``impassable`` while the only way ahead is too narrow.  Scale changes are
rate-limited by ``scale_rate`` when ``dt`` is given.

Known limits: beyond the LiDAR range a long wall looks as if it ended (an
open interval); very close to a wall, sparse oblique returns far to the
side can look like gaps (the chosen gap is the one nearest the path, and a
tracked gap is followed by its lateral position, so these rarely matter);
the corridor is straight (curved paths are approximated by the current
heading).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np

from ..errors import ControllerValueError
from .params import FormationParams
from .shapes import as_offsets, shape_offsets, travel_frame

__all__ = ["GapScan", "ShapeCommand", "GapShaper", "variable_gap_shaper", "find_gaps", "shaping_scales", "min_shaping_scale",
           "CLEAR", "SHAPING", "EXPANDING", "IMPASSABLE"]

CLEAR, SHAPING, EXPANDING, IMPASSABLE = "clear", "shaping", "expanding", "impassable"
_BAND_SLACK = 0.05   # [m] points this far in front of a tracked obstruction line still belong to it
_MAX_LOOKS = 6       # obstructions examined per scan when nearer ones turn out to be isolated obstacles
_LINE_FIT_TOL = 0.05  # [m] half-thickness of the band used to fit the obstruction line's angle
_SQUARE_PREFERENCE = 0.8  # a tilted obstruction line must hold > 1/0.8 times the square one's returns
_LINE_LOCAL = 1.0     # [m] the line fit uses returns within this distance (along the line) of the nearest one
_LINE_BIN = 0.1       # [m] bin length for the line coverage measure (single empty bins are bridged)
# [deg] candidate angles of the obstruction line from the lateral axis, smallest |angle| first
_WALL_ANGLES = np.array(sorted(np.arange(-60.0, 60.0 + 1e-9, 1.0), key=lambda x: (abs(x), x)))


def _ro(a):
    a = np.array(a, dtype=float)
    a.setflags(write=False)
    return a


def _points(points) -> np.ndarray:
    p = np.asarray(points, dtype=float)
    if p.size == 0:
        return np.zeros((0, 2))
    if p.ndim != 2 or p.shape[1] != 2:
        raise ControllerValueError(f"points must be a (K, 2) array of world-frame [x, y], got shape {p.shape}")
    if not np.all(np.isfinite(p)):
        raise ControllerValueError("points must be finite (drop inf returns first, e.g. with maps.raycast.scan_to_points)")
    return p


def _point(name, v) -> np.ndarray:
    a = np.asarray(v, dtype=float)
    if a.shape != (2,) or not np.all(np.isfinite(a)):
        raise ControllerValueError(f"{name} must be a finite [x, y] point, got {v!r}")
    return a


@dataclass(frozen=True, kw_only=True)
class GapScan:
    """What one scan says about the way ahead (all lateral values in the travel frame of the scan)."""

    obstructed: bool
    """True when something that is not an isolated obstacle lies across the swept corridor."""
    distance: float
    """[m] along-track distance from the frame origin to the obstruction line at the chosen gap's lateral
    centre (at the centre line when no gap is chosen; inf when not obstructed)."""
    clusters: np.ndarray
    """[m] (c, 2) lateral extents [lo, hi] of the obstacle clusters on the obstruction line."""
    isolated: np.ndarray
    """[m] (k, 2) clusters treated as isolated obstacles (left to the APF)."""
    intervals: np.ndarray
    """[m] (g, 2) free lateral intervals [lo, hi] (±inf where a wall ends inside the window)."""
    chosen: int
    """Index into ``intervals`` of the gap the path uses (-1: none)."""
    width: float
    """[m] W, the width of the chosen interval (inf when open or not obstructed, 0 when no interval exists)."""
    lateral_centre: float
    """[m] lateral coordinate of the chosen gap's middle (for a half-open interval: a formation half-width
    plus clearance beyond its finite edge; 0 when not obstructed)."""
    depth: float
    """[m] depth of the obstruction behind its front line at the chosen gap's edges (wall thickness seen)."""
    wall_angle: float
    """[rad] angle of the obstruction line from the lateral axis (0: square to the direction of travel)."""
    origin: np.ndarray
    """[m] world-frame origin of the travel frame."""
    heading: float
    """[rad] heading of the travel frame."""

    @property
    def gap_centre(self) -> np.ndarray | None:
        """[m] world point at the middle of the chosen gap on the obstruction front (None when not obstructed)."""
        if not self.obstructed or self.chosen < 0:
            return None
        u, n = travel_frame(self.heading)
        return self.origin + self.distance * u + self.lateral_centre * n


def _clusters(l_sorted: np.ndarray, min_gap: float) -> np.ndarray:
    if len(l_sorted) == 0:
        return np.zeros((0, 2))
    br = np.flatnonzero(np.diff(l_sorted) > min_gap)
    lo = np.concatenate([[l_sorted[0]], l_sorted[br + 1]])
    hi = np.concatenate([l_sorted[br], [l_sorted[-1]]])
    return np.column_stack([lo, hi])


def _intervals(cl: np.ndarray, window_lo: float, window_hi: float, min_gap: float) -> np.ndarray:
    """Free intervals between clusters; open (±inf) where a cluster stops short of the window edge."""
    if len(cl) == 0:
        return np.array([[-np.inf, np.inf]])
    iv = np.column_stack([cl[:-1, 1], cl[1:, 0]])
    parts = []
    if cl[0, 0] - window_lo > min_gap:
        parts.append([[-np.inf, cl[0, 0]]])
    parts.append(iv)
    if window_hi - cl[-1, 1] > min_gap:
        parts.append([[cl[-1, 1], np.inf]])
    return np.concatenate(parts).reshape(-1, 2)


def _line_coords(a, l, a0, l0, beta):
    """(ν, l') of points: ν = distance behind the line through (a0, l0) at angle β from the lateral axis,
    l' = lateral coordinate of the point's foot on that line (lateral-equivalent position along the wall)."""
    cb, sb = math.cos(beta), math.sin(beta)
    da, dl = a - a0, l - l0
    nu = da * cb + dl * sb
    lp = l0 + (dl * cb - da * sb) * cb
    return nu, lp


def _run_cover(s: np.ndarray, inl: np.ndarray) -> np.ndarray:
    """Per row: length (in ``_LINE_BIN`` bins) of the run of occupied bins around s = 0, single empty bins
    bridged (sparse far returns), for along-line coordinates ``s`` (R, K) of the inliers ``inl``."""
    nb = 2 * int(round(_LINE_LOCAL / _LINE_BIN)) + 1
    piv = nb // 2
    bins = np.clip(np.floor(s / _LINE_BIN + 0.5).astype(np.int64) + piv, 0, nb - 1)
    occ = np.zeros((s.shape[0], nb), dtype=bool)
    rows = np.broadcast_to(np.arange(s.shape[0])[:, None], bins.shape)
    occ[rows[inl], bins[inl]] = True
    occ[:, piv] = True  # the pivot is a return
    filled = occ.copy()
    filled[:, 1:-1] |= occ[:, :-2] & occ[:, 2:]
    idx = np.arange(nb)[None, :]
    left = np.where(~filled & (idx < piv), idx, -1).max(axis=1) + 1
    right = np.where(~filled & (idx > piv), idx, nb).min(axis=1) - 1
    return right - left + 1


def _fit_wall_line(a, l, a0, l0) -> tuple[float, float, float]:
    """The obstruction line through its nearest point (a0, l0): ``(a_pivot, l_pivot, β)``.

    For every grid angle, measure the length of the line through (a0, l0)
    covered *contiguously from the pivot* by returns within a thin band
    (:func:`_run_cover`; within ``_LINE_LOCAL``): returns of other obstacles
    that happen to lie on a tilted line are not contiguous with the pivot,
    and lengths, unlike counts, do not favour lines through the crowd of
    returns near a scanner.  The longest wins — but 0 (square to the travel)
    unless a tilted run is clearly longer (1/0.8 times; an arc fits many
    angles about equally).  A total-least-squares refit through the
    winner's returns removes the grid step, which would otherwise tilt a long
    oblique wall out of the band at its far ends.
    """
    near = (a - a0) ** 2 + (l - l0) ** 2 <= (_LINE_LOCAL + _LINE_FIT_TOL) ** 2  # only these can be inliers
    a, l = a[near], l[near]
    ang = np.radians(_WALL_ANGLES)
    cb, sb = np.cos(ang)[:, None], np.sin(ang)[:, None]
    da, dl = (a - a0)[None, :], (l - l0)[None, :]
    nu = da * cb + dl * sb
    s = dl * cb - da * sb  # along the line, 0 at the pivot
    inl = (np.abs(nu) <= _LINE_FIT_TOL) & (np.abs(s) <= _LINE_LOCAL)
    support = _run_cover(s, inl)
    best = int(np.argmax(support))
    if support[0] >= _SQUARE_PREFERENCE * support[best]:  # _WALL_ANGLES[0] == 0
        best = 0
    beta = float(ang[best])
    if best == 0 or inl[best].sum() < 3:  # square to the travel: exactly (a refit would pick up corner returns)
        return a0, l0, beta

    def band(pa, pl, b):
        nu1, lp1 = _line_coords(a, l, pa, pl, b)
        s1 = (lp1 - pl) / math.cos(b)
        m1 = (np.abs(nu1) <= _LINE_FIT_TOL) & (np.abs(s1) <= _LINE_LOCAL)
        return m1, int(_run_cover(s1[None, :], m1[None, :])[0])

    pa, pl, b = a0, l0, beta
    m, cover0 = band(pa, pl, b)
    for _ in range(3):  # refit the line through its inliers, then re-select them (removes the grid step)
        qa, ql = a[m].mean(), l[m].mean()
        _, v = np.linalg.eigh(np.cov(np.vstack([a[m] - qa, l[m] - ql])))
        d = v[:, 1] if v[1, 1] >= 0 else -v[:, 1]  # principal direction (d_a, d_l) = (-sin β, cos β)
        nb_ = math.atan2(-d[0], d[1])
        if abs(nb_) >= math.radians(_WALL_ANGLES.max()) + 1e-9:
            break
        m2, cover = band(qa, ql, nb_)
        if cover < cover0 or m2.sum() < 3:
            break
        pa, pl, b, m, cover0 = float(qa), float(ql), float(nb_), m2, cover
    return pa, pl, b


def _examine_band(nu, lp, band_depth, centre_l, half_width, p: FormationParams, side_required, min_gap: float,
                  slack: float = 0.0):
    """Clusters / intervals of the band 0 <= ν <= band_depth (lateral window centred on ``centre_l``)."""
    inb = (nu >= -slack) & (nu <= band_depth) & (np.abs(lp - centre_l) <= p.lateral_window)
    order = np.argsort(lp[inb])
    lb = lp[inb][order]
    ab = nu[inb][order]
    win_lo, win_hi = centre_l - p.lateral_window, centre_l + p.lateral_window
    cl = _clusters(lb, min_gap)
    iv = _intervals(cl, win_lo, win_hi, min_gap)
    # isolated obstacles: narrow cluster with room for the whole formation on both sides
    iso = np.zeros(len(cl), dtype=bool)
    if len(cl):
        # neighbour intervals: left of cluster k ends at cl[k,0]; right starts at cl[k,1]
        left_match = iv[:, 1][None, :] == cl[:, 0][:, None]
        right_match = iv[:, 0][None, :] == cl[:, 1][:, None]
        widths = iv[:, 1] - iv[:, 0]
        w_left = np.where(left_match, widths[None, :], -np.inf).max(axis=1, initial=-np.inf)
        w_right = np.where(right_match, widths[None, :], -np.inf).max(axis=1, initial=-np.inf)
        iso = ((cl[:, 1] - cl[:, 0]) <= p.isolated_max_width) & (w_left >= side_required) & (w_right >= side_required)
    kept = cl[~iso]
    iv = _intervals(kept, win_lo, win_hi, min_gap) if iso.any() else iv
    across = bool(np.any((kept[:, 1] >= centre_l - half_width) & (kept[:, 0] <= centre_l + half_width))) if len(kept) else False
    return kept, cl[iso], iv, across, lb, ab


def _choose(iv: np.ndarray, target_l: float) -> int:
    if len(iv) == 0:
        return -1
    dist = np.maximum(0.0, np.maximum(iv[:, 0] - target_l, target_l - iv[:, 1]))
    return int(np.argmin(dist))  # ties: the first (lower lateral), deterministic


def find_gaps(points, origin, heading: float, *, formation_width: float, params: FormationParams = FormationParams(),
              a_min: float = 0.0, distance: float | None = None, wall_angle: float | None = None,
              target_lateral: float = 0.0, min_gap: float | None = None) -> GapScan:
    """Detect the obstruction ahead and the free intervals in it (module docstring, steps 2–6).

    ``points`` (K, 2) world-frame returns; ``origin`` (2,) frame origin (the
    formation centre); ``heading`` [rad] direction of travel;
    ``formation_width`` [m] the formation's width *including bodies*
    perpendicular to the heading; ``a_min`` [m] along-track coordinate
    beyond which obstructions are looked for (the leaders' front);
    ``distance`` [m]: examine the obstruction line crossing the centre line
    at this along-track distance instead of detecting it (tracking a known
    obstruction), at ``wall_angle`` [rad] from the lateral axis (default 0;
    when detecting, ``None`` fits the angle); ``target_lateral`` [m]:
    lateral coordinate the chosen gap should be nearest to (0 = the centre
    line; a tracked gap's centre when tracking); ``min_gap`` [m]: narrowest
    free interval that counts as a gap (default ``params.min_gap``, one
    robot plus clearance).

    Lateral positions on an oblique obstruction line are the lateral
    coordinates of the points' feet on the line, so widths are what the
    formation sees across its direction of travel (the along-wall width
    times cos β).
    """
    P = _points(points)
    o = _point("origin", origin)
    h = float(heading)
    if not math.isfinite(h):
        raise ControllerValueError(f"heading must be finite, got {heading!r}")
    fw = float(formation_width)
    if not (math.isfinite(fw) and fw > 0):
        raise ControllerValueError(f"formation_width must be a positive number of metres, got {formation_width!r}")
    if wall_angle is not None and not (math.isfinite(float(wall_angle)) and abs(float(wall_angle)) < math.pi / 2 - 1e-3):
        raise ControllerValueError(f"wall_angle must be a finite angle in (-π/2, π/2), got {wall_angle!r}")
    p = params
    u, n = travel_frame(h)
    rel = P - o
    a, l = rel @ u, rel @ n
    half = 0.5 * fw + p.corridor_margin
    side_required = fw + p.clearance
    mg = p.min_gap if min_gap is None else float(min_gap)
    if not (math.isfinite(mg) and mg > 0):
        raise ControllerValueError(f"min_gap must be a positive number of metres, got {min_gap!r}")
    empty = np.zeros((0, 2))

    def result(obstructed, a0, l0, beta, kept, iso, iv, chosen, lb, ab):
        def a_at(lat):  # along-track coordinate of the obstruction line at lateral ``lat``
            return a0 - (lat - l0) * math.tan(beta)

        base = dict(clusters=_ro(kept), isolated=_ro(iso), intervals=_ro(iv), wall_angle=float(beta), origin=_ro(o),
                    heading=h)
        if not obstructed:
            return GapScan(obstructed=False, distance=math.inf if distance is None else float(a_at(0.0)), chosen=-1,
                           width=math.inf, lateral_centre=0.0, depth=0.0, **base)
        if chosen < 0:
            return GapScan(obstructed=True, distance=float(a_at(0.0)), chosen=-1, width=0.0, lateral_centre=0.0,
                           depth=0.0, **base)
        lo, hi = iv[chosen]
        W = float(hi - lo)
        if math.isfinite(lo) and math.isfinite(hi):
            lc = 0.5 * (lo + hi)
        elif math.isfinite(lo):
            lc = lo + 0.5 * fw + p.clearance
        elif math.isfinite(hi):
            lc = hi - 0.5 * fw - p.clearance
        else:
            lc = 0.0
        near_edge = np.zeros(len(lb), dtype=bool)
        for e in (lo, hi):
            if math.isfinite(e):
                near_edge |= np.abs(lb - e) <= mg
        depth = float(ab[near_edge].max()) if near_edge.any() else 0.0
        return GapScan(obstructed=True, distance=float(a_at(lc)), chosen=chosen, width=W, lateral_centre=float(lc),
                       depth=max(0.0, depth), **base)

    if distance is not None:
        a0, l0 = float(distance), 0.0
        beta = 0.0 if wall_angle is None else float(wall_angle)
        nu, lp = _line_coords(a, l, a0, l0, beta)
        kept, iso, iv, across, lb, ab = _examine_band(nu, lp, p.band_depth, target_lateral, half, p, side_required,
                                                      mg, slack=_BAND_SLACK)
        if len(kept) == 0:
            return result(False, a0, l0, beta, kept, iso, iv, -1, lb, ab)
        return result(True, a0, l0, beta, kept, iso, iv, _choose(iv, target_lateral), lb, ab)

    start = float(a_min)
    iso_all = [empty]
    gone = np.zeros(len(a), dtype=bool)  # returns of obstacles already judged isolated
    for _ in range(_MAX_LOOKS):
        corr = ~gone & (a > start) & (a <= float(a_min) + p.lookahead) & (np.abs(l - target_lateral) <= half)
        if not corr.any():
            break
        k = np.flatnonzero(corr)[np.argmin(a[corr])]
        a0, l0 = float(a[k]), float(l[k])
        # the line's fit and band use every return: an oblique wall continues behind the leaders' front
        if wall_angle is None:
            a0, l0, beta = _fit_wall_line(a[~gone], l[~gone], a0, l0)
        else:
            beta = float(wall_angle)
        nu, lp = _line_coords(a, l, a0, l0, beta)
        nu = np.where(gone, -np.inf, nu)
        kept, iso, iv, across, lb, ab = _examine_band(nu, lp, p.band_depth, target_lateral, half, p, side_required, mg,
                                                      slack=_BAND_SLACK)
        iso_all.append(iso)
        if across:
            return result(True, a0, l0, beta, kept, np.concatenate(iso_all), iv, _choose(iv, target_lateral), lb, ab)
        # drop the isolated obstacles' returns (their whole body: they are narrow, so no deeper than wide)
        before = gone.sum()
        for lo, hi in iso:
            gone |= (lp >= lo - _BAND_SLACK) & (lp <= hi + _BAND_SLACK) & (nu >= -_BAND_SLACK) & \
                (nu <= p.band_depth + p.isolated_max_width)
        if gone.sum() == before:
            start = a0 + p.band_depth
    return result(False, math.inf, 0.0, 0.0, empty, np.concatenate(iso_all), np.array([[-np.inf, np.inf]]), -1,
                  np.zeros(0), np.zeros(0))


def min_shaping_scale(offsets, heading: float, params: FormationParams = FormationParams()) -> float:
    """Smallest leader-edge scale s in (0, 1] at which no two agents of the shaped formation
    (lateral × s, along-track × s**p) are closer than ``params.separation`` (bisection over all pairs).

    Returns 1 when the unscaled formation already violates the separation.
    """
    P = as_offsets(offsets)
    if len(P) < 2:
        return 0.0
    u, n = travel_frame(float(heading))
    i, j = np.triu_indices(len(P), 1)
    dl = np.abs((P[i] - P[j]) @ n)
    da = np.abs((P[i] - P[j]) @ u)
    sep = params.separation
    pe = params.p

    def dist(s):
        return np.hypot(s * dl, s ** pe * da)

    if np.any(dist(np.ones(1)) < sep):
        return 1.0
    lo = np.zeros(len(dl))
    hi = np.ones(len(dl))
    for _ in range(60):  # dist(s) is increasing in s for every pair: bisection, all pairs at once
        mid = 0.5 * (lo + hi)
        ok = dist(mid) >= sep
        hi = np.where(ok, mid, hi)
        lo = np.where(ok, lo, mid)
    return float(hi.max())


def shaping_scales(W: float, lateral_extent: float, params: FormationParams = FormationParams()) -> tuple[float, float]:
    """``(s_f, s_f**p)`` for a passage of width ``W`` [m] and the formation's lateral centre-to-centre
    extent ``lateral_extent`` [m]: ``s_f = clip((W - clearance - 2·body_radius)/lateral_extent, 0, 1)``."""
    W = float(W)
    if math.isnan(W) or W < 0:
        raise ControllerValueError(f"W must be a width >= 0 m (inf for no constraint), got {W}")
    w = float(lateral_extent)
    if w <= 0 or not math.isfinite(W):
        return 1.0, 1.0
    s = min(1.0, max(0.0, (W - params.clearance - 2.0 * params.body_radius) / w))
    return s, s ** params.p


@dataclass(frozen=True, kw_only=True)
class ShapeCommand:
    """What the formation should do now (output of :meth:`GapShaper.update`)."""

    scale_leader: float
    """[1] s_f, scale of the lateral offset components (the leader–leader edge), rate-limited; 1 = nominal."""
    scale_other: float
    """[1] s_f**p, scale of the along-track offset components (the other edges)."""
    W: float
    """[m] width of the passage the path uses (inf when nothing constrains the formation)."""
    state: str
    """``clear`` | ``shaping`` | ``expanding`` | ``impassable``."""
    impassable: bool
    """True when the passage ahead is narrower than the formation can shrink to (SPEC: report it)."""
    heading: float
    """[rad] travel heading the scales refer to (frozen at detection while shaping)."""
    target_scale: float
    """[1] the s_f the rate limiter is moving towards."""
    gap_centre: np.ndarray | None = None
    """[m] world point at the middle of the gap being passed (None when none): an aim point for the VL."""

    def apply(self, offsets) -> np.ndarray:
        """The shaped offsets (n, 2): lateral × scale_leader, along-track × scale_other in this heading's frame."""
        return shape_offsets(offsets, self.heading, self.scale_leader, self.scale_other)


class GapShaper:
    """State machine for shaping through gaps (SPEC §5.2); see the module docstring.

    Parameters
    ----------
    offsets : (n, 2) nominal desired offsets (the unshaped formation).
    leaders : indices (or bool mask) of the current leaders.
    params : :class:`FormationParams`.
    required_width : [m] passage width below which the shaper engages; default the formation's width
        (bodies included) plus clearance.  Give ``M_1`` when the continuously variable formation consumes
        ``W`` (its scales are then ignored; see :func:`variable_gap_shaper`).
    impassable_width : [m] passages narrower than this are impassable; default from shrinking the formation
        (:func:`min_shaping_scale`).  Give ``M_n`` for the continuously variable formation.
    """

    def __init__(self, offsets, leaders, params: FormationParams = FormationParams(), *,
                 required_width: float | None = None, impassable_width: float | None = None):
        if not isinstance(params, FormationParams):
            raise ControllerValueError(f"params must be a FormationParams, got {type(params).__name__}")
        self.params = params
        self._required = None
        if required_width is not None:
            r = float(required_width)
            if not (math.isfinite(r) and r > 0):
                raise ControllerValueError(f"required_width must be a positive number of metres, got {required_width!r}")
            self._required = r
        self._impassable = None
        if impassable_width is not None:
            r = float(impassable_width)
            if not (math.isfinite(r) and r >= 0):
                raise ControllerValueError(f"impassable_width must be a number of metres >= 0, got {impassable_width!r}")
            self._impassable = r
        # a passage the formation could use must count as a gap: with a variable formation that is M_n; 10 %
        # below it so that a passage of exactly M_n, which the LiDAR may see a little narrower, still splits
        self._min_gap = params.min_gap if self._impassable is None else \
            min(params.min_gap, max(0.9 * self._impassable, 1e-3))
        self.reset(offsets, leaders)

    # ------------------------------------------------------------------ state
    def reset(self, offsets=None, leaders=None) -> None:
        """Forget any tracked gap and return to the nominal formation (call at each goal / leader change)."""
        if offsets is not None:
            self.offsets = as_offsets(offsets)
        n = len(self.offsets)
        if leaders is not None:
            L = np.asarray(leaders)
            if L.dtype == bool:
                if L.shape != (n,):
                    raise ControllerValueError(f"a leader mask needs {n} entries, got shape {L.shape}")
                L = np.flatnonzero(L)
            L = L.reshape(-1)
            if L.size == 0 or not np.issubdtype(L.dtype, np.integer) or L.min() < 0 or L.max() >= n:
                raise ControllerValueError(f"leaders must be a non-empty set of indices in 0..{n - 1}, got {L.tolist()}")
            self.leaders = np.unique(L)
        self.state = CLEAR
        self.scale = 1.0
        self.target = 1.0
        self.W = math.inf
        self.last_scan: GapScan | None = None
        self._heading = 0.0  # [rad] heading the current scales refer to
        self._track = None  # (line point at l = 0, heading, wall angle, lateral centre, depth)

    def set_offsets(self, offsets) -> None:
        """Replace the nominal offsets without forgetting a tracked gap (e.g. offsets rotating with a
        circular reference, ``rotate_with_reference``); same number of agents."""
        off = as_offsets(offsets)
        if off.shape != self.offsets.shape:
            raise ControllerValueError(f"offsets must keep the shape {self.offsets.shape}, got {off.shape}")
        self.offsets = off

    # ------------------------------------------------------------------ helpers
    def _geometry(self, heading: float):
        u, n = travel_frame(heading)
        lat = self.offsets @ n
        w_c = float(lat.max() - lat.min())
        width = w_c + 2.0 * self.params.body_radius
        need = width + self.params.clearance if self._required is None else self._required
        return w_c, width, need

    def _target_for(self, W: float, heading: float, w_c: float, need: float) -> tuple[float, bool, bool]:
        """``(target scale, impassable, engaged)`` for a passage of width W (engaged: W < need)."""
        if not W < need:
            return 1.0, False, False
        p = self.params
        if self._impassable is not None:
            w_min = self._impassable
        else:
            s_min = min_shaping_scale(self.offsets, heading, p) if w_c > 0 else 1.0
            w_min = p.clearance + 2.0 * p.body_radius + s_min * w_c
        if W < w_min * (1.0 - 1e-9):  # float noise of a measured width is not 'narrower'
            return 1.0, True, False
        s, _ = shaping_scales(W, w_c, p) if w_c > 0 else (1.0, 1.0)
        return s, False, True

    # ------------------------------------------------------------------ update
    def update(self, points, centre, heading: float, leader_positions, *, dt: float | None = None,
               team_positions=None) -> ShapeCommand:
        """Process one merged scan; returns the :class:`ShapeCommand` to apply now.

        ``points`` (K, 2) world-frame LiDAR returns of (at least) the leaders;
        ``centre`` (2,) formation centre (or its estimate); ``heading`` [rad]
        direction of travel (towards the goal / along the VL velocity);
        ``leader_positions`` (L, 2) actual leader positions; ``dt`` [s] time
        since the previous update (None: no rate limit); ``team_positions``
        (M, 2): returns within ``body_radius + team_exclusion`` of these are
        dropped (the team's own bodies).
        """
        p = self.params
        P = _points(points)
        c = _point("centre", centre)
        h = float(heading)
        if not math.isfinite(h):
            raise ControllerValueError(f"heading must be finite, got {heading!r}")
        LP = np.asarray(leader_positions, dtype=float).reshape(-1, 2)
        if len(LP) == 0 or not np.all(np.isfinite(LP)):
            raise ControllerValueError("leader_positions must be a non-empty finite (L, 2) array")
        T = None if team_positions is None else np.asarray(team_positions, dtype=float).reshape(-1, 2)
        if T is not None and not np.all(np.isfinite(T)):
            raise ControllerValueError("team_positions must be a finite (M, 2) array")
        if T is not None and len(P):
            if len(T):
                d2 = ((P[:, None, :] - T[None, :, :]) ** 2).sum(-1).min(axis=1)
                P = P[d2 > (p.body_radius + p.team_exclusion) ** 2]

        if self.state == SHAPING and self._track is not None:
            o, th, beta, lc, depth = self._track
            w_c, width, need = self._geometry(th)
            scan = find_gaps(P, o, th, formation_width=width, params=p, distance=0.0, wall_angle=beta,
                             target_lateral=lc, min_gap=self._min_gap)
            self.last_scan = scan
            if scan.obstructed and scan.chosen >= 0 and math.isfinite(scan.width):
                # a gap does not widen as it is approached: missing returns (sparse beams, occlusion,
                # points dropped near team members) only make it look wider, so keep the narrowest
                self.W = min(self.W, scan.width)
                self._track = (o, th, beta, scan.lateral_centre, max(depth, scan.depth))
            u, nl = travel_frame(th)
            who = T if (p.expand_after_all and T is not None and len(T)) else LP
            rel = who - o
            past = float((rel @ u * math.cos(beta) + rel @ nl * math.sin(beta)).min())  # distance behind the line
            if past > self._track[4] + p.body_radius + p.pass_margin:
                self.state, self.target, self.W, self._track = EXPANDING, 1.0, math.inf, None
            else:
                self.target, imp, _ = self._target_for(self.W, th, w_c, need)
                if imp:
                    self.state, self.target, self._track = IMPASSABLE, 1.0, None
        else:
            w_c, width, need = self._geometry(h)
            u, _ = travel_frame(h)
            a_lead = float(((LP - c) @ u).min())
            scan = find_gaps(P, c, h, formation_width=width, params=p, a_min=a_lead, min_gap=self._min_gap)
            self.last_scan = scan
            W = scan.width if scan.obstructed else math.inf
            target, imp, engaged = self._target_for(W, h, w_c, need)
            self.W = W
            if imp:
                self.state, self.target = IMPASSABLE, 1.0
            elif engaged:
                self.state, self.target = SHAPING, target
                a_line0 = scan.distance + scan.lateral_centre * math.tan(scan.wall_angle)  # the line at l = 0
                self._track = (c + a_line0 * u, h, scan.wall_angle, scan.lateral_centre, scan.depth)
                self._heading = h
            else:
                self.target = 1.0
                if self.state != EXPANDING:
                    self.state = CLEAR
            if self.state in (CLEAR, IMPASSABLE):
                self._heading = h
        # rate limit (the scale moves towards the target at <= scale_rate)
        if dt is None or not math.isfinite(p.scale_rate):
            self.scale = self.target
        else:
            step = float(dt)
            if not (math.isfinite(step) and step >= 0):
                raise ControllerValueError(f"dt must be a finite time >= 0 s, got {dt!r}")
            self.scale += float(np.clip(self.target - self.scale, -p.scale_rate * step, p.scale_rate * step))
        if self.state == EXPANDING and self.scale >= 1.0 - 1e-12:
            self.scale, self.state = 1.0, CLEAR
        if self.state == CLEAR and self.scale < 1.0:  # a wide gap ahead while still narrow: keep expanding
            self.state = EXPANDING
        cmd_heading = self._heading
        gap_c = None
        if self.state == SHAPING and self._track is not None:
            o, th, beta, lc, _ = self._track
            u, nl = travel_frame(th)
            gap_c = o - lc * math.tan(beta) * u + lc * nl
        return ShapeCommand(scale_leader=self.scale, scale_other=self.scale ** p.p, W=self.W, state=self.state,
                            impassable=self.state == IMPASSABLE, heading=cmd_heading, target_scale=self.target,
                            gap_centre=None if gap_c is None else _ro(gap_c))


def variable_gap_shaper(formation_set, leaders, params: FormationParams = FormationParams(), *,
                        expand_after_all: bool = True) -> GapShaper:
    """A :class:`GapShaper` that measures W for a :class:`~controllers.formation.VariableFormation`.

    It watches the widest formation's corridor, engages below ``M_1``,
    tracks the gap until the leaders are through (so W stays finite while
    the team is in it) and reports impassable below ``M_n``; feed its
    ``ShapeCommand.W`` to ``VariableFormation.update(W, dt)`` and ignore its
    scales.  By default W stays finite until *every* team member
    (``team_positions``) is through: a column is mostly behind its leaders,
    so widening once the leaders are out would push the rest into the gap's
    sides (SPEC §6 does not say when to widen; ``expand_after_all=False``
    gives Chapter 5's leader rule).
    """
    params = replace(params, expand_after_all=bool(expand_after_all))
    return GapShaper(formation_set.shapes[0].offsets, leaders, params,
                     required_width=float(formation_set.min_widths[0]),
                     impassable_width=float(formation_set.min_widths[-1]))
