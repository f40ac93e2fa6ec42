schema: tvf.scenario/1
name: replan_box
description: >
  Incremental replanning (issue 16): a 0.6 m box stands on leader r1's straight route, but the planner's map
  does not have it (world.unmapped). The team's LiDAR sees it, the live map adds it and the planner replans
  the leaders with iSAM2 from a switch time a moment ahead; the followers keep the square.
world:
  bounds: [0, 0, 10, 6]
  resolution: 0.05
  unmapped:
    - {type: rectangle, center: [5.5, 3.55], size: [0.6, 0.6]}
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
  sim: {dt: 0.02, t_max: 120.0, goal_tolerance: 0.15, ground_acceleration: true, lidar_ignores_team: true}
