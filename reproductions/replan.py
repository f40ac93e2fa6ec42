"""`tvf bench replan`: a team discovers obstacles its map did not have and is replanned with iSAM2 (issue 16).

Each bundled ``replan_*`` scenario has obstacles in its world that the planner's map lacks
(``world.unmapped``).  The run is ``tvf sim``'s closed loop (TSMC + novel APF, followers keeping the planned
formation) with a replanning formation hook, :class:`ReplanningLeaders`:

* every ``scan_period`` the ground robots' LiDAR scans (LDS-01, cast against the *true* world) go into a
  :class:`maps.live_map.LiveMap` of the team (static map + log-odds observations, incremental SDF);
* **triggers** — when the map changed and the leaders' remaining planned trajectories come within
  ``trigger_m`` (half the planner's ε) of an observed cell occupied for ``persist_s`` (what stays: a walking
  person's cells are freed again within seconds), or a tracked mover's prediction (the returns no map
  explains, :class:`maps.mover_tracker.MoverTracker`) comes that close to a leader's plan at the same time, or
  a leader left a ``tube_m`` tube around its plan — a replan is asked for, at most one per ``min_interval_s``
  (no storm from noisy scans); every replan avoids the movers' predictions in space-time;
* the :class:`planner.replan.IncrementalPlanner` (iSAM2) replans from a switch time ``switch_lead_s`` ahead
  (the trajectories match there in position and velocity), falling back to a batch replan with the global
  route search when the incremental solution stays in collision; the hook swaps the leaders' references.  A
  goal sequence is replanned leg by leg (:class:`planner.sequence_replan.SequenceReplanner`: the running leg,
  and the later legs the new obstacle is near; later legs move with a leg that ends later).

Per scenario three runs: **replan** (above), **known map** (the obstacles in the planner's map from the
start: the reference time) and **APF only** (the original plan tracked with the APF and no replanning).
Latency = wall time from the start of the scan step that revealed the obstacle to the new trajectories in
the hook (live-map update, SDF, trigger, replan).  ``incremental_over_batch`` = median over replans of the
replan time / a batch ``planner.plan`` from the same switch states on the same field, timed in the same run.
"""
from __future__ import annotations

import dataclasses
import math
import statistics
import time
from dataclasses import dataclass

import numpy as np

from controllers.formation_loop import PlannedLeadersFormation
from maps.live_map import add_boxes

__all__ = ["ReplanParams", "ReplanningLeaders", "CASES", "replanning_hook", "run_case", "bench", "markdown_table"]

CASES = ("replan_box", "replan_gap_closed", "replan_wall", "replan_person", "replan_two_goals")


@dataclass(frozen=True, kw_only=True)
class ReplanParams:
    scan_period: float = 0.2
    """[s] LiDAR period (LDS-01 5 Hz)."""
    switch_lead_s: float = 0.5
    """[s] the new trajectories take over this long after the scan that asked for them (≥ the replan latency)."""
    trigger_m: float | None = None
    """[m] remaining trajectory within this of an obstacle (beyond the body radius) after the map changed triggers;
    None: half the planner's ε (a replanned trajectory keeps about ε — the hinge's edge — so "within ε" would
    fire again on every scan that touches the obstacle's tiles)."""
    tube_m: float = 0.35
    """[m] a leader farther than this from its planned position triggers a replan from its own state."""
    min_interval_s: float = 1.0
    """[s, sim time] at most one replan per interval."""
    persist_s: float = 3.0
    """[s] only observed cells occupied without a break this long trigger: what stays (a box, a wall) is planned
    around, what walks (a person, whose cells are taken and freed again within seconds) is tracked as a mover
    (``track_movers``) — replanning round a moving obstacle's current cells chases it (measured on
    replan_person: 26 replans and a collision at 0 s, none with the filter)."""
    horizon_check_s: float = 0.1
    """[s] sampling step of the remaining trajectory in the trigger test."""
    max_updates: int = 10
    """iSAM2 updates per replan before the incremental solution counts as stuck (then: batch fallback)."""
    measure_batch: bool = False
    """Also time a batch planner.plan from the same switch states at every replan (benchmarks)."""
    track_movers: bool = True
    """Track what the LiDAR sees move (:class:`maps.mover_tracker.MoverTracker`, on the returns neither the map nor
    a persistent observed cell explains) and plan around its prediction in space-time: a mover predicted within
    ``trigger_m`` of a leader's remaining trajectory (at the same time) triggers a replan, and every replan
    carries the predictions (:class:`maps.moving.PredictedDisc`).  False: movers are left to the APF."""
    tracker: object = None
    """:class:`maps.mover_tracker.TrackerParams` (None: its defaults)."""
    static_m: float = 0.1
    """[m] returns within this of the planner's map or of a persistent observed cell are not movers."""
    mover_trigger_s: float = 5.0
    """[s] how far ahead a predicted mover near a leader's plan triggers (shorter than the tracker's horizon, which
    the replan avoids it over: the window slides on with every scan, and the one the plan was made for covers
    it for a few seconds more)."""
    movers_off_map: bool = True
    """A confirmed mover's returns stay out of the live map (:meth:`maps.mover_tracker.MoverWatch.exclusion`): the
    replans avoid its predictions, not the cells it stands on (False: every return is mapped; a leader beside the
    person then starts "in collision" with the planning field)."""


class ReplanningLeaders(PlannedLeadersFormation):
    """:class:`PlannedLeadersFormation` whose leaders are replanned on a live map (module docstring)."""

    needs_points = False

    def __init__(self, scenario, setup, result, params: ReplanParams = ReplanParams(), *, shape_leaders=None,
                 forward=None, sequence=None, derive=None):
        from maps.live_map import LiveMap
        from maps.raycast import LidarSpec, RayCaster
        from planner.sequence_replan import SequenceReplanner

        ids = scenario.ids
        self.agent_ids = list(setup.problem.agents[i].id for i in range(len(setup.problem.agents)))
        offsets = np.array([setup.offsets[a] for a in ids], dtype=float)
        trajs = {ids.index(a): result.trajectories[a] for a in self.agent_ids}
        super().__init__(offsets, trajs, shape_leaders=shape_leaders, forward=forward)
        self.params = params
        self.scan_period = params.scan_period
        self.scenario = scenario
        self.problem = setup.problem
        self.spec = LidarSpec()
        self.caster = RayCaster(scenario.world)  # the true world: what the LiDARs see
        self.live = LiveMap.from_world(scenario.map_world, scenario.resolution)
        self.live.sdf()
        # a goal sequence (``sequence`` with the plan's ``derive``): leg by leg; one leg: the problem and its result
        self.planner = (SequenceReplanner(sequence, derive=derive) if sequence is not None and len(sequence.legs) > 1
                        else SequenceReplanner.one_leg(setup.problem, result))
        self.planner.prepare(0.0)
        self.ground = np.array([a.type != "crazyflie" for a in scenario.agents])
        self.radius = {ag.id: float(ag.radius) for ag in scenario.agents}
        self.trigger_m = params.trigger_m if params.trigger_m is not None else 0.5 * float(setup.problem.params.epsilon)
        self.events: list[dict] = []
        self.pending: list = []   # changed boxes since the last replan
        self._next_scan = 0.0
        self._last_replan = -math.inf
        from maps.mover_tracker import MoverWatch, TrackerParams

        self.movers = (MoverWatch(self.live, setup.problem.sdf, params.tracker or TrackerParams(),  # the planner's map
                                  persist_s=params.persist_s, static_m=params.static_m,
                                  trigger_s=params.mover_trigger_s)
                       if params.track_movers else None)

    def reset(self, sim) -> None:
        super().reset(sim)
        self._next_scan = 0.0

    def __call__(self, t, positions, headings, points):
        if t >= self._next_scan - 1e-9:
            self._next_scan = t + self.scan_period
            self._sense(t, np.asarray(positions, dtype=float), np.asarray(headings, dtype=float))
        return super().__call__(t, positions, headings, points)

    # ------------------------------------------------------------------ sensing and triggers
    def _sense(self, t: float, X: np.ndarray, H: np.ndarray) -> None:
        from maps.raycast import scan

        w0 = time.perf_counter()
        g = np.flatnonzero(self.ground)
        poses = np.column_stack([X[g], H[g]])
        from maps.moving import discs_at

        movers = discs_at(self.scenario.moving, t) if self.scenario.moving else None  # people the LiDAR sees
        R = scan(poses, self.caster, self.spec, movers, self_index=np.full(len(poses), -1))
        sp = self.spec
        changed = False
        ex = self.movers.exclusion(t) if self.movers is not None and self.params.movers_off_map else None
        for pose, r in zip(poses, np.atleast_2d(R)):
            changed |= bool(self.live.integrate_scan(pose, r, 0.0, sp.angle_increment, sp.range_min, sp.range_max, t,
                                                     exclude=ex))
        if changed:
            sdf = self.live.sdf()
            add_boxes(self.pending, self.live.last_update.boxes)
        if self.movers is not None:
            self.movers.scan_step(t, [(pose, r, 0.0, sp.angle_increment, sp.range_min, sp.range_max)
                                      for pose, r in zip(poses, np.atleast_2d(R))])
        why = None
        if self.pending and self._near_obstacle(t):
            why = "obstacle"
        elif self.movers is not None and self.movers.near(
                ((tr, self.radius[a]) for a, tr in self.planner.planned_pieces(t)), t,
                step=self.params.horizon_check_s, trigger_m=self.trigger_m):
            why = "mover"
        off = self._off_tube(t, X)
        if off and why is None:
            why = "tube"
        if why is None or t - self._last_replan < self.params.min_interval_s:
            self.planner.prepare(t)  # the running leg's graph, between replans
            return
        self._replan(t, w0, why, X if off else None)

    def _near_obstacle(self, t: float) -> bool:
        """A leader's remaining trajectory (the planned pieces of the legs to come) passes within trigger_m (beyond its
        radius) of a persistent observed cell."""
        from maps.live_map import first_approach

        p = self.params
        tracks = ((tr, self.radius[a]) for a, tr in self.planner.planned_pieces(t))
        return first_approach(self.live, tracks, t, step=p.horizon_check_s, persist_s=p.persist_s,
                              trigger_m=self.trigger_m) is not None

    def _off_tube(self, t: float, X: np.ndarray) -> dict:
        """{agent: (position, planned velocity)} of the hook's leaders off their tube now (none after the plan)."""
        return self.planner.off_tube(((self.ids[int(i)], t, X[int(i)]) for i in self.leaders), self.params.tube_m,
                                     lead_s=self.params.switch_lead_s)

    # ------------------------------------------------------------------ replanning
    def _replan(self, t: float, w0: float, why: str, X) -> None:
        from planner import plan
        from planner.errors import PlannerError

        sdf = self.live.sdf()
        t_sw = t + self.params.switch_lead_s
        states = None
        if X is not None:  # a leader left its tube: start from where the leaders are (velocity from the plan)
            states = {}
            for i in self.leaders:
                p, v, _ = self.trajectories[int(i)].sample(t_sw)
                states[self.ids[int(i)]] = np.concatenate([X[int(i)], np.asarray(v)[:2]])
        regions = np.asarray(self.pending, dtype=float).reshape(-1, 4) if self.pending else None
        movers = self.movers.predicted if self.movers is not None else None
        res = self.planner.replan(sdf, t_switch=t_sw, regions=regions, states=states, max_updates=self.params.max_updates,
                                  trigger_m=self.trigger_m, movers=movers)
        latency = time.perf_counter() - w0
        ev = {"t": round(t, 3), "why": why, "movers": len(movers or ()), "mode": res.mode, "status": str(res.status.value), "t_switch": res.t_switch,
              "replan_ms": round(1e3 * res.time_s, 2), "latency_ms": round(1e3 * latency, 2),
              "updates": res.updates, "factors_replaced": sum(r.factors_replaced for r in res.results.values()),
              "switch_error_m": res.switch_error_m, "switch_error_m_s": res.switch_error_m_s,
              "min_clearance_m": round(res.min_clearance_m, 4) if math.isfinite(res.min_clearance_m) else None}
        if len(self.planner.legs) > 1:
            ev.update(leg=res.leg, legs_replanned=list(res.legs_replanned), shift_s=round(res.shift_s, 4))
        if self.params.measure_batch and res.legs_replanned:
            # the batch planner on every replanned leg, from the same switch states on the same field
            b0, err = time.perf_counter(), None
            for i in res.legs_replanned:
                rr, prob = res.results[i], self.planner.legs[i].problem
                k = rr.k_switch
                agents = tuple(dataclasses.replace(ag, start=rr.trajectories[ag.id].states[k, :2],
                                                   start_velocity=rr.trajectories[ag.id].states[k, 2:])
                               for ag in prob.agents)
                ts = float(rr.trajectories[prob.agents[0].id].times[k])  # the sub-problem's t = 0 on the plan clock
                sub = dataclasses.replace(prob, sdf=sdf, agents=agents, movers=tuple(m.shifted(ts) for m in movers or ()),
                                          params=dataclasses.replace(prob.params, time_scaling=False))
                try:
                    plan(sub)
                except PlannerError as exc:  # the batch planner refuses this start / goal on this map: no figure
                    err = str(exc)
            if err is None:
                ev["batch_ms"] = round(1e3 * (time.perf_counter() - b0), 2)
            else:
                ev["batch_error"] = err
        self.planner.prepare(t)  # after a batch fallback: the new plan's graph, off the latency (as the service does)
        self.events.append(ev)
        self._last_replan = t
        if res.succeeded:
            if not res.failed_legs:  # a later leg that could not be replanned keeps its trigger
                self.pending = []
            if self.movers is not None:  # a failed replan keeps the movers' trigger too
                self.movers.planned(movers)
            mine = {a: tr for a, tr in res.trajectories.items() if a in self.agent_ids}  # this hook's leaders
            self.set_trajectories({self.ids.index(a): tr for a, tr in mine.items()})
            self.end_time = max(self.end_time, max(float(tr.times[-1]) for tr in mine.values()))

    def report(self) -> dict:
        out = super().report()
        out.update(kind="replanning_leaders", replans=list(self.events))
        return out


# ---------------------------------------------------------------------- runs
def replanning_hook(sc, params: ReplanParams = ReplanParams(), *, plan_scenario=None):
    """``(ReplanningLeaders, plan outcome)`` for a planned scenario: what ``tvf sim`` and ``tvf bench e2e`` run
    for a scenario with obstacles its map lacks (``world.unmapped``); a goal sequence is replanned leg by leg
    (:class:`planner.sequence_replan.SequenceReplanner`, with the outcome's ``derive``).  ``plan_scenario(scenario) -> outcome``
    plans the leaders (the service's :func:`server.planning.plan_scenario`; :mod:`server.experiments.replan`
    binds it)."""
    return _hook(sc, "replan", params, plan_scenario)


def _hook(sc, mode: str, params: ReplanParams, plan_scenario):
    if plan_scenario is None:
        raise ValueError("the replanning runs plan their leaders: pass plan_scenario= (server.experiments.replan "
                         "binds the service's planner)")
    scp = dataclasses.replace(sc, unmapped=()) if mode == "known" else sc
    out = plan_scenario(scp)
    setup, result = out.setup, out.result
    ids = sc.ids
    lead = [ids.index(a) for a in setup.leaders]
    starts = np.array([a.start[:2] for a in sc.agents], dtype=float)
    d = np.asarray(sc.goals[0], dtype=float) - starts.mean(axis=0)
    forward = d / max(float(np.hypot(*d)), 1e-9)
    shape = (lead[0], lead[1]) if len(lead) >= 2 else None
    if mode == "replan":
        return ReplanningLeaders(sc, setup, result, params, shape_leaders=shape, forward=forward,
                                 sequence=out.sequence, derive=getattr(out, "derive", None)), out
    offsets = np.array([setup.offsets[a] for a in ids], dtype=float)
    trajs = {ids.index(a): result.trajectories[a] for a in setup.leaders}
    return PlannedLeadersFormation(offsets, trajs, shape_leaders=shape, forward=forward), out


def run_case(name: str, mode: str = "replan", *, params: ReplanParams = ReplanParams(), dt: float | None = None,
             plan_scenario=None) -> dict:
    """One run of a scenario: ``mode`` replan | known | apf_only (module docstring); returns a row."""
    from controllers.apf import apf_from_scenario
    from controllers.formation_loop import formation_metrics
    from controllers.simulate import simulation_from_scenario
    from maps.scenario import load_scenario

    if mode not in ("replan", "known", "apf_only"):
        raise ValueError(f"mode must be replan, known or apf_only, got {mode!r}")
    sc = load_scenario(name)
    hook, out = _hook(sc, mode, params, plan_scenario)
    over = {"collision": "count"}
    if dt is not None:
        over["dt"] = dt
    sim = simulation_from_scenario(sc, "tsmc", sim_overrides=over, avoidance=apf_from_scenario(sc, "novel"),
                                   formation=hook)
    res = sim.run()
    row = {"scenario": name, "mode": mode, "plan_status": str(out.result.status.value)}
    m = formation_metrics(res, np.arange(len(res.ids)))
    row.update(reached=bool(m["reached"]), collisions=int(m["collisions"]), time_s=m["time_s"], status=res.status,
               min_clearance_m=m["min_clearance_m"], formation_rms_m=m["formation_rms_m"],
               wall_time_s=round(res.wall_time_s, 2))
    ev = getattr(hook, "events", [])
    row["replans"] = len(ev)
    row["replan_events"] = ev
    lat = [e["latency_ms"] for e in ev]
    row["replan_latency_ms_median"] = round(statistics.median(lat), 2) if lat else None
    ratios = [e["replan_ms"] / e["batch_ms"] for e in ev if e.get("batch_ms")]
    row["incremental_over_batch"] = round(statistics.median(ratios), 3) if ratios else None
    inc = [e for e in ev if e["mode"] == "incremental"]
    r_inc = [e["replan_ms"] / e["batch_ms"] for e in inc if e.get("batch_ms")]
    row["incremental_only_over_batch"] = round(statistics.median(r_inc), 3) if r_inc else None
    row["incremental_latency_ms_median"] = round(statistics.median([e["latency_ms"] for e in inc]), 2) if inc else None
    row["fallbacks"] = sum(1 for e in ev if e["mode"] == "batch")
    row["modes"] = sorted({e["mode"] for e in ev})
    return row


def bench(*, cases=None, progress=None, dt: float | None = None, plan_scenario=None) -> dict:
    """``{"rows", "markdown"}``: per scenario the replan run with the known-map and APF-only figures next to it.
    A row ``converged`` when the replanned team reached the goal without a collision.  ``progress(label,
    fraction)``: see :mod:`reproductions.progress`; ``plan_scenario``: see :func:`replanning_hook`."""
    from .progress import suite_hook

    names = tuple(cases) if cases else CASES
    bad = [c for c in names if c not in CASES]
    if bad:
        raise ValueError(f"unknown replan scenario(s) {', '.join(bad)}; replan scenarios: {', '.join(CASES)}")
    from maps.scenario import load_scenario

    progress = suite_hook(progress)
    rows = []
    params = ReplanParams(measure_batch=True)
    for i, name in enumerate(names):
        progress(f"{name} replan ({i + 1}/{len(names)})", i / len(names))
        r = run_case(name, "replan", params=params, dt=dt, plan_scenario=plan_scenario)
        progress(f"{name} known map ({i + 1}/{len(names)})", (i + 0.4) / len(names))
        k = run_case(name, "known", dt=dt, plan_scenario=plan_scenario)
        progress(f"{name} APF only ({i + 1}/{len(names)})", (i + 0.7) / len(names))
        a = run_case(name, "apf_only", dt=dt, plan_scenario=plan_scenario)
        r["time_ratio_vs_known_map"] = (round(r["time_s"] / k["time_s"], 3)
                                        if r["reached"] and k["reached"] and k["time_s"] else None)
        r["known"] = {x: k[x] for x in ("reached", "collisions", "time_s", "status", "min_clearance_m", "formation_rms_m")}
        r["apf_only"] = {x: a[x] for x in ("reached", "collisions", "time_s", "status", "min_clearance_m")}
        r["converged"] = bool(r["reached"] and r["collisions"] == 0)
        if load_scenario(name).moving:  # the same run with the movers left to the APF and the tube (no tracker)
            progress(f"{name} movers untracked ({i + 1}/{len(names)})", (i + 0.85) / len(names))
            u = run_case(name, "replan", params=dataclasses.replace(params, track_movers=False), dt=dt,
                         plan_scenario=plan_scenario)
            r["untracked"] = {x: u[x] for x in ("reached", "collisions", "time_s", "replans", "incremental_over_batch",
                                                "replan_latency_ms_median", "formation_rms_m", "min_clearance_m")}
            r["untracked"]["why"] = sorted({e["why"] for e in u["replan_events"]})
        rows.append(r)
    progress("done", 1.0)
    return {"rows": rows, "markdown": markdown_table(rows)}


def markdown_table(rows: list[dict]) -> str:
    f = lambda x, fmt: "–" if x is None else format(x, fmt)  # noqa: E731
    head = ["scenario", "reached", "collisions", "time [s]", "replans (batch fallbacks)", "latency median [ms]",
            "incremental / batch (all replans)", "incremental-only: latency [ms], / batch", "time / known map",
            "min clearance [m]", "formation RMS [m] (known map)", "known map: time [s]", "APF only (original plan)"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in rows:
        a = r["apf_only"]
        apf = (f"{'reached' if a['reached'] else a['status']}, {a['collisions']} collisions, "
               f"{f(a['time_s'], '.1f')} s")
        lines.append("| " + " | ".join([
            r["scenario"], "yes" if r["reached"] else f"**no** ({r['status']})", str(r["collisions"]),
            f(r["time_s"], ".1f"), f"{r['replans']} ({r['fallbacks']})",
            f(r["replan_latency_ms_median"], ".1f"), f(r["incremental_over_batch"], ".2f"),
            (f"{f(r['incremental_latency_ms_median'], '.1f')}, {f(r['incremental_only_over_batch'], '.2f')}"
             if r["incremental_latency_ms_median"] is not None else "–"),
            f(r["time_ratio_vs_known_map"], ".2f"), f(r["min_clearance_m"], ".3f"),
            f"{f(r['formation_rms_m'], '.3f')} ({f(r['known']['formation_rms_m'], '.3f')})", f(r["known"]["time_s"], ".1f"),
            apf]) + " |")
    moving = [r for r in rows if "untracked" in r]
    if moving:
        lines += ["", "Moving obstacles tracked (maps.mover_tracker, space-time hinges: the rows above) and not (the "
                      "same run with `track_movers=False`: the person is left to the APF and the tube trigger):", "",
                  "| scenario | movers | reached | collisions | time [s] | replans (why) | latency median [ms] | "
                  "incremental / batch | min clearance [m] | formation RMS [m] |", "|" + "---|" * 10]
        for r in moving:
            u = r["untracked"]
            whys = lambda x: ", ".join(x) or "–"  # noqa: E731
            lines.append(f"| {r['scenario']} | tracked | {'yes' if r['reached'] else 'no'} | {r['collisions']} | "
                         f"{f(r['time_s'], '.1f')} | {r['replans']} ({whys(sorted({e['why'] for e in r['replan_events']}))}) | "
                         f"{f(r['replan_latency_ms_median'], '.1f')} | {f(r['incremental_over_batch'], '.2f')} | "
                         f"{f(r['min_clearance_m'], '.3f')} | {f(r['formation_rms_m'], '.3f')} |")
            lines.append(f"| {r['scenario']} | untracked | {'yes' if u['reached'] else 'no'} | {u['collisions']} | "
                         f"{f(u['time_s'], '.1f')} | {u['replans']} ({whys(u['why'])}) | "
                         f"{f(u['replan_latency_ms_median'], '.1f')} | {f(u['incremental_over_batch'], '.2f')} | "
                         f"{f(u['min_clearance_m'], '.3f')} | {f(u['formation_rms_m'], '.3f')} |")
    return "\n".join(lines) + "\n"
