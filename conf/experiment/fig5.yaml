# @package _global_
# Paper Fig. 5: learning curves on the n-DOF reacher, four algorithms, with and without
# prior-policy initialisation, five repetitions.   dpnlab sweep experiment=fig5
defaults:
  - override /task: reacher
hydra:
  sweeper:
    params:
      task.n_dof: 5,15,25,50
      algo: dqn,dueling_dqn,dpn,ddpn
      init: none,demo
      seed: range(5)
