"""`tvf maps list|show` and the interim `tvf demo`: exit codes, output, figures, errors."""
import json

from server.cli import main


def test_maps_list_prints_every_bundled_scenario(capsys):
    from maps.scenario import list_scenarios

    assert main(["maps", "list"]) == 0
    out = capsys.readouterr().out
    for name in list_scenarios():
        assert name in out


def test_maps_show_draws_png(tmp_path, capsys):
    png = tmp_path / "s.png"
    assert main(["maps", "show", "ch5_gap", "--plot", str(png), "--sdf"]) == 0
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert "r1" in capsys.readouterr().out


def test_maps_show_unknown_name_is_usage_error(capsys):
    assert main(["maps", "show", "no_such_map"]) == 2
    assert "unknown scenario" in capsys.readouterr().err


def test_maps_show_bad_file_names_field(tmp_path, capsys):
    bad = tmp_path / "bad.yaml"
    bad.write_text("schema: tvf.scenario/1\nname: x\nworld: {bounds: [0, 0, 1]}\nteam: []\n")
    assert main(["maps", "show", str(bad)]) == 2
    err = capsys.readouterr().err
    assert "world.bounds" in err and "4 numbers" in err
