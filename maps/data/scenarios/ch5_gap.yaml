schema: tvf.scenario/1
name: ch5_gap
description: >
  Fig 5.8: four 2WMRs start in a vertical line, form a 1 m square and pass a 0.9 m gap in a wall,
  shrinking the formation, then expand back once the leaders (right side) are through.
  Closed loop (tvf bench formation): expand_after_all (the rear row must be through before the square widens again, otherwise the followers are pushed into the wall's corners), the 2WMRs' centripetal acceleration is communicated (ground_acceleration) and teammates' LiDAR returns farther than 0.35 m are dropped for the APF (lidar_ignores_team, lidar_team_keep_within: a column does not brake on the robot ahead, a teammate that comes closer still repels). Geometry unchanged.
world:
  bounds: [-2, -4, 8, 4]
  resolution: 0.02
  obstacles:
    - {type: wall, start: [3.0, -4.0], end: [3.0, -0.45], thickness: 0.2}
    - {type: wall, start: [3.0, 0.45], end: [3.0, 4.0], thickness: 0.2}
team:
  - {id: r1, type: burger, start: [0.0, 1.5, 0.0], limits: {v_max: 0.22, omega_max: 1.8}}
  - {id: r2, type: burger, start: [0.0, 0.5, 0.0], limits: {v_max: 0.22, omega_max: 1.8}}
  - {id: r3, type: burger, start: [0.0, -0.5, 0.0], limits: {v_max: 0.22, omega_max: 1.8}}
  - {id: r4, type: burger, start: [0.0, -1.5, 0.0], limits: {v_max: 0.22, omega_max: 1.8}}
goals: [[6.0, 0.0]]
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
  sim: {dt: 0.02, t_max: 120.0, goal_tolerance: 0.1, ground_acceleration: true, lidar_ignores_team: true, lidar_team_keep_within: 0.35}
