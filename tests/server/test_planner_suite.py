"""`tvf bench planner`: the seeded problem generator, the independent exact-geometry checker, the suite rows."""
import ast
import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest

from maps.geometry import Wall
from maps.grid import OccupancyGrid
from maps.world import World
from planner import Trajectory
from server.cli import main
from reproductions import planner_suite as ps
from reproductions.planner_problems import (BLOCKERS, KINDS, PRIMITIVE_KINDS, RADIUS, SHAPES, START_MARGIN,
                                                 GridGeometry, PrimitiveGeometry, Problem, fast_primitive_distance,
                                                 generate, line_of_sight, make_problem, route_exists)
from tests.tolerances import EXACT

ROOT = Path(__file__).resolve().parents[2]
ROW_KEYS = {"planner", "problems", "success_rate", "false_success", "no_path_correct", "median_ms", "p90_ms"}


def _same(p: Problem, q: Problem) -> bool:
    return (p.name == q.name and p.has_route == q.has_route and p.shape == q.shape
            and np.array_equal(p.starts, q.starts) and np.array_equal(p.goals, q.goals)
            and [x.to_dict() for x in p.world.primitives] == [x.to_dict() for x in q.world.primitives])


def _problem(world, starts, goals, radius=RADIUS, geometry=None):
    starts, goals = np.atleast_2d(np.asarray(starts, float)), np.atleast_2d(np.asarray(goals, float))
    ids = tuple(f"L{i + 1}" for i in range(len(starts)))
    return Problem(name="t", kind="wall_gap", has_route=True, world=world, ids=ids, starts=starts, goals=goals,
                   shape="line", edges=(), radius=radius, geometry=geometry or PrimitiveGeometry(world))


def _line(a, b, T=10.0, agent="L1"):
    """A constant-velocity trajectory with only two support states (the cubic between them is the segment)."""
    a, b = np.asarray(a, float), np.asarray(b, float)
    v = (b - a) / T
    return Trajectory(agent_id=agent, times=[0.0, T], states=[np.r_[a, v], np.r_[b, v]])


# --------------------------------------------------------------------------- generator
def test_generator_is_deterministic_per_seed_and_covers_every_kind_shape_and_no_route():
    a, b = generate(seed=3, size="quick"), generate(seed=3, size="quick")
    assert len(a) == 14 and all(_same(p, q) for p, q in zip(a, b))
    c = generate(seed=4, size="quick")
    assert not any(np.array_equal(p.starts, q.starts) for p, q in zip(a, c))
    assert {p.kind for p in a} == set(KINDS)
    assert {(p.n_agents, p.shape) for p in a if not p.is_real} == set(SHAPES)
    assert {p.map_name for p in a if p.is_real} == {"tb3_world", "depot"}
    no = [p for p in a if not p.has_route]
    assert len(no) == 2 and all(p.blocker for p in no)
    for p in a:
        cl = p.geometry.clearance(np.vstack([p.starts, p.goals]))
        assert cl.min() >= RADIUS + START_MARGIN  # exact clearance of starts and goals
        for ia, ib, d in p.edges:  # δ_ab = offset_a − offset_b, the same at start and goal
            i, j = p.ids.index(ia), p.ids.index(ib)
            assert np.allclose(p.starts[i] - p.starts[j], d, atol=EXACT)
            assert np.allclose(p.goals[i] - p.goals[j], d, atol=EXACT)
        assert route_exists(p.geometry.lattice, p.starts, p.goals, RADIUS) is p.has_route
        if p.is_real:  # out of line of sight for every agent, ray-checked on the grid
            assert 2 == p.n_agents and not any(line_of_sight(p.geometry.grid, s, g) for s, g in zip(p.starts, p.goals))


def test_full_size_schedule_is_at_least_200_problems_with_a_tenth_without_route():
    from reproductions.planner_problems import REAL_MAPS, SIZES

    cfg = SIZES["full"]
    total = cfg["per_kind"] * len(PRIMITIVE_KINDS) + cfg["real_per_map"] * len(REAL_MAPS)
    no = cfg["no_route_per_kind"] * len(PRIMITIVE_KINDS)
    assert total >= 200 and 0.08 <= no / total <= 0.12


@pytest.mark.parametrize("kind,blocker", [(k, b) for k in PRIMITIVE_KINDS for b in BLOCKERS[k]])
def test_every_blocker_gives_a_problem_without_route(kind, blocker):
    p = make_problem(kind, seed=11, index=5, n_agents=3, shape="triangle", blocker=blocker)
    assert not p.has_route and p.blocker == blocker
    assert route_exists(p.geometry.lattice, p.starts, p.goals, RADIUS) is False
    q = make_problem(kind, seed=11, index=5, n_agents=3, shape="triangle")
    assert q.has_route and route_exists(q.geometry.lattice, q.starts, q.goals, RADIUS) is True


def test_route_exists_on_a_wall_with_a_wide_a_narrow_and_no_gap():
    def world(gap):
        prims = [Wall(start=(5.0, 0.0), end=(5.0, 10.0), thickness=0.1)] if gap is None else [
            Wall(start=(5.0, 0.0), end=(5.0, 5.0 - gap / 2), thickness=0.1),
            Wall(start=(5.0, 5.0 + gap / 2), end=(5.0, 10.0), thickness=0.1)]
        return PrimitiveGeometry(World(bounds=(0, 0, 10, 10), primitives=tuple(prims)))

    s, g = np.array([[2.0, 5.0]]), np.array([[8.0, 5.0]])
    assert route_exists(world(2 * RADIUS + 0.05).lattice, s, g, RADIUS) is True
    assert route_exists(world(2 * RADIUS - 0.04).lattice, s, g, RADIUS) is False  # narrower than the body
    assert route_exists(world(None).lattice, s, g, RADIUS) is False
    # a gap within a lattice step of the body's width cannot be decided and is never generated
    assert route_exists(world(2 * RADIUS + 0.002).lattice, s, g, RADIUS) is None


def test_fast_distances_and_the_planner_sdf_equal_the_world_s_exact_ones(rng):
    p = make_problem("clutter", seed=2, index=0, n_agents=2, shape="line")
    pts = rng.uniform(-0.5, 10.5, (3000, 2))
    assert np.allclose(fast_primitive_distance(p.world, pts), p.world.primitive_distance(pts), atol=EXACT)
    sdf = ps.planner_sdf(p)
    ref = p.world.sdf(ps.SDF_RES)
    assert np.allclose(sdf.values, ref.values, atol=EXACT) and np.allclose(sdf.origin, ref.origin)


def test_grid_clearance_is_the_exact_distance_to_the_obstacle_squares(rng):
    data = np.zeros((30, 40), np.int16)
    data[rng.random(data.shape) < 0.15] = 100
    data[rng.random(data.shape) < 0.05] = -1
    grid = OccupancyGrid(data=data, resolution=0.05, origin=(0.3, -0.2))
    geom = GridGeometry(grid)
    x0, y0, x1, y1 = grid.extent
    pts = np.column_stack([rng.uniform(x0, x1, 4000), rng.uniform(y0, y1, 4000)])
    got = geom.clearance(pts)
    cells = grid.world_to_cell(pts)
    blocked = grid.occupied()[cells[:, 0], cells[:, 1]]
    c = grid.cell_to_world(np.argwhere(grid.occupied()))
    q = np.maximum(np.abs(pts[:, None, :] - c[None]) - 0.025, 0.0)
    brute = np.hypot(q[..., 0], q[..., 1]).min(axis=1)
    edge = np.minimum(np.minimum(pts[:, 0] - x0, x1 - pts[:, 0]), np.minimum(pts[:, 1] - y0, y1 - pts[:, 1]))
    ref = np.minimum(brute, edge)
    assert np.all(got[blocked] <= 0)
    assert np.allclose(got[~blocked], ref[~blocked], atol=EXACT)


# --------------------------------------------------------------------------- independent checker
def test_checker_flags_a_trajectory_through_a_thin_wall_that_support_states_miss():
    # a 5 mm wall, a 1 cm body: only 3.5 cm of the 6 m segment collide; the two support states are far from it
    world = World(bounds=(0, 0, 10, 10), primitives=(Wall(start=(5.0, 1.0), end=(5.0, 9.0), thickness=0.005),))
    prob = _problem(world, [2.0, 5.0], [8.0, 5.0], radius=0.01)
    bad = ps.check_trajectories(prob, {"L1": _line((2.0, 5.0), (8.0, 5.0))})
    assert not bad.ok and "clearance" in bad.reason and bad.min_clearance_m < 0
    assert bad.samples >= 600  # ≤ 1 cm between samples on 6 m
    okp = _problem(world, [2.0, 9.5], [8.0, 9.5], radius=0.01)
    good = ps.check_trajectories(okp, {"L1": _line((2.0, 9.5), (8.0, 9.5))})
    assert good.ok and good.min_clearance_m == pytest.approx(0.5 - 0.01, abs=1e-9)  # wall end and map edge 0.5 m away
    # wrong endpoint: the trajectory ends 5 cm short of the goal
    short = ps.check_trajectories(okp, {"L1": _line((2.0, 9.5), (7.95, 9.5))})
    assert not short.ok and "endpoint" in short.reason


def test_checker_flags_two_agents_that_pass_through_each_other():
    world = World(bounds=(0, 0, 10, 10), primitives=())
    prob = _problem(world, [[2.0, 5.0], [8.0, 5.0]], [[8.0, 5.0], [2.0, 5.0]])
    chk = ps.check_trajectories(prob, {"L1": _line((2.0, 5.0), (8.0, 5.0), agent="L1"),
                                       "L2": _line((8.0, 5.0), (2.0, 5.0), agent="L2")})
    assert not chk.ok and "separation" in chk.reason and chk.min_separation_m == pytest.approx(-2 * RADIUS, abs=0.01)


def test_checker_flags_a_path_that_clips_a_grid_cell_a_centre_distance_check_passes():
    data = np.zeros((40, 40), np.int16)
    data[20, 20] = 100  # one occupied cell, centre (1.0, 1.0) with origin (0, 0), square [0.975, 1.025]²
    grid = OccupancyGrid(data=data, resolution=0.05, origin=(0.0, 0.0))
    geom = GridGeometry(grid)
    world = World(bounds=grid.extent, grid=grid)
    for depth, ok in ((0.005, False), (-0.005, True)):
        y = 1.0 + 0.025 + RADIUS - depth  # the body dips `depth` into the square's top edge
        prob = _problem(world, [0.3, y], [1.7, y], geometry=geom)
        chk, _ = ps.check_paths(prob, {"L1": np.array([[0.3, y], [1.0, y], [1.7, y]])})
        assert chk.ok is ok and chk.min_clearance_m == pytest.approx(-depth, abs=1e-9)
        # measured to the cell centre the body would be clear by 2 cm: the check uses the square
        assert y - 1.0 - RADIUS > 0.015


def test_summarise_counts_false_successes_no_path_and_kinds():
    base = make_problem("wall_gap", seed=1, index=0, n_agents=2, shape="line")
    probs = [dataclasses.replace(base, name="a"), dataclasses.replace(base, name="b"),
             dataclasses.replace(base, name="c", kind="maze"), dataclasses.replace(base, name="d", has_route=False)]
    good = ps.Check(ok=True, min_clearance_m=0.05, min_separation_m=0.2, endpoint_error_m=0.0, samples=10)
    bad = dataclasses.replace(good, ok=False, min_clearance_m=-0.01, reason="clearance")
    recs = [{"status": "SUCCEEDED", "claimed": True, "check": good, "time_s": 0.01},
            {"status": "SUCCEEDED", "claimed": True, "check": bad, "time_s": 0.02},
            {"status": "NO_PATH", "claimed": False, "check": None, "time_s": 0.03},
            {"status": "NO_PATH", "claimed": False, "check": None, "time_s": 0.04}]
    row = ps.summarise("tvf", probs, recs)
    assert row["success_rate"] == pytest.approx(1 / 3, abs=1e-4) and row["succeeded"] == 1
    assert row["false_success"] == 1 and row["false_no_path"] == 1 and row["no_path_correct"] == 1.0
    assert row["success_wall_gap"] == 0.5 and row["success_maze"] == 0.0 and row["success_real"] is None
    assert row["median_ms"] == pytest.approx(25.0) and row["min_clearance_m"] == 0.05
    assert row["status_counts"] == {"NO_PATH": 2, "SUCCEEDED": 2}
    assert row["failures"] == ["b", "c"]  # the false success and the false NO_PATH


# --------------------------------------------------------------------------- the suite
@pytest.fixture(scope="module")
def quick(tmp_path_factory):
    d = tmp_path_factory.mktemp("planner_suite")
    seen = []
    out = ps.bench(cases=["quick"], seed=0, plot_dir=d, progress=lambda label, f: seen.append((label, f)))
    return out, d, seen


def test_quick_suite_rows_have_the_required_fields_and_sane_values(quick):
    out, d, seen = quick
    rows = out["rows"]
    assert [r["planner"] for r in rows] == list(ps.VARIANTS)
    clean = [{k: v for k, v in r.items() if not k.startswith("_")} for r in rows]
    json.dumps(clean, allow_nan=False)
    for r in rows:
        assert ROW_KEYS <= set(r)
        assert r["problems"] == 14 and r["route_problems"] == 12 and r["no_route_problems"] == 2
        if not r["available"]:
            continue
        assert 0.0 <= r["success_rate"] <= 1.0 and 0.0 <= r["no_path_correct"] <= 1.0
        assert 0 < r["median_ms"] <= r["p90_ms"] and r["false_success"] >= 0
        assert sum(r["status_counts"].values()) == 14
        if r["min_clearance_m"] is not None:
            assert r["min_clearance_m"] >= 0  # only checked successes count
    sl = rows[1]
    assert sl["no_path_correct"] == 0.0  # the straight-line planner never proves NO_PATH
    assert len(out["results"]) == 14 * sum(r["available"] for r in rows)
    assert "| tvf |" in out["markdown"] and "| straight_line |" in out["markdown"] and "OMPL" in out["markdown"]
    for f in ("planner_suite_examples.png", "planner_suite_times.png"):
        assert (d / f).stat().st_size > 10_000
    assert seen[-1][1] == 1.0 and all(0.0 <= f <= 1.0 for _, f in seen)


def test_quick_suite_tvf_has_no_false_success_and_finds_no_path(quick):
    out, _, _ = quick
    tvf = out["rows"][0]
    assert tvf["false_success"] == 0
    assert tvf["no_path_correct"] == 1.0 and tvf["false_no_path"] == 0


def test_ompl_row_says_so_when_ompl_is_missing(monkeypatch):
    monkeypatch.setattr(ps, "ompl_available", lambda: (False, "OMPL not importable (test)"))
    out = ps.bench(cases=["quick", "real"], variants=("ompl_rrtconnect",))
    (row,) = out["rows"]
    assert row["available"] is False and row["success_rate"] is None and "not importable" in row["note"]
    assert row["problems"] == 2 and "not run" in out["markdown"]
    json.dumps(row, allow_nan=False)


def test_cli_bench_planner_writes_rows_and_exits_0(tmp_path, capsys):
    js, md = tmp_path / "rows.json", tmp_path / "t.md"
    rc = main(["bench", "planner", "--case", "quick", "--case", "real", "--variant", "ompl_rrtconnect", "--seed", "2",
               "--json", str(js), "--md", str(md), "--plot", str(tmp_path / "fig")])
    assert rc == 0
    rows = json.loads(js.read_text())
    assert len(rows) == 1 and ROW_KEYS <= set(rows[0]) and rows[0]["problems"] == 2
    assert md.read_text().startswith("## Planner suite") and "seed 2" in md.read_text()
    assert (tmp_path / "fig" / "planner_suite_examples.png").exists()
    assert "planner: 1 rows" in capsys.readouterr().out


@pytest.mark.parametrize("argv", [["--case", "nope"], ["--variant", "nope"], ["--controller", "smc"], ["--set", "eta=1"]])
def test_cli_bench_planner_bad_options_exit_2(argv, capsys):
    assert main(["bench", "planner", *argv]) == 2
    assert "error" in capsys.readouterr().err


def test_packaged_suite_does_not_import_bench():
    for f in (ROOT / "reproductions" / "planner_suite.py", ROOT / "reproductions" / "planner_problems.py"):
        for node in ast.walk(ast.parse(f.read_text())):
            if isinstance(node, ast.Import):
                assert all(a.name.split(".")[0] != "bench" for a in node.names), f
            elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                assert node.module.split(".")[0] != "bench", f
