schema: tvf.scenario/1
name: ch3_six_agents
description: >
  Thesis §3.2.5/§3.3.5: three quadrotors and three 2WMRs in open space. The file holds the
  triangle formation case (quadrotor 1 at (-5, -10), each 2WMR under a quadrotor); the consensus
  case (all offsets zero, VL at x = 0) and the moving-VL case (x = y/2 at 0.2 m/s) are built from
  it by `tvf bench ch3`. Topology after Fig 3.4: q1 pinned to the VL, a chain through the
  quadrotors, each 2WMR listening to its quadrotor and one other 2WMR. The quadrotors fly at
  1.0, 1.5 and 2.0 m so that consensus at one point is not a mid-air collision.
world:
  bounds: [-20, -20, 20, 20]
  resolution: 0.1
team:
  - {id: q1, type: crazyflie, start: [3.0, 4.0, 0.0], z: 1.0}
  - {id: q2, type: crazyflie, start: [-6.0, 2.0, 0.0], z: 1.5}
  - {id: q3, type: crazyflie, start: [5.0, -7.0, 0.0], z: 2.0}
  - {id: g1, type: burger, start: [-2.0, -3.0, 0.5], limits: {v_max: 0.22, omega_max: 1.8}}
  - {id: g2, type: burger, start: [1.0, 6.0, -1.0], limits: {v_max: 0.22, omega_max: 1.8}}
  - {id: g3, type: burger, start: [-4.0, -6.0, 2.0], limits: {v_max: 0.22, omega_max: 1.8}}
reference: {type: point, point: [-5.0, -10.0]}
formation:
  name: triangle
  offsets:
    q1: [0.0, 0.0]
    q2: [-1.5, -2.6]
    q3: [1.5, -2.6]
    g1: [0.0, 0.0]
    g2: [-1.5, -2.6]
    g3: [1.5, -2.6]
topology:
  q1: []
  q2: [q1]
  q3: [q2]
  g1: [q1, g3]
  g2: [q2, g1]
  g3: [q3, g2]
pinned: [q1]
parameters:
  controller: {eta: 0.1, beta: 0.001}
  sim: {dt: 0.01, t_max: 300.0}
