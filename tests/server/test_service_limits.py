"""Planner service hardening (issue 13): every exception class a client can provoke is answered with its documented
code (INTERNAL_ERROR only for bugs), the cost model refuses requests before any work, the time budget covers world
building, cancellation frees the worker, caches are bounded in bytes, and ``--log-format`` writes one line per
request.  Most cases go through :meth:`PlannerService.process` (no Zenoh); cancellation and the log format run
over loopback."""
from __future__ import annotations

import json
import os
import subprocess
import sys
import threading
import time
import tracemalloc
from pathlib import Path

import pytest

from server import errors as E
from server.config import Limits, ServiceConfig
from server.planner_service import PLANNER_DEFAULTS, PlannerService, estimate_memory, straight_line_planner
from server.schema import ErrorReply

from conftest import wait_planners, wait_until  # noqa: E402  (tests/server/conftest.py)

ROOT = Path(__file__).resolve().parents[2]
REQ = "tvf.plan_request/1"


def tiny(**over) -> dict:
    doc = {"schema": "tvf.scenario/1", "name": "tiny",
           "world": {"bounds": [0, 0, 4, 4], "resolution": 0.1,
                     "obstacles": [{"type": "circle", "center": [2.0, 2.0], "radius": 0.5}]},
           "team": [{"id": "a1", "type": "burger", "start": [0.5, 0.5]},
                    {"id": "a2", "type": "burger", "start": [0.5, 1.5]}],
           "goals": [[3.5, 3.5]],
           "formation": {"offsets": {"a1": [0.0, 0.0], "a2": [0.0, -1.0]}}}
    doc.update(over)
    return doc


@pytest.fixture(scope="module")
def svc():
    return PlannerService(None, ServiceConfig(id="plim"), planner=straight_line_planner)


def answer(svc, payload) -> tuple[bool, dict]:
    body = payload if isinstance(payload, bytes) else json.dumps(payload).encode()
    out = svc.process(body)
    return out.ok, json.loads(out.payload)


def expect(svc, payload, name: str) -> ErrorReply:
    ok, d = answer(svc, payload)
    assert not ok, f"expected {name}, got a plan"
    err = ErrorReply.from_dict(d)
    assert (err.name, err.code) == (name, E.BY_NAME[name].code), err
    for p in (str(ROOT), str(ROOT / "maps" / "data")):  # never a server path
        assert p not in err.message, err.message
    return err


def big_int_request(where: str, digits: int = 400) -> bytes:
    n = "9" * digits
    bodies = {
        "timeout": f'{{"schema":"{REQ}","scenario":"ch5_gp_case1","options":{{"timeout_s":{n}}}}}',
        "n_support": f'{{"schema":"{REQ}","scenario":"ch5_gp_case1","options":{{"planner":{{"n_support":{n}}}}}}}',
        "start": json.dumps({"schema": REQ, "inline": tiny()}).replace("[0.5, 0.5]", f"[{n}, 0.5]"),
        "bounds": json.dumps({"schema": REQ, "inline": tiny()}).replace("[0, 0, 4, 4]", f"[0, 0, {n}, 4]"),
    }
    return bodies[where].encode()


# ---------------------------------------------------------------- one test per exception class of the report
@pytest.mark.parametrize("where", ["timeout", "n_support", "start", "bounds"])
def test_integer_beyond_float_range_is_non_finite(svc, where):
    """OverflowError in schema conversion and limit checks (the docs promise NON_FINITE)."""
    err = expect(svc, big_int_request(where), "NON_FINITE")
    assert "float range" in err.message


def test_integer_over_4300_digits_is_non_finite_not_a_loader_value_error(svc):
    expect(svc, big_int_request("timeout", 4400), "NON_FINITE")
    expect(svc, big_int_request("start", 100_000), "NON_FINITE")


def test_schema_conversion_of_a_huge_int_built_in_code():
    from server.schema import PlanOptions

    with pytest.raises(E.NonFiniteError):
        PlanOptions.from_dict({"timeout_s": 10 ** 400})
    with pytest.raises(E.NonFiniteError):
        PlanOptions.from_dict({"t0": -(10 ** 5000)})


@pytest.mark.parametrize("field", ["scenario", "map"])
def test_path_component_over_255_bytes_is_invalid_message_without_server_path(svc, field):
    """OSError (ENAMETOOLONG) whose message leaked the server's absolute path."""
    ref = "a" * 300 + ".yaml"
    payload = {"schema": REQ, "scenario": ref} if field == "scenario" else \
        {"schema": REQ, "inline": tiny(world={"map": "a" * 300, "resolution": 0.1})}
    err = expect(svc, payload, "INVALID_MESSAGE")
    assert "255 bytes" in err.message


@pytest.mark.parametrize("ref", ["\ud800.yaml", "x/\udfff/y.yaml"])
def test_lone_surrogate_in_a_path_is_invalid_message(svc, ref):
    """UnicodeEncodeError when the path reached the file system."""
    body = json.dumps({"schema": REQ, "scenario": ref}).encode()  # ensure_ascii: \\ud800 escapes, valid JSON
    err = expect(svc, body, "INVALID_MESSAGE")
    assert "surrogate" in err.message
    body = json.dumps({"schema": REQ, "inline": tiny(world={"map": ref, "resolution": 0.1})}).encode()
    expect(svc, body, "INVALID_MESSAGE")


@pytest.mark.parametrize("value", [True, 3, 2.5])
def test_obstacles_not_a_list_is_invalid_scenario(svc, value):
    """Was a TypeError escaping the scenario parser; now the parser names the field."""
    err = expect(svc, {"schema": REQ, "inline": tiny(world={"bounds": [0, 0, 4, 4], "obstacles": value})},
                 "INVALID_SCENARIO")
    assert "world.obstacles" in err.message and "expected a list of obstacles" in err.message


@pytest.mark.parametrize("res", [5e-324, 1e-300, 1e-9])
def test_tiny_resolution_is_limit_exceeded(svc, res):
    """OverflowError (cells = inf) in the limit check."""
    err = expect(svc, {"schema": REQ, "inline": tiny(world={"bounds": [0, 0, 4, 4], "resolution": res})},
                 "LIMIT_EXCEEDED")
    assert "max_grid_cells" in err.message


def test_agent_id_of_65_characters_is_refused_up_front(svc):
    """It used to fail only when the trajectory was published (INTERNAL_ERROR); now INVALID_ID, nothing planned."""
    aid = "a" * 65
    before = dict(svc.stats)
    err = expect(svc, {"schema": REQ, "inline": tiny(team=[{"id": aid, "type": "burger", "start": [0.5, 0.5]}],
                                                      formation={"offsets": {aid: [0, 0]}})}, "INVALID_ID")
    assert "64 characters" in err.message
    assert svc.stats["published"] == before["published"]
    ok, _ = answer(svc, {"schema": REQ, "inline": tiny(team=[{"id": "a" * 64, "type": "burger", "start": [0.5, 0.5]}],
                                                       formation={"offsets": {"a" * 64: [0, 0]}})})
    assert ok  # 64 is the documented maximum


def test_formation_name_too_long_for_the_roles_message_is_invalid_scenario(svc):
    doc = tiny()
    doc["formation"] = {**doc["formation"], "name": "f" * 300}
    expect(svc, {"schema": REQ, "inline": doc}, "INVALID_SCENARIO")


@pytest.mark.parametrize("value", ["x", -1, 0, 1e-300, 1e300, [], True])
def test_stand_in_planner_total_time_is_invalid_horizon(svc, value):
    expect(svc, {"schema": REQ, "scenario": "ch5_gp_case1", "options": {"planner": {"total_time": value}}},
           "INVALID_HORIZON")


def test_memory_error_in_a_planner_is_request_too_costly():
    def planner(job):
        raise MemoryError()

    s = PlannerService(None, ServiceConfig(id="pmem"), planner=planner)
    expect(s, {"schema": REQ, "scenario": "ch5_gp_case1"}, "REQUEST_TOO_COSTLY")


@pytest.mark.parametrize("ref", ["../../../../../../etc/passwd.yaml", "/etc/hosts.yaml", "absent.yaml",
                                 "maps/../../../x.yaml", "/proc/self/environ.yaml", "/dev/zero.yaml"])
def test_path_errors_name_the_reference_never_a_server_folder(svc, ref):
    ok, d = answer(svc, {"schema": REQ, "scenario": ref})
    assert not ok and d["name"] in ("MAP_PATH_FORBIDDEN", "MAP_NOT_FOUND", "UNKNOWN_SCENARIO")
    assert str(ROOT) not in d["message"] and "/work" not in d["message"].replace(ref, "")
    ok, d = answer(svc, {"schema": REQ, "inline": tiny(world={"map": ref.replace(".yaml", ""), "resolution": 0.1})})
    assert not ok and d["name"] in ("MAP_PATH_FORBIDDEN", "MAP_NOT_FOUND", "INVALID_MAP")
    assert str(ROOT) not in d["message"]


# ---------------------------------------------------------------- the cost model
def test_planner_defaults_of_the_cost_model_match_the_planner():
    from planner import PlannerParams
    from server.planner_service import STAND_IN_RANGES

    p = PlannerParams()
    assert {k: getattr(p, k) for k in PLANNER_DEFAULTS} == PLANNER_DEFAULTS
    assert {k: PlannerParams.RANGES[k] for k in STAND_IN_RANGES} == STAND_IN_RANGES


def test_memory_bomb_of_many_circles_is_refused_before_any_work(svc):
    """15,000 circles in an ~850 kB request (the report: a 5.4 GiB SDF allocation): LIMIT_EXCEEDED, and the whole
    request, parsing included, stays far below the 256 MiB bound (measured with tracemalloc)."""
    obst = [{"type": "circle", "center": [round(0.1 + 3.8 * (i % 123) / 123, 3), round(0.1 + 3.8 * (i // 123) / 123, 3)],
             "radius": 0.001} for i in range(15_000)]
    body = json.dumps({"schema": REQ, "inline": tiny(world={"bounds": [0, 0, 50, 50], "resolution": 0.05,
                                                            "obstacles": obst})}).encode()
    assert 700_000 < len(body) < 1 << 20
    tracemalloc.start()
    try:
        t = time.perf_counter()
        err = expect(svc, body, "LIMIT_EXCEEDED")
        took = time.perf_counter() - t
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert "max_primitives" in err.message
    assert peak < 96 << 20, f"peak {peak / 2**20:.0f} MiB"
    assert took < 30  # nothing was built: seconds, not the minutes of a 5 GB field


def test_huge_polygon_and_costly_field_and_check_inter(svc):
    k = 40_000
    poly = [{"type": "polygon", "vertices": [[3.0 + 0.5 * (i / k), 0.1 + 3.8 * i / k] for i in range(k)] + [[3.9, 0.1]]}]
    expect(svc, {"schema": REQ, "inline": tiny(world={"bounds": [0, 0, 4, 4], "obstacles": poly})}, "LIMIT_EXCEEDED")
    circles = [{"type": "circle", "center": [10 + 0.05 * i, 30.0], "radius": 0.01} for i in range(900)]
    err = expect(svc, {"schema": REQ, "inline": tiny(world={"bounds": [0, 0, 60, 60], "resolution": 0.05,
                                                             "obstacles": circles})}, "REQUEST_TOO_COSTLY")
    assert "max_sdf_work" in err.message  # 1.44 M cells x 900 circles
    for p, v in (("check_inter", 2 ** 53), ("check_inter", 100_000), ("n_support", 10 ** 6)):
        ok, d = answer(svc, {"schema": REQ, "scenario": "ch5_gp_case1", "options": {"planner": {p: v}}})
        assert not ok and d["name"] in ("REQUEST_TOO_COSTLY", "LIMIT_EXCEEDED"), d


def test_limits_on_agents_pairs_legs_and_support_states(svc):
    team = [{"id": f"a{i}", "type": "burger", "start": [0.3 + (i % 10) * 0.35, 0.3 + (i // 10) * 0.35]}
            for i in range(33)]
    expect(svc, {"schema": REQ, "inline": tiny(team=team, formation={"offsets": {t["id"]: [0, 0] for t in team}})},
           "LIMIT_EXCEEDED")
    expect(svc, {"schema": REQ, "inline": tiny(goals=[[3.5, 3.5]] * 101)}, "LIMIT_EXCEEDED")
    expect(svc, {"schema": REQ, "inline": tiny(), "options": {"planner": {"n_support": 2001}}}, "LIMIT_EXCEEDED")
    expect(svc, {"schema": REQ, "inline": tiny(), "options": {"planner": {"max_support": 20_000}}}, "LIMIT_EXCEEDED")
    pairs = PlannerService(None, ServiceConfig(id="ppair", limits=Limits(max_agent_pairs=2)),
                           planner=straight_line_planner)
    three = [{"id": f"a{i}", "type": "burger", "start": [0.5, 0.5 + 0.5 * i]} for i in range(3)]
    err = expect(pairs, {"schema": REQ, "inline": tiny(team=three, formation={"offsets": {t["id"]: [0, -0.5 * i]
                                                                                       for i, t in enumerate(three)}})},
                 "LIMIT_EXCEEDED")
    assert "max_agent_pairs" in err.message
    expect(PlannerService(None, ServiceConfig(id="pmem2", limits=Limits(max_request_memory_bytes=20 << 20)),
                          planner=straight_line_planner), {"schema": REQ, "inline": tiny()}, "REQUEST_TOO_COSTLY")


def test_32_agents_at_default_parameters_fit_by_lowering_the_route_ceiling():
    """32 formation members: S = max(n_support, max_support) must fit max_pair_states: the service lowers the unset
    max_support (400) to 50 instead of refusing, and passes that to the planner."""
    from maps.scenario import parse_scenario

    s = PlannerService(None, ServiceConfig(id="p32"), planner=straight_line_planner)
    team = [{"id": f"a{i}", "type": "burger", "start": [1 + (i % 8) * 0.5, 1 + (i // 8) * 0.5]} for i in range(32)]
    doc = tiny(world={"bounds": [0, 0, 20, 20], "resolution": 0.1, "obstacles": []}, team=team, goals=[[15, 15]],
               formation={"offsets": {t["id"]: [(i % 8) * 0.5, (i // 8) * 0.5] for i, t in enumerate(team)}})
    from server.schema import PlanRequest

    req = PlanRequest.from_dict({"schema": REQ, "inline": doc})
    sc, cost = s.resolver.resolve_with_cost(req)
    assert cost.planned == 32 and cost.pairs == 496
    assert cost.max_support == 50 and cost.support == 50 and cost.pair_states <= s.config.limits.max_pair_states
    assert cost.memory_bytes <= s.config.limits.max_request_memory_bytes
    ok, d = answer(s, {"schema": REQ, "inline": doc})
    assert ok, d


def test_cost_model_bounds_what_the_planner_builds_for_every_bundled_scenario():
    """The cost model's legs and support states are upper bounds of what server.planning.build_problem makes."""
    from maps.scenario import list_scenarios, load_scenario
    from server.planning import build_problem
    from server.schema import PlanRequest

    s = PlannerService(None, ServiceConfig(id="pcost"), planner=straight_line_planner)
    for name in list_scenarios():
        sc = load_scenario(name)
        cost = s.resolver.check_limits(sc, PlanRequest.from_dict({"schema": REQ, "scenario": name}))
        setup = build_problem(sc)
        assert cost.legs >= len(setup.legs), name
        for leg in setup.legs:
            planned = sum(len(p.agents) for p in leg.problems)
            assert planned <= cost.planned, name
            assert max(p.params.n_support for p in leg.problems) <= cost.support, name
        assert cost.memory_bytes <= s.config.limits.max_request_memory_bytes, name


def test_memory_estimate_terms():
    base = estimate_memory(0, 0, 0, 0)
    assert base == 16 << 20
    assert estimate_memory(1_000_000, 0, 0, 0) == base + 133 * 1_000_000
    assert estimate_memory(0, 100, 600, 10) == base + 30_000 * 100 + 600 * 600 + 6_000 * 10
    assert estimate_memory(0, 0, 0, 0, refine_nodes=1000) == base + 2_500_000


def test_exact_field_peak_memory_is_the_result_plus_one_block():
    """World.sdf of 1 M cells x 40 circles: tracemalloc peak <= the 8 MB result + BLOCK_BYTES + 4 MiB (the old
    construction held all the points, 3 temporaries per circle and point, at once)."""
    import numpy as np

    from maps.geometry import Circle
    from maps.world import BLOCK_BYTES, World

    rng = np.random.default_rng(3)
    w = World(bounds=(0, 0, 50, 50), primitives=tuple(Circle(center=c, radius=0.3) for c in rng.uniform(5, 45, (40, 2))))
    tracemalloc.start()
    try:
        f = w.sdf(0.05)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert f.shape == (1001, 1001)
    assert peak <= f.values.nbytes + BLOCK_BYTES + (4 << 20), f"peak {peak / 2**20:.1f} MiB"
    probe = rng.uniform(0, 50, (200, 2))
    assert np.allclose(w.primitive_distance(probe), np.min(np.hypot(*(probe[:, None] - w.circles[0][None]).T).T
                                                           - w.circles[1], axis=1))


def test_hostile_admitted_request_peak_rss_stays_within_the_bound():
    """A request near the cell limit (1.6 M cells) that makes the planner prove NO_PATH on the whole field (the
    costliest path: the route search on every cell): the GPMP2 service's measured peak RSS increase (VmHWM after
    a reset, in a fresh process: server.experiments.fuzz.measure_memory) stays within the cost model's estimate,
    which is within limits.max_request_memory_bytes (256 MiB)."""
    from server.experiments.fuzz import measure_memory

    if not Path("/proc/self/clear_refs").exists():
        pytest.skip("needs Linux /proc to reset the peak RSS")
    doc = tiny(world={"bounds": [0, 0, 100, 40], "resolution": 0.05,
                      "obstacles": [{"type": "wall", "start": [50, 0], "end": [50, 40], "thickness": 0.2}]},
               team=[{"id": "a1", "type": "burger", "start": [1.0, 3.0], "goals": [[99.0, 3.0]]}])
    doc.pop("formation")
    doc.pop("goals")
    out = measure_memory({"schema": REQ, "inline": doc, "options": {"publish": False}}, timeout_s=300)
    assert out["name"] == "PLAN_NO_PATH"
    assert out["estimate"] <= Limits().max_request_memory_bytes
    assert out["delta"] <= out["estimate"], out


# ---------------------------------------------------------------- time budget, cancellation, caches
def _slow_world(n_circles: int = 300) -> dict:
    """1.2 M cells x 300 circles: an exact field of ~9 s on one core."""
    circles = [{"type": "circle", "center": [5 + (i % 20) * 2.2, 5 + (i // 20) * 2.2], "radius": 0.2}
               for i in range(n_circles)]
    doc = tiny(world={"bounds": [0, 0, 55, 55], "resolution": 0.05, "obstacles": circles},
               team=[{"id": "a1", "type": "burger", "start": [1.0, 1.0], "goals": [[54.0, 54.0]]}])
    doc.pop("formation")
    doc.pop("goals")
    return doc


def test_time_budget_covers_world_building():
    """timeout_s 0.5 on a world whose field takes seconds: PLAN_TIMED_OUT long before the field could be done."""
    from server.planner_service import gpmp2_planner

    s = PlannerService(None, ServiceConfig(id="pbudget"), planner=gpmp2_planner)
    t = time.monotonic()
    err = expect(s, {"schema": REQ, "inline": _slow_world(), "options": {"timeout_s": 0.5}}, "PLAN_TIMED_OUT")
    took = time.monotonic() - t
    assert "building the world" in err.message and err.result is None
    assert took < 5.0, took  # the whole field takes ~9 s; a block takes well under a second


def test_cancel_stops_world_building_and_planning():
    from server.planner_service import gpmp2_planner

    s = PlannerService(None, ServiceConfig(id="pcancel"), planner=gpmp2_planner)
    out = {}
    th = threading.Thread(target=lambda: out.update(r=answer(s, {"schema": REQ, "inline": _slow_world(),
                                                                "request_id": "slow_1", "options": {"timeout_s": 60}})))
    th.start()
    assert wait_until(lambda: any(rid == "slow_1" for rid, _ in s._jobs.values()), 20)
    assert s.cancel("slow_1") == 1
    th.join(10)
    assert not th.is_alive()
    ok, d = out["r"]
    assert not ok and d["name"] == "PLAN_CANCELLED", d
    assert s.cancel("nobody") == 0
    ok, _ = answer(s, {"schema": REQ, "scenario": "ch5_gp_case1", "request_id": "nobody",
                       "options": {"publish": False}})
    assert ok  # sent after the cancel: not affected
    arrived = time.monotonic()
    s.cancel("queued_1")  # a cancel for a request that arrived before it and still waits in the queue
    out = s.process(json.dumps({"schema": REQ, "scenario": "ch5_gp_case1", "request_id": "queued_1"}).encode(),
                    t_mono=arrived - 0.1)
    assert not out.ok and json.loads(out.payload)["name"] == "PLAN_CANCELLED"


def test_sdf_cache_is_bounded_in_bytes_oldest_first():
    from maps.geometry import Circle
    from maps.world import World
    from server import planning

    old = planning._SDF_CACHE_BYTES
    try:
        planning.set_sdf_cache_bytes(0)
        planning.set_sdf_cache_bytes(3 * 101 * 101 * 8)  # three 101 x 101 fields
        worlds = [World(bounds=(0, 0, 10, 10), primitives=(Circle(center=(1 + i, 5), radius=0.5),)) for i in range(4)]
        fields = [planning.world_sdf(w, 0.1) for w in worlds]
        assert planning.sdf_cache_bytes() <= 3 * 101 * 101 * 8
        assert planning.world_sdf(worlds[3], 0.1) is fields[3]  # kept
        assert planning.world_sdf(worlds[0], 0.1) is not fields[0]  # the oldest went first
        big = World(bounds=(0, 0, 40, 40), primitives=(Circle(center=(5, 5), radius=0.5),))
        assert planning.world_sdf(big, 0.1) is not planning.world_sdf(big, 0.1)  # larger than the bound: not kept
    finally:
        planning.set_sdf_cache_bytes(old)


def test_published_cache_is_bounded_in_bytes_oldest_team_first():
    budget = 60_000
    s = PlannerService(None, ServiceConfig(id="pcache", published_cache_bytes=budget), planner=straight_line_planner)
    teams = [f"t{i}" for i in range(8)]
    for t in teams:
        ok, d = answer(s, {"schema": REQ, "scenario": "ch5_gp_case1", "team": t, "options": {"planner": {"n_support": 60}}})
        assert ok, d
        assert s.cache_bytes <= budget
    kept = {k.split("/")[3] for k in s._cache}
    assert "t7" in kept and "t0" not in kept
    assert kept == set(teams[-len(kept):])  # the newest teams, whole
    for t in kept:
        assert s.latest(f"tvf/v1/teams/{t}/roles") is not None
    assert s.stats["cache_evicted"] > 0
    huge = PlannerService(None, ServiceConfig(id="ptiny", published_cache_bytes=100), planner=straight_line_planner)
    out = huge.process(json.dumps({"schema": REQ, "scenario": "ch5_gp_case1"}).encode())
    assert out.ok and out.publish and huge.cache_bytes == 0  # published, not kept


# ---------------------------------------------------------------- over Zenoh
def _gpmp2_service(make_service, pid):
    from server.planner_service import gpmp2_planner

    return make_service(pid, planner=gpmp2_planner, workers=1, max_pending=4)


def test_client_timeout_cancels_the_plan_and_frees_the_worker(make_service, client_session):
    """A client with a 1 s timeout on a plan whose world alone takes seconds: PlanTimeout, the client cancels, and
    the service's only worker is free again within a few seconds (it serves the next request)."""
    from server.client import PlanTimeout, plan

    svc = _gpmp2_service(make_service, "pcl")
    s = client_session
    assert wait_planners(s, ["pcl"])
    t = time.monotonic()
    with pytest.raises(PlanTimeout):
        plan({"inline": _slow_world(), "options": {"timeout_s": 60, "publish": False}}, 1.0, session=s, planner_id="pcl")
    assert wait_until(lambda: svc._pending == 0, 10.0), "the worker is still busy"
    freed = time.monotonic() - t
    assert svc.stats["cancelled"] == 1 and freed < 8.0, freed
    rep = plan({"scenario": "ch5_gp_case1", "options": {"publish": False}}, 60.0, session=s, planner_id="pcl")
    assert rep.status == "SUCCEEDED"


def test_keyboard_interrupt_while_waiting_cancels_the_plan(make_service, client_session, monkeypatch):
    from server import client

    svc = _gpmp2_service(make_service, "pki")
    s = client_session
    assert wait_planners(s, ["pki"])
    real = client._wait_attempt

    def interrupted(*a, **kw):
        real(a[0], a[1], a[2], a[3], 0.5)  # wait a little, then "Ctrl-C"
        raise KeyboardInterrupt

    monkeypatch.setattr(client, "_wait_attempt", interrupted)
    with pytest.raises(KeyboardInterrupt):
        client.plan({"inline": _slow_world(), "options": {"timeout_s": 60}}, 30.0, session=s, planner_id="pki")
    assert wait_until(lambda: svc._pending == 0, 10.0)
    assert svc.stats["cancelled"] == 1


def test_cancel_queryable_answers_and_refuses_bad_payloads(make_service, client_session):
    from server.client import cancel, cancel_key

    make_service("pcq")
    s = client_session
    assert wait_planners(s, ["pcq"])
    assert cancel(s, "pcq", "nothing_running") == 0
    reps = list(s.get(cancel_key("tvf/v1", "pcq"), payload=b"{bad", timeout=5))
    assert len(reps) == 1 and reps[0].err is not None
    assert ErrorReply.from_json(reps[0].err.payload.to_bytes()).name == "MALFORMED_JSON"
    reps = list(s.get("tvf/v1/planners/pcq/*", payload=b"{bad", timeout=2))  # a wildcard: not meant for it
    assert all(r.ok is None or json.loads(r.ok.payload.to_bytes())["schema"] != "tvf.cancel_reply/1" for r in reps)


# ---------------------------------------------------------------- --log-format
def test_request_records(svc):
    recs = []
    s = PlannerService(None, ServiceConfig(id="plog"), planner=straight_line_planner, on_request=recs.append)
    s.process(json.dumps({"schema": REQ, "scenario": "ch5_gp_case1", "request_id": "r_ok"}).encode())
    s.process(b"{nope")
    s.process(json.dumps({"schema": REQ, "inline": tiny(), "request_id": "r_bad",
                          "options": {"planner": {"total_time": -1}}}).encode())
    assert [r["name"] for r in recs] == ["OK", "MALFORMED_JSON", "INVALID_HORIZON"]
    ok, bad_json, bad = recs
    assert ok["request_id"] == "r_ok" and ok["source"] == "scenario:ch5_gp_case1" and ok["status"] == "SUCCEEDED"
    assert ok["code"] == 0 and ok["reply_bytes"] > 1000 and ok["solve_ms"] >= 0 and ok["plan_id"]
    assert bad_json["code"] == 1 and bad_json["request_id"] is None and bad_json["source"] is None
    assert bad["source"] == "inline:tiny" and bad["code"] == 204 and bad["request_id"] == "r_bad"


@pytest.mark.parametrize("fmt", ["json", "text"])
def test_serve_log_format_one_line_per_request(router, client_session, fmt):
    from server.commands.serve import format_request_record

    env = dict(os.environ, PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    p = subprocess.Popen([sys.executable, "-m", "server.cli", "serve", "--id", f"plf_{fmt}", "--connect",
                          router.endpoints[0], "--planner", "fake", "--lifetime", "60", "--log-format", fmt],
                         cwd=str(ROOT), env=env, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
    lines = []
    t = threading.Thread(target=lambda: [lines.append(x.rstrip("\n")) for x in p.stdout], daemon=True)
    t.start()
    try:
        assert wait_planners(client_session, [f"plf_{fmt}"])
        key = f"tvf/v1/planners/plf_{fmt}/plan"
        for body in (json.dumps({"schema": REQ, "scenario": "ch5_gp_case1", "request_id": "q1"}).encode(), b"[1",
                     json.dumps({"schema": REQ, "scenario": "nope", "request_id": "q3"}).encode()):
            assert len(list(client_session.get(key, payload=body, timeout=10))) == 1
        assert wait_until(lambda: sum("request" in x and "ready" not in x for x in lines) >= 3, 10)
    finally:
        p.terminate()
        p.wait(10)
    reqs = [x for x in lines if x.startswith("{") or x.startswith("tvf serve: request ")]
    assert len(reqs) == 3, lines
    if fmt == "json":
        recs = [json.loads(x) for x in reqs]
        assert [r["schema"] for r in recs] == ["tvf.request_log/1"] * 3
        assert [(r["request_id"], r["status"], r["code"]) for r in recs] == [
            ("q1", "SUCCEEDED", 0), (None, "MALFORMED_JSON", 1), ("q3", "UNKNOWN_SCENARIO", 6)]
        assert recs[0]["source"] == "scenario:ch5_gp_case1" and recs[0]["reply_bytes"] > 1000
        assert {"solve_ms", "service_ms", "plan_id", "planner_id"} <= set(recs[0])
    else:
        assert "request_id=q1" in reqs[0] and "status=SUCCEEDED" in reqs[0] and "code=0" in reqs[0]
        assert "name=MALFORMED_JSON" in reqs[1] and "request_id=-" in reqs[1]
        assert "source=scenario:nope" in reqs[2] and "code=6" in reqs[2]
    assert format_request_record({"source": "inline:a b", "code": 0}, "text").endswith("reply_bytes=-")
