"""server.compose: a scenario's parameters composed once into typed configs; one default per parameter."""
from __future__ import annotations

import dataclasses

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
