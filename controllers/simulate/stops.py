"""The stop tests of :class:`~controllers.simulate.loop.Simulation`, run at ``t_{k+1}`` after every step:
collision (agent–obstacle by the world's signed distance minus the body radius, against moving discs, and
agent–agent by body radii, quadrotors only against quadrotors within ``z_separation``), impassable (from the
formation hook), goal, stuck and timeout."""
from __future__ import annotations

import math

import numpy as np

__all__ = ["StopTestsMixin"]

_min_reduce = np.minimum.reduce  # skip the ndarray-method wrapper


class StopTestsMixin:
    """Stop tests and collision bookkeeping (``status``, ``message``, ``events``, ``collisions``,
    ``min_clearance``, ``min_separation``, the pair set and contact flags, goal and stuck timers)."""

    def _reset_stops(self) -> None:
        """Collision, goal and stuck bookkeeping for a new run (after the agents' start state is set)."""
        n, m = self.team.n, self.m
        # collision bookkeeping
        self._rsum = self.radius[:, None] + self.radius[None, :]
        self._zfull = np.zeros(n)
        self._zfull[:m] = self.zq
        self._can = self._can_collide()
        self._can_key = None
        self._any_pair_hit = False
        self._in_pair = np.zeros(len(self._pair_i), dtype=bool)
        self._in_obst = np.zeros(n, dtype=bool)
        self._in_moving = np.zeros(n, dtype=bool)
        self._clear_last = np.full(n, -np.inf)  # exact clearances at the last evaluation (-inf: evaluate)
        self._clear_at = np.zeros(n, dtype=complex)
        self.collisions = 0
        self.events: list = []
        self.min_clearance = math.inf
        self.min_separation = math.inf
        # goal / stuck bookkeeping
        self._best = np.full(n, np.inf)
        self._t_best = np.zeros(n)
        self._goal_since = None

    def _can_collide(self) -> np.ndarray:
        """Pairs that can collide (|Δz| < z_separation), as a matrix and as upper-triangle index arrays."""
        z = self._zfull
        can = np.abs(z[:, None] - z[None, :]) < self.config.z_separation
        np.fill_diagonal(can, False)
        i, j = np.nonzero(np.triu(can, 1))
        m = self.m
        self._pair_i, self._pair_j = i, j
        self._pair_rsum = self.radius[i] + self.radius[j]
        # which positions array the pairs need: 2WMR centres only, quadrotors only, or both
        if len(i) and np.all(i >= m):
            self._pair_src, self._pair_i, self._pair_j = "g", i - m, j - m
        elif len(i) and np.all(j < m):
            self._pair_src = "q"
        else:
            self._pair_src = "all"
        return can

    def _heights_changed(self) -> None:
        """The quadrotors' heights ``zq`` moved: refresh the pairs that can collide."""
        self._zfull[:self.m] = self.zq
        # the pair set can only change when some quadrotor's |Δz| to another agent crosses z_separation
        key = (np.abs(self.zq[:, None] - self._zfull[None, :]) < self.config.z_separation).tobytes()
        if key != getattr(self, "_can_key", None):
            self._can_key = key
            before = (self._pair_src, self._pair_i.tolist(), self._pair_j.tolist())
            self._can = self._can_collide()
            if before != (self._pair_src, self._pair_i.tolist(), self._pair_j.tolist()):
                self._in_pair = np.zeros(len(self._pair_i), dtype=bool)  # new pair set: onsets restart
                self._any_pair_hit = False

    def _body_positions(self) -> np.ndarray:
        """(n,) complex body positions in internal order."""
        if not self.kg:
            return self.Zc0.copy()
        if not self.m:
            return self.pc
        return np.concatenate((self.Zc0[:self.m], self.pc))

    def _checks(self):
        cfg = self.config
        t = self.t
        hook = self.formation is not None
        need_dist = (self._any_goals or cfg.stuck_window > 0 or (cfg.stop_on_goal and t >= self.ref_duration - 1e-9)
                     or (hook and self._fdone))
        if need_dist:
            R = self._rows(min(self.k, self.n_steps))
            tgt = R[0] + self._offsets
            dvec = self.Z[0] - tgt
            dist = np.sqrt((dvec * dvec).sum(axis=1))
            if self._any_goals:
                adv = self.has_goals & (dist < cfg.goal_tolerance) & (self.goal_idx < self._last_goal)
                if adv.any():
                    self.goal_idx[adv] += 1
                    dist = np.where(adv, np.inf, dist)  # distance to the new waypoint is measured next step
                    self._best[adv] = np.inf  # and its stuck timer restarts
        if cfg.collision != "off":
            self._collisions(t)
            if self.status is not None:
                return
        if hook and self._fimp_since is not None and t - self._fimp_since >= cfg.impassable_hold - 1e-9:
            self.status = "impassable"
            self.message = (f"the formation hook has reported the way ahead impassable since t = {self._fimp_since:.2f} s "
                            "(narrower than the formation can become); re-plan another route")
            return
        if need_dist and cfg.stop_on_goal:
            if hook:
                ref_rest = self._fdone
            else:
                ref_rest = t >= self.ref_duration - 1e-9 or bool(self.has_goals.all())
            at_goal = ref_rest and bool(np.all(self.goal_idx == self._last_goal)) and bool(np.all(dist < cfg.goal_tolerance))
            if at_goal:
                if self._goal_since is None:
                    self._goal_since = t
                if t - self._goal_since >= cfg.goal_hold - 1e-9:
                    self.status, self.message = "goal", f"every agent within {cfg.goal_tolerance} m of its goal"
                    return
            else:
                self._goal_since = None
        if cfg.stuck_window > 0:
            reset = (dist < self._best - cfg.stuck_threshold) | np.isinf(self._best)
            self._best = np.where(reset, dist, self._best)
            self._t_best = np.where(reset, t, self._t_best)
            stuck = (t - self._t_best > cfg.stuck_window) & (dist >= cfg.goal_tolerance)
            if stuck.any():
                who = [self.ids_int[i] for i in np.flatnonzero(stuck)]
                self.status = "stuck"
                self.message = (f"agent(s) {', '.join(who)} did not get {cfg.stuck_threshold} m closer to the goal "
                                f"within {cfg.stuck_window} s")
                return
        if self.k >= self.n_steps:
            self.status, self.message = "timeout", f"t_max = {cfg.t_max} s reached"

    def _collisions(self, t):
        B = None
        if self.moving:
            self._moving_collisions(t)
        if self._has_obstacles:
            B = self._body_positions()
            # a body moves at most |B - B_last| closer to any obstacle: while every such lower bound stays above
            # both 0 and the minimum clearance so far, no agent can touch an obstacle or set a new minimum,
            # and the exact evaluation is skipped (the result is the same as evaluating every step)
            lb = self._clear_last - self._clearance.lipschitz * np.abs(B - self._clear_at)
            if lb.min() > max(self.min_clearance, 0.0):
                return self._pair_collisions(t, B)
            clear = self._clearance(B) - self.radius
            self._clear_last, self._clear_at = clear, B.copy()
            self._in_obst = self._count_contacts(t, clear, self._in_obst, "obstacle")
        self._pair_collisions(t, B)

    def _count_contacts(self, t, clear, was_inside, kind: str):
        """Fold body clearances into ``min_clearance``; count and record the bodies that just came into contact
        (collision events of ``kind``); returns who is in contact now."""
        self.min_clearance = min(self.min_clearance, float(clear.min()))
        inside = clear <= 0.0
        new = inside & ~was_inside
        if new.any():
            who = tuple(self.ids_int[i] for i in np.flatnonzero(new))
            self.collisions += int(new.sum())
            self.events.append((round(t, 6), kind, who))
        return inside

    def _moving_collisions(self, t):
        """Bodies against the moving discs at ``t`` (their clearance counts in ``min_clearance``)."""
        B = self._body_positions()
        c = np.array([complex(*d.position(t)) for d in self.moving])
        r = np.array([d.radius for d in self.moving])
        clear = (np.abs(B[:, None] - c[None, :]) - r[None, :]).min(axis=1) - self.radius
        self._in_moving = self._count_contacts(t, clear, self._in_moving, "moving")

    def _pair_collisions(self, t, B):
        if len(self._pair_i):
            src = self._pair_src
            B = self.pc if src == "g" else (self.Zc0[:self.m] if src == "q" else self._body_positions())
            gaps = np.abs(B[self._pair_i] - B[self._pair_j]) - self._pair_rsum
            gmin = float(_min_reduce(gaps))
            if gmin < self.min_separation:
                self.min_separation = gmin
            if gmin <= 0.0 or self._any_pair_hit:
                hit = gaps <= 0.0
                new = hit & ~self._in_pair
                self._in_pair = hit
                self._any_pair_hit = bool(hit.any())
                if new.any():
                    off = self.m if src == "g" else 0
                    for q in np.flatnonzero(new):
                        i, j = self._pair_i[q] + off, self._pair_j[q] + off
                        self.events.append((round(t, 6), "agent", (self.ids_int[i], self.ids_int[j])))
                    self.collisions += int(new.sum())
        if self.collisions and self.config.collision == "stop":
            last = self.events[-1]
            self.status = "collision"
            self.message = f"collision ({last[1]}) of {', '.join(last[2])} at t = {last[0]:.2f} s"
