"""The tracker's accounting: run log samples, events, counters and the run log document (no Zenoh, no control).

:class:`RunLog` holds what :class:`~server.tracker.core.Tracker` exposes as ``_rec`` (per control step samples),
``events`` and ``stats`` (the same objects), the collision edge flags and the leader-set table of
``samples.leaders``.  :func:`clearance_and_separation` is the per-step geometry of the record;
:func:`formation_report` the log's ``formation`` section; :meth:`RunLog.document` the whole
``tvf.tracker_log/1`` document (fields in :mod:`server.tracker.core`'s docstring).
"""
from __future__ import annotations

import json
import math
import time
from pathlib import Path

__all__ = ["MODES", "GAP_STATES", "RunLog", "clearance_and_separation", "formation_report", "write_log"]

MODES = ("waiting", "tracking", "holding", "following", "stopping", "stopped", "idle")
"""waiting: no plan for my role yet (hold); tracking: leader on its trajectory; holding: leader past the end
of its trajectory (holds the end); following: follower on its slot; stopping / stopped: follower without a
fresh neighbour (brake, then hold); idle: no role in the current assignment (hold)."""
_MODE_CODE = {m: i for i, m in enumerate(MODES)}
GAP_STATES = ("clear", "shaping", "expanding", "impassable")
"""Codes of the run log's ``samples.shaping`` (index; -1 / null without a formation decision)."""
_GAP_CODE = {g: i for i, g in enumerate(GAP_STATES)}

SAMPLE_FIELDS = ("t", "x", "y", "yaw", "v", "w", "mode", "clearance", "sep", "z", "leg", "leaders", "zeta", "member",
                 "scale", "shaping", "off_x", "off_y")
NO_FORMATION = (None, -1, None, None, None, None, None)
"""``formation_sample`` without anything to record: leg, leader set, ζ_total, member, s_f, state, own offset."""


def _stats() -> dict:
    return {"steps": 0, "published": 0, "states_received": 0, "collisions_obstacle": 0,
            "collisions_agent": 0, "min_clearance_m": math.inf, "min_separation_m": math.inf,
            "max_lag_s": 0.0, "late_publications": 0, "bursts_capped": 0, "resumed": False, "trajectories": 0,
            "roles": 0, "cpu_s": 0.0, "max_lag_at": None}


class RunLog:
    """Samples, events and counters of one tracker run."""

    def __init__(self):
        self.rec: dict[str, list] = {k: [] for k in SAMPLE_FIELDS}
        self.events: list[dict] = []
        self.stats = _stats()
        self.in_obst = False
        self.in_agent = False
        self.leader_sets: list[list[str]] = []
        self._leader_set_index: dict[tuple, int] = {}

    def event(self, event: str, default_t=None, **kw) -> None:
        """Append an event; ``t`` (team time) defaults to ``default_t`` (the tracker's current time)."""
        kw.setdefault("t", default_t)
        self.events.append({"event": event, "wall": round(time.time(), 4), **kw})

    def leader_set(self, key: tuple) -> int:
        """Index of the leader set ``key`` in the table of ``samples.leaders`` (added when new)."""
        li = self._leader_set_index.get(key)
        if li is None:
            li = self._leader_set_index[key] = len(self.leader_sets)
            self.leader_sets.append(list(key))
        return li

    def record(self, t: float, smp, mode: str, clr: float, sep: float, *, ground: bool, fs: tuple) -> None:
        """Count collisions (edges), track the minima and append one sample at team time ``t``."""
        st = self.stats
        if ground:
            st["min_clearance_m"] = min(st["min_clearance_m"], clr)
            hit = clr < 0
            if hit and not self.in_obst:
                st["collisions_obstacle"] += 1
                self.event("collision", with_="obstacle", t=t, clearance=clr)
            self.in_obst = hit
        st["min_separation_m"] = min(st["min_separation_m"], sep)
        hit = sep < 0
        if hit and not self.in_agent:
            st["collisions_agent"] += 1
            self.event("collision", with_="agent", t=t, separation=sep)
        self.in_agent = hit
        r = self.rec
        r["t"].append(round(t, 4))
        r["x"].append(round(smp.x, 5))
        r["y"].append(round(smp.y, 5))
        r["yaw"].append(round(smp.yaw, 5))
        r["v"].append(round(smp.v, 5))
        r["w"].append(round(smp.w, 5))
        r["mode"].append(_MODE_CODE.get(mode, -1))
        r["clearance"].append(round(clr, 5))
        r["sep"].append(round(sep, 5) if math.isfinite(sep) else None)
        leg, li, zt, mem, sc_, gs, off = fs
        r["z"].append(round(smp.z, 4))
        r["leg"].append(leg)
        r["leaders"].append(li)
        r["zeta"].append(None if zt is None else round(zt, 4))
        r["member"].append(mem)
        r["scale"].append(None if sc_ is None else round(sc_, 4))
        r["shaping"].append(gs)
        r["off_x"].append(None if off is None else round(off[0], 4))
        r["off_y"].append(None if off is None else round(off[1], 4))

    def final_stats(self) -> dict:
        st = dict(self.stats)
        for k in ("min_clearance_m", "min_separation_m"):
            if not math.isfinite(st[k]):
                st[k] = None
        return st


def formation_sample(decision, leader_index: int, leg_sched, offset) -> tuple:
    """What a sample records of the formation: (leg, leader set, ζ_total, member, s_f, shaper state, own offset)."""
    d = decision
    leg = d.leg if d is not None else (leg_sched[0] if leg_sched is not None else None)
    if d is None:
        return (leg, leader_index, None, None, None, None, None)
    return (leg, leader_index, d.zeta_total, d.member, d.scale, _GAP_CODE.get(d.state, -1), offset)


def clearance_and_separation(smp, radius: float, sdf, peers, movers=None) -> tuple[float, float]:
    """``(clearance to the world, separation from the nearest peer at about the same height)`` of the robot at
    ``smp``; ``peers``: iterable of ``(x, y, z | None, radius)`` (z None: unknown height, counted); ``movers``:
    ``(centres (M, 2), radii (M,))`` of moving obstacles, part of the world for a ground robot (a quadrotor
    flies above them), or None."""
    import numpy as np

    clr = sdf.distance_at(smp.x, smp.y) - radius
    if movers is not None and len(movers[1]) and not (smp.z is not None and smp.z > 0.3):
        c, r = movers
        clr = min(clr, float(np.min(np.hypot(c[:, 0] - smp.x, c[:, 1] - smp.y) - r)) - radius)
    sep = math.inf
    for px, py, pz, r in peers:
        if pz is not None and abs(pz - smp.z) > 0.3:
            continue
        sep = min(sep, math.hypot(px - smp.x, py - smp.y) - radius - r)
    return clr, sep


def formation_report(fm, kind: str, leader_sets) -> dict:
    """The log's ``formation`` section: kind, the leader-set table of ``samples.leaders``, shaper state codes,
    the coordinator, publication counts, the leg schedule seen, and the last decision."""
    d = fm.decision
    legs = fm.schedule()
    return {"kind": kind, "leader_sets": [list(x) for x in leader_sets],
            "shaping_states": list(GAP_STATES), "coordinator": fm.coordinator,
            "scans_published": fm.scans_published, "states_published": fm.states_published,
            "legs": None if legs is None else [{"index": lg.index, "kind": lg.kind, "t_start": lg.t_start,
                                                 "t_end": lg.t_end, "leaders": list(lg.leaders)} for lg in legs.legs],
            "t0": fm.t0(), "own": fm.trace if fm.supervised else None,
            "last": None if d is None else {"t": d.t, "source": d.source, "leg": d.leg, "goal_index": d.goal_index,
                                            "leaders": list(d.leaders), "state": d.state, "W": d.W,
                                            "scale": d.scale, "zeta": d.zeta, "zeta_total": d.zeta_total,
                                            "member": d.member, "member_name": d.member_name,
                                            "height": d.height, "impassable": d.impassable, "done": d.done}}


def write_log(path, document: dict) -> None:
    """Write the run log atomically (a temporary file beside it, then renamed)."""
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    tmp = p.with_suffix(p.suffix + ".tmp")
    tmp.write_text(json.dumps(document, separators=(",", ":")))
    tmp.replace(p)
