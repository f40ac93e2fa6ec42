schema: tvf.scenario/1
name: ch6_circle
description: >
  Fig 6.4: four 2WMRs in a square follow a circular reference (radius 4 m, 0.16 m/s) through a
  1.2 m passage between two obstacles (the formation narrows continuously), and later past one
  obstacle outside the circle that affects only the two outer agents (no formation change).
  Closed loop (tvf bench formation): ground_acceleration (the curved reference needs the neighbours' centripetal feed-forward), lidar_ignores_team, and convergence_tolerance 0.15 m: on the 4 m circle at 0.16 m/s the 2WMRs trail their moving targets by 5-9 cm, so the run counts as tracked when the team error stays below 0.15 m. Geometry unchanged.
world:
  bounds: [-6, -6, 6, 6]
  resolution: 0.02
  obstacles:
    - {type: circle, center: [2.45, 4.2435], radius: 0.3}
    - {type: circle, center: [1.55, 2.6847], radius: 0.3}
    - {type: circle, center: [-4.85, 0.0], radius: 0.25}
team:
  - {id: r1, type: burger, start: [4.4, 0.4, 1.5708], limits: {v_max: 0.22, omega_max: 1.8}}
  - {id: r2, type: burger, start: [3.6, 0.4, 1.5708], limits: {v_max: 0.22, omega_max: 1.8}}
  - {id: r3, type: burger, start: [4.4, -0.4, 1.5708], limits: {v_max: 0.22, omega_max: 1.8}}
  - {id: r4, type: burger, start: [3.6, -0.4, 1.5708], limits: {v_max: 0.22, omega_max: 1.8}}
reference: {type: circle, center: [0.0, 0.0], radius: 4.0, omega: 0.04}
formation:
  set:
    - name: square
      min_width: 1.4
      offsets: {r1: [0.4, 0.4], r2: [-0.4, 0.4], r3: [0.4, -0.4], r4: [-0.4, -0.4]}
    - name: line
      min_width: 0.5
      offsets: {r1: [0.0, 1.2], r2: [0.0, 0.4], r3: [0.0, -0.4], r4: [0.0, -1.2]}
topology: auto
parameters:
  formation: {zeta_rate: 0.2, rotate_with_reference: true}
  sim: {dt: 0.02, t_max: 160.0, ground_acceleration: true, lidar_ignores_team: true, lidar_team_keep_within: 0.35, convergence_tolerance: 0.15}
