# Parameter-uncertainty campaign on config/third_order.yaml (n = 3, m = 3): the true theta on a
# grid from inside to beyond its projection box theta_bounds [-3, 3] (the controller is told
# |theta| <= 3), actuator 1's effectiveness after its failure on a grid, the true b_1..b_3 over
# Assumption 2's interval [b_imin, b_imax] = [0.5, 1.5] and actuator 2's effectiveness (a third
# failure, added here) drawn at random, 4 draws per grid cell.
# hyst-adaptive campaign config/campaign_third_order.yaml --out bags/campaign_third_order --workers 2
name: third_order_uncertainty
description: >
  third_order with actuator 3 stuck at -0.5 from 4 s, actuator 1 at rho_1 from 10 s and
  actuator 2 at rho_2 from 14 s; true theta and b unknown to the controller.
scenario: third_order.yaml
set:
  faults:
    - {actuator: 3, time: 4.0, stuck: -0.5}
    - {actuator: 1, time: 10.0, rho: 0.5}
    - {actuator: 2, time: 14.0, rho: 0.5}
axes:
  - path: plant.theta[0]
    name: theta
    grid: {start: -1.0, stop: 5.0, num: 13}
  - path: faults[1].rho
    name: rho_1
    grid: {start: 0.05, stop: 0.95, num: 10}
  - {path: "plant.b[0]", name: b_1, random: {low: 0.5, high: 1.5}}
  - {path: "plant.b[1]", name: b_2, random: {low: 0.5, high: 1.5}}
  - {path: "plant.b[2]", name: b_3, random: {low: 0.5, high: 1.5}}
  - {path: "faults[2].rho", name: rho_2, random: {low: 0.2, high: 0.95}}
samples: 4
seed: 14
combine: product
