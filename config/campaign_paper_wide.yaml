# The paper grid (campaign_paper.yaml) widened to stuck values far beyond the design assumption
# |u_k| <= 5 behind the kappa bounds of paper_stuck.yaml (|kappa_2i| < 10): where does tracking
# within the 0.02 tolerance stop? 25 x 11 grid (docs/results.md, "Fault campaigns").
# hyst-adaptive campaign config/campaign_paper_wide.yaml --out bags/campaign_paper_wide --workers 2
name: paper_stuck_wide
scenario: paper_stuck.yaml
axes:
  - path: faults[0].stuck
    name: u_stuck
    grid: {start: -60.0, stop: 60.0, num: 25}
  - path: faults[0].time
    name: t_f
    grid: {start: 0.5, stop: 15.0, num: 11}
