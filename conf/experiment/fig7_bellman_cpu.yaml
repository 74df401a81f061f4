# @package _global_
# Algorithm 1 reading: per episode (UpdatePNetwork after each of the M episodes, the text's;
#   learn.update_every=episode, the DPP family's default: docs/runaway.md)
# Paper Fig. 7 sized for a laptop (about 30 minutes on 2 CPU cores).
#   dpnlab sweep experiment=fig7_bellman_cpu
# Scaled down from `fig7_bellman`: 2 seeds (paper: 10), U = 3 (paper: 80). These are the
# init=none runs of fig5_cpu cut at 15 iterations: the report can read Fig. 7 off fig5_cpu.
defaults:
  - override /task: reacher
  - override /hydra/launcher: joblib
note: "fig7_bellman_cpu: 2 seeds, U=3 (paper: 10 seeds, U=80); 15 iterations"
threads: 1
iterations: 15
learn:
  epochs: 3
tracking:
  experiment: fig7_bellman_cpu
seeds: [0, 1]   # trained together in one process per job (dpnlab.seeds.group)
hydra:
  launcher:
    n_jobs: 2
  sweeper:
    params:
      algo: ddpn,dpn,dqn,dueling_dqn,dqn_episode
