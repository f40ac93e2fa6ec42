"""Progress of long CLI work (issue 14, server.commands.progress): a bar on a terminal, plain lines otherwise, on
stderr only; every command ends by listing the files it wrote."""
from __future__ import annotations

import io
import os
import select
import subprocess
import sys
import time
from pathlib import Path
from types import SimpleNamespace

import pytest

from server.cli import main
from server.commands import progress as P

ROOT = Path(__file__).resolve().parents[2]


class Tty(io.StringIO):
    def isatty(self):
        return True


@pytest.fixture(autouse=True)
def _auto_mode(monkeypatch):
    monkeypatch.delenv("TVF_PROGRESS", raising=False)


def test_mode_follows_the_terminal_and_the_environment(monkeypatch):
    assert P.mode(io.StringIO()) == "plain" and P.mode(Tty()) == "bar"
    monkeypatch.setenv("TVF_PROGRESS", "off")
    assert P.mode(Tty()) == "off"
    monkeypatch.setenv("TVF_PROGRESS", "bar")
    assert P.mode(io.StringIO()) == "bar"
    monkeypatch.setenv("TVF_PROGRESS", "nonsense")  # ignored: terminal detection
    assert P.mode(io.StringIO()) == "plain"


def test_plain_lines_start_tenths_and_done(monkeypatch):
    monkeypatch.setattr(P, "PLAIN_MIN_GAP_S", 0.0)
    s = io.StringIO()
    with P.task("simulating x", 1.0, unit="%", stream=s) as t:
        for i in range(101):
            t.update_to(i / 100)
    lines = s.getvalue().splitlines()
    assert lines[0] == "  simulating x …"
    assert lines[1:10] == [f"  simulating x: {10 * k}% ({lines[k].split('(')[1]}" for k in range(1, 10)]
    assert lines[-1].startswith("  simulating x: done in ") and len(lines) == 11
    assert "\r" not in s.getvalue()


def test_plain_lines_are_rate_limited(monkeypatch):
    monkeypatch.setattr(P, "PLAIN_MIN_GAP_S", 3600.0)  # quick work: only the start and done lines
    s = io.StringIO()
    with P.task("quick", 1.0, unit="%", stream=s) as t:
        for i in range(101):
            t.update_to(i / 100)
    assert len(s.getvalue().splitlines()) == 2


def test_bar_on_a_terminal_and_nothing_when_off(monkeypatch):
    s = Tty()
    with P.task("simulating x", 1.0, unit="%", stream=s) as t:
        t.update_to(0.5)
        t.update_to(1.0)
    text = s.getvalue()
    assert "\rsimulating x: 100%|" in text and text.endswith("\n")
    monkeypatch.setenv("TVF_PROGRESS", "off")
    quiet = Tty()
    with P.task("x", 1.0, unit="%", stream=quiet) as t:
        t.update_to(1.0)
    P.phase("hello", quiet)
    assert quiet.getvalue() == ""


def test_counter_without_total_and_failed_task():
    s = io.StringIO()
    with P.task("planning", None, stream=s) as t:
        for i in range(5):
            t.advance(note=f"error {i}")
    assert s.getvalue().splitlines()[-1].startswith("  planning: done in ")
    assert "(5 it, error 4)" in s.getvalue()
    s = io.StringIO()
    with pytest.raises(RuntimeError):
        with P.task("failing", 1.0, unit="%", stream=s) as t:
            raise RuntimeError("x")
    assert "done" not in s.getvalue()  # a failure is not "done"
    s = io.StringIO()
    with pytest.raises(RuntimeError):
        with P.fraction_callback("simulating", stream=s) as cb:
            cb(0.5)
            raise RuntimeError("x")
    assert s.getvalue() == "  simulating …\n"


def test_busy_is_silent_for_quick_work_and_reports_slow_work(monkeypatch):
    s = io.StringIO()
    with P.busy("quick", delay_s=5.0, stream=s):
        pass
    assert s.getvalue() == ""
    monkeypatch.setattr(P, "PLAIN_INTERVAL_S", 0.0)
    s = io.StringIO()
    with P.busy("slow", delay_s=0.0, stream=s) as b:
        end, i = time.monotonic() + 10.0, 0
        while time.monotonic() < end and "s, iteration" not in s.getvalue():  # the watcher wakes every 0.5 s
            b.note(f"iteration {i}")
            i += 1
            time.sleep(0.05)
        b.note("iteration last")
    lines = s.getvalue().splitlines()
    assert lines[0] == "  slow …" and lines[-1].startswith("  slow: done in ")
    assert "iteration last" in lines[-1]
    assert any("s, iteration" in ln for ln in lines[1:-1])


def test_suite_callback_one_line_per_case_and_done(monkeypatch):
    monkeypatch.setattr(P, "PLAIN_INTERVAL_S", 0.0)
    s = io.StringIO()
    cb = P.suite_progress(None, "ch3", stream=s)
    cb("a (1/2)", 0.0)
    cb("a (1/2)", 0.3)
    cb("b (2/2)", 0.5)
    cb("b (2/2)", 1.0)
    cb("late", 0.7)  # after the end: ignored
    lines = s.getvalue().splitlines()
    assert [ln.split(" (")[0] for ln in lines[1:3]] == ["  ch3: 0% a", "  ch3: 50% b"]
    assert lines[-1].startswith("  ch3: done in ") and len(lines) == 4
    mine = []
    assert P.suite_progress(lambda label, f: mine.append(label), "x")("z", 0.5) is None and mine == ["z"]


def _err_lines(err: str) -> list[str]:
    assert "Traceback" not in err, err
    return err.splitlines()


def test_sim_progress_phases_then_the_files_written(tmp_path, capsys):
    figs, gif, out = tmp_path / "figs", tmp_path / "a.gif", tmp_path / "run.json"
    assert main(["sim", "ch3_six_agents", "--t-max", "0.5", "--out", str(out), "--plot", str(figs),
                 "--animate", str(gif), "--frames", "3"]) == 1  # a 0.5 s run times out: exit 1
    lines = _err_lines(capsys.readouterr().err)
    starts = [ln for ln in lines if ln.endswith(" …")]
    assert starts == ["  simulating ch3_six_agents tsmc …", f"  rendering figures into {figs} …",
                      f"  rendering the animation {gif} (3 frames) …"]
    assert sum(1 for ln in lines if ": done in " in ln) == 3
    wrote = [ln[len("wrote "):] for ln in lines if ln.startswith("wrote ")]
    assert lines[-len(wrote):] == [f"wrote {w}" for w in wrote]  # the listing ends the output
    assert wrote[0] == str(out) and wrote[-1] == str(gif)
    assert {Path(w).name for w in wrote if Path(w).parent == figs} == {p.name for p in figs.iterdir()}
    assert all(Path(w).stat().st_size > 0 for w in wrote)


def test_plan_progress_names_the_scenario_and_the_result(tmp_path, capsys):
    out = tmp_path / "t.json"
    assert main(["plan", "ch5_gp_case1", "--set", "n_support=15", "--out", str(out)]) == 0
    lines = _err_lines(capsys.readouterr().err)
    assert lines[0] == "  planning ch5_gp_case1 (4 agents) …"
    done = [ln for ln in lines if ln.startswith("  planning ch5_gp_case1 (4 agents): done in ")]
    assert len(done) == 1 and "(SUCCEEDED, " in done[0] and " iterations)" in done[0]
    assert lines[-1] == f"wrote {out}"


def test_maps_show_progress_and_file(tmp_path, capsys):
    png = tmp_path / "m.png"
    assert main(["maps", "show", "ch5_gap", "--plot", str(png)]) == 0
    lines = _err_lines(capsys.readouterr().err)
    assert lines[0] == f"  drawing {png} …" and lines[1].startswith(f"  drawing {png}: done in ")
    assert lines[-1] == f"wrote {png}"


def test_bench_suite_plain_progress_per_case(capsys):
    assert main(["bench", "ch3", "--case", "point", "--controller", "tsmc", "--variant", "thesis"]) == 0
    lines = _err_lines(capsys.readouterr().err)
    assert lines[0] == "  ch3 …" and lines[1].startswith("  ch3: 0% point/tsmc/thesis (1/1)")
    assert lines[-1].startswith("  ch3: done in ")


def test_scenario_parsing_progress_for_a_big_file(tmp_path, capsys):
    from maps.scenario import scenario_path

    src = Path(scenario_path("ch5_gap")).read_text()
    big = tmp_path / "big.yaml"
    big.write_text(src + "\n" + "\n".join(f"# padding {i:08d} " + "x" * 60 for i in range(5000)) + "\n")
    assert big.stat().st_size > 256 * 1024
    assert main(["maps", "show", str(big)]) == 0
    lines = _err_lines(capsys.readouterr().err)
    assert lines[0] == f"  parsing {big} …" and lines[1].startswith(f"  parsing {big}: done in ")


def test_demo_lists_the_files_of_this_run(tmp_path):
    from server.commands.demo import files_written

    logs = tmp_path / "logs"
    logs.mkdir()
    old = logs / "old.log"
    old.write_text("a previous run")
    os.utime(old, (time.time() - 3600, time.time() - 3600))
    since = time.time()
    for name in ("summary.json", "trajectory.json"):
        (tmp_path / name).write_text("{}")
    (logs / "r1.json").write_text("{}")
    (logs / "router.log").write_text("")
    res = SimpleNamespace(files={"summary": str(tmp_path / "summary.json"),
                                 "trajectory": str(tmp_path / "trajectory.json"),
                                 "plot": str(tmp_path / "paths.png")})  # named but not written: not listed
    got = files_written(res, tmp_path, since)
    assert got == [tmp_path / "summary.json", tmp_path / "trajectory.json", logs / "r1.json", logs / "router.log"]


def test_a_real_terminal_gets_a_bar():
    """tvf sim with stderr on a pseudo-terminal: tqdm redraws one line in place (carriage returns, a bar)."""
    import fcntl
    import pty
    import struct
    import termios

    master, slave = pty.openpty()
    fcntl.ioctl(slave, termios.TIOCSWINSZ, struct.pack("HHHH", 24, 120, 0, 0))  # a new pty is 0 columns wide
    env = {k: v for k, v in os.environ.items() if k != "TVF_PROGRESS"}
    p = subprocess.Popen([sys.executable, "-m", "server.cli", "sim", "ch3_six_agents", "--t-max", "1"], cwd=ROOT,
                         stdout=subprocess.PIPE, stderr=slave, stdin=subprocess.DEVNULL, env=env)
    os.close(slave)
    chunks, end = [], time.monotonic() + 120
    try:
        while time.monotonic() < end:
            r, _, _ = select.select([master], [], [], 0.5)
            if r:
                try:
                    data = os.read(master, 65536)
                except OSError:  # the child closed the terminal
                    break
                if not data:
                    break
                chunks.append(data)
            elif p.poll() is not None:
                break
        p.wait(timeout=max(1.0, end - time.monotonic()))
    finally:
        if p.poll() is None:
            p.kill()
            p.wait(timeout=10)
        os.close(master)
        if p.stdout is not None:
            p.stdout.close()
    err = b"".join(chunks).decode("utf-8", "replace")
    assert p.returncode == 1, err  # a 1 s run times out
    assert "\rsimulating ch3_six_agents tsmc: 100%|" in err and "simulating ch3_six_agents tsmc …" not in err


def test_track_lists_its_run_log(router, tmp_path, capsys):
    log = tmp_path / "r1.json"
    assert main(["track", "--agent", "r1", "--scenario", "ch5_gp_case1", "--connect", router.endpoints[0],
                 "--lifetime", "0.5", "--log", str(log)]) == 0
    err = capsys.readouterr().err
    assert log.is_file() and err.splitlines()[-1] == f"wrote {log}"
