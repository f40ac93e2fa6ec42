"""Gap detection in merged LiDAR clouds and the shaping state machine (SPEC §5.2, Alg 5.1–5.2, (5.2))."""
import math

import numpy as np
import pytest

from controllers.errors import ControllerValueError
from controllers.formation import (CLEAR, EXPANDING, IMPASSABLE, SHAPING, FormationParams, GapShaper, find_gaps,
                                   min_shaping_scale, select_leaders, shape_offsets, shaping_scales, square)
from controllers.formation.shapes import formation_from_scenario
from maps.geometry import Circle, Wall
from maps.raycast import LidarSpec, scan, scan_to_points
from maps.scenario import load_scenario
from maps.world import World
from tests.tolerances import EXACT, LIDAR_BEAM_STEPS, SHAPING_QUOTED

SPEC = LidarSpec()
R = 0.105


def _cloud(world, positions, who, heading=0.0, bodies=False):
    """Merged world-frame cloud of the agents ``who`` (with ``bodies``, the team's bodies are seen as circles)."""
    poses = np.column_stack([positions[who], np.full(len(who), heading)])
    others = (positions, np.full(len(positions), R)) if bodies else None
    ranges = scan(poses, world, SPEC, other_agents=others)
    return scan_to_points(poses, ranges, SPEC)


def _wall_with_gap(x, lo, hi, thickness=0.2, extent=4.0):
    return (Wall(start=[x, -extent], end=[x, lo], thickness=thickness), Wall(start=[x, hi], end=[x, extent], thickness=thickness))


def test_scales_of_5_2():
    p = FormationParams(clearance=0.3, p=0.33, body_radius=R)
    W = 0.5 * 1.0 + 0.3 + 2 * R  # a passage that needs s_f = 0.5 for a 1 m wide formation
    s, sp = shaping_scales(W, 1.0, p)
    assert s == pytest.approx(0.5, abs=EXACT)
    assert sp == pytest.approx(0.795, abs=SHAPING_QUOTED)
    assert sp == pytest.approx(0.5 ** 0.33, abs=EXACT)
    assert shaping_scales(math.inf, 1.0, p) == (1.0, 1.0)
    assert shaping_scales(5.0, 1.0, p) == (1.0, 1.0)
    # on the square travelling +x: the leader-leader edge (lateral) halves, the edges behind them keep 79.5 %
    sq = square(1.0).offsets
    shaped = shape_offsets(sq, 0.0, s, sp)
    assert np.hypot(*(shaped[0] - shaped[3])) == pytest.approx(0.5, abs=EXACT)      # leaders (right side)
    assert np.hypot(*(shaped[0] - shaped[1])) == pytest.approx(0.5 ** 0.33, abs=EXACT)  # leader -> follower


def test_min_shaping_scale_square_is_two_robots():
    p = FormationParams(body_radius=R)
    s = min_shaping_scale(square(1.0).offsets, 0.0, p)
    assert s == pytest.approx(2 * R / 1.0, abs=1e-9)  # abreast agents touching
    # hence the impassable width: two robots plus clearance
    assert p.clearance + 2 * R + s * 1.0 == pytest.approx(4 * R + p.clearance, abs=1e-9)


@pytest.mark.parametrize("centre", [(0.5, 0.0), (1.0, 0.0), (1.5, 0.05), (2.0, -0.1), (1.2, 0.3), (2.3, -0.25)])
def test_gap_in_ch5_gap_within_one_lidar_step(centre):
    sc = load_scenario("ch5_gap")
    _, shape, _ = formation_from_scenario(sc)
    prm = FormationParams.from_section(sc.section("formation"))
    c = np.array(centre)
    pos = c + shape.offsets
    lead = select_leaders(shape.offsets, c, sc.goals[0])
    corners = np.array([[2.9, -0.45], [2.9, 0.45]])  # the wall's front corners at the gap
    W_true = 0.9
    width = shape.width(0.0, R)
    clouds = [lead] + [np.array([i]) for i in lead]  # merged cloud, and each leader alone
    for who in clouds:
        pts = _cloud(sc.world, pos, who)
        g = find_gaps(pts, c, 0.0, formation_width=width, params=prm, a_min=0.5)
        rng = np.hypot(*(corners[None] - pos[who][:, None]).transpose(2, 0, 1)).max()
        tol = LIDAR_BEAM_STEPS * rng * SPEC.angle_increment
        assert g.obstructed
        assert abs(g.width - W_true) <= tol, (who, g.width, tol)
        assert abs(g.distance - (2.9 - c[0])) <= tol
        assert np.hypot(*(g.gap_centre - [2.9, 0.0])) <= tol
    sh = GapShaper(shape.offsets, lead, prm)  # with the team's bodies in the scans, removed by team_positions
    cmd = sh.update(_cloud(sc.world, pos, lead, bodies=True), c, 0.0, pos[lead], team_positions=pos)
    assert cmd.state == SHAPING and not cmd.impassable
    assert abs(cmd.W - W_true) <= tol
    assert cmd.scale_leader == pytest.approx((W_true - 0.3 - 2 * R) / 1.0, abs=0.01)


def test_wall_end_is_an_open_passage():
    world = World(bounds=(-2, -5, 8, 5), primitives=(Wall(start=[3, -5], end=[3, 0.2], thickness=0.2),))
    off = square(1.0).offsets
    c = np.array([1.0, 0.0])
    pos = c + off
    g = find_gaps(_cloud(world, pos, np.array([0, 3])), c, 0.0, formation_width=1.21, a_min=0.5)
    assert g.obstructed
    lo, hi = g.intervals[g.chosen]
    assert hi == math.inf and lo == pytest.approx(0.2, abs=0.05)
    assert g.width == math.inf
    sh = GapShaper(off, [0, 3])
    cmd = sh.update(_cloud(world, pos, np.array([0, 3])), c, 0.0, pos[[0, 3]])
    assert cmd.state == CLEAR and cmd.scale_leader == 1.0  # going around the end needs no shaping


def test_isolated_obstacle_is_left_to_the_apf():
    world = World(bounds=(-2, -5, 8, 5), primitives=(Circle(center=[3.0, 0.0], radius=0.2),))
    off = square(1.0).offsets
    c = np.array([1.0, 0.0])
    pos = c + off
    pts = _cloud(world, pos, np.array([0, 3]))
    g = find_gaps(pts, c, 0.0, formation_width=1.21, a_min=0.5)
    assert not g.obstructed and g.width == math.inf
    assert len(g.isolated) == 1 and g.isolated[0, 0] < 0 < g.isolated[0, 1]
    cmd = GapShaper(off, [0, 3]).update(pts, c, 0.0, pos[[0, 3]])
    assert cmd.state == CLEAR and cmd.scale_leader == 1.0


def test_obstacle_inside_a_narrow_passage_is_not_isolated():
    # a post in the middle of a 1.6 m opening: the halves are too narrow for the formation -> a gap
    world = World(bounds=(-2, -5, 8, 5), primitives=_wall_with_gap(3.0, -0.8, 0.8) + (Circle(center=[3.0, 0.0], radius=0.1),))
    off = square(1.0).offsets
    c = np.array([1.0, 0.3])
    pos = c + off
    g = find_gaps(_cloud(world, pos, np.array([0, 3])), c, 0.0, formation_width=1.21, a_min=0.5)
    assert g.obstructed and len(g.isolated) == 0
    assert g.width == pytest.approx(0.7, abs=0.06)  # the upper half (post radius 0.1), nearest the centre line


def test_gap_behind_an_isolated_obstacle_is_still_found():
    world = World(bounds=(-2, -5, 8, 5), primitives=(Circle(center=[2.0, 0.0], radius=0.15),) + _wall_with_gap(3.5, -0.45, 0.45))
    off = square(1.0).offsets
    c = np.array([0.6, 0.0])
    pos = c + off
    g = find_gaps(_cloud(world, pos, np.array([0, 3])), c, 0.0, formation_width=1.21, a_min=0.5)
    assert g.obstructed and len(g.isolated) == 1
    assert g.distance == pytest.approx(3.4 - 0.6, abs=0.05)
    assert g.width == pytest.approx(0.9, abs=0.06)


def test_too_narrow_gap_is_reported_impassable_not_raised():
    world = World(bounds=(-2, -5, 8, 5), primitives=_wall_with_gap(3.0, -0.3, 0.3))  # 0.6 m < 4r + clearance
    off = square(1.0).offsets
    c = np.array([1.0, 0.0])
    pos = c + off
    sh = GapShaper(off, [0, 3], FormationParams(clearance=0.3))
    cmd = sh.update(_cloud(world, pos, np.array([0, 3])), c, 0.0, pos[[0, 3]])
    assert cmd.impassable and cmd.state == IMPASSABLE
    assert cmd.W == pytest.approx(0.6, abs=0.05)
    # a wider gap with the same formation is passable
    world2 = World(bounds=(-2, -5, 8, 5), primitives=_wall_with_gap(3.0, -0.4, 0.4))  # 0.8 m >= 0.72 m
    cmd2 = GapShaper(off, [0, 3]).update(_cloud(world2, pos, np.array([0, 3])), c, 0.0, pos[[0, 3]])
    assert not cmd2.impassable and cmd2.state == SHAPING


def _drive_through(sc_name, expand_after_all, v=0.2, dt=0.2, x_end=6.0):
    """Move an ideally tracking formation along +x through the scenario; returns the log."""
    sc = load_scenario(sc_name)
    _, shape, _ = formation_from_scenario(sc)
    prm = FormationParams.from_section(sc.section("formation"), expand_after_all=expand_after_all)
    c = np.zeros(2)
    lead = select_leaders(shape.offsets, c, sc.goals[0])
    sh = GapShaper(shape.offsets, lead, prm)
    off = shape.offsets
    log = []
    while c[0] < x_end:
        pos = c + off
        pts = _cloud(sc.world, pos, lead, bodies=True)
        cmd = sh.update(pts, c, 0.0, pos[lead], dt=dt, team_positions=pos)
        off = cmd.apply(shape.offsets)
        log.append((c[0], cmd, float(sc.world.distance(c + off).min())))
        c = c + [v * dt, 0.0]
    return log, prm


@pytest.mark.parametrize("after_all", [False, True])
def test_shaper_shrinks_before_the_gap_and_expands_after(after_all):
    log, prm = _drive_through("ch5_gap", after_all)
    states = [cmd.state for _, cmd, _ in log]
    seq = [s for k, s in enumerate(states) if k == 0 or s != states[k - 1]]
    assert seq == [SHAPING, EXPANDING, CLEAR]
    # fully shrunk before the leaders reach the wall front (x = 2.9; leaders 0.5·s^p ahead of the centre)
    s_target = (0.9 - prm.clearance - 2 * R) / 1.0
    at_wall = [cmd for x, cmd, _ in log if x + 0.5 >= 2.9 - R][0]
    assert at_wall.scale_leader == pytest.approx(s_target, abs=1e-9)
    # rate limit respected
    scales = np.array([cmd.scale_leader for _, cmd, _ in log])
    assert np.all(np.abs(np.diff(scales)) <= prm.scale_rate * 0.2 + 1e-12)
    # expansion starts only after the leaders are past the wall's back (x = 3.1)
    x_exp = [x for x, cmd, _ in log if cmd.state == EXPANDING][0]
    lead_x = x_exp + 0.5 * s_target ** prm.p
    assert lead_x > 3.1 + R
    if after_all:
        assert x_exp - 0.5 * s_target ** prm.p > 3.1 + R  # the back row too
        assert min(d for *_, d in log) > R  # an ideally tracking team never touches the wall
    assert log[-1][1].scale_leader == 1.0


def test_shaper_input_errors():
    sh = GapShaper(square(1.0).offsets, [0, 3])
    with pytest.raises(ControllerValueError, match="finite"):
        sh.update(np.array([[np.inf, 0.0]]), (0, 0), 0.0, [[0.5, 0.5]])
    with pytest.raises(ControllerValueError, match=r"\(K, 2\)"):
        sh.update(np.zeros((3, 3)), (0, 0), 0.0, [[0.5, 0.5]])
    with pytest.raises(ControllerValueError, match="heading"):
        sh.update(np.zeros((0, 2)), (0, 0), float("nan"), [[0.5, 0.5]])
    with pytest.raises(ControllerValueError, match="leader"):
        GapShaper(square(1.0).offsets, [])
    with pytest.raises(ControllerValueError, match="dt"):
        sh.update(np.zeros((0, 2)), (0, 0), 0.0, [[0.5, 0.5]], dt=-1.0)
    cmd = sh.update(np.zeros((0, 2)), (0, 0), 0.0, [[0.5, 0.5]])  # nothing seen: nothing to do
    assert cmd.state == CLEAR and cmd.W == math.inf


def test_variable_formation_driven_by_measured_widths_in_ch6_hetero():
    from controllers.formation import VariableFormation, variable_gap_shaper

    sc = load_scenario("ch6_hetero")
    _, _, fs = formation_from_scenario(sc)
    prm = FormationParams.from_section(sc.section("formation"))
    c = np.zeros(2)
    lead = select_leaders(fs.shapes[0].offsets, c, sc.goals[0])
    sh = variable_gap_shaper(fs, lead, prm)
    vf = VariableFormation(fs, prm)
    off = fs.shapes[0].offsets
    dt, v = 0.25, 0.2
    log = []
    while c[0] < 13.0:
        pos = c + off
        pts = _cloud(sc.world, pos, lead, bodies=True)
        cmd = sh.update(pts, c, 0.0, pos[lead], dt=dt, team_positions=pos)
        vc = vf.update(cmd.W, dt)
        off = vc.offsets
        log.append((c[0], cmd, vc, float(sc.world.distance(c + off).min())))
        c = c + [v * dt, 0.0]
    assert not any(cmd.impassable or vc.impassable for _, cmd, vc, _ in log)
    in_gap1 = [vc for x, _, vc, _ in log if 3.9 <= x <= 4.1]
    in_gap2 = [vc for x, _, vc, _ in log if 9.9 <= x <= 10.1]
    assert all(vc.zeta == pytest.approx(0.5, abs=1e-9) and vc.height == pytest.approx(0.75) for vc in in_gap1)
    assert all(vc.progress == pytest.approx(1.0) and vc.height == pytest.approx(0.5) for vc in in_gap2)  # full line
    assert min(d for *_, d in log) > R  # W is held until the whole column is through: no wall contact
    assert log[-1][2].progress < 0.5  # widening again after the second gap


@pytest.mark.parametrize("beta_deg", [-30.0, 15.0, 25.0])
def test_gap_in_an_oblique_wall_is_measured_across_the_travel(beta_deg):
    beta = math.radians(beta_deg)
    d = np.array([-math.sin(beta), math.cos(beta)])  # wall direction, β from the lateral axis (heading +x)
    g0 = np.array([3.0, 0.0])
    walls = (Wall(start=g0 + 0.6 * d, end=g0 + 4.0 * d, thickness=0.1), Wall(start=g0 - 0.6 * d, end=g0 - 4.0 * d, thickness=0.1))
    world = World(bounds=(-2, -6, 9, 6), primitives=walls)
    off = square(1.0).offsets
    c = np.array([1.0, 0.0])
    pos = c + off
    lead = np.array([0, 3])
    g = find_gaps(_cloud(world, pos, lead), c, 0.0, formation_width=1.21, a_min=0.5)
    edges = np.array([g0 + 0.6 * d, g0 - 0.6 * d])
    rng = np.hypot(*(edges[None] - pos[lead][:, None]).transpose(2, 0, 1)).max()
    tol = LIDAR_BEAM_STEPS * rng * SPEC.angle_increment
    assert g.obstructed
    assert abs(g.wall_angle - beta) <= math.radians(2.0)
    assert abs(g.width - 1.2 * math.cos(beta)) <= tol  # the gap as the formation sees it across its travel
    assert np.hypot(*(g.gap_centre - g0)) <= 0.1


def test_ch5_decentralised_first_gap_seen_obliquely():
    sc = load_scenario("ch5_decentralised")
    _, shape, _ = formation_from_scenario(sc)
    prm = FormationParams.from_section(sc.section("formation"))
    c = np.zeros(2)
    goal = np.asarray(sc.goals[0])
    h = math.atan2(goal[1], goal[0])  # towards goal 1: the wall at x = 1 is 21.8° oblique
    lead = select_leaders(shape.offsets, c, goal)
    pos = c + shape.offsets
    sh = GapShaper(shape.offsets, lead, prm)
    cmd = sh.update(_cloud(sc.world, pos, lead, heading=h, bodies=True), c, h, pos[lead], team_positions=pos)
    assert cmd.state == SHAPING
    assert cmd.W == pytest.approx(1.2 * math.cos(h), abs=2.0 * SPEC.angle_increment)  # scans from ≤ 2 m
    assert np.hypot(*(cmd.gap_centre - [0.95, 0.0])) <= 0.1  # aim the VL here
