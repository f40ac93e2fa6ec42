schema: tvf.scenario/1
name: replan_two_goals
description: >
  Incremental replanning of a goal sequence (issue 16): the square team drives to two goals in turn, its
  leaders re-selected at the corner (the front pair heading right, then the pair heading up). A 0.6 m box
  the planner's map does not have (world.unmapped) stands on leader r1's route of the second leg. The team's
  LiDAR sees it, and the planner replans that leg (and moves every later leg by what the detour costs).
world:
  bounds: [0, 0, 9, 9]
  resolution: 0.05
  unmapped:
    - {type: rectangle, center: [6.5, 5.6], size: [0.6, 0.6]}
team:
  - {id: r1, type: burger, start: [1.5, 3.5, 0.0], limits: {v_max: 0.22, omega_max: 1.8}}
  - {id: r2, type: burger, start: [1.5, 2.5, 0.0], limits: {v_max: 0.22, omega_max: 1.8}}
  - {id: r3, type: burger, start: [0.5, 3.5, 0.0], limits: {v_max: 0.22, omega_max: 1.8}}
  - {id: r4, type: burger, start: [0.5, 2.5, 0.0], limits: {v_max: 0.22, omega_max: 1.8}}
goals: [[6.0, 3.0], [6.0, 7.8]]
formation:
  name: square
  offsets:
    r1: [0.5, 0.5]
    r2: [0.5, -0.5]
    r3: [-0.5, 0.5]
    r4: [-0.5, -0.5]
topology: auto
parameters:
  planner: {n_support: 40, check_inter: 5}
  sim: {dt: 0.02, t_max: 150.0, goal_tolerance: 0.15, ground_acceleration: true, lidar_ignores_team: true}
