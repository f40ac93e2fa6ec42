"""The one CLI error path (issue 14): every command × every bad output → one line on stderr, the README's exit
code, no traceback, and (for paths that can be checked) no work done first."""
from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest

from server.cli import main

# (command, argv before the output flag, output flag, kind); a cheap run of each command
COMMANDS = [
    ("plan", ["plan", "ch5_gp_case1", "--set", "n_support=15"], "--out", "file"),
    ("plan", ["plan", "ch5_gp_case1", "--set", "n_support=15", "--out", "{tmp}/ok.json"], "--plot", "figure"),
    ("sim", ["sim", "ch3_six_agents", "--t-max", "0.2"], "--out", "file"),
    ("sim", ["sim", "ch3_six_agents", "--t-max", "0.2"], "--plot", "dir"),
    ("sim", ["sim", "ch3_six_agents", "--t-max", "0.2"], "--animate", "gif"),
    ("maps", ["maps", "show", "ch5_gap"], "--plot", "figure"),
    ("bench", ["bench", "ch3", "--case", "point", "--controller", "tsmc", "--variant", "thesis"], "--json", "file"),
    ("bench", ["bench", "ch3", "--case", "point", "--controller", "tsmc", "--variant", "thesis"], "--md", "file"),
    ("bench", ["bench", "ch3", "--case", "point", "--controller", "tsmc", "--variant", "thesis"], "--plot", "dir"),
]

# bad output cases checked before any work: name -> path template ({tmp} = a fresh folder, {file} = a file in it)
BAD_FILE = {
    "a folder": "{tmp}",
    "under a file": "{file}/out.json",
    "folder cannot be created": "/proc/no_such_dir/out.json",
    "unwritable folder": "/sys/tvf_out.json",
    "empty": "",
}
BAD_DIR = {
    "a file": "{file}",
    "under a file": "{file}/figs",
    "cannot be created": "/proc/no_such_dir/figs",
    "unwritable": "/sys/tvf_figs",
}
SUFFIX = {"figure": ".png", "gif": ".gif", "file": ".json"}


def _cases():
    for cmd, argv, flag, kind in COMMANDS:
        bad = BAD_DIR if kind == "dir" else BAD_FILE
        for name, tpl in bad.items():
            if kind != "dir" and tpl and not tpl.endswith(".json") and name != "a folder":
                continue
            if kind in ("figure", "gif") and tpl.endswith(".json"):
                tpl = tpl[:-5] + SUFFIX[kind]
            yield pytest.param(cmd, argv, flag, tpl, id=f"{cmd}{flag}-{name}")
        if kind in ("figure", "gif"):
            yield pytest.param(cmd, argv, flag, "{tmp}/out.txt", id=f"{cmd}{flag}-wrong suffix")


def _fill(items, tmp_path):
    f = tmp_path / "a_file"
    f.write_text("x")
    return [s.format(tmp=tmp_path, file=f) for s in items]


def _one_error_line(err: str, cmd: str) -> str:
    assert "Traceback" not in err, err
    lines = [ln for ln in err.splitlines() if ln.startswith(f"tvf {cmd}: error: ")]
    assert len(lines) == 1, err
    return lines[0]


@pytest.mark.parametrize("cmd, argv, flag, bad", list(_cases()))
def test_bad_output_is_one_line_exit_2_before_any_work(tmp_path, capsys, cmd, argv, flag, bad):
    args = _fill(argv + [flag, bad], tmp_path)
    assert main(args) == 2
    cap = capsys.readouterr()
    line = _one_error_line(cap.err, cmd)
    assert flag in line  # names the flag ...
    assert "choose" in line or "give" in line or "expected" in line  # ... and the fix
    # checked before the work: no progress line of planning / simulating / a suite, nothing on stdout
    assert "planning" not in cap.err and "simulating" not in cap.err and cap.out == ""


@pytest.mark.parametrize("argv, cmd", [
    (["plan", "ch5_gp_case1", "--set", "n_support=15", "--out", "/dev/full"], "plan"),
    (["sim", "ch3_six_agents", "--t-max", "0.2", "--out", "/dev/full"], "sim"),
    (["bench", "ch3", "--case", "point", "--controller", "tsmc", "--variant", "thesis", "--md", "/dev/full"], "bench"),
])
def test_disk_full_is_one_line_exit_2(capsys, argv, cmd):
    if not os.path.exists("/dev/full"):
        pytest.skip("no /dev/full")
    assert main(argv) == 2
    line = _one_error_line(capsys.readouterr().err, cmd)
    assert "No space left on device" in line and "free some space" in line


def test_missing_folders_are_created_by_every_command(tmp_path, capsys):
    assert main(["maps", "show", "ch5_gap", "--plot", str(tmp_path / "a" / "b" / "m.png")]) == 0
    assert (tmp_path / "a" / "b" / "m.png").stat().st_size > 1000
    assert main(["plan", "ch5_gp_case1", "--set", "n_support=15", "--out", str(tmp_path / "c" / "t.json"),
                 "--plot", str(tmp_path / "d" / "p.png")]) == 0
    assert json.loads((tmp_path / "c" / "t.json").read_text())["agents"]
    assert (tmp_path / "d" / "p.png").exists()
    err = capsys.readouterr().err
    assert f"wrote {tmp_path / 'c' / 't.json'}" in err and f"wrote {tmp_path / 'd' / 'p.png'}" in err


def test_unknown_flag_prints_the_subcommand_usage(capsys):
    with pytest.raises(SystemExit) as e:
        main(["maps", "list", "--bogus"])
    assert e.value.code == 2
    err = capsys.readouterr().err
    assert "usage: tvf maps list" in err and "unrecognized arguments: --bogus" in err
    with pytest.raises(SystemExit):
        main(["sim", "ch3_six_agents", "--nope"])
    assert "usage: tvf sim" in capsys.readouterr().err


def test_bad_option_values_exit_2(capsys):
    for argv in (["sim", "ch3_six_agents", "--t-max", "-1"], ["sim", "ch3_six_agents", "--frames", "1"],
                 ["sim", "ch3_six_agents", "--set", "eta"], ["plan", "ch5_gp_case1", "--out", "/tmp/x.json",
                                                              "--set", "n_support"]):
        assert main(argv) == 2
        _one_error_line(capsys.readouterr().err, argv[0])


def test_debug_shows_the_traceback_and_bugs_are_one_line_exit_1(capsys, monkeypatch):
    assert main(["--debug", "maps", "show", "no_such_scenario"]) == 2
    err = capsys.readouterr().err
    assert "Traceback" in err and "tvf maps: error: unknown scenario" in err
    import server.commands.maps as m

    def boom(args):
        raise TypeError("a bug")

    monkeypatch.setattr(m, "_list", boom)
    assert main(["maps", "list"]) == 1
    line = _one_error_line(capsys.readouterr().err, "maps")
    assert "internal error: TypeError: a bug" in line and "--debug" in line


def test_broken_pipe_is_quiet():
    code = "import sys; from server.cli import main; sys.exit(main())"
    p = subprocess.run(f"{sys.executable!s} -c '{code}' maps list | head -1", shell=True, capture_output=True,
                       text=True, timeout=120, executable="/bin/bash")
    assert p.stdout.count("\n") == 1 and "agents" in p.stdout
    assert p.stderr == ""


def test_map_yaml_missing_image_extra_key_and_yaw(tmp_path, capsys):
    (tmp_path / "m.yaml").write_text("image: gone.pgm\nmode: trinary\nresolution: 0.05\norigin: [0.0, 0.0, 0.3]\n"
                                     "negate: 0\noccupied_thresh: 0.65\nfree_thresh: 0.25\nmap_type: occupancy\n")
    (tmp_path / "s.yaml").write_text("schema: tvf.scenario/1\nname: t\ndescription: x\nworld: {map: m.yaml}\n"
                                     "team:\n  - {id: r1, type: burger, start: [0.1, 0.1, 0.0]}\n")
    assert main(["maps", "show", str(tmp_path / "s.yaml")]) == 2
    err = capsys.readouterr().err
    line = _one_error_line(err, "maps")
    assert "map image not found" in line and "gone.pgm" in line and "map file not found" not in line
    assert "warning:" in err and "map_type" in err and "yaw 0.3" in err


def test_huge_scenario_is_refused(tmp_path, capsys):
    big = tmp_path / "big.yaml"
    big.write_text("schema: tvf.scenario/1\ndescription: '" + "x" * (5 * 2 ** 20) + "'\n")
    assert main(["sim", str(big)]) == 2
    assert "MiB limit" in _one_error_line(capsys.readouterr().err, "sim")


def test_sim_stuck_run_says_who_where_and_why(capsys):
    assert main(["sim", "ch4_sim1", "--controller", "smc"]) == 1
    out = capsys.readouterr().out.splitlines()
    assert out[0].startswith("ch4_sim1 smc + novel APF: stuck at t = ")
    stuck = [ln for ln in out if ln.startswith("stuck: r1 at (")]
    assert len(stuck) == 1 and "from its target" in stuck[0] and "obstacle" in stuck[0]


def test_sim_pictures_ground_only_team(tmp_path, capsys):
    from PIL import Image

    gif = tmp_path / "g" / "run.gif"
    rc = main(["sim", "ch4_sim1", "--t-max", "2", "--plot", str(tmp_path / "figs"), "--animate", str(gif),
               "--frames", "3"])
    assert rc == 1  # 2 s do not reach the goal: timeout
    out, err = capsys.readouterr()
    assert out.splitlines()[0].startswith("ch4_sim1 tsmc + novel APF: timeout at t = 2.00 s")
    names = {p.name for p in (tmp_path / "figs").iterdir()}
    assert "ch4_sim1_tsmc_tilt.png" not in names  # no quadrotors: no roll/pitch figure
    assert {"ch4_sim1_tsmc_paths.png", "ch4_sim1_tsmc_summary.png"} <= names
    with Image.open(gif) as im:
        assert min(im.size) >= 600
    for f in names:
        assert f"wrote {tmp_path / 'figs' / f}" in err
    assert f"wrote {gif}" in err


@pytest.mark.parametrize("argv, flag", [
    (["request", "ch5_gp_case1", "--out", "{tmp}"], "--out"),
    (["track", "--agent", "r1", "--scenario", "ch5_gp_case1", "--log", "{file}/log.json"], "--log"),
    (["demo", "--out", "{file}"], "--out"),
])
def test_other_commands_outputs_are_checked_by_the_top_level(tmp_path, capsys, argv, flag):
    # server.cli.PREFLIGHT_OUTPUTS: checked before the command runs (no router, planner or tracker is started)
    assert main(_fill(argv, tmp_path)) == 2
    assert flag in _one_error_line(capsys.readouterr().err, argv[0])


def test_plan_refine_plot_draws_the_refined_trajectories(tmp_path, capsys, monkeypatch):
    import planner.plots as pp

    drawn = {}
    real = pp.draw_refined

    def spy(ax, refined, **kw):
        drawn.update(refined)
        labels_before = len(ax.get_lines())
        real(ax, refined, **kw)
        drawn["_lines"] = len(ax.get_lines()) - labels_before

    monkeypatch.setattr(pp, "draw_refined", spy)
    png = tmp_path / "p.png"
    rc = main(["plan", "ch5_gp_case1", "--set", "n_support=15", "--refine", "--out", str(tmp_path / "t.json"),
               "--plot", str(png)])
    assert rc in (0, 1) and png.stat().st_size > 1000
    assert {"r1", "r2"} <= set(drawn) and drawn["_lines"] >= 4  # two lines (edge + colour) per refined leader
    assert f"wrote {png}" in capsys.readouterr().err


# --------------------------------------------------------------------------- tvf track --start, tvf request checks
@pytest.mark.parametrize("argv, expect", [
    (["--start", "-50,1"], "(-50, 1) is outside the map of ch5_gp_case1"),
    (["--start=-50,1"], "(-50, 1) is outside the map of ch5_gp_case1"),
    (["--start", "-0.5,-1.5,0.3"], "(-0.5, -1.5) is outside the map"),
    (["--start", "3.5,1"], "r1 at (3.5, 1) would be inside an obstacle (0.20 m deep)"),  # wall x 3.3..3.7, y 0..2.4
    (["--start", "3.25,1"], "closer than its radius 0.105 m"),  # 0.05 m from the wall: the body overlaps it
    (["--start", "1,nan"], "--start expects X,Y[,YAW]: 2 or 3 finite numbers, got '1,nan'"),
    (["--start", "1,2,3,4"], "--start expects X,Y[,YAW]: 2 or 3 finite numbers"),
    (["--start", "1;2"], "--start expects X,Y[,YAW] numbers"),
])
def test_track_start_is_checked_against_the_map_before_connecting(capsys, argv, expect):
    # no router on port 9: a pose that passed the check would exit 3 (transport), not 2
    assert main(["track", "--agent", "r1", "--scenario", "ch5_gp_case1", *argv, "--connect", "tcp/127.0.0.1:9",
                 "--connect-timeout", "0.2"]) == 2
    line = _one_error_line(capsys.readouterr().err, "track")
    assert expect in line
    if "outside" in expect or "obstacle" in expect:
        assert "give a free pose, e.g. the scenario start 1.5,3.5" in line


def test_negative_flag_values_are_values():
    from server.cli import join_negative_values

    assert join_negative_values(["track", "--start", "-50,1", "--rate", "-1", "--x", "-a,b", "-1,2"]) == \
        ["track", "--start=-50,1", "--rate", "-1", "--x", "-a,b", "-1,2"]
    assert join_negative_values(["--odom-origin", "-1.5e-1,2,-0.3"]) == ["--odom-origin=-1.5e-1,2,-0.3"]


def test_track_start_in_free_space_passes_the_check(capsys):
    # the scenario's own start passes: the run then fails only on the missing router (exit 3)
    assert main(["track", "--agent", "r1", "--scenario", "ch5_gp_case1", "--start", "1.5,3.5",
                 "--connect", "tcp/127.0.0.1:9", "--connect-timeout", "0.2"]) == 3


@pytest.mark.parametrize("value", ["-1", "0", "nan", "inf"])
def test_request_timeout_must_be_positive_seconds(capsys, value):
    assert main(["request", "ch5_gp_case1", f"--timeout={value}", "--connect", "tcp/127.0.0.1:9"]) == 2
    line = _one_error_line(capsys.readouterr().err, "request")
    assert "--timeout: expected a positive number of seconds" in line
    assert main(["request", "ch5_gp_case1", "--planner-timeout", value, "--connect", "tcp/127.0.0.1:9"]) == 2
    assert "--planner-timeout" in _one_error_line(capsys.readouterr().err, "request")


def test_request_big_inline_file_is_refused_before_parsing(tmp_path, capsys, monkeypatch):
    big = tmp_path / "big.yaml"
    with open(big, "wb") as f:  # sparse: 50 MiB on disk in no time, and not YAML at all past the first line
        f.write(b"name: big\n")
        f.truncate(50 * 2**20)
    import maps.scenario

    def no_parse(*a, **k):
        raise AssertionError("parsed")

    monkeypatch.setattr(maps.scenario, "load_scenario", no_parse)
    assert main(["request", str(big), "--connect", "tcp/127.0.0.1:9"]) == 2
    line = _one_error_line(capsys.readouterr().err, "request")
    assert "50.0 MiB" in line and "REQUEST_TOO_LARGE" in line and "--by-path" in line
