"""Wire schema, error table, key expressions, transport and config: strict parsing, round trips, generated
JSON Schemas, stable codes, loopback-only endpoints."""
from __future__ import annotations

import dataclasses
import json
import math

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from server import errors as E
from server import schema as S
from server.config import Limits, ServiceConfig, config_from_dict, load_config
from server.keyexpr import Keys, is_valid_id, validate_id, validate_prefix
from server.transport import TransportConfig, check_endpoint, endpoint, free_port, make_zenoh_config


def _traj_entry(n=3):
    return {"t": [0.0, 1.0, 2.0][:n], "x": [0.0, 1.0, 2.0][:n], "y": [0.0] * n, "vx": [1.0] * n, "vy": [0.0] * n,
            "role": "L1"}


def _examples():
    traj = {"schema": S.TRAJECTORY_SCHEMA, "scenario": "s", "agents": {"a1": _traj_entry()}}
    reply = S.PlanReply(request_id="r", planner_id="pa", plan_id="p1", team="t", scenario="s", status="SUCCEEDED",
                        agents=("a1",), iterations=3, solve_time_s=0.5, service_time_s=0.6, min_clearance_m=0.1,
                        message="ok", published=True, roles={"a1": "L1"}, trajectory=traj)
    return [
        S.PlanRequest(scenario="ch5_gp_case1"),
        S.PlanRequest(inline={"schema": "tvf.scenario/1", "name": "x"}, team="blue", request_id="q1",
                      options=S.PlanOptions(timeout_s=3.0, publish=False, planner={"n_support": 20}, t0=12.5)),
        reply,
        S.ErrorReply(code=6, name="UNKNOWN_SCENARIO", message="nope", request_id="q1", planner_id="pa"),
        S.ErrorReply(code=210, name="PLAN_NOT_CONVERGED", message="x", result=reply),
        S.AgentTrajectory.from_entry(_traj_entry(), team="t", agent="a1", plan_id="p1", planner_id="pa", stamp=3.0),
        S.RoleAssignment(team="t", plan_id="p1", planner_id="pa", stamp=2.0, roles={"a1": "L1", "a2": "F1"},
                         leaders=("a1",), formation="square", generation=2),
        S.RobotState(agent="a1", team="t", t=1.0, stamp=2.0, x=1.0, y=2.0, yaw=0.5, vx=0.1, mode="tracking"),
    ]


@pytest.mark.parametrize("msg", _examples(), ids=lambda m: type(m).__name__)
def test_round_trip(msg):
    data = msg.to_json()
    back = type(msg).from_json(data)
    assert back == msg
    assert S.parse(data) == msg  # dispatch on the schema tag
    assert json.loads(data)["schema"] == msg.SCHEMA


def test_defaults_and_omitted_none():
    r = S.PlanRequest.from_dict({"schema": "tvf.plan_request/1", "scenario": "x"})
    assert r.options == S.PlanOptions() and r.options.publish is True and r.options.planner == {}
    assert "team" not in r.to_dict() and "inline" not in r.to_dict()
    assert S.PlanRequest.from_dict({"schema": "tvf.plan_request/1", "scenario": "x", "team": None}).team is None


@pytest.mark.parametrize("doc,exc,where", [
    ({"scenario": "x"}, E.SchemaVersionError, "schema"),
    ({"schema": "tvf.plan_request/9", "scenario": "x"}, E.SchemaVersionError, "speaks 'tvf.plan_request/1'"),
    ({"schema": "tvf.robot_state/1", "scenario": "x"}, E.SchemaVersionError, "expected 'tvf.plan_request/1'"),
    ({"schema": "tvf.plan_request/1", "scenario": "x", "extra": 1}, E.InvalidMessageError, "'extra'"),
    ({"schema": "tvf.plan_request/1", "scenario": "x", "options": {"timeout": 1}}, E.InvalidMessageError, "options"),
    ({"schema": "tvf.plan_request/1", "scenario": "x", "options": {"timeout_s": True}}, E.InvalidMessageError,
     "options.timeout_s"),
    ({"schema": "tvf.plan_request/1", "scenario": "x", "options": {"timeout_s": float("nan")}}, E.NonFiniteError,
     "options.timeout_s"),
    ({"schema": "tvf.plan_request/1", "scenario": "x", "options": {"planner": {"q": float("inf")}}}, E.NonFiniteError,
     "options.planner.q"),
    ({"schema": "tvf.plan_request/1", "scenario": "x", "options": {"planner": {"bad-name": 1}}},
     E.InvalidMessageError, "options.planner"),
    ({"schema": "tvf.plan_request/1", "scenario": "x", "options": None}, E.InvalidMessageError, "null"),
    ({"schema": "tvf.plan_request/1"}, E.InvalidMessageError, "exactly one"),
    ({"schema": "tvf.plan_request/1", "scenario": "x", "team": "has space"}, E.InvalidMessageError, "team"),
    ({"schema": "tvf.plan_request/1", "scenario": "x", "team": "ab\n"}, E.InvalidMessageError, "team"),
    ({"schema": "tvf.plan_request/1", "scenario": "x", "request_id": "r1\n"}, E.InvalidMessageError, "request_id"),
    ({"schema": "tvf.plan_request/1", "scenario": "x", "request_id": "x" * 65}, E.InvalidMessageError, "request_id"),
    ({"schema": "tvf.plan_request/1", "scenario": "x", "inline": [1]}, E.InvalidMessageError, "inline"),
])
def test_strict_parsing_errors_name_the_field(doc, exc, where):
    with pytest.raises(exc) as ei:
        S.PlanRequest.from_dict(doc)
    assert where in str(ei.value)
    assert E.error_code_for(ei.value).code < 100  # request range


def test_message_cross_field_checks():
    with pytest.raises(E.InvalidMessageError, match="strictly increasing"):
        S.AgentTrajectory.from_entry({**_traj_entry(), "t": [0.0, 2.0, 1.0]}, team="t", agent="a", plan_id="p",
                                     planner_id="pa", stamp=1.0)
    with pytest.raises(E.InvalidMessageError, match="entries"):
        S.AgentTrajectory.from_entry({**_traj_entry(), "x": [0.0]}, team="t", agent="a", plan_id="p",
                                     planner_id="pa", stamp=1.0)
    with pytest.raises(E.InvalidMessageError, match="z and vz"):
        S.AgentTrajectory.from_entry({**_traj_entry(), "z": [0.0] * 3}, team="t", agent="a", plan_id="p",
                                     planner_id="pa", stamp=1.0)
    with pytest.raises(E.InvalidMessageError, match="leader"):
        S.RoleAssignment(team="t", plan_id="p", planner_id="pa", stamp=1.0, roles={"a": "L1"}, leaders=("b",))
    with pytest.raises(E.InvalidMessageError, match="status|expected one of"):
        S.PlanReply.from_dict({**_examples()[2].to_dict(), "status": "GREAT"})
    with pytest.raises(E.SchemaVersionError):
        S.check_trajectory_document({"schema": "tvf.trajectory/2", "agents": {"a": _traj_entry()}})
    with pytest.raises(E.InvalidMessageError, match="unknown key"):
        S.check_trajectory_document({"schema": "tvf.trajectory/1", "agents": {"a": {**_traj_entry(), "w": [1]}}})


def test_agent_trajectory_is_a_planner_reference():
    m = S.AgentTrajectory.from_entry(_traj_entry(), team="t", agent="a1", plan_id="p", planner_id="pa", stamp=1.0)
    tr = m.to_planner_trajectory()
    p, v, _ = tr.sample(1.0)
    # support states are interpolated exactly (GP interpolation passes through them)
    assert p.tolist() == pytest.approx([1.0, 0.0], abs=1e-12) and v.tolist() == pytest.approx([1.0, 0.0], abs=1e-12)


@pytest.mark.parametrize("data,exc", [
    (b'{"a": NaN}', E.NonFiniteError), (b'{"a": -Infinity}', E.NonFiniteError), (b'{"a": 1e400}', E.NonFiniteError),
    (b"\xc3\x28", E.MalformedJSONError), (b"{", E.MalformedJSONError), (b"[" * 100000, E.MalformedJSONError),
])
def test_loads_json_rejects(data, exc):
    with pytest.raises(exc):
        S.loads_json(data)


def test_loads_json_size_limit_and_dumps_refuses_nan():
    assert S.loads_json(b'{"a": 1.5}', max_bytes=10) == {"a": 1.5}
    with pytest.raises(E.RequestTooLargeError):
        S.loads_json(b'{"a": 1.50}', max_bytes=10)
    with pytest.raises(E.NonFiniteError):
        S.dumps_json({"a": math.nan})


@pytest.mark.parametrize("cls", S.MESSAGES, ids=lambda c: c.__name__)
def test_generated_json_schema_matches_dataclass(cls):
    sch = cls.json_schema()
    json.dumps(sch)  # serialisable
    assert sch["$id"] == cls.SCHEMA and sch["properties"]["schema"] == {"const": cls.SCHEMA,
                                                                      "description": "message type and version"}
    assert sch["additionalProperties"] is False
    flds = {f.name: f for f in dataclasses.fields(cls)}
    assert set(sch["properties"]) == set(flds) | {"schema"}
    required = {n for n, f in flds.items() if f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING}
    assert set(sch["required"]) == required | {"schema"}
    assert all(p.get("description") for p in sch["properties"].values())
    for d in sch.get("$defs", {}).values():
        assert d["additionalProperties"] is False


def test_json_schema_constraints_are_the_parsers():
    p = S.PlanRequest.json_schema()
    assert p["$defs"]["PlanOptions"]["properties"]["timeout_s"]["anyOf"][0]["exclusiveMinimum"] == 0
    assert p["properties"]["team"]["anyOf"][0]["pattern"] == "^[A-Za-z0-9_]+$"
    assert S.ErrorReply.json_schema()["properties"]["code"]["maximum"] == 999
    assert set(S.all_json_schemas()) == {m.SCHEMA for m in S.MESSAGES}


@settings(max_examples=80, deadline=None)
@given(st.dictionaries(st.sampled_from(["agent", "t", "stamp", "x", "y", "yaw", "vx", "junk", "z"]),
                       st.one_of(st.floats(allow_nan=True, allow_infinity=True), st.text(max_size=3), st.none(),
                                 st.booleans()), max_size=9))
def test_robot_state_parsing_never_crashes_unexpectedly(d):
    d = {"schema": "tvf.robot_state/1", **d}
    try:
        m = S.RobotState.from_dict(d)
    except E.MessageError:
        return
    assert S.RobotState.from_json(m.to_json()) == m
    assert all(math.isfinite(getattr(m, k)) for k in ("t", "x", "y", "yaw"))


@settings(max_examples=50, deadline=None)
@given(x=st.floats(allow_nan=False, allow_infinity=False, width=64), yaw=st.floats(-4, 4))
def test_robot_state_round_trip_exact(x, yaw):
    m = S.RobotState(agent="r1", t=0.5, stamp=1.0, x=x, y=-x, yaw=yaw)
    assert S.RobotState.from_json(m.to_json()) == m  # JSON float repr is exact for float64


# ------------------------------------------------------------------ error codes
def test_codes_unique_in_ranges_and_table_consistent():
    codes = [c.code for c in E.CODES]
    names = [c.name for c in E.CODES]
    assert len(set(codes)) == len(codes) and len(set(names)) == len(names)
    for c in E.CODES:
        assert 0 < c.code < 300 and c.summary
    assert all(v in E.BY_NAME for v in E.EXCEPTION_CODES.values())
    assert all(E.BY_NAME[v].code // 100 == 2 for v in E.STATUS_CODES.values())
    # stable numbers (changing one breaks deployed clients)
    assert (E.code("MALFORMED_JSON").code, E.code("SCHEMA_VERSION").code, E.code("UNKNOWN_SCENARIO").code,
            E.code("MAP_PATH_FORBIDDEN").code, E.code("INTERNAL_ERROR").code) == (1, 2, 6, 7, 299)


def test_exception_table_covers_maps_and_planner_errors():
    import maps.errors as ME
    import planner.errors as PE

    assert E.error_code_for(ME.CollisionError("x")).name == "START_GOAL_IN_COLLISION"
    assert E.error_code_for(ME.ScenarioError("x")).name == "INVALID_SCENARIO"
    assert E.error_code_for(ME.MapFileNotFoundError("x")).name == "MAP_NOT_FOUND"
    assert E.error_code_for(PE.StartInCollisionError("x")).code == 207
    assert E.error_code_for(PE.GoalOutsideMapError("x")).code == 206
    assert E.error_code_for(PE.InvalidHorizonError("x")).name == "INVALID_HORIZON"  # before its base InvalidParameter
    assert E.error_code_for(PE.PlannerError("x")).name == "PLANNER_ERROR"
    assert E.error_code_for(KeyError("x")).name == "INTERNAL_ERROR"
    assert E.error_code_for(json.JSONDecodeError("m", "d", 0)).name == "MALFORMED_JSON"
    assert E.error_code_for(E.PlanOutcomeError("TIMED_OUT", "m")).name == "PLAN_TIMED_OUT"
    # every maps/planner error class is mapped (directly or through a base) to a specific code
    for mod in (ME, PE):
        for obj in vars(mod).values():
            if isinstance(obj, type) and issubclass(obj, Exception) and obj.__module__ == mod.__name__:
                assert E.error_code_for(obj("x")).name != "INTERNAL_ERROR", obj
    try:
        from planner.roles import RoleAssignmentError
        assert E.error_code_for(RoleAssignmentError("x")).name == "ROLE_ASSIGNMENT_FAILED"
    except ImportError:  # pragma: no cover
        pass


# ------------------------------------------------------------------ keys
@pytest.mark.parametrize("bad", ["", "a/b", "*", "**", "a b", "é", "a$", "x" * 65, None, 3, "a?", "a#"])
def test_invalid_ids(bad):
    assert not is_valid_id(bad)
    with pytest.raises(E.InvalidIdError):
        validate_id(bad)


def test_keys():
    k = Keys()
    assert k.plan == "tvf/v1/plan" and k.planner_plan("p_1") == "tvf/v1/planners/p_1/plan"
    assert k.trajectory("T", "a1") == "tvf/v1/teams/T/trajectory/a1" and k.roles("T") == "tvf/v1/teams/T/roles"
    assert k.state("a1") == "tvf/v1/robots/a1/state" and k.scan("a1") == "tvf/v1/robots/a1/scan"
    assert k.alive_planner("p") == "tvf/v1/alive/planner/p" and k.alive_tracker("a") == "tvf/v1/alive/tracker/a"
    assert k.planner_id_of("tvf/v1/alive/planner/p7") == "p7" and k.planner_id_of("tvf/v1/alive/tracker/p7") is None
    assert k.team_agent_of("tvf/v1/teams/T/trajectory/a1") == ("T", "a1") and k.team_agent_of("tvf/v1/plan") is None
    assert Keys("lab/x", "ns").ros2_plan("a1") == "ns/a1/plan" and Keys().ros2_odom("a1") == "a1/odom"
    with pytest.raises(E.InvalidIdError):
        k.trajectory("T", "a/*")
    for bad in ("", "/tvf", "tvf/", "tvf/*", "a//b", "tvf/**"):
        with pytest.raises(E.InvalidIdError):
            validate_prefix(bad)


# ------------------------------------------------------------------ transport
def test_endpoints_loopback_only_unless_allowed():
    assert check_endpoint("tcp/127.0.0.1:7447") and check_endpoint("tcp/localhost:1")
    for bad in ("tcp/0.0.0.0:7447", "tcp/[::]:7447", "tcp/192.168.1.2:7447", "udp/127.0.0.1:7447",
                "tcp/127.0.0.1", "tcp/127.0.0.1:0", "tcp/127.0.0.1:70000", 7447):
        with pytest.raises(E.ConfigError):
            check_endpoint(bad)
    assert check_endpoint("tcp/10.0.0.2:7447", allow_remote=True)
    with pytest.raises(E.ConfigError):
        TransportConfig(connect=("tcp/10.0.0.2:7447",))
    assert TransportConfig(connect=("tcp/10.0.0.2:7447",), allow_remote=True).connect == ("tcp/10.0.0.2:7447",)
    with pytest.raises(E.ConfigError):
        TransportConfig(mode="client", listen=(endpoint(7447),))
    with pytest.raises(E.ConfigError):
        TransportConfig(listen=(), connect=())
    for key in ("scouting/multicast/enabled", "connect/endpoints", "mode"):
        with pytest.raises(E.ConfigError):
            TransportConfig(extra={key: True})
    p = free_port()
    assert 0 < p < 65536


def test_zenoh_config_forces_scouting_off_and_explicit_endpoints(tmp_path):
    f = tmp_path / "z.json5"
    f.write_text('{ mode: "peer", scouting: { multicast: { enabled: true }, gossip: { enabled: true } },'
                 ' listen: { endpoints: ["tcp/0.0.0.0:7447"] } }')
    cfg = make_zenoh_config(TransportConfig(mode="peer", listen=(), connect=(endpoint(7447),), zenoh_config_file=str(f)))
    assert json.loads(cfg.get_json("scouting/multicast/enabled")) is False
    assert json.loads(cfg.get_json("scouting/gossip/enabled")) is False
    assert json.loads(cfg.get_json("listen/endpoints")) == []  # the file's 0.0.0.0 listener is gone
    assert json.loads(cfg.get_json("connect/endpoints")) == ["tcp/127.0.0.1:7447"]


# ------------------------------------------------------------------ config
def test_config_file(tmp_path):
    maps_dir = tmp_path / "mymaps"
    maps_dir.mkdir()
    f = tmp_path / "serve.yaml"
    f.write_text("id: p_a\nprefix: lab/v1\nworkers: 3\nmax_pending: 5\nmap_folders: [mymaps]\n"
                 "transport: {connect: ['tcp/127.0.0.1:7500']}\nlimits: {max_agents: 4, max_timeout_s: 10, "
                 "default_timeout_s: 5}\nros2: true\n")
    c = load_config(f)
    assert (c.id, c.prefix, c.workers, c.max_pending, c.ros2) == ("p_a", "lab/v1", 3, 5, True)
    assert c.map_folders == (str(maps_dir.resolve()),) and c.transport.connect == ("tcp/127.0.0.1:7500",)
    assert c.limits.max_agents == 4 and c.limits.max_grid_cells == Limits().max_grid_cells


@pytest.mark.parametrize("doc,match", [
    ({"colour": 1}, "unknown key"), ({"limits": {"max_cells": 1}}, "unknown key"),
    ({"limits": {"max_agents": 0}}, "max_agents"), ({"limits": {"default_timeout_s": 500}}, "default_timeout_s"),
    ({"workers": 0}, "workers"), ({"workers": 4, "max_pending": 2}, "max_pending"), ({"id": "a/b"}, "planner id"),
    ({"map_folders": ["/no/such/dir"]}, "does not exist"), ({"transport": {"listen": "tcp/127.0.0.1:1"}}, "list"),
    ({"transport": {"connect": ["tcp/8.8.8.8:7447"]}}, "not loopback"), ({"prefix": "a/*"}, "prefix"),
])
def test_config_errors(doc, match):
    with pytest.raises(E.ConfigError, match=match):
        config_from_dict(doc)


def test_config_missing_or_unparsable(tmp_path):
    with pytest.raises(E.ConfigError, match="not found"):
        load_config(tmp_path / "none.yaml")
    (tmp_path / "bad.json").write_text("{")
    with pytest.raises(E.ConfigError, match="cannot parse"):
        load_config(tmp_path / "bad.json")
    assert ServiceConfig().transport.connect == ("tcp/127.0.0.1:7447",)
