"""`tvf bench formation` / server.experiments.formation and `tvf sim` with the formation logic (fast runs)."""
import json

import numpy as np
import pytest

from server.cli import main
from server.experiments.formation import CASES, bench, markdown_table, run_scenario

ROW_KEYS = {"scenario", "reached", "collisions", "time_s", "formation_rms_m", "min_agent_distance_m", "min_clearance_m",
            "leader_changes"}


def test_gp_case_leaders_from_the_planner_followers_keep_the_square():
    res, row = run_scenario("ch5_gp_case1", fast=True)
    assert row["kind"] == "planned" and row["plan_status"] == "SUCCEEDED"
    assert row["reached"] and row["collisions"] == 0 and row["converged"]
    assert ROW_KEYS <= set(row)
    # the planner squeezes the leaders through the 1.2 m gap: the shaped offsets narrow, then widen again
    lat = np.abs(res.offsets[:, res.ids.index("r3"), 1] - res.offsets[:, res.ids.index("r4"), 1])
    assert lat.min() < 0.8 and lat[0] == pytest.approx(1.0, abs=0.05) and lat[-1] == pytest.approx(1.0, abs=0.05)
    # the leaders follow their own planned trajectories: at the end they sit on goal + slot offset
    goal = np.array([8.8, 3.0])
    for a in ("r1", "r2"):
        i = res.ids.index(a)
        assert np.hypot(*(res.positions[-1, i] - (goal + res.offsets[0, i]))) < 0.15
    assert row["min_agent_distance_m"] > 0.105 + 0.22  # a burger and the waffle never touch


def test_bench_rows_markdown_and_figures(tmp_path):
    out = bench(cases=["ch5_gap", "ch6_hetero"], fast=True, plot_dir=tmp_path)
    rows = out["rows"]
    assert [r["scenario"] for r in rows] == ["ch5_gap", "ch6_hetero"]
    for r in rows:
        assert ROW_KEYS <= set(r) and r["reached"] and r["collisions"] == 0
        assert not any(k.startswith("_") for k in r)
    json.dumps(rows, allow_nan=False)  # JSON-clean
    md = out["markdown"]
    assert md.startswith("## ") and "| ch5_gap |" in md and "| ch6_hetero |" in md and "2/2 reached" in md
    hetero = rows[1]
    assert hetero["zeta_min"] == pytest.approx(0.0, abs=1e-6) and hetero["height_min_m"] < 0.55
    for f in ("ch5_gap_snapshots.png", "ch5_gap_errors.png", "ch6_hetero_snapshots.png", "ch6_hetero_zeta_height.png"):
        assert (tmp_path / f).stat().st_size > 10_000, f
    with pytest.raises(ValueError, match="unknown formation case"):
        bench(cases=["nope"])
    assert len(CASES) == 10 and "ch5_three_goals_hex" in CASES


def test_markdown_marks_failures():
    row = {"scenario": "x", "kind": "shaping", "reached": False, "status": "timeout", "collisions": 1, "time_s": 3.0,
           "formation_rms_m": None, "min_agent_distance_m": 0.3, "min_clearance_m": 0.1, "leader_changes": 0}
    line = markdown_table([row]).splitlines()[-1]
    assert "**no**" in line and "status timeout" in line and "| 1 |" in line


def test_cli_bench_formation_and_sim(tmp_path, capsys):
    js = tmp_path / "rows.json"
    rc = main(["bench", "formation", "--case", "ch6_tri_line", "--json", str(js)])
    assert rc == 0
    rows = json.loads(js.read_text())
    assert rows[0]["scenario"] == "ch6_tri_line" and rows[0]["reached"] and rows[0]["collisions"] == 0
    assert "| ch6_tri_line |" in capsys.readouterr().out
    # tvf sim runs a formation scenario with the formation hook (auto) and reports the formation metrics
    rc = main(["sim", "ch5_gap", "--dt", "0.05", "--plot", str(tmp_path / "p")])
    out = capsys.readouterr().out
    assert rc == 0 and "supervised formation" in out and "formation_rms_m" in out
    assert (tmp_path / "p" / "ch5_gap_tsmc_snapshots.png").is_file()
    # switched off, the same scenario is a plain consensus run towards the waypoints (the VL hook not used)
    rc = main(["sim", "ch5_gap", "--dt", "0.05", "--formation", "off", "--t-max", "5"])
    out = capsys.readouterr().out
    assert "formation" not in out.split(":")[0] and rc == 1  # not at the goal after 5 s
