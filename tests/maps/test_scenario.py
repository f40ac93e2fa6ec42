"""Scenario loader: every bundled scenario loads, and each class of bad input gets its specific error."""
import copy

import numpy as np
import pytest
import yaml

from maps import CollisionError, MapFileNotFoundError, ScenarioError
from maps.scenario import SCHEMA, list_scenarios, load_scenario, parse_scenario, scenario_path

REQUIRED = {"ch3_six_agents", "ch4_sim1", "ch4_sim2", "ch4_sim3", "ch4_sim4", "ch5_gap", "ch5_three_goals",
            "ch5_three_goals_hex", "ch5_gp_case1", "ch5_gp_case2", "ch5_gp_case3", "ch5_decentralised",
            "ch6_tri_line", "ch6_hetero", "ch6_circle"}


def test_all_thesis_scenarios_are_bundled():
    assert REQUIRED <= set(list_scenarios())


@pytest.mark.parametrize("name", sorted(REQUIRED))
def test_bundled_scenario_loads_collision_free(name):
    sc = load_scenario(name)  # the loader raises CollisionError on a bad start/goal
    assert sc.name == name
    starts = np.array([a.start[:2] for a in sc.agents])
    radii = np.array([a.radius for a in sc.agents])
    assert np.all(sc.world.distance(starts) > radii)
    # no two agents start overlapping
    d = np.hypot(*(starts[:, None] - starts[None]).transpose(2, 0, 1))
    np.fill_diagonal(d, np.inf)
    assert np.all(d > radii[:, None] + radii[None])
    for g in sc.goals:
        assert sc.world.distance(g)[0] > 0
    if sc.formation is not None:
        assert sc.formation.offset_array(list(sc.formation.offsets)).shape[1] == 2


def _base():
    return {
        "schema": SCHEMA, "name": "t",
        "world": {"bounds": [0, 0, 5, 5], "obstacles": [{"type": "circle", "center": [2.5, 2.5], "radius": 0.5}]},
        "team": [{"id": "a", "type": "burger", "start": [0.5, 0.5, 0.0]}, {"id": "b", "type": "waffle", "start": [1.5, 0.5, 0.0]}],
        "goals": [[4.5, 4.5]],
    }


def _mut(fn):
    d = _base()
    fn(d)
    return d


@pytest.mark.parametrize("doc,path,match", [
    (_mut(lambda d: d.update(schema="tvf.scenario/9")), "schema", "tvf.scenario/1"),
    (_mut(lambda d: d.update(colour="red")), "", "unknown key"),
    (_mut(lambda d: d["team"][0].update(type="tank")), "team[0].type", "burger, waffle, crazyflie"),
    (_mut(lambda d: d["team"][1].update(start=[1, "x", 0])), "team[1].start[1]", "number"),
    (_mut(lambda d: d["team"][1].update(start=[1, float("nan"), 0])), "team[1].start[1]", "finite"),
    (_mut(lambda d: d["team"][0].update(limits={"v_max": -1})), "team[0].limits.v_max", "> 0"),
    (_mut(lambda d: d["team"][0].update(id="a b")), "team[0].id", r"A-Za-z0-9_"),
    (_mut(lambda d: d["team"][1].update(id="a")), "team", "duplicate"),
    (_mut(lambda d: d["world"]["obstacles"].append({"type": "circle", "center": [1, 1]})), "world.obstacles[1]", "radius"),
    (_mut(lambda d: d["world"].update(bounds=[0, 0, -5, 5])), "world.bounds", "xmax > xmin"),
    (_mut(lambda d: d["world"].update(obstacles=True)), "world.obstacles", "list of obstacles"),
    (_mut(lambda d: d["world"].update(obstacles={"type": "circle"})), "world.obstacles", "list of obstacles"),
    (_mut(lambda d: d.update(topology={"a": ["zz"]})), "topology.a", "unknown neighbour"),
    (_mut(lambda d: d.update(formation={"offsets": {"a": [0, 0]}})), "formation.offsets", "missing offsets"),
    (_mut(lambda d: d.update(formation={"set": [{"name": "w", "min_width": 0.5, "offsets": {"a": [0, 0], "b": [1, 0]}},
                                                {"name": "n", "min_width": 1.5, "offsets": {"a": [0, 0], "b": [0, 1]}}]})),
     "formation.set", "strictly decrease"),
    (_mut(lambda d: d.update(reference={"type": "circle", "center": [0, 0]})), "reference", "missing"),
    (_mut(lambda d: d.update(parameters={"controler": {"eta": 1}})), "parameters", "unknown key"),
])
def test_bad_field_names_file_and_path(doc, path, match):
    with pytest.raises(ScenarioError, match=match) as ei:
        parse_scenario(doc, source="bad.yaml")
    assert ei.value.source == "bad.yaml"
    assert ei.value.path == path
    assert "bad.yaml" in str(ei.value)


@pytest.mark.parametrize("mut,path", [
    (lambda d: d["team"][0].update(start=[2.5, 2.5, 0]), "team[0].start"),
    (lambda d: d["team"][0].update(start=[2.5, 2.0, 0]), "team[0].start"),  # 0.5 from the centre: touching
    (lambda d: d.update(goals=[[2.6, 2.4]]), "goals[0]"),
    (lambda d: d["team"][1].update(goals=[[9.0, 9.0]]), "team[1].goals[0]"),  # off the map
])
def test_start_or_goal_in_collision(mut, path):
    with pytest.raises(CollisionError) as ei:
        parse_scenario(_mut(mut), source="c.yaml")
    assert ei.value.path == path


def test_files_errors(tmp_path):
    with pytest.raises(MapFileNotFoundError, match="unknown scenario"):
        scenario_path("no_such_scenario")
    with pytest.raises(MapFileNotFoundError):
        load_scenario(tmp_path / "missing.yaml")
    bad = tmp_path / "bad.yaml"
    bad.write_text("schema: [unclosed")
    with pytest.raises(ScenarioError, match="YAML"):
        load_scenario(bad)


def test_load_from_path_round_trip(tmp_path):
    p = tmp_path / "mine.yaml"
    p.write_text(yaml.safe_dump(_base()))
    sc = load_scenario(p)
    assert sc.ids == ("a", "b") and sc.source == str(p)
    assert sc.agent("b").radius == pytest.approx(0.22)  # waffle default
    with pytest.raises(ScenarioError, match="unknown agent"):
        sc.agent("zz")


def test_map_server_scenario_matches_primitive_twin():
    """map_arena5 is ch5_decentralised rasterised at 5 cm: distances agree within ~one cell."""
    grid_sc = load_scenario("map_arena5")
    prim_sc = load_scenario("ch5_decentralised")
    assert grid_sc.world.grid is not None and not grid_sc.world.primitives
    rng = np.random.default_rng(3)
    pts = rng.uniform([-0.8, -2.3], [3.8, 2.3], size=(500, 2))
    d_prim = prim_sc.world.distance(pts)
    d_grid = grid_sc.world.distance(pts)
    near = np.abs(d_prim) < 1.0
    # rasterisation (cell centre test) + EDT between centres: at most ~1.5 cells apart
    assert np.max(np.abs(d_grid[near] - d_prim[near])) <= 1.5 * 0.05 + 1e-9


def test_unmapped_obstacles_are_in_the_world_but_not_in_the_map():
    """world.unmapped: obstacles the robots (and their LiDARs, collision tests) meet but the planner's map lacks."""
    d = _base()
    d["world"]["unmapped"] = [{"type": "rectangle", "center": [4.0, 1.0], "size": [0.4, 0.4]}]
    sc = parse_scenario(d, source="u.yaml")
    assert len(sc.unmapped) == 1 and len(sc.world.primitives) == 2 and len(sc.map_world.primitives) == 1
    p = np.array([[4.0, 1.0]])
    assert sc.world.distance(p)[0] < 0 < sc.map_world.distance(p)[0]
    assert sc.map_world.bounds == sc.world.bounds
    with pytest.raises(ScenarioError, match="list of obstacles") as ei:
        parse_scenario(_mut(lambda d: d["world"].update(unmapped={"type": "circle"})), source="u.yaml")
    assert ei.value.path == "world.unmapped"
    with pytest.raises(ScenarioError, match="radius") as ei:
        parse_scenario(_mut(lambda d: d["world"].update(unmapped=[{"type": "circle", "center": [1, 1]}])), source="u.yaml")
    assert ei.value.path == "world.unmapped[0]"
    # a start inside an unmapped obstacle is still a collision (the robot is in the real world)
    with pytest.raises(CollisionError):
        parse_scenario(_mut(lambda d: (d["world"].update(unmapped=[{"type": "circle", "center": [0.5, 0.5], "radius": 0.3}]))),
                       source="u.yaml")
    plain = load_scenario("ch5_gap")
    assert plain.unmapped == () and plain.map_world is plain.world
