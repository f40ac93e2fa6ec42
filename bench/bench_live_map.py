"""Benchmark of maps.live_map (issue 16): scan integration and the incremental SDF vs a full rebuild.

Scenes: an empty 10 m x 10 m map at 0.05 m (201 x 201 cells) and the bundled map_server maps.  For each,
robots stand at random free poses with a 0.5 m box (not in the static map) 1.0-2.5 m ahead; the LDS-01
LiDAR (360 beams, 3.5 m) sees it through maps.raycast.  Per sample: one scan is integrated (timed:
``integrate_scan``), then ``sdf()`` updates the field (timed: incremental) — the windows are the changed
tiles dilated by influence_m (1 m) plus a 1 m context frame.  The full rebuild is
``SignedDistanceField.from_cells`` of the same live occupancy.  Medians; shared 2-core machine.
``python -m bench.bench_live_map`` prints the table with machine and date.
"""
from __future__ import annotations

import datetime as _dt
import statistics
import time
from pathlib import Path

import numpy as np

from bench.timing import fmt_time, md_table
from maps import Rectangle, SignedDistanceField, World
from maps.live_map import LiveMap
from maps.mapserver import read_map
from maps.raycast import LidarSpec, scan

SPEC = LidarSpec()
MAPS = Path(__file__).resolve().parent.parent / "maps" / "data" / "maps"


def _scenes():
    yield "empty 10 m x 10 m, 0.05 m", World(bounds=(0.0, 0.0, 10.0, 10.0)), 0.05
    for yaml in sorted(MAPS.glob("*.yaml")):
        g = read_map(yaml).grid
        yield f"{yaml.name} ({g.shape[1]} x {g.shape[0]}, {g.resolution} m)", World(bounds=g.extent, grid=g), None


def _measure(world: World, res, influence_m: float = 1.0, n: int = 30, seed: int = 0) -> dict:
    rng = np.random.default_rng(seed)
    lm = LiveMap.from_world(world, res, influence_m=influence_m)
    t0 = time.perf_counter()
    lm.sdf()
    first = time.perf_counter() - t0
    free = np.argwhere(lm.sdf().values > min(0.6, 0.9 * influence_m))  # poses clear of the static map
    t_scan, t_inc, tiles, cells, full = [], [], [], [], []
    t = 0.0
    while len(t_inc) < n:
        r, c = free[rng.integers(len(free))]
        x, y = lm.origin + np.array([c, r]) * lm.resolution
        yaw = rng.uniform(-np.pi, np.pi)
        d = rng.uniform(1.0, 2.5)
        box = Rectangle(center=(x + d * np.cos(yaw), y + d * np.sin(yaw)), size=(0.5, 0.5), angle=rng.uniform(0, 3))
        seen = World(bounds=world.bounds, primitives=world.primitives + (box,), grid=world.grid)
        ranges = scan((x, y, yaw), seen, SPEC)
        t += 0.2
        s0 = time.perf_counter()
        lm.integrate_scan((x, y, yaw), ranges, 0.0, SPEC.angle_increment, SPEC.range_min, SPEC.range_max, t)
        t_scan.append(time.perf_counter() - s0)
        if not lm.changed_tiles():
            continue
        lm.sdf()
        u = lm.last_update
        t_inc.append(u.seconds)
        tiles.append(u.tiles_changed)
        cells.append(u.cells_transformed)
        if len(full) < 5:
            occ = lm.occupied()
            s0 = time.perf_counter()
            SignedDistanceField.from_cells(occ, lm.resolution, lm.origin)
            full.append(time.perf_counter() - s0)
    med = statistics.median
    return dict(shape=lm.shape, scan=med(t_scan), inc=med(t_inc), inc_max=max(t_inc), tiles=med(tiles),
                cells=med(cells), full=med(full), first=first)


def run() -> str:
    rows = []
    for name, world, res in _scenes():
        for infl in (1.0, 0.5):
            m = _measure(world, res, infl)
            rows.append([name, f"{infl:g}", fmt_time(m["scan"]), f"{m['tiles']:.0f}", f"{m['cells']:.0f} / {m['shape'][0] * m['shape'][1]}",
                         fmt_time(m["inc"]), fmt_time(m["inc_max"]), fmt_time(m["full"]),
                         f"{m['inc'] / m['full']:.2f}"])
    head = ["map", "influence_m", "integrate_scan (360 beams)", "tiles changed", "cells transformed / map", "incremental sdf()",
            "max", "full from_cells", "incremental / full"]
    return ("## Live map (issue 16): scan integration, incremental SDF\n\n"
            "Median per scan over 30 scans that changed the map (a 0.5 m box 1-2.5 m ahead of a random free pose; "
            "LDS-01 360 beams, 3.5 m; 32-cell tiles; influence_m = the exactness radius and clip D [m]).  `incremental sdf()` includes the copy "
            "into the new immutable field; `full from_cells` is the rebuild of the same occupancy (unclipped).\n\n"
            + md_table(head, rows))


if __name__ == "__main__":
    from bench.run import machine_line

    print(f"{_dt.datetime.now(_dt.timezone.utc):%Y-%m-%d %H:%M UTC} — {machine_line()}\n")
    print(run())
