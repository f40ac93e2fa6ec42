"""The demo pipeline (server.demo, issue 11): user scenario files with a relative map (sent inline, the
service opens no path of the client), goal sequences judged leg by leg, a failed plan that ends the demo
before any tracker starts, and faults on loopback (a tracker killed in the gap, the router restarted
mid-drive, a neighbour gone stale while the team shapes through the gap) — each ending in a clear summary
with no process of the run left.  Processes run on tcp/127.0.0.1 only; every wait is bounded."""
from __future__ import annotations

import base64
import json
import os
import signal
import subprocess
import sys
import zlib
from pathlib import Path

import numpy as np
import pytest
import yaml

from conftest import ROOT, wait_planners  # noqa: E402  (tests/server/conftest.py)

REQ = "tvf.plan_request/1"
needs_proc = pytest.mark.skipif(not os.path.isdir("/proc"), reason="needs /proc to check for left-over processes")


# --------------------------------------------------------------------------- helpers
def procs_matching(text: str) -> list[int]:
    """Pids of processes whose command line contains ``text`` (the run's unique port or output folder)."""
    out = []
    for d in os.listdir("/proc"):
        if not d.isdigit() or int(d) == os.getpid():
            continue
        try:
            with open(f"/proc/{d}/cmdline", "rb") as f:
                cmd = f.read()
            with open(f"/proc/{d}/stat") as f:
                state = f.read().rsplit(")", 1)[1].split()[0]
        except OSError:
            continue
        if text.encode() in cmd and state != "Z":
            out.append(int(d))
    return out


def assert_nothing_left(summary: dict, out_dir: Path) -> None:
    for name, pid in summary["pids"].items():
        assert not os.path.exists(f"/proc/{pid}") or not _cmd_has(pid, "server.cli"), f"{name} (pid {pid}) left"
    assert procs_matching(str(out_dir)) == []
    assert procs_matching(summary["endpoint"]) == []


def _cmd_has(pid, text):
    try:
        with open(f"/proc/{pid}/cmdline", "rb") as f:
            return text.encode() in f.read()
    except OSError:
        return False


def write_map(folder: Path, name: str = "room") -> None:
    """A 6 m × 4 m room (5 cm cells) with walls around it and a 0.6 m block in the middle: map_server YAML + PGM."""
    from maps.grid import OccupancyGrid
    from maps.mapserver import write_map as wm

    res = 0.05
    W, H = 120, 80
    cells = np.zeros((H, W), dtype=np.int16)
    cells[:2, :] = cells[-2:, :] = cells[:, :2] = cells[:, -2:] = 100
    cells[34:46, 54:66] = 100  # block at x 2.7–3.3, y 1.7–2.3
    wm(folder / f"{name}.yaml", OccupancyGrid(data=cells, resolution=res, origin=(0.5 * res, 0.5 * res)))


def user_scenario(folder: Path, *, goal=(5.0, 2.0), name: str = "user_room") -> Path:
    """One burger crossing the room of :func:`write_map` past the block, to its own goal; the map is named
    relative to the scenario file."""
    folder.mkdir(parents=True, exist_ok=True)
    write_map(folder)
    doc = {"schema": "tvf.scenario/1", "name": name, "world": {"map": "room.yaml", "resolution": 0.05},
           "team": [{"id": "u1", "type": "burger", "start": [1.0, 2.0, 0.0], "goals": [list(goal)]}],
           "parameters": {"sim": {"dt": 0.02, "goal_tolerance": 0.1}}}
    p = folder / f"{name}.yaml"
    p.write_text(yaml.safe_dump(doc))
    return p


def run_cli(*args, timeout=240):
    env = dict(os.environ, PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    return subprocess.run([sys.executable, "-m", "server.cli", *args], cwd=str(ROOT), env=env, capture_output=True,
                          text=True, timeout=timeout)


# --------------------------------------------------------------------------- user scenario files (no processes)
def test_user_scenario_is_sent_inline_with_its_map_cells_and_the_service_opens_no_client_path(tmp_path):
    from maps.scenario import load_scenario
    from server.client import make_request, scenario_source
    from server.config import ServiceConfig
    from server.planner_service import PlannerService, straight_line_planner

    path = user_scenario(tmp_path)
    src = scenario_source(str(path))
    assert set(src) == {"inline", "maps"} and list(src["maps"]) == ["room.yaml"]
    grid = src["maps"]["room.yaml"]
    assert grid["schema"] == "tvf.grid/1" and grid["width"] == 120 and grid["height"] == 80
    body = json.dumps({"schema": REQ, **src})
    assert str(tmp_path) not in body  # no path of this machine in the request
    assert len(body) < 4096  # 9600 cells, zlib-compressed
    # the service builds the same world from the bytes, with the map files gone from the disk
    ref = load_scenario(path)
    for f in tmp_path.iterdir():
        f.unlink()
    svc = PlannerService(None, ServiceConfig(), planner=straight_line_planner)
    sc = svc.resolver.resolve(make_request(src))
    assert sc.world.bounds == ref.world.bounds
    assert np.array_equal(sc.world.grid.data, ref.world.grid.data)
    assert np.allclose(sc.world.grid.origin, ref.world.grid.origin)
    out = svc.process(body.encode())
    assert out.ok and out.reply.scenario == "user_room" and out.reply.team == "user_room"
    # the same document without the map data: the service looks only in its own folders
    out = svc.process(json.dumps({"schema": REQ, "inline": src["inline"]}).encode())
    assert not out.ok and out.error.name == "MAP_NOT_FOUND"


def test_user_scenario_naming_a_bundled_map_goes_without_map_data(tmp_path):
    from server.client import scenario_source

    doc = yaml.safe_load((ROOT / "maps" / "data" / "scenarios" / "map_arena5.yaml").read_text())
    doc["name"] = "mine"
    p = tmp_path / "mine.yaml"
    p.write_text(yaml.safe_dump(doc))
    src = scenario_source(str(p))
    assert "maps" not in src and src["inline"]["world"]["map"] == "arena5.yaml"
    assert scenario_source("ch5_gp_case1") == {"scenario": "ch5_gp_case1"}
    assert scenario_source(str(p), inline=False) == {"scenario": str(p)}


@pytest.mark.parametrize("change, name", [
    (lambda g: g.update(extra=1), "INVALID_MESSAGE"),
    (lambda g: g.update(schema="tvf.grid/2"), "INVALID_MESSAGE"),
    (lambda g: g.update(data="!!not base64!!"), "INVALID_MESSAGE"),
    (lambda g: g.update(encoding="gzip"), "INVALID_MESSAGE"),
    (lambda g: g.update(width=119), "INVALID_MESSAGE"),  # the cells do not fill width × height
    (lambda g: g.update(data=base64.b64encode(zlib.compress(b"\x00" * 10 ** 7)).decode()), "INVALID_MESSAGE"),
    (lambda g: g.update(data=base64.b64encode(zlib.compress(b"\x7f" * 9600)).decode()), "INVALID_MESSAGE"),
    (lambda g: g.update(width=4000, height=4000), "LIMIT_EXCEEDED"),
    (lambda g: g.update(resolution=-1), "INVALID_MESSAGE"),
])
def test_bad_map_data_is_a_request_error(tmp_path, change, name):
    from server.client import scenario_source
    from server.config import ServiceConfig
    from server.planner_service import PlannerService, straight_line_planner

    src = scenario_source(str(user_scenario(tmp_path)))
    change(src["maps"]["room.yaml"])
    out = PlannerService(None, ServiceConfig(), planner=straight_line_planner).process(
        json.dumps({"schema": REQ, **src}).encode())
    assert not out.ok and out.error.name == name, out.error


def test_map_data_must_match_the_inline_reference(tmp_path):
    from server.client import scenario_source
    from server.config import ServiceConfig
    from server.planner_service import PlannerService, straight_line_planner

    svc = PlannerService(None, ServiceConfig(), planner=straight_line_planner)
    src = scenario_source(str(user_scenario(tmp_path)))
    bad = {"schema": REQ, "inline": src["inline"], "maps": {"other.yaml": src["maps"]["room.yaml"]}}
    out = svc.process(json.dumps(bad).encode())
    assert not out.ok and out.error.name == "INVALID_MESSAGE" and "other.yaml" in out.error.message
    out = svc.process(json.dumps({"schema": REQ, "scenario": "ch5_gp_case1", "maps": src["maps"]}).encode())
    assert not out.ok and out.error.name == "INVALID_MESSAGE"


def test_tvf_request_sends_a_user_scenario_file(router, spawn_planner, tmp_path):
    """`tvf request PATH` with a relative map file: planned by a service that has no map folders."""
    ep = router.endpoints[0]
    spawn_planner("preq", "--workers", "1")
    path = user_scenario(tmp_path)
    out = tmp_path / "reply.json"
    r = run_cli("request", str(path), "--connect", ep, "--timeout", "20", "--out", str(out), "--no-publish")
    assert r.returncode == 0, r.stderr
    rep = json.loads(out.read_text())
    assert rep["scenario"] == "user_room" and rep["status"] == "SUCCEEDED"
    # --by-path sends the reference: outside the service's folders
    r = run_cli("request", str(path), "--by-path", "--connect", ep, "--timeout", "20", "--no-publish")
    assert r.returncode == 2 and "MAP_PATH_FORBIDDEN" in r.stderr and "hint:" in r.stderr


# --------------------------------------------------------------------------- goal sequences (no processes)
def _three_goal_case(tmp_path):
    """A hand-made three-leg plan of a line of two leaders a, b and a follower c (never planned), and a
    scenario with the same team."""
    from maps.scenario import parse_scenario

    sc = parse_scenario({"schema": "tvf.scenario/1", "name": "seq",
                         "world": {"bounds": [-2, -2, 12, 8], "resolution": 0.1,
                                   "obstacles": [{"type": "circle", "center": [11.0, 7.0], "radius": 0.3}]},
                         "team": [{"id": i, "type": "burger", "start": s} for i, s in
                                  (("a", [0, 0.5]), ("b", [0, -0.5]), ("c", [-1, 0]))],
                         "goals": [[4, 0], [8, 0], [8, 4]],
                         "formation": {"name": "tri", "offsets": {"a": [0, 0.5], "b": [0, -0.5], "c": [-1, 0]}}})
    legs_c = [((0, 0), (4, 0), 0.0, 20.0), ((4, 0), (8, 0), 20.0, 40.0), ((8, 0), (8, 4), 40.0, 60.0)]
    agents = {}
    for a, off in (("a", (0, 0.5)), ("b", (0, -0.5))):
        t, x, y, vx, vy = [], [], [], [], []
        for k, (p0, p1, ts, te) in enumerate(legs_c):
            for j, tt in enumerate(np.linspace(ts, te, 11)):
                if k and j == 0:
                    continue
                f = (tt - ts) / (te - ts)
                t.append(float(tt))
                x.append(p0[0] + f * (p1[0] - p0[0]) + off[0])
                y.append(p0[1] + f * (p1[1] - p0[1]) + off[1])
                vx.append((p1[0] - p0[0]) / (te - ts))
                vy.append((p1[1] - p0[1]) / (te - ts))
        vx[-1] = vy[-1] = 0.0
        agents[a] = {"t": t, "x": x, "y": y, "vx": vx, "vy": vy, "role": "L1" if a == "a" else "L2"}
    legs = [{"index": k, "kind": "goal", "goal": list(p1), "t_start": ts, "t_end": te, "planned": ["a", "b"],
             "leaders": ["a", "b"], "waypoints": {}} for k, (_, p1, ts, te) in enumerate(legs_c)]
    doc = {"schema": "tvf.trajectory/1", "scenario": "seq", "status": "SUCCEEDED", "agents": agents, "legs": legs,
           "roles": {"a": "L1", "b": "L2", "c": "F1"}, "goal": [8, 4],
           "formation": {"name": "tri", "offsets": {"a": [0, 0.5], "b": [0, -0.5], "c": [-1, 0]}}}
    return sc, doc


def _write_logs(log_dir: Path, tracks: dict, t0: float, dt: float = 0.02):
    log_dir.mkdir(parents=True, exist_ok=True)
    for a, fn in tracks.items():
        ts = np.arange(0.0, 70.0, dt)
        P = np.array([fn(t) for t in ts])
        (log_dir / f"{a}.json").write_text(json.dumps({
            "schema": "tvf.tracker_log/1", "agent": a, "dt": dt, "radius": 0.105, "stats": {},
            "samples": {"t": (ts + t0).tolist(), "x": P[:, 0].tolist(), "y": P[:, 1].tolist(),
                        "clearance": [1.0] * len(ts)}}))


def test_goals_are_judged_leg_by_leg_and_reached_needs_the_whole_team_at_the_last(tmp_path):
    from server.demo import _hermite, analyse_run, plan_legs

    sc, doc = _three_goal_case(tmp_path)
    legs = plan_legs(sc, doc)
    assert [lg["goal"] for lg in legs] == [[4, 0], [8, 0], [8, 4]]
    assert legs[2]["targets"]["c"] == pytest.approx([7.0, 4.0])  # follower: leaders' centre + its offset
    assert legs[0]["targets"]["a"] == pytest.approx([4.0, 0.5])
    t0 = 100.0

    def planned(a):
        if a == "c":
            return lambda t: 0.5 * (_hermite(doc["agents"]["a"], [t])[0][0] + _hermite(doc["agents"]["b"], [t])[0][0]) \
                + np.array([-1.0, 0.0])
        return lambda t: _hermite(doc["agents"][a], [t])[0][0]

    ids = ["a", "b", "c"]
    _write_logs(tmp_path / "ok", {a: planned(a) for a in ids}, t0)
    res = analyse_run(sc, tmp_path / "ok", ids, doc=doc, legs=legs, record={}, t0=t0, tol=0.1, pass_tol=0.2,
                      hold_s=2.0)
    assert res["reached"] is True and res["goals_reached"] == 3 and res["goals_total"] == 3
    # at 0.2 m/s the formation centre is within the pass tolerance 0.2 m of an intermediate goal 1 s before the
    # leg ends, and every agent within the goal tolerance 0.1 m of its final target about 0.5 s before (the GP
    # mean slows at the end)
    assert [g["t_reached_s"] for g in res["goals"]] == pytest.approx([19.0, 39.0, 59.5], abs=0.35)
    assert res["collisions"] == 0 and res["formation_rms_m"] == pytest.approx(0.0, abs=1e-3)
    # c stops 1 m short of the second goal: goal 1 reached, goals 2 and 3 not, not reached
    stuck = planned("c")
    _write_logs(tmp_path / "short", {**{a: planned(a) for a in ("a", "b")},
                                     "c": lambda t: stuck(min(t, 35.0))}, t0)
    res = analyse_run(sc, tmp_path / "short", ids, doc=doc, legs=legs, record={}, t0=t0, tol=0.1, pass_tol=0.2,
                      hold_s=2.0)
    assert res["reached"] is False and res["time_s"] is None and res["goals_reached"] == 1
    # intermediate team goals are judged by the formation centre (docs/scenarios.md: goals are for the centre):
    # with c 2 m behind its slot the centre stays 0.67 m short of goal 2
    assert res["goals"][1]["t_reached_s"] is None and res["goals"][1]["centre_min_distance_m"] > 0.2
    assert res["goals"][2]["final_distance_m"]["c"] > 1.0
    for k in ("collisions", "min_clearance_m", "formation_rms_m"):
        assert res[k] is not None, k  # numbers, also for a team that did not arrive


def test_reference_legs_end_at_the_reference_end():
    """A reference scenario's goals are its legs' reference points; the last is the end of the reference."""
    from maps.scenario import load_scenario
    from server.demo import plan_legs
    from server.planning import plan_scenario

    sc = load_scenario("ch6_tri_line")
    out = plan_scenario(sc, overrides={"n_support": 12})
    doc = out.document
    legs = plan_legs(sc, doc)
    assert len(legs) == len(doc["legs"]) >= 2 and all(lg["kind"] == "reference" for lg in legs)
    assert legs[-1]["goal"] == pytest.approx(doc["goal"])
    for lg in legs:
        assert set(lg["targets"]) == set(sc.ids)


def test_fault_spec_parsing():
    from server.demo import Fault

    f = Fault.parse("kill_tracker:r3@gap")
    assert (f.kind, f.agent, f.at) == ("kill_tracker", "r3", "gap")
    f = Fault.parse("restart_router@20+1.5")
    assert (f.kind, f.agent, f.at, f.duration_s) == ("restart_router", None, 20.0, 1.5)
    for bad in ("explode", "kill_tracker@gap", "pause_tracker:r1@soon", "restart_router@-1"):
        with pytest.raises(ValueError):
            Fault.parse(bad)


# --------------------------------------------------------------------------- processes on loopback
def _demo(tmp_path, name, *args, timeout=300):
    out = tmp_path / name
    r = run_cli("demo", "--out", str(out), *args, timeout=timeout)
    s = json.loads((out / "summary.json").read_text())
    return r, s, out


@needs_proc
def test_demo_user_scenario_file_with_relative_map(tmp_path):
    path = user_scenario(tmp_path / "mine")
    r, s, out = _demo(tmp_path, "user", "--scenario", str(path), "--time-scale", "10")
    assert r.returncode == 0, (r.stdout[-2000:], s)
    assert s["scenario"] == "user_room" and s["source"] == str(path.resolve())
    assert s["plan_status"] == "SUCCEEDED" and s["reached"] is True and s["collisions"] == 0
    assert s["goals_total"] == 1 and s["goals"][0]["kind"] == "agent_goals"
    assert s["goals"][0]["final_distance_m"]["u1"] <= 0.1
    assert (out / "paths.png").stat().st_size > 10_000
    log = (out / "logs" / "planner.log").read_text()
    assert str(tmp_path) not in log
    assert_nothing_left(s, out)


@needs_proc
def test_demo_unsolvable_plan_fails_before_any_tracker_starts(tmp_path):
    """A goal sealed off by a wall: the planner answers NO_PATH; the demo exits 1 with the status, the planner's
    message and a hint, starts no tracker, and leaves numbers where numbers are defined."""
    mine = tmp_path / "mine"
    path = user_scenario(mine, goal=(5.0, 2.0), name="sealed")
    doc = yaml.safe_load(path.read_text())
    doc["world"]["map"] = "room.yaml"
    doc["world"].setdefault("obstacles", []).append({"type": "wall", "start": [4.0, 0.0], "end": [4.0, 4.0],
                                                     "thickness": 0.1})
    path.write_text(yaml.safe_dump(doc))
    r, s, out = _demo(tmp_path, "sealed", "--scenario", str(path))
    assert r.returncode == 1
    assert s["plan_status"] == "NO_PATH" and s["plan_error"] == "PLAN_NO_PATH" and "u1" in s["plan_message"]
    assert "tvf plan" in s["hint"] and "--plot plan.png" in s["hint"]
    assert "planning failed: NO_PATH" in r.stdout and "hint:" in r.stdout and "PLAN FAILED" in r.stdout
    assert set(s["pids"]) == {"router", "planner"}  # no tracker was started
    assert not list((out / "logs").glob("track_*.log"))
    assert s["reached"] is False and s["collisions"] == 0 and s["min_clearance_m"] > 0
    assert (out / "trajectory.json").is_file()  # the failed plan's document, to look at
    assert_nothing_left(s, out)


@needs_proc
def test_tracker_killed_in_the_gap_ends_in_a_clear_summary(tmp_path):
    r, s, out = _demo(tmp_path, "kill", "--fault", "kill_tracker:r3@gap", "--budget", "10")
    assert r.returncode == 1
    assert s["lost_agents"] == ["r3"] and s["reached"] is False
    assert [f["fault"] for f in s["faults"]] == ["kill_tracker"] and s["faults"][0]["agent"] == "r3"
    assert s["track_sources"]["r3"] == "states" and "r3" in s["logs_missing"]  # SIGKILL: no log, the demo's record
    assert s["exit_codes"]["track_r3"] == -signal.SIGKILL
    assert all(c == 0 for n, c in s["exit_codes"].items() if n != "track_r3"), s["exit_codes"]
    for k in ("collisions", "min_clearance_m", "formation_rms_m", "goals_total"):
        assert s[k] is not None, k
    assert "reached_by_survivors" in s and "lost r3" in r.stdout
    assert_nothing_left(s, out)


@needs_proc
def test_router_restarted_mid_drive_trackers_keep_driving_and_reconnect(tmp_path):
    """The router is stopped for 1 wall second mid-drive and a new one started on the same port: the leaders
    keep driving their last trajectory through the outage (no messages needed), every session reconnects
    (the demo receives every agent's states again), and nobody collides.  The trackers' reassignment grace is
    raised to 8 s: a restart cuts every liveliness token for its downtime + the router's start (~1.3 s) + the
    clients' reconnection (~1.5 s), and with the default 3 s the role managers would take the partition for lost
    agents and reassign roles (server.role_manager)."""
    # ×4 team time (as tvf bench e2e): at the demo's ×8 the trackers lag on loaded cores, which this test is not about
    r, s, out = _demo(tmp_path, "router", "--fault", "restart_router@20+0.5", "--reassign-grace", "8",
                      "--time-scale", "4")
    ev = s["faults"][0]
    assert ev["fault"] == "restart_router" and ev["resumed_t_s"] > ev["t_s"]
    assert set(s["pids"]) >= {"router", "router_2"} and s["exit_codes"]["router_2"] == 0
    rec = json.loads((out / "logs" / "states_received.json").read_text())
    t0 = rec["t0"]
    for a in s["agents"]:
        ts = [x[0] - t0 for x in rec["states"][a]]
        assert any(t > ev["resumed_t_s"] + 1.0 for t in ts), f"{a}: no state after the restart"
    for a in ("r1", "r2"):  # the leaders tracked their trajectory through the outage without a pause
        lg = json.loads((out / "logs" / f"{a}.json").read_text())
        modes = [(e["t"] - t0, e["mode"]) for e in lg["events"] if e["event"] == "mode"]
        assert not any(ev["t_s"] <= t <= ev["resumed_t_s"] and m != "tracking" for t, m in modes), modes
    assert s["collisions"] == 0, s
    assert (r.returncode == 0) == bool(s["reached"])
    assert_nothing_left(s, out)


@needs_proc
def test_stale_neighbour_while_shaping_through_the_gap(tmp_path):
    """r1 (a leader) stops publishing for 1 wall second (SIGSTOP) in the gap: its neighbours see it stale."""
    r, s, out = _demo(tmp_path, "stale", "--fault", "pause_tracker:r1@gap+1.0")
    ev = s["faults"][0]
    assert ev["fault"] == "pause_tracker" and ev["agent"] == "r1" and ev["resumed_t_s"] >= ev["t_s"]
    # r1 published nothing while paused: the demo's record of its states has a gap of about the pause
    assert s["track_sources"]["r1"] == "log"
    assert isinstance(s["collisions"], int)
    for k in ("reached", "goals_reached", "min_clearance_m", "formation_rms_m", "time_s" if s["reached"] else "goals"):
        assert s[k] is not None, k
    assert (r.returncode == 0) == (s["reached"] and s["collisions"] == 0)
    assert all(c == 0 for c in s["exit_codes"].values()), s["exit_codes"]
    assert_nothing_left(s, out)


@needs_proc
def test_bench_e2e_quick_case_writes_rows_next_to_tvf_sim(tmp_path):
    """`tvf bench e2e --case NAME --json PATH`: one row per selected scenario with the pipeline's and tvf sim's
    figures (the full suite of 16 scenarios takes minutes: BENCHMARKS.md)."""
    out = tmp_path / "e2e.json"
    r = run_cli("bench", "e2e", "--case", "ch4_sim1", "--json", str(out), "--plot", str(tmp_path / "runs"), timeout=600)
    rows = json.loads(out.read_text())
    assert [x["scenario"] for x in rows] == ["ch4_sim1"], r.stderr[-2000:]
    row = rows[0]
    for k in ("scenario", "plan_status", "reached", "goals_reached", "goals_total", "collisions", "min_clearance_m",
              "formation_rms_m", "sim_time_s", "wall_time_s", "sim_reached", "sim_collisions", "sim_min_clearance_m",
              "sim_formation_rms_m", "sim_sim_time_s", "sim_wall_time_s", "close_to_sim"):
        assert k in row, k
    assert row["plan_status"] == "SUCCEEDED" and row["goals_total"] == 1 and row["sim_reached"] is True
    assert (r.returncode == 0) == (row["reached"] and row["collisions"] == 0)
    assert "e2e 1/1 ch4_sim1" in r.stderr and "| ch4_sim1 |" in r.stdout
    assert (tmp_path / "runs" / "ch4_sim1" / "paths.png").is_file()
    assert procs_matching(str(tmp_path)) == []
