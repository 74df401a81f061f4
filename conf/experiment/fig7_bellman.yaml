# @package _global_
# Paper Fig. 7: Bellman error (Eq. 18) over the first 15 iterations, ten repetitions.
#   dpnlab sweep experiment=fig7_bellman
defaults:
  - override /task: reacher
iterations: 15
hydra:
  sweeper:
    params:
      algo: dqn,dueling_dqn,dpn,ddpn
      seed: range(10)
