"""server.compose: a scenario's parameters composed once into typed configs; one default per parameter."""
from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from controllers.apf import ApfParams
from controllers.errors import ControllerValueError
from controllers.formation import FormationParams
from controllers.simulate import SimConfig
from controllers.sliding_mode import make_controller
from maps.errors import MapValueError
from maps.raycast import LidarSpec
from maps.scenario import load_scenario, parse_scenario
from server.compose import (DEMO_GOAL_TOLERANCE_M, PARTS, TRACKER_CONTROL_PERIOD_S, Composed, compose,
                            control_period_s, demo_goal_tolerance_m, planner_options, sim_t_max)


def _doc(**parameters):
    return {"schema": "tvf.scenario/1", "name": "t", "world": {"bounds": [0, 0, 4, 4]},
            "team": [{"id": "a", "type": "burger", "start": [1, 1, 0], "goals": [[3, 3]]},
                     {"id": "q", "type": "crazyflie", "start": [2, 1, 0]}],
            "parameters": parameters}


def _sc(**parameters):
    return parse_scenario(_doc(**parameters), source="x.yaml")


def test_cheap_parts_match_the_packages_own_parsers():
    sc = load_scenario("ch4_sim1")
    c = compose(sc)
    assert isinstance(c, Composed) and c.scenario is sc
    assert c.sim == SimConfig(**sc.section("sim")) and c.sim.goal_tolerance == 0.07  # the scenario's value
    assert c.controller == make_controller("tsmc", sc.section("controller"))
    assert c.apf == ApfParams.from_mapping(sc.section("apf"))
    assert c.formation == FormationParams.from_section(sc.section("formation"))
    assert c.lidar == LidarSpec()
    assert c.planner is None and dict(c.refine) == {}  # GTSAM parts only when asked
    assert compose(sc, controller="smc").controller == make_controller("smc", sc.section("controller"))


def test_every_bundled_scenario_composes():
    from maps.scenario import list_scenarios

    for name in list_scenarios():
        c = compose(load_scenario(name))
        assert c.sim.t_max == c.t_max == sim_t_max(c.scenario)


def test_errors_name_the_file_and_the_field_path_and_keep_their_type():
    with pytest.raises(ControllerValueError, match=r"^x\.yaml: parameters\.sim\.tmax: unknown sim parameter 'tmax'; known: "):
        compose(_sc(sim={"tmax": 3.0}))
    with pytest.raises(ControllerValueError, match=r"^x\.yaml: parameters\.sim\.dt: SimConfig\.dt must be a positive"):
        compose(_sc(sim={"dt": -1.0}))
    with pytest.raises(ControllerValueError,
                       match=r"^x\.yaml: parameters\.controller\.bogus: unknown tsmc controller parameter 'bogus'"):
        compose(_sc(controller={"bogus": 1.0}))
    with pytest.raises(ControllerValueError, match=r"^x\.yaml: parameters\.apf\.gain_k: unknown APF parameter 'gain_k'"):
        compose(_sc(apf={"gain_k": 1.0}))
    with pytest.raises(ControllerValueError, match=r"^x\.yaml: parameters\.formation\.p: FormationParams\.p must be in"):
        compose(_sc(formation={"p": 2.0}))
    with pytest.raises(MapValueError, match=r"^x\.yaml: parameters\.lidar\.beams: unknown LiDAR parameter 'beams'"):
        compose(_sc(lidar={"beams": 10.0}))
    with pytest.raises(ValueError, match="unknown composition part"):
        compose(_sc(), parts=("sim", "nope"))


def test_lidar_section_takes_integral_floats():
    # the loader gives 90.0 for `n_beams: 90`; LidarSpec(**section) refused it, the composed spec takes it
    c = compose(_sc(lidar={"n_beams": 90.0, "range_max": 2.0}))
    assert c.lidar == LidarSpec(n_beams=90, range_max=2.0) and type(c.lidar.n_beams) is int


def test_one_default_per_parameter_and_the_distinct_pairs():
    sc = _sc()
    c = compose(sc)
    # the simulator's step and the trackers' control period are two parameters with one default each
    assert c.sim.dt == SimConfig.dt == 0.01
    assert c.control_period_s == control_period_s(sc) == TRACKER_CONTROL_PERIOD_S == 0.02
    # the simulator's at-goal test and the demo's final-goal tolerance: two parameters, one default each
    assert c.sim.goal_tolerance == SimConfig.goal_tolerance == 0.05
    assert c.demo_goal_tolerance_m == DEMO_GOAL_TOLERANCE_M == 0.15
    # a scenario that sets the key sets both of a pair, as before
    s2 = _sc(sim={"dt": 0.05, "goal_tolerance": 0.2})
    c2 = compose(s2, demo_goal_tolerance=None)
    assert (c2.sim.dt, c2.control_period_s, c2.sim.goal_tolerance, c2.demo_goal_tolerance_m) == (0.05, 0.05, 0.2, 0.2)
    assert demo_goal_tolerance_m(s2, 0.3) == 0.3 == compose(s2, demo_goal_tolerance=0.3).demo_goal_tolerance_m
    assert sim_t_max(sc) == SimConfig.t_max == 100.0


def test_planner_options_is_the_one_merge_and_idempotent():
    sc = load_scenario("ch5_gp_case1")
    m = planner_options(sc, {"n_support": 12})
    assert dict(m) == {**sc.section("planner"), "n_support": 12}
    assert planner_options(sc, m) == m  # merging the merged options again changes nothing
    with pytest.raises(TypeError):
        m["n_support"] = 3  # read-only


def test_planner_and_refine_parts():
    from planner import PlannerParams
    from planner.errors import InvalidParameterError
    from planner.refine import RefineParams

    sc = load_scenario("ch5_gp_case1")
    c = compose(sc, options={"n_support": 12.0}, parts=PARTS)
    assert c.planner == PlannerParams.from_dict({**sc.section("planner"), "n_support": 12})
    assert type(c.planner.n_support) is int
    ground = [a for a in sc.agents if a.is_ground]
    assert set(c.refine) == {a.id for a in ground}
    a = ground[0]
    r = c.refine[a.id]
    assert isinstance(r, RefineParams) and r.control_period_s == TRACKER_CONTROL_PERIOD_S
    assert (r.v_max, r.omega_max, r.robot_radius, r.allow_reverse) == (a.v_max, a.omega_max, a.radius, False)
    assert r.max_step_s == max(RefineParams.max_step_s, TRACKER_CONTROL_PERIOD_S)
    with pytest.raises(InvalidParameterError, match=r"^bundled:ch5_gp_case1: planner\.n_supports: unknown planner "
                                                    r"parameter 'n_supports'"):
        compose(sc, options={"n_supports": 3}, parts=("planner",))
    with pytest.raises(InvalidParameterError, match=r"^x\.yaml: parameters\.planner\.qcc: unknown planner parameter"):
        compose(_sc(planner={"qcc": 1.0}), parts=("planner",))


def test_service_cost_defaults_mirror_the_planner():
    """The service's cost model must not import GTSAM: its defaults are a mirror of PlannerParams' (one wins)."""
    from planner import PlannerParams
    from server.planner_service import DEFAULT_N_SUPPORT, PLANNER_DEFAULTS

    assert DEFAULT_N_SUPPORT == PLANNER_DEFAULTS["n_support"] == PlannerParams.n_support
    assert {k: getattr(PlannerParams(), k) for k in PLANNER_DEFAULTS} == PLANNER_DEFAULTS


def test_composed_is_frozen_and_checked():
    c = compose(_sc())
    with pytest.raises(dataclasses.FrozenInstanceError):
        c.sim = None
    with pytest.raises(MapValueError, match="control_period_s"):
        Composed(scenario=None, control_period_s=0.0)


# --------------------------------------------------------------------------- the users take the composed configs
def _count_compose(monkeypatch):
    import server.compose as sc_mod

    calls = []
    real = sc_mod.compose

    def counting(*a, **kw):
        calls.append(kw.get("parts"))
        return real(*a, **kw)

    monkeypatch.setattr(sc_mod, "compose", counting)
    return calls


@pytest.mark.parametrize("argv", [
    ["sim", "ch4_sim1", "--t-max", "1"],                                   # novel APF, per-agent goal
    ["sim", "ch4_sim1", "--controller", "smc", "--apf", "classic", "--t-max", "1", "--seed", "3"],
    ["sim", "ch5_gap", "--t-max", "1"],                                    # supervised formation hook
    ["sim", "ch5_gp_case1", "--t-max", "1"],                               # planned leaders (GPMP2)
    ["sim", "ch6_hetero", "--apf", "none", "--formation", "off", "--t-max", "1"],
])
def test_tvf_sim_composes_exactly_once(monkeypatch, capsys, argv):
    from server.cli import main

    calls = _count_compose(monkeypatch)
    assert main(argv) in (0, 1)
    assert capsys.readouterr().out.startswith(argv[1])  # it ran and printed its summary
    assert len(calls) == 1, f"{argv}: compose called {len(calls)} times ({calls})"
    # the APF's section only when the APF runs; the LiDAR always (the simulator's, as the trackers')
    assert ("apf" in calls[0]) == ("none" not in argv) and "lidar" in calls[0]


def _scenario_file(tmp_path, **parameters):
    import yaml

    from maps.scenario import scenario_path

    doc = yaml.safe_load(scenario_path("ch4_sim1").read_text())
    for sec, vals in parameters.items():
        doc.setdefault("parameters", {}).setdefault(sec, {}).update(vals)
    path = tmp_path / "bad_params.yaml"
    path.write_text(yaml.safe_dump(doc))
    return path


@pytest.mark.parametrize("section, key, what", [("sim", "tmax", "unknown sim parameter 'tmax'"),
                                                ("controller", "bogus", "unknown tsmc controller parameter 'bogus'"),
                                                ("apf", "gain_k", "unknown APF parameter 'gain_k'")])
def test_tvf_sim_bad_parameter_in_a_file_exits_2_naming_file_and_field(tmp_path, capsys, section, key, what):
    from server.cli import main

    path = _scenario_file(tmp_path, **{section: {key: 1.0}})
    # with command-line values merged into the sim and controller sections the file's key is still named where it is
    assert main(["sim", str(path), "--t-max", "1", "--set", "eta=0.2"]) == 2
    err = capsys.readouterr().err
    assert str(path) in err and f"parameters.{section}.{key}" in err and what in err, err


def test_tvf_sim_bad_command_line_value_names_the_merged_section(capsys):
    from server.cli import main

    assert main(["sim", "ch4_sim1", "--set", "bogus=1", "--t-max", "1"]) == 2
    err = capsys.readouterr().err
    assert "bundled:ch4_sim1: controller.bogus: unknown tsmc controller parameter 'bogus'" in err, err
    assert main(["sim", "ch4_sim1", "--sim-set", "dt=-1"]) == 2
    err = capsys.readouterr().err
    assert "bundled:ch4_sim1: sim.dt: SimConfig.dt must be a positive" in err, err


def test_sim_overrides_are_merged_before_parsing_as_the_simulator_merged_them():
    sc = load_scenario("ch4_sim1")
    over = {"t_max": 3.0, "seed": 4, "collision": "count"}
    c = compose(sc, controller="smc", sim_overrides=over, controller_overrides={"eta": 0.2})
    assert c.sim == SimConfig.from_overrides({**sc.section("sim"), **over})
    assert c.controller == make_controller("smc", {**sc.section("controller"), "eta": 0.2})
    assert compose(sc, sim_overrides={}).sim == compose(sc).sim  # empty overrides: the section's values


def test_simulation_from_scenario_takes_the_composed_configs():
    """The typed configs give the same Simulation inputs as the keyword path (the golden test pins the run)."""
    from controllers.apf import apf_from_scenario
    from controllers.simulate import simulation_from_scenario

    sc = load_scenario("ch4_sim1")
    c = compose(sc, controller="smc", sim_overrides={"t_max": 2.0, "seed": 5}, controller_overrides={"eta": 0.2})
    a = simulation_from_scenario(sc, c.controller, sim_config=c.sim)
    b = simulation_from_scenario(sc, "smc", seed=5, sim_overrides={"t_max": 2.0}, controller_overrides={"eta": 0.2})
    assert a.config == b.config and a.controller == b.controller
    ra, rb = a.run(), b.run()
    assert ra.status == rb.status and ra.steps == rb.steps
    np.testing.assert_array_equal(ra.positions, rb.positions)  # same operations: bit-identical
    with pytest.raises(ControllerValueError, match="compose"):
        simulation_from_scenario(sc, c.controller, controller_overrides={"eta": 0.1})
    with pytest.raises(ControllerValueError, match="compose"):
        simulation_from_scenario(sc, c.controller, sim_config=c.sim, seed=1)
    with pytest.raises(ControllerValueError, match="SimConfig"):
        simulation_from_scenario(sc, c.controller, sim_config={"t_max": 1.0})
    # the APF: params= is the section composed; overrides still apply on top
    sc2 = _sc(apf={"field_radius": 0.6})
    p = compose(sc2).apf
    x = apf_from_scenario(sc2, "classic", params=p, overrides={"omega_r": 0.3})
    y = apf_from_scenario(sc2, "classic", overrides={"omega_r": 0.3})
    assert x.params == y.params and x.params.field_radius == 0.6 and x.params.omega_r == 0.3


def test_plans_leaders_is_the_expression_the_users_had():
    from maps.scenario import list_scenarios

    from server.compose import plans_leaders

    seen = set()
    for name in list_scenarios():
        sc = load_scenario(name)
        old = bool(("planner" in sc.parameters or sc.discovers) and sc.goals and not sc.formation_set)
        assert plans_leaders(sc) is old is compose(sc).plans_leaders, name
        seen.add(old)
    assert seen == {True, False}  # the bundled set has both kinds


def test_a_scenario_with_obstacles_its_map_lacks_plans_its_leaders(tmp_path):
    """A formation with team goals and obstacles the map lacks (world.unmapped) but no planner section: its leaders
    are planned (and replanned as the LiDAR sees the obstacles) — tvf sim's auto formation and the trackers'
    agree; without the unmapped obstacle the same file keeps the supervised formation."""
    import yaml

    from server.compose import plans_leaders

    doc = {"schema": "tvf.scenario/1", "name": "unmapped_no_planner",
           "world": {"bounds": [0, 0, 10, 6], "resolution": 0.05,
                     "unmapped": [{"type": "rectangle", "center": [5.5, 3.5], "size": [0.5, 0.5]}]},
           "team": [{"id": f"r{i}", "type": "burger", "start": [1.0 - (i // 2), 3.5 - (i % 2), 0.0]}
                    for i in range(4)],
           "goals": [[8.5, 3.0]],
           "formation": {"name": "square", "offsets": {"r0": [0.5, 0.5], "r1": [0.5, -0.5], "r2": [-0.5, 0.5],
                                                     "r3": [-0.5, -0.5]}},
           "topology": "auto"}
    path = tmp_path / "u.yaml"
    path.write_text(yaml.safe_dump(doc))
    sc = load_scenario(str(path))
    assert sc.discovers and "planner" not in sc.parameters
    assert plans_leaders(sc) and compose(sc).plans_leaders
    del doc["world"]["unmapped"]
    path.write_text(yaml.safe_dump(doc))
    assert not plans_leaders(load_scenario(str(path)))


def test_roles_part_and_the_role_manager_read_one_distance_scale():
    from planner.roles import RoleInputError, RoleParams

    from server.role_manager import RoleManager

    assert compose(_sc(), parts=("roles",)).roles == RoleParams() and RoleParams.distance_scale == 2.0
    assert compose(_sc(roles={"distance_scale": 3}), parts=("roles",)).roles.distance_scale == 3.0
    with pytest.raises(RoleInputError, match=r"^x\.yaml: parameters\.roles\.scale: unknown roles parameter 'scale'"):
        compose(_sc(roles={"scale": 1.0}), parts=("roles",))
    with pytest.raises(RoleInputError, match=r"parameters\.roles\.distance_scale: RoleParams\.distance_scale must be "
                                             r"a positive"):
        compose(_sc(roles={"distance_scale": 0.0}), parts=("roles",))

    class Host:  # only what role_params reads
        scenario = _sc(roles={"distance_scale": 4.5})
        configs = None

    rm = RoleManager(Host())
    assert rm.role_params() == RoleParams(distance_scale=4.5) and rm.role_params() is rm.role_params()
    Host.configs = Composed(scenario=Host.scenario, roles=RoleParams(distance_scale=1.5))
    assert RoleManager(Host()).role_params().distance_scale == 1.5  # a host's composed configs win


def test_formation_replica_goal_tolerance_from_the_composed_sim():
    from server.tracker.team import FormationReplica

    sc = load_scenario("ch5_gap")  # sim.goal_tolerance 0.1
    assert FormationReplica(sc).goal_tolerance == 0.1 == compose(sc).sim.goal_tolerance
    c = compose(sc, sim_overrides={"goal_tolerance": 0.3})
    assert FormationReplica(sc, configs=c).goal_tolerance == 0.3  # the configs given are used, not the section
    assert FormationReplica(sc, configs=compose(sc, sim_overrides={"goal_tolerance": 0.01})).goal_tolerance == 0.05


def test_tvf_sim_uses_the_scenario_lidar_section_as_the_trackers_do(tmp_path, monkeypatch, capsys):
    """One LiDAR per scenario: tvf sim hands the composed ``parameters.lidar`` (here a 2 m range, 10 Hz) to the
    simulator and the APF, as the trackers use it; before, the simulator ignored the section.  A scanner the
    LiDAR APF cannot use (180 beams; it works per degree) is refused by name, exit 2, before the run."""
    import controllers.apf as apf_mod
    import controllers.simulate as sim_mod
    from server.cli import main

    seen = {}
    real_sim, real_apf = sim_mod.simulation_from_scenario, apf_mod.apf_from_scenario

    def spy_sim(*a, **k):
        seen["sim"] = k.get("lidar")
        return real_sim(*a, **k)

    def spy_apf(*a, **k):
        seen["apf"] = k.get("lidar")
        return real_apf(*a, **k)

    monkeypatch.setattr(sim_mod, "simulation_from_scenario", spy_sim)
    monkeypatch.setattr(apf_mod, "apf_from_scenario", spy_apf)
    path = _scenario_file(tmp_path, lidar={"range_max": 2.0, "period": 0.1})
    assert main(["sim", str(path), "--t-max", "1"]) == 1  # ran (1 s is not enough to arrive: exit 1, timeout)
    want = LidarSpec(range_max=2.0, period=0.1)
    assert seen["sim"] == want and seen["apf"] == want
    bad = _scenario_file(tmp_path, lidar={"n_beams": 180, "angle_increment": 2 * np.pi / 180})
    assert main(["sim", str(bad), "--t-max", "1"]) == 2
    assert "360-beam scan" in capsys.readouterr().err
