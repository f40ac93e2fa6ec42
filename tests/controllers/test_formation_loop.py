"""Time-varying formation in closed loop: the simulator's formation hook and controllers.formation_loop.

Closed-loop scenario runs use the fast configuration (dt = 0.05 s instead of 0.02 s, 4 control steps per
LiDAR scan) so that the whole file stays well under a minute.
"""
import math

import numpy as np
import pytest

from controllers.apf import apf_from_scenario
from controllers.errors import ControllerValueError
from controllers.formation_loop import (LoopParams, PlannedLeadersFormation, SupervisedFormation,
                                        formation_hook_from_scenario, formation_metrics, leader_shaped_offsets,
                                        shape_errors, wants_formation_hook)
from controllers.graph import CommGraph
from controllers.models import AgentConfig
from controllers.reference import LineReference, PointReference
from controllers.simulate import FormationUpdate, SimConfig, Simulation, Team, _Clearance, simulation_from_scenario
from maps import Circle, World
from maps.geometry import Wall
from maps.scenario import list_scenarios, load_scenario
from tests.tolerances import EXACT

FAST = {"dt": 0.05, "collision": "count"}


def _run(name, **kw):
    sc = load_scenario(name)
    hook = formation_hook_from_scenario(sc, **kw)
    sim = simulation_from_scenario(sc, "tsmc", avoidance=apf_from_scenario(sc, "novel"), formation=hook,
                                   sim_overrides=FAST)
    return sc, hook, sim.run()


# ----------------------------------------------------------------- the simulator's formation protocol
class Scripted:
    """A formation hook that switches offsets, graph, reference and heights at fixed times."""

    needs_points = False
    scan_period = 0.0

    def __init__(self, ids):
        self.ids = ids
        self.calls = 0
        n = len(ids)
        self.g_chain = CommGraph(ids=ids, adjacency=np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0]], float), pinning=[1, 0, 0])
        self.g_all = CommGraph.independent(ids)
        self.off1 = np.array([[0.0, 0.0], [0.0, 0.0], [-0.5, 0.0]])
        self.off2 = np.array([[0.0, 0.0], [-0.6, 0.0], [-1.2, 0.0]])
        self.n = n

    def reset(self, sim):
        self.sim = sim
        self.calls = 0

    def __call__(self, t, positions, headings, points):
        self.calls += 1
        assert positions.shape == (self.n, 2) and headings.shape == (self.n,) and points is None
        if t == 0.0:
            return FormationUpdate(offsets=self.off1, graph=self.g_chain, reference=((1.0, 0.0), (0.0, 0.0), (0.0, 0.0)),
                                   heights=np.array([0.0, 0.0, 1.5]))
        if abs(t - 5.0) < 1e-9:
            return FormationUpdate(offsets=self.off2, graph=self.g_all)
        if abs(t - 10.0) < 1e-9:
            return FormationUpdate(graph=self.g_chain, done=True)
        return None


def test_formation_hook_swaps_offsets_graph_reference_and_heights():
    ids = ("a", "b", "q")
    agents = (AgentConfig(id="a", type="burger", start=(0, 0, 0)), AgentConfig(id="b", type="burger", start=(-0.5, 0.5, 0)),
              AgentConfig(id="q", type="crazyflie", start=(-1.0, -0.5, 0), z=1.0))
    team = Team(agents=agents, graph=CommGraph.independent(ids))
    hook = Scripted(ids)
    sim = Simulation(team, "tsmc", PointReference(point=(0.0, 0.0)), formation=hook,
                     config=SimConfig(dt=0.02, t_max=60.0, goal_tolerance=0.05))
    res = sim.run()
    assert hook.calls == res.steps  # once per control step
    t = res.times
    # offsets and graphs as switched; each distinct graph computed once (the team's own graph is "everyone
    # pinned" again, and the chain comes back at 10 s)
    assert np.allclose(res.offsets[t < 5.0 - 1e-9], hook.off1, atol=EXACT)
    assert np.allclose(res.offsets[t >= 5.0 - 1e-9], hook.off2, atol=EXACT)
    assert len(sim._graph_list) == 2
    # the reference is the hook's point: targets = (1, 0) + offsets
    assert np.allclose(res.targets[-1], np.array([1.0, 0.0]) + hook.off2, atol=EXACT)
    # done at 10 s: the run stops once every agent holds its target (not before 10 s)
    assert res.status == "goal" and res.t_end >= 10.0 and res.ok
    assert np.all(np.hypot(*(res.positions[-1] - res.targets[-1]).T) < 0.05)
    # the quadrotor climbed to the commanded 1.5 m
    assert res.height_commands[-1, 2] == pytest.approx(1.5) and res.z[-1, 2] == pytest.approx(1.5, abs=0.05)
    # recorded local errors are those of the graph active at each sample: recompute the quadrotor's command
    k = int(np.searchsorted(t, 7.0))  # everyone pinned: e_q = x_q - (1, 0) - δ_q
    e = res.positions[k, 2] - (np.array([1.0, 0.0]) + hook.off2[2])
    assert np.allclose(res.local_errors[k, 2], e, atol=EXACT)
    k2 = int(np.searchsorted(t, 2.0))  # chain: q receives b, e_q = (x_q - δ_q) - (x_b - δ_b)
    e2 = (res.positions[k2, 2] - hook.off1[2]) - (res.positions[k2, 1] - hook.off1[1])
    assert np.allclose(res.local_errors[k2, 2], e2, atol=EXACT)
    d = res.to_dict(arrays=True)
    assert "offsets" in d and "height_commands" in d


class Narrow:
    needs_points = True
    scan_period = 0.2

    def reset(self, sim):
        self.clouds = []

    def __call__(self, t, positions, headings, points):
        if points is not None:
            self.clouds.append(points)
        return FormationUpdate(impassable=t >= 1.0)


def test_impassable_ends_the_run_after_the_hold_and_points_arrive_per_scan():
    world = World(bounds=(-3, -3, 3, 3), primitives=(Circle(center=(1.5, 0.0), radius=0.3),))
    team = Team(agents=(AgentConfig(id="a", type="burger", start=(0, 0, 0)),), graph=CommGraph.independent(("a",)))
    hook = Narrow()
    res = Simulation(team, "tsmc", PointReference(point=(0.0, 0.0)), world=world, formation=hook,
                     config=SimConfig(dt=0.02, t_max=20.0, impassable_hold=1.5)).run()
    assert res.status == "impassable" and not res.ok
    assert res.t_end == pytest.approx(2.5, abs=0.021)
    assert [e[1] for e in res.events] == ["impassable"] and res.events[0][0] == pytest.approx(1.0)
    assert len(hook.clouds) == 13  # 5 Hz over 2.5 s (t = 0, 0.2, ..., 2.4)
    c = hook.clouds[0]
    assert c.ndim == 2 and c.shape[1] == 2 and len(c) > 0
    assert np.allclose(world.distance(c), 0.0, atol=1e-6)  # returns lie on the obstacle's surface


def test_formation_hook_input_errors():
    team = Team(agents=(AgentConfig(id="a", type="burger", start=(0, 0, 0)),), graph=CommGraph.independent(("a",)))

    class Bad:
        needs_points = False
        scan_period = 0.0

        def __init__(self, upd):
            self.upd = upd

        def reset(self, sim):
            pass

        def __call__(self, t, positions, headings, points):
            return self.upd

    for upd, msg in ((FormationUpdate(offsets=np.zeros((2, 2))), "offsets"),
                     (FormationUpdate(offsets=np.full((1, 2), np.nan)), "offsets"),
                     (FormationUpdate(reference=(np.zeros(3), np.zeros(2), np.zeros(2))), "reference"),
                     (FormationUpdate(graph=CommGraph.independent(("z",))), "graph ids")):
        with pytest.raises(ControllerValueError, match=msg):
            Simulation(team, "tsmc", formation=Bad(upd), config=SimConfig(t_max=1.0)).run()
    with pytest.raises(ControllerValueError, match="hook"):
        Simulation(team, "tsmc", formation=object())


# ----------------------------------------------------------------- simulator internals used by formations
def test_fast_clearance_equals_the_world_distance(rng):
    """The vectorised clearance is maps.World's exact signed distance (bundled worlds, random points)."""
    for name in list_scenarios():
        w = load_scenario(name).world
        if not w.primitives:
            continue
        x0, y0, x1, y1 = w.bounds
        P = np.column_stack([rng.uniform(x0, x1, 500), rng.uniform(y0, y1, 500)])
        assert np.allclose(_Clearance(w)(P @ np.array([1.0, 1j])), w.distance(P), atol=EXACT), name


def test_skipped_clearance_evaluations_do_not_change_the_run():
    """Skipping the exact clearance while no body can reach an obstacle or a new minimum is exact."""
    out = []
    for lip in (None, 1e12):  # 1e12: the bound never allows a skip
        sc = load_scenario("ch5_gap")
        sim = simulation_from_scenario(sc, "tsmc", avoidance=apf_from_scenario(sc, "novel"),
                                       formation=formation_hook_from_scenario(sc), sim_overrides=dict(FAST, t_max=40.0))
        if lip is not None:
            sim._clearance.lipschitz = lip
        r = sim.run()
        out.append((r.metrics.min_clearance_m, r.metrics.collisions, r.positions[-1].tolist()))
    assert out[0] == out[1]


def test_lidar_ignores_team_drops_teammates_only():
    world = World(bounds=(-3, -3, 3, 3), primitives=(Wall(start=(2.0, -2.0), end=(2.0, 2.0), thickness=0.1),))
    agents = (AgentConfig(id="a", type="burger", start=(0, 0, 0)), AgentConfig(id="b", type="burger", start=(0.6, 0, 0)))
    team = Team(agents=agents, graph=CommGraph.independent(("a", "b")))
    seen = {}
    for flag in (False, True):
        sim = Simulation(team, "tsmc", world=world, config=SimConfig(t_max=1.0, lidar_ignores_team=flag))
        seen[flag] = sim._scan()
    ahead = seen[False][0, 0]  # a's beam straight ahead hits b's body at 0.6 - 0.105
    assert ahead == pytest.approx(0.6 - 0.105, abs=1e-6)
    assert math.isinf(seen[True][0, 0])  # dropped (b occludes the wall behind it)
    assert seen[True][0, 90] == seen[False][0, 90]  # other beams unchanged
    assert seen[True][1, 0] == pytest.approx(seen[False][1, 0]) and np.isfinite(seen[True][1, 0])  # b sees the wall
    near = Simulation(team, "tsmc", world=world,
                      config=SimConfig(t_max=1.0, lidar_ignores_team=True, lidar_team_keep_within=0.6))._scan()
    assert near[0, 0] == pytest.approx(ahead)  # a teammate closer than lidar_team_keep_within is still seen


# ----------------------------------------------------------------- closed-loop scenarios (fast)
def test_ch5_gap_shrinks_through_the_gap_and_expands_back():
    sc, hook, res = _run("ch5_gap")
    m = formation_metrics(res, hook.members)
    assert res.status == "goal" and m["reached"] and m["collisions"] == 0
    tr = res.formation["trace"]
    scales = np.array(tr["scale"])
    s_target = (0.9 - hook.params.clearance - 2 * hook.params.body_radius) / 1.0  # (5.2) for the 0.9 m gap
    assert scales.min() == pytest.approx(s_target, abs=0.02)  # W measured to within a LiDAR step
    assert scales[-1] == 1.0  # expanded back
    states = [s for k, s in enumerate(tr["state"]) if k == 0 or s != tr["state"][k - 1]]
    assert states[-3:] == ["shaping", "expanding", "clear"]
    # the shrunk formation was in force while the team crossed the wall (x = 2.9 .. 3.1)
    t = np.array(tr["t"])
    cx = res.positions[:, hook.members, 0].mean(axis=1)
    t_cross = res.times[np.argmax(cx > 3.0)]
    assert scales[np.argmin(np.abs(t - t_cross))] < 0.5
    # the recorded offsets show it: the leader edge (r2-r3, lateral) at s_f, the depth at s_f^p
    k = int(np.argmin(np.abs(res.times - t_cross)))
    off = res.offsets[k]
    assert abs(off[1, 1] - off[2, 1]) == pytest.approx(scales[np.argmin(np.abs(t - t_cross))] * 1.0, abs=0.02)
    assert m["formation_rms_m"] < 0.1 and m["min_clearance_m"] > 0.05


def test_ch5_three_goals_leaders_change_at_every_goal():
    sc, hook, res = _run("ch5_three_goals")
    m = formation_metrics(res, hook.members)
    assert m["reached"] and m["collisions"] == 0
    ev = res.formation["leader_events"]
    assert [e["leaders"] for e in ev] == [["r2", "r3"], ["r1", "r2"], ["r1", "r4"]]  # Table 5.1 per leg
    assert [e["goal_index"] for e in ev] == [0, 1, 2] and m["leader_changes"] == 2 and m["leader_selections"] == 3
    # each re-selection happens when the formation centre reaches the previous goal
    for e, g in zip(ev[1:], sc.goals[:2]):
        k = int(np.argmin(np.abs(res.times - e["t"])))
        c = (res.positions[k, hook.members] - res.offsets[k, hook.members]).mean(axis=0)
        assert np.hypot(*(c - g)) <= sc.section("sim")["goal_tolerance"] + 0.02  # one step of motion
    centre_end = (res.positions[-1] - res.offsets[-1]).mean(axis=0)
    assert np.hypot(*(centre_end - sc.goals[-1])) < 0.15


def test_ch6_hetero_quadrotor_height_follows_zeta():
    sc, hook, res = _run("ch6_hetero")
    m = formation_metrics(res, hook.members)
    assert m["reached"] and m["collisions"] == 0
    q = res.ids.index("q1")
    x = res.positions[:, hook.members, 0].mean(axis=1)
    hc = res.height_commands[:, q]
    z = res.z[:, q]
    in1 = (x > 3.9) & (x < 4.1)  # the team's centre in gap 1 (1.0 m: ζ = 0.5 -> 0.75 m)
    in2 = (x > 9.9) & (x < 10.1)  # in gap 2 (0.5 m: the line -> 0.5 m)
    assert in1.any() and in2.any()
    assert np.allclose(hc[in1], 0.75, atol=1e-6) and np.allclose(hc[in2], 0.5, atol=1e-6)
    assert np.all(np.abs(z[in1] - 0.75) < 0.05) and np.all(np.abs(z[in2] - 0.5) < 0.05)  # the PID has settled
    assert hc[0] == 1.0 and hc[-1] == 1.0 and z.min() > 0.4  # back up in the open, never near the robots
    # in gap 2 the ground team is a line (all on y = 0)
    k = np.flatnonzero(in2)[0]
    assert np.allclose(res.offsets[k, hook.members, 1], 0.0, atol=1e-6)
    # the quadrotor stays over the ground team's centre
    c = (res.positions[:, hook.members] - res.offsets[:, hook.members]).mean(axis=1)
    assert np.hypot(*(res.positions[:, q] - c).T)[res.times > 10].max() < 0.3
    assert res.metrics.peak_tilt_deg < 10.0


def test_ch5_decentralised_centre_estimate_tracks_the_team():
    sc, hook, res = _run("ch5_decentralised")
    m = formation_metrics(res, hook.members)
    assert hook.decentralised and m["reached"] and m["collisions"] == 0
    rep = res.formation
    # bound of the moving estimator (controllers.formation.centre): (d_max + 1)·v·D·dt with ring degree 2
    bound = (2 + 1) * hook.v_cruise * hook.params.delay_max
    assert rep["centre_error_max_after_10s_m"] < bound
    # nearly at rest at the end: the estimate is within the spread of the x_j - δ_j (module doc of the estimator),
    # i.e. within the largest shape error (+ 1 cm for the little motion left)
    assert rep["centre_error_final_m"] <= shape_errors(res.positions, res.offsets, hook.members)[-1].max() + 0.01
    assert [e["leaders"] for e in rep["leader_events"]] == [["r2", "r3"], ["r1", "r2"]]
    assert all(s < 2000 for s in rep["consensus_steps"])  # the leader consensus agreed


# ----------------------------------------------------------------- planned leaders, offsets, metrics
def test_leader_shaped_offsets_follow_the_leader_pair():
    off = np.array([[0.5, 0.5], [0.5, -0.5], [-0.5, 0.5], [-0.5, -0.5]])
    T, dt = 601, 0.05
    t = np.arange(T) * dt
    s = np.where(t < 10, 1.0, 0.6)  # the pair narrows to 60 % at t = 10 s
    PA = np.column_stack([0.1 * t + 0.5, 0.5 * s])
    PB = np.column_stack([0.1 * t + 0.5, -0.5 * s])
    V = np.tile([0.1, 0.0], (T, 1))
    D = leader_shaped_offsets(off, 0, 1, PA, PB, V, V, dt, forward=(1.0, 0.0), delay=True)
    assert np.allclose(D[:, 0] - D[:, 1], PA - PB, atol=EXACT)  # leader rows: exactly the planned spacing
    # followers 1 m behind narrow 1 m / 0.1 m/s = 10 s later, keeping their 1 m depth
    k_before, k_after = int(np.searchsorted(t, 19.5)), int(np.searchsorted(t, 20.5))
    assert abs(D[k_before, 2, 1] - D[k_before, 3, 1]) == pytest.approx(1.0, abs=EXACT)
    assert abs(D[k_after, 2, 1] - D[k_after, 3, 1]) == pytest.approx(0.6, abs=EXACT)
    assert np.allclose(D[:, 0, 0] - D[:, 2, 0], 1.0, atol=EXACT)
    with pytest.raises(ControllerValueError, match="coincide"):
        leader_shaped_offsets(np.zeros((2, 2)) + [[0, 0], [0, 0]], 0, 1, PA, PB, V, V, dt)


def test_planned_leaders_track_their_own_references():
    ids = ("l1", "l2", "f1")
    agents = tuple(AgentConfig(id=i, type="burger", start=s) for i, s in zip(ids, [(0, 0.5, 0), (0, -0.5, 0), (-1, 0, 0)]))
    team = Team(agents=agents, graph=CommGraph.independent(ids))
    refs = {0: LineReference(start=(0.0, 0.5), velocity=(0.1, 0.0)), 1: LineReference(start=(0.0, -0.5), velocity=(0.1, 0.0))}
    off = np.array([[0.0, 0.5], [0.0, -0.5], [-1.0, 0.0]])
    hook = PlannedLeadersFormation(off, refs, shape_leaders=(0, 1), forward=(1.0, 0.0))
    res = Simulation(team, "tsmc", formation=hook, config=SimConfig(dt=0.05, t_max=30.0, stop_on_goal=False)).run()
    assert np.allclose(res.positions[-1, 0], [3.0, 0.5], atol=0.05) and np.allclose(res.positions[-1, 1], [3.0, -0.5], atol=0.05)
    assert np.allclose(res.positions[-1, 2], [2.0, 0.0], atol=0.05)  # the follower keeps its slot behind
    g = res.formation
    assert g["kind"] == "planned_leaders" and g["leaders"] == ["l1", "l2"] and g["min_lateral_scale"] == pytest.approx(1.0)


def test_shape_error_and_metrics_definitions():
    off = np.array([[[0.5, 0.0], [-0.5, 0.0]]] * 3)
    pos = np.array([[[1.5, 0.0], [0.5, 0.0]],   # in formation, anywhere
                    [[1.6, 0.0], [0.5, 0.0]],   # 0.1 m too wide: each 5 cm off the team's own centre
                    [[0.5, 0.0], [0.5, 0.0]]])
    E = shape_errors(pos, off, [0, 1])
    assert np.allclose(E[0], 0.0, atol=EXACT) and np.allclose(E[1], 0.05, atol=EXACT) and np.allclose(E[2], 0.5, atol=EXACT)
    with pytest.raises(ControllerValueError, match="leash_stop"):
        LoopParams(leash_full=0.5, leash_stop=0.4)
    with pytest.raises(ControllerValueError, match="unknown loop parameter"):
        LoopParams.from_mapping({"sped": 0.1})
    with pytest.raises(ControllerValueError, match="goals"):
        SupervisedFormation(formation_hook_from_scenario(load_scenario("ch5_gap")).shape, [0, 1, 2, 3], goals=())


def test_which_scenarios_get_the_formation_hook():
    want = {n: wants_formation_hook(load_scenario(n)) for n in list_scenarios()}
    for n in ("ch5_gap", "ch5_three_goals", "ch5_three_goals_hex", "ch5_decentralised", "ch6_tri_line", "ch6_hetero",
              "ch6_circle", "ch5_gp_case1"):
        assert want[n], n
    for n in ("ch3_six_agents", "ch4_sim1"):
        assert not want[n], n
    assert formation_hook_from_scenario(load_scenario("ch6_tri_line")).mode == "reference"
    assert formation_hook_from_scenario(load_scenario("ch5_gap")).mode == "vl"
    assert formation_hook_from_scenario(load_scenario("ch5_decentralised")).decentralised
    assert not formation_hook_from_scenario(load_scenario("ch5_gap")).decentralised



def test_a_reset_run_repeats_exactly():
    """The hook is rebuilt on reset (supervisor, estimator delays from the seed): same run twice."""
    sc = load_scenario("ch5_decentralised")
    sim = simulation_from_scenario(sc, "tsmc", avoidance=apf_from_scenario(sc, "novel"),
                                   formation=formation_hook_from_scenario(sc, seed=3), sim_overrides=dict(FAST, t_max=15.0))
    r1 = sim.run()
    sim.reset()
    r2 = sim.run()
    assert np.array_equal(r1.positions, r2.positions) and np.array_equal(r1.offsets, r2.offsets)
    assert r1.formation["trace"]["centre_error"] == r2.formation["trace"]["centre_error"]
