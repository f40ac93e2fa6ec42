schema: tvf.scenario/1
name: ch5_three_goals
description: >
  Fig 5.9: four 2WMRs (square, 1 m sides) start in a vertical line, pass a 1.2 m gap in a wall and
  then reach three goals in sequence (open motion); leaders are re-selected at every goal.
  Closed loop (tvf bench formation): expand_after_all, ground_acceleration and lidar_ignores_team (see ch5_gap). Geometry unchanged.
world:
  bounds: [-2, -3, 11, 8]
  resolution: 0.02
  obstacles:
    - {type: wall, start: [3.0, -3.0], end: [3.0, -0.6], thickness: 0.2}
    - {type: wall, start: [3.0, 0.6], end: [3.0, 3.0], thickness: 0.2}
team:
  - {id: r1, type: burger, start: [0.0, 1.5, 0.0], limits: {v_max: 0.22, omega_max: 1.8}}
  - {id: r2, type: burger, start: [0.0, 0.5, 0.0], limits: {v_max: 0.22, omega_max: 1.8}}
  - {id: r3, type: burger, start: [0.0, -0.5, 0.0], limits: {v_max: 0.22, omega_max: 1.8}}
  - {id: r4, type: burger, start: [0.0, -1.5, 0.0], limits: {v_max: 0.22, omega_max: 1.8}}
goals: [[5.5, 0.0], [8.5, 4.0], [5.0, 6.0]]
formation:
  name: square
  offsets:
    r1: [-0.5, 0.5]
    r2: [0.5, 0.5]
    r3: [0.5, -0.5]
    r4: [-0.5, -0.5]
topology: auto
parameters:
  formation: {clearance: 0.3, p: 0.33, expand_after_all: true}
  sim: {dt: 0.02, t_max: 200.0, goal_tolerance: 0.15, ground_acceleration: true, lidar_ignores_team: true, lidar_team_keep_within: 0.35}
