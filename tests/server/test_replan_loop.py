"""The replanning closed loop (server.experiments.replan, issue 16): scans → live map → trigger → iSAM2 → switch."""
from __future__ import annotations

import numpy as np
import pytest

from maps.scenario import load_scenario
from server.experiments.replan import ReplanningLeaders, ReplanParams, run_case


def test_box_the_map_did_not_have_is_seen_and_planned_around():
    """replan_box: the original plan drives r1 through the box (the map lacks it); in the closed loop the LiDAR sees
    it, the planner replans ahead of time (switch after the trigger, continuous at the switch to 1e-6 m, m/s) and
    the team reaches the goal without a collision.  dt 0.05 s keeps the test short (same loop)."""
    sc = load_scenario("replan_box")
    from server.planning import plan_scenario

    orig = plan_scenario(sc).result.trajectories["r1"]
    assert float(np.min(sc.world.distance(orig.positions))) < 0  # the plan crosses the unmapped box
    row = run_case("replan_box", "replan", dt=0.05)
    assert row["reached"] and row["collisions"] == 0, row
    assert 1 <= row["replans"] <= 3, row["replan_events"]
    for ev in row["replan_events"]:
        assert ev["t_switch"] > ev["t"] and ev["status"] == "SUCCEEDED"
        assert ev["switch_error_m"] <= 1e-6 and ev["switch_error_m_s"] <= 1e-6
    assert row["min_clearance_m"] > 0.05


def test_a_goal_sequence_is_replanned_leg_by_leg_in_the_closed_loop():
    """replan_two_goals in tvf sim's closed loop: the box on r1's route of leg 2 is seen and planned around (leg 1,
    0-based, replanned; the leg schedule moves by the replan's shift), the team reaches both goals without a
    collision; the same plan tracked with the APF alone collides (the box is on the route).  dt 0.05 s keeps the
    test short (same loop)."""
    row = run_case("replan_two_goals", "replan", dt=0.05)
    assert row["reached"] and row["collisions"] == 0, row
    ev = row["replan_events"]
    assert ev and all(e["status"] == "SUCCEEDED" for e in ev), ev
    assert any(1 in e["legs_replanned"] for e in ev), ev
    for e in ev:
        assert e["switch_error_m"] <= 1e-6 and e["switch_error_m_s"] <= 1e-6
    apf = run_case("replan_two_goals", "apf_only", dt=0.05)
    assert not (apf["reached"] and apf["collisions"] == 0), apf


def test_a_walking_person_is_tracked_and_planned_around_in_space_time():
    """replan_person: the LiDAR returns no map explains are tracked (maps.mover_tracker); once the person is a
    mover, its prediction near a leader's plan triggers a replan that avoids it where it will be, so the APF never
    has to push a leader out of its tube.  Without the tracker the same run has only tube replans (the APF pushes
    r1 off its plan as the person walks by) and the formation error is larger.  dt 0.05 s (same loop)."""
    row = run_case("replan_person", "replan", dt=0.05)
    assert row["reached"] and row["collisions"] == 0, row
    ev = row["replan_events"]
    assert ev and all(e["why"] == "mover" and e["movers"] == 1 and e["status"] == "SUCCEEDED" for e in ev), ev
    assert all(e["switch_error_m"] <= 1e-6 and e["switch_error_m_s"] <= 1e-6 for e in ev), ev
    blind = run_case("replan_person", "replan", dt=0.05, params=ReplanParams(track_movers=False))
    assert blind["replan_events"] and all(e["why"] == "tube" for e in blind["replan_events"]), blind["replan_events"]
    assert row["formation_rms_m"] < blind["formation_rms_m"], (row["formation_rms_m"], blind["formation_rms_m"])


def _hook_for(name, **prm):
    from server.planning import plan_scenario

    sc = load_scenario(name)
    out = plan_scenario(sc)
    setup = out.setup
    ids = sc.ids
    lead = [ids.index(a) for a in setup.leaders]
    hook = ReplanningLeaders(sc, setup, out.result, ReplanParams(**prm), shape_leaders=(lead[0], lead[1]))

    class _Sim:  # what PlannedLeadersFormation.reset reads
        class team:
            n = len(ids)
        class config:
            dt = 0.05
        n_steps = 600

    _Sim.team.ids = ids
    hook.reset(_Sim)
    return sc, hook


def _noisy_scans(monkeypatch, seed=3, n=6):
    """maps.raycast.scan with ``n`` spurious returns 0.5–1.5 m away on random beams of every scan."""
    import maps.raycast as rc

    rng = np.random.default_rng(seed)
    real = rc.scan

    def noisy(poses, caster, spec, other, **kw):
        R = np.atleast_2d(real(poses, caster, spec, other, **kw)).copy()
        k = rng.integers(0, R.shape[1], size=(R.shape[0], n))
        for i in range(R.shape[0]):
            R[i, k[i]] = rng.uniform(0.5, 1.5, size=n)
        return R

    monkeypatch.setattr(rc, "scan", noisy)


def _drive(hook, sc, T, *, off=(0.0, 0.0)) -> int:
    """Step the hook every 0.2 s with the team where the plan puts it (+ ``off`` for the leaders); returns the
    most observed cells the live map had after a step."""
    ids = sc.ids
    most = 0
    for step in range(int(T / 0.2)):
        t = step * 0.2
        X = np.array([a.start[:2] for a in sc.agents], dtype=float)
        for i, tr in hook.trajectories.items():
            X[i] = np.asarray(tr.sample(t)[0])[:2] + np.asarray(off)
        hook(t, X, np.zeros(len(ids)), None)
        most = max(most, int(hook.live.observed().sum()))
    return most


def test_spurious_returns_do_not_trigger_replans(monkeypatch):
    """Noisy scans, 40 spurious returns 0.5–1.5 m away per scan and robot (replan_person's empty field before the
    person starts): the live map flickers (the other robots' beams clear most such cells at once), nothing stays
    occupied near the route, and no replan is asked for."""
    sc, hook = _hook_for("replan_person")
    _noisy_scans(monkeypatch, n=40)
    most = _drive(hook, sc, 9.0)  # the person starts walking at t = 10 s
    assert most >= 6  # the spurious returns did reach the live map
    assert hook.events == []


def test_replans_are_rate_limited(monkeypatch):
    """Leaders held 0.5 m off their plan (beyond the 0.35 m tube) ask for a replan at every scan; at most one
    per min_interval_s happens, and each succeeds."""
    sc, hook = _hook_for("replan_person", min_interval_s=2.0)
    _noisy_scans(monkeypatch)
    T = 10.0
    _drive(hook, sc, T, off=(0.0, 0.5))
    n = len(hook.events)
    assert 2 <= n <= T / 2.0 + 1, hook.events
    assert all(e["status"] == "SUCCEEDED" and e["why"] == "tube" for e in hook.events), hook.events


def test_moving_obstacles_count_as_obstacles_the_map_lacks(capsys):
    """Scenario.has_obstacles / discovers: replan_person's world is open but for a walking person, so the APF runs
    by default and the team is replanned (tvf sim, tvf demo, tvf bench e2e), as tvf bench replan does; tvf sim
    then reaches the goal without touching the person."""
    from maps.scenario import load_scenario
    from server.cli import main

    person, box, open_ = load_scenario("replan_person"), load_scenario("replan_box"), load_scenario("ch5_gp_case1")
    assert not person.world.has_obstacles and person.has_obstacles and person.discovers
    assert box.discovers and not open_.discovers
    assert main(["sim", "replan_person"]) == 0
    out = capsys.readouterr().out
    assert "novel APF" in out and "reached" in out and " 0 collision(s)" in out, out
