schema: tvf.scenario/1
name: replan_gap_closed
description: >
  Incremental replanning (issue 16): the map shows a wall at x = 5 with two gaps; the team plans through the
  near one (y 2.4-3.6), which is closed in reality (world.unmapped). Seeing it, the incremental solution stays
  in collision and the planner falls back to a batch replan with the global route search: the other gap
  (y 0.4-1.6), a new homotopy class.
world:
  bounds: [0, 0, 10, 6]
  resolution: 0.05
  obstacles:
    - {type: rectangle, center: [5.0, 4.8], size: [0.3, 2.4]}
    - {type: rectangle, center: [5.0, 2.0], size: [0.3, 0.8]}
    - {type: rectangle, center: [5.0, 0.2], size: [0.3, 0.4]}
  unmapped:
    - {type: rectangle, center: [5.0, 3.0], size: [0.3, 1.2]}
team:
  - {id: r1, type: burger, start: [1.5, 3.4, 0.0], limits: {v_max: 0.22, omega_max: 1.8}}
  - {id: r2, type: burger, start: [1.5, 2.6, 0.0], limits: {v_max: 0.22, omega_max: 1.8}}
  - {id: r3, type: burger, start: [0.7, 3.4, 0.0], limits: {v_max: 0.22, omega_max: 1.8}}
  - {id: r4, type: burger, start: [0.7, 2.6, 0.0], limits: {v_max: 0.22, omega_max: 1.8}}
goals: [[8.8, 3.0]]
formation:
  name: square
  offsets:
    r1: [0.4, 0.4]
    r2: [0.4, -0.4]
    r3: [-0.4, 0.4]
    r4: [-0.4, -0.4]
topology: auto
parameters:
  planner: {n_support: 50, check_inter: 5, total_time: 45.0}
  sim: {dt: 0.02, t_max: 150.0, goal_tolerance: 0.15, ground_acceleration: true, lidar_ignores_team: true}
