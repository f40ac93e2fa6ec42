"""The hooks of :class:`~controllers.simulate.loop.Simulation`: the formation hook (called at the start of
every control step; its :class:`~controllers.simulate.config.FormationUpdate` applied) and the 2WMR
avoidance hook (called before the plants saturate).  Protocols: :mod:`controllers.simulate`."""
from __future__ import annotations

import math

import numpy as np

from ..errors import ControllerValueError

__all__ = ["HooksMixin"]


class HooksMixin:
    """Formation and avoidance hook calls (state: ``_Rf``, ``_fdone``, ``_fimp_since``, ``_hd``)."""

    def _formation_step(self):
        """Call the formation hook and apply its :class:`FormationUpdate` (module docstring)."""
        pts = None
        if self._form_points and self.kg and self._has_obstacles:
            if self._update_scan():
                from maps import raycast  # lazily: provided by the maps layer

                spec = self.lidar if self.lidar is not None else raycast.LidarSpec()
                pts = raycast.scan_to_points(self.poses, self._ranges, spec)
        ip = self.inv_perm
        pos = self.Z[0][ip]
        hd = self._hd
        if self.kg:
            hd[self.m:] = np.angle(self.h)
        upd = self.formation(self.t, pos, hd[ip], pts)
        if upd is None:
            return
        n, perm = self.team.n, self.perm
        if upd.offsets is not None:
            off = np.asarray(upd.offsets, dtype=float)
            if off.shape != (n, 2) or not math.isfinite(off.sum()):
                raise ControllerValueError(f"formation hook: offsets must be a finite ({n}, 2) array, got {off.shape}")
            self._D[0] = off[perm]
            if upd.offset_rates is None:
                self._D[1] = 0.0
        if upd.offset_rates is not None:
            rate = np.asarray(upd.offset_rates, dtype=float)
            if rate.shape != (n, 2) or not math.isfinite(rate.sum()):
                raise ControllerValueError(f"formation hook: offset_rates must be a finite ({n}, 2) array")
            self._D[1] = rate[perm]
        if upd.graph is not None:
            self._set_graph(upd.graph)
        if upd.reference is not None:
            p, v, a = (np.asarray(x, dtype=float) for x in upd.reference)
            if p.shape == (2,) and v.shape == (2,) and a.shape == (2,):
                R = np.zeros((4, 1, 2))
                R[0, 0], R[1, 0], R[2, 0] = p, v, a * self._inv_g
            elif p.shape == (n, 2) and v.shape == (n, 2) and a.shape == (n, 2):
                R = np.zeros((4, n, 2))
                R[0], R[1], R[2] = p[perm], v[perm], a[perm] / self.model.g
            else:
                raise ControllerValueError(f"formation hook: reference (p, v, a) must be three (2,) or three ({n}, 2) "
                                           f"arrays, got shapes {p.shape}, {v.shape}, {a.shape}")
            if not math.isfinite(R.sum()):
                raise ControllerValueError("formation hook: the reference must be finite")
            self._Rf = R
        if upd.heights is not None and self.m:
            hz = np.asarray(upd.heights, dtype=float).reshape(-1)
            if hz.shape != (n,) or not np.all(np.isfinite(hz)) or np.any(hz[perm[:self.m]] < 0):
                raise ControllerValueError(f"formation hook: heights must be ({n},) finite, quadrotors' >= 0")
            hq = hz[perm[:self.m]]
            if not np.array_equal(hq, self.zq_cmd):
                self.zq_cmd = hq
                self._alt_active = True
        self._fdone = bool(upd.done)
        if upd.impassable:
            if self._fimp_since is None:
                self._fimp_since = self.t
                self.events.append((round(self.t, 6), "impassable", ()))
        else:
            self._fimp_since = None

    def _avoid(self, goals_c):
        av = self.avoidance
        ranges = None
        if self._avoid_scans:
            self._update_scan()
            ranges = self._ranges
        goals = np.stack((goals_c.real, goals_c.imag), axis=1)
        dv, dw = av(self.t, self.poses, self.v.copy(), goals, ranges)
        dv = np.asarray(dv, dtype=float).reshape(-1)
        dw = np.asarray(dw, dtype=float).reshape(-1)
        if dv.shape != (self.kg,) or dw.shape != (self.kg,):
            raise ControllerValueError(f"avoidance must return (dv, dw) of shape ({self.kg},), got {dv.shape} and {dw.shape}")
        return dv, dw
