# Third-order strict-feedback plant, three hysteretic actuators, two successive failures:
# actuator 3 sticks at -0.5 at t = 4 s, actuator 1 drops to 50 % effectiveness at t = 10 s.
name: third_order
description: >
  n = 3, p = 1, m = 3: x1' = x2 + 0.1 x1^2/(1+x1^2) theta, x2' = x3 + 0.1 sin(x2) theta,
  x3' = -x1 - x2 + x3 theta/2 ... with three backlash-like hysteretic actuators.
plant:
  n: 3
  phi:
    - ["0.1*x1**2/(1 + x1**2)"]
    - ["0.1*sin(x2)"]
    - ["-0.5*x3"]
  phi0: "-x1 - x2"
  beta: ["1", "1 + 0.1*sin(x1)", "0.8"]
  delta: "0.05"
  theta: [1.0]
  b: [1.0, 1.2, 0.9]
  eta: "0.05*cos(t)"
  x0: [0.2, 0.0, 0.0]
actuators:
  - {alpha: 1.0, c: 3.1635, B1: 0.345}
  - {alpha: 1.0, c: 3.1635, B1: 0.345}
  - {alpha: 1.0, c: 3.1635, B1: 0.345}
controller:
  K: [5.0, 5.0, 5.0]
  Gamma: 2.0
  Gamma_kappa: 1.0
  Gamma_b: 0.1
  eta_d: 0.1
  b_min: [0.5, 0.5, 0.5]
  b_max: [1.5, 1.5, 1.5]
  h_n: {auto: true, epsilon: 0.01}
  b_hat0: 0.6
  # shipped default realisation (docs/adaptation.md)
  sign: {mode: tanh, epsilon: 0.02}
  robust:
    dead_zone: 0.004
    dead_zone_on: norm
    # as in second_order.yaml: rho_min = 0.5, |u_k| <= 2
    kappa_bounds: [[0.0, 1.265], [-4.0, 4.0], [-4.0, 4.0], [-4.0, 4.0]]
    theta_bounds: [[-3.0, 3.0]]
    D_max: 12.0             # 1/2 sum ((c - B1)/alpha)^2 = 11.9 for three actuators
reference: "0.5*sin(t)"
faults:
  - {actuator: 3, time: 4.0, stuck: -0.5}
  - {actuator: 1, time: 10.0, rho: 0.5}
simulation: {dt: 0.001, duration: 20.0, integrator: rk4, substeps: 1}
