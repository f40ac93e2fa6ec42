"""Time-varying formation logic (SPEC §5–§6): pure geometry and consensus, no simulation.

* :mod:`.shapes` — formation shapes (line, triangle, square, hexagon, grid, custom), scale/rotate,
  width perpendicular to travel, formation sets with minimum widths M_i.
* :mod:`.leaders` — dynamic leader selection (Table 5.1 and its generalisation) and the topology
  built from the leaders, checked for a spanning tree rooted at the virtual leader.
* :mod:`.gaps` — gap detection in a merged LiDAR cloud and the shaping state machine (Alg 5.1–5.2, (5.2)).
* :mod:`.centre` — decentralised centre estimation under random bounded delays and confidence-based
  leader consensus ((5.6)–(5.9)).
* :mod:`.variable` — continuously variable formation ((6.1)–(6.3)), rate-limited, quadrotor height.
* :mod:`.supervisor` — the per-step glue a closed loop calls (goals, leaders, topology, shaping).
"""
from .centre import CentreEstimator, LeaderConsensus, decentralised_choices, leader_confidence, share_weights
from .gaps import (CLEAR, EXPANDING, IMPASSABLE, SHAPING, GapScan, GapShaper, ShapeCommand, find_gaps,
                   min_shaping_scale, shaping_scales, variable_gap_shaper)
from .leaders import (TABLE_5_1_SIDES, LeaderFaces, build_topology, goal_direction, hull_vertices, select_leaders,
                      select_leaders_batch, table_5_1_quadrant)
from .params import FormationParams
from .shapes import (FormationSet, FormationShape, as_offsets, custom, formation_from_scenario, formation_length,
                     formation_width, grid, hexagon, line, regular_polygon, rotate_offsets, scale_offsets,
                     shape_offsets, square, travel_frame, triangle)
from .supervisor import FormationStep, FormationSupervisor
from .variable import (VariableCommand, VariableFormation, blend_offsets, height_from_zeta, progress_from_width,
                       zeta_from_width)

__all__ = [
    "FormationParams",
    "FormationShape", "FormationSet", "as_offsets", "travel_frame", "rotate_offsets", "scale_offsets",
    "shape_offsets", "formation_width", "formation_length", "line", "triangle", "square", "regular_polygon",
    "hexagon", "grid", "custom", "formation_from_scenario",
    "LeaderFaces", "select_leaders", "select_leaders_batch", "hull_vertices", "table_5_1_quadrant",
    "TABLE_5_1_SIDES", "build_topology", "goal_direction",
    "GapScan", "ShapeCommand", "GapShaper", "variable_gap_shaper", "find_gaps", "shaping_scales", "min_shaping_scale",
    "CLEAR", "SHAPING", "EXPANDING", "IMPASSABLE",
    "CentreEstimator", "LeaderConsensus", "share_weights", "leader_confidence", "decentralised_choices",
    "zeta_from_width", "progress_from_width", "blend_offsets", "height_from_zeta", "VariableCommand",
    "VariableFormation", "FormationStep", "FormationSupervisor",
]
