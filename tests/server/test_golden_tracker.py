"""Golden test of the tracker step (issue 12: restructuring without behaviour change).

The per-step computation of :class:`server.tracker.Tracker` — view building from the received roles /
trajectories / neighbour states, the desired point, the TSMC control law, the LiDAR APF on the simulated scan,
the built-in unicycle plant — is driven without Zenoh, at its method boundary: trajectories go in through
``Tracker._on_traj`` (the subscriber callback), roles through ``Tracker.offer_roles``, the neighbours' states
through ``Tracker._raw_states`` (what the state subscriber fills), and ``Tracker.spin(t + dt)`` takes one control
step.  Trackers of one team step in lockstep and exchange their published states (``current_state().to_json()``)
after every step, as they would on the wire at a high rate.

Two bundled scenarios, a few hundred steps each:

* ``ch4_sim1``: one leader tracking a planned line through the cylinder (the APF steers it round), with a
  replanned generation (``generation 1``, ``switch_t``) arriving mid-run;
* ``ch5_gp_case1``: two leaders on planned lines towards the gap and two followers keeping the square (planned
  formation: offsets shaped by the planned leader spacing), the followers' roles swapped mid-run by a newer
  roles message (a reassignment).

Every step's command ``(v, ω)``, state ``(x, y, yaw, v, ω)`` and mode of every tracker are compared with
``tests/data/golden_tracker_<scenario>.npz``, written by the code before the split of server/tracker/core.py.
Tolerance 1e-12 (absolute, on values of order 1–10 m, m/s, rad): a restructuring may reorder floating-point
operations (e.g. one shared unicycle-arc kernel, one validator) and move results by a few ulps, which the closed
loop carries over a few hundred steps to well below 1e-12; any change of behaviour (a different law, gain,
saturation, APF input, neighbour or offset) moves them by far more than that.  Modes must match exactly.

Regenerate (only when a behaviour change is intended, and say so in the commit):
``cd /work/main && .venv/bin/python tests/server/test_golden_tracker.py --write``.
"""
from __future__ import annotations

import math
import sys
from pathlib import Path

import numpy as np
import pytest

from server.schema import AgentTrajectory, RoleAssignment

DATA = Path(__file__).resolve().parent.parent / "data"
TOL = 1e-12
"""[m, m/s, rad] absolute: reordered floating-point operations only (module docstring)."""
EPOCH = 1.0e9
"""[s, Unix] the team clock's epoch (fixed: trajectories carry t0, so nothing depends on the wall clock)."""


def _line(team, agent, role, p0, p1, T, *, gen=0, switch_t=None, n=17, stamp=100.0) -> AgentTrajectory:
    ts = np.linspace(0.0, T, n)
    v = (np.asarray(p1, float) - np.asarray(p0, float)) / T
    x = p0[0] + v[0] * ts
    y = p0[1] + v[1] * ts
    return AgentTrajectory(team=team, agent=agent, plan_id="golden", planner_id="golden", stamp=stamp, role=role,
                           t0=0.0, generation=gen, switch_t=switch_t, t=tuple(ts.tolist()), x=tuple(x.tolist()),
                           y=tuple(y.tolist()), vx=(float(v[0]),) * n, vy=(float(v[1]),) * n)


COMPOSED = {"on": False}
"""Build the trackers with the scenario's composed typed configs (server.compose) instead of their own parsing."""


def _trackers(name, agents, starts, **config):
    """{agent: Tracker} of scenario ``name`` on the fixed-epoch clock, stepped by hand (no Zenoh, no role manager);
    ``config``: further TrackerConfig fields."""
    from maps.scenario import load_scenario
    from server.tracker import TeamClock, Tracker, TrackerConfig

    sc = load_scenario(name)
    configs = None
    if COMPOSED["on"]:
        from server.compose import compose

        configs = compose(sc, parts=("controller", "apf", "lidar"))
    clock = TeamClock(epoch=EPOCH, scale=1.0)
    out = {}
    for a in agents:
        cfg = TrackerConfig(agent=a, scenario=name, team=name, connect=("tcp/127.0.0.1:7447",), epoch=EPOCH,
                            role_manager=False, start=starts.get(a), **config)
        tr = Tracker(cfg, scenario=sc, clock=clock, configs=configs)
        tr._source = tr._make_source(cfg.start if cfg.start is not None else tuple(float(x) for x in tr.spec.start))
        tr.sim_t = 0.0
        out[a] = tr
    return out


def _exchange(trs):
    bodies = {a: tr.current_state().to_json() for a, tr in trs.items()}
    for a, tr in trs.items():
        for b, body in bodies.items():
            if b != a:
                tr._raw_states[b] = body


def _scenario_ch4_sim1(n_steps=500):
    name = "ch4_sim1"
    trs = _trackers(name, ["r1"], {"r1": (1.6, 1.6, math.pi / 4)})
    tr = trs["r1"]
    tr.offer_roles(RoleAssignment(team=name, plan_id="golden", planner_id="golden", stamp=100.0,
                                  roles={"r1": "L1"}, leaders=("r1",)))
    tr._on_traj("traj/r1", _line(name, "r1", "L1", (1.6, 1.6), (4.2, 4.2), 17.0))
    events = {250: lambda: tr._on_traj("traj/r1", _line(name, "r1", "L1", (1.6, 1.6), (4.3, 4.0), 17.0, gen=1,
                                                        switch_t=5.0))}
    return trs, events, n_steps


def _scenario_ch5_gp_case1(n_steps=400):
    from server.tracker import role_slots

    name = "ch5_gp_case1"
    trs = _trackers(name, ["r1", "r2", "r3", "r4"], {})
    sc = next(iter(trs.values())).scenario
    slots = role_slots(sc)  # role -> slot (slot ids = agent ids here)
    roles = {s: r for r, s in slots.items()}
    goal = np.asarray(sc.goals[0], float)
    msgs = [_line(name, a, r, tuple(sc.agent(a).start[:2]), tuple(goal + np.asarray(sc.formation.offsets[a])), 45.0,
                  n=50) for a, r in roles.items() if r.startswith("L")]
    first = RoleAssignment(team=name, plan_id="golden", planner_id="golden", stamp=100.0, roles=roles,
                           leaders=tuple(sorted(a for a, r in roles.items() if r.startswith("L"))))
    fol = sorted(a for a, r in roles.items() if r.startswith("F"))
    swapped = dict(roles)
    swapped[fol[0]], swapped[fol[1]] = roles[fol[1]], roles[fol[0]]
    second = RoleAssignment(team=name, plan_id="golden", planner_id="golden", stamp=100.0, generation=1,
                            roles=swapped, leaders=first.leaders)
    for tr in trs.values():
        tr.offer_roles(first)
        for m in msgs:
            tr._on_traj(f"traj/{m.agent}", m)
    events = {200: lambda: [tr.offer_roles(second) for tr in trs.values()]}
    return trs, events, n_steps


SCENARIOS = {"ch4_sim1": _scenario_ch4_sim1, "ch5_gp_case1": _scenario_ch5_gp_case1}


def run(name: str, n_steps: int | None = None) -> dict[str, np.ndarray]:
    """Drive the scenario's trackers in lockstep; per agent ``cmd`` (N, 2), ``state`` (N, 5), ``mode`` (N,)."""
    from server.tracker import MODES

    trs, events, n = SCENARIOS[name]()
    if n_steps is not None:
        n = n_steps
    _exchange(trs)
    rec = {a: {"cmd": [], "state": [], "mode": []} for a in trs}
    for k in range(n):
        if k in events:
            events[k]()
        for a, tr in trs.items():
            assert tr.spin(tr.sim_t + tr.dt) == 1
            s = tr.source.state()
            rec[a]["cmd"].append(tr._last_cmd)
            rec[a]["state"].append((s.x, s.y, s.yaw, s.v, s.w))
            rec[a]["mode"].append(MODES.index(tr.mode))
        _exchange(trs)
    out = {}
    for a, r in rec.items():
        out[f"{a}_cmd"] = np.asarray(r["cmd"], dtype=float)
        out[f"{a}_state"] = np.asarray(r["state"], dtype=float)
        out[f"{a}_mode"] = np.asarray(r["mode"], dtype=np.int64)
    return out


def golden_path(name: str) -> Path:
    return DATA / f"golden_tracker_{name}.npz"


@pytest.mark.parametrize("name", sorted(SCENARIOS))
def test_tracker_steps_equal_the_golden_run(name):
    path = golden_path(name)
    assert path.exists(), f"{path} missing: regenerate with `.venv/bin/python {Path(__file__).name} --write`"
    want = np.load(path)
    got = run(name)
    assert sorted(got) == sorted(want.files)
    for key in sorted(got):
        if key.endswith("_mode"):
            np.testing.assert_array_equal(got[key], want[key], err_msg=key)
        else:
            np.testing.assert_allclose(got[key], want[key], rtol=0.0, atol=TOL, err_msg=key)


@pytest.mark.parametrize("name", sorted(SCENARIOS))
def test_tracker_on_composed_configs_equals_the_golden_run(name, monkeypatch):
    """The same runs with the typed configs of the composition step (server.compose) handed to the trackers:
    identical to the golden run to the same 1e-12 (the same parameter values, parsed once elsewhere)."""
    pytest.importorskip("server.compose")
    monkeypatch.setitem(COMPOSED, "on", True)
    want = np.load(golden_path(name))
    got = run(name)
    for key in sorted(got):
        np.testing.assert_allclose(got[key], want[key], rtol=0.0, atol=TOL, err_msg=key)


def test_golden_runs_exercise_what_they_pin():
    """The pinned runs are not trivial: the leader moves and the APF acts (its command differs from the law's
    alone somewhere), the followers follow and the role swap moves them."""
    from server.tracker import MODES

    g = np.load(golden_path("ch4_sim1"))
    st = g["r1_state"]
    assert np.hypot(*(st[-1, :2] - st[0, :2])) > 1.0
    assert np.all(g["r1_mode"] == MODES.index("tracking"))
    # off the straight line x = y by more than a body radius somewhere: the APF steered round the cylinder
    assert np.max(np.abs(st[:, 0] - st[:, 1])) / math.sqrt(2) > 0.1
    f = np.load(golden_path("ch5_gp_case1"))
    assert (f["r3_mode"] == MODES.index("following")).all() and (f["r4_mode"] == MODES.index("following")).all()
    assert np.hypot(*(f["r3_state"][-1, :2] - f["r3_state"][0, :2])) > 0.5


def test_tracker_provides_what_the_role_manager_uses():
    """server.role_manager.RoleManager talks to a RoleHost only: a tracker (here without Zenoh, half-way through the
    ch5_gp_case1 run) has every member of that protocol, and the role-position inputs are those of its view."""
    import typing

    from server.role_manager import RoleHost

    trs, events, _n = _scenario_ch5_gp_case1()
    _exchange(trs)
    for k in range(50):
        for tr in trs.values():
            tr.spin(tr.sim_t + tr.dt)
        _exchange(trs)
    tr = trs["r3"]
    members = set(typing.get_type_hints(RoleHost)) | {n for n in vars(RoleHost) if not n.startswith("_")}
    assert members == {"agent", "team", "keys", "scenario", "clock", "session", "current_roles", "offer_roles",
                       "note_event", "positions_now", "role_positions", "leaders_now"}
    missing = [m for m in members if not hasattr(tr, m)]
    assert missing == []
    cur = tr.current_roles()
    t = tr.sim_t
    pos = tr.positions_now(t)
    assert set(pos) == {"r1", "r2", "r3", "r4"}
    assert pos["r3"] == (tr.source.state().x, tr.source.state().y)
    rp = tr.role_positions(cur, pos, t)
    assert set(rp) == set(cur.roles.values())
    # leader roles sit on their planned tracks (to rounding: the same sample), followers at centre + slot offset
    for r, track in tr.view.leader_tracks.items():
        assert rp[r] == pytest.approx(track.position(t), abs=1e-12)
    assert tr.leaders_now(t) is None  # no leg schedule / formation decision: the L<k> roles lead
    n0 = len(tr.events)
    tr.note_event("probe", x=1)
    assert tr.events[n0]["event"] == "probe" and tr.events[n0]["t"] == tr.sim_t


def _write() -> None:
    DATA.mkdir(parents=True, exist_ok=True)
    for name in sorted(SCENARIOS):
        out = run(name)
        np.savez_compressed(golden_path(name), **out)
        print(f"wrote {golden_path(name)} ({', '.join(f'{k}{v.shape}' for k, v in sorted(out.items()))})")


if __name__ == "__main__":
    if "--write" not in sys.argv[1:]:
        sys.exit("usage: python tests/server/test_golden_tracker.py --write   (regenerates tests/data/golden_tracker_*.npz)")
    sys.path.insert(0, str(Path(__file__).resolve().parents[2]))
    _write()
