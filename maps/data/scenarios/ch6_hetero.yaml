schema: tvf.scenario/1
name: ch6_hetero
description: >
  Figs 6.5-6.9: four 2WMRs switch continuously between a square (M1 = 1.5 m) and a line
  (M2 = 0.5 m); a quadrotor tracks the ground team's formation centre at 1.0 m and lowers its
  commanded height with zeta. Gap 1 is 1.0 m (zeta = 0.5), gap 2 is 0.5 m (full line).
  Closed loop (tvf bench formation): ground_acceleration and lidar_ignores_team; gap 2 is exactly M2 wide, which the LiDAR measures a fraction of a mm narrower, so the loop accepts passages up to 1 cm below M_n (LoopParams.width_tolerance) instead of widening the gap. Geometry unchanged.
world:
  bounds: [-2, -3, 16, 3]
  resolution: 0.02
  obstacles:
    - {type: wall, start: [4.0, -3.0], end: [4.0, -0.5], thickness: 0.2}
    - {type: wall, start: [4.0, 0.5], end: [4.0, 3.0], thickness: 0.2}
    - {type: wall, start: [10.0, -3.0], end: [10.0, -0.25], thickness: 0.2}
    - {type: wall, start: [10.0, 0.25], end: [10.0, 3.0], thickness: 0.2}
team:
  - {id: r1, type: burger, start: [0.5, 0.5, 0.0], limits: {v_max: 0.22, omega_max: 1.8}}
  - {id: r2, type: burger, start: [0.5, -0.5, 0.0], limits: {v_max: 0.22, omega_max: 1.8}}
  - {id: r3, type: burger, start: [-0.5, 0.5, 0.0], limits: {v_max: 0.22, omega_max: 1.8}}
  - {id: r4, type: burger, start: [-0.5, -0.5, 0.0], limits: {v_max: 0.22, omega_max: 1.8}}
  - {id: q1, type: crazyflie, start: [0.0, 0.0, 0.0], z: 1.0}
goals: [[14.0, 0.0]]
formation:
  members: [r1, r2, r3, r4]
  set:
    - name: square
      min_width: 1.5
      offsets: {r1: [0.5, 0.5], r2: [0.5, -0.5], r3: [-0.5, 0.5], r4: [-0.5, -0.5]}
    - name: line
      min_width: 0.5
      offsets: {r1: [0.75, 0.0], r2: [0.25, 0.0], r3: [-0.25, 0.0], r4: [-0.75, 0.0]}
topology: auto
parameters:
  formation: {zeta_rate: 0.2, height_max: 1.0, height_min: 0.5}
  sim: {dt: 0.02, t_max: 150.0, goal_tolerance: 0.15, ground_acceleration: true, lidar_ignores_team: true, lidar_team_keep_within: 0.35}
