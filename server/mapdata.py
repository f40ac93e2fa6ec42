"""Map data on the wire (``tvf.grid/1``) and inline scenario requests built from a user's scenario file.

A scenario file on the client's machine may name a map file beside it (``world.map: my_map.yaml``, a ROS
map_server YAML + PGM).  The planner service never opens a path of the client's machine: the client sends
the scenario document inline (``PlanRequest.inline``) and the map's cells as a ``tvf.grid/1`` object in
``PlanRequest.maps`` under the same reference; the service builds the occupancy grid from those bytes
(:func:`decode_grid`), within its limits (``limits.max_request_bytes`` for the request,
``limits.max_grid_cells`` for the cells).

``tvf.grid/1``::

    {"schema": "tvf.grid/1", "resolution": 0.05, "origin": [x, y, yaw], "width": W, "height": H,
     "encoding": "zlib+base64", "data": "<base64 of zlib(int8 cells)>"}

``origin`` is map_server's: the lower-left corner of the lower-left cell [m, m, rad] (yaw kept, not applied);
the cells are ``H × W`` int8 values (0 free, 100 occupied, −1 unknown, 1..99 occupancy percent), row-major,
**row 0 = the bottom row** (y up), as :class:`maps.grid.OccupancyGrid` stores them.  ``encoding`` may also be
``base64`` (uncompressed).  A map_server map of a few hundred cells a side is a few kilobytes compressed.

References that do not resolve beside the scenario file (a bundled map such as ``arena5``, or a file in a
folder the service is configured with) are left as they are: the service resolves them itself.
"""
from __future__ import annotations

import base64
import binascii
import copy
import math
import zlib
from pathlib import Path

import numpy as np

__all__ = ["GRID_SCHEMA", "encode_grid", "decode_grid", "inline_scenario", "local_map_path"]

GRID_SCHEMA = "tvf.grid/1"
_KEYS = ("schema", "resolution", "origin", "width", "height", "encoding", "data")
ENCODINGS = ("zlib+base64", "base64")


def encode_grid(grid, *, compress: bool = True) -> dict:
    """``tvf.grid/1`` object of an :class:`maps.grid.OccupancyGrid`."""
    d = np.asarray(grid.data)
    rows, cols = d.shape
    raw = d.astype(np.int8).tobytes(order="C")
    res = float(grid.resolution)
    ox, oy = float(grid.origin[0]) - 0.5 * res, float(grid.origin[1]) - 0.5 * res
    body = zlib.compress(raw, 9) if compress else raw
    return {"schema": GRID_SCHEMA, "resolution": res, "origin": [ox, oy, float(grid.yaw)], "width": int(cols),
            "height": int(rows), "encoding": "zlib+base64" if compress else "base64",
            "data": base64.b64encode(body).decode("ascii")}


def decode_grid(obj, *, max_cells: int, path: str = "maps"):
    """:class:`maps.grid.OccupancyGrid` from a ``tvf.grid/1`` object; strict (unknown keys, types, sizes are
    :class:`server.errors.InvalidMessageError` naming ``path``); at most ``max_cells`` cells are decoded
    (:class:`server.errors.LimitExceededError` above; the decompression is bounded too)."""
    from maps.grid import OccupancyGrid

    from . import errors as E

    def bad(msg, sub=""):
        return E.InvalidMessageError(msg, path=f"{path}.{sub}" if sub else path)

    if not isinstance(obj, dict):
        raise bad(f"expected a {GRID_SCHEMA} object, got {type(obj).__name__}")
    unknown = sorted(set(obj) - set(_KEYS))
    if unknown:
        raise bad(f"unknown key(s) {', '.join(unknown)}; a {GRID_SCHEMA} object has {', '.join(_KEYS)}")
    missing = [k for k in _KEYS if k not in obj]
    if missing:
        raise bad(f"missing key(s) {', '.join(missing)}")
    if obj["schema"] != GRID_SCHEMA:
        raise bad(f"expected {GRID_SCHEMA!r}, got {obj['schema']!r}", "schema")

    def num(k, v):
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
            raise bad(f"expected a finite number, got {v!r}", k)
        return float(v)

    res = num("resolution", obj["resolution"])
    if res <= 0:
        raise bad(f"expected a positive number of metres per cell, got {res}", "resolution")
    o = obj["origin"]
    if not isinstance(o, list) or len(o) != 3:
        raise bad(f"expected [x, y, yaw], got {o!r}", "origin")
    origin = [num(f"origin[{i}]", v) for i, v in enumerate(o)]
    dims = []
    for k in ("width", "height"):
        v = obj[k]
        if isinstance(v, bool) or not isinstance(v, int) or v < 2:
            raise bad(f"expected an integer >= 2, got {v!r}", k)
        dims.append(v)
    w, h = dims
    if w * h > max_cells:
        raise E.LimitExceededError(f"{path}: {w} x {h} = {w * h} cells exceed limits.max_grid_cells = {max_cells}")
    enc = obj["encoding"]
    if enc not in ENCODINGS:
        raise bad(f"expected one of {', '.join(ENCODINGS)}, got {enc!r}", "encoding")
    if not isinstance(obj["data"], str):
        raise bad("expected a base64 string", "data")
    try:
        body = base64.b64decode(obj["data"].encode("ascii"), validate=True)
    except (binascii.Error, UnicodeEncodeError) as exc:
        raise bad(f"not valid base64 ({exc})", "data") from None
    n = w * h
    if enc == "zlib+base64":
        dec = zlib.decompressobj()
        try:
            raw = dec.decompress(body, n + 1)  # bounded: never more than one cell beyond the declared size
        except zlib.error as exc:
            raise bad(f"not valid zlib data ({exc})", "data") from None
        if dec.unconsumed_tail:
            raise bad(f"decompresses to more than width x height = {n} cells", "data")
    else:
        raw = body
    if len(raw) != n:
        raise bad(f"holds {len(raw)} cells, width x height = {n}", "data")
    cells = np.frombuffer(raw, dtype=np.int8).reshape(h, w)
    if np.any((cells < -1) | (cells > 100)):
        raise bad("cell values must be -1 (unknown) or 0..100", "data")
    return OccupancyGrid(data=cells, resolution=res, origin=(origin[0] + 0.5 * res, origin[1] + 0.5 * res),
                         yaw=origin[2])


def local_map_path(ref: str, scenario_file: Path) -> Path | None:
    """The file a scenario's ``world.map`` reference names beside the scenario file (or absolute), else None
    (a bundled or service-side map: left to the service)."""
    p = Path(ref).expanduser()
    cands = [p] if p.is_absolute() else [scenario_file.parent / p]
    if not str(ref).endswith((".yaml", ".yml")):
        cands += [c.with_name(c.name + ".yaml") for c in cands]
    for c in cands:
        if c.is_file():
            return c
    return None


def inline_scenario(path) -> tuple[dict, dict | None]:
    """``(inline document, maps)`` for a scenario file on this machine: the document as read (validated
    first with :func:`maps.scenario.load_scenario`, so a bad file fails here, naming the file), and for a
    ``world.map`` that names a file beside it the ``tvf.grid/1`` data under that reference (None when there
    is nothing to send)."""
    import yaml

    from maps import mapserver
    from maps.scenario import load_scenario

    path = Path(path)
    load_scenario(path)  # MapError (ScenarioError, CollisionError, MapFileNotFoundError) names the file
    doc = yaml.safe_load(path.read_text())
    doc = copy.deepcopy(doc)
    world = doc.get("world") if isinstance(doc, dict) else None
    maps = None
    if isinstance(world, dict) and isinstance(world.get("map"), str):
        mp = local_map_path(world["map"], path)
        if mp is not None:
            maps = {world["map"]: encode_grid(mapserver.read_map(mp).grid)}
    return doc, maps
