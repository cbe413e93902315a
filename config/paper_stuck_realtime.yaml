# Section IV failure case tuned for the free-running (realtime) node stack: actuator 2 stuck at 4.5
# from t = 2 s. A distributed loop with 1-3 ms of latency and missed periods chatters with the
# lockstep default (tanh eps 0.005) and its estimates drift; a wider boundary layer, a larger dead
# zone and sigma-modification keep it bounded (docs/results.md, "The realtime tuning in
# simulate").
name: paper_stuck_realtime
description: >
  Section IV, first-order plant x' = phi(x) theta + b1 beta1 u1 + b2 beta2 u2 + eta with two
  backlash-like hysteretic actuators; actuator 2 sticks at 4.5 at t = 2 s.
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
  sign: {mode: tanh, epsilon: 0.1}
  robust: {dead_zone: 0.02, sigma: 0.05, kappa_max: null}
reference: "sin(t)"
faults:
  - {actuator: 2, time: 2.0, stuck: 4.5}
simulation: {dt: 0.001, duration: 20.0, integrator: rk4, substeps: 1}
# the wide boundary layer (eps = 0.1) leaves |z1| ~ 0.36 eps ~ 0.04 while the stuck load is being
# learned (docs/adaptation.md, point 4): this variant's accepted residual set, not the lockstep 0.02
tracking: {tolerance: 0.05, settle: 1.0}
