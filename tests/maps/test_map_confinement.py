"""Map files read by a service: confined to allowed folders, regular files only, messages without server paths."""
import os
import threading

import numpy as np
import pytest

from maps.errors import MapFileNotFoundError, MapPathForbiddenError
from maps.grid import OccupancyGrid
from maps.mapserver import read_map, write_map


@pytest.fixture
def layout(tmp_path):
    allowed = tmp_path / "allowed"
    allowed.mkdir()
    outside = tmp_path / "secret"
    outside.mkdir()
    grid = OccupancyGrid(data=np.zeros((4, 5), np.int16), resolution=0.1, origin=(0.05, 0.05))
    write_map(allowed / "ok.yaml", grid)
    write_map(outside / "other.yaml", grid)
    return allowed, outside


def _yaml_with_image(folder, name, image):
    text = (folder / "ok.yaml").read_text().replace("image: ok.pgm", f"image: {image}")
    (folder / name).write_text(text)
    return folder / name


def test_confined_map_reads_inside(layout):
    allowed, _ = layout
    m = read_map(allowed / "ok.yaml", confine=[allowed], shown="ok.yaml")
    assert m.grid.shape == (4, 5)


@pytest.mark.parametrize("image", ["ABS", "../secret/other.pgm"])
def test_image_leaving_the_folders_is_forbidden_and_not_named(layout, image):
    allowed, outside = layout
    image = str(outside / "other.pgm") if image == "ABS" else image
    y = _yaml_with_image(allowed, "leak.yaml", image)
    with pytest.raises(MapPathForbiddenError) as ei:
        read_map(y, confine=[allowed], shown="leak.yaml")
    msg = str(ei.value)
    assert "outside the allowed" in msg and str(allowed) not in msg and str(outside.resolve()) not in msg.replace(image, "")


def test_link_out_of_the_folder_is_forbidden(layout):
    allowed, outside = layout
    os.symlink(outside / "other.pgm", allowed / "link.pgm")
    y = _yaml_with_image(allowed, "link.yaml", "link.pgm")
    with pytest.raises(MapPathForbiddenError):
        read_map(y, confine=[allowed], shown="link.yaml")


def test_missing_image_does_not_reveal_paths(layout):
    allowed, _ = layout
    y = _yaml_with_image(allowed, "miss.yaml", "nothere.pgm")
    with pytest.raises(MapFileNotFoundError) as ei:
        read_map(y, confine=[allowed], shown="miss.yaml")
    assert "nothere.pgm" in str(ei.value) and str(allowed) not in str(ei.value)


def test_fifo_image_is_refused_without_blocking(layout):
    """A FIFO as image would block a reader forever; it is refused at once (the test has a 5 s watchdog)."""
    allowed, _ = layout
    os.mkfifo(allowed / "pipe.pgm")
    y = _yaml_with_image(allowed, "fifo.yaml", "pipe.pgm")
    out = {}

    def run():
        try:
            read_map(y)
        except Exception as exc:  # noqa: BLE001 - the test inspects it below
            out["exc"] = exc

    t = threading.Thread(target=run, daemon=True)
    t.start()
    t.join(5.0)
    assert not t.is_alive(), "reading a FIFO blocked"
    assert isinstance(out.get("exc"), MapPathForbiddenError) and "not a regular file" in str(out["exc"])


def test_device_image_is_refused(layout):
    allowed, _ = layout
    y = _yaml_with_image(allowed, "dev.yaml", "/dev/zero")
    with pytest.raises(MapPathForbiddenError, match="not a regular file"):
        read_map(y)
    with pytest.raises(MapPathForbiddenError, match="outside the allowed"):
        read_map(y, confine=[allowed], shown="dev.yaml")
