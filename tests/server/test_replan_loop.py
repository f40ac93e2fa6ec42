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


def test_spurious_returns_do_not_start_a_replanning_storm(monkeypatch):
    """Noisy scans with spurious returns near the route: the live map flickers, but replans are rate-limited
    (min_interval_s) and every one succeeds; the count stays within the bound."""
    from server.planning import plan_scenario

    sc = load_scenario("replan_box")
    out = plan_scenario(sc)
    setup = out.setup
    ids = sc.ids
    lead = [ids.index(a) for a in setup.leaders]
    prm = ReplanParams(min_interval_s=2.0)
    hook = ReplanningLeaders(sc, setup, out.result, prm, shape_leaders=(lead[0], lead[1]))

    class _Sim:  # what PlannedLeadersFormation.reset reads
        class team:
            n = len(ids)
        class config:
            dt = 0.05
        n_steps = 400

    _Sim.team.ids = ids
    hook.reset(_Sim)
    rng = np.random.default_rng(3)
    import server.experiments.replan as RP  # noqa: F401
    import maps.raycast as rc

    real = rc.scan

    def noisy(poses, caster, spec, other):
        R = np.atleast_2d(real(poses, caster, spec, other)).copy()
        k = rng.integers(0, R.shape[1], size=(R.shape[0], 6))
        for i in range(R.shape[0]):
            R[i, k[i]] = rng.uniform(0.5, 1.5, size=6)  # spurious returns 0.5–1.5 m away
        return R

    monkeypatch.setattr(rc, "scan", noisy)
    T = 20.0
    X0 = np.array([a.start[:2] for a in sc.agents])
    for step in range(int(T / 0.2)):
        t = step * 0.2
        X = X0 + np.array([0.12 * t, 0.0])  # the team moving along +x
        hook(t, X, np.zeros(len(ids)), None)
    n = len(hook.events)
    assert n >= 2, "the spurious returns should have asked for replans (else the test shows nothing)"
    assert n <= T / prm.min_interval_s + 1, hook.events
    assert all(e["status"] == "SUCCEEDED" for e in hook.events), hook.events
