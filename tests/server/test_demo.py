"""`tvf demo --out DIR` end to end: router, planner service and one tracker per agent as separate
processes on loopback; the team reaches the goal of ch5_gp_case1 without collision; the files exist;
every child process has been reaped (none left, no zombies)."""
from __future__ import annotations

import json
import os
import signal
from pathlib import Path

import pytest


def _children_of(pid: int) -> list[int]:
    """Pids whose parent is ``pid`` (from /proc; zombies included — they keep their parent until reaped)."""
    out = []
    for d in os.listdir("/proc"):
        if not d.isdigit():
            continue
        try:
            with open(f"/proc/{d}/stat") as f:
                stat = f.read()
        except OSError:
            continue
        fields = stat[stat.rindex(")") + 2:].split()
        if int(fields[1]) == pid:
            out.append(int(d))
    return out


def _is_ours(pid: int, cmdline_part: str) -> bool:
    try:
        with open(f"/proc/{pid}/cmdline", "rb") as f:
            return cmdline_part.encode() in f.read()
    except OSError:
        return False


@pytest.mark.skipif(not os.path.isdir("/proc"), reason="needs /proc to check for left-over processes")
def test_demo_end_to_end(tmp_path, capsys):
    from server.cli import main

    before = set(_children_of(os.getpid()))
    out = tmp_path / "demo"
    saved = {sig: signal.getsignal(sig) for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        # ×4 (as tvf bench e2e): at ×10 four tracker processes fall seconds behind the team clock on two
        # loaded cores and the followers see stale neighbours, which the assertions below are not about
        rc = main(["demo", "--out", str(out), "--time-scale", "4"])
    finally:
        for sig, h in saved.items():
            signal.signal(sig, h)
    text = capsys.readouterr().out
    s = json.loads((out / "summary.json").read_text())
    assert rc == 0, (text, s)
    for k in ("reached", "collisions", "time_s", "plan_time_s", "min_clearance_m", "formation_rms_m"):
        assert k in s and s[k] is not None, k
    assert s["reached"] is True and s["collisions"] == 0 and s["scenario"] == "ch5_gp_case1"
    assert s["plan_status"] == "SUCCEEDED" and s["roles"] == {"r1": "L1", "r2": "L2", "r3": "F1", "r4": "F2"}
    assert s["min_clearance_m"] > 0 and 0 <= s["formation_rms_m"] < 0.3
    assert 30.0 < s["time_s"] < 90.0  # the plan lasts 45 s of team time; the scenario's sim.t_max is 90 s
    assert set(s["final_positions"]) == {"r1", "r2", "r3", "r4"}
    assert all(c == 0 for c in s["exit_codes"].values()), s["exit_codes"]  # every process ended on SIGTERM
    assert not s["logs_missing"]
    traj = json.loads((out / "trajectory.json").read_text())
    assert traj["schema"] == "tvf.trajectory/1" and set(traj["agents"]) == {"r1", "r2"}
    png = out / "paths.png"
    assert png.stat().st_size > 10_000 and png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    for a in ("r1", "r2", "r3", "r4"):
        assert (out / "logs" / f"{a}.json").is_file()
    assert "demo: plan SUCCEEDED" in text and "REACHED" in text
    # no child left: every pid the demo started is gone (reaped: not even a zombie), and this process has
    # no new children
    for name, pid in s["pids"].items():
        assert not _is_ours(pid, "server.cli"), f"{name} (pid {pid}) still exists"
    assert set(_children_of(os.getpid())) <= before
    if not before:
        with pytest.raises(ChildProcessError):
            os.waitpid(-1, os.WNOHANG)  # nothing to reap either


@pytest.mark.skipif(not os.path.isdir("/proc"), reason="needs /proc to check for left-over processes")
def test_demo_not_reached_exits_1_and_still_cleans_up(tmp_path, capsys):
    """A budget too short to arrive: exit 1, reached false, summary still written, every process reaped
    (also exercises --planner fake, --rate, --ros2, --no-plot, --quiet)."""
    from server.cli import main

    out = tmp_path / "short"
    saved = {sig: signal.getsignal(sig) for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        rc = main(["demo", "--out", str(out), "--planner", "fake", "--budget", "0.5", "--rate", "10", "--ros2",
                   "--no-plot", "--quiet"])
    finally:
        for sig, h in saved.items():
            signal.signal(sig, h)
    text = capsys.readouterr().out
    s = json.loads((out / "summary.json").read_text())
    assert rc == 1 and s["reached"] is False and s["time_s"] is None and s["plan_status"] == "SUCCEEDED"
    assert not (out / "paths.png").exists() and (out / "trajectory.json").is_file()
    assert "demo:" not in text and "NOT reached" in text  # --quiet: only the summary line
    for name, pid in s["pids"].items():
        assert not _is_ours(pid, "server.cli"), f"{name} (pid {pid}) still exists"


def test_demo_bad_scenario_is_a_usage_error(tmp_path, capsys):
    from server.cli import main

    assert main(["demo", "--out", str(tmp_path / "x"), "--scenario", "no_such_scenario"]) == 2
    assert not (Path(tmp_path) / "x" / "summary.json").exists()
