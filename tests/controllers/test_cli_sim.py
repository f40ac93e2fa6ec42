"""`tvf sim` and `tvf bench` (server.commands.sim / bench): every flag, exit codes, outputs."""
import json

import pytest

from server.cli import main
from server.commands import bench as bench_cmd


def test_sim_writes_json_plots_animation(tmp_path, capsys):
    out, plots, gif = tmp_path / "run.json", tmp_path / "figs", tmp_path / "run.gif"
    rc = main(["sim", "ch3_six_agents", "--controller", "smc", "--out", str(out), "--arrays", "--plot", str(plots),
               "--animate", str(gif), "--frames", "5", "--seed", "3", "--t-max", "2", "--dt", "0.02",
               "--set", "eta=0.2", "--sim-set", "collision=count"])
    assert rc == 1  # 2 s is not enough to form the triangle: outcome not successful
    d = json.loads(out.read_text())
    assert d["status"] == "timeout" and d["dt"] == 0.02 and d["controller"]["quad"]["eta"] == 0.2
    assert len(d["times"]) == 101 and d["ids"] == ["q1", "q2", "q3", "g1", "g2", "g3"]
    names = {p.name for p in plots.iterdir()}
    assert {f"ch3_six_agents_smc_{k}.png" for k in ("paths", "errors", "commands", "sliding", "tilt", "summary")} <= names
    assert gif.stat().st_size > 1000 and gif.read_bytes()[:3] == b"GIF"
    line = capsys.readouterr().out.strip().splitlines()[-1]
    assert line.startswith("ch3_six_agents smc: timeout at t = 2.00 s")


def test_sim_success_exit_zero_with_apf(capsys):
    rc = main(["sim", "ch4_sim1", "--t-max", "120"])  # auto: novel APF around the cylinder
    assert rc == 0
    assert "novel APF: reached at t = " in capsys.readouterr().out  # the CLI vocabulary (tvf sim doc)


def test_sim_collision_without_avoidance_and_bad_inputs(capsys):
    assert main(["sim", "ch4_sim1", "--avoid", "none", "--t-max", "60"]) == 1
    assert "collision" in capsys.readouterr().out
    assert main(["sim", "no_such_scenario"]) == 2
    assert main(["sim", "ch3_six_agents", "--set", "bogus=1", "--t-max", "1"]) == 2
    assert "unknown tsmc controller parameter 'bogus'" in capsys.readouterr().err
    assert main(["sim", "ch3_six_agents", "--sim-set", "dt", "--t-max", "1"]) == 2
    with pytest.raises(SystemExit):
        main(["sim", "ch3_six_agents", "--controller", "pid"])


def test_bench_ch3_rows_markdown_plots(tmp_path, capsys):
    js, md, figs = tmp_path / "rows.json", tmp_path / "t.md", tmp_path / "figs"
    rc = main(["bench", "ch3", "--case", "point", "--controller", "tsmc", "--controller", "smc", "--variant", "thesis",
               "--json", str(js), "--md", str(md), "--plot", str(figs), "--seed", "1"])
    assert rc == 0
    rows = json.loads(js.read_text())
    assert [(r["case"], r["controller"], r["variant"]) for r in rows] == [("point", "tsmc", "thesis"), ("point", "smc", "thesis")]
    for r in rows:
        assert {"case", "controller", "converged", "convergence_time_s", "rms_error_m", "peak_tilt_deg"} <= set(r)
    text = md.read_text()
    assert "| point | tsmc | thesis | yes |" in text and "t_conv thesis" in text
    assert {"point_tsmc_thesis.png", "point_smc_thesis.png", "point_thesis_errors.png"} <= {p.name for p in figs.iterdir()}
    assert "2 rows, 2 converged" in capsys.readouterr().out


def test_bench_bad_inputs(capsys):
    assert main(["bench", "nope"]) == 2
    assert "unknown bench suite 'nope'" in capsys.readouterr().err
    assert main(["bench", "ch3", "--case", "nope"]) == 2
    assert main(["bench", "ch3", "--case", "point", "--variant", "wild"]) == 2
    assert main(["bench", "ch3", "--case", "point", "--set", "eta"]) == 2
    assert set(bench_cmd.SUITES) >= {"ch3"}


def test_outcome_tracked_only_without_goals():
    """A converged run out of time on a still-moving reference: ``tracked`` (exit 0) when the scenario has no goal
    to reach (ch6_circle), ``timeout`` (exit 1) when it has one (e.g. ``--t-max 5`` on a planned GP case)."""
    from types import SimpleNamespace

    from server.commands.sim import OK_OUTCOMES, outcome

    res = SimpleNamespace(status="timeout", ok=True)
    agent = SimpleNamespace(goals=())
    assert outcome(res, SimpleNamespace(goals=[], agents=[agent])) == "tracked" in OK_OUTCOMES
    assert outcome(res, SimpleNamespace(goals=[(6.0, 0.0)], agents=[agent])) == "timeout" not in OK_OUTCOMES
    assert outcome(res, SimpleNamespace(goals=[], agents=[SimpleNamespace(goals=((1.0, 2.0),))])) == "timeout"
    assert outcome(SimpleNamespace(status="goal", ok=True), SimpleNamespace(goals=[(1, 1), (2, 2)], agents=[])) \
        == "goals reached"
    assert outcome(SimpleNamespace(status="stuck", ok=False), SimpleNamespace(goals=[], agents=[])) == "stuck"
