# Section IV of the paper with the paper-exact sign(z_n), all actuators normal (Figs. 1-3).
name: paper_normal_sign
description: >
  Section IV, first-order plant x' = phi(x) theta + b1 beta1 u1 + b2 beta2 u2 + eta with two
  backlash-like hysteretic actuators; no failure.
plant:
  n: 1
  phi: [["(1 - exp(-x1)) / (1 + exp(-x1))"]]
  beta: ["1.9 + 0.1*sin(x1)", "2"]
  delta: "0.1"              # |eta| <= 0.1
  theta: [2.0]              # true value, unknown to the controller
  b: [1.0, 1.0]             # true values, unknown to the controller
  eta: "0.1*sin(t)"         # modelling error
  x0: [0.5]                 # z(0) = x(0) - y_r(0) = 0.5
actuators:
  - {alpha: 1.0, c: 3.1635, B1: 0.345, uc0: 0.0, v0: 0.0}
  - {alpha: 1.0, c: 3.1635, B1: 0.345, uc0: 0.0, v0: 0.0}
controller:
  K: [1.0]                  # not stated in the paper
  Gamma: 0.1                # Gamma_theta
  Gamma_kappa: 1.0
  Gamma_b: 0.1
  eta_d: 0.1
  b_min: [0.5, 0.5]
  b_max: [1.5, 1.5]
  h_n: "8 + 0.38*sin(x1)"
  theta_hat0: [0.0]
  kappa_hat0: [0.0, 0.0, 0.0]
  D_hat0: 0.0
  b_hat0: 0.6
  # Paper-exact law: the discontinuous sign(z_n) of eq. (23) and the plain update laws (28).
  # Sampled at dt = 1 ms it chatters and kappa_hat drifts (docs/results.md, "Sign modes:
  # paper-exact sign vs the shipped default").
  sign: {mode: sign}
  robust: {dead_zone: 0.0, sigma: 0.0, kappa_max: null}
reference: "sin(t)"
faults: []
simulation: {dt: 0.001, duration: 20.0, integrator: rk4, substeps: 1}
