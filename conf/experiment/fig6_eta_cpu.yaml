# @package _global_
# Paper Fig. 6 sized for a laptop: the paper's η grid and five repetitions, at a CPU budget.
#   dpnlab sweep experiment=fig6_eta_cpu
# Scaled down from `fig6_eta` in budget only: 900 samples (6 iterations; paper: 2400) and
# U = 3 (paper: 80). Kept: the paper's η = 0.01, 0.1, 0.5, 1.5, 3, 10, 20, both DPN and
# Dueling DPN, 5 seeds a line (trained together in one process per job, dpnlab.seeds.group).
# One job at a time with one torch thread: 14 jobs of 5 seeds (measured wall time in the
# experiment log, docs/experiment-log.md).
defaults:
  - override /task: reacher
  - override /hydra/launcher: joblib
note: "fig6_eta_cpu: 900 samples (6 iterations), U=3 (paper: 2400 samples, U=80); the paper's η grid, 5 seeds"
threads: 1
iterations: 6
learn:
  epochs: 3
tracking:
  experiment: fig6_eta_cpu
seeds: [0, 1, 2, 3, 4]
hydra:
  launcher:
    n_jobs: 1
  sweeper:
    params:
      algo: ddpn,dpn
      eta: 0.01,0.1,0.5,1.5,3,10,20
