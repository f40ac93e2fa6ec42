"""Recording of :class:`~controllers.simulate.loop.Simulation` runs and the :class:`SimResult` built from it.

Only the state is stored per step (communicated state, quadrotor commands and heights, 2WMR poses and raw
commands, and with a formation hook or per-agent goals the reference rows, offsets, graph index and
commanded heights); local errors and sliding variables are recomputed afterwards, batched over time, with
the same law functions the loop used.
"""
from __future__ import annotations

import math

import numpy as np

from ..metrics import Metrics, convergence_time, path_lengths, rms_after, team_error
from ..sliding_mode import ground_tsmc_complex, quad_smc, quad_tsmc
from .result import SimResult

__all__ = ["RecorderMixin"]


class RecorderMixin:
    """Recording buffers (``rec_n``, ``_rt``, ``_rZ``, ...), the derived recordings and the result."""

    def _alloc_recording(self):
        T = self.n_steps // self.config.record_every + 2
        n, m, kg = self.team.n, self.m, self.kg
        self.rec_n = 0
        self._rt = np.zeros(T)
        self._rZ = np.zeros((T, 4, n, 2))  # communicated state (layout of Z)
        self._ru = np.zeros((T, m, 2))
        self._rz = np.zeros((T, m))
        self._rp = np.zeros((T, kg), dtype=complex)
        self._rh = np.zeros((T, kg), dtype=complex)
        self._rvw = np.zeros((T, kg, 2))  # 2WMR commands before saturation (incl. avoidance)
        hook = self.formation is not None
        self._rR = np.zeros((T, 4, n, 2)) if (self._any_goals or hook) else None
        self._rZn = np.zeros((T, 4, n, 2)) if (self.noise is not None and self.noise.active) else None
        self._rD = np.zeros((T, 2, n, 2)) if hook else None  # offsets and their rates
        self._rG = np.zeros(T, dtype=np.int64) if hook else None  # index of the active graph
        self._rH = np.zeros((T, m)) if hook else None  # commanded heights

    def _record(self, Zs, vc, wc, R):
        """Record the state at t_k with the command applied over [t_k, t_k+1): ``Zs`` the communicated state
        the controllers saw (noisy or ``self.Z``), ``vc, wc`` the 2WMR commands before saturation, ``R`` the
        reference rows of this step."""
        j = self.rec_n
        self._rt[j] = self.t
        self._rZ[j] = self.Z
        if self._rZn is not None:
            self._rZn[j] = Zs
        if self.m:
            self._ru[j] = self.uq
            self._rz[j] = self.zq
        if self.kg:
            self._rp[j] = self.pc
            self._rh[j] = self.h
            self._rvw[j, :, 0] = vc
            self._rvw[j, :, 1] = wc
        if self._rR is not None:
            self._rR[j] = R
            if self._rD is not None:
                self._rD[j] = self._D[0:2]
                self._rG[j] = self._gi
                self._rH[j] = self.zq_cmd
        self.rec_n = j + 1

    def _record_final(self):
        """Record the state at t_end (the last command is repeated)."""
        j = self.rec_n
        self._rt[j] = self.t
        self._rZ[j] = self.Z
        if self.m:
            self._ru[j] = self.uq
            self._rz[j] = self.zq
        if self.kg:
            self._rp[j] = self.pc
            self._rh[j] = self.h
            self._rvw[j, :, 0] = self.v
            self._rvw[j, :, 1] = self.w
        if self._rR is not None:
            self._rR[j] = self._rows(min(self.k, self.n_steps))
        if self._rD is not None:
            self._rD[j] = self._D[0:2]
            self._rG[j] = self._gi
            self._rH[j] = self.zq_cmd
        if self._rZn is not None:
            self._rZn[j] = self.Z
        self.rec_n = j + 1

    def recordings(self) -> dict:
        """The recorded arrays (team order), as in :class:`SimResult`.

        Only the state is stored per step; local errors and sliding variables
        are recomputed here, batched over time, with the same law functions
        the loop used (so they are the values the controller acted on).
        """
        T, m, kg, n = self.rec_n, self.m, self.kg, self.team.n
        ctrl, model = self.controller, self.model
        to8 = lambda a: a.transpose(0, 2, 1, 3).reshape(a.shape[0], a.shape[2], 8)  # noqa: E731  (T, n, 8)
        Z = to8(self._rZ[:T])  # true state, columns [p, v, θ_eq, u]
        Zs = Z if self._rZn is None else to8(self._rZn[:T])  # what the controllers saw
        times = self._rt[:T].copy()
        if self._rR is not None:
            R = to8(self._rR[:T])
        else:
            idx = np.minimum(np.rint(times / self.config.dt).astype(int), self.n_steps)
            R = self._R[idx][:, None, :]
        if self._rD is None:  # one graph and constant offsets: broadcast
            MA, bcol, invg, inv_gcb = self._MA[None], self._bcol[None], self._invg[None], self._inv_gcb[None]
            D8 = self._D8[None]
            offsets = np.broadcast_to(self._offsets[None], (T, n, 2))
        else:  # a formation hook: the graph and offsets of every sample
            gi = self._rG[:T]
            stack = lambda k: np.stack([g[k] for g in self._graph_list])[gi]  # noqa: E731
            MA, bcol, invg, inv_gcb = stack(0), stack(1), stack(2), stack(3)
            D8 = np.zeros((T, n, 8))
            D8[:, :, 0:2] = self._rD[:T, 0]
            D8[:, :, 2:4] = self._rD[:T, 1]
            offsets = self._rD[:T, 0]
        bR = bcol * R
        Y = np.matmul(MA, Zs - D8)
        E = Y[:, :n] - bR
        F = Y[:, n:]
        S = np.zeros((T, n, 2))
        positions = np.zeros((T, n, 2))
        z = np.zeros((T, n))
        headings = np.zeros((T, n))
        vel = np.zeros((T, n, 2))
        cmd = np.zeros((T, n, 2))
        tilt = np.zeros((T, n, 2))
        sat = np.zeros((T, n), dtype=bool)
        if m and T:
            law = quad_smc if ctrl.kind == "smc" else quad_tsmc
            f2 = lambda a: a.reshape(T * m, 2)  # noqa: E731
            ig = np.broadcast_to(inv_gcb, (T, m, 1)).reshape(T * m, 1)
            _, sq = law(f2(E[:, :m, 0:2]), f2(E[:, :m, 2:4]), f2(E[:, :m, 4:6]), f2(Zs[:, :m, 4:6]), None,
                        f2(model.c_A * F[:, :m, 4:6] + model.c_B * F[:, :m, 6:8] + bR[:, :m, 6:8]), ctrl.quad, model,
                        inv_gain=ig)
            S[:, :m] = sq.reshape(T, m, 2)
            positions[:, :m] = Z[:, :m, 0:2]
            vel[:, :m] = Z[:, :m, 2:4]
            tilt[:, :m] = Z[:, :m, 4:6]
            z[:, :m] = self._rz[:T]
            cmd[:, :m] = self._ru[:T]
        if kg and T:
            p = self._rp[:T]
            h = self._rh[:T]
            raw = self._rvw[:T]
            vs = np.minimum(np.maximum(raw[..., 0], -self.vmax), self.vmax)
            ws = np.minimum(np.maximum(raw[..., 1], -self.wmax), self.wmax)
            positions[:, m:, 0] = p.real
            positions[:, m:, 1] = p.imag
            headings[:, m:] = np.angle(h)
            vh = vs * h
            vel[:, m:, 0] = vh.real
            vel[:, m:, 1] = vh.imag
            cmd[:, m:, 0] = vs
            cmd[:, m:, 1] = ws
            sat[:, m:] = (vs != raw[..., 0]) | (ws != raw[..., 1])
            if ctrl.kind == "smc":
                S[:, m:] = E[:, m:, 0:2]
            else:
                Zc = np.ascontiguousarray(Z[:, m:, 0:6]).view(complex)  # formation point, velocity, θ_eq
                v_prev = (Zc[..., 1] * h.conj()).real
                Dd = np.ascontiguousarray(Zs[:, m:, 0:6] - E[:, m:, 0:6] * invg[:, m:]).view(complex)
                hk = {}
                if self._HW is not None:  # the θ_d, ω_d the loop used at each recorded step
                    ki = np.minimum(np.rint(times / self.config.dt).astype(int), self.n_steps)
                    hk = {"heading_d": np.repeat(self._HW[0][ki], kg), "omega_d": np.repeat(self._HW[1][ki], kg)}
                _, _, sg, xe = ground_tsmc_complex(p.ravel(), h.ravel(), v_prev.ravel(), Dd[..., 0].ravel(),
                                                   Dd[..., 1].ravel(), model.g * Dd[..., 2].ravel(), ctrl.ground, **hk)
                S[:, m:, 0] = sg.reshape(T, kg)
                S[:, m:, 1] = xe.reshape(T, kg)
        targets = np.broadcast_to(R[..., 0:2] + offsets, (T, n, 2)).copy()
        fe = Z[:, :, 0:2] - targets
        hc = np.zeros((T, n))
        if m:
            hc[:, :m] = self._rH[:T] if self._rH is not None else self.zq_cmd[None]
        out = {"times": times, "positions": positions, "z": z, "headings": headings, "velocities": vel,
               "commands": cmd, "local_errors": np.ascontiguousarray(E[:, :, 0:2]), "sliding": S, "tilt": tilt,
               "formation_errors": fe, "targets": targets, "saturated": sat, "offsets": np.array(offsets),
               "height_commands": hc}
        ip = self.inv_perm
        for key, a in out.items():
            if a.ndim >= 2:
                a = a[:, ip]
            a.setflags(write=False)
            out[key] = a
        return out

    def _result(self, wall: float) -> SimResult:
        rec = self.recordings()
        T = len(rec["times"])
        cfg = self.config
        terr = team_error(rec["formation_errors"])
        tc = convergence_time(rec["times"], terr, cfg.convergence_tolerance)
        quad = np.array([not a.is_ground for a in self.team.agents])
        if quad.any():
            pitch = float(np.degrees(np.abs(rec["tilt"][:, quad, 0]).max()))
            roll = float(np.degrees(np.abs(rec["tilt"][:, quad, 1]).max()))
            peak = max(pitch, roll)
            exceeded = peak > math.degrees(self.model.tilt_limit)
        else:
            pitch = roll = peak = None
            exceeded = False
        lengths = path_lengths(rec["positions"])
        metrics = Metrics(
            converged=tc is not None, convergence_tolerance_m=cfg.convergence_tolerance, convergence_time_s=tc,
            rms_error_m=rms_after(rec["times"], rec["formation_errors"], tc),
            final_error_m=float(terr[-1]) if T else math.nan, max_error_m=float(terr.max()) if T else math.nan,
            peak_roll_deg=roll, peak_pitch_deg=pitch, peak_tilt_deg=peak, tilt_exceeded=bool(exceeded),
            saturated_commands=int(rec["saturated"].sum()), collisions=int(self.collisions),
            min_clearance_m=None if not math.isfinite(self.min_clearance) else self.min_clearance,
            min_separation_m=None if not math.isfinite(self.min_separation) else self.min_separation,
            path_length_m={a.id: float(x) for a, x in zip(self.team.agents, lengths)},
        )
        return SimResult(
            status=self.status or "timeout", message=self.message, t_end=self.t, steps=self.k, wall_time_s=wall,
            dt=cfg.dt, ids=self.team.ids, types=tuple(a.type for a in self.team.agents),
            controller=self.controller.to_dict(), reference_at_rest=self._reference_at_rest(),
            metrics=metrics, events=tuple(self.events), formation=self._formation_report(), **rec)

    def _reference_at_rest(self) -> bool:
        if self.formation is not None and (self._fdone or self._Rf is not None):
            return self._fdone
        return bool(self.t >= self.ref_duration - 1e-9)

    def _formation_report(self):
        rep = getattr(self.formation, "report", None)
        return rep() if callable(rep) else None
