schema: tvf.scenario/1
name: map_arena5
description: >
  The ch5_decentralised arena loaded from a ROS map_server file (maps/data/maps/arena5.yaml, 5 cm
  cells, trinary) instead of primitives: exercises the grid path of the SDF, ray casting and planner.
world:
  map: arena5.yaml
  resolution: 0.05
team:
  - {id: r1, type: burger, start: [0.0, 1.2, 0.0], limits: {v_max: 0.22, omega_max: 1.8}}
  - {id: r2, type: burger, start: [0.0, 0.4, 0.0], limits: {v_max: 0.22, omega_max: 1.8}}
  - {id: r3, type: burger, start: [0.0, -0.4, 0.0], limits: {v_max: 0.22, omega_max: 1.8}}
  - {id: r4, type: burger, start: [0.0, -1.2, 0.0], limits: {v_max: 0.22, omega_max: 1.8}}
goals: [[2.5, -1.0], [2.5, 1.3]]
formation:
  name: square
  offsets:
    r1: [-0.75, 0.75]
    r2: [0.75, 0.75]
    r3: [0.75, -0.75]
    r4: [-0.75, -0.75]
topology: auto
parameters:
  formation: {clearance: 0.3, p: 0.33, expand_after_all: true, delay_max: 0.5}
  sim: {dt: 0.02, t_max: 150.0, goal_tolerance: 0.15, ground_acceleration: true, lidar_ignores_team: true, lidar_team_keep_within: 0.35}
