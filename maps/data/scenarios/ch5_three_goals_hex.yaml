schema: tvf.scenario/1
name: ch5_three_goals_hex
description: >
  Fig 5.10: the environment and goals of ch5_three_goals with six 2WMRs in a hexagon (circumradius
  1 m) from scattered starts, to show the method for another team size.
  Closed loop (tvf bench formation): expand_after_all, ground_acceleration and lidar_ignores_team (see ch5_gap). Geometry unchanged.
world:
  bounds: [-2, -3, 11, 8]
  resolution: 0.02
  obstacles:
    - {type: wall, start: [3.0, -3.0], end: [3.0, -0.6], thickness: 0.2}
    - {type: wall, start: [3.0, 0.6], end: [3.0, 3.0], thickness: 0.2}
team:
  - {id: r1, type: burger, start: [0.6, 0.0, 0.0], limits: {v_max: 0.22, omega_max: 1.8}}
  - {id: r2, type: burger, start: [-0.2, 1.2, -0.5], limits: {v_max: 0.22, omega_max: 1.8}}
  - {id: r3, type: burger, start: [-1.1, 0.6, 0.3], limits: {v_max: 0.22, omega_max: 1.8}}
  - {id: r4, type: burger, start: [-1.0, -0.8, 0.0], limits: {v_max: 0.22, omega_max: 1.8}}
  - {id: r5, type: burger, start: [0.0, -1.6, 0.8], limits: {v_max: 0.22, omega_max: 1.8}}
  - {id: r6, type: burger, start: [1.2, -1.0, 0.2], limits: {v_max: 0.22, omega_max: 1.8}}
goals: [[5.5, 0.0], [8.5, 4.0], [5.0, 6.0]]
formation:
  name: hexagon
  offsets:
    r1: [1.0, 0.0]
    r2: [0.5, 0.866]
    r3: [-0.5, 0.866]
    r4: [-1.0, 0.0]
    r5: [-0.5, -0.866]
    r6: [0.5, -0.866]
topology: auto
parameters:
  formation: {clearance: 0.3, p: 0.33, expand_after_all: true}
  sim: {dt: 0.02, t_max: 240.0, goal_tolerance: 0.15, ground_acceleration: true, lidar_ignores_team: true, lidar_team_keep_within: 0.35}
