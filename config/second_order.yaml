# Second-order strict-feedback plant, two hysteretic actuators, two successive failures:
# actuator 2 sticks at 1.0 at t = 5 s, then actuator 1 loses 40 % of its effectiveness at t = 12 s.
name: second_order
description: >
  n = 2, p = 2, m = 2: x1' = x2 + 0.2 sin(x1) theta_1, x2' = -x1 theta_1 - x2 (1 + x1^2) theta_2 / 2
  + b1 beta1 u1 + b2 beta2 u2 + eta. A stuck failure followed by a partial loss (Remark 2 allows one
  failure per actuator; Assumption 1 keeps actuator 1 partly working).
plant:
  n: 2
  phi:
    - ["0.2*sin(x1)", "0"]
    - ["-x1", "-x2*(1 + x1**2)/2"]
  beta: ["1 + 0.2*cos(x1)", "1.5"]
  delta: "0.1"
  theta: [1.0, 0.5]
  b: [1.0, 0.8]
  eta: "0.1*sin(2*t)"
  x0: [0.3, 0.0]
actuators:
  - {alpha: 1.0, c: 3.1635, B1: 0.345}
  - {alpha: 1.0, c: 3.1635, B1: 0.345}
controller:
  K: [10.0, 5.0]
  Gamma: 5.0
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
    # kappa_1 = 1/sum(rho_i c_i b_i) <= 1/(rho_min c b_min) = 1.265 for rho_min = 0.5 (one actuator
    # keeps at least half its effectiveness); |kappa_2i| <= 1.5 * 2 / 0.79 < 4 for |u_k| <= 2
    kappa_bounds: [[0.0, 1.265], [-4.0, 4.0], [-4.0, 4.0]]
    theta_bounds: [[-3.0, 3.0], [-3.0, 3.0]]
    D_max: 8.0              # 1/2 sum ((c - B1)/alpha)^2 = 7.94, no external disturbance
reference: "0.5*sin(t)"
faults:
  - {actuator: 2, time: 5.0, stuck: 1.0}
  - {actuator: 1, time: 12.0, rho: 0.6}
simulation: {dt: 0.001, duration: 20.0, integrator: rk4, substeps: 1}
