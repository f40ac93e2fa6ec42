"""`tvf plan`: every flag, exit codes, the tvf.trajectory/1 document, and server.planning's wiring."""
import json

import numpy as np
import pytest

from maps.scenario import load_scenario
from planner import Trajectory
from server.cli import main
from server.planning import build_problem


def test_plan_writes_document_and_summary(tmp_path, capsys):
    out = tmp_path / "traj.json"
    rc = main(["plan", "ch5_gp_case1", "--out", str(out)])
    line = capsys.readouterr().out.strip()
    assert rc == 0
    assert line.startswith("ch5_gp_case1: SUCCEEDED in ") and "min clearance" in line and "ms" in line
    doc = json.loads(out.read_text())
    assert doc["schema"] == "tvf.trajectory/1" and doc["status"] == "SUCCEEDED"
    assert doc["roles"] == {"r1": "L1", "r2": "L2", "r3": "F1", "r4": "F2"}
    assert set(doc["agents"]) == {"r1", "r2"}
    for aid, e in doc["agents"].items():
        assert set(e) == {"t", "x", "y", "vx", "vy", "role"}
        # the route's length sets the support count (route_spacing), never below n_support = 50
        assert len(e["t"]) == len(e["x"]) >= 50 and e["role"] == doc["roles"][aid]
        tr = Trajectory.from_dict(aid, e)
        # the scenario's 45 s horizon, stretched only as far as the dense speed limit needs (≤ 5 %)
        assert tr.duration == pytest.approx(doc["stats"]["total_time_s"]) and 45.0 <= tr.duration <= 45.0 * 1.05
    assert doc["stats"]["iterations"] >= 1 and doc["stats"]["min_clearance_m"] > 0
    assert doc["formation"]["factor"] is True and doc["formation"]["edges"][0]["delta"] == [0.0, 1.0]
    from server.schema import check_trajectory_document  # the wire layer accepts it

    check_trajectory_document(doc)


def test_no_formation_plot_and_set(tmp_path, capsys):
    out, png = tmp_path / "t.json", tmp_path / "p.png"
    rc = main(["plan", "ch5_gp_case2", "--out", str(out), "--plot", str(png), "--no-formation",
               "--set", "n_support=30", "--set", "check_inter=3", "--set", "route_spacing=100"])
    assert rc == 0
    assert "no formation factor" in capsys.readouterr().out
    doc = json.loads(out.read_text())
    assert doc["formation"]["factor"] is False and doc["stats"]["n_support"] == 30
    assert len(doc["agents"]["r1"]["t"]) == 30
    assert png.stat().st_size > 10_000 and png.read_bytes()[:4] == b"\x89PNG"


def test_refine_flag(tmp_path, capsys):
    out = tmp_path / "t.json"
    rc = main(["plan", "ch5_gp_case1", "--out", str(out), "--refine", "--set", "n_support=25"])
    line = capsys.readouterr().out
    doc = json.loads(out.read_text())
    assert "refined:" in line
    assert set(doc["refined"]) == {"r1", "r2"}
    for r in doc["refined"].values():
        assert {"t", "x", "y", "theta", "v", "omega", "status"} <= set(r)
        assert max(abs(v) for v in r["v"]) <= 0.22 + 1e-6
    assert rc == (0 if all(r["status"] == "SUCCEEDED" for r in doc["refined"].values()) else 1)


def test_unsuccessful_plan_exits_1_and_still_writes(tmp_path, capsys):
    out = tmp_path / "t.json"
    rc = main(["plan", "ch5_gp_case3", "--out", str(out), "--set", "max_iterations=1"])
    assert rc == 1
    doc = json.loads(out.read_text())
    assert doc["status"] != "SUCCEEDED" and set(doc["agents"]) == {"r1", "r2"}


@pytest.mark.parametrize("argv", [
    ["plan", "no_such_scenario", "--out", "x.json"],
    ["plan", "ch5_gp_case1", "--out", "x.json", "--set", "qc=-1"],
    ["plan", "ch5_gp_case1", "--out", "x.json", "--set", "no_such_param=1"],
    ["plan", "ch5_gp_case1", "--out", "x.json", "--set", "n_support"],
])
def test_bad_input_exits_2(argv, tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    assert main(argv) == 2
    assert "tvf plan: error:" in capsys.readouterr().err
    assert not (tmp_path / "x.json").exists()


def test_build_problem_leaders_roles_and_goals():
    setup = build_problem(load_scenario("ch5_gap"))
    # the goal is to the right: the right-hand slots (offsets +0.5 in x) lead
    assert set(setup.leaders) == {"r2", "r3"}
    assert sorted(setup.roles.values()) == ["F1", "F2", "L1", "L2"]
    pr = setup.problem
    sc = load_scenario("ch5_gap")
    for a in pr.agents:
        np.testing.assert_allclose(a.goal, np.asarray(sc.goals[0]) + setup.offsets[a.id])
        np.testing.assert_allclose(a.start, sc.agent(a.id).start[:2])
    (e,) = pr.formation
    np.testing.assert_allclose(e.delta, setup.offsets[e.a] - setup.offsets[e.b])


def test_formation_comparison_on_bundled_scenario(tmp_path):
    from server.planning import formation_comparison

    png = tmp_path / "cmp.png"
    setup, cmp = formation_comparison(load_scenario("ch5_gp_case2"), plot_path=png)
    assert cmp.with_formation.succeeded and cmp.without_formation.succeeded
    # case 2: both leaders shift down together with the factor; independently they drift apart
    assert cmp.metrics_with.rms_displacement_error_m < 0.5 * cmp.metrics_without.rms_displacement_error_m
    assert png.stat().st_size > 10_000
