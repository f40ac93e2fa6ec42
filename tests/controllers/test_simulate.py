"""controllers.simulate: determinism, stop conditions, avoidance hook protocol, recording, scenarios."""
import json
import math

import numpy as np
import pytest

from controllers.errors import ControllerValueError, InvalidCommandError
from controllers.graph import CommGraph
from controllers.models import AgentConfig, Disturbance
from controllers.reference import LineReference, PointReference
from controllers.simulate import SimConfig, Simulation, Team, simulate, simulation_from_scenario
from controllers.sliding_mode import make_controller, quad_smc
from maps import Circle, World
from maps.scenario import load_scenario
from tests.tolerances import EXACT, GOAL_STOP_M


def one(kind="burger", start=(0, 0, 0), gid="a", z=None):
    a = AgentConfig(id=gid, type=kind, start=start, z=(1.0 if kind == "crazyflie" else 0.0) if z is None else z)
    return Team(agents=(a,), graph=CommGraph.independent((gid,)))


def test_same_seed_same_run_different_seed_differs():
    team = one("crazyflie")
    dist = Disturbance(constant=(0.01, 0.0), gust_rate=0.5, gust_amplitude=0.2)
    cfg = lambda s: SimConfig(t_max=10.0, stop_on_goal=False, seed=s)  # noqa: E731
    r1 = simulate(team, "tsmc", PointReference(point=(1, 1)), config=cfg(3), disturbance=dist)
    r2 = simulate(team, "tsmc", PointReference(point=(1, 1)), config=cfg(3), disturbance=dist)
    r3 = simulate(team, "tsmc", PointReference(point=(1, 1)), config=cfg(4), disturbance=dist)
    assert np.array_equal(r1.positions, r2.positions) and np.array_equal(r1.commands, r2.commands)
    assert not np.array_equal(r1.positions, r3.positions)


def test_stops_on_goal_within_tolerance():
    r = simulate(one(), "tsmc", PointReference(point=(1.0, 0.5)),
                 config=SimConfig(t_max=60.0, goal_tolerance=GOAL_STOP_M, goal_hold=1.0))
    assert r.status == "goal" and r.ok
    assert np.hypot(*(r.positions[-1, 0] - [1.0, 0.5])) < GOAL_STOP_M
    assert r.t_end < 60.0


def test_obstacle_collision_stops_the_run():
    world = World(bounds=(-1, -1, 5, 5), primitives=(Circle(center=(2.0, 0.0), radius=0.5),))
    r = simulate(one(), "tsmc", PointReference(point=(4.0, 0.0)), world=world, config=SimConfig(t_max=60.0))
    assert r.status == "collision" and not r.ok and r.metrics.collisions == 1
    assert r.events[0][1] == "obstacle" and r.events[0][2] == ("a",)
    # the body touches the obstacle at x ≈ 2 - 0.5 - 0.105
    assert abs(r.positions[-1, 0, 0] - (2.0 - 0.5 - 0.105)) < 0.01
    assert r.metrics.min_clearance_m <= 0.0


def test_agent_agent_collisions_counted_and_min_separation():
    agents = (AgentConfig(id="a", type="burger", start=(-1, 0, 0)), AgentConfig(id="b", type="burger", start=(1, 0, math.pi)))
    team = Team(agents=agents, graph=CommGraph.independent(("a", "b")))  # both driven to the origin
    r = simulate(team, "tsmc", PointReference(point=(0, 0)), config=SimConfig(t_max=30.0, collision="count"))
    assert r.metrics.collisions == 1 and r.events[0][1] == "agent" and set(r.events[0][2]) == {"a", "b"}
    assert r.metrics.min_separation_m < 0
    q = (AgentConfig(id="q", type="crazyflie", start=(1, 0, 0), z=1.0), agents[0])  # a quadrotor flies over a 2WMR
    r = simulate(Team(agents=q, graph=CommGraph.independent(("q", "a"))), "tsmc", PointReference(point=(0, 0)),
                 config=SimConfig(t_max=30.0, collision="stop", stop_on_goal=False))
    assert r.metrics.collisions == 0 and r.status == "timeout"


class Freeze:
    """Avoidance hook that cancels the forward speed: the robot can only turn."""
    scan_period = 0.0
    needs_scan = False

    def reset(self, n):
        self.n = n

    def __call__(self, t, poses, v, goals, ranges):
        return np.full(len(poses), -10.0), np.zeros(len(poses))


def test_stuck_detection():
    sim = Simulation(one(), "tsmc", PointReference(point=(3.0, 0.0)), avoidance=Freeze(),
                     config=SimConfig(t_max=100.0, stuck_window=5.0, stuck_threshold=0.05))
    r = sim.run()
    assert r.status == "stuck" and "did not get" in r.message
    assert 5.0 < r.t_end < 6.0  # detected right after the window


class Recorder:
    scan_period = 0.2
    needs_scan = True

    def __init__(self):
        self.calls = []

    def reset(self, n):
        self.n = n

    def __call__(self, t, poses, v, goals, ranges):
        self.calls.append((t, poses.copy(), v.copy(), goals.copy(), ranges))
        return np.zeros(len(poses)), np.zeros(len(poses))


def test_avoidance_hook_protocol_and_scan_period():
    world = World(bounds=(-5, -5, 5, 5), primitives=(Circle(center=(3.0, 0.0), radius=0.3),))
    agents = (AgentConfig(id="q", type="crazyflie", start=(0, 0, 0), z=1.0),
              AgentConfig(id="g1", type="burger", start=(0, 0, 0)), AgentConfig(id="g2", type="burger", start=(0, 1, 0)))
    team = Team(agents=agents, graph=CommGraph.independent(("q", "g1", "g2")), offsets=[[0, 0], [0, -1], [0, 1]])
    hook = Recorder()
    sim = Simulation(team, "tsmc", PointReference(point=(1.0, 0.0)), world=world, avoidance=hook,
                     config=SimConfig(t_max=2.0, dt=0.01, stop_on_goal=False))
    sim.run()
    assert hook.n == 2 and len(hook.calls) == 200  # every control step, 2WMRs only
    t, poses, v, goals, ranges = hook.calls[0]
    assert poses.shape == (2, 3) and v.shape == (2,) and goals.shape == (2, 2) and ranges.shape == (2, 360)
    assert np.allclose(goals, [[1.0, -1.0], [1.0, 1.0]], atol=EXACT)  # pinned: the desired point is the target
    scans = {id(c[4]) for c in hook.calls}
    assert len(scans) == 10  # 5 Hz over 2 s
    assert np.isfinite(ranges[0]).any() and np.isinf(ranges[0]).any()  # sees the obstacle ahead, not everything


def test_nan_command_is_rejected_loudly():
    class Bad(Freeze):
        def __call__(self, t, poses, v, goals, ranges):
            return np.full(len(poses), np.nan), np.zeros(len(poses))

    with pytest.raises(InvalidCommandError, match="a"):
        simulate(one(), "tsmc", PointReference(point=(1, 0)), avoidance=Bad(), config=SimConfig(t_max=1.0))


def test_recorded_commands_are_the_law_on_recorded_errors():
    team = one("crazyflie", start=(2.0, -1.0, 0.0))
    r = simulate(team, "smc", LineReference.along((0, 0), 0.3, 0.2), config=SimConfig(t_max=5.0, stop_on_goal=False))
    ctrl = make_controller("smc")
    # e_v, e_θ from the recordings: the quad is pinned, so e = own state - VL state
    ref = LineReference.along((0, 0), 0.3, 0.2)
    vl_v = np.array([ref.sample(t)[1] for t in r.times])
    ev = r.velocities[:, 0] - vl_v
    eth = r.tilt[:, 0]
    u, s = quad_smc(r.local_errors[:, 0], ev, eth, r.tilt[:, 0], np.ones(len(r.times)), np.zeros_like(ev), ctrl.quad, Simulation(team).model)
    assert np.allclose(r.commands[:-1, 0], u[:-1], atol=1e-9)
    assert np.allclose(r.sliding[:, 0], s, atol=1e-9)


def test_team_order_is_preserved_and_heterogeneous_neighbour():
    # a quadrotor listening to a 2WMR (its θ-equivalent dropped), listed ground-first
    agents = (AgentConfig(id="g", type="burger", start=(0, 0, 0)), AgentConfig(id="q", type="crazyflie", start=(1, 1, 0), z=1.0))
    graph = CommGraph.from_neighbours(("g", "q"), {"q": ["g"]}, ["g"])
    r = simulate(Team(agents=agents, graph=graph, offsets=[[0, 0], [0.0, 0.5]]), "tsmc",
                 PointReference(point=(1.0, 0.5)), config=SimConfig(t_max=40.0, stop_on_goal=False))
    assert r.ids == ("g", "q") and r.types == ("burger", "crazyflie")
    assert np.allclose(r.positions[0, 1], [1, 1]) and np.allclose(r.positions[0, 0], [0, 0])
    assert r.metrics.converged and np.hypot(*(r.positions[-1, 1] - [1.0, 1.0])) < 0.1
    assert np.all(r.tilt[:, 0] == 0) and r.z[0, 1] == 1.0


def test_json_is_valid_and_complete(tmp_path):
    r = simulate(one(), "smc", PointReference(point=(0.5, 0.5)), config=SimConfig(t_max=5.0))
    d = json.loads(r.to_json(tmp_path / "r.json", arrays=True, max_samples=50))
    assert d["schema"] == "tvf.simresult/1" and d["status"] == r.status
    assert set(d["metrics"]) >= {"converged", "convergence_time_s", "rms_error_m", "peak_tilt_deg", "saturated_commands",
                                 "collisions", "min_clearance_m", "path_length_m"}
    assert len(d["times"]) <= 50 and len(d["positions"][0]) == 1
    assert json.loads((tmp_path / "r.json").read_text())["ids"] == ["a"]


def test_per_agent_goal_sequence():
    a = AgentConfig(id="r", type="burger", start=(0, 0, 0))
    team = Team(agents=(a,), graph=CommGraph.independent(("r",)), goals=(((1.0, 0.0), (1.0, 1.0)),))
    r = simulate(team, "tsmc", None, config=SimConfig(t_max=60.0, goal_tolerance=0.05))
    assert r.status == "goal"
    d1 = np.hypot(*(r.positions[:, 0] - [1.0, 0.0]).T)
    assert d1.min() < 0.05  # visited the first waypoint
    assert np.hypot(*(r.positions[-1, 0] - [1.0, 1.0])) < 0.05


def test_simulation_from_scenarios():
    sc = load_scenario("ch3_six_agents")
    sim = simulation_from_scenario(sc, "smc", sim_overrides={"t_max": 1.0})
    g = sim.team.graph
    assert g.neighbours("g1") == ("q1", "g3") and g.pinning.tolist() == [1, 0, 0, 0, 0, 0]
    assert np.allclose(sim.team.offsets[1], [-1.5, -2.6]) and sim.config.dt == 0.01
    assert sim.run().steps == 100
    sc4 = load_scenario("ch4_sim1")
    sim4 = simulation_from_scenario(sc4, "tsmc", sim_overrides={"t_max": 1.0})
    assert sim4.has_goals.all() and sim4.config.goal_tolerance == 0.07
    with pytest.raises(ControllerValueError, match="unknown sim parameter"):
        simulation_from_scenario(sc, "smc", sim_overrides={"tmax": 3})
    with pytest.raises(ControllerValueError, match="unknown smc controller parameter"):
        simulation_from_scenario(sc, "smc", controller_overrides={"lam": 3})


def test_sensor_noise_perturbs_the_loop_but_not_the_recorded_truth():
    from controllers.models import SensorNoise

    team = one("crazyflie", start=(1.0, 1.0, 0.0))
    cfg = SimConfig(t_max=30.0, stop_on_goal=False, seed=5)
    clean = simulate(team, "tsmc", PointReference(point=(0, 0)), config=cfg)
    noisy = simulate(team, "tsmc", PointReference(point=(0, 0)), config=cfg, noise=SensorNoise(position_std=0.01))
    assert not np.array_equal(clean.commands, noisy.commands)
    # recorded positions are the plant's (smooth: steps bounded by |v| dt), not the noisy measurements
    step = np.hypot(*np.diff(noisy.positions[:, 0], axis=0).T)
    assert step.max() <= np.hypot(*noisy.velocities[:, 0].T).max() * cfg.dt * 1.01 + 1e-12
    assert noisy.metrics.final_error_m < 0.1 and clean.metrics.final_error_m < 1e-3


def test_altitude_loop_climbs_to_the_commanded_height():
    a = AgentConfig(id="q", type="crazyflie", start=(0, 0, 0), z=0.0, z_command=1.5)
    r = simulate(Team(agents=(a,), graph=CommGraph.independent(("q",))), "smc", PointReference(point=(0, 0)),
                 config=SimConfig(t_max=20.0, stop_on_goal=False))
    assert r.z[0, 0] == 0.0 and abs(r.z[-1, 0] - 1.5) < 0.01 and r.z.max() < 1.5 * 1.2  # no wild overshoot
