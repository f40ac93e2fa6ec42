"""tvf.maps — the world: geometry, obstacles, occupancy grid, SDF, ray casting, map and scenario files.

Imports numpy/scipy/pyyaml only.
"""
from .errors import CollisionError, MapError, MapFileNotFoundError, MapFormatError, MapValueError, ScenarioError
from .geometry import Circle, Polygon, Rectangle, Wall, wrap_angle
from .grid import OccupancyGrid
from .sdf import SignedDistanceField
from .world import World

__all__ = [
    "CollisionError", "MapError", "MapFileNotFoundError", "MapFormatError", "MapValueError", "ScenarioError",
    "Circle", "Polygon", "Rectangle", "Wall", "wrap_angle", "OccupancyGrid", "SignedDistanceField", "World",
]

# ray casting (LiDAR) and ROS map_server files
from .raycast import LidarSpec, RayCaster, cast_rays, scan, scan_to_points  # noqa: E402
from .mapserver import MapServerMap, read_grid, read_map, write_map  # noqa: E402

__all__ += ["LidarSpec", "RayCaster", "cast_rays", "scan", "scan_to_points",
            "MapServerMap", "read_grid", "read_map", "write_map"]

# live occupancy of a team (static map + observed obstacles) with an incremental SDF (issue 16)
from .live_map import LiveMap, LiveMapUpdate  # noqa: E402

__all__ += ["LiveMap", "LiveMapUpdate"]
