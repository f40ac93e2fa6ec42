"""Planner service over loopback Zenoh: bad input -> reply_err {code, name, message}, and the service keeps
serving; path traversal; limits; unsuccessful plans; busy/shutdown; publishing with late joiners."""
from __future__ import annotations

import json
import os
import threading
import time

import pytest
import yaml

from server import errors as E
from server.client import LatestFollower, fetch_latest, list_planners
from server.config import Limits
from server.keyexpr import Keys
from server.planner_service import straight_line_planner
from server.schema import AgentTrajectory, ErrorReply, PlanReply, RoleAssignment

from conftest import wait_planners, wait_until  # noqa: E402  (tests/server/conftest.py)

REQ = "tvf.plan_request/1"
KEYS = Keys()
LIMITS = Limits(max_request_bytes=64 * 1024, max_agents=8, max_grid_cells=1_000_000, max_support_states=2000,
                max_timeout_s=60.0, default_timeout_s=10.0)


def inline_doc(**over) -> dict:
    doc = {"schema": "tvf.scenario/1", "name": "tiny",
           "world": {"bounds": [0, 0, 4, 4], "resolution": 0.1,
                     "obstacles": [{"type": "circle", "center": [2.0, 2.0], "radius": 0.5}]},
           "team": [{"id": "a1", "type": "burger", "start": [0.5, 0.5]},
                    {"id": "a2", "type": "burger", "start": [0.5, 1.5]}],
           "goals": [[3.5, 3.5]],
           "formation": {"offsets": {"a1": [0.0, 0.0], "a2": [0.0, -1.0]}}}
    doc.update(over)
    return doc


def ask(session, payload, key: str = KEYS.plan, timeout: float = 10.0):
    """Send one query; returns ("ok", dict) or ("err", dict); fails when there is not exactly one reply."""
    body = payload if isinstance(payload, bytes) else json.dumps(payload).encode()
    replies = list(session.get(key, payload=body, timeout=timeout))
    assert len(replies) == 1, f"expected exactly one reply, got {len(replies)}"
    r = replies[0]
    if r.ok is not None:
        return "ok", json.loads(r.ok.payload.to_bytes())
    return "err", json.loads(r.err.payload.to_bytes())


GOOD = {"schema": REQ, "scenario": "ch5_gp_case1"}


def assert_good(session):
    kind, d = ask(session, GOOD)
    assert kind == "ok", d
    rep = PlanReply.from_dict(d)
    assert rep.status == "SUCCEEDED" and rep.scenario == "ch5_gp_case1" and rep.agents == ("r1", "r2", "r3", "r4")
    return rep


def expect_error(session, payload, name: str, key: str = KEYS.plan) -> ErrorReply:
    kind, d = ask(session, payload, key)
    assert kind == "err", f"expected {name}, got a reply: {str(d)[:300]}"
    err = ErrorReply.from_dict(d)
    assert err.name == name, err
    assert err.code == E.BY_NAME[name].code
    assert err.message
    return err


def _nan_bytes(field: str) -> bytes:
    return json.dumps({"schema": REQ, "scenario": "ch5_gp_case1", "options": {"timeout_s": 1.0}}).replace(
        '"timeout_s": 1.0', f'"timeout_s": {field}').encode()


BAD_CASES = [
    ("not-json", b"{not json", "MALFORMED_JSON"),
    ("not-utf8", b"\xff\xfe\x00", "MALFORMED_JSON"),
    ("empty", b"", "MALFORMED_JSON"),
    ("array", b"[1, 2, 3]", "MALFORMED_JSON"),
    ("wrong-version", {"schema": "tvf.plan_request/2", "scenario": "ch5_gp_case1"}, "SCHEMA_VERSION"),
    ("no-schema", {"scenario": "ch5_gp_case1"}, "SCHEMA_VERSION"),
    ("other-message", {"schema": "tvf.robot_state/1", "scenario": "ch5_gp_case1"}, "SCHEMA_VERSION"),
    ("unknown-key", {"schema": REQ, "scenario": "ch5_gp_case1", "colour": "red"}, "INVALID_MESSAGE"),
    ("unknown-option", {"schema": REQ, "scenario": "ch5_gp_case1", "options": {"fast": True}}, "INVALID_MESSAGE"),
    ("wrong-type", {"schema": REQ, "scenario": 42}, "INVALID_MESSAGE"),
    ("both-sources", {"schema": REQ, "scenario": "ch5_gp_case1", "inline": inline_doc()}, "INVALID_MESSAGE"),
    ("bad-team-id", {"schema": REQ, "scenario": "ch5_gp_case1", "team": "a/b"}, "INVALID_MESSAGE"),
    ("unknown-scenario", {"schema": REQ, "scenario": "no_such_scenario"}, "UNKNOWN_SCENARIO"),
    ("not-a-scenario-path", {"schema": REQ, "scenario": "/etc/passwd"}, "UNKNOWN_SCENARIO"),
    ("traversal-relative", {"schema": REQ, "scenario": "../../../../../../etc/passwd.yaml"}, "MAP_PATH_FORBIDDEN"),
    ("traversal-absolute", {"schema": REQ, "scenario": "/etc/hosts.yaml"}, "MAP_PATH_FORBIDDEN"),
    ("traversal-via-bundled", {"schema": REQ, "scenario": "../../../../../../../etc/x.yml"}, "MAP_PATH_FORBIDDEN"),
    ("inline-map-traversal", {"schema": REQ, "inline": inline_doc(world={"map": "../../../../../../etc/passwd"})},
     "MAP_PATH_FORBIDDEN"),
    ("inline-map-absolute", {"schema": REQ, "inline": inline_doc(world={"map": "/etc/passwd"})}, "MAP_PATH_FORBIDDEN"),
    ("inline-map-missing", {"schema": REQ, "inline": inline_doc(world={"map": "no_such_map"})}, "MAP_NOT_FOUND"),
    ("nan-literal", _nan_bytes("NaN"), "NON_FINITE"),
    ("infinity-literal", _nan_bytes("-Infinity"), "NON_FINITE"),
    ("overflow-number", _nan_bytes("1e999"), "NON_FINITE"),
    ("nan-in-inline", json.dumps({"schema": REQ, "inline": inline_doc()}).replace("[0.5, 0.5]", "[NaN, 0.5]").encode(),
     "NON_FINITE"),
    ("start-in-collision", {"schema": REQ, "inline": inline_doc(team=[{"id": "a1", "type": "burger", "start": [2.0, 2.1]}],
                                                                formation={"offsets": {"a1": [0, 0]}})},
     "START_GOAL_IN_COLLISION"),
    ("goal-in-collision", {"schema": REQ, "inline": inline_doc(goals=[[2.0, 2.0]])}, "START_GOAL_IN_COLLISION"),
    ("invalid-scenario", {"schema": REQ, "inline": {"schema": "tvf.scenario/1", "name": "x", "world": {}}},
     "INVALID_SCENARIO"),
    ("too-many-agents", {"schema": REQ, "inline": {k: v for k, v in inline_doc(
        team=[{"id": f"a{i}", "type": "burger", "start": [0.3 + 0.35 * i, 0.3]} for i in range(9)]).items()
        if k not in ("formation", "goals")}}, "LIMIT_EXCEEDED"),
    ("too-many-cells", {"schema": REQ, "inline": inline_doc(world={"bounds": [0, 0, 400, 400], "resolution": 0.1})},
     "LIMIT_EXCEEDED"),
    ("too-many-support-states", {"schema": REQ, "scenario": "ch5_gp_case1", "options": {"planner": {"n_support": 1000}}},
     "LIMIT_EXCEEDED"),
    ("timeout-above-limit", {"schema": REQ, "scenario": "ch5_gp_case1", "options": {"timeout_s": 3600}},
     "LIMIT_EXCEEDED"),
    ("oversize", {"schema": REQ, "scenario": "ch5_gp_case1", "request_id": "x", "options": {"planner": {"pad": "x" * 70000}}},
     "REQUEST_TOO_LARGE"),
]

@pytest.fixture
def svc_session(make_service, client_session):
    svc = make_service("pa", limits=LIMITS)
    assert wait_planners(client_session, ["pa"])
    return svc, client_session


@pytest.mark.parametrize("name,payload,expected", BAD_CASES, ids=[c[0] for c in BAD_CASES])
def test_bad_request_gets_reply_err_and_service_keeps_serving(svc_session, name, payload, expected):
    svc, s = svc_session
    err = expect_error(s, payload, expected)
    assert err.planner_id == "pa"
    assert err.result is None
    assert_good(s)  # the next request is served correctly


def test_error_reply_echoes_request_id_when_readable(svc_session):
    _, s = svc_session
    err = expect_error(s, {"schema": REQ, "scenario": "nope", "request_id": "req_7"}, "UNKNOWN_SCENARIO")
    assert err.request_id == "req_7"


def test_both_queryables_answer_and_reply_key(svc_session):
    _, s = svc_session
    for key in (KEYS.plan, KEYS.planner_plan("pa")):
        replies = list(s.get(key, payload=json.dumps(GOOD).encode(), timeout=10))
        assert len(replies) == 1 and replies[0].ok is not None
        assert str(replies[0].ok.key_expr) == key
        assert PlanReply.from_dict(json.loads(replies[0].ok.payload.to_bytes())).planner_id == "pa"
    assert not list(s.get(KEYS.planner_plan("other"), payload=json.dumps(GOOD).encode(), timeout=0.5))


def test_inline_scenario_and_request_options(svc_session):
    _, s = svc_session
    kind, d = ask(s, {"schema": REQ, "inline": inline_doc(), "team": "blue", "request_id": "r1",
                      "options": {"include_trajectory": False, "publish": False, "planner": {"n_support": 12}}})
    assert kind == "ok", d
    rep = PlanReply.from_dict(d)
    assert (rep.request_id, rep.team, rep.scenario, rep.agents) == ("r1", "blue", "tiny", ("a1", "a2"))
    assert rep.trajectory is None and rep.published is False
    kind, d = ask(s, {"schema": REQ, "inline": inline_doc(), "options": {"planner": {"n_support": 12}}})
    rep = PlanReply.from_dict(d)
    assert rep.team == "tiny" and rep.published
    assert len(rep.trajectory["agents"]["a1"]["t"]) == 12  # the planner got the n_support override


def _write_scenario(folder, name="mine", **over):
    folder.mkdir(parents=True, exist_ok=True)
    p = folder / f"{name}.yaml"
    p.write_text(yaml.safe_dump(inline_doc(name=name, **over)))
    return p


def test_scenario_paths_only_in_allowed_folders(make_service, client_session, tmp_path):
    allowed = tmp_path / "allowed"
    outside = _write_scenario(tmp_path / "outside", "elsewhere")
    inside = _write_scenario(allowed, "mine")
    _write_scenario(allowed / "sub", "deep")
    (allowed / "link.yaml").symlink_to(outside)
    # a scenario file inside an allowed folder whose map points outside of it
    (tmp_path / "outside" / "m.yaml").write_text("image: m.pgm\nresolution: 0.1\norigin: [0, 0, 0]\n")
    _write_scenario(allowed, "escape", world={"map": "../outside/m.yaml"})
    make_service("pa", map_folders=(str(allowed),))
    s = client_session
    assert wait_planners(s, ["pa"])
    for ref in (str(inside), "mine", "sub/deep.yaml", str(allowed / "sub" / ".." / "mine.yaml")):
        kind, d = ask(s, {"schema": REQ, "scenario": ref})
        assert kind == "ok", (ref, d)
    for ref in (str(outside), "../outside/elsewhere.yaml", "link.yaml", str(allowed / ".." / "outside" / "elsewhere.yaml"),
                "escape"):
        expect_error(s, {"schema": REQ, "scenario": ref}, "MAP_PATH_FORBIDDEN")
    expect_error(s, {"schema": REQ, "scenario": "absent.yaml"}, "MAP_NOT_FOUND")
    expect_error(s, {"schema": REQ, "scenario": "absent"}, "UNKNOWN_SCENARIO")
    assert_good(s)


def test_map_image_outside_the_allowed_folders_is_forbidden_and_not_revealed(make_service, client_session, tmp_path):
    """A map YAML inside an allowed folder whose image is absolute, ../ or a FIFO: refused, no server path leaked."""
    import numpy as np

    from maps.grid import OccupancyGrid
    from maps.mapserver import write_map

    allowed, outside = tmp_path / "allowed", tmp_path / "outside"
    allowed.mkdir()
    outside.mkdir()
    grid = OccupancyGrid(data=np.zeros((40, 40), np.int16), resolution=0.1, origin=(0.05, 0.05))
    write_map(outside / "secret.yaml", grid)
    write_map(allowed / "room.yaml", grid)
    text = (allowed / "room.yaml").read_text()
    (allowed / "abs.yaml").write_text(text.replace("image: room.pgm", f"image: {outside / 'secret.pgm'}"))
    (allowed / "rel.yaml").write_text(text.replace("image: room.pgm", "image: ../outside/secret.pgm"))
    os.mkfifo(allowed / "pipe.pgm")
    (allowed / "fifo.yaml").write_text(text.replace("image: room.pgm", "image: pipe.pgm"))
    for m in ("room", "abs", "rel", "fifo"):
        _write_scenario(allowed, f"s_{m}", world={"map": f"{m}.yaml"},
                        team=[{"id": "a1", "type": "burger", "start": [0.5, 0.5]},
                              {"id": "a2", "type": "burger", "start": [0.5, 1.5]}])
    make_service("pimg", map_folders=(str(allowed),))
    s = client_session
    assert wait_planners(s, ["pimg"])
    kind, d = ask(s, {"schema": REQ, "scenario": "s_room"})
    assert kind == "ok", d
    for m in ("abs", "rel", "fifo"):
        err = expect_error(s, {"schema": REQ, "scenario": f"s_{m}"}, "MAP_PATH_FORBIDDEN")
        assert str(tmp_path) not in err.message, err.message
    assert_good(s)


def test_bundled_map_reference_in_inline_scenario(svc_session):
    _, s = svc_session
    doc = yaml.safe_load(open(os.path.join(os.path.dirname(__file__), "..", "..", "maps", "data", "scenarios",
                                           "map_arena5.yaml")))
    kind, d = ask(s, {"schema": REQ, "inline": doc})
    assert kind == "ok", d
    assert PlanReply.from_dict(d).scenario == "map_arena5"


# ---------------------------------------------------------------- planner outcomes and exceptions
def _failing_planner(status):
    def fn(job):
        out = straight_line_planner(job)
        out.update(status=status, message=f"forced {status}", iterations=7)
        return out
    return fn


@pytest.mark.parametrize("status,name", [("NOT_CONVERGED", "PLAN_NOT_CONVERGED"), ("IN_COLLISION", "PLAN_IN_COLLISION"),
                                         ("TIMED_OUT", "PLAN_TIMED_OUT")])
def test_unsuccessful_plan_is_reply_err_with_result_and_nothing_published(make_service, client_session, status, name):
    make_service("pa", planner=_failing_planner(status))
    s = client_session
    assert wait_planners(s, ["pa"])
    err = expect_error(s, GOOD, name)
    assert err.result is not None and err.result.status == status and err.result.iterations == 7
    assert set(err.result.trajectory["agents"]) == {"r1", "r2", "r3", "r4"}  # a failed result keeps its trajectories
    assert err.result.published is False
    assert fetch_latest(s, KEYS.team_trajectories("ch5_gp_case1"), timeout_s=0.5) == {}


def test_planner_exceptions_map_to_codes_and_service_survives(make_service, client_session):
    from planner.errors import GoalOutsideMapError, InvalidParameterError, StartInCollisionError

    raised = iter([StartInCollisionError("start of r1 in collision"), InvalidParameterError("qc must be > 0"),
                   GoalOutsideMapError("goal outside"), ZeroDivisionError("bug")])

    def planner(job):
        exc = next(raised, None)
        if exc is not None:
            raise exc
        return straight_line_planner(job)

    svc = make_service("pa", planner=planner)
    s = client_session
    assert wait_planners(s, ["pa"])
    for name in ("START_IN_COLLISION", "INVALID_PLANNER_PARAMETER", "GOAL_OUTSIDE_MAP", "INTERNAL_ERROR"):
        err = expect_error(s, GOOD, name)
    assert "ZeroDivisionError" in err.message
    assert_good(s)
    assert svc.stats["errors"] == 4 and svc.stats["replied"] == 1


def test_invalid_planner_output_is_internal_error(make_service, client_session):
    make_service("pa", planner=lambda job: {"status": "SUCCEEDED", "trajectory": {"schema": "tvf.trajectory/1",
                                                                                   "agents": {"r1": {"t": [0, 1]}}}})
    assert wait_planners(client_session, ["pa"])
    err = expect_error(client_session, GOOD, "INTERNAL_ERROR")
    assert "planner returned an invalid result" in err.message


# ---------------------------------------------------------------- queue, busy, shutdown
def _blocking_planner(release: threading.Event, entered: threading.Event):
    def fn(job):
        entered.set()
        release.wait(10)
        return straight_line_planner(job)
    return fn


def test_busy_when_queue_full_then_serves_again(make_service, sessions):
    release, entered = threading.Event(), threading.Event()
    make_service("pa", planner=_blocking_planner(release, entered), workers=1, max_pending=1)
    s1, s2 = sessions("client"), sessions("client")
    assert wait_planners(s1, ["pa"])
    first = {}
    t = threading.Thread(target=lambda: first.update(r=ask(s1, GOOD)))
    t.start()
    try:
        assert entered.wait(10)
        expect_error(s2, GOOD, "SERVICE_BUSY")
    finally:
        release.set()
        t.join(15)
    assert first["r"][0] == "ok"
    assert_good(s2)


def test_close_finishes_queued_and_running_queries(make_service, sessions):
    release, entered = threading.Event(), threading.Event()

    def planner(job):
        entered.set()
        job.cancel.wait(10)  # a planner that honours cancellation
        out = straight_line_planner(job)
        out["status"] = "CANCELLED" if job.cancel.is_set() else "SUCCEEDED"
        return out

    svc = make_service("pa", planner=planner, workers=1, max_pending=8)
    s1, s2 = sessions("client"), sessions("client")
    assert wait_planners(s1, ["pa"])
    results = {}
    t1 = threading.Thread(target=lambda: results.update(a=ask(s1, GOOD)))
    t1.start()
    assert entered.wait(10)
    t2 = threading.Thread(target=lambda: results.update(b=ask(s2, GOOD)))
    t2.start()
    assert wait_until(lambda: svc.stats["received"] >= 2, 10)
    t0 = time.monotonic()
    svc.close(timeout_s=5)
    t1.join(10)
    t2.join(10)
    assert not t1.is_alive() and not t2.is_alive()
    assert time.monotonic() - t0 < 10  # nothing waited for a query timeout
    assert results["a"][0] == "err" and results["a"][1]["name"] == "PLAN_CANCELLED"
    assert results["b"][0] == "err" and results["b"][1]["name"] == "SHUTTING_DOWN"
    assert wait_planners(s1, ["pa"], present=False)
    release.set()


# ---------------------------------------------------------------- publishing and late joiners
def test_publishes_trajectories_and_roles_and_late_joiner_gets_latest(make_service, sessions):
    make_service("pa")
    early = sessions("client")
    assert wait_planners(early, ["pa"])
    got = []
    sub = early.declare_subscriber(KEYS.team_trajectories("ch5_gp_case1"), lambda smp: got.append(str(smp.key_expr)))
    try:
        rep1 = assert_good(early)
        assert wait_until(lambda: len(got) >= 4, 10)
        assert sorted(got[:4]) == [KEYS.trajectory("ch5_gp_case1", a) for a in ("r1", "r2", "r3", "r4")]
    finally:
        sub.undeclare()
    rep2 = assert_good(early)  # a newer plan replaces the older one in the cache
    late = sessions("client")  # joins after both plans were published
    latest = fetch_latest(late, KEYS.team_trajectories("ch5_gp_case1"))
    assert sorted(latest) == [KEYS.trajectory("ch5_gp_case1", a) for a in ("r1", "r2", "r3", "r4")]
    for key, m in latest.items():
        assert isinstance(m, AgentTrajectory) and m.plan_id == rep2.plan_id != rep1.plan_id
        assert m.entry() == {k: v for k, v in rep2.trajectory["agents"][m.agent].items()}
    roles = fetch_latest(late, KEYS.roles("ch5_gp_case1"))
    (ra,) = roles.values()
    assert isinstance(ra, RoleAssignment) and ra.plan_id == rep2.plan_id and ra.roles == rep2.roles
    assert ra.formation == "square" and set(ra.leaders) == {"r1", "r2", "r3", "r4"}
    with LatestFollower(late, KEYS.all_roles) as f:
        assert f.wait_for(lambda d: KEYS.roles("ch5_gp_case1") in d, 5)
        rep3 = assert_good(early)
        assert f.wait_for(lambda d: d[KEYS.roles("ch5_gp_case1")].plan_id == rep3.plan_id, 10)


def test_late_joiner_with_two_planners_gets_newest(make_service, sessions):
    make_service("pa")
    make_service("pb")
    s = sessions("client")
    assert wait_planners(s, ["pa", "pb"])
    _, d1 = ask(s, GOOD, KEYS.planner_plan("pa"))
    _, d2 = ask(s, GOOD, KEYS.planner_plan("pb"))
    latest = fetch_latest(sessions("client"), KEYS.roles("ch5_gp_case1"))
    assert [m.plan_id for m in latest.values()] == [d2["plan_id"]]
    assert latest[KEYS.roles("ch5_gp_case1")].planner_id == "pb"


def test_liveliness_token_follows_service_lifetime(make_service, client_session):
    svc = make_service("pz")
    assert wait_planners(client_session, ["pz"])
    assert "pz" in list_planners(client_session)
    svc.close()
    assert wait_planners(client_session, ["pz"], present=False)


# ---------------------------------------------------------------- the real planner
def test_real_planner_end_to_end(make_service, sessions):
    """GPMP2 through the service on ch5_gp_case1: leaders planned and published, the whole team's roles
    published, trajectories start at the leaders' starts (start prior σ = 1 mm)."""
    from maps.scenario import load_scenario
    from server.planner_service import gpmp2_planner

    make_service("preal", planner=gpmp2_planner)
    s = sessions()
    assert wait_planners(s, ["preal"])
    kind, d = ask(s, {"schema": REQ, "scenario": "ch5_gp_case1", "options": {"timeout_s": 30}}, timeout=60)
    assert kind == "ok", d
    rep = PlanReply.from_dict(d)
    assert rep.status == "SUCCEEDED" and rep.min_clearance_m > 0
    assert sorted(rep.roles.values()) == ["F1", "F2", "L1", "L2"]
    leaders = [a for a, r in rep.roles.items() if r.startswith("L")]
    latest = fetch_latest(s, KEYS.team_trajectories("ch5_gp_case1"))
    assert sorted(latest) == sorted(KEYS.trajectory("ch5_gp_case1", a) for a in leaders)
    sc = load_scenario("ch5_gp_case1")
    for m in latest.values():
        start = sc.agent(m.agent).start
        assert abs(m.x[0] - start[0]) < 0.01 and abs(m.y[0] - start[1]) < 0.01  # 10 σ of the start prior
    (ra,) = fetch_latest(s, KEYS.roles("ch5_gp_case1")).values()
    assert ra.roles == rep.roles and list(ra.leaders) == rep.trajectory["leaders"]
    err = expect_error(s, {"schema": REQ, "scenario": "ch5_gp_case1", "options": {"planner": {"bogus": 1}}},
                       "INVALID_PLANNER_PARAMETER")
    assert "bogus" in err.message


@pytest.mark.parametrize("key", ["tvf/v1/*/pw/plan", "**/pw/plan", "tvf/v1/**", "tvf/v1/planners/*/plan", "tvf/v1/plan"])
def test_wildcard_query_keys_get_exactly_one_reply_and_one_plan(make_service, client_session, key):
    """Zenoh refuses a reply key outside the query's expression, and a query matching both queryables would
    otherwise be planned twice: every key form gets one successful plan reply, from one plan.  (``tvf/v1/**`` also
    reaches the last-value caches of other services and trackers on the shared router: only plan replies count.)"""
    svc = make_service("pw")
    s = client_session
    assert wait_planners(s, ["pw"])
    before = dict(svc.stats)
    replies = list(s.get(key, payload=json.dumps(GOOD).encode(), timeout=10.0))
    plans = [json.loads(r.ok.payload.to_bytes()) for r in replies if r.ok is not None]
    plans = [d for d in plans if d.get("schema") == "tvf.plan_reply/1" and d.get("planner_id") == "pw"]
    assert len(plans) == 1, f"expected one plan reply from pw, got {len(plans)} of {len(replies)} replies"
    assert wait_until(lambda: svc.stats["replied"] == before["replied"] + 1, timeout_s=5.0)
    assert svc.stats["received"] == before["received"] + 1   # planned once


def test_real_planner_publishes_the_leg_schedule(make_service, sessions):
    """A three-goal scenario: the service publishes tvf.legs/1 (three legs, leaders per leg) beside the roles."""
    from server.planner_service import gpmp2_planner

    make_service("plegs", planner=gpmp2_planner)
    s = sessions()
    assert wait_planners(s, ["plegs"])
    kind, d = ask(s, {"schema": REQ, "scenario": "ch5_three_goals", "options": {"timeout_s": 60}}, timeout=90)
    assert kind == "ok", d
    rep = PlanReply.from_dict(d)
    (legs,) = fetch_latest(s, KEYS.legs("ch5_three_goals")).values()
    assert legs.plan_id == rep.plan_id and len(legs.legs) == 3
    assert [lg.index for lg in legs.legs] == [0, 1, 2]
    assert all(lg.t_end > lg.t_start for lg in legs.legs)


def test_real_planner_unreachable_goal_is_plan_no_path(make_service, sessions):
    """A wall sealing the goal: the GPMP2 service answers PLAN_NO_PATH (214) naming the agent and the cut."""
    from server.planner_service import gpmp2_planner

    make_service("pnp", planner=gpmp2_planner)
    s = sessions()
    assert wait_planners(s, ["pnp"])
    doc = inline_doc(world={"bounds": [0, 0, 4, 4], "resolution": 0.05,
                            "obstacles": [{"type": "wall", "start": [2.0, 0.0], "end": [2.0, 4.0], "thickness": 0.1}]},
                     goals=[[3.5, 2.0]], team=[{"id": "a1", "type": "burger", "start": [0.5, 2.0]}], formation=None)
    doc.pop("formation")
    doc["team"][0]["goals"] = doc.pop("goals")
    err = expect_error(s, {"schema": REQ, "inline": doc, "options": {"timeout_s": 30}}, "PLAN_NO_PATH")
    assert err.code == 214 and "'a1'" in err.message and "cut near" in err.message
    assert err.result is not None and err.result.status == "NO_PATH" and err.result.published is False


def test_world_sdf_is_shared_between_equal_worlds_only():
    """server.planning.world_sdf: equal worlds (parsed twice) share one SDF; a changed obstacle does not."""
    import numpy as np

    from maps.scenario import load_scenario
    from server.planning import world_sdf

    a, b = load_scenario("ch5_gp_case1"), load_scenario("ch5_gp_case1")
    c = load_scenario("ch5_gp_case3")
    sa, sb, sc = world_sdf(a.world, a.resolution), world_sdf(b.world, b.resolution), world_sdf(c.world, c.resolution)
    assert sa is sb and sa is not sc
    assert np.array_equal(sa.values, a.world.sdf(a.resolution).values)
    assert world_sdf(a.world, 0.1) is not sa  # resolution is part of the key
