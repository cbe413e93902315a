# Fault campaign on the paper's failure scenario (Sect. IV): actuator 2 stuck at u_stuck in
# [-8, 8] from t_f in [0.5, 15] s, a 21 x 21 grid (docs/campaigns.md, results in docs/results.md).
# hyst-adaptive campaign config/campaign_paper.yaml --out bags/campaign_paper --workers 2
name: paper_stuck_grid
description: >
  paper_stuck (config/paper_stuck.yaml) with actuator 2 stuck at every u_stuck in [-8, 8] from
  every t_f in [0.5, 15] s: where does the shipped controller still track?
scenario: paper_stuck.yaml
axes:
  - path: faults[0].stuck
    name: u_stuck
    grid: {start: -8.0, stop: 8.0, num: 21}
  - path: faults[0].time
    name: t_f
    grid: {start: 0.5, stop: 15.0, num: 21}
combine: product
