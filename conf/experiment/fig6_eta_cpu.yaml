# @package _global_
# Paper Fig. 6 sized for a laptop (about 20 minutes on 2 CPU cores).
#   dpnlab sweep experiment=fig6_eta_cpu
# Scaled down from `fig6_eta`: 1 seed (paper: 5), 6 iterations = 900 samples (paper: 2400),
# U = 3 (paper: 80); η in 0.01 ... 1 on the paper's range, plus 1000 (its "very large η").
defaults:
  - override /task: reacher
  - override /hydra/launcher: joblib
note: "fig6_eta_cpu: 1 seed, 900 samples (6 iterations), U=3 (paper: 5 seeds, 2400 samples, U=80)"
threads: 1
iterations: 6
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
      eta: 0.01,0.03,0.1,0.3,1,1000
