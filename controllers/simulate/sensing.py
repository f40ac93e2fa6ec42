"""What the simulated agents sense: the exact obstacle clearance (:class:`Clearance`) and the LiDAR scans
(:class:`SensingMixin`: one scan schedule serves the avoidance and the formation hooks; teammates'
returns dropped with ``lidar_ignores_team``)."""
from __future__ import annotations

import math

import numpy as np

from ..errors import ControllerValueError

__all__ = ["Clearance", "SensingMixin"]


class Clearance:
    """Exact signed distance to a world's primitives, vectorised over all circles and polygon edges at once.

    The same quantity as :meth:`maps.World.primitive_distance` (minimum over circles of
    ``|p - c| - r`` and over polygons of the edge distance, negative inside by the even-odd rule), but
    one set of array operations for every primitive instead of one call per polygon (the per-step
    collision test is then ~20× cheaper for walls).  Polygons are padded to a common vertex count by
    repeating their last vertex: a zero-length edge neither lowers the distance nor crosses a ray.
    A world with an occupancy grid falls back to :meth:`maps.World.distance`.
    """

    def __init__(self, world):
        self.world = world
        self.grid = getattr(world, "grid", None) is not None
        # bound on |d(p) - d(q)| / |p - q|: 1 for exact distances, √2 for a bilinear grid SDF (conservative)
        self.lipschitz = math.sqrt(2.0) if self.grid else 1.0
        cen, rad = world.circles
        self.cen = np.asarray(cen, dtype=float).reshape(-1, 2) @ np.array([1.0, 1j])
        self.rad = np.asarray(rad, dtype=float).reshape(-1)
        polys = [np.asarray(p.vertices, dtype=float) for p in world.polygons]
        self.n_poly = len(polys)
        if polys:
            K = max(len(v) for v in polys)
            V = np.stack([np.vstack([v, np.repeat(v[-1:], K - len(v), axis=0)]) for v in polys])  # (P, K, 2)
            a = V.reshape(-1, 2)
            b = np.roll(V, -1, axis=1).reshape(-1, 2)
            self.K = K
            self.a = a @ np.array([1.0, 1j])
            self.d = (b - a) @ np.array([1.0, 1j])
            L2 = np.abs(self.d) ** 2
            self.inv_L2 = np.where(L2 > 0, 1.0 / np.where(L2 > 0, L2, 1.0), 0.0)
            self.y0, self.y1 = a[:, 1], b[:, 1]
            self.x0 = a[:, 0]
            dy = b[:, 1] - a[:, 1]
            self.slope = np.where(dy != 0, (b[:, 0] - a[:, 0]) / np.where(dy != 0, dy, 1.0), 0.0)
            self.lo = V.min(axis=1)  # (P, 2) bounding boxes: the even-odd test only runs for points inside one
            self.hi = V.max(axis=1)

    def __call__(self, P: np.ndarray) -> np.ndarray:
        """(n,) signed distance of the complex points P (n,)."""
        if self.grid:
            return self.world.distance(np.stack((P.real, P.imag), axis=1))
        out = np.full(len(P), np.inf)
        if len(self.rad):
            out = (np.abs(P[:, None] - self.cen[None]) - self.rad[None]).min(axis=1)
        if self.n_poly:
            rel = P[:, None] - self.a[None]  # (n, E)
            t = (rel * self.d.conj()).real * self.inv_L2
            np.clip(t, 0.0, 1.0, out=t)
            dist = np.abs(rel - t * self.d).reshape(len(P), self.n_poly, self.K).min(axis=2)
            x, y = P.real[:, None], P.imag[:, None]
            if ((x >= self.lo[:, 0]) & (x <= self.hi[:, 0]) & (y >= self.lo[:, 1]) & (y <= self.hi[:, 1])).any():
                hit = ((self.y0 > y) != (self.y1 > y)) & (x < self.x0 + (y - self.y0) * self.slope)
                inside = (hit.reshape(len(P), self.n_poly, self.K).sum(axis=2) % 2) == 1
                dist = np.where(inside, -dist, dist)
            out = np.minimum(out, dist.min(axis=1))
        return out



_Clearance = Clearance  # the name tests and older code use


class SensingMixin:
    """LiDAR scheduling and casting for :class:`~controllers.simulate.loop.Simulation`.

    State (set by ``Simulation.reset``): ``_ranges`` (the last scan, (k, n_beams) or None), ``_next_scan``
    [s], ``_scan_period`` [s], ``_avoid_scans``, ``_form_points``; reads ``world``, ``lidar``, ``moving``,
    ``config``, ``t``, the 2WMR poses (``pc``, ``h``, ``poses``) and ``radius``.
    """

    def _update_scan(self) -> bool:
        """Cast new LiDAR scans when one is due (``scan_period`` of the avoidance hook, else of the formation
        hook); returns True when ``self._ranges`` was renewed this call."""
        period = self._scan_period
        if self._ranges is None or period <= 0 or self.t >= self._next_scan - 1e-12:
            self._ranges = self._scan()
            self._next_scan = self.t + period
            return True
        return False

    def _scan(self):
        if self.world is None:
            raise ControllerValueError("the avoidance hook needs LiDAR scans but the simulation has no world")
        from maps import raycast  # lazily: provided by the maps layer

        poses = self.poses
        others = (poses[:, :2].copy(), self.radius[self.m:])  # other 2WMRs' bodies (quadrotors fly above)
        if self.moving:  # and the moving discs where they are now (after the robots: self_index stays valid)
            c = np.array([d.position(self.t) for d in self.moving])
            r = np.array([d.radius for d in self.moving])
            others = (np.vstack([others[0], c]), np.concatenate([others[1], r]))
        spec = self.lidar if self.lidar is not None else raycast.LidarSpec()
        ranges = raycast.scan(poses, self.world, spec, others, self_index=np.arange(self.kg))
        if self.config.lidar_ignores_team and self.kg > 1:
            ranges = self._drop_team_returns(ranges, spec)
        return ranges

    def _drop_team_returns(self, ranges, spec):
        """``ranges`` with the returns that hit another 2WMR's body set to inf (``lidar_ignores_team``).

        Only the beams inside the angular window a teammate subtends (plus one beam) can hit it, so each
        robot tests those windows only: a return hits teammate j when its point is within j's radius."""
        kg, inc, nb = self.kg, spec.angle_increment, spec.n_beams
        ar = np.arange(kg)
        pc, h, rg = self.pc, self.h, self.radius[self.m:]
        rel = pc[None, :] - pc[:, None]  # (i, j): from robot i to robot j
        ang = np.angle(rel * h.conj()[:, None])  # bearing of j in i's frame
        kc = np.rint(ang / inc).astype(np.int64)
        with np.errstate(divide="ignore", invalid="ignore"):
            w = np.arcsin(np.clip((rg[None, :] + 1e-6) / np.abs(rel), 0.0, 1.0)) / inc
        w[ar, ar] = 0.0
        W = int(np.ceil(np.nan_to_num(w).max())) + 1
        idx = (kc[..., None] + np.arange(-W, W + 1)) % nb  # (i, j, window) beam indices
        ii = np.broadcast_to(ar[:, None, None], idx.shape)
        r = ranges[ii, idx]
        fin = np.isfinite(r)
        beams = np.exp(1j * inc * idx)
        dist = np.abs(np.where(fin, r, 0.0) * (h[:, None, None] * beams) - rel[..., None])
        hit = fin & (dist <= rg[None, :, None] + 1e-6) & (r >= self.config.lidar_team_keep_within)
        hit[ar, ar] = False
        if not hit.any():
            return ranges
        out = ranges.copy()
        out[ii[hit], idx[hit]] = np.inf
        return out
