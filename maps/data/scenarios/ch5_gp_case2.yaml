schema: tvf.scenario/1
name: ch5_gp_case2
description: >
  Figs 5.16-5.17 (case 2): the gap, then a square block on the top leader's side; both leaders shift down together to keep the formation.
  Leaders L1, L2 are planned by GPMP2 with the formation factor; followers keep the square with TSMC.
  Closed loop (tvf bench formation): ground_acceleration, as in ch5_gp_case1. Geometry unchanged.
world:
  bounds: [0, 0, 10, 6]
  resolution: 0.05
  obstacles:
    - {type: rectangle, center: [3.5, 1.2], size: [0.4, 2.4]}
    - {type: rectangle, center: [3.5, 4.8], size: [0.4, 2.4]}
    - {type: rectangle, center: [6.5, 3.85], size: [0.8, 0.8]}
team:
  - {id: r1, type: burger, start: [1.5, 3.5, 0.0], limits: {v_max: 0.22, omega_max: 1.8}}
  - {id: r2, type: burger, start: [1.5, 2.5, 0.0], limits: {v_max: 0.22, omega_max: 1.8}}
  - {id: r3, type: burger, start: [0.5, 3.5, 0.0], limits: {v_max: 0.22, omega_max: 1.8}}
  - {id: r4, type: waffle, start: [0.5, 2.5, 0.0], limits: {v_max: 0.22, omega_max: 1.8}}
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
  sim: {dt: 0.02, t_max: 90.0, goal_tolerance: 0.15, ground_acceleration: true}
