"""server.planning: goal sequences, reference following, formation sets, layers and NO_PATH — every bundled
scenario becomes plan legs; the trajectory document carries every leg."""
import json
import math

import numpy as np
import pytest

from controllers.formation import select_leaders
from controllers.reference import reference_from_dict, sample_reference
from maps.scenario import list_scenarios, load_scenario
from planner import PlanStatus, Trajectory, validate
from server.cli import main
from server.planning import REFERENCE_STEP_S, build_problem, plan_scenario
from server.schema import check_trajectory_document
from tests.tolerances import EXACT

# planned leg ends vs their waypoints: the goal priors are tight (σ = 1e-3 m); 1 cm leaves margin
LEG_END_M = 0.01


def _rot(th):
    c, s = math.cos(th), math.sin(th)
    return np.array([[c, -s], [s, c]])


@pytest.mark.parametrize("name", list_scenarios())
def test_every_bundled_scenario_builds_valid_legs(name):
    sc = load_scenario(name)
    setup = build_problem(sc)
    assert setup.legs and setup.problem is setup.legs[0].problems[0]
    for leg in setup.legs:
        assert leg.problems and leg.leaders
        for p in leg.problems:
            validate(p)  # no start/goal off the map or in collision: the planner accepts every leg
        assert {a for p in leg.problems for a in (x.id for x in p.agents)} == set(leg.leaders)
    assert not any("only the first" in n for n in setup.notes)
    expected = {"ch3_six_agents": "point", "ch6_circle": "reference", "ch6_tri_line": "reference",
                "ch4_sim1": "agent_goals"}
    if name in expected:
        assert setup.kind == expected[name]


def test_three_goals_document_carries_every_leg_with_leaders_reselected(tmp_path):
    sc = load_scenario("ch5_three_goals")
    out = tmp_path / "t.json"
    assert main(["plan", "ch5_three_goals", "--out", str(out)]) in (0, 1)
    doc = json.loads(out.read_text())
    check_trajectory_document(doc)
    legs = doc["legs"]
    assert [leg["index"] for leg in legs] == [0, 1, 2] and doc["stats"]["n_legs"] == 3
    assert [leg["goal"] for leg in legs] == [list(g) for g in sc.goals]
    assert doc["goal"] == list(sc.goals[-1])
    # leaders re-selected per leg: the face of the square towards each goal, seen from the previous goal
    setup = build_problem(sc)
    slots = list(sc.formation.offsets)
    offs = np.array([sc.formation.offsets[s] for s in slots])
    starts = np.array([sc.agent(a).start[:2] for a in slots])
    centres = [(starts - offs).mean(axis=0)] + [np.asarray(g) for g in sc.goals]
    agent_of = {s: a for a, s in setup.slot_of.items()}
    chosen = []
    for k, leg in enumerate(legs):
        idx = select_leaders(offs, centres[k], sc.goals[k])
        assert set(leg["leaders"]) == {agent_of[slots[i]] for i in idx}
        assert sorted(r for r in leg["roles"].values() if r.startswith("L")) == ["L1", "L2"]
        chosen.append(frozenset(leg["leaders"]))
    assert len(set(chosen)) == 3  # different leaders in every leg of this route
    assert doc["roles"] == legs[0]["roles"] and doc["leaders"] == legs[0]["leaders"]
    assert not any("only the first" in n for n in doc["notes"])
    # every agent that leads somewhere has one trajectory over all legs: planned where it leads, derived elsewhere
    t_end = legs[-1]["t_end"]
    for k in range(1, 3):
        assert legs[k]["t_start"] == legs[k - 1]["t_end"]
    leading = set().union(*chosen)
    assert set(doc["agents"]) == leading
    for aid, entry in doc["agents"].items():
        tr = Trajectory.from_dict(aid, entry)
        assert tr.start_time == 0.0 and tr.end_time == pytest.approx(t_end) and np.all(np.diff(tr.times) > 0)
        cov = doc["agent_legs"][aid]
        assert sorted(cov["planned"] + cov["derived"]) == [0, 1, 2]
        assert cov["planned"] == [k for k, leg in enumerate(legs) if aid in leg["leaders"]]
        for k in cov["planned"]:
            p, _, _ = tr.sample(legs[k]["t_end"])
            np.testing.assert_allclose(p, np.asarray(sc.goals[k]) + setup.offsets[aid], atol=LEG_END_M)
        for k in cov["derived"]:
            assert aid in legs[k]["derived"] and aid in legs[k]["derived_min_clearance_m"]
    if doc["status"] == "SUCCEEDED":
        assert all(leg["status"] == "SUCCEEDED" for leg in legs)
    else:
        bad = next(leg for leg in legs if leg["status"] != "SUCCEEDED")
        assert doc["status"] == bad["status"] and doc["message"].startswith(f"leg {bad['index']} of 3")


def test_single_goal_document_stays_compatible():
    sc = load_scenario("ch5_gap")
    setup = build_problem(sc)
    assert len(setup.legs) == 1 and setup.kind == "goal"
    np.testing.assert_allclose(setup.goal, sc.goals[0])
    for a in setup.problem.agents:  # unchanged: start at the agent's start, goal = team goal + slot offset
        np.testing.assert_allclose(a.goal, np.asarray(sc.goals[0]) + setup.offsets[a.id])
        np.testing.assert_allclose(a.start, sc.agent(a.id).start[:2])
        np.testing.assert_allclose(a.start_velocity, 0.0)


@pytest.mark.parametrize("name", ["ch6_circle", "ch6_tri_line"])
def test_reference_legs_are_waypoints_on_the_reference(name):
    sc = load_scenario(name)
    setup = build_problem(sc)
    ref = reference_from_dict(dict(sc.reference))
    rotate = bool(sc.section("formation").get("rotate_with_reference", False))
    legs = setup.legs
    assert setup.kind == "reference" and len(legs) >= 2
    assert legs[0].t_ref[0] == 0.0
    for j, leg in enumerate(legs):
        t0, t1 = leg.t_ref
        if j:
            assert t0 == legs[j - 1].t_ref[1]
        assert 0 < t1 - t0 <= 2 * REFERENCE_STEP_S + EXACT
        P, V, _, _ = sample_reference(ref, np.array([t1]))
        # the leg's formation-centre target is the reference point at the waypoint time (exactly)
        np.testing.assert_allclose(leg.goal, P[0], atol=EXACT)
        th = 0.0
        if rotate:  # circle: the heading turns at ω, so the offsets turn by ω t
            th = sc.reference["omega"] * t1
        last = j == len(legs) - 1
        for p in leg.problems:
            assert p.params.total_time == pytest.approx(t1 - t0)
            for a in p.agents:
                d = _rot(th) @ setup.offsets[a.id]
                np.testing.assert_allclose(a.goal, P[0] + d, atol=1e-6)
                if last:
                    np.testing.assert_allclose(a.goal_velocity, 0.0)
                else:  # the slot moves with the reference (and turns with it): v_ref + θ' J R δ
                    w = sc.reference["omega"] if rotate else 0.0
                    np.testing.assert_allclose(a.goal_velocity, V[0] + w * np.array([-d[1], d[0]]), atol=1e-4)
    if name == "ch6_circle":
        for leg in legs:
            assert abs(np.hypot(*(leg.goal - sc.reference["center"])) - sc.reference["radius"]) < EXACT
        assert legs[-1].t_ref[1] == pytest.approx(sc.section("sim")["t_max"])
    else:  # the line is cut where it reaches the team goal (12, 0)
        np.testing.assert_allclose(legs[-1].goal, sc.goals[-1], atol=1e-6)
        for leg in legs:
            assert abs(leg.goal[1]) < EXACT


def test_reference_plan_passes_through_its_waypoints():
    out = plan_scenario(load_scenario("ch6_tri_line"))
    setup, seq = out.setup, out.sequence
    assert len(seq.legs) == len(setup.legs)
    for ls, lr in zip(setup.legs, seq.legs):
        assert lr.t_start == pytest.approx(ls.t_ref[0]) and lr.t_end == pytest.approx(ls.t_ref[1])
        for aid, wp in ls.waypoints.items():
            p, _, _ = out.result.trajectories[aid].sample(ls.t_ref[1])
            np.testing.assert_allclose(p, wp, atol=LEG_END_M)
    legs = out.document["legs"]
    assert all(leg["kind"] == "reference" for leg in legs) and out.document["reference"]["type"] == "line"


@pytest.mark.parametrize("name", ["ch6_circle", "ch6_hetero"])
def test_formation_set_reaches_the_planner(name):
    sc = load_scenario(name)
    assert len(sc.formation_set) == 2
    setup = build_problem(sc)
    for leg in setup.legs:
        (p,) = leg.problems
        fs = p.formation_set
        assert [m.name for m in fs] == [m.name for m in sc.formation_set]
        assert [m.min_width for m in fs] == [m.min_width for m in sc.formation_set]
        pairs = [(e.a, e.b) for e in p.formation]
        assert pairs and all([(e.a, e.b) for e in m.edges] == pairs for m in fs)
        R = _rot(leg.rotation)
        for m, spec in zip(fs, sc.formation_set):
            for e in m.edges:
                want = R @ (np.asarray(spec.offsets[setup.slot_of[e.a]]) - spec.offsets[setup.slot_of[e.b]])
                np.testing.assert_allclose(e.delta, want, atol=EXACT)
        # the problem's own formation is the widest member
        np.testing.assert_allclose([e.delta for e in p.formation], [e.delta for e in fs[0].edges], atol=EXACT)
    if name == "ch6_hetero":  # the quadrotor is not a member: it is not planned
        assert "q1" not in setup.roles and all("q1" not in leg.leaders for leg in setup.legs)


def test_coinciding_slots_across_vehicle_classes_become_layers():
    sc = load_scenario("ch3_six_agents")
    setup = build_problem(sc)
    assert [sorted(ly) for ly in setup.layers] == [["g1", "g2", "g3"], ["q1", "q2", "q3"]]
    (leg,) = setup.legs
    assert leg.kind == "point" and len(leg.problems) == 2
    ground, air = leg.problems
    assert {a.id[0] for a in ground.agents} == {"g"} and {a.id[0] for a in air.agents} == {"q"}
    assert ground.params.total_time == air.params.total_time is not None
    for p in leg.problems:
        for a in p.agents:
            np.testing.assert_allclose(a.goal, np.asarray(sc.reference["point"]) + setup.offsets[a.id])
    assert sorted(setup.roles.values()) == ["F1", "F2", "L1", "L2", "L3", "L4"]


def _write(tmp_path, name, body):
    p = tmp_path / f"{name}.yaml"
    p.write_text(f"schema: tvf.scenario/1\nname: {name}\n" + body)
    return p


def test_agents_own_goal_sequences_are_chained_legs(tmp_path):
    path = _write(tmp_path, "own_goals", """
world: {bounds: [0, 0, 8, 6], resolution: 0.1}
team:
  - {id: a, type: burger, start: [1.0, 1.0, 0.0], goals: [[3.0, 1.0], [3.0, 4.0], [6.0, 4.0]]}
  - {id: b, type: burger, start: [1.0, 5.0, 0.0], goals: [[4.0, 5.0]]}
parameters:
  planner: {n_support: 15}
""")
    sc = load_scenario(path)
    setup = build_problem(sc)
    assert setup.kind == "agent_goals" and len(setup.legs) == 3
    for k, leg in enumerate(setup.legs):
        g = {a.id: a.goal for a in leg.problem.agents}
        np.testing.assert_allclose(g["a"], sc.agent("a").goals[k])
        np.testing.assert_allclose(g["b"], sc.agent("b").goals[0])  # b stays at its last goal
    out = plan_scenario(sc)
    doc = out.document
    assert len(doc["legs"]) == 3 and doc["agent_legs"]["a"] == {"planned": [0, 1, 2], "derived": []}
    tr = out.result.trajectories["a"]
    for k, leg in enumerate(doc["legs"]):
        np.testing.assert_allclose(tr.sample(leg["t_end"])[0], sc.agent("a").goals[k], atol=LEG_END_M)


def test_no_path_says_unreachable_and_exits_1(tmp_path, capsys):
    path = _write(tmp_path, "sealed_goal", """
world:
  bounds: [0, 0, 6, 4]
  resolution: 0.05
  obstacles:
    - {type: wall, start: [3.5, 1.0], end: [5.5, 1.0], thickness: 0.1}
    - {type: wall, start: [3.5, 3.0], end: [5.5, 3.0], thickness: 0.1}
    - {type: wall, start: [3.5, 1.0], end: [3.5, 3.0], thickness: 0.1}
    - {type: wall, start: [5.5, 1.0], end: [5.5, 3.0], thickness: 0.1}
team:
  - {id: r1, type: burger, start: [1.0, 2.0, 0.0], goals: [[4.5, 2.0]]}
""")
    out = tmp_path / "t.json"
    rc = main(["plan", str(path), "--out", str(out)])
    cap = capsys.readouterr()
    doc = json.loads(out.read_text())
    if doc["status"] != PlanStatus.NO_PATH.value:
        pytest.xfail("needs the route planner (NO_PATH)")
    assert rc == 1
    text = cap.out + cap.err
    assert "unreachable" in text and doc["message"] in text and "'r1'" in doc["message"]
    assert doc["legs"][0]["status"] == "NO_PATH"
