# @package _global_
# Algorithm 1 reading: per episode (UpdatePNetwork after each of the M episodes, the text's;
#   learn.update_every=episode, the DPP family's default: docs/runaway.md)
# Paper Fig. 5 sized for a laptop: about 70 minutes on 2 CPU cores (65 min measured here, 20 runs).
#   dpnlab sweep experiment=fig5_cpu
#   dpnlab report report.experiment=fig5_cpu
# Scaled down from `fig5`: 5 DOF only (paper: 5, 15, 25, 50), 2 seeds (paper: 5),
# U = 3 epochs per target update (paper: 80), DQN's Algorithm 1 schedule for plain DQN only.
# Kept: the 2400-sample budget (16 iterations), η, M, T, E, N, L, K of Table 1.
# Two jobs at a time with one torch thread each (faster than one job with two on 2 cores).
defaults:
  - override /task: reacher
  - override /hydra/launcher: joblib
note: "fig5_cpu: 5-DOF only, 2 seeds, U=3 (paper: 5/15/25/50 DOF, 5 seeds, U=80); 2400 samples as in the paper"
threads: 1
learn:
  epochs: 3
tracking:
  experiment: fig5_cpu
seeds: [0, 1]   # trained together in one process per job (dpnlab.seeds.group)
hydra:
  launcher:
    n_jobs: 2
  sweeper:
    params:
      init: none,demo
      algo: ddpn,dpn,dqn,dueling_dqn,dqn_episode
