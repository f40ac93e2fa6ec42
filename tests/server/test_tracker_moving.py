"""Moving obstacles (world.moving) in the tracker processes: their simulated LiDAR sees them and their run log's
clearance counts them, on the plan's clock (as tvf sim), so replan_person runs through the Zenoh pipeline."""
from __future__ import annotations

import math
from types import SimpleNamespace as NS

import numpy as np

from maps.moving import discs_at
from maps.raycast import scan
from maps.scenario import load_scenario
from server.tracker.accounting import clearance_and_separation

EPOCH = 1.7e9


def _tracker(name: str, agent: str):
    from server.tracker import TeamClock, Tracker, TrackerConfig

    sc = load_scenario(name)
    cfg = TrackerConfig(agent=agent, scenario=name, team=name, connect=("tcp/127.0.0.1:7447",), epoch=EPOCH,
                        role_manager=False)
    tr = Tracker(cfg, scenario=sc, clock=TeamClock(epoch=EPOCH, scale=1.0))
    tr._source = tr._make_source(tuple(float(x) for x in tr.spec.start))
    tr.sim_t = 0.0
    return sc, tr


def test_clearance_counts_a_moving_disc_for_ground_robots_only():
    """Exact: 1 m between centres, radii 0.3 (disc) and 0.2 (robot) → clearance 0.5 m; a quadrotor at 1 m
    height flies above it (the static world's clearance only)."""
    from maps import World

    sdf = World(bounds=(0, 0, 10, 10)).sdf(0.1)
    movers = (np.array([[5.0, 6.0]]), np.array([0.3]))
    ground = NS(x=5.0, y=5.0, z=0.0)
    clr, _ = clearance_and_separation(ground, 0.2, sdf, [], movers=movers)
    assert math.isclose(clr, 0.5, abs_tol=1e-9)
    air = NS(x=5.0, y=5.0, z=1.0)
    clr_air, _ = clearance_and_separation(air, 0.2, sdf, [], movers=movers)
    assert clr_air > 4.0
    assert clearance_and_separation(ground, 0.2, sdf, [])[0] == clr_air


def test_the_simulated_lidar_sees_the_person_and_the_log_counts_it():
    """replan_person: r1 placed 1.5 m from where the person is at t = 20 s, facing it: its scan has beams shorter
    than the static world's (the person), and the logged clearance is the distance to the person's disc
    (1e-6 m: the world is open there, so the SDF term is far larger)."""
    sc, tr = _tracker("replan_person", "r1")
    assert sc.moving and tr.formation.t0() is None  # no plan yet: the person runs on the team clock
    t = 20.0
    q = discs_at(sc.moving, t)[0][0]
    tr._source = tr._make_source((float(q[0]) - 1.5, float(q[1]), 0.0))
    smp = tr._source.state()
    p = np.array([smp.x, smp.y])
    tr._take_scan(t, smp)
    static = scan(np.array([(smp.x, smp.y, smp.yaw)]), sc.world, tr.lidar, None, self_index=None)[0]
    assert np.any(tr._ranges[0] < static - 0.05)
    c, r = tr._movers(t)
    np.testing.assert_allclose(c, discs_at(sc.moving, t)[0])
    clr, _ = clearance_and_separation(smp, tr.radius, tr.sdf, [], movers=(c, r))
    want = float(np.hypot(*(c[0] - p)) - r[0] - tr.radius)
    assert abs(clr - min(want, float(tr.sdf.distance(p[None])[0]) - tr.radius)) < 1e-6
