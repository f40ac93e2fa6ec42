"""ROS map_server YAML + PGM (maps.mapserver): nav2 read semantics, map_saver writing, round trips, bad input."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from maps import MapError, MapFileNotFoundError, MapFormatError, MapValueError, OccupancyGrid
from maps.mapserver import (MODES, MapServerMap, cells_to_pixels, pixels_to_cells, read_grid, read_map, read_pgm,
                            write_map, write_pgm)
from tests.tolerances import EXACT

YAML = """image: {image}
resolution: {res}
origin: [{ox}, {oy}, {yaw}]
negate: {negate}
occupied_thresh: {occ}
free_thresh: {free}
{mode}"""


def make_map(folder: Path, pixels, *, name="m", negate=0, occ=0.65, free=0.196, mode=None, res=0.05,
             origin=(-1.0, 2.0, 0.0), image=None, pgm=True) -> Path:
    """Write a hand-made PGM (P5, row 0 = top) and its YAML; returns the YAML path."""
    image = image or f"{name}.pgm"
    if pgm:
        write_pgm(folder / image, np.asarray(pixels, np.uint8))
    y = folder / f"{name}.yaml"
    y.write_text(YAML.format(image=image, res=res, ox=origin[0], oy=origin[1], yaw=origin[2], negate=negate,
                             occ=occ, free=free, mode=f"mode: {mode}\n" if mode else ""))
    return y


# --------------------------------------------------------------------------- nav2 read semantics
def test_trinary_thresholds_orientation_and_origin(tmp_path):
    # top row: black (occupied), grey 205 (unknown with free 0.196), white 254 (free)
    px = [[0, 205, 254],
          [254, 254, 0]]
    m = read_map(make_map(tmp_path, px))
    assert isinstance(m, MapServerMap) and m.mode == "trinary"
    # image row 0 is the top of the map -> last grid row
    np.testing.assert_array_equal(m.grid.data, [[0, 0, 100], [100, -1, 0]])
    # origin: lower-left corner of the lower-left pixel -> centre of cell (0, 0)
    np.testing.assert_allclose(m.grid.origin, [-1.0 + 0.025, 2.0 + 0.025], atol=EXACT)
    assert m.grid.resolution == 0.05 and m.origin == (-1.0, 2.0, 0.0)
    # world position of the top-left pixel's centre
    np.testing.assert_allclose(m.grid.cell_to_world([[1, 0]])[0], [-0.975, 2.075], atol=EXACT)


def test_trinary_thresholds_are_strict(tmp_path):
    # occupied only if p > occ, free only if p < free (nav2); at equality: unknown.  negate=1 makes
    # p = v/255, which equals the decimal thresholds exactly for v = 204 (0.8) and v = 51 (0.2)
    px = [204, 51, 205, 50]
    m = read_map(make_map(tmp_path, [px, px], negate=1, occ=0.8, free=0.2))
    np.testing.assert_array_equal(m.grid.data[0], [-1, -1, 100, 0])


def test_negate_inverts_grey(tmp_path):
    px = [[0, 255], [255, 0]]
    a = read_map(make_map(tmp_path, px, name="a", negate=0)).grid.data
    b = read_map(make_map(tmp_path, px, name="b", negate=1)).grid.data
    np.testing.assert_array_equal(a, [[0, 100], [100, 0]])
    np.testing.assert_array_equal(b, 100 - a)


def test_scale_mode_formula(tmp_path):
    # p in [free, occ] -> rint(100 (p - free)/(occ - free)) (nav2), outside -> 0 / 100
    v = np.array([255, 0, 128, 153, 102, 200])
    m = read_map(make_map(tmp_path, [v, v], mode="scale", occ=0.65, free=0.25))
    p = (255 - v) / 255
    expect = np.where(p > 0.65, 100, np.where(p < 0.25, 0, np.rint((p - 0.25) / 0.4 * 100)))
    np.testing.assert_array_equal(m.grid.data[0], expect)
    assert set(m.grid.data[0]) >= {0, 100} and 0 < m.grid.data[0][2] < 100


def test_raw_mode_values_direct_and_ignores_negate(tmp_path):
    v = np.array([0, 1, 50, 100, 101, 254, 255])
    for neg in (0, 1):
        m = read_map(make_map(tmp_path, [v, v], name=f"r{neg}", mode="raw", negate=neg))
        np.testing.assert_array_equal(m.grid.data[0], [0, 1, 50, 100, -1, -1, -1])


def test_pixels_to_cells_matches_formulas_on_all_grey_levels():
    g = np.arange(256) / 255
    t = pixels_to_cells(g, "trinary", 0, 0.65, 0.25)
    p = 1 - g
    np.testing.assert_array_equal(t, np.where(p > 0.65, 100, np.where(p < 0.25, 0, -1)))


def test_image_path_relative_to_yaml_folder_and_absolute(tmp_path, monkeypatch):
    sub = tmp_path / "maps"
    sub.mkdir()
    (sub / "img").mkdir()
    write_pgm(sub / "img" / "x.pgm", np.full((3, 4), 254, np.uint8))
    y = make_map(sub, None, image="img/x.pgm", pgm=False)
    monkeypatch.chdir(tmp_path)  # cwd is not the yaml's folder
    m = read_map(Path("maps") / y.name)
    assert m.image == "img/x.pgm" and m.image_path == Path("maps") / "img" / "x.pgm"
    assert m.grid.shape == (3, 4) and np.all(m.grid.data == 0)
    y2 = make_map(sub, None, name="abs", image=str((sub / "img" / "x.pgm").resolve()), pgm=False)
    assert read_grid(y2).shape == (3, 4)


def test_ascii_p2_16bit_and_ppm_images(tmp_path):
    (tmp_path / "a.pgm").write_text("P2\n# a comment\n3 2\n# another\n255\n0 205 254\n254 # inline\n 254 0\n")
    a = read_map(make_map(tmp_path, None, name="a", pgm=False)).grid.data
    np.testing.assert_array_equal(a, [[0, 0, 100], [100, -1, 0]])
    px16 = np.array([[0, 52685, 65278], [65278, 65278, 0]], ">u2")  # 205·257, 254·257
    (tmp_path / "b.pgm").write_bytes(b"P5 3 2 65535\n" + px16.tobytes())
    b = read_map(make_map(tmp_path, None, name="b", pgm=False)).grid.data
    np.testing.assert_array_equal(b, a)
    rgb = np.array([[[0, 0, 0], [205, 205, 205], [254, 254, 254]],
                    [[254, 254, 254], [255, 250, 253], [0, 0, 0]]], np.uint8)
    (tmp_path / "c.ppm").write_bytes(b"P6\n3 2\n255\n" + rgb.tobytes())
    c = read_map(make_map(tmp_path, None, name="c", image="c.ppm", pgm=False)).grid.data
    np.testing.assert_array_equal(c, a)  # channels averaged, as nav2 does


# --------------------------------------------------------------------------- round trips
@pytest.fixture
def mixed_grid(rng) -> OccupancyGrid:
    return OccupancyGrid(data=rng.choice([-1, 0, 100], size=(13, 17)), resolution=0.05, origin=(-3.2, 1.7), yaw=0.4)


@pytest.mark.parametrize("negate", [0, 1])
@pytest.mark.parametrize("thresh", [(0.65, 0.25), (0.65, 0.196), (0.9, 0.1)])
def test_trinary_round_trip_keeps_unknown(tmp_path, mixed_grid, negate, thresh):
    m = write_map(tmp_path / "t.yaml", mixed_grid, negate=negate, occupied_thresh=thresh[0], free_thresh=thresh[1])
    r = read_map(tmp_path / "t.yaml")
    np.testing.assert_array_equal(r.grid.data, mixed_grid.data)
    np.testing.assert_allclose(r.grid.origin, mixed_grid.origin, atol=EXACT)
    assert r.grid.yaw == pytest.approx(0.4, abs=EXACT) and r.grid.resolution == mixed_grid.resolution
    assert (r.negate, r.occupied_thresh, r.free_thresh, r.mode) == (negate, *thresh, "trinary")
    assert m.image == "t.pgm" and r.origin == pytest.approx(m.origin, abs=EXACT)


def test_trinary_written_with_map_saver_grey_values(tmp_path, mixed_grid):
    write_map(tmp_path / "t.yaml", mixed_grid, free_thresh=0.196)
    img, maxval = read_pgm(tmp_path / "t.pgm")
    assert maxval == 255
    np.testing.assert_array_equal(img[::-1], np.select([mixed_grid.data == 0, mixed_grid.data == 100], [254, 0], 205))
    assert (tmp_path / "t.pgm").read_bytes().startswith(b"P5")
    # with free_thresh 0.25, 205 would read back as free: unknown is written as the nearest grey that reads unknown
    assert cells_to_pixels(np.array([-1]), "trinary", 0, 0.65, 0.25)[0] == 191
    assert pixels_to_cells(np.array([191 / 255]), "trinary", 0, 0.65, 0.25)[0] == -1


def test_trinary_write_thresholds_intermediate_values(tmp_path):
    d = np.array([[0, 10, 25, 26, 50, 64, 65, 99, 100, -1]] * 2)
    g = OccupancyGrid(data=d, resolution=0.1, origin=(0, 0))
    write_map(tmp_path / "t.yaml", g)  # map_saver: <= 25 free, >= 65 occupied, else unknown
    np.testing.assert_array_equal(read_grid(tmp_path / "t.yaml").data[0], [0, 0, 0, -1, -1, -1, 100, 100, 100, -1])


@pytest.mark.parametrize("negate", [0, 1])
def test_scale_round_trip_all_levels(tmp_path, negate):
    d = np.arange(102).reshape(6, 17) - 1  # -1..100
    g = OccupancyGrid(data=d, resolution=0.1, origin=(0.0, 0.0))
    write_map(tmp_path / "s.yaml", g, mode="scale", negate=negate)
    r = read_map(tmp_path / "s.yaml")
    assert r.mode == "scale"
    known = d >= 0
    np.testing.assert_array_equal(r.grid.data[known], d[known])
    # documented limit: PGM has no alpha, so unknown is written as grey 205 (map_saver), which reads as free here
    assert np.all(r.grid.data[~known] == 0)


@pytest.mark.parametrize("negate", [0, 1])
def test_raw_round_trip(tmp_path, negate):
    d = np.arange(102).reshape(6, 17) - 1
    g = OccupancyGrid(data=d, resolution=0.1, origin=(0.0, 0.0))
    write_map(tmp_path / "r.yaml", g, mode="raw", negate=negate)
    img, _ = read_pgm(tmp_path / "r.pgm")
    np.testing.assert_array_equal(img[::-1], np.where(d < 0, 255, d))  # value itself, unknown 255
    np.testing.assert_array_equal(read_grid(tmp_path / "r.yaml").data, d)


def test_written_yaml_has_every_field(tmp_path, mixed_grid):
    import yaml
    (tmp_path / "pix").mkdir()
    write_map(tmp_path / "w.yaml", mixed_grid, image="pix/w_img.pgm")
    doc = yaml.safe_load((tmp_path / "w.yaml").read_text())
    assert list(doc) == ["image", "mode", "resolution", "origin", "negate", "occupied_thresh", "free_thresh"]
    assert doc["image"] == "pix/w_img.pgm" and (tmp_path / "pix" / "w_img.pgm").exists()
    assert doc["origin"] == pytest.approx([-3.225, 1.675, 0.4], abs=EXACT)
    assert doc["negate"] == 0 and doc["mode"] == "trinary"
    assert doc["occupied_thresh"] == 0.65 and doc["free_thresh"] == 0.25


# --------------------------------------------------------------------------- bad input: one test per class
def test_missing_yaml_names_the_path(tmp_path):
    with pytest.raises(MapFileNotFoundError, match="nope.yaml"):
        read_map(tmp_path / "nope.yaml")
    with pytest.raises(FileNotFoundError):  # also the built-in
        read_map(tmp_path / "nope.yaml")


def test_missing_image_names_the_path(tmp_path):
    y = make_map(tmp_path, None, image="gone.pgm", pgm=False)
    with pytest.raises(MapFileNotFoundError, match="gone.pgm"):
        read_map(y)


def test_malformed_yaml(tmp_path):
    y = tmp_path / "bad.yaml"
    y.write_text("image: [unclosed\nresolution: 0.05\n")
    with pytest.raises(MapFormatError, match="bad.yaml.*malformed YAML"):
        read_map(y)
    y.write_text("- just\n- a list\n")
    with pytest.raises(MapFormatError, match="mapping"):
        read_map(y)


def test_missing_key(tmp_path):
    y = make_map(tmp_path, [[0, 0], [0, 0]])
    y.write_text("\n".join(l for l in y.read_text().splitlines() if not l.startswith("free_thresh")))
    with pytest.raises(MapFormatError, match="missing key.*free_thresh"):
        read_map(y)


def test_unknown_key_is_ignored_with_a_warning(tmp_path):
    # nav2 and ROS 1 ignore extra keys (nav2's own maps carry e.g. map_type): warn and read the map
    from maps.mapserver import MapWarning

    y = make_map(tmp_path, [[0, 0], [0, 0]])
    y.write_text(y.read_text() + "colour: red\nmap_type: occupancy\n")
    with pytest.warns(MapWarning, match="unknown key.*colour.*map_type"):
        m = read_map(y)
    assert m.grid.shape == (2, 2)


def test_origin_yaw_is_kept_with_a_warning(tmp_path):
    from maps.mapserver import MapWarning

    y = make_map(tmp_path, [[0, 0], [0, 0]], origin=(0.0, 0.0, 0.5))
    with pytest.warns(MapWarning, match="yaw 0.5 rad is not applied"):
        assert read_map(y).origin[2] == 0.5


def test_missing_image_message_names_image_and_yaml(tmp_path):
    y = make_map(tmp_path, None, image="gone.pgm", pgm=False)
    with pytest.raises(MapFileNotFoundError) as e:
        read_map(y)
    assert "map image not found" in str(e.value) and "gone.pgm" in str(e.value) and str(y) in str(e.value)


@pytest.mark.parametrize("field, value, match", [
    ("resolution", "-0.05", "resolution"),
    ("resolution", "fast", "resolution"),
    ("origin", "[1.0, 2.0]", "origin.*3 numbers"),
    ("origin", "[1.0, .nan, 0.0]", "origin"),
    ("negate", "2", "negate.*0 or 1"),
    ("mode", "ternary", "mode.*trinary"),
    ("image", "''", "image"),
    ("occupied_thresh", "1.5", "occupied_thresh.*\\[0, 1\\]"),
    ("free_thresh", "-0.1", "free_thresh.*\\[0, 1\\]"),
    ("free_thresh", "0.7", "smaller than occupied_thresh"),
])
def test_bad_values_name_field_and_expectation(tmp_path, field, value, match):
    y = make_map(tmp_path, [[0, 0], [0, 0]], mode="trinary")
    lines = [f"{field}: {value}" if l.startswith(field + ":") else l for l in y.read_text().splitlines()]
    y.write_text("\n".join(lines) + "\n")
    with pytest.raises(MapFormatError, match=match) as e:
        read_map(y)
    assert str(y) in str(e.value)


def test_numbers_in_exponent_form_are_accepted(tmp_path):
    y = make_map(tmp_path, [[0, 0], [0, 0]])
    y.write_text(y.read_text().replace("resolution: 0.05", "resolution: 5e-2"))  # PyYAML reads a string
    assert read_map(y).resolution == 0.05


@pytest.mark.parametrize("content, match", [
    (b"\x89PNG\r\n\x1a\n", "PNG is not supported"),
    (b"P4\n2 2\n", "magic number"),
    (b"P5\n2", "truncated header"),
    (b"P5\n2 x\n255\n", "integers"),
    (b"P5\n2 2\n0\n", "maxval"),
    (b"P5\n2 2\n255\n\x00\x00\x00", "size mismatch"),
    (b"P5\n2 2\n255\n\x00\x00\x00\x00\x00junk", "size mismatch"),
    (b"P2\n2 2\n255\n0 0 0\n", "size mismatch"),
    (b"P2\n2 2\n100\n0 0 0 101\n", "exceeds maxval"),
    (b"P5\n1 1\n255\n\x00", "at least 2x2"),
])
def test_bad_pgm(tmp_path, content, match):
    (tmp_path / "m.pgm").write_bytes(content)
    y = make_map(tmp_path, None, pgm=False)
    with pytest.raises(MapFormatError, match=match) as e:
        read_map(y)
    assert "m.pgm" in str(e.value)


def test_pgm_trailing_whitespace_is_fine(tmp_path):
    (tmp_path / "m.pgm").write_bytes(b"P5\n2 2\n255\n\x00\xfe\xfe\x00\n")
    np.testing.assert_array_equal(read_grid(make_map(tmp_path, None, pgm=False)).data, [[0, 100], [100, 0]])


@pytest.mark.parametrize("kw", [
    {"occupied_thresh": 1.2}, {"free_thresh": -0.01}, {"free_thresh": 0.7}, {"free_thresh": 0.65},
    {"mode": "probabilistic"}, {"negate": 2}, {"image": ""},
])
def test_write_map_rejects_bad_parameters(tmp_path, mixed_grid, kw):
    with pytest.raises(MapValueError):
        write_map(tmp_path / "w.yaml", mixed_grid, **kw)
    assert not (tmp_path / "w.yaml").exists()


def test_write_map_errors(tmp_path, mixed_grid):
    with pytest.raises(MapValueError):
        write_map(tmp_path / "w.yaml", np.zeros((3, 3)))
    with pytest.raises(MapValueError, match="overwrite"):
        write_map(tmp_path / "w.yaml", mixed_grid, image="w.yaml")
    with pytest.raises(MapError, match="missing_dir"):
        write_map(tmp_path / "missing_dir" / "w.yaml", mixed_grid)


def test_modes_constant():
    assert MODES == ("trinary", "scale", "raw")
