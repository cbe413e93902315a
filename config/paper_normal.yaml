# Section IV of the paper, all actuators working normally (Figs. 1-3).
name: paper_normal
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
  # Shipped default realisation (docs/adaptation.md): boundary layer tanh(z_n / 0.02), stable at
  # dt = 1 ms with one sample of command delay; dead zone ||z|| <= 0.004 on the update laws (no
  # law frozen while any z_i is outside it); projections onto known bounds.
  # config/paper_stuck_sign.yaml is the paper-exact law.
  sign: {mode: tanh, epsilon: 0.02}
  robust:
    dead_zone: 0.004
    dead_zone_on: norm
    # kappa_1 = 1/sum(rho_i c_i b_i) <= 1/(rho_min c b_min) = 1.265 for rho_min = 0.5 (one actuator
    # keeps at least half its effectiveness; c = 3.1635, b_min = 0.5); |kappa_2i| = b_i |u_ki| / sum
    # <= 1.5 * 5 / 0.79 < 10 for stuck values |u_k| <= 5 (eq. 32)
    kappa_bounds: [[0.0, 1.265], [-10.0, 10.0], [-10.0, 10.0]]
    theta_bounds: [[-5.0, 5.0]]
    D_max: 8.0              # D <= 1/2 sum ((c - B1)/alpha)^2 = 7.94 (hysteresis, eq. 19) + 0
reference: "sin(t)"
faults: []
simulation: {dt: 0.001, duration: 20.0, integrator: rk4, substeps: 1}
