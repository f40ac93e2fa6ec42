"""Benchmarks of the maps layer: SDF construction and queries, LiDAR scans, map_server I/O."""
from __future__ import annotations

import tempfile
from pathlib import Path

import numpy as np

from bench.timing import fmt_time, md_table, median_time
from maps import Circle, OccupancyGrid, Rectangle, SignedDistanceField, Wall, World
from maps.mapserver import read_map, write_map
from maps.raycast import LidarSpec, RayCaster, cast_rays, scan


def arena(n_primitives: int = 50, size: float = 10.0, seed: int = 0) -> World:
    """A size x size arena: 4 boundary walls + random circles and rotated rectangles (n_primitives in all)."""
    rng = np.random.default_rng(seed)
    s = size
    prims = [Wall(start=(0, 0), end=(s, 0)), Wall(start=(s, 0), end=(s, s)),
             Wall(start=(s, s), end=(0, s)), Wall(start=(0, s), end=(0, 0))]
    while len(prims) < n_primitives:
        c = rng.uniform(0.5, s - 0.5, 2)
        if np.hypot(*(c - s / 2)) < 1.0:  # keep the robot's spot free
            continue
        if len(prims) % 2:
            prims.append(Circle(center=c, radius=rng.uniform(0.1, 0.4)))
        else:
            prims.append(Rectangle(center=c, size=rng.uniform(0.2, 0.8, 2), angle=rng.uniform(0, np.pi)))
    return World(bounds=(0, 0, s, s), primitives=tuple(prims))


def _blobs(n: int, seed: int = 1) -> np.ndarray:
    """(n, n) boolean occupancy with ~n/10 random discs (a map-like, not random-noise, pattern)."""
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[0:n, 0:n]
    occ = np.zeros((n, n), bool)
    for _ in range(max(4, n // 10)):
        cx, cy = rng.uniform(0, n, 2)
        r = rng.uniform(0.01, 0.04) * n
        x0, x1 = int(max(0, cx - r)), int(min(n, cx + r + 1))
        y0, y1 = int(max(0, cy - r)), int(min(n, cy + r + 1))
        occ[y0:y1, x0:x1] |= (xx[y0:y1, x0:x1] - cx) ** 2 + (yy[y0:y1, x0:x1] - cy) ** 2 <= r * r
    occ[0, :] = occ[-1, :] = occ[:, 0] = occ[:, -1] = True
    return occ


def _row(name, goal, t, note=""):
    if goal is None:
        verdict = "—"
        g = "report"
    else:
        verdict = "pass" if t < goal else "FAIL"
        g = "< " + fmt_time(goal)
    return [name, g, fmt_time(t), verdict, note]


def run() -> str:
    rows = []

    # ---- SDF
    for n, goal in ((200, None), (1000, 0.5)):
        occ = _blobs(n)
        t = median_time(lambda: SignedDistanceField.from_occupancy(occ, 0.05, (0.0, 0.0)), repeat=7 if n > 500 else 20)
        rows.append(_row(f"SDF.from_occupancy {n}×{n}", goal, t, f"{occ.mean():.0%} occupied"))
    sdf = SignedDistanceField.from_occupancy(_blobs(1000), 0.05, (0.0, 0.0))
    pts = np.random.default_rng(2).uniform(-1.0, 51.0, (100_000, 2))  # some outside the grid
    t = median_time(lambda: sdf.distance_and_gradient(pts), repeat=20)
    rows.append(_row("SDF distance+gradient, 1e5 points", 0.020, t, "1000² field, ~4% off-grid"))

    # ---- LiDAR
    w = arena(50)
    rc = RayCaster.of(w)
    pose = np.array([5.0, 5.0, 0.3])
    t = median_time(lambda: scan(pose, rc), repeat=100, min_time=0.05)
    rows.append(_row("scan 360 beams, 50 primitives", 0.0003, t,
                     f"{rc.n_circles} circles + {rc.n_edges} edges, fast path"))
    spec = LidarSpec()
    ang = pose[2] + spec.beam_angles
    t = median_time(lambda: cast_rays(pose[:2], ang, rc, max_range=spec.range_max), repeat=30, min_time=0.02)
    rows.append(_row("cast_rays 360 arbitrary rays, 50 primitives", None, t, "dense path (every ray × obstacle)"))
    t = median_time(lambda: scan(pose, w), repeat=100, min_time=0.05)
    rows.append(_row("scan 360 beams, 50 primitives, World passed", None, t, "RayCaster cache lookup included"))

    g = w.rasterise(0.05)
    wg = World(bounds=w.bounds, grid=g)
    rg = RayCaster.of(wg)
    t = median_time(lambda: scan(pose, rg), repeat=50, min_time=0.02)
    rows.append(_row(f"scan 360 beams, {g.shape[0]}×{g.shape[1]} grid", None, t, "same arena rasterised at 0.05 m"))

    poses = np.column_stack([np.random.default_rng(3).uniform(1.5, 8.5, (10, 2)),
                             np.random.default_rng(4).uniform(-np.pi, np.pi, 10)])
    bodies = (poses[:, :2], np.full(10, 0.105))
    t = median_time(lambda: scan(poses, rc, other_agents=bodies), repeat=20, min_time=0.02)
    rows.append(_row("10 robots × 360 beams, 50 primitives + 10 bodies", None, t, "one call"))
    t = median_time(lambda: scan(poses, rg, other_agents=bodies), repeat=10)
    rows.append(_row(f"10 robots × 360 beams, {g.shape[0]}×{g.shape[1]} grid + 10 bodies", None, t, "one call"))

    # ---- map_server I/O
    big = OccupancyGrid(data=np.where(_blobs(1000), 100, 0), resolution=0.05, origin=(0.025, 0.025))
    with tempfile.TemporaryDirectory() as d:
        y = Path(d) / "big.yaml"
        t = median_time(lambda: write_map(y, big), repeat=5)
        rows.append(_row("write_map 1000×1000 trinary (YAML + P5)", None, t))
        t = median_time(lambda: read_map(y), repeat=5)
        rows.append(_row("read_map 1000×1000 trinary", None, t))

    return ("## maps: SDF, LiDAR ray casting, map_server I/O\n\n"
            "Median wall time per call. LiDAR = LDS-01 (360 beams, 0.12–3.5 m) in a 10 m × 10 m arena "
            "(4 walls + 46 random circles / rotated rectangles), robot at the centre.\n\n"
            + md_table(["case", "goal", "measured", "verdict", "notes"], rows))
