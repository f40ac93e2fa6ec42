"""Thin obstacles are never crossed: one-cell posts in a grid map, walls thinner than the SDF cell, empty maps."""
import numpy as np

from maps import World
from maps.geometry import Wall
from maps.grid import FREE, OCCUPIED, OccupancyGrid
from planner import PlanAgent, PlannerParams, PlanProblem, PlanStatus, plan

R = 0.105


def square_distance(points, occupied_centres, half):
    """Exact distance from points to the union of axis-aligned squares (independent of maps.sdf)."""
    d = np.abs(points[:, None, :] - occupied_centres[None]) - half
    return np.sqrt((np.maximum(d, 0.0) ** 2).sum(-1)).min(axis=1)


def dense(traj, step=0.005):
    per = int(np.ceil(np.max(np.linalg.norm(np.diff(traj.positions, axis=0), axis=1)) * 1.5 / step)) + 1
    return traj.dense_positions(per)[1][:, :2]


def test_single_cell_posts_in_a_grid_are_avoided():
    """A fence of one-cell posts (5 cm) across the straight line, 0.15 m apart (< the 0.21 m body): the
    plan goes round the fence's end, never between two posts (exact distance to the cell squares)."""
    res = 0.05
    data = np.full((120, 200), FREE, np.int16)
    rows = np.arange(0, 90, 3)                    # posts every 3 cells (0.15 m) from y = 0 to 4.5 m
    data[rows, 100] = OCCUPIED
    grid = OccupancyGrid(data=data, resolution=res, origin=(0.0, 0.0))
    world = World(bounds=grid.extent, grid=grid)
    sdf = world.sdf(res)
    # every post's centre reads inside (≤ 0): the one-cell obstacle is in the field
    assert np.all(sdf.distance(np.column_stack([np.full(len(rows), 5.0), rows * res])) <= 0)
    ag = (PlanAgent(id="a", start=[2.0, 2.0], goal=[8.0, 2.0], radius=R, v_max=0.22),)
    r = plan(PlanProblem(sdf=sdf, agents=ag))
    assert r.status is PlanStatus.SUCCEEDED, r.message
    centres = np.column_stack([np.full(len(rows), 5.0), rows * res])
    clear = square_distance(dense(r.trajectories["a"]), centres, 0.5 * res) - R
    assert clear.min() >= 0.0   # exact: no post is touched
    # it went round the top of the fence (y > 4.5 m + the body) where it crossed x = 5
    p = dense(r.trajectories["a"])
    assert p[np.argmin(np.abs(p[:, 0] - 5.0)), 1] > 4.5


def test_wall_thinner_than_a_cell_is_not_crossed():
    """A 1 cm wall (a fifth of the 5 cm SDF cell) with one gap far from the straight line."""
    w = World(bounds=(0, 0, 10, 10), primitives=(Wall(start=(5, 0), end=(5, 7.5), thickness=0.01),
                                                 Wall(start=(5, 8.3), end=(5, 10), thickness=0.01)))
    ag = (PlanAgent(id="a", start=[2.0, 2.0], goal=[8.0, 2.0], radius=R, v_max=0.22),)
    r = plan(PlanProblem(sdf=w.sdf(0.05), agents=ag))
    assert r.status is PlanStatus.SUCCEEDED, r.message
    p = dense(r.trajectories["a"])
    assert np.min(w.primitive_distance(p)) - R >= 0.0          # exact primitives, samples ≤ 5 mm apart
    assert r.factor_counts["check_inter"] >= 5                  # checks spaced ≤ r − optimism apart


def test_straight_line_gpmp2_misses_the_thin_wall_route_planner_does_not():
    """Without the route search the optimiser is stuck at the thin wall and says so (never SUCCEEDED through it)."""
    w = World(bounds=(0, 0, 10, 10), primitives=(Wall(start=(5, 0), end=(5, 7.5), thickness=0.01),
                                                 Wall(start=(5, 8.3), end=(5, 10), thickness=0.01)))
    ag = (PlanAgent(id="a", start=[2.0, 2.0], goal=[8.0, 2.0], radius=R, v_max=0.22),)
    r = plan(PlanProblem(sdf=w.sdf(0.05), agents=ag, params=PlannerParams(initialisation="gp_mean")))
    assert r.status is not PlanStatus.SUCCEEDED


def test_empty_map_plans_the_straight_line():
    w = World(bounds=(0, 0, 10, 10))
    ag = (PlanAgent(id="a", start=[1.0, 1.0], goal=[9.0, 9.0], v_max=0.22),)
    r = plan(PlanProblem(sdf=w.sdf(0.1), agents=ag))
    assert r.status is PlanStatus.SUCCEEDED and r.initialisation == "straight line"
    p = r.trajectories["a"].positions
    # on the diagonal (1 mm: the tight end priors and an obstacle-free optimum)
    assert np.max(np.abs(p[:, 0] - p[:, 1])) < 1e-3
