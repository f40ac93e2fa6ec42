schema: tvf.scenario/1
name: ch6_tri_line
description: >
  Figs 6.1-6.3, 6.10: three agents; the leader follows a straight trajectory at constant speed while
  the followers move continuously between a triangle (M1 = 2.0 m) and a line (M2 = 0.6 m) through
  two gaps of 1.0 m and 0.7 m.
  Closed loop (tvf bench formation): ground_acceleration and lidar_ignores_team (followers in a column would otherwise brake on the robot ahead). Geometry unchanged.
world:
  bounds: [-2, -3, 14, 3]
  resolution: 0.02
  obstacles:
    - {type: wall, start: [4.0, -3.0], end: [4.0, -0.5], thickness: 0.2}
    - {type: wall, start: [4.0, 0.5], end: [4.0, 3.0], thickness: 0.2}
    - {type: wall, start: [9.0, -3.0], end: [9.0, -0.35], thickness: 0.2}
    - {type: wall, start: [9.0, 0.35], end: [9.0, 3.0], thickness: 0.2}
team:
  - {id: r1, type: burger, start: [0.0, 0.0, 0.0], limits: {v_max: 0.22, omega_max: 1.8}}
  - {id: r2, type: burger, start: [-0.8, 0.8, 0.0], limits: {v_max: 0.22, omega_max: 1.8}}
  - {id: r3, type: burger, start: [-0.8, -0.8, 0.0], limits: {v_max: 0.22, omega_max: 1.8}}
reference: {type: line, start: [0.0, 0.0], velocity: [0.15, 0.0]}
goals: [[12.0, 0.0]]
formation:
  set:
    - name: triangle
      min_width: 2.0
      offsets: {r1: [0.0, 0.0], r2: [-0.8, 0.8], r3: [-0.8, -0.8]}
    - name: line
      min_width: 0.6
      offsets: {r1: [0.0, 0.0], r2: [-0.6, 0.0], r3: [-1.2, 0.0]}
topology: {r1: [], r2: [r1], r3: [r1, r2]}
pinned: [r1]
parameters:
  formation: {zeta_rate: 0.2}
  sim: {dt: 0.02, t_max: 100.0, goal_tolerance: 0.15, ground_acceleration: true, lidar_ignores_team: true, lidar_team_keep_within: 0.35}
