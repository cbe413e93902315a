# Fourth-order strict-feedback plant, two hysteretic actuators, two successive failures:
# actuator 2 sticks at 0.5 at t = 6 s, actuator 1 drops to 60 % effectiveness at t = 12 s.
# The symbolic design takes about 6 s to derive at n = 4.
name: fourth_order
description: >
  n = 4, p = 1, m = 2: x1' = x2 + 0.1 sin(x1) theta, x2' = x3 + 0.1 tanh(x2) theta,
  x3' = x4 + 0.1 x3^2/(1+x3^2) theta, x4' = -x1 - x2 - 0.5 x4 theta + b1 beta1 u1 + b2 beta2 u2 + eta.
plant:
  n: 4
  phi:
    - ["0.1*sin(x1)"]
    - ["0.1*tanh(x2)"]
    - ["0.1*x3**2/(1 + x3**2)"]
    - ["-0.5*x4"]
  phi0: "-x1 - x2"
  beta: ["1 + 0.1*cos(x1)", "1.2"]
  delta: "0.05"
  theta: [1.0]
  b: [1.0, 0.9]
  eta: "0.05*sin(t)"
  x0: [0.2, 0.0, 0.0, 0.0]
actuators:
  - {alpha: 1.0, c: 3.1635, B1: 0.345}
  - {alpha: 1.0, c: 3.1635, B1: 0.345}
controller:
  K: [4.0, 4.0, 4.0, 4.0]
  Gamma: 2.0
  Gamma_kappa: 1.0
  Gamma_b: 0.1
  eta_d: 0.1
  b_min: [0.5, 0.5]
  b_max: [1.5, 1.5]
  h_n: {auto: true, epsilon: 0.01}
  b_hat0: 0.6
  # shipped default realisation (docs/adaptation.md)
  sign: {mode: tanh, epsilon: 0.02}
  robust:
    dead_zone: 0.004
    dead_zone_on: norm
    # as in second_order.yaml: rho_min = 0.5, |u_k| <= 2
    kappa_bounds: [[0.0, 1.265], [-4.0, 4.0], [-4.0, 4.0]]
    theta_bounds: [[-3.0, 3.0]]
    D_max: 8.0              # 1/2 sum ((c - B1)/alpha)^2 = 7.94 for two actuators
reference: "0.3*sin(t)"
faults:
  - {actuator: 2, time: 6.0, stuck: 0.5}
  - {actuator: 1, time: 12.0, rho: 0.6}
simulation: {dt: 0.001, duration: 20.0, integrator: rk4, substeps: 1}
