# @package _global_
# Paper Fig. 6 sized for a laptop (about 20 minutes on 2 CPU cores).
#   dpnlab sweep experiment=fig6_eta_cpu
# Scaled down from `fig6_eta`: 1 seed (paper: 5), 8 iterations = 1200 samples (paper: 2400),
# U = 3 (paper: 80); the η grid adds 0.03, 0.3 and 1000 (the paper's "very large η").
defaults:
  - override /task: reacher
  - override /hydra/launcher: joblib
note: "fig6_eta_cpu: 1 seed, 1200 samples (8 iterations), U=3 (paper: 5 seeds, 2400 samples, U=80)"
threads: 1
iterations: 8
learn:
  epochs: 3
tracking:
  experiment: fig6_eta_cpu
hydra:
  launcher:
    n_jobs: 2
  sweeper:
    params:
      algo: ddpn,dpn
      eta: 0.01,0.03,0.1,0.3,1,10,1000
      seed: 0
