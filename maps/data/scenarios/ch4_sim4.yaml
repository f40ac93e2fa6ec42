schema: tvf.scenario/1
name: ch4_sim4
description: >
  Table 4.1, simulation 4: a long oblique wall across the direct route (the robot approaches it
  gradually and slides along it), then two cylinders before the goal.
world:
  bounds: [-1, -1, 6, 6]
  resolution: 0.02
  obstacles:
    - {type: wall, start: [0.3, 2.2], end: [2.8, 0.9], thickness: 0.1}
    - {type: circle, center: [3.9, 2.6], radius: 0.5}
    - {type: circle, center: [3.8, 4.1], radius: 0.5}
team:
  - {id: r1, type: burger, start: [0.0, 0.0, 0.7853981634], limits: {v_max: 0.22, omega_max: 1.8}, goals: [[5.0, 5.0]]}
parameters:
  sim: {dt: 0.02, t_max: 150.0, goal_tolerance: 0.07, stuck_window: 20.0, stuck_threshold: 0.05}
