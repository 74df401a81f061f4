# @package _global_
# Paper Fig. 6: effect of η on DPN and Dueling DPN, 5-DOF reacher, five repetitions.
#   dpnlab sweep experiment=fig6_eta
defaults:
  - override /task: reacher
tracking:
  experiment: fig6_eta
seeds: [0, 1, 2, 3, 4]   # trained together in one process per job (dpnlab.seeds.group)
hydra:
  sweeper:
    params:
      eta: 0.01,0.1,0.5,1.5,3.0,10,20
      algo: dpn,ddpn
