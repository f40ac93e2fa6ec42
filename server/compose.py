"""One composition step: a scenario's ``parameters`` turned once, at load, into typed configs.

:func:`compose` builds a frozen :class:`Composed` from a
:class:`maps.scenario.Scenario`: the simulator's :class:`SimConfig`, the
formation controller (:class:`ControllerConfig`), the APF (:class:`ApfParams`),
the LiDAR (:class:`maps.raycast.LidarSpec`), the formation logic
(:class:`FormationParams`), the planner (:class:`planner.PlannerParams`, the
scenario's ``parameters.planner`` merged with the request's / command line's
options by :func:`planner_options`) and the refinement of every ground robot
(:class:`planner.refine.RefineParams`).  Every section goes through
:func:`maps.params.params_from_mapping` (the packages' ``from_mapping`` /
``from_dict`` / ``from_section`` / ``make_controller`` wrappers), so every
error names the scenario file and the field path
(``bundled:ch4_sim1: parameters.sim.tmax: unknown sim parameter 'tmax'; known: ...``)
and keeps its package's type (``ControllerValueError``, ``ApfValueError``,
``InvalidParameterError``, ``MapValueError``).

The planner and the refinement import GTSAM / CasADi (≈1.5 s): they are
composed only when asked (``parts``) and imported lazily; the controller,
APF, LiDAR, simulator and formation configs are cheap.

**One default per parameter** — the duplicates there were, and how each is resolved (values unchanged):

* ``sim.dt``: 0.01 s in :class:`SimConfig`, 0.02 s for the trackers.  Two
  parameters that read the same key: the simulator's integration and control
  step (``SimConfig.dt``, default 0.01 s, 100 Hz) and the trackers' control
  period (:attr:`Composed.control_period_s`, default
  :data:`TRACKER_CONTROL_PERIOD_S` = 0.02 s, 50 Hz — what real robots are
  commanded at, and the period refined trajectories are put on).  A scenario
  that sets ``sim.dt`` sets both, as before.
* ``sim.goal_tolerance``: 0.05 m in the simulator, 0.15 m in ``tvf demo``.
  Two parameters: the simulator's "at goal" test on its exact states
  (``SimConfig.goal_tolerance``, 0.05 m) and the demo's judging of trackers
  over the network (odometry, lag: :attr:`Composed.demo_goal_tolerance_m`,
  default :data:`DEMO_GOAL_TOLERANCE_M` = 0.15 m).  A scenario that sets
  ``sim.goal_tolerance`` sets both; ``tvf demo --goal-tolerance`` only the
  demo's.
* ``sim.t_max``: ``SimConfig.t_max`` (100 s) wins; the reference horizon of
  :func:`server.planning.build_problem` reads :func:`sim_t_max` (the same
  100 s) instead of its own literal (the service's leg bound keeps its
  GTSAM-free, hostile-input-proof reading of the same 100 s).
* planner ``n_support`` (and ``max_support``, ``check_inter``,
  ``initialisation``, ``use_separation``): :class:`planner.PlannerParams`
  wins.  The service's cost model must not import GTSAM, so
  ``server.planner_service.PLANNER_DEFAULTS`` stays a mirror of those
  defaults (``DEFAULT_N_SUPPORT`` is its ``n_support``), compared with
  ``PlannerParams`` by tests/server/test_service_limits.py and by
  tests/server/test_compose.py.
* planner options merged twice (service: cost model, planning job, and again
  in ``build_problem``): :func:`planner_options` is the one merge
  (``parameters.planner`` then the options); merging its result again is the
  identity, so callers that still pass it on as overrides get the same values.

Who takes these values: ``tvf sim`` (one :func:`compose` with the command line's overrides; the simulator
through ``simulation_from_scenario(controller=, sim_config=)``, the APF through ``apf_from_scenario(params=)``),
the trackers (:class:`server.tracker.core.Tracker` ``configs=``, one composition shared by the trackers of
``server.tracker.host``; the formation replica's goal tolerance from :attr:`Composed.sim`, the role manager's
``distance_scale`` from :attr:`Composed.roles`), ``tvf demo``'s goal tolerance (:func:`demo_goal_tolerance_m`)
and the planner (:func:`planner_options`, :func:`sim_t_max`, :func:`refine_params` in
:mod:`server.planning`).
"""
from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from types import MappingProxyType
from typing import Any

from maps.errors import MapValueError
from maps.params import known_names, params_from_mapping
from maps.raycast import LidarSpec

__all__ = ["Composed", "compose", "planner_options", "planner_where", "sim_t_max", "control_period_s", "demo_goal_tolerance_m",
           "refine_params", "plans_leaders", "PARTS", "TRACKER_CONTROL_PERIOD_S", "DEMO_GOAL_TOLERANCE_M"]

TRACKER_CONTROL_PERIOD_S = 0.02
"""[s] the trackers' control period when the scenario sets no ``sim.dt`` (50 Hz; the simulator's own step
defaults to ``SimConfig.dt`` = 0.01 s)."""
DEMO_GOAL_TOLERANCE_M = 0.15
"""[m] ``tvf demo``'s final-goal tolerance when neither ``--goal-tolerance`` nor ``sim.goal_tolerance`` is given
(trackers over the network; the simulator's own ``SimConfig.goal_tolerance`` defaults to 0.05 m)."""
PARTS = ("sim", "controller", "apf", "lidar", "formation", "planner", "refine", "roles")
"""What :func:`compose` can build; ``planner``, ``refine`` and ``roles`` import GTSAM / CasADi (the planner package)."""
_CHEAP = ("sim", "controller", "apf", "lidar", "formation")


def _where(sc, section: str, overrides: Mapping | None = None) -> str:
    """``<file>: parameters.<section>``, or ``<file>: <section>`` when overrides (the command line's) are merged
    in (the key may come from either; as :func:`planner_where`)."""
    return f"{getattr(sc, 'source', '<scenario>')}: {section if overrides else 'parameters.' + section}"


def _merged(sc, section: str, overrides: Mapping | None) -> dict:
    """The scenario's section, then ``overrides`` (one merge, as :func:`planner_options`)."""
    merged = dict(sc.section(section))
    merged.update(overrides or {})
    return merged


def _file_keys_known(sc, section: str, overrides: Mapping | None, known, parse) -> None:
    """With command-line ``overrides`` merged in, an unknown key of the file's section is still named where it
    is (``<file>: parameters.<section>.<key>``): ``parse({key: value}, where)`` raises the package's own error."""
    if not overrides:
        return
    for k, v in sc.section(section).items():
        if k not in known and k not in overrides:
            parse({k: v}, _where(sc, section))


def plans_leaders(scenario) -> bool:
    """The scenario asks for planned leaders (``tvf sim --formation auto``, the trackers' ``auto`` formation, the
    e2e suite): it has a ``planner`` section or obstacles its map lacks (``Scenario.discovers``: they are the
    replanner's, docs/replanning.md), team goals and no formation set."""
    return bool(("planner" in scenario.parameters or scenario.discovers) and scenario.goals
                and not scenario.formation_set)


def planner_where(scenario, options: Mapping | None = None) -> str:
    """Where planner parameters are named in errors: ``<file>: parameters.planner``, or ``<file>: planner`` when
    options are merged in (the key may come from either)."""
    return f"{getattr(scenario, 'source', '<scenario>')}: {'planner' if options else 'parameters.planner'}"


def planner_options(scenario, options: Mapping | None = None) -> Mapping:
    """The one merge of planner parameters: the scenario's ``parameters.planner``, then ``options`` (a request's
    ``options.planner``, ``tvf plan --set``).  Read-only; passing it on as overrides again changes nothing."""
    merged = dict(scenario.section("planner"))
    merged.update(options or {})
    return MappingProxyType(merged)


def sim_t_max(scenario) -> float:
    """[s] the scenario's ``sim.t_max`` (default ``SimConfig.t_max``, 100 s): the simulator's timeout and the
    planner's reference horizon."""
    from controllers.simulate import SimConfig

    v = scenario.section("sim").get("t_max", SimConfig.t_max)
    return float(v)


def control_period_s(scenario) -> float:
    """[s] the trackers' control period: the scenario's ``sim.dt``, else :data:`TRACKER_CONTROL_PERIOD_S`."""
    return float(scenario.section("sim").get("dt", TRACKER_CONTROL_PERIOD_S))


def demo_goal_tolerance_m(scenario, given: float | None = None) -> float:
    """[m] ``tvf demo``'s final-goal tolerance: ``given`` (``--goal-tolerance``), else the scenario's
    ``sim.goal_tolerance``, else :data:`DEMO_GOAL_TOLERANCE_M`."""
    if given is not None:
        return float(given)
    return float(scenario.section("sim").get("goal_tolerance", DEMO_GOAL_TOLERANCE_M))


def refine_params(scenario, agent, *, period: float | None = None) -> Any:
    """:class:`planner.refine.RefineParams` of one ground agent (an :class:`maps.scenario.AgentSpec`): its type's
    preset with the scenario's limits and body radius, no reversing unless the TSMC allows it
    (``controller.ground_allow_reverse`` / ``allow_reverse``), nodes on the trackers' control period."""
    from planner.refine import RefineParams

    ctrl = scenario.section("controller")
    reverse = bool(ctrl.get("ground_allow_reverse", ctrl.get("allow_reverse", False)))
    period = control_period_s(scenario) if period is None else period
    preset = agent.type if agent.type in ("burger", "waffle") else "mixed"
    return RefineParams.for_robot(preset, where=f"{getattr(scenario, 'source', '<scenario>')}: team[{agent.id}]",
                                  robot_radius=agent.radius, v_max=agent.v_max, omega_max=agent.omega_max,
                                  allow_reverse=reverse, control_period_s=period,
                                  max_step_s=max(RefineParams.max_step_s, period))


@dataclass(frozen=True, kw_only=True)
class Composed:
    """A scenario's typed configs (a part not composed is None; see :data:`PARTS`)."""

    scenario: Any
    """The :class:`maps.scenario.Scenario` they come from."""
    sim: Any = None
    """:class:`controllers.simulate.SimConfig` from ``parameters.sim``."""
    controller: Any = None
    """:class:`controllers.sliding_mode.ControllerConfig` of :attr:`controller_kind` from ``parameters.controller``."""
    controller_kind: str = "tsmc"
    """``smc`` or ``tsmc``."""
    apf: Any = None
    """:class:`controllers.apf.ApfParams` from ``parameters.apf``."""
    lidar: LidarSpec | None = None
    """:class:`maps.raycast.LidarSpec` from ``parameters.lidar`` (the LDS-01 defaults when absent)."""
    formation: Any = None
    """:class:`controllers.formation.FormationParams` from ``parameters.formation``."""
    planner_options: Mapping = field(default_factory=lambda: MappingProxyType({}))
    """``parameters.planner`` merged with the options (:func:`planner_options`)."""
    planner: Any = None
    """:class:`planner.PlannerParams` from :attr:`planner_options`."""
    refine: Mapping = field(default_factory=lambda: MappingProxyType({}))
    """Ground agent id -> :class:`planner.refine.RefineParams` (:func:`refine_params`)."""
    roles: Any = None
    """:class:`planner.roles.RoleParams` from ``parameters.roles`` (the trackers' role reassignment)."""
    control_period_s: float = TRACKER_CONTROL_PERIOD_S
    """[s] the trackers' control period (:func:`control_period_s`)."""
    demo_goal_tolerance_m: float = DEMO_GOAL_TOLERANCE_M
    """[m] ``tvf demo``'s final-goal tolerance (:func:`demo_goal_tolerance_m`)."""

    def __post_init__(self):
        for name in ("control_period_s", "demo_goal_tolerance_m"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v <= 0:
                raise MapValueError(f"Composed.{name} must be a positive finite number, got {v!r}")
            object.__setattr__(self, name, float(v))
        object.__setattr__(self, "planner_options", MappingProxyType(dict(self.planner_options)))
        object.__setattr__(self, "refine", MappingProxyType(dict(self.refine)))

    @property
    def t_max(self) -> float:
        """[s] the simulator's timeout (``sim.t_max``)."""
        return self.sim.t_max if self.sim is not None else sim_t_max(self.scenario)

    @property
    def plans_leaders(self) -> bool:
        """:func:`plans_leaders` of the scenario."""
        return plans_leaders(self.scenario)


def compose(scenario, *, controller: str = "tsmc", options: Mapping | None = None, parts=_CHEAP,
            demo_goal_tolerance: float | None = None, sim_overrides: Mapping | None = None,
            controller_overrides: Mapping | None = None) -> Composed:
    """The :class:`Composed` configs of ``scenario`` (see the module docstring).

    ``controller``: the law (``smc`` / ``tsmc``); ``options``: planner options applied after
    ``parameters.planner``; ``parts``: which of :data:`PARTS` to build (default the cheap ones; add
    ``"planner"`` / ``"refine"`` / ``"roles"`` for the planner's); ``demo_goal_tolerance``: ``tvf demo
    --goal-tolerance``; ``sim_overrides`` / ``controller_overrides``: the command line's values applied after
    ``parameters.sim`` / ``parameters.controller`` (``tvf sim --sim-set / --t-max / --dt / --seed``, ``--set``),
    merged before parsing as :func:`controllers.simulate.simulation_from_scenario` merges them (errors then
    name ``<file>: sim.<key>`` / ``<file>: controller.<key>``, but an unknown key of the file's own section
    ``<file>: parameters.sim.<key>``).
    """
    parts = tuple(parts)
    bad = [p for p in parts if p not in PARTS]
    if bad:
        raise ValueError(f"unknown composition part(s) {bad}; known: {', '.join(PARTS)}")
    sc = scenario
    kw: dict = {"scenario": sc, "controller_kind": controller, "planner_options": planner_options(sc, options),
                "control_period_s": control_period_s(sc), "demo_goal_tolerance_m": demo_goal_tolerance_m(
                    sc, demo_goal_tolerance)}
    if "sim" in parts:
        from controllers.simulate import SimConfig

        _file_keys_known(sc, "sim", sim_overrides, known_names(SimConfig),
                         lambda m, where: SimConfig.from_overrides(m, where=where))
        kw["sim"] = SimConfig.from_overrides(_merged(sc, "sim", sim_overrides),
                                             where=_where(sc, "sim", sim_overrides))
    if "controller" in parts:
        from controllers.sliding_mode import make_controller

        if controller_overrides:
            d = make_controller(controller)
            qn, gn = known_names(type(d.quad)), known_names(type(d.ground))
            known = {*qn, *gn, *(f"quad_{x}" for x in qn), *(f"ground_{x}" for x in gn)}
            _file_keys_known(sc, "controller", controller_overrides, known,
                             lambda m, where: make_controller(controller, m, where=where))
        kw["controller"] = make_controller(controller, _merged(sc, "controller", controller_overrides),
                                           where=_where(sc, "controller", controller_overrides))
    if "apf" in parts:
        from controllers.apf import ApfParams

        kw["apf"] = ApfParams.from_mapping(sc.section("apf"), where=_where(sc, "apf"))
    if "lidar" in parts:
        kw["lidar"] = params_from_mapping(LidarSpec, sc.section("lidar"), where=_where(sc, "lidar"),
                                          error=MapValueError, noun="LiDAR parameter")
    if "formation" in parts:
        from controllers.formation import FormationParams

        kw["formation"] = FormationParams.from_section(sc.section("formation"), where=_where(sc, "formation"))
    if "planner" in parts:
        from planner import PlannerParams

        kw["planner"] = PlannerParams.from_dict(kw["planner_options"], where=planner_where(sc, options))
    if "refine" in parts:
        period = kw["control_period_s"]
        kw["refine"] = {a.id: refine_params(sc, a, period=period) for a in sc.agents if a.is_ground}
    if "roles" in parts:
        from planner.roles import RoleParams

        kw["roles"] = RoleParams.from_mapping(sc.section("roles"), where=_where(sc, "roles"))
    return Composed(**kw)
