schema: tvf.scenario/1
name: ch4_sim2
description: >
  Table 4.1, simulation 2: the obstacle of simulation 1 shifted 0.5 m to the left (-x).
world:
  bounds: [-1, -1, 6, 6]
  resolution: 0.02
  obstacles:
    - {type: circle, center: [1.95, 2.55], radius: 0.5}
team:
  - {id: r1, type: burger, start: [0.0, 0.0, 0.7853981634], limits: {v_max: 0.22, omega_max: 1.8}, goals: [[5.0, 5.0]]}
parameters:
  sim: {dt: 0.02, t_max: 150.0, goal_tolerance: 0.07, stuck_window: 20.0, stuck_threshold: 0.05}
