"""Moving obstacles (maps.moving) and what tvf sim does with them (LiDAR, collisions)."""
from __future__ import annotations

import numpy as np
import pytest

from maps import MapValueError
from maps.moving import MovingDisc, discs_at


def test_disc_walks_its_path_at_its_speed():
    d = MovingDisc(radius=0.25, path=[[0.0, 0.0], [3.0, 0.0], [3.0, 4.0]], speed=0.5, t_start=2.0)
    np.testing.assert_allclose(d.position(0.0), [0.0, 0.0])          # waits at the first point
    np.testing.assert_allclose(d.position(4.0), [1.0, 0.0])          # 2 s × 0.5 m/s along the first leg
    np.testing.assert_allclose(d.position(10.0), [3.0, 1.0])         # 4 m: the corner, then 1 m up
    np.testing.assert_allclose(d.position(100.0), [3.0, 4.0])        # stays at the end
    np.testing.assert_allclose(d.velocity(4.0), [0.5, 0.0])
    np.testing.assert_allclose(d.velocity(10.0), [0.0, 0.5])
    np.testing.assert_allclose(d.velocity(1.0), [0.0, 0.0])
    C, R = discs_at([d, d], 4.0)
    assert C.shape == (2, 2) and R.tolist() == [0.25, 0.25]
    assert discs_at([], 1.0)[0].shape == (0, 2)


@pytest.mark.parametrize("kw, match", [
    (dict(radius=0.0, path=[[0, 0], [1, 0]], speed=1.0), "radius"),
    (dict(radius=0.2, path=[[0, 0]], speed=1.0), "two finite"),
    (dict(radius=0.2, path=[[0, 0], [np.nan, 0]], speed=1.0), "two finite"),
    (dict(radius=0.2, path=[[0, 0], [1, 0]], speed=-1.0), "speed"),
    (dict(radius=0.2, path=[[0, 0], [1, 0]], speed=1.0, t_start=np.inf), "start time"),
])
def test_bad_discs_are_refused(kw, match):
    with pytest.raises(MapValueError, match=match):
        MovingDisc(**kw)


def test_tvf_sim_sees_and_counts_a_moving_disc():
    """A robot holding its position; a disc walks through it: the LiDAR sees the disc (its scan has returns
    where the static world has none) and the run records one 'moving' collision."""
    from controllers.simulate import simulation_from_scenario
    from maps.scenario import parse_scenario

    doc = {"schema": "tvf.scenario/1", "name": "walk", "world": {"bounds": [0, 0, 6, 4], "moving": [
        {"radius": 0.25, "path": [[3.0, 0.3], [3.0, 3.7]], "speed": 0.5, "start": 0.0}]},
        "team": [{"id": "a", "type": "burger", "start": [3.0, 2.0, 0.0]}]}
    sc = parse_scenario(doc, source="walk.yaml")
    assert len(sc.moving) == 1 and not sc.world.primitives
    sim = simulation_from_scenario(sc, "tsmc", sim_overrides={"collision": "count", "t_max": 8.0, "dt": 0.05,
                                                             "stop_on_goal": False})  # it holds its start
    sim.t = 2.0  # the disc is 0.7 m below the robot: the LiDAR's -y beams see it
    R = sim._scan()
    assert np.isfinite(R).any() and float(np.nanmin(np.where(np.isfinite(R), R, np.nan))) == pytest.approx(0.45, abs=0.03)
    sim.t = 0.0
    res = sim.run()
    kinds = [e[1] for e in res.events]
    assert "moving" in kinds and res.metrics.collisions >= 1
