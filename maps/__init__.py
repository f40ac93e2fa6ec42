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
