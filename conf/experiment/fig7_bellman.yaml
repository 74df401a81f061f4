# @package _global_
# Algorithm 1 reading: per episode (UpdatePNetwork after each of the M episodes, the text's;
#   learn.update_every=episode, the DPP family's default: docs/runaway.md)
# Paper Fig. 7: Bellman error (Eq. 18, per target update: `bellman_error`) over the first
# 15 iterations, ten repetitions.   dpnlab sweep experiment=fig7_bellman
defaults:
  - override /task: reacher
iterations: 15
tracking:
  experiment: fig7_bellman
seeds: [0, 1, 2, 3, 4, 5, 6, 7, 8, 9]   # trained together in one process per job (dpnlab.seeds.group)
hydra:
  sweeper:
    params:
      algo: dqn,dueling_dqn,dqn_episode,dueling_dqn_episode,dpn,ddpn
