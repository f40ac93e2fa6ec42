"""controllers.simulate as a package: the old import paths, the step's named constants, the result vocabulary."""
from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

from controllers.errors import ControllerValueError
from controllers.graph import CommGraph
from controllers.models import AgentConfig
from maps.outcome import Result, SimStatus


def test_every_name_used_in_the_repo_imports_from_the_old_path():
    from controllers import simulate

    for name in ("SimConfig", "Team", "Simulation", "SimResult", "FormationUpdate", "simulate",
                 "simulation_from_scenario", "STATUSES", "_Clearance"):
        assert hasattr(simulate, name), name
    assert set(simulate.__all__) <= set(dir(simulate))
    assert simulate.STATUSES == ("goal", "timeout", "collision", "stuck", "impassable")


def _run(t_max: float):
    from controllers.reference import PointReference
    from controllers.simulate import SimConfig, Team, simulate

    a = AgentConfig(id="r", type="burger", start=(0.0, 0.0, 0.0), v_max=0.22, omega_max=1.8)
    team = Team(agents=(a,), graph=CommGraph.independent(("r",)))
    return simulate(team, "tsmc", PointReference(point=(0.5, 0.0)), config=SimConfig(t_max=t_max))


def test_result_status_is_a_sim_status_and_succeeded_is_ok():
    done, cut = _run(30.0), _run(0.5)
    assert done.status is SimStatus.GOAL and done.status == "goal" and done.succeeded is True and done.ok is True
    assert cut.status is SimStatus.TIMEOUT and cut.succeeded is False and cut.ok is False
    assert isinstance(done, Result)
    d = done.to_dict()
    assert type(d["status"]) is str and d["status"] == "goal"  # the JSON document keeps its plain string
    assert json.loads(done.to_json())["status"] == "goal"
    assert done.summary().startswith("goal at t = ")


def test_result_refuses_an_unknown_status_and_takes_impassable():
    res = _run(0.5)
    imp = dataclasses.replace(res, status="impassable")
    assert imp.status is SimStatus.IMPASSABLE and not imp.succeeded
    with pytest.raises(ControllerValueError, match="SimResult.status must be one of"):
        dataclasses.replace(res, status="lost")


def test_step_constants_are_named_and_frozen():
    from controllers.reference import PointReference
    from controllers.simulate import SimConfig, Simulation, StepConstants, Team

    q = AgentConfig(id="q", type="crazyflie", start=(0.0, 0.0, 0.0), z=1.0)
    g = AgentConfig(id="g", type="burger", start=(1.0, 0.0, 0.0), v_max=0.22, omega_max=1.8)
    sim = Simulation(Team(agents=(g, q), graph=CommGraph.complete(("g", "q"))), "tsmc", PointReference(point=(0, 0)),
                     config=SimConfig(t_max=1.0))
    c = sim._fast
    assert isinstance(c, StepConstants)
    assert (c.m, c.kg, c.n) == (1, 1, 2) and c.MA.shape == (4, 2) and c.D is sim._D
    with pytest.raises(dataclasses.FrozenInstanceError):
        c.m = 3
    assert c.series_ok and np.array_equal(c.vmax, [0.22]) and np.array_equal(c.nwmax, [-1.8])
