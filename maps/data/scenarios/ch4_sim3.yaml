schema: tvf.scenario/1
name: ch4_sim3
description: >
  Table 4.1, simulation 3 (also the chattering layout): three cylinders funnelling the robot to the
  right of the first one and into a 0.5 m gap between the pair behind it, centred on the diagonal.
world:
  bounds: [-1, -1, 6, 6]
  resolution: 0.02
  obstacles:
    - {type: circle, center: [1.45, 1.75], radius: 0.5}
    - {type: circle, center: [3.73, 2.67], radius: 0.5}
    - {type: circle, center: [2.67, 3.73], radius: 0.5}
team:
  - {id: r1, type: burger, start: [0.0, 0.0, 0.7853981634], limits: {v_max: 0.22, omega_max: 1.8}, goals: [[5.0, 5.0]]}
parameters:
  sim: {dt: 0.02, t_max: 150.0, goal_tolerance: 0.07, stuck_window: 20.0, stuck_threshold: 0.05}
