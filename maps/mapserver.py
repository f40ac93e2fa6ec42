"""ROS map_server maps: YAML metadata + PGM image, read and written with nav2's semantics.

Reading (nav2 ``map_io`` ``loadMapFromFile``)
----------------------------------------------
The YAML holds ``image`` (path, relative to the YAML's folder unless
absolute), ``resolution`` [m/pixel], ``origin`` ``[x, y, yaw]`` (the
lower-left corner of the lower-left pixel), ``negate`` (0/1), ``occupied_thresh``
and ``free_thresh`` (in [0, 1]) and optionally ``mode`` (``trinary``
(default), ``scale`` or ``raw``).  All keys but ``mode`` are required (as in
nav2).  Other keys (e.g. ``map_type``, which some nav2 / ROS 1 maps carry) are
ignored, as nav2 and ROS 1 do, with a :class:`MapWarning` naming them — map
YAMLs come from other tools; scenario files stay strict.  A non-zero origin
yaw is kept but not applied (as in nav2), also with a :class:`MapWarning`.

Limits (checked before parsing, :class:`~maps.errors.MapFormatError`): a map
YAML of at most :data:`MAX_YAML_BYTES`, an image file of at most
:data:`MAX_IMAGE_BYTES` and :data:`MAX_PIXELS` pixels (from its header).  For each pixel of value ``v`` (maxval
``M``, 255 for 8-bit images), ``shade = v / M`` and

* ``trinary``: ``p = 1 - shade`` (``p = shade`` when ``negate``);
  ``p > occupied_thresh`` → 100, ``p < free_thresh`` → 0, else -1 (unknown);
* ``scale``: the same thresholds, and in between
  ``rint(100·(p - free_thresh)/(occupied_thresh - free_thresh))`` — this is
  nav2's formula (ROS 1's map_server used ``99·…`` truncated).  nav2 marks a
  pixel unknown in scale mode only through a transparent alpha channel; PGM
  has none, so **a scale-mode PGM never reads as unknown**;
* ``raw``: ``round(255·shade)`` is the cell value when it is in 0..100, else
  -1 (so 255 → unknown); ``negate`` is ignored, as in nav2.

Image row 0 is the *top* of the map, so rows are flipped (our grids have
rows = y upward), and our :class:`~maps.grid.OccupancyGrid` ``origin`` is the
centre of cell (0, 0): ``grid.origin = yaml origin[:2] + 0.5·resolution``.
The yaw is kept on ``OccupancyGrid.yaw`` and written back; like nav2 we
ignore it geometrically.  Images: PGM P5 (binary, 8- or 16-bit) and P2
(ASCII); PPM P6/P3 are read too (channels averaged, as nav2 does for colour
images).  PNG (and so alpha) is not supported: convert such maps to PGM.

Writing (nav2 ``map_saver`` semantics, made lossless)
-----------------------------------------------------
The image is P5, 8-bit.  map_saver writes, for ``negate: 0``, free 254,
occupied 0 and unknown 205 in trinary mode (a cell is free if ``<=
round(100·free_thresh)``, occupied if ``>= round(100·occupied_thresh)``,
else unknown), intermediate grey levels in scale mode, and the value itself
(unknown 255) in raw mode.  We use those grey values whenever they read back
as the same cell under the written thresholds, and otherwise the grey level
closest to them that does: e.g. with ``free_thresh: 0.25`` map_saver's 205
would read back as *free* (p = 50/255 = 0.196), so unknown is written as 191
(the nearest grey that reads as unknown).  For scale mode every level 0..100
is written as the grey level that reads back as exactly that level when the
threshold band holds at least 100 grey levels (e.g. the defaults 0.25/0.65:
102 levels).  With ``negate: 1`` the grey values are mirrored (255 - v).
Hence trinary and raw files round-trip exactly (unknown stays -1; trinary
maps intermediate values to free/occupied/unknown as above), and scale
round-trips 0..100 exactly but, with no alpha in PGM, writes unknown as grey
205 (map_saver's value), which reads back as whatever that grey means under
the thresholds — keep unknown cells with ``mode="trinary"`` or ``"raw"``.
"""
from __future__ import annotations

import math
import os
import stat
import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import yaml

from .errors import MapPathForbiddenError, MapError, MapFileNotFoundError, MapFormatError, MapValueError
from .grid import OccupancyGrid

__all__ = ["MapServerMap", "MapWarning", "MODES", "MAX_YAML_BYTES", "MAX_IMAGE_BYTES", "MAX_PIXELS",
           "read_map", "read_grid", "write_map", "read_pgm", "write_pgm",
           "pixels_to_cells", "cells_to_pixels"]

MODES = ("trinary", "scale", "raw")
_REQUIRED = ("image", "resolution", "origin", "negate", "occupied_thresh", "free_thresh")
_KEYS = _REQUIRED + ("mode",)
_WS = b" \t\n\r\v\f"

MAX_YAML_BYTES = 1024 * 1024
"""[bytes] largest map YAML read (a real one is a few hundred bytes)."""
MAX_IMAGE_BYTES = 256 * 1024 * 1024
"""[bytes] largest map image file read."""
MAX_PIXELS = 50_000_000
"""[pixels] largest map image (width × height from the header), e.g. 7000 × 7000."""


class MapWarning(UserWarning):
    """A map_server YAML is read, but something in it is ignored (an unknown key, the origin yaw)."""


def _inside(path: Path, dirs) -> bool:
    return any(path == d or d in path.parents for d in dirs)


def read_bounded(path: Path, limit: int, what: str, *, confine=None, shown: str | None = None) -> bytes:
    """The bytes of a *regular* file of at most ``limit`` bytes, without ever blocking.

    Opened non-blocking, then checked with ``fstat``: a FIFO, a device
    (``/dev/zero``) or a directory is refused instead of read (a FIFO
    would block a reader forever, ``/dev/zero`` never ends); at most
    ``limit + 1`` bytes are read.  ``confine``: folders the file must lie
    in after resolving every link (then the final component is opened with
    ``O_NOFOLLOW`` so it cannot be swapped for a link after the check) —
    errors then name ``shown`` (the caller's relative reference), never a
    resolved path.
    """
    label = shown if shown is not None else str(path)
    flags = os.O_RDONLY | getattr(os, "O_NONBLOCK", 0)
    target = path
    if confine is not None:
        dirs = [Path(d).resolve() for d in confine]
        try:
            target = path.resolve(strict=True)
        except (FileNotFoundError, RuntimeError):
            raise MapFileNotFoundError(f"{what} not found: {label}") from None
        except OSError as exc:
            raise MapFileNotFoundError(f"cannot read {what} {label}: {exc.strerror or exc}") from None
        if not _inside(target, dirs):
            raise MapPathForbiddenError(f"{what} {label} lies outside the allowed map folders (links are "
                                        "followed); keep maps and their images inside them")
        flags |= getattr(os, "O_NOFOLLOW", 0)
    try:
        fd = os.open(target, flags)
    except FileNotFoundError:
        raise MapFileNotFoundError(f"{what} not found: {label}") from None
    except IsADirectoryError:
        raise MapFileNotFoundError(f"{what} path is a directory, not a file: {label}") from None
    except OSError as exc:
        raise MapFileNotFoundError(f"cannot read {what} {label}: {exc.strerror or exc}") from None
    try:
        st = os.fstat(fd)
        if stat.S_ISDIR(st.st_mode):
            raise MapFileNotFoundError(f"{what} path is a directory, not a file: {label}")
        if not stat.S_ISREG(st.st_mode):
            raise MapPathForbiddenError(f"{what} {label} is not a regular file (a FIFO, socket or device); "
                                        "give a map file")
        if st.st_size > limit:
            raise MapFormatError(f"{label}: {what} is {st.st_size / 2**20:.1f} MiB, over the "
                                 f"{limit / 2**20:.0f} MiB limit; is this the right file?")
        chunks, n = [], 0
        while n <= limit:
            try:
                b = os.read(fd, min(1 << 20, limit + 1 - n))
            except BlockingIOError:  # pragma: no cover - regular files do not block
                continue
            if not b:
                break
            chunks.append(b)
            n += len(b)
        if n > limit:
            raise MapFormatError(f"{label}: {what} grew over the {limit / 2**20:.0f} MiB limit while read")
        return b"".join(chunks)
    finally:
        os.close(fd)


def _check_size(path: Path, limit: int, what: str) -> None:
    try:
        size = path.stat().st_size
    except OSError:
        return  # the read reports it
    if size > limit:
        raise MapFormatError(f"{path}: {what} is {size / 2**20:.1f} MiB, over the {limit / 2**20:.0f} MiB limit; "
                             "is this the right file?")


@dataclass(frozen=True, kw_only=True)
class MapServerMap:
    """A map_server map: the occupancy grid plus every field of its YAML."""

    grid: OccupancyGrid
    """The cells (0 free, 100 occupied, -1 unknown, 1..99 scale levels), rows = y upward."""
    yaml_path: Path
    """The YAML file read or written."""
    image: str
    """The ``image`` entry as written in the YAML (relative to the YAML's folder unless absolute)."""
    image_path: Path
    """The image file that entry resolves to."""
    resolution: float
    """[m/pixel] edge length of one cell."""
    origin: tuple[float, float, float]
    """[m, m, rad] map_server origin: lower-left corner of the lower-left pixel, and yaw (kept, not applied)."""
    negate: int
    """0: white is free, black occupied; 1: the reverse (ignored in raw mode)."""
    occupied_thresh: float
    """[1] occupancy probability above which a pixel is occupied; in [0, 1], > free_thresh."""
    free_thresh: float
    """[1] occupancy probability below which a pixel is free; in [0, 1], < occupied_thresh."""
    mode: str = "trinary"
    """Pixel interpretation: trinary, scale or raw."""

    def __post_init__(self):
        _check_params(self.mode, self.negate, self.occupied_thresh, self.free_thresh)
        object.__setattr__(self, "yaml_path", Path(self.yaml_path))
        object.__setattr__(self, "image_path", Path(self.image_path))
        object.__setattr__(self, "origin", tuple(float(v) for v in self.origin))

    def to_yaml_dict(self) -> dict:
        """The YAML mapping (map_saver's key order)."""
        return {"image": self.image, "mode": self.mode, "resolution": self.resolution,
                "origin": list(self.origin), "negate": self.negate,
                "occupied_thresh": self.occupied_thresh, "free_thresh": self.free_thresh}


def _check_params(mode, negate, occupied_thresh, free_thresh, where: str = "") -> None:
    pre = f"{where}: " if where else ""
    if mode not in MODES:
        raise MapValueError(f"{pre}mode must be one of {', '.join(MODES)}, got {mode!r}")
    if isinstance(negate, bool) or negate not in (0, 1):
        raise MapValueError(f"{pre}negate must be 0 or 1, got {negate!r}")
    for name, v in (("occupied_thresh", occupied_thresh), ("free_thresh", free_thresh)):
        if not isinstance(v, (int, float)) or isinstance(v, bool) or not (0.0 <= v <= 1.0):
            raise MapValueError(f"{pre}{name} must be a number in [0, 1], got {v!r}")
    if not free_thresh < occupied_thresh:
        raise MapValueError(f"{pre}free_thresh ({free_thresh}) must be smaller than occupied_thresh ({occupied_thresh})")


# --------------------------------------------------------------------------- pixel semantics
def pixels_to_cells(shade, mode: str, negate: int, occupied_thresh: float, free_thresh: float) -> np.ndarray:
    """nav2's pixel -> cell rule on ``shade`` = pixel / maxval in [0, 1]: int16 cells (see module doc)."""
    shade = np.asarray(shade, dtype=float)
    if mode == "raw":
        v = np.round(shade * 255.0)
        return np.where((v >= 0) & (v <= 100), v, -1).astype(np.int16)
    p = shade if negate else 1.0 - shade
    if mode == "trinary":
        mid = np.full(p.shape, -1.0)
    elif mode == "scale":
        mid = np.rint((p - free_thresh) / (occupied_thresh - free_thresh) * 100.0)
    else:
        raise MapValueError(f"mode must be one of {', '.join(MODES)}, got {mode!r}")
    out = np.where(p > occupied_thresh, 100.0, np.where(p < free_thresh, 0.0, mid))
    return out.astype(np.int16)


def _pixel_table(mode: str, negate: int, occupied_thresh: float, free_thresh: float) -> np.ndarray:
    """(102,) uint8: the 8-bit grey value written for cell values -1, 0, ..., 100 (index value + 1)."""
    grey = np.arange(256)
    reads = pixels_to_cells(grey / 255.0, mode, negate, occupied_thresh, free_thresh)  # (256,)
    cells = np.arange(-1, 101)
    if mode == "raw":
        pref = np.where(cells < 0, 255, cells).astype(float)
        target = cells
    else:
        if mode == "trinary":  # map_saver's classification of cell values, then its three greys
            fi, oi = round(free_thresh * 100.0), round(occupied_thresh * 100.0)
            target = np.where(cells < 0, -1, np.where(cells <= fi, 0, np.where(cells >= oi, 100, -1)))
            pref = np.select([target == 0, target == 100], [254.0, 0.0], 205.0)
        else:  # scale: the grey whose p lies at level c of the band; 254 free, 0 occupied, 205 unknown
            target = cells
            p = free_thresh + cells / 100.0 * (occupied_thresh - free_thresh)
            pref = np.select([cells < 0, cells == 0, cells == 100], [205.0, 254.0, 0.0], 255.0 * (1.0 - p))
        if negate:
            pref = 255.0 - pref
    # for each cell value, the grey nearest to the preferred one among those that read back as the target
    match = reads[None, :] == target[:, None]  # (102, 256)
    cost = np.abs(grey[None, :] - pref[:, None]) + np.where(match, 0.0, 1e6)
    return np.argmin(cost, axis=1).astype(np.uint8)


def cells_to_pixels(cells, mode: str, negate: int, occupied_thresh: float, free_thresh: float) -> np.ndarray:
    """8-bit grey pixels for int cells -1..100 (map_saver's values, made to read back; see module doc)."""
    table = _pixel_table(mode, negate, occupied_thresh, free_thresh)
    c = np.asarray(cells)
    return table[c.astype(np.int64) + 1]


# --------------------------------------------------------------------------- PGM
def _fmt(path: Path, msg: str) -> MapFormatError:
    return MapFormatError(f"{path}: {msg}")


def read_pgm(path, *, confine=None, shown: str | None = None) -> tuple[np.ndarray, int]:
    """Read a PGM (P5/P2) or PPM (P6/P3, channels averaged) image: ((rows, cols) float array, maxval).

    Row 0 is the top of the image, as stored.  Raises MapFileNotFoundError /
    MapFormatError (naming the file and what is wrong); ``confine`` / ``shown``
    as :func:`read_bounded` (MapPathForbiddenError outside the folders).
    """
    path = Path(path)
    raw = read_bounded(path, MAX_IMAGE_BYTES, "map image", confine=confine, shown=shown)
    if shown is not None:
        path = Path(shown)  # format errors name the caller's reference too
    magic = raw[:2]
    if magic not in (b"P5", b"P2", b"P6", b"P3"):
        hint = " (PNG is not supported; convert it to PGM)" if raw[:4] == b"\x89PNG" else ""
        raise _fmt(path, f"not a PGM/PPM image: magic number {magic!r}, expected b'P5' or b'P2'{hint}")
    channels = 3 if magic in (b"P6", b"P3") else 1
    # header: magic, width, height, maxval as whitespace-separated tokens, '#' comments to end of line
    pos, tokens = 2, []
    while len(tokens) < 3:
        while pos < len(raw) and raw[pos] in _WS:
            pos += 1
        if pos < len(raw) and raw[pos:pos + 1] == b"#":
            nl = raw.find(b"\n", pos)
            pos = len(raw) if nl < 0 else nl + 1
            continue
        st = pos
        while pos < len(raw) and raw[pos] not in _WS and raw[pos:pos + 1] != b"#":
            pos += 1
        if st == pos:
            raise _fmt(path, "truncated header: expected width, height and maxval after the magic number")
        tokens.append(raw[st:pos])
    try:
        width, height, maxval = (int(t) for t in tokens)
    except ValueError:
        raise _fmt(path, f"bad header: width, height and maxval must be integers, got {[t.decode('latin-1') for t in tokens]}") from None
    if width < 1 or height < 1:
        raise _fmt(path, f"bad header: image size must be positive, got {width}x{height}")
    if not 1 <= maxval <= 65535:
        raise _fmt(path, f"bad header: maxval must be in 1..65535, got {maxval}")
    if width * height > MAX_PIXELS:
        raise _fmt(path, f"image is {width}x{height} pixels, over the limit of {MAX_PIXELS} pixels")
    n = width * height * channels
    if magic in (b"P5", b"P6"):
        if pos >= len(raw) or raw[pos] not in _WS:
            raise _fmt(path, "bad header: expected one whitespace character after maxval")
        body = raw[pos + 1:]
        dt = np.dtype(np.uint8) if maxval < 256 else np.dtype(">u2")
        need = n * dt.itemsize
        if len(body) < need:
            raise _fmt(path, f"size mismatch: header says {width}x{height} ({need} bytes of pixels), file has {len(body)}")
        if len(body) > need and body[need:].strip(_WS):
            raise _fmt(path, f"size mismatch: {len(body) - need} unexpected bytes after the {width}x{height} pixels")
        vals = np.frombuffer(body, dtype=dt, count=n).astype(np.int64)
    else:
        text = b"\n".join(line.split(b"#", 1)[0] for line in raw[pos:].split(b"\n"))
        parts = text.split()
        if len(parts) != n:
            raise _fmt(path, f"size mismatch: header says {width}x{height}x{channels} = {n} values, file has {len(parts)}")
        try:
            vals = np.array([int(t) for t in parts], dtype=np.int64)
        except ValueError:
            raise _fmt(path, "bad pixel data: ASCII PGM values must be integers") from None
    if vals.size and vals.max() > maxval:
        raise _fmt(path, f"bad pixel data: value {int(vals.max())} exceeds maxval {maxval}")
    img = vals.reshape(height, width, channels).mean(axis=2) if channels == 3 else vals.reshape(height, width)
    return img.astype(float), maxval


def write_pgm(path, pixels) -> None:
    """Write (rows, cols) 8-bit grey ``pixels`` (row 0 = top) as binary PGM (P5, maxval 255)."""
    a = np.asarray(pixels)
    if a.ndim != 2 or a.size == 0:
        raise MapValueError(f"PGM pixels must be a non-empty 2-D array, got shape {a.shape}")
    if a.dtype != np.uint8:
        if np.any((a < 0) | (a > 255)) or np.any(a != np.round(a)):
            raise MapValueError("PGM pixels must be integers in 0..255")
        a = a.astype(np.uint8)
    rows, cols = a.shape
    Path(path).write_bytes(b"P5\n%d %d\n255\n" % (cols, rows) + np.ascontiguousarray(a).tobytes())


# --------------------------------------------------------------------------- YAML
def _number(path: Path, key: str, v, expect: str) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float, str)):
        raise _fmt(path, f"field '{key}': expected {expect}, got {v!r}")
    try:
        f = float(v)  # yaml-cpp (nav2) also accepts e.g. 1e-3, which PyYAML leaves a string
    except ValueError:
        raise _fmt(path, f"field '{key}': expected {expect}, got {v!r}") from None
    if not math.isfinite(f):
        raise _fmt(path, f"field '{key}': expected {expect}, got {v!r}")
    return f


def _parse_yaml(path: Path, confine=None, shown: str | None = None) -> dict:
    raw = read_bounded(path, MAX_YAML_BYTES, "map YAML", confine=confine, shown=shown)
    if shown is not None:
        path = Path(shown)
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError:
        raise _fmt(path, "not a text (UTF-8) YAML file") from None
    try:
        doc = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        at = f" at line {mark.line + 1}, column {mark.column + 1}" if mark is not None else ""
        raise _fmt(path, f"malformed YAML{at}: {getattr(exc, 'problem', None) or exc}") from None
    except RecursionError:
        raise _fmt(path, "malformed YAML: nested too deeply") from None
    if not isinstance(doc, dict):
        raise _fmt(path, f"expected a YAML mapping with keys {', '.join(_REQUIRED)} (and optional mode), "
                         f"got {type(doc).__name__}")
    unknown = [k for k in doc if k not in _KEYS]
    if unknown:  # nav2 and ROS 1 ignore them (e.g. map_type): so do we, but say so
        warnings.warn(f"{path}: ignoring unknown key(s) {', '.join(map(repr, unknown))} (map_server reads only "
                      f"{', '.join(_KEYS)})", MapWarning, stacklevel=3)
    missing = [k for k in _REQUIRED if k not in doc]
    if missing:
        raise _fmt(path, f"missing key(s) {', '.join(map(repr, missing))} (required: {', '.join(_REQUIRED)})")
    return doc


def read_map(yaml_path, *, confine=None, shown: str | None = None) -> MapServerMap:
    """Read a map_server YAML and its image into a :class:`MapServerMap` (nav2 semantics, module doc).

    ``confine``: folders both the YAML and its image must lie in (after
    resolving links; a service passes its allowed map folders) — an
    absolute or ``../`` image entry that leaves them is
    :class:`~maps.errors.MapPathForbiddenError`, and messages then name
    ``shown`` (the request's reference) and the image entry as written,
    never a resolved path.  Every file must be a regular file (FIFOs and
    devices are refused, never read) within the size limits.
    """
    path = Path(yaml_path)
    label = shown if shown is not None else (str(path) if confine is None else path.name)
    doc = _parse_yaml(path, confine, label if confine is not None or shown is not None else None)
    if confine is not None or shown is not None:
        path_for_msgs = Path(label)
    else:
        path_for_msgs = path

    image = doc["image"]
    if not isinstance(image, str) or not image.strip():
        raise _fmt(path, f"field 'image': expected a non-empty file name, got {image!r}")
    image_path = Path(image) if os.path.isabs(image) else path.parent / image
    real_path, path = path, path_for_msgs  # messages name the reference; the result keeps the real path

    res = _number(path, "resolution", doc["resolution"], "a positive number of metres per pixel")
    if res <= 0:
        raise _fmt(path, f"field 'resolution': expected a positive number of metres per pixel, got {doc['resolution']!r}")

    origin = doc["origin"]
    if not isinstance(origin, (list, tuple)) or len(origin) != 3:
        raise _fmt(path, f"field 'origin': expected a list of 3 numbers [x, y, yaw], got {origin!r}")
    origin = tuple(_number(path, "origin", v, "a list of 3 finite numbers [x, y, yaw]") for v in origin)
    if origin[2] != 0.0:
        warnings.warn(f"{path}: origin yaw {origin[2]:g} rad is not applied (nav2 ignores it too): the map is used "
                      "unrotated", MapWarning, stacklevel=2)

    negate = doc["negate"]  # nav2 reads an int, falling back to a bool
    if isinstance(negate, bool):
        negate = int(negate)
    elif not (isinstance(negate, int) and negate in (0, 1)):
        raise _fmt(path, f"field 'negate': expected 0 or 1, got {negate!r}")

    occ = _number(path, "occupied_thresh", doc["occupied_thresh"], "a number in [0, 1]")
    free = _number(path, "free_thresh", doc["free_thresh"], "a number in [0, 1]")
    for key, v in (("occupied_thresh", occ), ("free_thresh", free)):
        if not 0.0 <= v <= 1.0:
            raise _fmt(path, f"field '{key}': expected a number in [0, 1], got {v}")
    if not free < occ:
        raise _fmt(path, f"fields 'free_thresh' ({free}) and 'occupied_thresh' ({occ}): free_thresh must be "
                         "smaller than occupied_thresh")

    mode = doc.get("mode", "trinary")
    if mode not in MODES:
        raise _fmt(path, f"field 'mode': expected one of {', '.join(MODES)}, got {mode!r}")

    shown_image = image if not os.path.isabs(image) else f"<absolute path>/{Path(image).name}"
    img_label = str(image_path) if confine is None else f"{shown_image!r} (the 'image' entry of {path_for_msgs})"
    if confine is None and not image_path.exists():
        raise MapFileNotFoundError(f"map image not found: {image_path} (the 'image' entry {image!r} of {path}); "
                                   "fix the entry (relative to the YAML's folder) or put the image there")
    img, maxval = read_pgm(image_path, confine=confine, shown=None if confine is None else img_label)
    if img.shape[0] < 2 or img.shape[1] < 2:
        raise _fmt(image_path, f"image is {img.shape[1]}x{img.shape[0]} pixels; a map needs at least 2x2")
    cells = pixels_to_cells(img / maxval, mode, negate, occ, free)[::-1]  # image row 0 = top
    grid = OccupancyGrid(data=cells, resolution=res,
                         origin=(origin[0] + 0.5 * res, origin[1] + 0.5 * res), yaw=origin[2])
    return MapServerMap(grid=grid, yaml_path=real_path, image=image, image_path=image_path, resolution=res,
                        origin=origin, negate=negate, occupied_thresh=occ, free_thresh=free, mode=mode)


def read_grid(yaml_path) -> OccupancyGrid:
    """Just the grid of :func:`read_map`."""
    return read_map(yaml_path).grid


def write_map(yaml_path, grid: OccupancyGrid, *, mode: str = "trinary", negate: int = 0,
              occupied_thresh: float = 0.65, free_thresh: float = 0.25, image: str | None = None) -> MapServerMap:
    """Write ``grid`` as a map_server YAML + P5 PGM (map_saver semantics, module doc); returns what was written.

    ``image``: the image file name stored in the YAML (relative to the YAML's
    folder unless absolute); default: the YAML's name with ``.pgm``.
    """
    if not isinstance(grid, OccupancyGrid):
        raise MapValueError(f"grid must be an OccupancyGrid, got {type(grid).__name__}")
    if isinstance(negate, bool):
        negate = int(negate)
    _check_params(mode, negate, occupied_thresh, free_thresh, where="write_map")
    occupied_thresh, free_thresh = float(occupied_thresh), float(free_thresh)
    path = Path(yaml_path)
    if image is None:
        image = path.with_suffix(".pgm").name
    if not isinstance(image, str) or not image.strip():
        raise MapValueError(f"write_map: image must be a non-empty file name, got {image!r}")
    image_path = Path(image) if os.path.isabs(image) else path.parent / image
    if image_path.resolve() == path.resolve():
        raise MapValueError(f"write_map: image {image!r} would overwrite the YAML file itself")
    res = float(grid.resolution)
    origin = (float(grid.origin[0] - 0.5 * res), float(grid.origin[1] - 0.5 * res), float(grid.yaw))
    pixels = cells_to_pixels(grid.data, mode, negate, occupied_thresh, free_thresh)[::-1]
    try:
        write_pgm(image_path, pixels)
        meta = MapServerMap(grid=grid, yaml_path=path, image=image, image_path=image_path, resolution=res,
                            origin=origin, negate=int(negate), occupied_thresh=occupied_thresh,
                            free_thresh=free_thresh, mode=mode)
        path.write_text(yaml.safe_dump(meta.to_yaml_dict(), sort_keys=False, default_flow_style=None),
                        encoding="utf-8")
    except FileNotFoundError as exc:
        raise MapFileNotFoundError(f"write_map: folder does not exist for {exc.filename}") from None
    except OSError as exc:
        raise MapError(f"write_map: cannot write {exc.filename}: {exc.strerror or exc}") from None
    return meta
