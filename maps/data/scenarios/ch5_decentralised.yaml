schema: tvf.scenario/1
name: ch5_decentralised
description: >
  Fig 5.23: a 5 m square arena; square formation of 1.5 m sides; the agents start in a vertical line
  centred at the origin, compress through a 1.2 m gap towards goal 1, expand, then pass an obstacle
  that affects only the left side on the way to goal 2. The formation centre is estimated
  decentrally under random bounded delays.
  Closed loop (tvf bench formation): the formation section's delay_max asks for the decentralised centre estimate and leader consensus; expand_after_all, ground_acceleration and lidar_ignores_team (see ch5_gap). Geometry unchanged.
world:
  bounds: [-1.0, -2.5, 4.0, 2.5]
  resolution: 0.02
  obstacles:
    - {type: wall, start: [-1.0, -2.5], end: [4.0, -2.5], thickness: 0.1}
    - {type: wall, start: [-1.0, 2.5], end: [4.0, 2.5], thickness: 0.1}
    - {type: wall, start: [-1.0, -2.5], end: [-1.0, 2.5], thickness: 0.1}
    - {type: wall, start: [4.0, -2.5], end: [4.0, 2.5], thickness: 0.1}
    - {type: wall, start: [1.0, -2.5], end: [1.0, -0.6], thickness: 0.1}
    - {type: wall, start: [1.0, 0.6], end: [1.0, 2.5], thickness: 0.1}
    - {type: circle, center: [1.55, 0.2], radius: 0.25}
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
