"""`tvf bench apf` entry points (server.experiments.apf.run_suite / add_arguments), quick mode."""
from __future__ import annotations

import argparse
import json

from reproductions import apf as exp
from maps.scenario import load_scenario


def test_run_suite_quick_writes_rows_table_and_figures(tmp_path, capsys):
    ap = argparse.ArgumentParser()
    exp.add_arguments(ap)
    args = ap.parse_args(["--quick", "--no-studies", "--json", str(tmp_path / "apf.json"), "--plot", str(tmp_path)])
    rc = exp.run_suite(args)
    out = capsys.readouterr().out
    assert rc == 0, out
    assert "| sim | setting | classic dist | novel dist" in out and "8.04 m" in out   # beside the thesis' table
    doc = json.loads((tmp_path / "apf.json").read_text())
    rows = doc["rows"]
    assert {(r["sim"], r["method"]) for r in rows} == {(s, m) for s in (1, 2, 3, 4) for m in ("novel", "classic")}
    for r in rows:
        assert {"sim", "method", "status", "distance_m", "time_s", "min_clearance_m"} <= set(r)
        assert r["status"] in ("reached", "stuck", "collision", "timeout")
    assert all(c["holds"] for c in doc["checks"])
    assert len({r["omega_r"] for r in doc["classic_sweep"]}) >= 3
    for s in (1, 2, 3, 4):
        assert (tmp_path / f"table4_1_sim{s}.png").stat().st_size > 10_000


def test_bundled_geometry_has_the_properties_the_tuning_relies_on():
    """Sim 3's pair leaves a 0.50 m gap on the diagonal; sim 4's wall is oblique to the direct route."""
    import numpy as np

    c = [np.array(p.center) for p in load_scenario("ch4_sim3").world.primitives]
    gap = np.linalg.norm(c[1] - c[2]) - 1.0
    assert abs(gap - 0.50) < 0.01
    mid = 0.5 * (c[1] + c[2])
    assert abs(mid[0] - mid[1]) < 1e-9  # centred on the line y = x
    wall = load_scenario("ch4_sim4").world.primitives[0]
    d = np.array(wall.end) - np.array(wall.start)
    cos = abs(d @ np.array([1.0, 1.0])) / (np.linalg.norm(d) * np.sqrt(2))
    assert 0.1 < cos < 0.9  # neither perpendicular (dead end) nor parallel to the route


def test_bench_adapter_for_the_dispatcher(tmp_path):
    """`SUITES["apf"] = "server.experiments.apf:bench"`: rows with `converged` = outcome the thesis reports."""
    import pytest

    out = exp.bench(cases=["quick", "sim1", "sim3"], plot_dir=str(tmp_path))
    rows = out["rows"]
    assert {(r["sim"], r["method"]) for r in rows} == {(1, "novel"), (1, "classic"), (3, "novel"), (3, "classic")}
    assert all(r["converged"] for r in rows)
    assert next(r for r in rows if r["sim"] == 3 and r["method"] == "classic")["status"] == "stuck"
    assert "Table 4.1" in out["markdown"]
    assert (tmp_path / "apf_bench.json").is_file() and (tmp_path / "table4_1_sim3.png").is_file()
    with pytest.raises(ValueError, match="unknown apf case"):
        exp.bench(cases=["sim9"])
