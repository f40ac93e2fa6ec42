schema: tvf.scenario/1
name: replan_wall
description: >
  Incremental replanning (issue 16): a long wall the map did not have (world.unmapped) stands across the
  field at x = 5 from y = 1.6 to the top; the team sees it and is replanned round its lower end.
world:
  bounds: [0, 0, 10, 6]
  resolution: 0.05
  unmapped:
    - {type: rectangle, center: [5.0, 3.8], size: [0.2, 4.4]}
team:
  - {id: r1, type: burger, start: [1.5, 3.5, 0.0], limits: {v_max: 0.22, omega_max: 1.8}}
  - {id: r2, type: burger, start: [1.5, 2.5, 0.0], limits: {v_max: 0.22, omega_max: 1.8}}
  - {id: r3, type: burger, start: [0.5, 3.5, 0.0], limits: {v_max: 0.22, omega_max: 1.8}}
  - {id: r4, type: burger, start: [0.5, 2.5, 0.0], limits: {v_max: 0.22, omega_max: 1.8}}
goals: [[8.8, 3.0]]
formation:
  name: square
  offsets:
    r1: [0.5, 0.5]
    r2: [0.5, -0.5]
    r3: [-0.5, 0.5]
    r4: [-0.5, -0.5]
topology: auto
parameters:
  planner: {n_support: 50, check_inter: 5, total_time: 45.0}
  sim: {dt: 0.02, t_max: 150.0, goal_tolerance: 0.15, ground_acceleration: true, lidar_ignores_team: true}
