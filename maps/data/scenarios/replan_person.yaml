schema: tvf.scenario/1
name: replan_person
description: >
  Incremental replanning (issue 16): a person (a 0.25 m disc, world.moving) walks across the formation's path
  at 0.25 m/s; the planner's map has nothing. The team's LiDAR sees the person, the live map marks the cells
  (they decay again once the person has walked on) and the leaders are replanned around where the person is.
world:
  bounds: [0, 0, 10, 6]
  resolution: 0.05
  moving:
    - {radius: 0.25, path: [[5.8, 0.3], [5.8, 5.7]], speed: 0.25, start: 10.0}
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
