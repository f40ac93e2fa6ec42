schema: tvf.scenario/1
name: ch4_sim4
description: >
  Table 4.1, simulation 4: a long wall across the direct route (perpendicular to the diagonal),
  then two cylinders before the goal.
world:
  bounds: [-1, -1, 6, 6]
  resolution: 0.02
  obstacles:
    - {type: wall, start: [0.5, 2.5], end: [2.5, 0.5], thickness: 0.1}
    - {type: circle, center: [3.0, 4.1], radius: 0.5}
    - {type: circle, center: [4.2, 3.0], radius: 0.5}
team:
  - {id: r1, type: burger, start: [0.0, 0.0, 0.7853981634], limits: {v_max: 0.22, omega_max: 1.8}, goals: [[5.0, 5.0]]}
parameters:
  sim: {dt: 0.02, t_max: 150.0, goal_tolerance: 0.07}
